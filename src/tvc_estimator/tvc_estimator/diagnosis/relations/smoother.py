"""The pendulum position the transmission relation reads: the string pot fused with the
pendulum's dynamics (a Rauch-Tung-Striebel smoother), where the pot is noisy.
"""

from __future__ import annotations

import math
from typing import List, Optional, Tuple

import numpy as np
from scipy.linalg import expm, solve_discrete_are, solve_discrete_lyapunov

from tvc_estimator.diagnosis.prepared import Prepared
from tvc_estimator.diagnosis.relations.pendulum import BLOW_SAMPLES_MIN, ground_damping

#: The string pot is fused with the pendulum's dynamics only where its noise, seen through
#: the spring, is a material part of the transmission relation's noise (k sigma_pot against
#: the load cell's sigma).
POT_FUSION_MIN = 0.3


def smoothed_pendulum_position(pr: Prepared, p, pot_sigma: float, force_sigma: float
                               ) -> Tuple[np.ndarray, float]:
    """The pendulum position from the string pot fused with the pendulum's own dynamics.

    Why: the transmission relation ``F_t = k (x1 - x2)`` (eq. 1's spring) puts the pot's
    noise, times k, beside the load cell's. A play or a cubic term applied to a noisy
    ``x1 - x2`` then *removes* pot noise where it zeroes the prediction (at rest, inside the
    play) - an errors-in-variables bias that fits micrometres of play to pure noise. The
    pendulum is a large mass driven by the measured load-cell and hammer forces, so its
    position is known far better than the pot says above a few tens of hertz.

    A fixed-interval (Rauch-Tung-Striebel) smoother, steady-state gains
    (:func:`_steady_state_gains`), on the pendulum's balance
    ``m2 x2'' = F_t + F_h d2/d1 - b2 x2' - k2 x2`` (the model's own m2, b2, k2 and brace;
    eq. 2's mass), the measured forces as input (their noise, ``force_sigma`` per sample, is
    the process noise) and the pot as the measurement (``pot_sigma``); the forward filter
    and the backward pass are :func:`_rts_pass`.

    Returns
    -------
    x2 : ndarray
        Smoothed pendulum position at the recording's samples [m].
    sigma : float
        Its steady-state standard deviation [m] (from the smoother's covariance).
    """
    A, B, K, J, P_s = _steady_state_gains(p, pr.T, pot_sigma, force_sigma)
    u = np.zeros(pr.n) if pr.Ft is None else pr.Ft - p.force_offset
    hammer = hammer_interval_means(pr)
    if hammer is None:
        u = u + pr.Fh * p.d2 / p.d1
    u_mid = np.r_[0.5 * (u[:-1] + u[1:]), u[-1]]
    if hammer is not None:
        u_mid = u_mid + hammer * p.d2 / p.d1
    u_mid = u_mid.tolist()
    y = np.asarray(pr.x2, dtype=float).tolist()
    xs = np.asarray(_rts_pass(y, u_mid, A, B, K, J))
    return xs, float(math.sqrt(max(P_s[0, 0], 0.0)))


def hammer_interval_means(pr: Prepared) -> Optional[np.ndarray]:
    """The hammer force's mean over each sample interval ``[t_k, t_k+1)`` [N], from the
    recording's blows (half sines) integrated exactly, where a blow is too short for the
    samples to carry its impulse (a 5 ms half sine logged at 1 kHz: the trapezoid of its
    samples is up to 3 % off, by where the blow falls between them, and the smoothed
    pendulum rang that much off after each blow: 1.33x the transmission relation's noise on
    the reference rig's ring-down, 1.04x with this); None
    where the samples resolve every blow (their trapezoid is then what is used)."""
    blows = list(pr.inputs.hammer)
    if not blows or all(b.duration >= BLOW_SAMPLES_MIN * pr.T for b in blows):
        return None
    t = np.asarray(pr.t, dtype=float)
    out = np.zeros(len(t))
    a, b = t, np.r_[t[1:], t[-1] + pr.T]
    for blow in blows:
        w = float(blow.duration)
        if not w > 0:
            continue
        lo = np.clip(a - blow.t, 0.0, w)
        hi = np.clip(b - blow.t, 0.0, w)
        # the integral of peak sin(pi s / w) from lo to hi, over the interval's length
        out += blow.peak * w / math.pi * (np.cos(math.pi * lo / w) - np.cos(math.pi * hi / w))
    return out / (b - a)


def _steady_state_gains(p, T: float, pot_sigma: float, force_sigma: float):
    """(A, B, K, J, P_s): the pendulum's discrete dynamics over a period (the force held
    as the mean of its two end samples), the filter's steady-state gain K, the smoother's
    gain J and its steady-state covariance P_s."""
    k_ground = p.k2 + (p.brace_stiffness if p.attachment == "braced" else 0.0)
    Ac = np.array([[0.0, 1.0], [-k_ground / p.m2, -ground_damping(p) / p.m2]])
    Bc = np.array([[0.0], [1.0 / p.m2]])
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = Ac * T, Bc * T
    E = expm(M)
    A, B = E[:2, :2], E[:2, 2]
    # the force enters as the mean of its two end samples (second-order hold accuracy);
    # that mean carries half the white noise's variance
    q = max(0.5 * force_sigma ** 2, 1.0)
    Q = np.outer(B, B) * q + np.diag([1e-30, 1e-24])
    Rm = np.array([[max(pot_sigma, 1e-9) ** 2]])
    C = np.array([[1.0, 0.0]])
    P_prior = solve_discrete_are(A.T, C.T, Q, Rm)
    K = (P_prior @ C.T / (C @ P_prior @ C.T + Rm))[:, 0]
    P_post = P_prior - np.outer(K, C @ P_prior)
    J = P_post @ A.T @ np.linalg.inv(P_prior)
    P_s = solve_discrete_lyapunov(J, P_post - J @ P_prior @ J.T)
    return A, B, K, J, P_s


def _rts_pass(y: List[float], u_mid: List[float], A, B, K, J) -> List[float]:
    """The steady-state filter forward over the pot samples ``y`` (input ``u_mid``), then
    the Rauch-Tung-Striebel pass backward: the smoothed position at every sample (scalar
    Python arithmetic: for two states faster than numpy calls per sample)."""
    n = len(y)
    a11, a12, a21, a22 = (float(v) for v in A.ravel())
    b1, b2 = float(B[0]), float(B[1])
    k1, k2 = float(K[0]), float(K[1])
    j11, j12, j21, j22 = (float(v) for v in J.ravel())
    f0s, f1s, p0s, p1s = [0.0] * n, [0.0] * n, [0.0] * n, [0.0] * n
    p0, p1 = y[0], 0.0
    for k in range(n):
        p0s[k], p1s[k] = p0, p1
        e = y[k] - p0
        f0, f1 = p0 + k1 * e, p1 + k2 * e
        f0s[k], f1s[k] = f0, f1
        p0 = a11 * f0 + a12 * f1 + b1 * u_mid[k]
        p1 = a21 * f0 + a22 * f1 + b2 * u_mid[k]
    xs = [0.0] * n
    s0, s1 = f0s[-1], f1s[-1]
    xs[-1] = s0
    for k in range(n - 2, -1, -1):
        d0, d1 = s0 - p0s[k + 1], s1 - p1s[k + 1]
        s0, s1 = f0s[k] + j11 * d0 + j12 * d1, f1s[k] + j21 * d0 + j22 * d1
        xs[k] = s0
    return xs
