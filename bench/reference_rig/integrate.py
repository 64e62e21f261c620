"""The rig in closed loop: sampled controller, continuous plant, fixed-step RK4.

Every control period T is integrated in ``substeps`` classical Runge-Kutta (RK4) steps of
h = T / substeps (at least ten) on the whole continuous state: the plant, and with the analog
current loop also its PI integrator, so the analog loop acts continuously. A digital current
loop updates ``current_divisions`` times per period and holds its voltage in between.

Two paths compute the same RK4 steps:

- the generic path calls the right-hand side four times per step (any effect, hammer blows);
- the linear fast path, for periods where the state equations are linear and no blow acts,
  applies the RK4 step's own matrix ``R(hM) = I + hM + (hM)^2/2 + (hM)^3/6 + (hM)^4/24`` of
  the system augmented with its held inputs. That is what RK4 computes for a linear system,
  term by term: the same truncation error (not the exact zero-order hold), found equal to
  the generic path to rounding by the tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from .commands import Blow, hammer_force
from .controller import (
    AnalogCurrentLoop,
    ControllerBuild,
    DigitalCurrentLoop,
    Gains,
    PositionController,
)
from .model import RigModel

MIN_SUBSTEPS = 10


def rk4(f: Callable, t0: float, w: List[float], h: float, n: int) -> List[float]:
    """``n`` classical RK4 steps of ``w' = f(t, w)`` from ``t0``."""
    hh, h6 = 0.5 * h, h / 6.0
    for i in range(n):
        t = t0 + i * h
        k1 = f(t, w)
        k2 = f(t + hh, [a + hh * b for a, b in zip(w, k1)])
        k3 = f(t + hh, [a + hh * b for a, b in zip(w, k2)])
        k4 = f(t + h, [a + h * b for a, b in zip(w, k3)])
        w = [a + h6 * (b1 + 2.0 * (b2 + b3) + b4)
             for a, b1, b2, b3, b4 in zip(w, k1, k2, k3, k4)]
    return w


