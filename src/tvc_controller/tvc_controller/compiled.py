"""The controller's laws compiled (numba): one :class:`~tvc_controller.controller.Controller`
step, the drive's current loops and the profiles, on flat float arrays.

This is the same arithmetic as :mod:`tvc_controller.laws` and
:mod:`tvc_controller.controller`, operation for operation (same order, same clamps, same
anti-windup, the same refusal of non-finite inputs), so a compiled closed loop
(:mod:`tvc_estimator.model.closed_loop_compiled`) matches the Python one to round-off. The
coefficients are not recomputed here: :func:`pack_controller` copies them from the Python
laws a :class:`~tvc_controller.controller.Controller` built, so there is one place where a
discretisation is derived. Nothing here imports the plant.

Layout: a parameter vector ``p`` (indices ``P_*``), a state vector ``s`` (``S_*``) and an
output vector ``out`` (``O_*``). Modes are ``OFF`` 0, ``POSITION`` 1, ``CURRENT`` 2; a
setpoint's mode ``-1`` is an invalid one (the controller keeps its mode), its DFF switch
``-1`` is "the parameter's".
"""

from __future__ import annotations

import math
from typing import Tuple

import numpy as np
from numba import njit

from tvc_controller.controller import Controller, Mode
from tvc_controller.laws import PICurrent
from tvc_controller.profiles import Profile

OFF, POSITION, CURRENT = 0, 1, 2
MODE_CODES = {Mode.OFF: OFF, Mode.POSITION: POSITION, Mode.CURRENT: CURRENT}

# parameters -------------------------------------------------------------------------
(P_KP, P_PID_HALF_KI_T, P_PID_KI_NOW, P_PID_KI_PREV, P_PID_TUSTIN, P_D_ON_ERROR, P_D_GAIN,
 P_D_POLE, P_PI_KP, P_PI_HALF_KI_T, P_PI_KI_NOW, P_PI_KI_PREV, P_PI_TUSTIN, P_PI_LIM,
 P_PI_RAIL, P_DFF_B0, P_DFF_B1, P_DFF_A1, P_DFF_DC, P_RATE_STEP, P_STROKE, P_ILIM,
 P_DFF_DEFAULT, P_FB_PENDULUM, P_IN_DRIVE) = range(25)
N_PARAMS = 25
# state ------------------------------------------------------------------------------
(S_MODE, S_DFF_ACTIVE, S_HELD_POS, S_HELD_CUR, S_HOLD_REF, S_LAST_IC, S_PID_INT,
 S_PID_EPREV, S_PID_XPREV, S_PID_D, S_PI_INT, S_PI_EPREV, S_DFF_X, S_DFF_Y, S_RATE_Y) = range(15)
N_STATE = 15
# output -----------------------------------------------------------------------------
O_VOLTAGE, O_CURRENT_COMMAND, O_POSITION_COMMAND, O_DFF, O_DRIVE = range(5)
N_OUT = 5
#: a law would raise outside the controller's own handling (e.g. a non-finite preload on
#: entering a mode): the Python path is to be run to report it as it does
ABORT = 1

# a digital PI law's parameters, as 6 entries from ``base`` in a vector
PI_KP, PI_HALF_KI_T, PI_KI_NOW, PI_KI_PREV, PI_TUSTIN, PI_LIM, PI_RAIL = range(7)


def pi_parameters(law: PICurrent) -> np.ndarray:
    """A :class:`~tvc_controller.laws.PICurrent`'s coefficients as a vector (``PI_*``)."""
    if not law.anti_windup:
        raise ValueError("the compiled PI law has anti-windup (as the controller's)")
    return np.array([law.k_pi, law._half_ki_t, law._ki_now, law._ki_prev,
                     1.0 if law.integrator == "tustin" else 0.0, law.voltage_limit,
                     law.integrator_rail])


