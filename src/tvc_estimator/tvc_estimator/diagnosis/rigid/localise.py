"""Localisation on the rigid axis: the force balance's residual in windows (``WINDOW_S``),
each with its regime (the pendulum rig's definitions, as far as this rig shows them), band
and share of the excess energy.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Tuple

import numpy as np

from tvc_estimator.diagnosis.localise import REST_EXCURSION, Located, merge_windows
from tvc_estimator.diagnosis.rigid.relation import SIGNAL, SUBSYSTEM, Rows
from tvc_estimator.diagnosis.signal_tools import dominant_band

#: Localisation window [s] (20 rows of 10 ms).
WINDOW_S = 0.2
#: A window is located when its excess energy has this z and excess ratio.
WINDOW_Z = 6.0
WINDOW_EXCESS = 0.5
#: located windows reported at most (largest share first)
MAX_LOCATED = 20


def classify_regime(rows: Rows, a: int, b: int, v_max: Optional[float]) -> str:
    """Regime of rows [a, b) with :data:`tvc_estimator.diagnosis.localise.REGIMES`'
    definitions (no hammer, no current command on this rig; the stroke limits are not
    known, so near_limits is the drive voltage within 3 % of the controller's clamp)."""
    if v_max is not None and rows.u is not None and np.max(np.abs(rows.u[a:b])) >= 0.97 * v_max:
        return "near_limits"
    v, x = rows.v[a:b], rows.x[a:b]
    vmax = float(np.max(np.abs(v)))
    if vmax < 1e-4 or np.ptp(x) < REST_EXCURSION:
        return "rest"
    s = np.sign(v[np.abs(v) > 0.05 * vmax])
    if s.size and np.any(s != s[0]):
        return "velocity_reversal"
    if np.std(v) < 0.25 * float(np.mean(np.abs(v))):
        return "steady_velocity"
    return "small_amplitude" if np.ptp(x) < 0.5e-3 else "large_amplitude"


def localise(rows: Rows, r: np.ndarray, sigma: float, bag: str, v_max: Optional[float],
             tau_noise: float = 1.0) -> Tuple[List[Located], Dict[str, float]]:
    """Located windows of residual ``r`` (merged when adjacent with one regime), and the
    share of the excess energy per regime."""
    nw = max(2, int(round(WINDOW_S / rows.row_dt)))
    ok = rows.valid
    floor = sigma ** 2
    stats = []
    total = 0.0
    for a in range(0, r.size, nw):
        b = min(r.size, a + nw)
        m = ok[a:b]
        k = int(m.sum())
        if k < nw // 4:
            continue
        e = float(np.sum(r[a:b][m] ** 2))
        ex = e - k * floor
        stats.append((a, b, k, ex, ex / (floor * math.sqrt(2.0 * k * tau_noise))))
        total += max(ex, 0.0)
    wins: List[Located] = []
    by_regime: Dict[str, float] = {}
    for a, b, k, ex, z in stats:
        if ex <= 0 or total <= 0:
            continue
        reg = classify_regime(rows, a, b, v_max)
        by_regime[reg] = by_regime.get(reg, 0.0) + ex / total
        if z >= WINDOW_Z and ex >= WINDOW_EXCESS * k * floor:
            seg = np.where(ok[a:b], r[a:b], 0.0)
            band = dominant_band(seg, rows.row_dt, floor)
            wins.append(Located(bag, SUBSYSTEM, SIGNAL, float(rows.t[a]),
                                float(rows.t[b - 1] + rows.row_dt), band, reg, ex / total,
                                z, ex / (k * floor)))
    return merge_windows(wins, rows.row_dt), by_regime
