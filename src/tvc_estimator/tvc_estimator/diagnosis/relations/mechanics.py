"""The actuator mechanics relation: the actuator's force balance, with friction and play.

``m1 v1' = k_t I/N - b1 v1 - F_t - friction`` on intervals k -> k+1 (the mean current over
an interval from the electrics' first-order response, :func:`current_mean_weight`), with the
model's friction (viscous asymmetry, Coulomb, break-away: :func:`friction_prediction`) and,
with gear play, the motor's own motion (:func:`gear_backlash_residual`). While the actuator
sticks, the friction holds whatever else is applied: there the residual is a seeded stand-in
of the relation's noise (:func:`stand_in_noise`). Compared below MECHANICS_BAND. Residual
in N.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np

from tvc_estimator.diagnosis.prepared import Prepared, Relation, smooth_velocity
from tvc_estimator.diagnosis.relations.gear_play import gear_motor_model
from tvc_estimator.diagnosis.relations.transmission import true_load_force
from tvc_estimator.diagnosis.signal_tools import long_runs, lowpass

STICK_RUN = 8          # intervals: shortest stick that counts
STILL_SPEED = 1e-9     # m/s: at rest
#: The actuator force balance is compared below this frequency: above it lie the current
#: sensor's noise and gear-mesh rattle, which no candidate models.
MECHANICS_BAND = 150.0


@dataclass
class MechanicsTerms:
    """Interval quantities of the actuator force balance (k -> k+1)."""

    t: np.ndarray            # interval midpoints
    v: np.ndarray            # mean velocity
    applied: np.ndarray      # mean(k_t I / N) - b1 v - mean(F_t): every force but friction
    inertia: np.ndarray      # m1 (v[k+1] - v[k]) / T
    stuck: np.ndarray        # both ends below the stick velocity (runs of STICK_RUN+)
    transition: np.ndarray   # one end stuck, the other sliding
    net_smooth: np.ndarray   # applied - inertia, smoothed: what a stuck friction holds


def current_mean_weight(p, T: float) -> float:
    """Weight of I[k+1] in the mean current over [t_k, t_k+1] for a first-order response
    ``I(t) = I_inf + (I_k - I_inf) exp(-t R/L)`` through both samples."""
    a = math.exp(-p.R * T / p.L)
    if a <= 0 or a >= 1:
        return 0.5
    beta = (p.L / (p.R * T)) * (1.0 - a)
    return (1.0 - beta) / (1.0 - a)


def mechanics_terms(pr: Prepared, p, current_offset: float = 0.0) -> Optional[MechanicsTerms]:
    """The force balance's interval quantities of a recording under the model ``p`` (None
    without a load cell on an attached pendulum)."""
    if pr.Ft is None and pr.attached:
        return None
    kf = p.k_t / p.N
    Fm = kf * (pr.current - current_offset)
    Ft = true_load_force(pr, p) if pr.Ft is not None else np.zeros(pr.n)
    if not pr.attached:
        Ft = np.zeros(pr.n)
    avg = lambda a: 0.5 * (a[:-1] + a[1:])  # noqa: E731
    v = avg(pr.v1)
    # the current relaxes exponentially within a period (L/R ~ 3 periods): its mean over
    # the period weights the end samples (1 - w0, w0) instead of (1/2, 1/2)
    w0 = current_mean_weight(p, pr.T)
    applied = (1.0 - w0) * Fm[:-1] + w0 * Fm[1:] - p.b1 * v - avg(Ft)
    if p.rig == "rigid":
        m = p.m1 + p.load_mass
    else:
        m = p.m1
    inertia = m * np.diff(pr.v1) / pr.T
    # stuck = held at rest (the simulator holds a stuck body at exactly zero speed; a
    # resolver-derived speed is exactly zero while the reading does not change); a body
    # creeping below the stick velocity is sliding
    still = np.abs(pr.v1) <= STILL_SPEED
    stuck = still[:-1] & still[1:]
    transition = still[:-1] ^ still[1:]
    # a stick needs a run of intervals; shorter ones are reversals passing through zero
    stuck = long_runs(stuck, STICK_RUN)
    smooth = lowpass(applied - inertia, pr.T, MECHANICS_BAND)
    return MechanicsTerms(avg(pr.t), v, applied, inertia, stuck, transition, smooth)


def friction_prediction(mt: MechanicsTerms, p) -> np.ndarray:
    """Friction force on each interval, positive when it pushes in -x (resists + motion).

    Sliding: viscous asymmetry ``a b1 |v|`` and Coulomb ``F_c (1 + a_c sign v) sign v``.
    Stuck (both ends below the stick velocity): friction holds whatever else is applied, up
    to the break-away force ``F_s (1 + a_c sign)``, exactly as the simulator's element.
    """
    out = np.zeros_like(mt.v)
    if p.friction_asymmetry:
        out += p.friction_asymmetry * p.b1 * np.abs(mt.v)
    fc = p.coulomb_friction
    if fc > 0 or p.static_friction > 0:
        a = p.coulomb_asymmetry
        sgn = np.sign(mt.v)
        slide = fc * (1.0 + a * sgn) * sgn
        fs = p.static_friction if p.static_friction > 0 else fc
        # the friction holds the true net force, estimated by the smoothed measured one
        # (holding the measured one would "explain" its noise)
        net = mt.net_smooth
        lim = fs * (1.0 + a * np.sign(net))
        held = np.clip(net, -lim, lim)
        out = np.where(mt.stuck, held, out + slide)
    return out


def held_mask(mt: MechanicsTerms, p) -> np.ndarray:
    """Stuck intervals on which the friction holds the net force (below break-away)."""
    if not (p.coulomb_friction > 0 or p.static_friction > 0):
        return np.zeros(len(mt.v), dtype=bool)
    fs = p.static_friction if p.static_friction > 0 else p.coulomb_friction
    lim = fs * (1.0 + p.coulomb_asymmetry * np.sign(mt.net_smooth))
    return mt.stuck & (np.abs(mt.net_smooth) <= lim)


_LP_FACTOR: Dict[Tuple[float, float], float] = {}


def lowpass_noise_factor(T: float, w0: float = 0.5) -> float:
    """Variance of white noise after the two-sample mean (weights 1 - w0, w0) and the
    low-pass, relative to the white noise's."""
    key = (T, round(w0, 6))
    if key not in _LP_FACTOR:
        rng = np.random.default_rng(0)
        w = rng.standard_normal(200001)
        m = (1.0 - w0) * w[:-1] + w0 * w[1:]
        _LP_FACTOR[key] = float(np.var(lowpass(m, T, MECHANICS_BAND)[1000:-1000]))
    return _LP_FACTOR[key]


