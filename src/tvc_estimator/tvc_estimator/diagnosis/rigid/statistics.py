"""The rigid axis's statistics: the relation's noise level, the held-out test, moving-block
bootstrap intervals, and the break-away (static) friction from sticks.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from tvc_estimator.diagnosis.rigid.relation import Rows, Structure, fit_with_search
from tvc_estimator.diagnosis.signal_tools import integrated_time
from tvc_estimator.model import rigid_axis as RA

#: Moving-block bootstrap draws (linear fits; fits with a delay or limit search).
BOOT_DRAWS = 300
BOOT_DRAWS_NONLINEAR = 60
#: Seed of the bootstraps.
SEED = 0
#: Break-away: a stick counts when the encoder reading holds still this long.
STICK_MIN_S = 0.02


def noise_sigma(r: np.ndarray) -> float:
    """Noise level of the relation's rows: robust (MAD) spread of first differences / sqrt 2.

    Missing friction shows as steps at reversals and levels on the speed plateaus, which the
    differences (and the MAD) ignore; the decimated noise is near white at the row rate."""
    d = np.diff(np.asarray(r, float))
    if d.size < 10:
        return float(np.std(r)) or 1e-12
    mad = float(np.median(np.abs(d - np.median(d))))
    return max(1.4826 * mad / math.sqrt(2.0), 1e-12)


def segments(mask: np.ndarray) -> List[Tuple[int, int]]:
    """Contiguous runs of True: [(start, end), ...]."""
    m = np.r_[False, np.asarray(mask, bool), False]
    d = np.diff(m.astype(int))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def run_tau(e: np.ndarray, mask: np.ndarray) -> float:
    """Sample-weighted integrated autocorrelation time of ``e`` over the runs of ``mask``
    (as the selection's does for the pendulum rig's relations)."""
    num = den = 0.0
    for a, b in segments(mask):
        if b - a < 20:
            continue
        num += integrated_time(e[a:b]) * (b - a)
        den += b - a
    return num / den if den else 1.0


def held_out_compare(r0: np.ndarray, r1: np.ndarray, mask: np.ndarray, sigma: float
                     ) -> Tuple[float, float, float, float, float]:
    """(dSSE, stat, gain, tau, share) of residual ``r1`` against ``r0`` on ``mask`` - the
    statistic of :func:`tvc_estimator.diagnosis.select.compare`, on the rigid relation."""
    e0, e1 = r0[mask] / sigma, r1[mask] / sigma
    if e0.size == 0:
        return 0.0, -math.inf, 0.0, 1.0, 0.0
    sse0, sse1 = float(e0 @ e0), float(e1 @ e1)
    d = sse0 - sse1
    tau = run_tau(r1 / sigma, mask)
    s1 = max(sse1 / e1.size, 1e-12)
    stat = d / (s1 * tau)
    excess = sse0 - e0.size
    share = 1.0 if excess <= 3.0 * math.sqrt(2.0 * e0.size * tau) else d / excess
    return d, stat, (d / sse0 if sse0 > 0 else 0.0), tau, share


def bootstrap_ci(rows: Rows, s: Structure, mask: np.ndarray, search: Optional[str],
                 block_rows: int, seed: int) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Moving-block bootstrap over contiguous held-in rows: ci95 of the linear parameters
    (``2 x p``) and, with a search, of the nonlinear value (delay periods or V_lim)."""
    idx_all = np.flatnonzero(mask)
    n = idx_all.size
    block = int(max(1, min(block_rows, n)))
    if search is None:
        W, y = s.matrix(rows)[idx_all], rows.y(s.delay, s.vlim)[idx_all]
        boot = RA.block_bootstrap(W, y, block, BOOT_DRAWS, seed)
        return np.percentile(boot, [2.5, 97.5], axis=0), None
    rng = np.random.default_rng(seed)
    nb = int(math.ceil(n / block))
    lin, nl = [], []
    base = replace(s, delay=0) if search == "delay" else replace(s, vlim=None)
    for _ in range(BOOT_DRAWS_NONLINEAR):
        starts = rng.integers(0, n - block + 1, size=nb)
        pick = idx_all[(starts[:, None] + np.arange(block)[None, :]).ravel()[:n]]
        m = np.zeros(rows.t.size, int)
        np.add.at(m, pick, 1)
        # a weighted fit: rows drawn k times count k times (sqrt weights in least squares)
        sw = np.sqrt(m.astype(float))
        sub = Rows(t=rows.t, cols={k: v * sw for k, v in rows.cols.items()},
                   valid=rows.valid, held_in=m > 0, held_out=rows.held_out,
                   row_dt=rows.row_dt, rec=rows.rec, options=rows.options, x=rows.x,
                   v=rows.v, u=rows.u)
        sub.y_cache = {k: v * sw for k, v in rows.y_cache.items()}
        _orig_y = sub.y

        def yw(delay=0, vlim=None, _o=_orig_y, _sw=sw, _r=rows):
            key = (int(delay), None if vlim is None else round(float(vlim), 9))
            if key not in sub.y_cache:
                sub.y_cache[key] = _r.y(delay, vlim) * _sw
            return sub.y_cache[key]

        sub.y = yw  # type: ignore[assignment]
        ss, th, _ = fit_with_search(sub, base, m > 0, search)
        lin.append(th)
        nl.append(ss.delay if search == "delay" else ss.vlim)
    return (np.percentile(np.asarray(lin), [2.5, 97.5], axis=0),
            np.percentile(np.asarray(nl, float), [2.5, 97.5]))


def breakaway(rec: RA.AxisRecording, offset: float, coulomb: float, seed: int = SEED
              ) -> Dict[str, Any]:
    """Break-away force from sticks: runs where the encoder reading holds still for at least
    ``STICK_MIN_S`` and the axis then moves; the largest ``|tau - offset|`` in the stick is a
    lower bound of the static friction, the peak just before motion its estimate.

    Identified (a value and a bootstrap ci95 over the events) only with three events or more
    whose peaks exceed the Coulomb friction by more than their scatter; otherwise null: the
    record shows no break-away distinct from sliding friction."""
    q = np.asarray(rec.q, float)
    f = np.asarray(rec.force, float) - offset
    still = np.r_[False, np.diff(q) == 0.0]
    nmin = max(3, int(round(STICK_MIN_S / rec.dt)))
    peaks = []
    for a, b in segments(still):
        if b - a >= nmin and b < q.size - 1:
            peaks.append(float(np.max(np.abs(f[a:b + 1]))))
    out: Dict[str, Any] = {"events": len(peaks), "value": None, "ci95": None}
    if len(peaks) < 3:
        out["why_null"] = f"{len(peaks)} stick/break-away event(s) (needs 3)"
        return out
    p = np.asarray(peaks)
    rng = np.random.default_rng(seed)
    boot = np.median(rng.choice(p, size=(500, p.size), replace=True), axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    out["median_peak_N"] = float(np.median(p))
    if lo <= coulomb * 1.02:
        out["why_null"] = (f"break-away peaks (median {np.median(p):.3g} N, ci95 "
                           f"[{lo:.3g}, {hi:.3g}]) not distinct from the Coulomb friction "
                           f"{coulomb:.3g} N")
        return out
    out.update(value=float(np.median(p)), ci95=[float(lo), float(hi)])
    return out
