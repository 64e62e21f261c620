"""The rig's controller, written from the paper (Fig. 4): PID position, PI current, DFF.

Gains are the paper's (``tvc_common.paper``, misprints corrected). What the paper leaves open
is decided here, on the paper's own grounds:

- the PID acts on the resolver position x1 (the resolver is "mounted on the screw"; on an
  engine an independent position is "most likely unavailable"), its derivative on the error;
- the DFF filter is the washout ``I_dff = k_f s / (s + p_f) F_t``, subtracted from the PID
  output. Its zero DC gain keeps the static stiffness; below p_f it feeds back the rate of
  the spring force, i.e. damping across the spring, which cuts the resonant peak without
  touching the 5 Hz position bandwidth. (A low-pass ``k_f p_f / (s + p_f)`` would be a
  static force feedback of 0.22 A/N: it changes the static stiffness, against the stated
  goal.)

How it is implemented is a :class:`ControllerBuild`, because real rigs differ there: the
current loop analog (integrated continuously with the plant by :mod:`.integrate`) or digital
at its own rate; backward- or forward-Euler integrators; the derivative a backward difference,
filtered (first order, backward Euler) or not; anti-windup by conditional integration.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Dict, Optional, Tuple

from tvc_common import paper

INTEGRATORS = ("backward_euler", "forward_euler")
CURRENT_LOOPS = ("analog", "digital")
DERIVATIVE_ON = ("error", "measurement")


@dataclass(frozen=True)
class Gains:
    """The paper's control gains in SI (section "Model Verification", item 1)."""

    k_p: float = paper.si("k_p")
    k_i: float = paper.si("k_i")
    k_d: float = paper.si("k_d")
    k_pi: float = paper.si("k_pi")
    k_ii: float = paper.si("k_ii")
    k_f: float = paper.si("k_f")
    p_f: float = paper.si("p_f")


@dataclass(frozen=True)
class ControllerBuild:
    """How the rig's controller is built (not printed in the paper; rigs differ)."""

    loop_rate: float = 5000.0               # position loop and DFF [Hz]
    current_loop: str = "analog"            # "analog" (transimpedance amplifier) or "digital"
    current_loop_rate: float = 20000.0      # digital current loop [Hz], a multiple of loop_rate
    integrator: str = "backward_euler"      # position (and digital current) integrator
    derivative_on: str = "error"
    derivative_filter: Optional[float] = 1000.0   # first-order cut-off [Hz]; None: none
    dff_discretisation: str = "backward_euler"
    current_limit: float = paper.chosen("current_limit")
    integrator_rail: float = 200.0          # analog PI integrator clamp [V]

    def validate(self) -> "ControllerBuild":
        if self.current_loop not in CURRENT_LOOPS:
            raise ValueError(f"current_loop must be one of {CURRENT_LOOPS}")
        for name in ("integrator", "dff_discretisation"):
            if getattr(self, name) not in INTEGRATORS:
                raise ValueError(f"{name} must be one of {INTEGRATORS}")
        if self.derivative_on not in DERIVATIVE_ON:
            raise ValueError(f"derivative_on must be one of {DERIVATIVE_ON}")
        ratio = self.current_loop_rate / self.loop_rate
        if self.current_loop == "digital" and (ratio < 1 or abs(ratio - round(ratio)) > 1e-9):
            raise ValueError("current_loop_rate must be a whole multiple of loop_rate")
        return self

    @property
    def period(self) -> float:
        return 1.0 / self.loop_rate

    @property
    def current_divisions(self) -> int:
        """Digital current-loop updates per position-loop period (1 for the analog loop)."""
        if self.current_loop == "analog":
            return 1
        return int(round(self.current_loop_rate / self.loop_rate))

    def to_dict(self) -> Dict[str, object]:
        return asdict(self)


def _clip(x: float, lim: float) -> float:
    return x if -lim <= x <= lim else math.copysign(lim, x)


