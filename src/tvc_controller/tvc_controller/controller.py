"""The TVC-EMA controller of paper Fig. 4: one deterministic step per control period.

Signal flow in position mode (all SI, REP 103; ``F_t`` positive in compression)::

    x_req --refuse non-finite--> clip(+/-stroke_limit) --rate limit--> x_c (position_command)
    PID(x_c - x_fb)                      x_fb = x1 (resolver) or x2 (string pot), option
      - G_f(s) F_t          (DFF, if enabled; G_f = k_f s/(s+p_f) by default)
      -> clip(+/-current_limit)          (the PID is told the clamp: anti-windup)
      = I_c (current_command)
    PI(I_c - I) -> clip(+/-voltage_limit) = V (voltage)

With the current loop in the drive (``current_loop: analog``, or digital at its own
``current_loop_rate``) the last line is not run here: the output carries ``drive=True`` and
``I_c`` for the plant's drive, whose law :meth:`Controller.make_drive` gives.

In current mode ``I_c = clip(setpoint.current)`` and only the PI loop runs (the PID, DFF and
rate limiter are held at reset). In off mode the voltage is 0 and every law is reset.

The controller talks to the rig only through :class:`ControllerInputs` and
:class:`ControllerOutput`; it never reads a clock, draws a random number or imports ROS.
The caller steps it once per ``params.period`` and owns the watchdog
(``params.watchdog_timeout``).

Faults (``ControllerOutput.fault``, ``""`` if none; several joined with ``"; "``)
---------------------------------------------------------------------------------
* ``"setpoint refused: position nan"`` (or ``current``, ``mode``): a non-finite or invalid
  setpoint is refused and the last valid one kept (on entering a mode, the "last valid"
  position is where the actuator is, the "last valid" current is the last current command).
* ``"non-finite actuator_position"`` (``motor_current``, ``load_force``,
  ``pendulum_position``): a sensor the active mode needs is not finite. The output is 0 V,
  no law is stepped (integrators hold), no mode change takes effect; the fault is not
  latched - the next step with good inputs continues from the held state. Sensors the mode
  does not use are not checked (``pendulum_position`` defaults to NaN).
* ``"internal non-finite: ..."``: arithmetic overflowed inside a law (absurd but finite
  inputs). 0 V, the controller drops to OFF with every law reset, and the next step
  re-enters the requested mode from rest.

Mode switching (bumpless enough)
--------------------------------
Switching resets the laws that start acting and leaves those already acting alone:

* into POSITION: the rate limiter and the held position start at the fed-back position
  (clipped to the stroke), so the position error starts at zero; the DFF filter starts in
  its steady state for the present load (zero output for the high-pass); the PID's
  derivative memory is the present measurement (no kick) and its integral is preloaded with
  the last current command (plus the DFF steady-state term) so the current command
  continues from where current mode left it. The PI loop keeps running if it was (from
  CURRENT), and starts from zero if coming from OFF.
* into CURRENT: PID, DFF and rate limiter are reset and held; the PI loop keeps running if
  coming from POSITION. The current command then jumps to the requested current - that jump
  is the request.
* into OFF: everything is reset.

Switching the DFF on within position mode (``Setpoint.dff_enabled``) likewise starts the
filter in its steady state for the present load, so the high-pass term starts at zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import List, Optional

from .laws import PID, AnalogPICurrent, DFFFilter, NonFiniteInput, PICurrent, RateLimiter, clip
from .parameters import ControllerParameters

__all__ = ["Mode", "ControllerInputs", "Setpoint", "ControllerOutput", "Controller"]


class Mode(str, Enum):
    """Controller mode."""

    POSITION = "position"
    CURRENT = "current"
    OFF = "off"


@dataclass(frozen=True)
class ControllerInputs:
    """Measurements for one step.

    Attributes
    ----------
    actuator_position : float
        x1, resolver on the screw, m (positive = extension).
    motor_current : float
        Measured motor current, A.
    load_force : float
        Load-cell (transmitted) force F_t, N, positive in compression.
    pendulum_position : float
        x2, string potentiometer, m; NaN when not available.
    """

    actuator_position: float
    motor_current: float
    load_force: float = 0.0
    pendulum_position: float = float("nan")


@dataclass(frozen=True)
class Setpoint:
    """What is requested for this step.

    Attributes
    ----------
    mode : Mode
        Also accepted: the mode's string value.
    position : float
        Requested position, m (position mode).
    current : float
        Requested current, A (current mode).
    dff_enabled : bool or None
        Override of ``params.dff_enabled``; None keeps the parameter.
    hold_gain : float
        Current mode only, A/m: a weak proportional hold of the position the actuator had on
        entering current mode, added to the requested current. A current sweep (the
        resonance experiment) otherwise drifts into the end stops on any current-sensor
        offset; a hold far below the resonance leaves the force/current response there
        untouched, and the recorded ``current_command`` includes it.
    """

    mode: Mode
    position: float = 0.0
    current: float = 0.0
    dff_enabled: Optional[bool] = None
    hold_gain: float = 0.0


@dataclass(frozen=True)
class ControllerOutput:
    """Result of one step.

    Attributes
    ----------
    voltage : float
        Motor voltage to apply over the next period, V, within ``+/-voltage_limit``.
    current_command : float
        I_c, A, within ``+/-current_limit`` (0 in OFF and on a sensor fault).
    position_command : float
        Rate-limited position command x_c, m, within ``+/-stroke_limit`` (0 outside
        position mode).
    dff_term : float
        The DFF current subtracted from the PID output, A (0 when disabled).
    mode : Mode
        The mode the controller is in after the step.
    fault : str
        ``""`` or a short reason (see the module docstring).
    drive : bool
        True when the current loop is in the drive
        (:attr:`~tvc_controller.parameters.ControllerParameters.current_loop_in_drive`) and
        the drive is to regulate ``current_command``: ``voltage`` is then NaN (the drive
        makes it). False in OFF and on faults: the drive is disabled, 0 V.
    """

    voltage: float
    current_command: float
    position_command: float
    dff_term: float
    mode: Mode
    fault: str = ""
    drive: bool = False


def _finite_or_none(value: object) -> Optional[float]:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


class Controller:
    """PID position + DFF + PI current controller (paper Fig. 4), stepped once per period.

    Parameters
    ----------
    params : ControllerParameters
        Validated here (:class:`tvc_controller.parameters.InvalidParameter` if invalid).
    """

    def __init__(self, params: ControllerParameters):
        self._p = params.validate()
        p = self._p
        self._pid = PID(p.k_p, p.k_i, p.k_d, p.period, p.derivative_filter_hz, p.derivative_on,
                        integrator=p.integrator,
                        derivative_discretisation=p.derivative_discretisation)
        self._pi = PICurrent(p.k_pi, p.k_ii, p.period, p.voltage_limit,
                             integrator=p.integrator, integrator_rail=p.integrator_rail)
        self._in_drive = p.current_loop_in_drive
        self._dff = DFFFilter(p.k_f, p.p_f, p.period, p.dff_form, p.dff_prewarp_hz,
                              discretisation=p.dff_discretisation)
        self._rate = RateLimiter(p.rate_limit, p.period)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to OFF with every law reset."""
        self._pid.reset()
        self._pi.reset()
        self._dff.reset()
        self._rate.reset()
        self._mode = Mode.OFF
        self._dff_active = False
        self._held_position = 0.0
        self._held_current = 0.0
        self._hold_reference = 0.0
        self._last_current_command = 0.0

    @property
    def params(self) -> ControllerParameters:
        """The (validated) parameters."""
        return self._p

    @property
    def mode(self) -> Mode:
        """Current mode."""
        return self._mode

    @property
    def pid(self) -> PID:
        """The position law (read its state; do not step it)."""
        return self._pid

    @property
    def current_loop(self) -> PICurrent:
        """The current law (read its state; do not step it)."""
        return self._pi

    def make_drive(self):
        """A fresh current-loop law for the plant's drive, or None if this controller runs
        the loop itself.

        Returns
        -------
        AnalogPICurrent or PICurrent or None
            Analog: the continuous PI (:class:`~tvc_controller.laws.AnalogPICurrent`);
            digital at its own rate: :class:`~tvc_controller.laws.PICurrent` at that period.
            The plant steps it (:meth:`tvc_plant_sim.simulator.PlantSimulator.step_drive`).
        """
        p = self._p
        if not self._in_drive:
            return None
        if p.current_loop == "analog":
            return AnalogPICurrent(p.k_pi, p.k_ii, p.voltage_limit, p.integrator_rail,
                                   p.current_loop_rate)
        return PICurrent(p.k_pi, p.k_ii, p.current_loop_period, p.voltage_limit,
                         integrator=p.integrator, integrator_rail=p.integrator_rail)

    @property
    def dff(self) -> DFFFilter:
        """The DFF filter (read its state; do not step it)."""
        return self._dff

    # ------------------------------------------------------------------ helpers
    def _feedback_name(self) -> str:
        return ("actuator_position" if self._p.position_feedback == "actuator"
                else "pendulum_position")

    def _off_output(self, fault: str) -> ControllerOutput:
        return ControllerOutput(0.0, 0.0, 0.0, 0.0, Mode.OFF, fault)

    def _enter_off(self) -> None:
        self.reset()

    def _enter(self, mode: Mode, inputs: ControllerInputs, dff_on: bool) -> None:
        prev = self._mode
        p = self._p
        if mode is Mode.POSITION:
            y = float(getattr(inputs, self._feedback_name()))
            y0 = clip(y, -p.stroke_limit, p.stroke_limit)
            self._rate.reset(y0)
            self._held_position = y0
            self._dff.reset(float(inputs.load_force) if dff_on else 0.0)
            self._dff_active = dff_on
            preload = self._last_current_command + (self._dff.output if dff_on else 0.0)
            self._pid.reset(measurement=y, reference=y0, integral=preload)
            if prev is Mode.OFF:
                self._pi.reset()
        elif mode is Mode.CURRENT:
            self._pid.reset()
            self._dff.reset()
            self._rate.reset()
            self._dff_active = False
            self._held_current = self._last_current_command
            self._hold_reference = float(inputs.actuator_position) \
                if _finite_or_none(inputs.actuator_position) is not None else 0.0
            if prev is Mode.OFF:
                self._pi.reset()
        self._mode = mode

    # ------------------------------------------------------------------ step
    def step(self, inputs: ControllerInputs, setpoint: Setpoint) -> ControllerOutput:
        """One control period: measurements and request -> voltage and diagnostics.

        Never raises for bad numbers: non-finite setpoints are refused and non-finite
        sensors give 0 V, both reported in ``fault``.
        """
        p = self._p
        faults: List[str] = []

        try:
            mode = Mode(setpoint.mode)
        except (ValueError, TypeError):
            faults.append(f"setpoint refused: mode {setpoint.mode!r}")
            mode = self._mode
        dff_req = getattr(setpoint, "dff_enabled", None)
        dff_on = p.dff_enabled if dff_req is None else bool(dff_req)

        if mode is Mode.OFF:
            if self._mode is not Mode.OFF:
                self._enter_off()
            return self._off_output("; ".join(faults))

        # Sensors this mode needs; nothing is stepped if one is bad.
        # a drive regulating the current senses it itself
        needed = [] if self._in_drive else [("motor_current", inputs.motor_current)]
        hold = _finite_or_none(getattr(setpoint, "hold_gain", 0.0)) or 0.0
        if mode is Mode.CURRENT and hold > 0.0:
            needed.append(("actuator_position", inputs.actuator_position))
        if mode is Mode.POSITION:
            name = self._feedback_name()
            needed.append((name, getattr(inputs, name)))
            if dff_on:
                needed.append(("load_force", inputs.load_force))
        for name, value in needed:
            if _finite_or_none(value) is None:
                faults.insert(0, f"non-finite {name}")
                held = self._rate.output if self._mode is Mode.POSITION else 0.0
                return ControllerOutput(0.0, 0.0, held, 0.0, self._mode, "; ".join(faults))

        if mode is not self._mode:
            self._enter(mode, inputs, dff_on)

        try:
            if mode is Mode.POSITION:
                req = _finite_or_none(setpoint.position)
                if req is None:
                    faults.append(f"setpoint refused: position {setpoint.position!r}")
                else:
                    self._held_position = clip(req, -p.stroke_limit, p.stroke_limit)
                x_c = self._rate.step(self._held_position)
                y = float(getattr(inputs, self._feedback_name()))
                if dff_on:
                    force = float(inputs.load_force)
                    if not self._dff_active:
                        self._dff.reset(force)
                        self._dff_active = True
                    dff = self._dff.step(force)
                else:
                    self._dff_active = False
                    dff = 0.0
                lim = p.current_limit
                u = self._pid.step(x_c, y, dff - lim, dff + lim)
                i_c = clip(u - dff, -lim, lim)
            else:  # CURRENT
                req = _finite_or_none(setpoint.current)
                if req is None:
                    faults.append(f"setpoint refused: current {setpoint.current!r}")
                else:
                    self._held_current = clip(req, -p.current_limit, p.current_limit)
                i_c = self._held_current
                x_c = 0.0
                if hold > 0.0:
                    x_c = self._hold_reference
                    i_c = clip(i_c + hold * (x_c - float(inputs.actuator_position)),
                               -p.current_limit, p.current_limit)
                dff = 0.0
            if self._in_drive:
                self._last_current_command = i_c
                return ControllerOutput(math.nan, i_c, x_c, dff, mode, "; ".join(faults),
                                        drive=True)
            v = self._pi.step(i_c, float(inputs.motor_current))
        except (NonFiniteInput, OverflowError) as exc:
            # Finite but absurd inputs overflowed inside a law: drop to OFF (all laws reset);
            # the next step re-enters the requested mode from rest.
            self._enter_off()
            faults.insert(0, f"internal non-finite: {exc}")
            return self._off_output("; ".join(faults))

        self._last_current_command = i_c
        return ControllerOutput(v, i_c, x_c, dff, mode, "; ".join(faults))
