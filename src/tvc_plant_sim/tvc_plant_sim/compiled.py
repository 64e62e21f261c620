"""The plant's step compiled (numba): :meth:`PlantSimulator.step`'s sub-steps, the
nonlinear elements, the hammer pulses and the sensors, on flat float arrays.

The same arithmetic as :mod:`tvc_plant_sim.simulator` and :mod:`tvc_plant_sim.nonlinear`,
operation for operation; only the matrix-vector products sum in their own order, so a
compiled run matches the Python one to round-off. Nothing is derived twice: :func:`pack_plant`
takes the discretisations, the elements and the sub-step counts from a
:class:`~tvc_plant_sim.simulator.PlantSimulator`. The sensors' noise is drawn beforehand from
the simulator's seeded generator, in the order the Python path draws it
(:func:`draws_per_measurement`), so both see the same samples.

A drive's current loop (analog or digital) is the controller's law: its period loop is put
together where both are known (:mod:`tvc_estimator.model.closed_loop_compiled`), from the
pieces here (:func:`element_forces`, :func:`after_substep`, :func:`advance`,
:func:`finish_period`).

Element table: one row per element, ``[type, a, b, p0, p1, p2, p3, p4]``, types
``BACKLASH`` (a, b, k, c, half width), ``CUBIC`` (a, b, k3), ``HARD_STOP`` (body, -, limit, k,
c), ``STICK_SLIP`` (body, -, Coulomb, static, stick velocity, asymmetry) and
``ASYMMETRIC_VISCOUS`` (body, -, a b1), evaluated in the Python list's order.
"""

from __future__ import annotations

import math
from typing import Dict, Optional

import numpy as np
from numba import njit

from tvc_plant_sim import nonlinear as nl
from tvc_plant_sim.simulator import PlantSimulator

BACKLASH, CUBIC, HARD_STOP, STICK_SLIP, ASYMMETRIC_VISCOUS = 1, 2, 3, 4, 5

# plant parameters (a float vector; indices and flags stored as floats) ----------------
(Q_PERIOD, Q_VLIM, Q_D1, Q_D2, Q_PEND, Q_SCREW, Q_MOTOR, Q_CI, Q_SPRING, Q_SPRING_A,
 Q_SPRING_B, Q_SPRING_K, Q_SPRING_C, Q_MOUNT, Q_CUBIC, Q_RES_OFF, Q_CUR_NOISE, Q_CUR_OFF,
 Q_CUR_RES, Q_CUR_IN_LOOP, Q_POS_NOISE, Q_POS_OFF, Q_POS_RES, Q_LOAD_NOISE, Q_FORCE_OFF,
 Q_LOAD_RES, Q_RES_NOISE, Q_RES_QUANTUM, Q_HAM_NOISE, Q_HAM_OFF, Q_HAM_RES, Q_V_NOISE,
 Q_V_OFF, Q_V_RES, Q_N_VDELAY, Q_N_SDELAY, Q_STOP_BODY, Q_STOP_LIMIT, Q_ILIM) = range(39)
N_Q = 39
# plant state besides x ---------------------------------------------------------------
R_T, R_STEP, R_VOLTAGE, R_DRAW, R_N_MEAS = range(5)
N_R = 5
# a measurement -------------------------------------------------------------------------
(M_T, M_STEP, M_X1, M_V1, M_X2, M_I, M_F, M_FH, M_V, M_LOOP_I) = range(10)
N_M = 10


def draws_per_measurement(sim: PlantSimulator) -> int:
    """How many normal draws one :meth:`PlantSimulator._measure` takes (fixed by the
    parameters: a channel with noise draws once per measurement)."""
    p, s = sim.params, sim.structure
    return (bool(p.current_noise) + (s.pendulum_body is not None and bool(p.position_noise))
            + ((s.spring is not None or s.pendulum_body is not None) and bool(p.load_noise))
            + bool(p.resolver_noise) + bool(p.hammer_noise))