_VEL_FACTOR: Dict[Tuple, float] = {}


def derived_velocity_noise_variance(pr: Prepared, p, sigma_x: float) -> float:
    """Expected variance [N^2] the relation gets from a velocity derived from a position
    with white noise ``sigma_x`` [m] (Savitzky-Golay, :func:`smooth_velocity`): through
    the inertia ``m1 v'`` and the viscous ``b1 v`` terms and the low-pass (seeded Monte
    Carlo, cached)."""
    if not sigma_x > 0:
        return 0.0
    key = (round(pr.T, 12), float(p.m1), float(p.b1))
    if key not in _VEL_FACTOR:
        w = np.random.default_rng(1).standard_normal(40001)
        v = smooth_velocity(w, pr.T)
        r = -p.b1 * 0.5 * (v[:-1] + v[1:]) - p.m1 * np.diff(v) / pr.T
        _VEL_FACTOR[key] = float(np.var(lowpass(r, pr.T, MECHANICS_BAND)[1000:-1000]))
    return _VEL_FACTOR[key] * sigma_x ** 2


def stand_in_noise(pr: Prepared, n: int) -> np.ndarray:
    """Seeded white noise whose low-passed level is the mechanics relation's noise.

    While the actuator sticks, the friction holds the (unknown) true net force, so a model
    with friction predicts the measured net force up to its noise; the residual there is
    replaced by this stand-in, so that the comparison with a model without friction is not
    biased by "explaining" the noise of the stuck samples."""
    sig = pr.mech_noise
    nu = getattr(pr, "_nu", None)
    if nu is None or len(nu) != n:
        rng = np.random.default_rng(zlib.crc32(pr.name.encode()) + 7)
        nu = rng.standard_normal(n)
        pr._nu = nu
    f = lowpass_noise_factor(pr.T, 1.0)
    return nu * (sig / math.sqrt(f))


def gear_backlash_residual(pr: Prepared, p, mt: MechanicsTerms, r: np.ndarray,
                           width: float, current_offset: float = 0.0) -> np.ndarray:
    """Mechanics residual with play of ``width`` between motor and screw: the momentum
    balance of motor and screw together, ``m_m a_m + m_s a_s = k_t I/N - b1 v_m - F_t`` (the
    mesh force is internal), with the motor's motion from :func:`gear_motor_model`. ``r`` is
    the rigid balance ``k_t I/N - b1 v1 - F_t - m1 a1 - friction``."""
    f = p.gear_motor_fraction
    m_m = f * p.m1
    T = pr.T
    _, vm = gear_motor_model(pr, p, width, current_offset)
    # (the mesh's compliance in contact, ~7 um at full force, is not modelled: a correction
    # from the model's contact force made the relation worse, not better)
    a_m = np.diff(vm) / T
    a_s = np.diff(pr.v1) / T
    vm_bar = 0.5 * (vm[:-1] + vm[1:])
    return r - p.b1 * (vm_bar - mt.v) - m_m * (a_m - a_s)


def mechanics(pr: Prepared, p, current_offset: float = 0.0,
              gear_width: Optional[float] = None) -> Optional[Relation]:
    """The actuator mechanics relation: the force balance's residual, low-passed to
    MECHANICS_BAND; stuck intervals the friction holds carry the stand-in noise, and with
    gear play (``gear_width``, default the model's) the balance of motor and screw
    together (None without a load cell on an attached pendulum)."""
    mt = mechanics_terms(pr, p, current_offset)
    if mt is None:
        return None
    r = mt.applied - mt.inertia - friction_prediction(mt, p)
    held = held_mask(mt, p)
    if held.any():
        r = np.where(held, stand_in_noise(pr, len(r)), r)
    valid = ~mt.transition
    # the zero-phase low-pass rings at both ends of a record: neither end is compared
    valid[:pr.skip] = False
    if pr.skip:
        valid[-pr.skip:] = False
    width = p.gear_backlash if gear_width is None else gear_width
    if width > 0:
        r = gear_backlash_residual(pr, p, mt, r, width, current_offset)
    r = lowpass(np.where(valid, r, 0.0), pr.T, MECHANICS_BAND)
    return Relation("actuator_mechanics", "motor_current", mt.t, r, valid, "N")