def pack_controller(ctrl: Controller) -> Tuple[np.ndarray, np.ndarray]:
    """The parameter vector and a reset state vector of ``ctrl`` (a fresh controller)."""
    pid, pi, dff, rate = ctrl._pid, ctrl._pi, ctrl._dff, ctrl._rate
    cp = ctrl.params
    if not pid.anti_windup:
        raise ValueError("the compiled PID has anti-windup (as the controller's)")
    p = np.zeros(N_PARAMS)
    p[P_KP] = pid.k_p
    p[P_PID_HALF_KI_T] = pid._half_ki_t
    p[P_PID_KI_NOW] = pid._ki_now
    p[P_PID_KI_PREV] = pid._ki_prev
    p[P_PID_TUSTIN] = pid.integrator == "tustin"
    p[P_D_ON_ERROR] = pid.derivative_on == "error"
    p[P_D_GAIN] = pid._d_gain
    p[P_D_POLE] = pid._d_pole
    p[P_PI_KP:P_PI_RAIL + 1] = pi_parameters(pi)
    p[P_DFF_B0], p[P_DFF_B1] = dff._b
    p[P_DFF_A1] = dff._a1
    p[P_DFF_DC] = dff.dc_gain
    p[P_RATE_STEP] = rate._max_step
    p[P_STROKE] = cp.stroke_limit
    p[P_ILIM] = cp.current_limit
    p[P_DFF_DEFAULT] = bool(cp.dff_enabled)
    p[P_FB_PENDULUM] = cp.position_feedback != "actuator"
    p[P_IN_DRIVE] = bool(cp.current_loop_in_drive)
    s = np.zeros(N_STATE)
    controller_reset(p, s)
    return p, s


# ------------------------------------------------------------------------------------
# the laws
# ------------------------------------------------------------------------------------

@njit(cache=True, _nrt=False, inline="always")
def clip(x, lo, hi):
    """:func:`tvc_controller.laws.clip` for non-NaN arguments."""
    return hi if x > hi else lo if x < lo else x


@njit(cache=True, _nrt=False, inline="always")
def _pid_reset(p, s, measurement, reference, integral):
    s[S_PID_INT] = integral
    s[S_PID_EPREV] = reference - measurement
    s[S_PID_XPREV] = s[S_PID_EPREV] if p[P_D_ON_ERROR] != 0.0 else -measurement
    s[S_PID_D] = 0.0


@njit(cache=True, _nrt=False)
def controller_reset(p, s):
    """:meth:`Controller.reset`: OFF, every law at rest."""
    _pid_reset(p, s, 0.0, 0.0, 0.0)
    s[S_PI_INT] = 0.0
    s[S_PI_EPREV] = 0.0
    s[S_DFF_X] = 0.0
    s[S_DFF_Y] = 0.0
    s[S_RATE_Y] = 0.0
    s[S_MODE] = OFF
    s[S_DFF_ACTIVE] = 0.0
    s[S_HELD_POS] = 0.0
    s[S_HELD_CUR] = 0.0
    s[S_HOLD_REF] = 0.0
    s[S_LAST_IC] = 0.0


@njit(cache=True, _nrt=False, inline="always")
def pi_step(p, base, s, sbase, reference, measurement):
    """:meth:`PICurrent.step` with the law's parameters at ``p[base:]`` and its state
    (integral, last error) at ``s[sbase:]``. Returns ``(voltage, ok)``; ``ok`` False where the
    Python law raises ``NonFiniteInput`` (state unchanged)."""
    if not (math.isfinite(reference) and math.isfinite(measurement)):
        return 0.0, False
    lim = p[base + PI_LIM]
    e = reference - measurement
    pp = p[base + PI_KP] * e
    if p[base + PI_TUSTIN] != 0.0:
        inc = p[base + PI_HALF_KI_T] * (e + s[sbase + 1])
    else:
        inc = p[base + PI_KI_NOW] * e + p[base + PI_KI_PREV] * s[sbase + 1]
    integral = s[sbase] + inc
    u_try = pp + integral
    if u_try > lim and inc > 0.0:
        b = lim - pp
        integral = b if b > s[sbase] else s[sbase]
    elif u_try < -lim and inc < 0.0:
        b = -lim - pp
        integral = b if b < s[sbase] else s[sbase]
    if math.isnan(integral):
        return 0.0, False
    rail = p[base + PI_RAIL]
    integral = clip(integral, -rail, rail)
    u = pp + integral
    if math.isnan(u):
        return 0.0, False
    out = clip(u, -lim, lim)
    s[sbase] = integral
    s[sbase + 1] = e
    return out, True


@njit(cache=True, _nrt=False, inline="always")
def analog_unclamped(k_pi, integral, reference, current):
    """:meth:`AnalogPICurrent.unclamped_voltage`: ``k_pi (I_c - I) + x_i``."""
    return k_pi * (reference - current) + integral


@njit(cache=True, _nrt=False, inline="always")
def analog_integrate_clamped(k_pi, k_ii, lim, rail, integral, reference, current, h):
    """:meth:`AnalogPICurrent.integrate_clamped`: the integrator after ``h`` s clamped."""
    e = reference - current
    u = k_pi * (reference - current) + integral
    if not ((u > lim and e > 0.0) or (u < -lim and e < 0.0)):
        return clip(integral + k_ii * e * h, -rail, rail)
    return integral