def rk4_matrix(A: np.ndarray, B: np.ndarray, h: float) -> np.ndarray:
    """One RK4 step of ``w' = A w + B u`` with ``u`` held, as a matrix on ``[w; u]``."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    hM = h * M
    R = np.eye(n + m)
    term = np.eye(n + m)
    for k in range(1, 5):
        term = term @ hM / k
        R = R + term
    return R


def rk4_powers(g: Callable, n_state: int, h: float, n: int) -> List[np.ndarray]:
    """``[R^0, R^1, ..., R^n]``: RK4 step matrices on ``[w; held input; F_d]`` of the linear
    right-hand side ``g(t, w, held, F_d)``, its ``A`` and ``B`` read off ``g`` column by
    column (exact up to rounding for a linear ``g``)."""
    zero = [0.0] * n_state
    A = np.column_stack([g(0.0, [1.0 if i == j else 0.0 for i in range(n_state)], 0.0, 0.0)
                         for j in range(n_state)])
    B = np.column_stack([g(0.0, zero, 1.0, 0.0), g(0.0, zero, 0.0, 1.0)])
    R1 = rk4_matrix(A, B, h)
    powers = [np.eye(n_state + 2), R1]
    for _ in range(n - 1):
        powers.append(powers[-1] @ R1)
    return powers


def _advance(w: List[float], t0: float, h: float, n: int, stops: Sequence[int], f: Callable,
             powers: Optional[List[np.ndarray]], held: float, snaps: Dict[int, List[float]],
             snap_base: int) -> List[float]:
    """``n`` RK4 steps from ``t0`` with the input held, by the matrices when ``powers`` is
    given, else by :func:`rk4`; the state after ``stop`` steps kept as
    ``snaps[snap_base + stop]`` for each of ``stops``."""
    done = 0
    for stop in list(stops) + [n]:
        if powers is not None:
            w = list((powers[stop - done] @ np.array(w + [held, 0.0]))[:-2])
        else:
            w = rk4(f, t0 + done * h, w, h, stop - done)
        done = stop
        if stop < n:
            snaps[snap_base + stop] = list(w)
    return w


@dataclass
class LoopRun:
    """One closed-loop run at the loop rate, plus states at requested sub-instants."""

    model: RigModel
    gains: Gains
    build: ControllerBuild
    period: float
    substeps: int
    t: np.ndarray                       # loop instants k T [s]
    states: np.ndarray                  # (n, n_state): state at each loop instant
    readings: Dict[str, np.ndarray]     # the loop's sensor readings at its instants
    current_command: np.ndarray         # I_c computed at t_k [A]
    dff_term: np.ndarray                # DFF current subtracted [A]
    setpoint: np.ndarray                # position setpoint used (or hold position) [m]
    command: np.ndarray                 # the command value at t_k (setpoint or current)
    voltage: np.ndarray                 # applied voltage just after t_k [V]
    digital_voltage: Optional[np.ndarray]   # digital current loop: held V per update
    snapshots: Dict[int, List[float]] = field(default_factory=dict)   # substep -> state
    fast_intervals: int = 0

    @property
    def h(self) -> float:
        return self.period / self.substeps

    def voltage_at(self, substep: int, state: Sequence[float]) -> float:
        """Applied voltage at a sub-instant (analog: from the state; digital: held)."""
        k = substep // self.substeps
        if self.digital_voltage is None:
            loop = AnalogCurrentLoop(self.gains, self.build)
            ic = float(self.current_command[k])
            return self.model.applied_voltage(
                loop.voltage(ic, state[self.model.index["I"]], state[self.model.n]))
        div = self.build.current_divisions
        j = (substep % self.substeps) // (self.substeps // div)
        return self.model.applied_voltage(float(self.digital_voltage[k * div + j]))


def _blow_windows(blows: Sequence[Blow]):
    return [(b.t, b.t + b.width) for b in blows]


def simulate(model: RigModel, gains: Gains, build: ControllerBuild, command, duration: float,
             sensors, *, blows: Sequence[Blow] = (), dff_on: bool = False,
             initial_x2: float = 0.0, substeps: int = MIN_SUBSTEPS,
             snapshot_substeps: Sequence[int] = (), fast: bool = True) -> LoopRun:
    """Run the closed loop for ``duration`` s; loop samples at 0, T, ..., duration.

    ``sensors`` is a :class:`.sensors.LoopSensors` for this run (the loop's readings).
    ``snapshot_substeps`` are global substep indices (multiples of h) where the state is
    kept besides the loop instants (for a logger off the loop's grid). ``fast=False`` forces
    the generic RK4 path everywhere (tests).

    Each period: read the sensors at t_k, run the position loop (and DFF), then integrate to
    t_k + T, the digital current loop updating at its own instants in between. This function
    is longer than most on purpose: that order of events is the sampled-data loop, and it
    reads top to bottom in one place.
    """
    build = build.validate()
    if substeps < MIN_SUBSTEPS:
        raise ValueError(f"substeps must be >= {MIN_SUBSTEPS} (integration at >= 10x the "
                         "control rate)")
    div = build.current_divisions
    if substeps % div:
        raise ValueError(f"substeps ({substeps}) must be a multiple of the current-loop "
                         f"divisions ({div})")
    T = build.period
    h = T / substeps
    sub_per_hold = substeps // div
    n_loop = int(round(duration / T)) + 1
    analog = build.current_loop == "analog"
    pos = PositionController(gains, build)
    aloop = AnalogCurrentLoop(gains, build)
    dloop = DigitalCurrentLoop(gains, build)
    p = model.params
    rhs = model.derivatives
    n_plant = model.n
    iI = model.index["I"]
    i1, i2 = model.index["x1"], model.index["x2"]
    windows = _blow_windows(blows)
    d_over = p.d2 / p.d1
    held = [0.0]    # I_c (analog) or V (digital), held over an interval

    # (t, w, held input, F_d) -> w': the held input is I_c (analog loop) or V (digital)
    g = aloop.closed_around(rhs, iI, n_plant) if analog else rhs

    if blows:
        def f(t, w):
            return g(t, w, held[0], hammer_force(blows, t) * d_over)
    else:
        def f(t, w):
            return g(t, w, held[0], 0.0)

    linear = fast and model.is_linear
    nw = n_plant + (1 if analog else 0)
    # linear away from the integrator's rail clamp (half the rail: far from reach in a period)
    powers = rk4_powers(g, nw, h, sub_per_hold) if linear else None
    rail = 0.5 * build.integrator_rail

    w = model.initial_state(initial_x2) + ([0.0] if analog else [])
    snaps: Dict[int, List[float]] = {}
    want: Dict[int, List[int]] = {}
    for s in snapshot_substeps:
        s = int(s)
        if s % substeps:
            want.setdefault(s // substeps, []).append(s % substeps)
    states = np.empty((n_loop, len(w)))
    x1m_l, v1m_l, im_l, ftm_l, x2m_l = [], [], [], [], []
    ic_l, dff_l, sp_l, cmd_l, v_l = [], [], [], [], []
    dv_l: List[float] = []
    hold_gain = float(getattr(command, "hold_gain", 0.0))
    fast_intervals = 0
    for k in range(n_loop):
        t = k * T
        states[k] = w
        ft = model.load_force(w)
        x1m, v1m, im, ftm, x2m = sensors.read(k, w[i1], w[i2], w[iI], ft)
        cmd = command.value(t)
        ic, dff = pos.step(command.mode, cmd, x1m, ftm, dff_on, hold_gain, 0.0)
        x1m_l.append(x1m); v1m_l.append(v1m); im_l.append(im); ftm_l.append(ftm)  # noqa: E702
        x2m_l.append(x2m); ic_l.append(ic); dff_l.append(dff); cmd_l.append(cmd)  # noqa: E702
        sp_l.append(cmd if command.mode == "position" else 0.0)
        if analog:
            v_l.append(model.applied_voltage(aloop.voltage(ic, w[iI], w[n_plant])))
        if k == n_loop - 1:
            if not analog:
                v = dloop.step(ic, im)
                dv_l.append(v)
                v_l.append(model.applied_voltage(v))
            break
        t_next = t + T
        quiet = not any(a < t_next and b > t for a, b in windows)
        offsets = sorted(want.get(k, ()))
        for j in range(div):
            if analog:
                held[0] = ic
            else:
                i_meas = im if j == 0 else sensors.current_between(k, j, w[iI])
                v = dloop.step(ic, i_meas)
                held[0] = v
                dv_l.append(v)
                if j == 0:
                    v_l.append(model.applied_voltage(v))
            base = j * sub_per_hold
            stops = [o - base for o in offsets if base < o < base + sub_per_hold]
            use_fast = linear and quiet and (not analog or abs(w[n_plant]) < rail)
            w = _advance(w, t + base * h, h, sub_per_hold, stops, f,
                         powers if use_fast else None, held[0], snaps, k * substeps + base)
            fast_intervals += use_fast
    digital = None if analog else np.asarray(dv_l)
    return LoopRun(model=model, gains=gains, build=build, period=T, substeps=substeps,
                   t=np.arange(n_loop) * T, states=states,
                   readings={"actuator_position": np.asarray(x1m_l),
                             "actuator_velocity": np.asarray(v1m_l),
                             "motor_current": np.asarray(im_l),
                             "load_force": np.asarray(ftm_l),
                             "pendulum_position": np.asarray(x2m_l)},
                   current_command=np.asarray(ic_l), dff_term=np.asarray(dff_l),
                   setpoint=np.asarray(sp_l), command=np.asarray(cmd_l),
                   voltage=np.asarray(v_l), digital_voltage=digital, snapshots=snaps,
                   fast_intervals=fast_intervals)
