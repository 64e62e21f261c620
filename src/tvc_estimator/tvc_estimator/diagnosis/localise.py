"""Localisation: where (subsystem, window, regime, band) a model's residuals exceed the noise.

Each relation residual is cut into windows (``WINDOW`` s); a window is located when its
residual energy exceeds the expected noise energy significantly. Its ``score`` is its share of
the recording's excess residual energy, its ``regime`` one of :data:`REGIMES` (classified from
the measured signals), its ``band_hz`` the octave band holding most of its excess energy
(``None`` when broadband). :func:`localise` does it for every relation of a fitting context,
multi-scale (0.1 s windows, then 0.5 s, then the whole recording).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from tvc_estimator.diagnosis.context import Context
from tvc_estimator.diagnosis.prepared import Prepared, Relation
from tvc_estimator.diagnosis.relations.mechanics import MECHANICS_BAND
from tvc_estimator.diagnosis.signal_tools import dominant_band, integrated_time, lowpass, whiteness

#: Operating regimes a window is classified into (first match wins, in this order).
REGIMES = {
    "free_ring_down": "within 0.4 s after an impulse-hammer blow (or the drive off)",
    "near_limits": "current or voltage command within 3 % of its limit, or the stroke within "
                   "10 % of its limit",
    "velocity_reversal": "the actuator velocity changes sign in the window",
    "steady_velocity": "moving one way at a near-constant speed (spread < 25 %)",
    "small_amplitude": "moving, position excursion in the window below 0.5 mm",
    "large_amplitude": "moving, position excursion in the window 0.5 mm or more",
    "rest": "actuator at rest (speed below 0.1 mm/s, or moving less than 5 um)",
}


WINDOW = 0.1          # s, localisation window
REST_EXCURSION = 5e-6  # m: less motion than this in a window is rest (a few resolver counts)

#: located entries reported at most (highest significance first)
MAX_LOCATED = 40
#: a relation's windows are located only when the relation as a whole is this significant
RELATION_Z = 6.0


def classify_regime(pr: Prepared, ctrl, i0: int, i1: int) -> str:
    """Regime of samples [i0, i1) of a recording, from the measured signals."""
    t = pr.t
    for b in pr.inputs.hammer:
        if b.t - 0.01 <= t[i1 - 1] and t[i0] <= b.t + b.duration + 0.4:
            return "free_ring_down"
    if getattr(pr.inputs.profile, "mode", None) is not None and \
            str(getattr(pr.inputs.profile.mode, "value", pr.inputs.profile.mode)) == "off":
        return "free_ring_down"
    if pr.Ic is not None and np.max(np.abs(pr.Ic[i0:i1])) >= 0.97 * ctrl.current_limit:
        return "near_limits"
    if pr.V is not None and np.max(np.abs(pr.V[i0:i1])) >= 0.97 * min(
            ctrl.voltage_limit, pr.plant.voltage_limit):
        return "near_limits"
    if np.max(np.abs(pr.x1[i0:i1])) >= 0.9 * ctrl.stroke_limit:
        return "near_limits"
    v = pr.v1[i0:i1]
    vmax = float(np.max(np.abs(v)))
    if vmax < 1e-4 or np.ptp(pr.x1[i0:i1]) < REST_EXCURSION:
        return "rest"
    thr = 0.05 * vmax
    s = np.sign(v[np.abs(v) > thr])
    if s.size and np.any(s != s[0]):
        return "velocity_reversal"
    mean = float(np.mean(np.abs(v)))
    if np.std(v) < 0.25 * mean:
        return "steady_velocity"
    if np.ptp(pr.x1[i0:i1]) < 0.5e-3:
        return "small_amplitude"
    return "large_amplitude"


@dataclass
class Located:
    """A located window: where (recording, subsystem, signal, time span, band, regime) a
    residual exceeds the noise, its share of the excess energy (``score``)."""

    bag: str
    subsystem: str
    signal: str
    t_start: float
    t_end: float
    band_hz: Optional[List[float]]
    regime: str
    score: float
    significance: float = 0.0
    excess_ratio: float = 0.0

    def contract(self) -> Dict[str, Any]:
        """This window as an entry of the contract's ``located`` list (times in s, band in Hz,
        rounded)."""
        return {"bag": self.bag, "subsystem": self.subsystem, "signal": self.signal,
                "t_start": round(self.t_start, 6), "t_end": round(self.t_end, 6),
                "band_hz": None if self.band_hz is None else [round(float(b), 6)
                                                              for b in self.band_hz],
                "regime": self.regime,
                "score": round(float(self.score), 4)}


@dataclass
class RelationSummary:
    """One relation of one recording against its noise: excess, significance, whiteness,
    and its located windows (:func:`window_scan`)."""

    bag: str
    subsystem: str
    n: int
    noise_var: float
    mean_square: float
    excess_ratio: float          # mean_square / noise_var - 1
    significance: float          # z of the excess energy
    whiteness: Dict[str, float]
    windows: List[Located]


def window_scan(pr: Prepared, rel: Relation, noise_var: float, ctrl,
                window: float = WINDOW, z_min: float = 6.0, excess_min: float = 0.05
                ) -> RelationSummary:
    """Excess residual energy of a relation per window; located windows and the summary."""
    r = np.where(rel.valid, rel.r, 0.0)
    ok = rel.valid
    n_ok = int(ok.sum())
    ms = float(np.sum(r * r) / max(n_ok, 1))
    # small floor: a relation that is exact (controller) must not divide by zero
    floor = max(noise_var, 1e-12 * max(ms, 1e-30), 1e-24)
    # residual noise of the averaged relations is correlated over ~2 samples
    c = 2.0
    z_all = (ms / floor - 1.0) * math.sqrt(n_ok / (2.0 * c)) if n_ok else 0.0
    nw = max(1, int(round(window / pr.T)))
    edges = list(range(0, len(r), nw))
    wins = []
    excess_total = 0.0
    rows = []
    for a in edges:
        b = min(len(r), a + nw)
        m = ok[a:b]
        k = int(m.sum())
        if k < nw // 4:
            continue
        e = float(np.sum(r[a:b][m] ** 2))
        ex = e - k * floor
        z = ex / (floor * math.sqrt(2.0 * c * k))
        rows.append((a, b, k, e, ex, z))
        if ex > 0:
            excess_total += ex
    for a, b, k, e, ex, z in rows:
        if z >= z_min and ex >= excess_min * k * floor and excess_total > 0:
            regime = _window_regime(pr, rel, r, ok, floor, ctrl, a, b)
            band = dominant_band(r[a:b], pr.T, floor)
            wins.append(Located(pr.name, rel.subsystem, rel.signal, float(rel.t[a]),
                                float(rel.t[b - 1] + pr.T), band, regime, ex / excess_total,
                                z, ex / (k * floor)))
    wh = whiteness(r[ok]) if n_ok > 60 else {"white": True}
    return RelationSummary(pr.name, rel.subsystem, n_ok, floor, ms, ms / floor - 1.0, z_all,
                           wh, wins)


def _window_regime(pr: Prepared, rel: Relation, r: np.ndarray, ok: np.ndarray, floor: float,
                   ctrl, a: int, b: int) -> str:
    """A window's regime; a long window takes the regime of the sub-windows holding most
    of its excess energy."""
    n0 = max(1, int(round(WINDOW / pr.T)))
    if b - a <= 2 * n0:
        i0 = int(np.searchsorted(pr.t, rel.t[a]))
        i1 = max(i0 + 1, int(np.searchsorted(pr.t, rel.t[b - 1])) + 1)
        return classify_regime(pr, ctrl, i0, min(i1, pr.n))
    weight: Dict[str, float] = {}
    for c in range(a, b, n0):
        d = min(b, c + n0)
        m = ok[c:d]
        ex = float(np.sum(r[c:d][m] ** 2)) - int(m.sum()) * floor
        if ex <= 0:
            continue
        i0 = int(np.searchsorted(pr.t, rel.t[c]))
        i1 = max(i0 + 1, int(np.searchsorted(pr.t, rel.t[d - 1])) + 1)
        reg = classify_regime(pr, ctrl, i0, min(i1, pr.n))
        weight[reg] = weight.get(reg, 0.0) + ex
    if not weight:
        return classify_regime(pr, ctrl, 0, pr.n)
    return max(weight, key=weight.get)


def merge_windows(wins: List[Located], T: float) -> List[Located]:
    """Adjacent located windows of one relation with the same regime become one entry."""
    out: List[Located] = []
    for w in sorted(wins, key=lambda w: (w.bag, w.subsystem, w.t_start)):
        last = out[-1] if out else None
        if (last is not None and last.bag == w.bag and last.subsystem == w.subsystem
                and last.regime == w.regime and w.t_start - last.t_end <= 2 * T):
            last.t_end = w.t_end
            last.score += w.score
            last.significance = max(last.significance, w.significance)
            if last.band_hz != w.band_hz:
                if last.band_hz is None or w.band_hz is None:
                    last.band_hz = last.band_hz or w.band_hz
                else:
                    last.band_hz = [min(last.band_hz[0], w.band_hz[0]),
                                    max(last.band_hz[1], w.band_hz[1])]
        else:
            out.append(Located(**w.__dict__))
    return out


# ------------------------------------------------------------------------------------------
# every relation of a fitting context
# ------------------------------------------------------------------------------------------

def _noise_tau(subsystem: str, T: float) -> float:
    """Integrated autocorrelation time of a correct model's residual (samples)."""
    if subsystem == "actuator_mechanics":
        rng = np.random.default_rng(1)
        w = lowpass(rng.standard_normal(40000), T, MECHANICS_BAND)
        return integrated_time(w)
    if subsystem == "pendulum":
        return 2.0
    return 1.0