@njit(cache=True, _nrt=False, inline="always")
def _off(s, out):
    out[O_VOLTAGE] = 0.0
    out[O_CURRENT_COMMAND] = 0.0
    out[O_POSITION_COMMAND] = 0.0
    out[O_DFF] = 0.0
    out[O_DRIVE] = 0.0


@njit(cache=True, _nrt=False, inline="always")
def _enter(p, s, mode, pos, cur, force, pend, dff_on):
    prev = s[S_MODE]
    if mode == POSITION:
        y = pend if p[P_FB_PENDULUM] != 0.0 else pos
        y0 = clip(y, -p[P_STROKE], p[P_STROKE])
        s[S_RATE_Y] = y0
        s[S_HELD_POS] = y0
        f = force if dff_on else 0.0
        s[S_DFF_X] = f
        s[S_DFF_Y] = p[P_DFF_DC] * f
        s[S_DFF_ACTIVE] = 1.0 if dff_on else 0.0
        preload = s[S_LAST_IC] + (s[S_DFF_Y] if dff_on else 0.0)
        if not math.isfinite(preload):
            return False
        _pid_reset(p, s, y, y0, preload)
        if prev == OFF:
            s[S_PI_INT] = 0.0
            s[S_PI_EPREV] = 0.0
    elif mode == CURRENT:
        _pid_reset(p, s, 0.0, 0.0, 0.0)
        s[S_DFF_X] = 0.0
        s[S_DFF_Y] = 0.0
        s[S_RATE_Y] = 0.0
        s[S_DFF_ACTIVE] = 0.0
        s[S_HELD_CUR] = s[S_LAST_IC]
        s[S_HOLD_REF] = pos if math.isfinite(pos) else 0.0
        if prev == OFF:
            s[S_PI_INT] = 0.0
            s[S_PI_EPREV] = 0.0
    s[S_MODE] = mode
    return True