class PositionController:
    """PID position loop with DFF, one update per loop period: ``step -> (I_c, I_dff)``.

    Modes: ``"position"`` (PID on the setpoint) and ``"current"`` (the command is a current;
    an optional weak proportional hold ``hold_gain`` [A/m] keeps the actuator from drifting).
    """

    def __init__(self, gains: Gains, build: ControllerBuild):
        self.g = gains
        self.b = build.validate()
        self.T = build.period
        fc = build.derivative_filter
        self.tau = 0.0 if fc is None else 1.0 / (2.0 * math.pi * fc)
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self.e_prev: Optional[float] = None
        self.d_prev_in = 0.0      # previous derivative input (error or -measurement)
        self.d_state = 0.0
        self.f_prev: Optional[float] = None
        self.dff = 0.0

    def _dff(self, force: float) -> float:
        """Washout k_f s/(s + p_f) on the load-cell force, discretised by
        ``dff_discretisation``."""
        g, T = self.g, self.T
        if self.f_prev is None:
            self.f_prev = force
        df = g.k_f * (force - self.f_prev)
        if self.b.dff_discretisation == "backward_euler":
            self.dff = (self.dff + df) / (1.0 + g.p_f * T)
        else:
            self.dff = self.dff * (1.0 - g.p_f * T) + df
        self.f_prev = force
        return self.dff

    def step(self, mode: str, command: float, x1: float, force: float, dff_on: bool,
             hold_gain: float = 0.0, hold_position: float = 0.0) -> Tuple[float, float]:
        """One loop period: measured x1 [m] and load force [N] -> (I_c, DFF term) [A]."""
        g, T, lim = self.g, self.T, self.b.current_limit
        # the DFF filter runs whenever the load cell is read, so switching it on is smooth
        dff = self._dff(force)
        if mode == "current":
            ic = command + hold_gain * (hold_position - x1)
            if dff_on:
                ic -= dff
            return _clip(ic, lim), (dff if dff_on else 0.0)
        e = command - x1
        d_in = e if self.b.derivative_on == "error" else -x1
        if self.e_prev is None:
            self.e_prev, self.d_prev_in = e, d_in
        if self.tau > 0.0:
            # kd s / (tau s + 1), backward Euler
            self.d_state = (self.tau * self.d_state + g.k_d * (d_in - self.d_prev_in)) / (
                self.tau + T)
        else:
            self.d_state = g.k_d * (d_in - self.d_prev_in) / T
        e_int = e if self.b.integrator == "backward_euler" else self.e_prev
        new_integral = self.integral + g.k_i * T * e_int
        pid = g.k_p * e + new_integral + self.d_state
        ic = pid - dff if dff_on else pid
        clipped = _clip(ic, lim)
        # conditional integration: no integrating further into the limit
        if clipped == ic or (ic > 0) != (e_int > 0):
            self.integral = new_integral
        self.e_prev, self.d_prev_in = e, d_in
        return clipped, (dff if dff_on else 0.0)


class AnalogCurrentLoop:
    """The paper's analog PI current loop, V = k_pi (I_c - I) + x_i, x_i' = k_ii (I_c - I).

    Its integrator is a state of the continuous-time integration; it is clamped at the
    amplifier's rail (``integrator_rail``), as an op-amp integrator saturates.
    """

    def __init__(self, gains: Gains, build: ControllerBuild):
        self.k_pi, self.k_ii = gains.k_pi, gains.k_ii
        self.rail = build.integrator_rail

    def voltage(self, ic: float, current: float, xi: float) -> float:
        return self.k_pi * (ic - current) + xi

    def integrator_rate(self, ic: float, current: float, xi: float) -> float:
        r = self.k_ii * (ic - current)
        if (xi >= self.rail and r > 0.0) or (xi <= -self.rail and r < 0.0):
            return 0.0
        return r

    def closed_around(self, plant_rhs, i_current: int, i_integrator: int):
        """The plant's right-hand side ``(t, w, V, F_d)`` with this loop closed around it:
        ``(t, w, I_c, F_d) -> w'``, the loop's integrator appended to the plant's state.

        :meth:`voltage` and :meth:`integrator_rate` written out inline: this is called four
        times per RK4 step.
        """
        k_pi, k_ii, rail = self.k_pi, self.k_ii, self.rail

        def rhs(t: float, w, ic: float, fd: float):
            e = ic - w[i_current]
            xi = w[i_integrator]
            d = plant_rhs(t, w, k_pi * e + xi, fd)
            r = k_ii * e
            if (xi >= rail and r > 0.0) or (xi <= -rail and r < 0.0):
                r = 0.0
            d.append(r)
            return d

        return rhs


class DigitalCurrentLoop:
    """The PI current loop as a digital controller at ``current_loop_rate``; V held between."""

    def __init__(self, gains: Gains, build: ControllerBuild):
        self.k_pi, self.k_ii = gains.k_pi, gains.k_ii
        self.T = 1.0 / build.current_loop_rate
        self.rail = build.integrator_rail
        self.backward = build.integrator == "backward_euler"
        self.reset()

    def reset(self) -> None:
        self.xi = 0.0
        self.e_prev = 0.0

    def step(self, ic: float, current: float) -> float:
        e = ic - current
        xi = self.xi + self.k_ii * self.T * (e if self.backward else self.e_prev)
        self.xi = _clip(xi, self.rail)
        self.e_prev = e
        return self.k_pi * e + self.xi
