"""The import mapping: which column or variable of a data-acquisition file is which signal of
the signal table, its scale and offset to SI, the time base, and the bag's description.

The format is in :mod:`tvc_estimator.recording.importer`'s docstring. :func:`load_mapping`
validates a YAML file or a dict into an :class:`ImportMapping`; every problem is an
:class:`ImportFailed` with one line: the file, what is wrong, what to do.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import yaml

from tvc_common.contract import DEFAULT_MAPPING, SIGNAL_UNITS
from tvc_common.params_file import safe_load_unique, yaml_problem
from tvc_common.units import UnknownUnit, to_si

__all__ = ["ImportFailed", "SignalSpec", "ImportMapping", "load_mapping", "si_factor",
           "FORMATS"]

#: the source formats a mapping may name (``format:``)
FORMATS = ("csv", "mat", "tdms")

PathLike = Union[str, "os.PathLike[str]"]


class ImportFailed(ValueError):
    """A file or mapping that cannot be imported. ``str(exc)`` is one line."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


@dataclass(frozen=True)
class SignalSpec:
    """Where one signal is in a source file (variable or column name, or column index; the
    column of a .mat matrix; a TDMS channel as ``group/channel``) and its conversion to SI,
    ``(value * scale + offset) * factor(unit)``: scale and offset in the file's unit, then
    the unit (:data:`tvc_common.units.DAQ_UNITS`) to SI; no unit: scale and offset give SI."""

    signal: str
    source: Union[str, int]          # variable/column name, or column index
    column: Optional[int] = None     # column of a .mat matrix
    scale: float = 1.0
    offset: float = 0.0
    unit: Optional[str] = None       # the file's unit of this signal, e.g. "in", "lbf"

    def label(self) -> str:
        """The source as messages name it: the quoted name or the column index, with the matrix
        column."""
        s = repr(self.source) if isinstance(self.source, str) else f"column {self.source}"
        return s if self.column is None else f"{s} column {self.column}"


@dataclass
class ImportMapping:
    """A validated mapping (see the module docstring)."""

    signals: Dict[str, SignalSpec]
    time: Optional[SignalSpec] = None         # a time column/variable ...
    sample_rate: Optional[float] = None       # ... or a rate [Hz]
    uniform: str = "auto"
    format: Optional[str] = None
    csv: Dict[str, Any] = field(default_factory=dict)
    nan: str = "error"
    description: Dict[str, Any] = field(default_factory=dict)
    where: str = "mapping"
    units: str = "mapping"                    # mapping | file (CSV units row, TDMS unit_string)
    waveform: bool = False                    # time from the TDMS channel's wf_increment