@njit(cache=True, _nrt=False, inline="always")
def controller_step(p, s, pos, cur, force, pend, sp_mode, sp_pos, sp_cur, sp_dff, sp_hold,
                    out):
    """:meth:`Controller.step` on the inputs (resolver position, the current the loop sees,
    load force, string pot) and one setpoint; the output into ``out`` (``O_*``).

    Returns 0, or :data:`ABORT` where the Python controller raises."""
    mode = int(sp_mode) if sp_mode >= 0 else int(s[S_MODE])
    dff_on = (p[P_DFF_DEFAULT] != 0.0) if sp_dff < 0 else (sp_dff != 0)
    if mode == OFF:
        if s[S_MODE] != OFF:
            controller_reset(p, s)
        _off(s, out)
        return 0
    in_drive = p[P_IN_DRIVE] != 0.0
    hold = sp_hold if math.isfinite(sp_hold) else 0.0
    fb = pend if p[P_FB_PENDULUM] != 0.0 else pos
    bad = False
    if not in_drive and not math.isfinite(cur):
        bad = True
    if mode == CURRENT and hold > 0.0 and not math.isfinite(pos):
        bad = True
    if mode == POSITION:
        if not math.isfinite(fb):
            bad = True
        if dff_on and not math.isfinite(force):
            bad = True
    if bad:
        _off(s, out)
        out[O_POSITION_COMMAND] = s[S_RATE_Y] if s[S_MODE] == POSITION else 0.0
        return 0
    if mode != s[S_MODE]:
        if not _enter(p, s, mode, pos, cur, force, pend, dff_on):
            return ABORT
    ok = True
    if mode == POSITION:
        stroke = p[P_STROKE]
        if math.isfinite(sp_pos):
            s[S_HELD_POS] = clip(sp_pos, -stroke, stroke)
        d = p[P_RATE_STEP]
        yr = s[S_RATE_Y]
        x_c = clip(s[S_HELD_POS], yr - d, yr + d)
        s[S_RATE_Y] = x_c
        y = fb
        if dff_on:
            if s[S_DFF_ACTIVE] == 0.0:
                s[S_DFF_X] = force
                s[S_DFF_Y] = p[P_DFF_DC] * force
                s[S_DFF_ACTIVE] = 1.0
            dff = p[P_DFF_B0] * force + p[P_DFF_B1] * s[S_DFF_X] - p[P_DFF_A1] * s[S_DFF_Y]
            s[S_DFF_X] = force
            s[S_DFF_Y] = dff
        else:
            s[S_DFF_ACTIVE] = 0.0
            dff = 0.0
        lim = p[P_ILIM]
        lo = dff - lim
        hi = dff + lim
        i_c = 0.0
        if math.isnan(lo) or math.isnan(hi):
            ok = False
        else:
            # PID.step
            e = x_c - y
            x = e if p[P_D_ON_ERROR] != 0.0 else -y
            dd = p[P_D_POLE] * s[S_PID_D] + p[P_D_GAIN] * (x - s[S_PID_XPREV])
            pp = p[P_KP] * e
            if p[P_PID_TUSTIN] != 0.0:
                inc = p[P_PID_HALF_KI_T] * (e + s[S_PID_EPREV])
            else:
                inc = p[P_PID_KI_NOW] * e + p[P_PID_KI_PREV] * s[S_PID_EPREV]
            integral = s[S_PID_INT] + inc
            u_try = pp + integral + dd
            if u_try > hi and inc > 0.0:
                b = hi - pp - dd
                integral = b if b > s[S_PID_INT] else s[S_PID_INT]
            elif u_try < lo and inc < 0.0:
                b = lo - pp - dd
                integral = b if b < s[S_PID_INT] else s[S_PID_INT]
            if math.isnan(integral):
                ok = False
            else:
                integral = clip(integral, lo, hi)
                u = pp + integral + dd
                if math.isnan(u):
                    ok = False
                else:
                    uo = clip(u, lo, hi)
                    s[S_PID_INT] = integral
                    s[S_PID_D] = dd
                    s[S_PID_XPREV] = x
                    s[S_PID_EPREV] = e
                    w = uo - dff
                    if math.isnan(w):
                        ok = False
                    else:
                        i_c = clip(w, -lim, lim)
    else:
        ilim = p[P_ILIM]
        if math.isfinite(sp_cur):
            s[S_HELD_CUR] = clip(sp_cur, -ilim, ilim)
        i_c = s[S_HELD_CUR]
        x_c = 0.0
        if hold > 0.0:
            x_c = s[S_HOLD_REF]
            w = i_c + hold * (x_c - pos)
            if math.isnan(w):
                ok = False
            else:
                i_c = clip(w, -ilim, ilim)
        dff = 0.0
    if ok:
        if in_drive:
            s[S_LAST_IC] = i_c
            out[O_VOLTAGE] = math.nan
            out[O_CURRENT_COMMAND] = i_c
            out[O_POSITION_COMMAND] = x_c
            out[O_DFF] = dff
            out[O_DRIVE] = 1.0
            return 0
        v, ok = pi_step(p, P_PI_KP, s, S_PI_INT, i_c, cur)
    if not ok:
        # a law overflowed: OFF with every law reset, as the Python controller does
        controller_reset(p, s)
        _off(s, out)
        return 0
    s[S_LAST_IC] = i_c
    out[O_VOLTAGE] = v
    out[O_CURRENT_COMMAND] = i_c
    out[O_POSITION_COMMAND] = x_c
    out[O_DFF] = dff
    out[O_DRIVE] = 0.0
    return 0


# ------------------------------------------------------------------------------------
# profiles
# ------------------------------------------------------------------------------------

KIND_CODES = {"hold": 0, "step": 1, "sine": 2, "stepped_sine": 3, "chirp": 4, "triangle": 5,
              "ramp": 6}
# a profile's numbers, NaN where the spec leaves a field out
(F_OFFSET, F_T_START, F_DURATION, F_AMPLITUDE, F_FREQUENCY, F_F0, F_F1, F_SPEED, F_PERIODS,
 F_RATE, F_LIMIT, F_TRI_PERIOD) = range(12)