def element_table(sim: PlantSimulator) -> Optional[np.ndarray]:
    """The simulator's elements as rows of the element table; None if one is of a kind this
    module does not know (the caller then keeps to the Python path)."""
    rows = []
    for el in sim.elements:
        r = np.zeros(8)
        kind = type(el)
        if kind is nl.Backlash:
            r[:7] = (BACKLASH, el.a, el.b, el.k, el.c, el.half, 0.0)
        elif kind is nl.CubicStiffness:
            r[:6] = (CUBIC, el.a, el.b, el.k3, 0.0, 0.0)
        elif kind is nl.HardStop:
            r[:6] = (HARD_STOP, el.body, 0, el.limit, el.k, el.c)
        elif kind is nl.StickSlipFriction:
            r[:7] = (STICK_SLIP, el.body, 0, el.coulomb, el.static, el.v_stick, el.asymmetry)
        elif kind is nl.AsymmetricViscous:
            r[:4] = (ASYMMETRIC_VISCOUS, el.body, 0, el.extra)
        else:
            return None
        rows.append(r)
    return np.array(rows).reshape(len(rows), 8)


def substep_counts(sim: PlantSimulator) -> np.ndarray:
    """The sub-step counts :meth:`PlantSimulator._substeps` gives away from the hard stop
    and near it (the only state-dependent stiffness), as ``[far, near]``."""
    x_saved = sim.x
    try:
        sim.x = np.zeros_like(x_saved)
        far = sim._substeps()
        near = far
        stop = next((el for el in sim.elements if isinstance(el, nl.HardStop)), None)
        if stop is not None:
            sim.x = np.zeros_like(x_saved)
            sim.x[2 * stop.body] = stop.limit
            near = sim._substeps()
    finally:
        sim.x = x_saved
    return np.array([far, near], dtype=np.int64)


def discretisations(sim: PlantSimulator, counts) -> np.ndarray:
    """The zero-order-hold ``[Ad | Bd]`` per sub-step count, stacked: shape
    ``(len(counts), n_states, n_states + n_inputs)``."""
    return np.stack([np.hstack(sim._discretisation(int(n))) for n in counts])


def pack_plant(sim: PlantSimulator, n_samples: int) -> Optional[Dict[str, np.ndarray]]:
    """Everything the compiled step needs of ``sim`` (fresh, at its initial state) for a run
    of ``n_samples`` measurements; None where it cannot be compiled."""
    table = element_table(sim)
    if table is None:
        return None
    p, s = sim.params, sim.structure
    q = np.zeros(N_Q)
    q[Q_PERIOD] = sim.period
    q[Q_VLIM] = p.voltage_limit
    q[Q_ILIM] = p.drive_current_limit       # inf: no fold-back ever (|I| > inf is false)
    q[Q_D1], q[Q_D2] = p.d1, p.d2
    q[Q_PEND] = -1 if s.pendulum_body is None else s.pendulum_body
    q[Q_SCREW], q[Q_MOTOR], q[Q_CI] = s.screw_body, s.motor_body, s.current_index
    q[Q_SPRING] = s.spring is not None
    if s.spring is not None:
        c = s.connections[s.spring]
        q[Q_SPRING_A], q[Q_SPRING_B], q[Q_SPRING_K], q[Q_SPRING_C] = c.a, c.b, c.stiffness, \
            c.damping
    q[Q_MOUNT] = next((i for i, el in enumerate(sim.elements) if el is sim._mount), -1)
    q[Q_CUBIC] = next((i for i, el in enumerate(sim.elements) if el is sim._cubic), -1)
    q[Q_RES_OFF] = p.resolver_offset
    q[Q_CUR_NOISE], q[Q_CUR_OFF], q[Q_CUR_RES] = p.current_noise, p.current_offset, \
        p.current_resolution
    q[Q_CUR_IN_LOOP] = bool(p.current_offset_in_loop)
    q[Q_POS_NOISE], q[Q_POS_OFF], q[Q_POS_RES] = p.position_noise, p.position_offset, \
        p.position_resolution
    q[Q_LOAD_NOISE], q[Q_FORCE_OFF], q[Q_LOAD_RES] = p.load_noise, p.force_offset, \
        p.load_resolution
    q[Q_RES_NOISE] = p.resolver_noise
    q[Q_RES_QUANTUM] = p.screw_lead / (1 << int(p.resolver_bits)) if p.resolver_bits else 0.0
    q[Q_HAM_NOISE], q[Q_HAM_OFF], q[Q_HAM_RES] = p.hammer_noise, p.hammer_offset, \
        p.hammer_resolution
    q[Q_V_NOISE], q[Q_V_OFF], q[Q_V_RES] = p.voltage_noise, p.voltage_offset, \
        p.voltage_resolution
    q[Q_N_VDELAY] = len(sim._v_queue)
    q[Q_N_SDELAY] = sim._n_sensor_delay
    stop = next((el for el in sim.elements if isinstance(el, nl.HardStop)), None)
    q[Q_STOP_BODY] = -1 if stop is None else stop.body
    q[Q_STOP_LIMIT] = math.inf if stop is None else stop.limit
    counts = substep_counts(sim)
    n_draws = n_samples * (draws_per_measurement(sim) + bool(p.voltage_noise))
    draws = np.random.default_rng(p.seed).standard_normal(n_draws)
    hammers = np.array([[h.t0, h.peak, h.duration] for h in sim._hammers],
                       dtype=float).reshape(-1, 3)
    r = np.zeros(N_R)
    r[R_T] = sim.t
    return {"q": q, "elements": table, "A": sim._A.copy(), "B": sim._B.copy(),
            "masses": np.array([b.mass for b in s.bodies]), "counts": counts,
            "disc": discretisations(sim, counts), "draws": draws, "hammers": hammers,
            "hammer_active": np.ones(len(hammers)), "stuck": np.zeros(len(table)),
            "x": np.array(sim.x, dtype=float), "r": r,
            "vhist": np.zeros(max(n_samples, 1)), "fhist": np.zeros(max(n_samples, 1))}


