"""The plant stepper: one :meth:`PlantSimulator.step` shared by the in-process simulation and
the plant node.

Each control period ``T`` is split into ``n`` equal sub-steps. Over a sub-step the inputs (motor
voltage, hammer force, nonlinear-element forces) are held, and the linear part is advanced with
its exact zero-order-hold discretisation ``x+ = Ad x + Bd u``. With every nonlinear effect off
one sub-step is exact for piecewise-constant voltage; the sub-step count grows only while an
element needs its stiffness resolved (``omega h <= 0.2``), e.g. a gear in its backlash gap or
the nut at its end stop. Deterministic: sensor noise is drawn from one seeded generator.

With the current loop in the drive (an analog PI, or a digital one at its own rate) the
controller hands over a current command instead of a voltage and :meth:`PlantSimulator.
step_drive` integrates the drive's law with the plant; the law itself is the controller's
(:mod:`tvc_controller.laws`), passed in, so the plant does not import the controller.

Drive limits (what the plant enforces whatever arrives, as a real drive does)
----------------------------------------------------------------------------
All in two functions, applied at one place each: :func:`drive_input` at the start of
:meth:`PlantSimulator.step` and :meth:`~PlantSimulator.step_drive` (the command the drive
accepts), :func:`current_fold_back` after every sub-step's state update (the drive's current
limit). A compiled copy of the stepper must call the same two.

* A non-finite command (NaN, inf) is garbage: the drive outputs 0 V for that period (its safe
  state; its current limit still acts, so a motor braked at speed stays within it) and the
  simulator counts it in ``rejected_commands``. A finite command is clipped to
  ``+-voltage_limit``.
* ``drive_current_limit`` acts inside the drive on every sub-step, cycle by cycle as a PWM
  drive's current limit does: where the sub-step's voltage would end it with ``|I|`` above
  the limit, the drive folds its voltage back to the value that ends the sub-step at the limit
  exactly (the linear part is affine in the held voltage, so that value is one division),
  itself within ``+-voltage_limit``. Over a sub-step much shorter than the motor's L/R the
  current is monotone, so it stays within the limit between the ends too. Only a limit the
  voltage rail cannot reach (back-emf above the rail) lets ``|I|`` exceed it.
* The actuator's hard stops are the ``hard_stop`` element (:mod:`tvc_plant_sim.nonlinear`),
  acting on the state whatever the drive does.

Inside the limits nothing is changed (the clip and the fold-back return their input itself),
so a trace that stays inside them is bit-identical to one computed without limits.

Sensors: every channel is ``quantise(true + offset + noise)`` with its datasheet fields
(:data:`tvc_plant_sim.parameters.SENSOR_FIELDS`); the logged voltage channel, which the
controller publishes, is :meth:`PlantSimulator.measured_voltage` of the voltage in-process.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Deque, Dict, List, Optional, Tuple

import numpy as np
from scipy.linalg import expm

from tvc_plant_sim.nonlinear import CubicStiffness, Element, build_elements
from tvc_plant_sim.parameters import PlantParameters, hammer_force_at_actuator
from tvc_plant_sim.structure import Structure, build_structure

#: omega * h at most this for an element that needs resolving.
_OMEGA_H_MAX = 0.2
_MAX_SUBSTEPS = 256


@dataclass(frozen=True)
class Measurement:
    """What the rig's sensors report at ``t`` (the foundation's signal table, SI).

    ``nan`` marks a sensor the rig does not have (the rigid rig has no load cell or
    string potentiometer).
    """

    t: float
    step: int
    actuator_position: float     # x1, resolver on the screw [m]
    actuator_velocity: float     # v1 [m/s]
    pendulum_position: float     # x2, string potentiometer at arm d1 [m]
    motor_current: float         # I [A]
    load_force: float            # Ft, positive in compression [N]
    hammer_force: float          # Fh at arm d2 [N]
    motor_voltage: float         # V applied over the step that ended at t (its mean) [V]
    loop_current: float = math.nan   # the current the controller sees [A]: motor_current,
    #                                  without the offset unless current_offset_in_loop


def quantise(value: float, step: float) -> float:
    """``value`` rounded to the nearest multiple of ``step`` (a sensor's resolution); ``step``
    0 leaves it alone."""
    return step * math.floor(value / step + 0.5) if step > 0 else value


def zoh_discretise(A: np.ndarray, B: np.ndarray, h: float) -> Tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation via the block matrix exponential (Van Loan)."""
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A * h
    M[:n, n:] = B * h
    E = expm(M)
    return E[:n, :n], E[:n, n:]


def drive_input(command: float, limit: float) -> Tuple[float, bool]:
    """The command the drive accepts: ``(value, rejected)``. Non-finite: ``(0.0, True)``, the
    safe state; else clipped to ``+-limit`` (the value itself when inside)."""
    if not math.isfinite(command):
        return 0.0, True
    return max(-limit, min(limit, float(command))), False


def current_fold_back(x_new: np.ndarray, v: float, b_v: np.ndarray, ci: int,
                      current_limit: float, voltage_limit: float) -> Tuple[np.ndarray, float]:
    """The drive's current limit on one sub-step: ``(state, voltage applied)``.

    ``x_new`` is the state at the sub-step's end under voltage ``v`` and ``b_v`` the column of
    the discretised input matrix for the voltage (the end state is ``x_new + b_v dv`` under
    ``v + dv``). If ``|I|`` at the end exceeds ``current_limit`` the voltage is folded back to
    the one that ends it at the limit, clipped to ``+-voltage_limit``; otherwise ``x_new`` and
    ``v`` are returned unchanged (the same objects)."""
    i = x_new[ci]
    if not abs(i) > current_limit:
        return x_new, v
    target = math.copysign(current_limit, i)
    v_f = max(-voltage_limit, min(voltage_limit, v + (target - i) / b_v[ci]))
    return x_new + b_v * (v_f - v), v_f


#: Discretisations shared by every simulator of the same linear part and sub-step (a
#: re-simulation of the same model, the diagnosis's many, pays the matrix exponential once).
_SHARED_ZOH: Dict[Tuple, Tuple[np.ndarray, np.ndarray]] = {}
_SHARED_ZOH_MAX = 256


def shared_zoh(A: np.ndarray, B: np.ndarray, h: float) -> Tuple[np.ndarray, np.ndarray]:
    """:func:`zoh_discretise`, remembered for the same ``A``, ``B`` and ``h`` (read-only
    arrays: they are shared)."""
    key = (A.shape, B.shape, A.tobytes(), B.tobytes(), float(h))
    hit = _SHARED_ZOH.get(key)
    if hit is None:
        if len(_SHARED_ZOH) >= _SHARED_ZOH_MAX:
            _SHARED_ZOH.clear()
        hit = tuple(np.array(m) for m in zoh_discretise(A, B, h))
        for m in hit:
            m.flags.writeable = False
        _SHARED_ZOH[key] = hit
    return hit


class HammerPulse:
    """A half-sine impulse-hammer force, as a real hammer's contact pulse [N]."""

    def __init__(self, t0: float, peak: float, duration: float):
        self.t0, self.peak, self.duration = t0, peak, duration

    @property
    def area(self) -> float:
        """Impulse [N s] of the half sine: 2 peak duration / pi."""
        return 2.0 * self.peak * self.duration / math.pi

    def force(self, t: float) -> float:
        """Hammer force at time ``t`` [N] (0 outside the pulse)."""
        tau = t - self.t0
        if 0.0 <= tau <= self.duration:
            return self.peak * math.sin(math.pi * tau / self.duration)
        return 0.0


class PlantSimulator:
    """The rig: structure + nonlinear elements + sensors, advanced one period per step.

    Parameters
    ----------
    params : PlantParameters
        The rig; validated here.
    period : float
        Control period T [s]: the time one :meth:`step` advances.
    """

    def __init__(self, params: PlantParameters, period: float):
        params.validate()
        if not (period > 0 and math.isfinite(period)):
            raise ValueError(f"period={period!r}: must be a positive number of seconds")
        self.params = params
        self.period = float(period)
        self.structure: Structure = build_structure(params)
        self._A, self._B = self.structure.state_space()
        self._disc: Dict[int, Tuple[np.ndarray, np.ndarray]] = {}
        self.elements: List[Element] = build_elements(params, self.structure)
        self._mount = next((e for e in self.elements if e.name == "mount_backlash"), None)
        self._cubic = next((e for e in self.elements if isinstance(e, CubicStiffness)), None)
        self._fixed_substeps = int(params.substeps)
        self._check_discretisation()
        self.reset()

    # ------------------------------------------------------------------ public
    def reset(self, state: Optional[np.ndarray] = None) -> Measurement:
        """Back to t = 0 at ``state`` (default: rest), noise re-seeded; the sensors there."""
        s = self.structure
        self.x = np.zeros(s.n_states) if state is None else np.array(state, dtype=float)
        self.t = 0.0
        self.step_index = 0
        self.rng = np.random.default_rng(self.params.seed)
        self._hammers: List[HammerPulse] = []
        self._voltage = 0.0
        self.rejected_commands = 0       # non-finite commands, given the safe state (0 V)
        self.current_limited = 0         # sub-steps on which the drive's current limit acted
        n_delay = int(round(self.params.actuation_delay / self.period))
        self._v_queue: Deque[float] = deque([0.0] * n_delay)
        n_sdelay = int(round(self.params.sensor_delay / self.period))
        self._force_queue: Deque[float] = deque()
        self._n_sensor_delay = n_sdelay
        for el in self.elements:
            if hasattr(el, "stuck"):
                el.stuck = False
        self.last = self._measure(0.0)
        return self.last

    def strike(self, peak: float, duration: float = 2.0e-3,
               t0: Optional[float] = None) -> HammerPulse:
        """Schedule an impulse-hammer blow (half sine of ``peak`` N) starting at ``t0``."""
        if not (math.isfinite(peak) and duration > 0):
            raise ValueError(f"hammer peak={peak!r}, duration={duration!r}: must be finite, > 0")
        pulse = HammerPulse(self.t if t0 is None else t0, peak, duration)
        self._hammers.append(pulse)
        return pulse

    def hammer_force(self, t: float) -> float:
        """Sum of the scheduled hammer blows' forces at time ``t`` [N]."""
        return sum(h.force(t) for h in self._hammers)

    def step(self, voltage: float) -> Measurement:
        """Apply ``voltage`` over one period and return the sensors at the end of it."""
        p = self.params
        v, rejected = drive_input(voltage, p.voltage_limit)     # module docstring: limits
        self.rejected_commands += rejected
        if self._v_queue:
            self._v_queue.append(v)
            v = self._v_queue.popleft()
        self._voltage = v
        n = self._substeps()
        Ad, Bd = self._discretisation(n)
        h = self.period / n
        s = self.structure
        u = np.zeros(s.n_inputs)
        x = self.x
        ci, i_lim, b_v = s.current_index, p.drive_current_limit, Bd[:, 0]
        v_sum = 0.0
        folded = False
        for k in range(n):
            t_mid = self.t + (k + 0.5) * h
            u[0] = v
            u[1] = hammer_force_at_actuator(self.hammer_force(t_mid), p.d1, p.d2) \
                if s.pendulum_body is not None else 0.0
            f = u[2:]
            f[:] = 0.0
            for el in self.elements:
                el.forces(x, f, self._net_force_fn(x, u))
            x_new = Ad @ x + Bd @ u
            x_new, v_k = current_fold_back(x_new, v, b_v, ci, i_lim, p.voltage_limit)
            if v_k is not v:
                folded = True
                self.current_limited += 1
            v_sum += v_k
            for el in self.elements:
                el.after_substep(x, x_new)
            x = x_new
        if folded:
            self._voltage = v_sum / n
        self.x = x
        self.step_index += 1
        self.t = self.step_index * self.period
        self._hammers = [hp for hp in self._hammers if hp.t0 + hp.duration > self.t]
        self.last = self._measure(self.t)
        return self.last

    def step_drive(self, current_command: float, drive) -> Measurement:
        """Advance one period with the current loop in the drive, regulating
        ``current_command`` [A]; return the sensors at the end of the period.

        ``drive`` is the drive's current-loop law (the controller's, e.g.
        :class:`tvc_controller.laws.AnalogPICurrent` or a :class:`~tvc_controller.laws.PICurrent`
        at its own period; the plant does not import the controller, it only needs):

        * ``continuous`` True (analog): ``unclamped_voltage(I_c, I)``, ``voltage_limit``,
          ``integral``, ``set_integral(v)``, ``integrate_clamped(I_c, I, h)``,
          ``closed_loop_matrices(A, B, current_index)``, ``substeps(period)``. Between the
          clamps the loop is closed around the linear part and the sub-step is its exact
          zero-order hold with ``I_c`` held; clamped, the voltage is constant and the open-loop
          hold is exact; the switch between the two is resolved to a sub-step.
        * ``continuous`` False (digital at its own rate): ``period`` (a whole fraction of the
          control period) and ``step(I_c, I) -> V``, called at its instants, ``V`` held.

        The drive senses the true current (a logged channel's offset and noise are not in
        its loop). ``actuation_delay`` delays the current command. ``motor_voltage`` of the
        result is the mean applied voltage over the period's sub-steps.
        """
        p = self.params
        # the drive's command input (module docstring: limits): garbage gives 0 A, and it
        # regulates no more than its own current limit
        ic, rejected = drive_input(current_command, p.drive_current_limit)
        self.rejected_commands += rejected
        if self._v_queue:
            self._v_queue.append(ic)
            ic = self._v_queue.popleft()
        s = self.structure
        continuous = bool(drive.continuous)
        n = self._substeps()
        if continuous:
            n = max(n, int(drive.substeps(self.period)))
            per_update = 0
        else:
            div = self.period / float(drive.period)
            if div < 1.0 - 1e-9 or abs(div - round(div)) > 1e-6:
                raise ValueError(f"drive period {drive.period!r} s: must divide the control "
                                 f"period {self.period!r} s a whole number of times")
            div = int(round(div))
            n = div * math.ceil(n / div)
            per_update = n // div
        Ad, Bd = self._discretisation(n)
        if continuous:
            key, (Ac_d, Bc_d) = self._analog_discretisation(drive, n)
        h = self.period / n
        ci = s.current_index
        if continuous and not self.elements and not self._hammer_in(self.t, self.t + self.period):
            done = self._analog_period(ic, drive, n, key)
            if done is not None:
                return done
        u = np.zeros(s.n_inputs)
        x = self.x
        v_sum = 0.0
        v_held = 0.0
        plant_lim = p.voltage_limit
        i_lim, b_v = p.drive_current_limit, Bd[:, 0]
        for k in range(n):
            t_mid = self.t + (k + 0.5) * h
            u[1] = hammer_force_at_actuator(self.hammer_force(t_mid), p.d1, p.d2) \
                if s.pendulum_body is not None else 0.0
            linear = False
            if continuous:
                lim = min(plant_lim, drive.voltage_limit)
                v_un = drive.unclamped_voltage(ic, x[ci])
                linear = abs(v_un) <= lim
                u[0] = v_un if linear else math.copysign(lim, v_un)
            else:
                if k % per_update == 0:
                    v_held = max(-plant_lim, min(plant_lim, drive.step(ic, x[ci])))
                u[0] = v_held
            f = u[2:]
            f[:] = 0.0
            for el in self.elements:
                el.forces(x, f, self._net_force_fn(x, u))
            x_new = None
            if linear:
                u_c = u.copy()
                u_c[0] = ic
                z = Ac_d @ np.append(x, drive.integral) + Bc_d @ u_c
                if abs(z[ci]) <= i_lim:
                    x_new = z[:-1]
                    drive.set_integral(float(z[-1]))
                # else the drive's current limit overrides its loop on this sub-step: open
                # loop at the loop's voltage, folded back below
            if x_new is None:
                x_new = Ad @ x + Bd @ u
                if continuous:
                    drive.integrate_clamped(ic, x[ci], h)
                x_new, v_k = current_fold_back(x_new, u[0], b_v, ci, i_lim, plant_lim)
                if v_k != u[0]:
                    self.current_limited += 1
                    u[0] = v_k
            for el in self.elements:
                el.after_substep(x, x_new)
            x = x_new
            v_sum += u[0]
        self.x = x
        self._voltage = v_sum / n
        self.step_index += 1
        self.t = self.step_index * self.period
        self._hammers = [hp for hp in self._hammers if hp.t0 + hp.duration > self.t]
        self.last = self._measure(self.t)
        return self.last

    def _analog_discretisation(self, drive, n: int):
        """``(key, (Ac_d, Bc_d))``: the zero-order hold of the plant with the analog loop
        closed around it (:meth:`AnalogPICurrent.closed_loop_matrices`) at ``n`` sub-steps
        a period (cached under ``key``)."""
        key = ("analog", n, drive.k_pi, drive.k_ii)
        if key not in self._disc:
            A_c, B_c = drive.closed_loop_matrices(self._A, self._B, self.structure.current_index)
            self._disc[key] = shared_zoh(A_c, B_c, self.period / n)
        return key, self._disc[key]

    def _hammer_in(self, t0: float, t1: float) -> bool:
        """Whether a scheduled blow acts anywhere in ``[t0, t1]``."""
        return any(hp.t0 < t1 and hp.t0 + hp.duration > t0 for hp in self._hammers)

    def _analog_period(self, ic: float, drive, n: int, key) -> Optional[Measurement]:
        """One period of the linear plant under an analog current loop in one step, when it
        stays between the clamps: the same result as ``n`` exact sub-steps (each sub-step's
        start voltage and end integrator checked against the clamps by precomputed
        matrices, as the sub-step loop checks them), in two matrix products instead of
        ``n`` rounds. None where a clamp or the rail is reached: the sub-steps decide then."""
        A_n, b_n, M_z, M_i, bound, z, i_rows = self._analog_period_matrices(drive, n, key)
        z[:-1] = self.x
        z[-1] = drive.integral
        w = M_z @ z + M_i * ic
        if not (np.abs(w) <= bound).all():
            return None
        if i_rows is not None and not (np.abs(i_rows[0] @ z + i_rows[1] * ic)
                                       <= self.params.drive_current_limit).all():
            return None
        z_new = A_n @ z + b_n * ic
        drive.set_integral(float(z_new[-1]))
        self.x = z_new[:-1]
        self._voltage = float(w[:n].sum()) / n
        self.step_index += 1
        self.t = self.step_index * self.period
        self._hammers = [hp for hp in self._hammers if hp.t0 + hp.duration > self.t]
        self.last = self._measure(self.t)
        return self.last

    def _analog_period_matrices(self, drive, n: int, key):
        """The matrices of :meth:`_analog_period` (cached): ``(A_n, b_n, M_z, M_i, bound,
        z, i_rows)``, the state and integrator after ``n`` exact sub-steps and the rows that
        give each sub-step's start voltage and end integrator, with their bounds, and the
        rows of each sub-step's end current (None without a drive current limit)."""
        fkey = ("analog-period", drive.voltage_limit, drive.integrator_rail) + key
        fast = self._disc.get(fkey)
        if fast is None:
            lim = min(self.params.voltage_limit, drive.voltage_limit)
            Ac_d, Bc_d = self._disc[key]
            m = Ac_d.shape[0]
            ci = self.structure.current_index
            # the state at each sub-step's start (k = 0..n-1) and end (1..n), for u = e0 I_c
            Ak = [np.eye(m)]
            bk = [np.zeros(m)]
            for _ in range(n):
                Ak.append(Ac_d @ Ak[-1])
                bk.append(Ac_d @ bk[-1] + Bc_d[:, 0])
            # the unclamped voltage k_pi (I_c - I) + x_i at each start, as rows on z and I_c
            cv = np.zeros(m)
            cv[ci] = -drive.k_pi
            cv[m - 1] = 1.0
            # rows: the n start voltages, then the n end integrators; their bounds
            M_z = np.array([cv @ Ak[k] for k in range(n)] + [Ak[k][m - 1]
                                                            for k in range(1, n + 1)])
            M_i = np.array([cv @ bk[k] + drive.k_pi for k in range(n)] + [bk[k][m - 1]
                                                                         for k in range(1, n + 1)])
            bound = np.r_[np.full(n, lim), np.full(n, drive.integrator_rail)]
            # the drive's current limit: the current at each sub-step's end (only when it is
            # finite, so that a run without it computes exactly what it did before)
            i_rows = None
            if math.isfinite(self.params.drive_current_limit):
                i_rows = (np.array([Ak[k][ci] for k in range(1, n + 1)]),
                          np.array([bk[k][ci] for k in range(1, n + 1)]))
            fast = (Ak[n], bk[n], M_z, M_i, bound, np.zeros(m), i_rows)
            self._disc[fkey] = fast
        return fast

    # ------------------------------------------------------------------ truth
    def true_load_force(self, x: Optional[np.ndarray] = None) -> float:
        """Force through the spring path (load cell, before sensor effects)."""
        x = self.x if x is None else x
        s = self.structure
        if s.spring is None:
            return 0.0 if s.pendulum_body is not None else math.nan
        c = s.connections[s.spring]
        if self._mount is not None:
            force = self._mount.transmitted(x)
        else:
            force = c.stiffness * (x[2 * c.a] - x[2 * c.b]) + c.damping * (
                x[2 * c.a + 1] - x[2 * c.b + 1])
        if self._cubic is not None:
            force += self._cubic.k3 * (x[2 * c.a] - x[2 * c.b]) ** 3
        return force

    def true_signals(self) -> Dict[str, float]:
        """The state without sensor effects: x1, v1, x_motor, I, Ft (and x2, v2) in SI."""
        s = self.structure
        x = self.x
        out = {"x1": x[2 * s.screw_body], "v1": x[2 * s.screw_body + 1],
               "x_motor": x[2 * s.motor_body], "I": x[s.current_index],
               "Ft": self.true_load_force(x)}
        if s.pendulum_body is not None:
            out["x2"] = x[2 * s.pendulum_body]
            out["v2"] = x[2 * s.pendulum_body + 1]
        return out

    # ------------------------------------------------------------------ internals
    def _net_force_fn(self, x: np.ndarray, u: np.ndarray):
        A, B = self._A, self._B
        structure = self.structure

        def net_force(body: int, f: np.ndarray) -> float:
            row = 2 * body + 1
            # u's body forces are f (a view); the element asking has not added its own yet
            return structure.bodies[body].mass * float(A[row] @ x + B[row] @ u)

        return net_force

    def _substeps(self) -> int:
        if self._fixed_substeps:
            return self._fixed_substeps
        omega = max((el.stiffness(self.x) for el in self.elements), default=0.0)
        n = 1 if omega == 0.0 else math.ceil(omega * self.period / _OMEGA_H_MAX)
        if any(el.name == "coulomb_friction" for el in self.elements):
            n = max(n, 4)   # the stick test needs the reversal resolved within a period
        return max(1, min(_MAX_SUBSTEPS, n))

    def _discretisation(self, n: int) -> Tuple[np.ndarray, np.ndarray]:
        if n not in self._disc:
            self._disc[n] = shared_zoh(self._A, self._B, self.period / n)
        return self._disc[n]

    def _check_discretisation(self) -> None:
        # The linear part is exact at any step, but an element resolved explicitly needs
        # omega h small; refuse a fixed sub-step count that cannot resolve it.
        if self._fixed_substeps:
            omega = max((getattr(el, "_omega", 0.0) for el in self.elements), default=0.0)
            h = self.period / self._fixed_substeps
            if omega * h > 1.0:
                raise ValueError(
                    f"substeps={self._fixed_substeps}: sub-step {h:.3g} s cannot resolve an "
                    f"element at {omega:.3g} rad/s (needs omega*h <= 1); raise substeps or use 0")

    def measured_voltage(self, voltage: float) -> float:
        """``voltage`` as the logged voltage channel reports it (``voltage_noise``,
        ``voltage_offset``, ``voltage_resolution``; unchanged when they are 0)."""
        p = self.params
        v = float(voltage) + p.voltage_offset
        if p.voltage_noise:
            v += p.voltage_noise * self.rng.standard_normal()
        return quantise(v, p.voltage_resolution)

    def _measure(self, t: float) -> Measurement:
        # Each channel: quantise(true + offset + noise) with its datasheet (SENSOR_FIELDS).
        # The noise draws keep their historical order (current, string pot, load cell), the
        # newer channels after them, so a file without the new fields gives the same samples.
        p = self.params
        s = self.structure
        x = self.x
        rng = self.rng
        x1 = x[2 * s.screw_body] + p.resolver_offset
        current_true = x[s.current_index]
        current = current_true + p.current_offset
        noise_i = 0.0
        if p.current_noise:
            noise_i = p.current_noise * rng.standard_normal()
            current += noise_i
        loop_current = current if p.current_offset_in_loop else current_true + noise_i
        current = quantise(current, p.current_resolution)
        loop_current = quantise(loop_current, p.current_resolution)
        if s.pendulum_body is not None:
            x2 = x[2 * s.pendulum_body] + p.position_offset
            if p.position_noise:
                x2 += p.position_noise * rng.standard_normal()
            x2 = quantise(x2, p.position_resolution)
        else:
            x2 = math.nan
        force = self.true_load_force(x)
        if s.spring is not None or s.pendulum_body is not None:
            force += p.force_offset
            if p.load_noise:
                force += p.load_noise * rng.standard_normal()
            force = quantise(force, p.load_resolution)
        if self._n_sensor_delay:
            self._force_queue.append(force)
            force = self._force_queue.popleft() if len(self._force_queue) > self._n_sensor_delay \
                else 0.0
        if p.resolver_noise:
            x1 += p.resolver_noise * rng.standard_normal()
        if p.resolver_bits:
            x1 = quantise(x1, p.screw_lead / (1 << int(p.resolver_bits)))
        hammer = self.hammer_force(t) + p.hammer_offset
        if p.hammer_noise:
            hammer += p.hammer_noise * rng.standard_normal()
        hammer = quantise(hammer, p.hammer_resolution)
        return Measurement(t=t, step=self.step_index, actuator_position=x1,
                           actuator_velocity=x[2 * s.screw_body + 1], pendulum_position=x2,
                           motor_current=current, load_force=force,
                           hammer_force=hammer, motor_voltage=self._voltage,
                           loop_current=loop_current)