@njit(cache=True, _nrt=False)
def _profile_values(kind, f, seg, t, out):
    offset = f[F_OFFSET]
    has_duration = not math.isnan(f[F_DURATION])
    for i in range(t.size):
        ti = t[i]
        tau = ti - f[F_T_START]
        if kind == 0 or tau < 0:
            out[i] = offset
            continue
        if has_duration and kind != 4 and tau > f[F_DURATION]:
            out[i] = offset if kind != 1 else offset + f[F_AMPLITUDE]
            continue
        if kind == 1:
            out[i] = offset + f[F_AMPLITUDE]
        elif kind == 2:
            out[i] = offset + f[F_AMPLITUDE] * math.sin(2 * math.pi * f[F_FREQUENCY] * tau)
        elif kind == 4:
            T = f[F_DURATION]
            if tau > T:
                out[i] = offset
            else:
                f0 = f[F_F0]
                f1 = f[F_F1]
                phase = 2 * math.pi * (f0 * tau + 0.5 * (f1 - f0) * tau * tau / T)
                out[i] = offset + f[F_AMPLITUDE] * math.sin(phase)
        elif kind == 3:
            v = offset
            for j in range(seg.shape[0]):
                if seg[j, 0] <= ti < seg[j, 1]:
                    v = offset + seg[j, 3] * math.sin(2 * math.pi * seg[j, 2] * (ti - seg[j, 0]))
                    break
            out[i] = v
        elif kind == 5:
            a = f[F_AMPLITUDE]
            period = f[F_TRI_PERIOD]
            if not math.isnan(f[F_PERIODS]) and tau > f[F_PERIODS] * period:
                out[i] = offset
                continue
            ph = (tau / period) % 1.0
            if ph < 0.25:
                y = 4 * ph
            elif ph < 0.75:
                y = 2 - 4 * ph
            else:
                y = 4 * ph - 4
            out[i] = offset + a * y
        else:
            lim = f[F_LIMIT]
            r = f[F_RATE] * tau
            w = r if r < lim else lim
            out[i] = offset + (w if w > -lim else -lim)


def profile_values(profile: Profile, t: np.ndarray) -> np.ndarray:
    """``profile``'s setpoint value (m or A, by its mode) at each time of ``t`` [s]: the
    numbers of :meth:`Profile.setpoint`, from the same arithmetic."""
    s = profile.spec
    kind = s["kind"]
    f = np.full(12, math.nan)

    def num(key, default=math.nan):
        return float(s[key]) if key in s else default

    f[F_OFFSET] = num("offset", 0.0)
    f[F_T_START] = num("t_start", 0.0)
    f[F_DURATION] = num("duration")
    for key, idx in (("amplitude", F_AMPLITUDE), ("frequency", F_FREQUENCY), ("f0", F_F0),
                     ("f1", F_F1), ("speed", F_SPEED), ("periods", F_PERIODS),
                     ("rate", F_RATE)):
        f[idx] = num(key)
    f[F_LIMIT] = abs(num("limit")) if "limit" in s else math.inf
    if kind == "triangle":
        f[F_TRI_PERIOD] = profile._triangle_period()
    seg = np.zeros((0, 4))
    if kind == "stepped_sine":
        segs = profile.segments or profile._stepped_segments()
        seg = np.array([[g.t0, g.t1, g.frequency, g.amplitude] for g in segs], dtype=float)
    out = np.empty(len(t))
    _profile_values(KIND_CODES[kind], f, seg, np.asarray(t, dtype=float), out)
    return out


@njit(cache=True, _nrt=False)
def _run_on_inputs(p, s, pos, cur, force, pend, sp_mode, sp_pos, sp_cur, sp_dff, sp_hold,
                   c, out):
    for k in range(pos.size):
        if controller_step(p, s, pos[k], cur[k], force[k], pend[k], sp_mode[k], sp_pos[k],
                           sp_cur[k], sp_dff[k], sp_hold[k], c) != 0:
            return ABORT
        out[0, k] = c[O_CURRENT_COMMAND]
        out[1, k] = c[O_VOLTAGE]
    return 0


def run_on_inputs(ctrl: Controller, pos: np.ndarray, cur: np.ndarray, force: np.ndarray,
                  pend: np.ndarray, setpoints) -> "np.ndarray | None":
    """A fresh ``ctrl`` stepped on recorded inputs (resolver position, the current its loop
    sees, load force, string pot: one sample per control instant) and setpoints (arrays:
    mode code, position, current, DFF switch, hold gain): rows current command and voltage
    [A, V]; None where :meth:`Controller.step` would raise (the caller then runs it, which
    says why). The diagnosis's controller relation re-runs the controller this way."""
    p, s = pack_controller(ctrl)
    arrays = [np.ascontiguousarray(a, dtype=float) for a in (pos, cur, force, pend)]
    mode, sp_pos, sp_cur, sp_dff, sp_hold = setpoints
    out = np.empty((2, arrays[0].size))
    c = np.zeros(N_OUT)
    status = _run_on_inputs(p, s, *arrays, np.ascontiguousarray(mode, dtype=np.int64),
                            np.ascontiguousarray(sp_pos, dtype=float),
                            np.ascontiguousarray(sp_cur, dtype=float),
                            np.ascontiguousarray(sp_dff, dtype=np.int64),
                            np.ascontiguousarray(sp_hold, dtype=float), c, out)
    return None if status else out