# ------------------------------------------------------------------------------------
# the pieces of a sub-step
# ------------------------------------------------------------------------------------

@njit(cache=True, _nrt=False, inline="always")
def quantise(value, step):
    """:func:`tvc_plant_sim.simulator.quantise` (finite ``value`` where ``step`` > 0)."""
    return step * math.floor(value / step + 0.5) if step > 0 else value


@njit(cache=True, _nrt=False, inline="always")
def hammer_force(hammers, active, t):
    """:meth:`PlantSimulator.hammer_force`: the sum of the scheduled half sines at ``t``."""
    total = 0.0
    for j in range(hammers.shape[0]):
        if active[j] != 0.0:
            tau = t - hammers[j, 0]
            if 0.0 <= tau <= hammers[j, 2]:
                total += hammers[j, 1] * math.sin(math.pi * tau / hammers[j, 2])
            else:
                total += 0.0
    return total


@njit(cache=True, _nrt=False, inline="always")
def hammer_in(hammers, active, t0, t1):
    """:meth:`PlantSimulator._hammer_in`: whether a blow acts anywhere in ``[t0, t1]``."""
    for j in range(hammers.shape[0]):
        if active[j] != 0.0 and hammers[j, 0] < t1 and hammers[j, 0] + hammers[j, 2] > t0:
            return True
    return False


@njit(cache=True, _nrt=False, inline="always")
def _dead_zone(x, half):
    if x > half:
        return x - half
    if x < -half:
        return x + half
    return 0.0


@njit(cache=True, _nrt=False, inline="always")
def _transmitted(elements, e, x):
    a = int(elements[e, 1])
    b = int(elements[e, 2])
    d = x[2 * a] - x[2 * b]
    if abs(d) <= elements[e, 5]:
        return 0.0
    dv = x[2 * a + 1] - x[2 * b + 1]
    return elements[e, 3] * _dead_zone(d, elements[e, 5]) + elements[e, 4] * dv


@njit(cache=True, _nrt=False, inline="always")
def _level(force, direction, asym):
    return force * (1.0 + math.copysign(asym, direction)) if asym != 0.0 else force