def localise(ctx: Context, plant, ctrl) -> Tuple[List[Located], List[Dict[str, Any]]]:
    """Located windows of the model's relation residuals (all data), and per-relation
    summaries (whiteness, excess, significance)."""
    located: List[Located] = []
    summaries: List[Dict[str, Any]] = []
    for s, rows in ctx.relations(plant, ctrl, ctx.available).items():
        tau = _noise_tau(s, ctx.period)
        for i, rel in rows:
            pr = ctx.preps[i]
            var = ctx.sigma_at(i, s) ** 2
            # multi-scale: 0.1 s windows; if none stands out alone, 0.5 s; then the whole
            # recording (an effect spread thinly everywhere, e.g. an offset)
            summ = None
            for width in (WINDOW, 0.5, max(pr.t[-1] - pr.t[0], 0.5) + pr.T):
                sc = window_scan(pr, rel, var, ctrl, window=width,
                                 z_min=6.0 * math.sqrt(tau))
                if summ is None:
                    summ = sc
                if sc.windows:
                    summ.windows = sc.windows
                    break
            z = summ.excess_ratio * math.sqrt(summ.n / (2.0 * tau)) if summ.n else 0.0
            if s == "controller" and ctx.controller_exact:
                big = float(np.max(np.abs(rel.r[rel.valid]))) if rel.valid.any() else 0.0
                z = math.inf if big > 1e-3 else 0.0
            summaries.append({"bag": pr.name, "subsystem": s, "samples": summ.n,
                              "rms": math.sqrt(summ.mean_square), "unit": rel.unit,
                              "noise_rms": math.sqrt(var), "excess_ratio": summ.excess_ratio,
                              "z": z if math.isfinite(z) else 1e9,
                              "whiteness": summ.whiteness})
            if z >= RELATION_Z:
                located.extend(summ.windows)
    located = merge_windows(located, ctx.period)
    located.sort(key=lambda w: -w.significance)
    return located[:MAX_LOCATED], summaries