def _num(value: Any, what: str, where: str) -> float:
    try:
        if isinstance(value, (bool, str)):
            raise TypeError      # YAML true is not 1.0, nor "0.0254" (quoted) a number
        out = float(value)
    except (TypeError, ValueError):
        raise ImportFailed(f"{where}: {what} must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise ImportFailed(f"{where}: {what} must be finite, got {value!r}")
    return out


def si_factor(unit: Optional[str], si_unit: str, what: str) -> float:
    """The factor from ``unit`` to ``si_unit`` (1 for no unit); :class:`ImportFailed` (one
    line, starting with ``what``) for an unknown unit or one of another quantity."""
    if unit is None:
        return 1.0
    try:
        got, factor = to_si(unit)
    except UnknownUnit as exc:
        raise ImportFailed(f"{what}: {exc}") from None
    if got != si_unit:
        hint = (" (no signal of the contract is an angle: convert at the arm with scale: "
                "ARM_M * pi/180 and no unit)" if got == "rad" else "")
        raise ImportFailed(f"{what}: unit {unit!r} is in {got}, but the signal is in "
                           f"{si_unit}{hint}; fix the unit")
    return factor


def _source_spec(name: str, spec: Any, where: str) -> SignalSpec:
    if isinstance(spec, (str, int)) and not isinstance(spec, bool):
        spec = {"column" if isinstance(spec, int) else "variable": spec}
    if not isinstance(spec, Mapping):
        raise ImportFailed(f"{where}: {name}: give {{variable: NAME}} or {{column: NAME or "
                           f"INDEX}}, got {spec!r}")
    unknown = set(spec) - {"variable", "column", "scale", "offset", "unit", "note"}
    if unknown:
        raise ImportFailed(f"{where}: {name}: unknown key(s) {', '.join(sorted(unknown))} "
                           "(known: variable, column, scale, offset, unit, note)")
    var, col = spec.get("variable"), spec.get("column")
    if var is None and col is None:
        raise ImportFailed(f"{where}: {name}: says neither 'variable' nor 'column'")
    if var is not None:
        if not isinstance(var, str) or not var:
            raise ImportFailed(f"{where}: {name}: variable must be a name, got {var!r}")
        if col is not None and (isinstance(col, bool) or not isinstance(col, int) or col < 0):
            raise ImportFailed(f"{where}: {name}: with a variable, column is the 0-based "
                               f"column of a matrix, got {col!r}")
        source, column = var, col
    else:
        if isinstance(col, bool) or not isinstance(col, (str, int)) or (
                isinstance(col, int) and col < 0):
            raise ImportFailed(f"{where}: {name}: column must be a header name or a 0-based "
                               f"index, got {col!r}")
        source, column = col, None
    unit = spec.get("unit")
    if unit is not None:
        unit = str(unit)
        si_factor(unit, "s" if name == "time" else SIGNAL_UNITS.get(name, ""),
                  f"{where}: {name}")
    return SignalSpec(signal=name, source=source, column=column,
                      scale=_num(spec.get("scale", 1.0), f"{name}: scale", where),
                      offset=_num(spec.get("offset", 0.0), f"{name}: offset", where),
                      unit=unit)


def load_mapping(mapping: Union[PathLike, Mapping[str, Any], "ImportMapping"]
                 ) -> "ImportMapping":
    """A mapping YAML file (path) or dict -> :class:`ImportMapping` (validated)."""
    if isinstance(mapping, ImportMapping):
        return mapping
    raw, where = _raw_mapping(mapping)
    known = {"format", "csv", "time", "signals", "nan", "description", "sample_rate", "units"}
    unknown = set(raw) - known
    if unknown:
        raise ImportFailed(f"{where}: unknown key(s) {', '.join(sorted(map(str, unknown)))} "
                           f"(known: {', '.join(sorted(known))})")
    signals = _signals(raw, where)
    fmt = raw.get("format")
    if fmt is not None and fmt not in FORMATS:
        raise ImportFailed(f"{where}: format must be {', '.join(FORMATS)}, got {fmt!r}")
    units = raw.get("units", "mapping")
    if units not in ("mapping", "file"):
        raise ImportFailed(f"{where}: units must be 'mapping' (the unit: of each signal) or "
                           "'file' (also the CSV's units row, a TDMS channel's unit_string), "
                           f"got {units!r}")
    time_spec, rate, uniform, waveform = _time_base(raw, where)
    nan = raw.get("nan", "error")
    if nan not in ("error", "skip"):
        raise ImportFailed(f"{where}: nan must be 'error' or 'skip', got {nan!r}")
    csv_opts = dict(raw.get("csv") or {})
    bad = set(csv_opts) - {"delimiter", "header", "comment", "skip_rows"}
    if bad:
        raise ImportFailed(f"{where}: csv: unknown key(s) {', '.join(sorted(bad))} (known: "
                           "delimiter, header, comment, skip_rows)")
    desc = raw.get("description") or {}
    if not isinstance(desc, Mapping):
        raise ImportFailed(f"{where}: description must be a mapping")
    return ImportMapping(signals=signals, time=time_spec, sample_rate=rate, uniform=uniform,
                         format=fmt, csv=csv_opts, nan=nan, description=dict(desc),
                         where=where, units=units, waveform=waveform)


def _raw_mapping(mapping: Union[PathLike, Mapping[str, Any]]) -> Tuple[Dict[str, Any], str]:
    """(the mapping as a dict, where it came from): a dict as given, or a YAML file read."""
    if isinstance(mapping, Mapping):
        return dict(mapping), "mapping"
    where = os.fspath(mapping)
    try:
        with open(where, encoding="utf-8") as fh:
            raw = safe_load_unique(fh)
    except OSError as exc:
        raise ImportFailed(f"{where}: cannot read mapping file ({exc.strerror}); check "
                           "the --mapping path") from None
    except yaml.YAMLError as exc:
        raise ImportFailed(f"{where}: mapping file is not valid YAML{yaml_problem(exc)}"
                           ) from None
    if not isinstance(raw, dict):
        raise ImportFailed(f"{where}: mapping file must be a mapping with 'signals' and "
                           "'time'")
    return raw, where


def _signals(raw: Mapping[str, Any], where: str) -> Dict[str, SignalSpec]:
    sigs = raw.get("signals")
    if not isinstance(sigs, Mapping) or not sigs:
        raise ImportFailed(f"{where}: 'signals' must map signal names to their column or "
                           f"variable (signals: {', '.join(DEFAULT_MAPPING)})")
    signals: Dict[str, SignalSpec] = {}
    for name, spec in sigs.items():
        if name not in DEFAULT_MAPPING:
            raise ImportFailed(f"{where}: unknown signal {name!r}; the signal table has: "
                               f"{', '.join(DEFAULT_MAPPING)}")
        signals[name] = _source_spec(name, spec, where)
    return signals


def _time_base(raw: Mapping[str, Any], where: str
               ) -> Tuple[Optional[SignalSpec], Optional[float], str, bool]:
    """(time column/variable (or the TDMS channel whose waveform timing it is), or None;
    sample rate [Hz], or None; uniform: auto|true|false; whether the time is a waveform's)."""
    time_raw = raw.get("time")
    rate = raw.get("sample_rate")
    time_spec, uniform, waveform = None, "auto", False
    if isinstance(time_raw, Mapping):
        time_raw = dict(time_raw)
        uniform = time_raw.pop("uniform", "auto")
        if "waveform" in time_raw:
            if set(time_raw) != {"waveform"} or rate is not None:
                raise ImportFailed(f"{where}: time: {{waveform: group/channel}} takes the "
                                   "times from that TDMS channel's wf_increment and "
                                   "wf_start_offset; give it alone")
            time_spec = SignalSpec(signal="time", source=str(time_raw["waveform"]))
            waveform = True
        elif "sample_rate" in time_raw or "period" in time_raw:
            if rate is not None or "variable" in time_raw or "column" in time_raw:
                raise ImportFailed(f"{where}: give the time base once: a time variable/column "
                                   "or a sample_rate/period")
            if "period" in time_raw:
                rate = 1.0 / _num(time_raw["period"], "time: period", where)
            else:
                rate = time_raw["sample_rate"]
        else:
            time_spec = _source_spec("time", time_raw, where)
    elif time_raw is not None:
        time_spec = _source_spec("time", time_raw, where)
    if rate is not None:
        if time_spec is not None:
            raise ImportFailed(f"{where}: give the time base once: a time variable/column or "
                               "a sample_rate")
        rate = _num(rate, "sample_rate", where)
        if rate <= 0:
            raise ImportFailed(f"{where}: sample_rate must be positive (Hz), got {rate}")
    if time_spec is None and rate is None:
        raise ImportFailed(f"{where}: no time base: add time: {{variable: t}} (or column: ...), "
                           "time: {sample_rate: HZ} or, for TDMS, time: {waveform: "
                           "group/channel}")
    if uniform is True:
        uniform = "true"
    elif uniform is False:
        uniform = "false"
    if uniform not in ("auto", "true", "false"):
        raise ImportFailed(f"{where}: time: uniform must be auto, true or false")
    return time_spec, rate, uniform, waveform