@njit(cache=True, _nrt=False, inline="always")
def element_forces(elements, stuck, x, u, A, B, masses):
    """Every element's forces into ``u[2:]`` (zeroed first), in order (friction last: its
    stick test sees everything else), as the elements' ``forces()`` do."""
    for j in range(2, u.size):
        u[j] = 0.0
    for e in range(elements.shape[0]):
        kind = int(elements[e, 0])
        a = int(elements[e, 1])
        if kind == BACKLASH:
            b = int(elements[e, 2])
            d = x[2 * a] - x[2 * b]
            dv = x[2 * a + 1] - x[2 * b + 1]
            correction = (elements[e, 3] * d + elements[e, 4] * dv) - _transmitted(elements, e, x)
            u[2 + a] += correction
            u[2 + b] -= correction
        elif kind == CUBIC:
            b = int(elements[e, 2])
            d = x[2 * a] - x[2 * b]
            force = elements[e, 3] * math.pow(d, 3.0)
            u[2 + a] -= force
            u[2 + b] += force
        elif kind == HARD_STOP:
            pos = x[2 * a]
            vel = x[2 * a + 1]
            over = _dead_zone(pos, elements[e, 3])
            if over != 0.0:
                force = elements[e, 4] * over + elements[e, 5] * vel
                if over > 0:
                    force = 0.0 if 0.0 > force else force
                else:
                    force = 0.0 if 0.0 < force else force
                u[2 + a] -= force
        elif kind == STICK_SLIP:
            v = x[2 * a + 1]
            coulomb, static = elements[e, 3], elements[e, 4]
            v_stick, asym = elements[e, 5], elements[e, 6]
            if abs(v) >= v_stick:
                stuck[e] = 0.0
                u[2 + a] -= math.copysign(_level(coulomb, v, asym), v)
                continue
            r = 2 * a + 1
            ax = 0.0
            for j in range(x.size):
                ax += A[r, j] * x[j]
            bu = 0.0
            for j in range(u.size):
                bu += B[r, j] * u[j]
            other = masses[a] * (ax + bu)
            if abs(other) <= _level(static, other, asym):
                stuck[e] = 1.0
                u[2 + a] -= other
            else:
                stuck[e] = 0.0
                u[2 + a] -= math.copysign(_level(coulomb, other, asym), other)
        elif kind == ASYMMETRIC_VISCOUS:
            u[2 + a] -= elements[e, 3] * abs(x[2 * a + 1])


@njit(cache=True, _nrt=False, inline="always")
def after_substep(elements, stuck, x0, x1):
    """The elements' ``after_substep``: a stuck body's velocity, or one that changed sign
    while sliding, is held at zero."""
    for e in range(elements.shape[0]):
        if int(elements[e, 0]) == STICK_SLIP:
            i = 2 * int(elements[e, 1]) + 1
            if stuck[e] != 0.0 or (x0[i] * x1[i] < 0.0 and abs(x0[i]) >= elements[e, 5]):
                x1[i] = 0.0


@njit(cache=True, _nrt=False, inline="always")
def advance(M, v, x, u, x_new):
    """``x_new = Ad x + Bd u`` with ``M[v] = [Ad | Bd]``."""
    n = x.size
    for i in range(n):
        ax = 0.0
        for j in range(n):
            ax += M[v, i, j] * x[j]
        bu = 0.0
        for j in range(u.size):
            bu += M[v, i, n + j] * u[j]
        x_new[i] = ax + bu


@njit(cache=True, _nrt=False, inline="always")
def substep_variant(q, x):
    """0 away from the hard stop, 1 near it (beyond 90 % of its limit)."""
    b = int(q[Q_STOP_BODY])
    return 1 if b >= 0 and abs(x[2 * b]) > 0.9 * q[Q_STOP_LIMIT] else 0


@njit(cache=True, _nrt=False, inline="always")
def true_load_force(q, elements, x):
    """:meth:`PlantSimulator.true_load_force`."""
    if q[Q_SPRING] == 0.0:
        return 0.0 if q[Q_PEND] >= 0 else math.nan
    a = int(q[Q_SPRING_A])
    b = int(q[Q_SPRING_B])
    mount = int(q[Q_MOUNT])
    if mount >= 0:
        force = _transmitted(elements, mount, x)
    else:
        force = q[Q_SPRING_K] * (x[2 * a] - x[2 * b]) + q[Q_SPRING_C] * (
            x[2 * a + 1] - x[2 * b + 1])
    cubic = int(q[Q_CUBIC])
    if cubic >= 0:
        force += elements[cubic, 3] * math.pow(x[2 * a] - x[2 * b], 3.0)
    return force


