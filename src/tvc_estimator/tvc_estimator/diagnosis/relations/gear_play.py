"""The gear-backlash motor model: a hybrid of contact and free flight, driven by measurements.

With play between motor and screw (the resolver is on the screw) the motor's velocity is not
the measured one while the play is open. Both the motor electrics relation (its back emf)
and the actuator mechanics relation (the momentum balance of motor and screw,
:func:`~tvc_estimator.diagnosis.relations.mechanics.gear_backlash_residual`) read the motor's
motion from :func:`gear_motor_model`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Tuple

import numpy as np
from scipy.signal import lfilter

from tvc_estimator.diagnosis.prepared import Prepared, applied_voltage
from tvc_estimator.diagnosis.relations.transmission import true_load_force
from tvc_estimator.diagnosis.signal_tools import moving_average

IMPACT_STEPS = 8        # intervals an impact lasts before the contact counts as settled
GAP_SMOOTH = 5          # intervals: smoothing of the screw acceleration (contact test)
#: intervals of a pinned stretch integrated in one call (the electrics are linear there)
PINNED_CHUNK = 2048

_GEAR_CACHE: Dict[Tuple, Tuple[np.ndarray, np.ndarray]] = {}


@dataclass
class _GearInputs:
    """What the hybrid model is driven by: the model's constants and the measured signals,
    per sample (``vs``) or per interval k -> k+1 (the rest)."""

    kf: float                # k_t / N, motor force per A
    kbN: float               # k_b / N, back emf per m/s
    a: float                 # electrics' decay over a period, exp(-R T / L)
    c: float                 # (1 - a) / R
    m_m: float               # motor (and gear) mass, f m1
    m_s: float               # screw mass, m1 - m_m
    b1: float
    fc: float                # Coulomb friction on the motor [N]
    h: float                 # half the play [m]
    hyst: float              # contact-force hysteresis [N]
    V: List[float]           # applied voltage (prepared.applied_voltage)
    vs: List[float]          # screw velocity at the samples
    a_raw: List[float]       # screw acceleration
    Ft: List[float]          # mean load force over the interval
    dx: List[float]          # screw travel over the interval
    u_all: np.ndarray        # electrics' input with the screw's back emf (pinned contact)
    fc_base: np.ndarray      # contact force without the motor's: -b1 v1 - m_m a1 (smoothed)


def _gear_inputs(pr: Prepared, p, width: float) -> _GearInputs:
    f = p.gear_motor_fraction
    m_m = f * p.m1
    m_s = p.m1 - m_m
    T = pr.T
    kf = p.k_t / p.N
    kbN = p.k_b / p.N
    a = math.exp(-p.R * T / p.L)
    c = (1.0 - a) / p.R
    V = applied_voltage(pr.V, p, T) if pr.V is not None else np.zeros(pr.n)
    a_s = np.diff(pr.v1) / T
    a_s = moving_average(a_s, GAP_SMOOTH)
    Ft = true_load_force(pr, p) if (pr.Ft is not None and pr.attached) else np.zeros(pr.n)
    dx = (0.5 * (pr.v1[:-1] + pr.v1[1:]) * T).tolist() if pr.velocity_measured else \
        np.diff(pr.x1).tolist()
    # pinned stretches are integrated in bulk: the electrics are linear there
    vbar_all = 0.5 * (pr.v1[:-1] + pr.v1[1:])
    return _GearInputs(kf=kf, kbN=kbN, a=a, c=c, m_m=m_m, m_s=m_s, b1=p.b1,
                       fc=p.coulomb_friction, h=0.5 * width, hyst=pr.gap_hysteresis,
                       V=V.tolist(), vs=pr.v1.tolist(), a_raw=(np.diff(pr.v1) / T).tolist(),
                       Ft=(0.5 * (Ft[:-1] + Ft[1:])).tolist(), dx=dx,
                       u_all=c * (V[:-1] - kbN * vbar_all),
                       fc_base=-p.b1 * pr.v1[:-1] - m_m * a_s)


def _pinned_stretch(gi: _GearInputs, v1: np.ndarray, k: int, current: float, phase: int,
                    I_out: np.ndarray, vm_out: np.ndarray) -> Tuple[int, float, bool]:
    """Pinned contact on flank ``phase`` (+-1) from sample ``k``: the motor moves with the
    screw and the electrics are integrated in bulk (up to PINNED_CHUNK intervals) until the
    contact force reverses (beyond the hysteresis). Fills ``I_out``, ``vm_out``; returns
    ``(k, current, still_pinned)`` at the last sample integrated."""
    n = len(v1)
    j1 = min(n - 1, k + PINNED_CHUNK)
    seq, _ = lfilter([1.0], [1.0, -gi.a], gi.u_all[k:j1], zi=[gi.a * current])
    Iseq = np.r_[current, seq]           # current at k .. j1
    Fc = gi.kf * Iseq[:-1] + gi.fc_base[k:j1]
    bad = np.flatnonzero(phase * Fc < -gi.hyst)
    if bad.size == 0:
        I_out[k + 1:j1 + 1] = seq
        vm_out[k + 1:j1 + 1] = v1[k + 1:j1 + 1]
        return j1, float(seq[-1]), True
    i = int(bad[0])
    if i > 0:
        I_out[k + 1:k + i + 1] = seq[:i]
        vm_out[k + 1:k + i + 1] = v1[k + 1:k + i + 1]
        current = float(seq[i - 1])
        k += i
    return k, current, False


def gear_motor_model(pr: Prepared, p, width: float, current_offset: float = 0.0
                     ) -> Tuple[np.ndarray, np.ndarray]:
    """Motor current and motor velocity with play of ``width`` between motor and screw.

    A hybrid model driven by the recorded voltage and the measured screw motion
    (the resolver is on the screw): the motor's electrics ``L I' = V - R I - k_b v_m / N``
    are integrated throughout; in contact the motor moves with the screw (``v_m = v1``); the
    contact opens when the force the motor would pass to the screw,
    ``k_t I/N - b1 v1 - m_m a1``, reverses; the motor (``m_m = f m1``, damping b1, the
    model current's force - noise-free, unlike the measured current) then flies free until
    it meets the other flank (inelastic). The recording starts with the motor in the middle
    of the play, as the simulator's initial state. Returns ``(I_model, v_m)`` at samples.

    The inputs (:func:`_gear_inputs`) and the pinned stretches (:func:`_pinned_stretch`)
    are steps of their own; the free-flight and impact step stays inline in the loop: it
    runs once per sample on Python floats, where a call per sample would cost more than
    the step itself.
    """
    key = (id(pr), width, p.R, p.L, p.k_b, p.N, p.k_t, p.b1, p.m1, p.gear_motor_fraction,
           p.voltage_limit, p.actuation_delay, p.voltage_measured, p.voltage_delay,
           p.voltage_offset, p.coulomb_friction, current_offset)
    if key in _GEAR_CACHE:
        return _GEAR_CACHE[key]
    if len(_GEAR_CACHE) > 64:
        _GEAR_CACHE.clear()
    gi = _gear_inputs(pr, p, width)
    T, n = pr.T, pr.n
    kf, kbN, a, c, m_m, m_s = gi.kf, gi.kbN, gi.a, gi.c, gi.m_m, gi.m_s
    b1, fc, h = gi.b1, gi.fc, gi.h
    V_l, vs_l, a_raw, Ft_l, dx_l = gi.V, gi.vs, gi.a_raw, gi.Ft, gi.dx
    I_out = np.empty(n)
    vm_out = np.empty(n)
    current = float(pr.current[0]) - current_offset
    vm = vs_l[0]
    g = 0.0
    # phase: 0 free flight; +-1 pinned contact on that flank; +-2 impact on that flank (the
    # mesh force is then what the measured screw acceleration and load need)
    phase = 0
    impact_steps = 0
    I_out[0], vm_out[0] = current, vm
    k = 0
    while k < n - 1:
        if phase in (1, -1):
            k, current, pinned = _pinned_stretch(gi, pr.v1, k, current, phase, I_out, vm_out)
            if pinned:
                continue
            phase = 0
            vm = vs_l[k]
        fr = (fc if vm > 0 else -fc if vm < 0 else 0.0) if fc > 0 else 0.0
        if phase == 0:
            mesh = 0.0
        else:
            mesh = m_s * a_raw[k] + Ft_l[k]
            if (phase > 0 and mesh < 0) or (phase < 0 and mesh > 0):
                mesh = 0.0
        am = (kf * current - b1 * vm - fr - mesh) / m_m
        vm_mid = vm + 0.5 * am * T
        I_new = a * current + c * (V_l[k] - kbN * vm_mid)
        am = (kf * 0.5 * (current + I_new) - b1 * vm_mid - fr - mesh) / m_m
        vm_new = vm + am * T
        g += 0.5 * (vm + vm_new) * T - dx_l[k]
        current, vm = I_new, vm_new
        if phase == 0:
            if g >= h:
                phase, impact_steps = 2, 0
            elif g <= -h:
                phase, impact_steps = -2, 0
        else:
            impact_steps += 1
            wall = 1.0 if phase > 0 else -1.0
            if wall * g < h or wall * (vm - vs_l[k + 1]) < 0:
                phase = 0                       # bounced off the flank
                if wall * g > h:
                    g = wall * h
            elif impact_steps >= IMPACT_STEPS:
                phase = int(wall)               # settled: pinned contact
                g = wall * h
                vm = vs_l[k + 1]
        I_out[k + 1] = current
        vm_out[k + 1] = vm
        k += 1
    out = (I_out, vm_out)
    _GEAR_CACHE[key] = out
    return out
