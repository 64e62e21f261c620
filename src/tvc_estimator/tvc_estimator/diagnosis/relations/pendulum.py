"""The pendulum relation: the pendulum's balance on the measured forces, with a mode.

``m2 x2'' = F_t + F_h d2/d1 - b2 x2' - k2 x2`` (eq. 2's balance; Numerov's kernel on the
forces, second differences of the string pot), with a structural mode on the force side
(``m2 x2'' = H f_net``, :func:`mode_force_filter`), compared below PENDULUM_BAND. The noise a
correct model leaves in it, load-cell and pot noise through these filters, is analytic
(:func:`pendulum_noise_variance`). Residual in N.
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
from scipy.signal import lfilter, sosfreqz

from tvc_estimator.diagnosis.prepared import Prepared, Relation
from tvc_estimator.diagnosis.relations.transmission import true_load_force
from tvc_estimator.diagnosis.signal_tools import lowpass, lowpass_sos

#: The pendulum balance (second differences of x2) is compared below this frequency, where
#: its discretisation is exact to better than 1 %.
PENDULUM_BAND = 200.0


def ground_damping(p) -> float:
    """The pendulum's damping to ground in the model's configuration [N s/m]: ``b2`` (or
    ``b2_detached`` when detached), plus the brace's damping when braced."""
    return p.pendulum_damping + (p.brace_damping if p.attachment == "braced" else 0.0)


def pendulum_terms(pr: Prepared, p) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray,
                                                      np.ndarray, np.ndarray]]:
    """(t, r0, a2, x2, f_net) of the pendulum balance at samples 1..n-2: ``r0 = f_net -
    m2 a2`` without the mode, ``f_net`` the forces on the pendulum (eq. 2's balance)."""
    if pr.x2 is None:
        return None
    T = pr.T
    x2 = pr.x2
    a2 = (x2[2:] - 2 * x2[1:-1] + x2[:-2]) / T**2
    v2 = (x2[2:] - x2[:-2]) / (2 * T)
    # Numerov: x[k+1] - 2 x[k] + x[k-1] = T^2/12 (a[k-1] + 10 a[k] + a[k+1]), exact to
    # fourth order (the 1/6, 2/3, 1/6 kernel of piecewise-linear forces errs by (wT)^2/12)
    K = lambda a: (a[:-2] + 10.0 * a[1:-1] + a[2:]) / 12.0  # noqa: E731
    Fd = pr.Fh * p.d2 / p.d1
    Ft = true_load_force(pr, p) if (pr.Ft is not None and pr.attached) else np.zeros(pr.n)
    k_ground = p.k2 + (p.brace_stiffness if p.attachment == "braced" else 0.0)
    rhs = K(Ft + Fd) - ground_damping(p) * v2 - k_ground * K(x2)
    r0 = rhs - p.m2 * a2
    return pr.t[1:-1], r0, a2, x2[1:-1], rhs


def mode_force_coefficients(T: float, f_hz: float, zeta: float, ratio: float
                            ) -> Tuple[List[float], List[float]]:
    """Numerator and denominator (in z^-1) of the mode's ``H`` of :func:`mode_force_filter`:
    Tustin with the mode frequency prewarped."""
    w = 2 * math.pi * f_hz
    fs = 1.0 / T
    wp = 2 * fs * math.tan(w / (2 * fs)) if w / (2 * fs) < 1.5 else w
    K = 2.0 * fs
    num = [K * K + 2 * zeta * wp * K + wp * wp, 2 * wp * wp - 2 * K * K,
           K * K - 2 * zeta * wp * K + wp * wp]
    m = 1.0 - ratio
    den = [m * K * K + 2 * zeta * wp * K + wp * wp, 2 * wp * wp - 2 * m * K * K,
           m * K * K - 2 * zeta * wp * K + wp * wp]
    return num, den


def mode_force_filter(f_net: np.ndarray, T: float, f_hz: float, zeta: float, ratio: float
                      ) -> np.ndarray:
    """``m2 x2''`` of a pendulum with a structural mode, from the net force on it.

    The mode (modal mass ``ratio m2`` on a spring-damper tuned to ``f_hz``, ``zeta``, as the
    plant's :mod:`~tvc_plant_sim.structure` builds it) makes ``f_net = m2 a2 (1 + ratio
    (G - 1))``, ``G = (2 z w s + w^2) / (s^2 + 2 z w s + w^2)``; so ``m2 a2 = H f_net`` with
    ``H = (s^2 + 2 z w s + w^2) / ((1 - ratio) s^2 + 2 z w s + w^2)`` (Tustin, prewarped).

    The mode acts on the force side on purpose: a filter applied to the pot's second
    difference could cancel the pot's own noise (errors in variables) and fit a mode to it.
    """
    num, den = mode_force_coefficients(T, f_hz, zeta, ratio)
    return lfilter(num, den, f_net)