@njit(cache=True, _nrt=False, inline="always")
def _draw(r, draws):
    k = int(r[R_DRAW])
    r[R_DRAW] = k + 1
    return draws[k]


@njit(cache=True, _nrt=False, inline="always")
def measure(q, elements, x, r, draws, fhist, hammers, active, m):
    """:meth:`PlantSimulator._measure` at ``r[R_T]`` into ``m`` (``M_*``); False where the
    Python path raises (a non-finite value to quantise)."""
    t = r[R_T]
    pend = int(q[Q_PEND])
    x1 = x[2 * int(q[Q_SCREW])] + q[Q_RES_OFF]
    current_true = x[int(q[Q_CI])]
    current = current_true + q[Q_CUR_OFF]
    noise_i = 0.0
    if q[Q_CUR_NOISE] != 0.0:
        noise_i = q[Q_CUR_NOISE] * _draw(r, draws)
        current += noise_i
    loop_current = current if q[Q_CUR_IN_LOOP] != 0.0 else current_true + noise_i
    ok = True
    if q[Q_CUR_RES] > 0 and not (math.isfinite(current) and math.isfinite(loop_current)):
        ok = False
    current = quantise(current, q[Q_CUR_RES])
    loop_current = quantise(loop_current, q[Q_CUR_RES])
    if pend >= 0:
        x2 = x[2 * pend] + q[Q_POS_OFF]
        if q[Q_POS_NOISE] != 0.0:
            x2 += q[Q_POS_NOISE] * _draw(r, draws)
        if q[Q_POS_RES] > 0 and not math.isfinite(x2):
            ok = False
        x2 = quantise(x2, q[Q_POS_RES])
    else:
        x2 = math.nan
    force = true_load_force(q, elements, x)
    if q[Q_SPRING] != 0.0 or pend >= 0:
        force += q[Q_FORCE_OFF]
        if q[Q_LOAD_NOISE] != 0.0:
            force += q[Q_LOAD_NOISE] * _draw(r, draws)
        if q[Q_LOAD_RES] > 0 and not math.isfinite(force):
            ok = False
        force = quantise(force, q[Q_LOAD_RES])
    nd = int(q[Q_N_SDELAY])
    j = int(r[R_N_MEAS])
    r[R_N_MEAS] = j + 1
    if nd:
        fhist[j] = force
        force = fhist[j - nd] if j >= nd else 0.0
    if q[Q_RES_NOISE] != 0.0:
        x1 += q[Q_RES_NOISE] * _draw(r, draws)
    if q[Q_RES_QUANTUM] > 0:
        if not math.isfinite(x1):
            ok = False
        x1 = quantise(x1, q[Q_RES_QUANTUM])
    hammer = hammer_force(hammers, active, t) + q[Q_HAM_OFF]
    if q[Q_HAM_NOISE] != 0.0:
        hammer += q[Q_HAM_NOISE] * _draw(r, draws)
    if q[Q_HAM_RES] > 0 and not math.isfinite(hammer):
        ok = False
    hammer = quantise(hammer, q[Q_HAM_RES])
    m[M_T] = t
    m[M_STEP] = r[R_STEP]
    m[M_X1] = x1
    m[M_V1] = x[2 * int(q[Q_SCREW]) + 1]
    m[M_X2] = x2
    m[M_I] = current
    m[M_F] = force
    m[M_FH] = hammer
    m[M_V] = r[R_VOLTAGE]
    m[M_LOOP_I] = loop_current
    return ok


