"""The units a data-acquisition file may carry, each with its factor to SI: one table.

A test stand logs in the units its transducers are calibrated in (inches, lbf, mm, kN,
degrees, mA); the suite works in SI. :data:`DAQ_UNITS` says, for each unit name a file or a
mapping may use, the SI unit it converts to and the factor. The inch and the pound-force
come from :mod:`tvc_common.paper` (the one inch-pound table); every other factor is here
and nowhere else.
"""

from __future__ import annotations

import math
from typing import Dict, Tuple

from tvc_common.paper import INCH, POUND_FORCE

__all__ = ["DAQ_UNITS", "UnknownUnit", "normalise_unit", "to_si"]

#: unit as written -> (SI unit, factor): ``value_SI = value * factor``
DAQ_UNITS: Dict[str, Tuple[str, float]] = {
    # time
    "s": ("s", 1.0), "ms": ("s", 1e-3), "us": ("s", 1e-6), "ns": ("s", 1e-9),
    "min": ("s", 60.0),
    # length
    "m": ("m", 1.0), "mm": ("m", 1e-3), "cm": ("m", 1e-2), "um": ("m", 1e-6),
    "in": ("m", INCH), "inch": ("m", INCH), "mil": ("m", 1e-3 * INCH),
    # velocity
    "m/s": ("m/s", 1.0), "mm/s": ("m/s", 1e-3), "in/s": ("m/s", INCH),
    # angle (no signal of the contract is an angle: named so the error can say so)
    "rad": ("rad", 1.0), "deg": ("rad", math.pi / 180.0),
    # force
    "N": ("N", 1.0), "kN": ("N", 1e3), "lbf": ("N", POUND_FORCE), "lb": ("N", POUND_FORCE),
    "kip": ("N", 1e3 * POUND_FORCE),
    # current, voltage
    "A": ("A", 1.0), "mA": ("A", 1e-3), "V": ("V", 1.0), "mV": ("V", 1e-3),
}

#: spellings read as the table's names (a units row is written by hand or by LabVIEW)
_ALIASES = {"sec": "s", "µs": "us", "μs": "us", "µm": "um", "μm": "um", "inches": "in",
            "\"": "in", "in.": "in", "degree": "deg", "degrees": "deg", "°": "deg",
            "lbs": "lbf", "ips": "in/s", "in/sec": "in/s", "amp": "A", "amps": "A",
            "volt": "V", "volts": "V"}


class UnknownUnit(ValueError):
    """A unit name not in :data:`DAQ_UNITS`. ``str(exc)`` is one line naming the known ones."""


def normalise_unit(unit: str) -> str:
    """The table's name for ``unit`` (surrounding brackets and spaces dropped, aliases
    resolved); :class:`UnknownUnit` if there is none."""
    u = str(unit).strip()
    if len(u) >= 2 and u[0] + u[-1] in ("[]", "()"):
        u = u[1:-1].strip()
    u = _ALIASES.get(u, _ALIASES.get(u.lower(), u))
    if u in DAQ_UNITS:
        return u
    raise UnknownUnit(f"unknown unit {unit!r}; known units: {', '.join(DAQ_UNITS)}")


def to_si(unit: str) -> Tuple[str, float]:
    """(SI unit, factor) of ``unit``: ``value_SI = value * factor``; :class:`UnknownUnit`
    for a unit not in :data:`DAQ_UNITS`."""
    return DAQ_UNITS[normalise_unit(unit)]
