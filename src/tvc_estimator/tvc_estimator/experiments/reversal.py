"""Lost motion (backlash) from a slow, small-amplitude triangle of the actuator position.

The nonlinear model (Fig. 5) has backlash in the screw and the mount between the resolver
(on the screw, so x1 is nut translation) and the load cell. When x1 reverses, the nut first
crosses the gap: the load cell reads no transmitted force (only its own zero) until contact
is made on the other side, then the force jumps to the new direction's friction (and
gravity) level. The motor travel between the reversal and that re-engagement is the lost
motion, an estimate of the backlash width as nut translation (it is what shifts the
resonance at low amplitude, Figs. 8-10).

:func:`lost_motion` finds each reversal of x1, fits a two-level step (dead band, then engaged)
to the load force as a function of the travel since the reversal (least-squares change
point; the engaged part may drift linearly), and reports the travel at the step: mean and
Student-t CI over reversals, both directions separately in ``details``. It says so when no
dead band is resolved (lost motion below the resolver's resolution). A force overshoot right
after re-engagement (static friction of the load breaking away) is reported as the
break-away force when it stands out of the noise.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional

import numpy as np

from .result import (
    ExperimentError,
    ExperimentResult,
    check_positive,
    check_signals,
    make_estimate,
    moving_average,
    noise_std,
    sample_period,
    schmitt_lobes,
)

__all__ = ["find_reversals", "lost_motion", "RESOLVER_STEP"]

RESOLVER_STEP = 5.08e-3 / 4096        # 12 bits per screw revolution, 5.08 mm lead


def find_reversals(t, x1, hysteresis: Optional[float] = None,
                   resolver_step: float = RESOLVER_STEP) -> List[Dict]:
    """Reversals (turning points) of a triangle-like position record.

    Lobes of ``x1`` about the middle of its range are separated with hysteresis (default:
    20 % of the half-range, at least 10 resolver steps); the extremum of each closed lobe is
    a reversal, its index the middle of the samples at the extreme (quantised plateau).

    Returns
    -------
    list of dict
        ``index``, ``t``, ``x``, ``kind`` (``"top"``: motion turns negative, ``"bottom"``:
        turns positive), in time order.
    """
    t, s = check_signals(t, min_samples=20, x1=x1)
    x = s["x1"]
    mid = 0.5 * (np.max(x) + np.min(x))
    half = 0.5 * np.ptp(x)
    if half < 10 * resolver_step:
        raise ExperimentError(
            f"x1 moves only {2 * half:.3g} m (< 20 resolver steps); command a larger triangle")
    h = hysteresis if hysteresis is not None else max(0.2 * half, 10 * resolver_step)
    lobes = schmitt_lobes(x - mid, h)
    out = []
    for a, b, sg in lobes:
        seg = sg * x[a:b]
        ext = np.max(seg)
        where = np.flatnonzero(seg >= ext - 0.5 * resolver_step)
        if where.size == 0:
            continue
        first, last = a + int(where[0]), a + int(where[-1])
        if first == 0 or last >= x.size - 1 or b >= x.size:
            continue                       # extremum at a record edge: not a reversal
        i = (first + last) // 2
        out.append({"index": int(i), "first": first, "last": last, "t": float(t[i]),
                    "x": float(x[i]), "kind": "top" if sg > 0 else "bottom"})
    return out


def _change_point(y: np.ndarray, min_tail: int):
    """Best split of ``y`` into a constant level then a straight line (least squares).

    The first part is the dead band (contact lost: the load cell reads its zero); the
    second is the engaged force, allowed to drift linearly (the velocity still settling,
    the gravity spring changing with position) so that a drift is not mistaken for a step.
    ``m = 0`` means no dead band. Returns (m, level1, level2_at_split, sse, sse_without_split).
    """
    n = y.size
    k = np.arange(n, dtype=float)
    # suffix sums for the line fit over y[m:]
    def suffix(v):
        return np.concatenate([np.cumsum(v[::-1])[::-1], [0.0]])
    S0 = suffix(np.ones(n))
    Sk = suffix(k)
    Skk = suffix(k * k)
    Sy = suffix(y)
    Sky = suffix(k * y)
    Syy = suffix(y * y)
    P1 = np.concatenate([[0.0], np.cumsum(y)])
    P2 = np.concatenate([[0.0], np.cumsum(y * y)])
    m = np.arange(0, n - min_tail + 1)
    if m.size == 0:
        return 0, float("nan"), float(np.mean(y)), float("nan"), float("nan")
    det = S0[m] * Skk[m] - Sk[m] ** 2
    det = np.where(det > 0, det, np.nan)
    # line: beta = M^-1 [Sy, Sky]; sse = Syy - [Sy Sky] beta
    b0 = (Skk[m] * Sy[m] - Sk[m] * Sky[m]) / det
    b1 = (S0[m] * Sky[m] - Sk[m] * Sy[m]) / det
    sse2 = Syy[m] - (b0 * Sy[m] + b1 * Sky[m])
    with np.errstate(invalid="ignore", divide="ignore"):
        sse1 = np.where(m > 0, P2[m] - P1[m] ** 2 / np.maximum(m, 1), 0.0)
    sse = sse1 + sse2
    i = int(np.nanargmin(sse))
    mm = int(m[i])
    lvl1 = float(P1[mm] / mm) if mm > 0 else float("nan")
    lvl2 = float(b0[i] + b1[i] * mm)
    return mm, lvl1, lvl2, float(sse[i]), float(sse[0])


def lost_motion(t, x1, load_force, *, resolver_step: float = RESOLVER_STEP,
                k: Optional[float] = None, noise: Optional[float] = None,
                window_fraction: float = 0.5, min_reversals: int = 2,
                min_evidence: float = 30.0) -> ExperimentResult:
    """Lost motion at the reversals of a slow small-amplitude triangle.

    Parameters
    ----------
    t : array_like
        Times [s].
    x1 : array_like
        ``actuator_position`` [m] (resolver: nut translation), a slow triangle.
    load_force : array_like
        ``load_force`` Ft [N].
    resolver_step : float
        Resolver resolution [m] (12 bits per revolution of a 5.08 mm lead: 1.24e-6 m).
    k : float, optional
        Spring rate [N/m]; when given, the elastic travel |dF|/k that unloading and reloading
        the spring takes is subtracted from each lost motion.
    noise : float, optional
        Load-cell noise rms [N]; default estimated from the record.
    window_fraction : float
        Part of each leg after the reversal searched for the re-engagement.
    min_reversals : int
        Fewest resolved reversals for a result.
    min_evidence : float
        Least reduction of the squared residuals, in units of the noise variance, for a
        dead band to be accepted at a reversal (guards against splitting noise or drift).

    Returns
    -------
    ExperimentResult
        Estimates ``lost_motion`` [m] (mean over reversals, Student-t CI), and
        ``breakaway_force`` [N] when a re-engagement overshoot is visible. Flags
        ``dead_band_resolved``, ``n_reversals``, ``load_cell_zero_N`` (force read inside the
        dead band), ``asymmetry`` (top minus bottom mean lost motion) and
        ``breakaway_visible``. ``details["reversals"]``: per-reversal table.
    """
    t, s = check_signals(t, min_samples=50, x1=x1, load_force=load_force)
    x, F = s["x1"], s["load_force"]
    check_positive(resolver_step=resolver_step)
    if not 0 < window_fraction <= 1:
        raise ExperimentError("window_fraction must be in (0, 1]")
    if k is not None:
        check_positive(k=k)
    sig = float(noise) if noise is not None else noise_std(F, order=1)
    sig = max(sig, 1e-12)
    revs = find_reversals(t, x, resolver_step=resolver_step)
    if len(revs) < min_reversals:
        raise ExperimentError(
            f"found {len(revs)} reversals of x1; need at least {min_reversals} - command more "
            "triangle cycles")
    dt = sample_period(t)
    rows = [_reversal(x, F, revs, j, resolver_step, window_fraction, sig, dt, k, min_evidence)
            for j in range(len(revs))]
    good = [rw for rw in rows if rw.get("resolved")]
    if len(good) < min_reversals:
        raise ExperimentError(
            f"only {len(good)} usable reversals; need {min_reversals} - lengthen the legs")
    return _lost_motion_result(rows, good, resolver_step, sig)


def _reversal(x: np.ndarray, F: np.ndarray, revs: List[Dict], j: int, resolver_step: float,
              window_fraction: float, sig: float, dt: float, k: Optional[float],
              min_evidence: float) -> Dict:
    """One reversal: the dead band after it (a change point in the force against the travel
    since the reversal, kept when the evidence is strong enough), the lost motion less the
    elastic travel, and the break-away overshoot."""
    r = revs[j]
    i_next = revs[j + 1]["first"] if j + 1 < len(revs) else x.size
    s_new = -1.0 if r["kind"] == "top" else 1.0
    x_ext = x[r["index"]]
    # travel since the reversal; start once the resolver has left the extreme step
    stop = r["last"] + int(window_fraction * (i_next - r["last"]))
    idx = np.arange(r["last"], max(r["last"] + 1, stop))
    u = s_new * (x[idx] - x_ext)
    moved = np.flatnonzero(u >= 0.5 * resolver_step)
    if moved.size < 20:
        return {"t": r["t"], "kind": r["kind"], "resolved": False,
                "reason": "too few samples after the reversal"}
    start = int(moved[0])
    idx, u = idx[start:], u[start:]
    y = F[idx]
    # force before the reversal: last 30 % of the previous leg
    prev_first = revs[j - 1]["last"] if j > 0 else 0
    pb = F[max(prev_first, r["first"] - int(0.3 * (r["first"] - prev_first))):r["first"]]
    f_before = float(np.median(pb)) if pb.size else float("nan")
    m, lvl1, lvl2, sse, sse0 = _change_point(y, min_tail=max(10, y.size // 4))
    # Evidence for a dead band: the fit improvement of the split, in noise variances.
    # A pure-noise record reaches ~10-15 (the split is searched over every sample);
    # a real dead band of m samples and step D gives ~ m D^2 / sigma^2.
    evidence = (sse0 - sse) / sig ** 2 if m > 0 else 0.0
    resolved_step = bool(m > 0 and evidence > min_evidence)
    if not resolved_step:
        m, lvl1 = 0, float("nan")
        kk = np.arange(y.size, dtype=float)
        lvl2 = float(np.polyval(np.polyfit(kk, y, 1), 0.0))
    lm = 0.5 * (u[m - 1] + u[m]) if m > 0 else 0.0
    # travel per sample at the split: the re-engagement is only located to this
    du = abs(float(u[m] - u[m - 1])) if m > 0 else 0.0
    elastic = abs(lvl2 - f_before) / k if (k is not None and np.isfinite(f_before)) else 0.0
    row = {"t": r["t"], "kind": r["kind"], "resolved": True,
           "lost_motion": max(lm - elastic, 0.0),
           "lost_motion_raw": lm, "samples_in_band": int(m), "force_before": f_before,
           "force_in_band": float(lvl1) if m > 0 else float("nan"),
           "force_after": float(lvl2), "band_distinct": bool(resolved_step),
           "evidence": float(evidence), "travel_per_sample": du}
    # break-away: overshoot of the smoothed force just after re-engagement
    w = max(3, int(round(0.01 / dt)) | 1)
    ys = moving_average(y, w)
    seg = ys[m:m + max(w * 4, int(0.1 * (y.size - m)))]
    ref = lvl1 if m > 0 else f_before
    sgn = math.copysign(1.0, lvl2 - ref) if np.isfinite(ref) and lvl2 != ref else 1.0
    if seg.size:
        over = float(np.max(sgn * (seg - lvl2)))
        row["overshoot_N"] = over
        row["breakaway_visible"] = bool(over > 4 * sig / math.sqrt(w))
        zero = lvl1 if (m > 0 and resolved_step) else 0.0
        row["breakaway_force"] = float(abs(lvl2 + sgn * over - zero))
    return row


def _lost_motion_result(rows: List[Dict], good: List[Dict], resolver_step: float,
                        sig: float) -> ExperimentResult:
    """The mean lost motion over the usable reversals (with the resolver's and the
    sampling's shared errors), whether a dead band is resolved, the break-away force."""
    lms = np.array([rw["lost_motion"] for rw in good])
    n = lms.size
    mean = float(np.mean(lms))
    sd = float(np.std(lms, ddof=1)) if n > 1 else float("nan")
    # A periodic protocol repeats the turning points at the same positions and sampling
    # phases, so the resolver's quantisation of the extreme and the sample granularity of
    # the re-engagement are shared errors, not averaged over reversals: add both as
    # systematic uniform terms (q^2 + du^2) / 12.
    du = float(np.mean([rw["travel_per_sample"] for rw in good]))
    se = math.sqrt((sd ** 2 if np.isfinite(sd) else 0.0) / n
                   + (resolver_step ** 2 + du ** 2) / 12)
    est = {"lost_motion": make_estimate("lost_motion", mean, "m", se, "mean over reversals",
                                        n - 1 if n > 1 else None)}
    lo, hi = est["lost_motion"].ci95
    distinct = [rw["band_distinct"] for rw in good]
    resolved = bool(mean > 2 * resolver_step and lo > resolver_step
                    and np.mean(distinct) >= 0.5)
    flags = {"n_reversals": n, "dead_band_resolved": resolved, "noise_N": sig,
             "resolver_step_m": resolver_step}
    zeros = [rw["force_in_band"] for rw in good if rw["band_distinct"]]
    flags["load_cell_zero_N"] = float(np.mean(zeros)) if zeros else float("nan")
    tops = [rw["lost_motion"] for rw in good if rw["kind"] == "top"]
    bots = [rw["lost_motion"] for rw in good if rw["kind"] == "bottom"]
    if tops and bots:
        flags["asymmetry"] = float(np.mean(tops) - np.mean(bots))
    vis = [rw for rw in good if rw.get("breakaway_visible")]
    flags["breakaway_visible"] = bool(len(vis) >= max(1, n // 2))
    if flags["breakaway_visible"]:
        bf = np.array([rw["breakaway_force"] for rw in vis])
        est["breakaway_force"] = make_estimate(
            "breakaway_force", float(np.mean(bf)), "N",
            float(np.std(bf, ddof=1) / math.sqrt(bf.size)) if bf.size > 1 else float("nan"),
            "mean over reversals", bf.size - 1 if bf.size > 1 else None)
    details = {"reversals": rows,
               "lost_motion_top_m": tops, "lost_motion_bottom_m": bots}
    if resolved:
        msg = (f"lost motion {1e6 * mean:.1f} um (95 % CI {1e6 * lo:.1f}-{1e6 * hi:.1f}) over "
               f"{n} reversals")
    else:
        msg = (f"no dead band resolved: lost motion {1e6 * mean:.2f} um is within the resolver's "
               f"resolution ({1e6 * resolver_step:.2f} um); backlash, if any, is smaller")
        est["lost_motion_upper_bound"] = make_estimate(
            "lost_motion_upper_bound", max(hi, 2 * resolver_step), "m", float("nan"), "bound")
    return ExperimentResult("lost_motion", est, flags, True, msg, details)