@njit(cache=True, _nrt=False, inline="always")
def measured_voltage(q, r, draws, voltage):
    """:meth:`PlantSimulator.measured_voltage`; NaN where the Python path raises."""
    v = voltage + q[Q_V_OFF]
    if q[Q_V_NOISE] != 0.0:
        v += q[Q_V_NOISE] * _draw(r, draws)
    if q[Q_V_RES] > 0 and not math.isfinite(v):
        return math.nan
    return quantise(v, q[Q_V_RES])


@njit(cache=True, _nrt=False, inline="always")
def delayed(q, r, vhist, value):
    """The actuation delay's queue: ``value`` in, the one ``actuation_delay`` ago out (0
    before)."""
    nd = int(q[Q_N_VDELAY])
    if nd == 0:
        return value
    j = int(r[R_STEP])
    vhist[j] = value
    return vhist[j - nd] if j >= nd else 0.0


@njit(cache=True, _nrt=False, inline="always")
def hammer_input(q, hammers, active, t):
    """The hammer's force at the actuator's arm at ``t`` (eq. 10): 0 without a pendulum."""
    if q[Q_PEND] < 0:
        return 0.0
    return hammer_force(hammers, active, t) * q[Q_D2] / q[Q_D1]


@njit(cache=True, _nrt=False, inline="always")
def finish_period(q, elements, x, r, draws, fhist, hammers, active, m):
    """The end of a period: step count and time on, blows that are over dropped, the
    sensors read into ``m``."""
    r[R_STEP] += 1
    r[R_T] = r[R_STEP] * q[Q_PERIOD]
    for j in range(hammers.shape[0]):
        if active[j] != 0.0 and not (hammers[j, 0] + hammers[j, 2] > r[R_T]):
            active[j] = 0.0
    return measure(q, elements, x, r, draws, fhist, hammers, active, m)


@njit(cache=True, _nrt=False, inline="always")
def current_fold_back(M, variant, x_new, v, ci, current_limit, voltage_limit):
    """:func:`tvc_plant_sim.simulator.current_fold_back` in place on ``x_new`` (``M[variant]``
    = ``[Ad | Bd]``, the voltage's column the first of ``Bd``): the voltage applied, and
    whether the limit acted."""
    i = x_new[ci]
    if not abs(i) > current_limit:
        return v, False
    n = x_new.size
    target = math.copysign(current_limit, i)
    w = v + (target - i) / M[variant, ci, n]
    w = w if w < voltage_limit else voltage_limit
    v_f = w if w > -voltage_limit else -voltage_limit
    for j in range(n):
        x_new[j] = x_new[j] + M[variant, j, n] * (v_f - v)
    return v_f, True


@njit(cache=True, _nrt=False, inline="always")
def plant_step(q, elements, stuck, A, B, masses, counts, disc, x, r, draws, vhist, fhist,
               hammers, active, voltage, u, x_new, m):
    """:meth:`PlantSimulator.step`: ``voltage`` applied over one period, the sensors at its
    end into ``m``. ``u`` and ``x_new`` are work arrays (inputs, states). False where the
    Python path raises."""
    if not math.isfinite(voltage):
        voltage = 0.0
    lim = q[Q_VLIM]
    w = voltage if voltage < lim else lim
    v = w if w > -lim else -lim
    v = delayed(q, r, vhist, v)
    r[R_VOLTAGE] = v
    variant = substep_variant(q, x)
    n = counts[variant]
    h = q[Q_PERIOD] / n
    for j in range(u.size):
        u[j] = 0.0
    u[0] = v
    t = r[R_T]
    ci = int(q[Q_CI])
    v_sum = 0.0
    folded = False
    for k in range(n):
        t_mid = t + (k + 0.5) * h
        u[1] = hammer_input(q, hammers, active, t_mid)
        element_forces(elements, stuck, x, u, A, B, masses)
        advance(disc, variant, x, u, x_new)
        v_k, acted = current_fold_back(disc, variant, x_new, v, ci, q[Q_ILIM], lim)
        folded = folded or acted
        v_sum += v_k
        after_substep(elements, stuck, x, x_new)
        for i in range(x.size):
            x[i] = x_new[i]
    if folded:
        r[R_VOLTAGE] = v_sum / n
    return finish_period(q, elements, x, r, draws, fhist, hammers, active, m)
