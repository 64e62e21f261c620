"""Parameters of the TVC-EMA controller, in SI units, with ranges and validation.

The gains are the paper's (section "Model Verification", item 1), converted to SI by the
plant team's table; here they are required fields so that no number is duplicated. With the
paper's values:

==========  =================  ==========================================================
field       value              meaning (paper Fig. 4)
==========  =================  ==========================================================
``k_p``     2695.67 A/m        PID proportional gain (68.47 A/in)
``k_i``     6828.0 A/(m s)     PID integral gain (173.43 A/(in s))
``k_d``     166.14 A s/m       PID derivative gain (4.22 A s/in)
``k_pi``    0.2922 V/A         PI current proportional gain
``k_ii``    358.14 V/(A s)     PI current integral gain (misprinted 3.58.14)
``k_f``     0.219370 A/N       DFF gain (0.9758 A/lb)
``p_f``     1633 1/s           DFF break point
==========  =================  ==========================================================

Defaults not printed in the paper (project choices): one control period ``period`` = 2.5e-4 s
(4 kHz) for both loops; derivative filter 1000 Hz (40x the ~27 Hz resonance, so it costs
under 2 deg of phase there even after Tustin warps its corner to 848 Hz, yet it caps the
derivative's noise gain at ``k_d w_d``; it must stay below ``1 / (pi T)`` = 1273 Hz, see
below); current, voltage, stroke and rate limits of the amplifier and the rig; the DFF off by
default (the paper's Fig. 8 baseline) in high-pass form; PID on the actuator (resolver)
position, with the derivative on the error (with the paper's gains only that gives the stated
5 Hz closed-loop bandwidth: 4.9 Hz against 2.8 Hz with the derivative on the measurement, see
the model report's design evidence; ``derivative_on="measurement"`` remains an option); a
50 ms input watchdog, which the ROS node enforces because it owns time (the controller itself
never reads a clock).

Two further fields, ``motor_resistance`` and ``motor_inductance`` (paper R = 0.38 ohm,
L = 3.1e-4 H), describe the current loop's design plant. They are used only by
:meth:`ControllerParameters.validate` and :meth:`ControllerParameters.phase_margin`, never
at run time. ``dff_prewarp_hz`` is the frequency at which the discrete DFF filter matches
the continuous one exactly (the resonance, 27 Hz).

How the controller is built (the rig's build sheet)
---------------------------------------------------
Rigs differ in how the same gains are implemented; these fields say how (defaults: this
controller as it has always been, so every number above holds):

=============================  ==============================================================
``integrator``                 PID and digital PI integrators: ``tustin`` (default),
                               ``backward_euler``, ``forward_euler``
``derivative_filter_hz``       derivative filter corner; ``0`` (or null): no filter, backward
                               difference
``derivative_discretisation``  the filtered derivative: ``tustin`` (default) or the Eulers
``dff_discretisation``         the DFF filter: ``tustin`` prewarped (default) or the Eulers;
                               ``dff_enabled`` and ``dff_form`` as before
``current_loop``               ``digital`` (default) or ``analog``: continuous PI in the drive,
                               integrated exactly by the plant (:class:`~tvc_controller.laws.
                               AnalogPICurrent`)
``current_loop_rate``          digital: the loop's own rate, a whole multiple of the control
                               rate (0: the control rate); above it the drive runs the loop.
                               Analog: the lowest sub-step rate the plant integrates it at.
``integrator_rail``            clamp of the PI integrator state, V (0: ``voltage_limit``)
=============================  ==============================================================

A foreign rig's sheet, e.g. the reference rig's (5 kHz loop, analog current loop, backward
Euler integrators and DFF, derivative on the error filtered at 1000 Hz, 200 V integrator
rail) is ``period: 2.0e-4, current_loop: analog, current_loop_rate: 20000, integrator:
backward_euler, derivative_discretisation: backward_euler, dff_discretisation:
backward_euler, integrator_rail: 200``.

When :attr:`ControllerParameters.current_loop_in_drive`, :class:`tvc_controller.controller.
Controller` outputs the current command for the drive (``ControllerOutput.drive``) and
:meth:`~tvc_controller.controller.Controller.make_drive` gives the drive's law, which the
in-process closed loop hands to the plant; the ROS controller node refuses such a build (the
lockstep topics carry a voltage).

Sampling-period checks in :meth:`ControllerParameters.validate`
---------------------------------------------------------------
* digital current loop: ``omega_c * period < 0.5`` (its own period if it has a rate),
  ``omega_c = k_pi / L`` (the current-loop crossover, 942.6 rad/s
  = 150 Hz). The zero-order hold of a lockstep digital loop adds a lag of ``omega_c T / 2``
  at crossover; the bound keeps it under 0.25 rad = 14.3 deg, so the digital current loop
  keeps a phase margin above ~75 deg against the analog design's 90 deg. The default period
  gives ``omega_c T = 0.236``: 6.75 deg lag, phase margin 83.25 deg (83.04 deg for the exact
  sampled-data loop), see :func:`tvc_controller.laws.current_loop_phase_margin`.
* ``p_f * period < 1``: the DFF corner (260 Hz) stays below ``fs / (2 pi)``; the Tustin
  frequency warping at the corner, ``tan(x)/x - 1`` with ``x = p_f T / 2 < 0.5``, stays under
  9 %, and the discrete pole stays positive (no alternating-sign ringing). Default: 0.41.
* ``2 pi derivative_filter_hz * period < 2``: the Tustin pole of the derivative filter,
  ``(2/T - w_d) / (2/T + w_d)``, stays positive (otherwise the current command rings at
  Nyquist). Default: 1.57. Forward Euler needs ``< 1``, backward Euler nothing, and
  ``derivative_filter_hz = 0`` (no filter) no bound.
* ``dff_prewarp_hz < 1 / (2 period)`` (Nyquist) and ``watchdog_timeout >= period``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Tuple

from tvc_common import paper
from tvc_common.errors import InvalidParameter as _CommonInvalid
from tvc_common.params_file import close_match

from .laws import (
    CURRENT_LOOPS,
    DERIVATIVE_CHOICES,
    DFF_FORMS,
    DISCRETISATIONS,
    current_loop_phase_margin,
)

__all__ = [
    "InvalidParameter",
    "ControllerParameters",
    "PARAMETER_RANGES",
    "PARAMETER_CHOICES",
    "BOOLEAN_PARAMETERS",
    "POSITION_FEEDBACK_CHOICES",
]

POSITION_FEEDBACK_CHOICES = ("actuator", "pendulum")

#: Numeric parameters: name -> (lo, hi, unit, description), bounds inclusive.
#: Wide enough for tuning; :meth:`ControllerParameters.validate` adds the cross-checks.
PARAMETER_RANGES: Dict[str, Tuple[float, float, str, str]] = {
    "k_p": (0.0, 1.0e6, "A/m", "PID proportional gain"),
    "k_i": (0.0, 1.0e7, "A/(m s)", "PID integral gain"),
    "k_d": (0.0, 1.0e4, "A s/m", "PID derivative gain"),
    "k_pi": (0.0, 100.0, "V/A", "PI current-loop proportional gain"),
    "k_ii": (0.0, 1.0e6, "V/(A s)", "PI current-loop integral gain"),
    "k_f": (0.0, 100.0, "A/N", "dynamic-force-feedback gain"),
    "p_f": (1.0e-3, 1.0e5, "1/s", "dynamic-force-feedback break point"),
    "period": (1.0e-6, 1.0e-2, "s", "control period of both loops"),
    "derivative_filter_hz": (0.0, 1.0e5, "Hz",
                             "corner of the PID derivative filter (0: none, backward difference)"),
    "current_limit": (1.0e-3, 1.0e3, "A", "current-command clamp"),
    "voltage_limit": (1.0e-3, 1.0e3, "V", "motor-voltage clamp"),
    "stroke_limit": (1.0e-4, 1.0, "m", "position-command clamp (+/-)"),
    "rate_limit": (1.0e-4, 10.0, "m/s", "position-command rate limit"),
    "watchdog_timeout": (1.0e-4, 10.0, "s", "input age beyond which the node stops the motor"),
    "dff_prewarp_hz": (0.0, 1.0e4, "Hz", "frequency of exact DFF discretisation (0: Tustin)"),
    "motor_resistance": (1.0e-4, 100.0, "ohm", "current-loop design plant resistance R"),
    "motor_inductance": (1.0e-7, 1.0, "H", "current-loop design plant inductance L"),
    "current_loop_rate": (0.0, 1.0e7, "Hz", "digital current loop's own rate (0: the control "
                          "rate); analog: lowest rate the plant integrates it at (0: any)"),
    "integrator_rail": (0.0, 1.0e4, "V", "clamp of the PI current integrator (0: voltage_limit)"),
}

#: String options: name -> (allowed values, description).
PARAMETER_CHOICES: Dict[str, Tuple[Tuple[str, ...], str]] = {
    "dff_form": (DFF_FORMS, "DFF filter: highpass k_f s/(s+p_f) or lowpass k_f p_f/(s+p_f)"),
    "position_feedback": (POSITION_FEEDBACK_CHOICES,
                          "PID feedback: actuator (resolver x1) or pendulum (string pot x2)"),
    "derivative_on": (DERIVATIVE_CHOICES, "PID derivative on the measurement or the error"),
    "integrator": (DISCRETISATIONS, "discretisation of the PID and digital PI integrators"),
    "derivative_discretisation": (DISCRETISATIONS, "discretisation of the filtered derivative"),
    "dff_discretisation": (DISCRETISATIONS, "discretisation of the DFF filter (tustin: "
                           "prewarped at dff_prewarp_hz)"),
    "current_loop": (CURRENT_LOOPS, "PI current loop digital (controller, or drive at "
                     "current_loop_rate) or analog (continuous, in the drive)"),
}

#: Boolean options: name -> description.
BOOLEAN_PARAMETERS: Dict[str, str] = {
    "dff_enabled": "subtract the DFF term from the PID current command",
}


class InvalidParameter(_CommonInvalid):
    """A controller parameter is missing, unknown, of the wrong type or out of range.

    The message is one line naming the parameter; ``name`` holds the parameter's name.
    """

    def __init__(self, name: str, message: str):
        self.name = name
        super().__init__(" ".join(message.split()))


def _fmt(x: float) -> str:
    return f"{x:g}"


@dataclass(frozen=True)
class ControllerParameters:
    """All parameters of :class:`tvc_controller.controller.Controller`, SI units.

    Construction does not validate (so that invalid sets can be built and inspected);
    :meth:`validate` does, and both :meth:`from_mapping` and the controller call it.
    See the module docstring for the meaning and choice of every default.
    """

    k_p: float
    k_i: float
    k_d: float
    k_pi: float
    k_ii: float
    k_f: float
    p_f: float
    period: float = 2.5e-4
    derivative_filter_hz: float = 1000.0
    current_limit: float = 30.0
    voltage_limit: float = 150.0
    stroke_limit: float = 0.05
    rate_limit: float = 0.25
    dff_enabled: bool = False
    dff_form: str = "highpass"
    position_feedback: str = "actuator"
    derivative_on: str = "error"   # the paper's 5 Hz bandwidth needs it (model report)
    watchdog_timeout: float = 0.05
    dff_prewarp_hz: float = 27.0
    motor_resistance: float = 0.38
    motor_inductance: float = 3.1e-4
    # how the rig's controller is built (defaults: this controller as it always was)
    integrator: str = "tustin"
    derivative_discretisation: str = "tustin"
    dff_discretisation: str = "tustin"
    current_loop: str = "digital"
    current_loop_rate: float = 0.0
    integrator_rail: float = 0.0

    @property
    def current_loop_in_drive(self) -> bool:
        """Whether the plant's drive runs the current loop (analog, or digital at its own
        rate): the controller then hands the drive the current command, not a voltage."""
        return self.current_loop == "analog" or (
            self.current_loop_rate > 0.0 and abs(self.current_loop_rate * self.period - 1.0)
            > 1e-9)

    @property
    def current_loop_period(self) -> float:
        """Period of the digital current loop, s (the control period unless it has its own)."""
        return 1.0 / self.current_loop_rate if self.current_loop_rate > 0.0 else self.period

    # ------------------------------------------------------------------ validation
    def validate(self) -> "ControllerParameters":
        """Check every field and the sampling-period constraints; return ``self``.

        Raises
        ------
        InvalidParameter
            One line: the parameter's name, its value and the allowed range or values.
        """
        for name, (lo, hi, unit, desc) in PARAMETER_RANGES.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InvalidParameter(name, f"{name} = {v!r} is not a number "
                                       f"(expected {unit} in [{_fmt(lo)}, {_fmt(hi)}]: {desc})")
            if not (lo <= v <= hi):  # also rejects NaN
                raise InvalidParameter(name, f"{name} = {v!r} out of range "
                                       f"[{_fmt(lo)}, {_fmt(hi)}] {unit} ({desc})")
        for name, (choices, desc) in PARAMETER_CHOICES.items():
            v = getattr(self, name)
            if not isinstance(v, str) or v not in choices:
                raise InvalidParameter(name, f"{name} = {v!r} not one of "
                                       f"{', '.join(choices)} ({desc})")
        for name, desc in BOOLEAN_PARAMETERS.items():
            v = getattr(self, name)
            if not isinstance(v, bool):
                raise InvalidParameter(name, f"{name} = {v!r} is not a bool ({desc})")
        T = float(self.period)
        w_c = self.k_pi / self.motor_inductance
        if self.current_loop == "digital" and self.current_loop_rate > 0.0:
            ratio = self.current_loop_rate * T
            if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
                raise InvalidParameter("current_loop_rate",
                                       f"current_loop_rate = {self.current_loop_rate!r} Hz must "
                                       f"be a whole multiple of the control rate {1.0 / T:.6g} "
                                       f"Hz (or 0: the control rate)")
        T_c = self.current_loop_period
        if self.current_loop == "digital" and not w_c * T_c < 0.5:
            what = (f"period = {T!r} s too long" if T_c == T else
                    f"current_loop_rate = {self.current_loop_rate!r} Hz too low")
            raise InvalidParameter(what.split()[0], f"{what} for the current loop: "
                                   f"need omega_c*period < 0.5 with omega_c = k_pi/L = "
                                   f"{w_c:.4g} rad/s, got {w_c * T_c:.3g}")
        if not self.p_f * T < 1.0:
            raise InvalidParameter("period", f"period = {T!r} s too long for the DFF filter: "
                                   f"need p_f*period < 1 with p_f = {self.p_f:g} 1/s, "
                                   f"got {self.p_f * T:.3g}")
        w_d = 2.0 * math.pi * self.derivative_filter_hz
        # the filter's discrete pole must be positive (no ringing at Nyquist): Tustin needs
        # w_d T < 2, forward Euler w_d T < 1, backward Euler nothing; 0 is no filter
        bound = {"tustin": 2.0, "forward_euler": 1.0}.get(self.derivative_discretisation)
        if bound is not None and not w_d * T < bound:
            raise InvalidParameter("derivative_filter_hz",
                                   f"derivative_filter_hz = {self.derivative_filter_hz!r} Hz too "
                                   f"high for period {T!r} s ({self.derivative_discretisation}): "
                                   f"need 2*pi*f*period < {bound:g}, i.e. "
                                   f"f < {bound / (2.0 * math.pi * T):.4g} Hz (or 0: no filter)")

        if not self.dff_prewarp_hz < 0.5 / T:
            raise InvalidParameter("dff_prewarp_hz",
                                   f"dff_prewarp_hz = {self.dff_prewarp_hz!r} Hz must be below "
                                   f"Nyquist {0.5 / T:.4g} Hz")
        if not self.watchdog_timeout >= T:
            raise InvalidParameter("watchdog_timeout",
                                   f"watchdog_timeout = {self.watchdog_timeout!r} s must be >= "
                                   f"period {T!r} s")
        return self

    # ------------------------------------------------------------------ mappings
    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> "ControllerParameters":
        """Build and validate from a mapping (e.g. ROS parameters), field name -> value.

        Integers are accepted for float fields. Unknown keys, missing required keys and
        wrong types raise :class:`InvalidParameter` naming the key.
        """
        if not isinstance(d, Mapping):
            raise InvalidParameter("<mapping>", f"expected a mapping, got {type(d).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for key in d:
            if key not in fields:
                raise InvalidParameter(str(key), f"unknown controller parameter {key!r}"
                                       f"{close_match(key, fields)} (not a field of "
                                       "ControllerParameters)")
        for name, f in fields.items():
            if (f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
                    and name not in d):
                raise InvalidParameter(name, f"missing required parameter {name!r}")
        kwargs: Dict[str, Any] = {}
        for key, v in d.items():
            if key == "derivative_filter_hz" and v is None:
                v = 0.0     # null in a parameters file: no derivative filter
            if key in PARAMETER_RANGES:
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    lo, hi, unit, desc = PARAMETER_RANGES[key]
                    raise InvalidParameter(key, f"{key} = {v!r} is not a number "
                                           f"(expected {unit} in [{_fmt(lo)}, {_fmt(hi)}])")
                v = float(v)
            kwargs[key] = v
        return cls(**kwargs).validate()

    def to_mapping(self) -> Dict[str, Any]:
        """All fields as a plain dict (inverse of :meth:`from_mapping`)."""
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> "ControllerParameters":
        """A copy with ``changes`` applied (not validated)."""
        return dataclasses.replace(self, **changes)

    def phase_margin(self) -> Dict[str, float]:
        """:func:`tvc_controller.laws.current_loop_phase_margin` for these parameters."""
        return current_loop_phase_margin(self.k_pi, self.k_ii, self.motor_resistance,
                                         self.motor_inductance, self.current_loop_period)


def paper_controller_values() -> Dict[str, float]:
    """The paper's control gains in SI, keyed as ``tvc_controller`` parameters."""
    return {
        "k_p": paper.si("k_p"), "k_i": paper.si("k_i"), "k_d": paper.si("k_d"),
        "k_pi": paper.si("k_pi"), "k_ii": paper.si("k_ii"),
        "k_f": paper.si("k_f"), "p_f": paper.si("p_f"),
        # the paper's PID gives its stated 5 Hz bandwidth only with the derivative on the
        # error (model report, design_evidence); see README "Open points decided"
        "derivative_on": "error",
        "current_limit": paper.chosen("current_limit"),
        "voltage_limit": paper.chosen("voltage_limit"),
        "stroke_limit": paper.chosen("stroke_limit"),
        "rate_limit": paper.chosen("rate_limit"),
    }