#: A hammer blow shorter than this many samples is not resolved by the recording: the
#: balance's kernel assumes forces smooth between samples.
BLOW_SAMPLES_MIN = 8
#: What the low-pass spreads an unresolved blow's residual over, each side [s].
BLOW_MARGIN = 0.006


def unresolved_blows(pr: Prepared, t: np.ndarray) -> np.ndarray:
    """Samples of ``t`` around hammer blows too short for the recording's sample period to
    resolve (a 2-5 ms half sine logged at 1 kHz): the impulse is not observable there, the
    ring-down after it is."""
    out = np.zeros(len(t), dtype=bool)
    for b in pr.inputs.hammer:
        if b.duration < BLOW_SAMPLES_MIN * pr.T:
            out |= (t >= b.t - BLOW_MARGIN) & (t <= b.t + b.duration + BLOW_MARGIN)
    return out


def pendulum(pr: Prepared, p) -> Optional[Relation]:
    """The pendulum relation: the balance's residual (with the model's mode on the force
    side), low-passed to PENDULUM_BAND (None without a pendulum position)."""
    terms = pendulum_terms(pr, p)
    if terms is None:
        return None
    t, r0, a2, _, f_net = terms
    r = r0
    if p.mode_frequency > 0:
        r = mode_force_filter(f_net, pr.T, p.mode_frequency, p.mode_damping,
                              p.mode_mass_ratio) - p.m2 * a2
    valid = np.ones(len(t), dtype=bool)
    # the zero-phase low-pass rings at both ends of a record: neither end is compared
    valid[:pr.skip] = False
    if pr.skip:
        valid[-pr.skip:] = False
    valid &= ~unresolved_blows(pr, t)
    r = lowpass(r, pr.T, PENDULUM_BAND)
    return Relation("pendulum", "pendulum_position", t, r, valid, "N")


_NOISE_GRID: Dict[float, Dict[str, Any]] = {}


def pendulum_noise_variance(p, T: float, load_sigma: float, pot_sigma: float,
                            mode: Optional[Tuple[float, float, float]] = None) -> float:
    """Expected variance per sample of the low-passed pendulum relation when the model is
    right, for white load-cell and pot noise, with the model's mode (if any) in place.

    Each noise reaches the residual through a linear filter (Numerov kernel, second and
    central differences, the mode's ``H`` of :func:`mode_force_filter`, the zero-phase
    low-pass), so its variance is ``sigma^2`` times the mean of ``|filter|^2`` over
    frequency. A mode changes the filter, hence the noise the residual carries: the fit and
    the held-out test subtract this expected noise energy, so that a mode is never fitted
    to how it shapes the noise (:meth:`.context.Context.noise_correction`). ``mode`` = (f_hz,
    zeta, ratio) replaces the model's mode (f_hz 0: none).
    """
    if T not in _NOISE_GRID:
        w, hl = sosfreqz(lowpass_sos(T, PENDULUM_BAND), worN=4096)
        keep = np.abs(hl) ** 4 > 1e-12          # forward-backward: |L|^2 twice
        w = w[keep]
        _NOISE_GRID[T] = {"l2": np.abs(hl[keep]) ** 4, "e1": np.exp(-1j * w),
                          "e2": np.exp(-2j * w), "kn": (10.0 + 2.0 * np.cos(w)) / 12.0,
                          "d2": (2.0 * np.cos(w) - 2.0) / T ** 2, "d1": 1j * np.sin(w) / T,
                          "n": len(keep)}
    g = _NOISE_GRID[T]
    if mode is None:
        mode = (p.mode_frequency, p.mode_damping, p.mode_mass_ratio)
    if mode[0] > 0:
        num, den = mode_force_coefficients(T, *mode)
        H = ((num[0] + num[1] * g["e1"] + num[2] * g["e2"])
             / (den[0] + den[1] * g["e1"] + den[2] * g["e2"]))
    else:
        H = 1.0
    k_ground = p.k2 + (p.brace_stiffness if p.attachment == "braced" else 0.0)
    load = np.abs(H * g["kn"]) ** 2
    pot = np.abs(H * (ground_damping(p) * g["d1"] + k_ground * g["kn"]) + p.m2 * g["d2"]) ** 2
    l2 = g["l2"]
    # the mean over the full grid (the band the low-pass removes contributes nothing)
    return float(np.sum(l2 * (load_sigma ** 2 * load + pot_sigma ** 2 * pot)) / g["n"])
