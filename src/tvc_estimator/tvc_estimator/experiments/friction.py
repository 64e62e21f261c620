"""Friction from constant-velocity (triangular position profile) experiments, Figs. 6 and 7.

The mechanical model (Fig. 3) is type 1: at constant velocity neither inertia nor the spring
matters, so the motor force ``F = k_t I / N`` (eq. 9) balances friction only. With the
actuator driving the pendulum the friction is that of the rigid-body model, ``b1 + b2``.

For each pair of steady segments of opposite velocity the friction current is half the
difference of the two mean currents, which is the paper's "average of the absolute values"
and is independent of a dc offset in the current sensor. Optionally (default) a term linear
in position is fitted jointly over the pair so that a position-dependent load (the
pendulum's gravity spring ``k2``, eq. 12) does not leak into the friction when the two
segments cover slightly different stroke.

The points ``(|v|, friction current)`` are fitted twice (Fig. 7): through the origin
(viscous only, ``I = (b / (k_t/N)) v``) and with a static offset (``I = I_c + (b/(k_t/N)) v``,
Coulomb friction ``F_c = I_c k_t / N``).

The alternatives for splitting ``b1 + b2`` are here too: the same experiment with the
actuator detached gives ``b1`` (:func:`actuator_only_friction`), and with the actuator
attached the load-cell force at constant velocity is the pendulum's friction, giving ``b2``
(:func:`pendulum_damping_from_load_cell`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy import ndimage, signal, stats

from .result import (
    Estimate,
    ExperimentError,
    ExperimentResult,
    check_positive,
    check_signals,
    linear_fit,
    make_estimate,
    moving_average,
    noise_std,
    sample_period,
)

__all__ = [
    "Segment",
    "velocity_from_position",
    "steady_segments",
    "friction_points",
    "fit_friction",
    "friction_from_triangles",
    "actuator_only_friction",
    "pendulum_damping_from_load_cell",
]


@dataclass(frozen=True)
class Segment:
    """A constant-velocity stretch ``[start, stop)`` of a record."""

    start: int
    stop: int
    t_start: float
    t_end: float
    velocity: float
    velocity_std: float

    @property
    def duration(self) -> float:
        """The stretch's length [s]."""
        return self.t_end - self.t_start


def velocity_from_position(t, position, window: float = 0.02) -> np.ndarray:
    """Velocity [m/s] from a (quantised) position by a Savitzky-Golay first derivative.

    Parameters
    ----------
    t : array_like
        Times [s], uniformly sampled.
    position : array_like
        Position [m], e.g. ``actuator_position`` x1.
    window : float
        Length of the local straight-line fit [s]; longer averages the resolver quantisation
        more but smears the reversals.
    """
    t, s = check_signals(t, min_samples=7, position=position)
    x = s["position"]
    dt = sample_period(t)
    n = int(round(window / dt))
    n = max(5, n | 1)
    if n > len(x):
        n = len(x) if len(x) % 2 == 1 else len(x) - 1
    if n < 5:
        raise ExperimentError("record too short to differentiate position; record longer")
    return signal.savgol_filter(x, n, 1, deriv=1, delta=dt, mode="interp")


def steady_segments(t, velocity, min_duration: float = 0.2, rel_tol: float = 0.05,
                    min_speed: Optional[float] = None) -> List[Segment]:
    """Find constant-velocity segments automatically.

    A sample is steady when the velocity, smoothed over a quarter of ``min_duration``,
    varies within that window by no more than ``rel_tol`` of its magnitude (plus a noise
    allowance) and its magnitude exceeds ``min_speed``. Runs of steady samples of one sign
    lasting at least ``min_duration`` are segments; samples straying from the run's median
    by more than the tolerance are cut off.

    Parameters
    ----------
    t : array_like
        Times [s].
    velocity : array_like
        ``actuator_velocity`` v1 [m/s], or the derivative of x1
        (:func:`velocity_from_position`).
    min_duration : float
        Shortest segment [s].
    rel_tol : float
        Allowed relative velocity variation within a segment.
    min_speed : float, optional
        Smallest |v| that counts as moving [m/s]; default from the noise level and 2 % of
        the record's peak speed.

    Returns
    -------
    list of Segment
        In time order.
    """
    t, s = check_signals(t, min_samples=20, velocity=velocity)
    v = s["velocity"]
    check_positive(min_duration=min_duration, rel_tol=rel_tol)
    dt = sample_period(t)
    w = max(3, int(round(0.25 * min_duration / dt)) | 1)
    if w >= len(v):
        raise ExperimentError(
            f"record ({t[-1] - t[0]:.3g} s) is shorter than min_duration={min_duration} s; "
            "record longer or lower min_duration")
    vs = moving_average(v, w)
    sig = noise_std(v, order=1) / np.sqrt(w)
    tol_abs = 6.0 * sig
    if min_speed is None:
        min_speed = max(10.0 * sig, 0.02 * float(np.max(np.abs(vs))))
    rng = ndimage.maximum_filter1d(vs, w) - ndimage.minimum_filter1d(vs, w)
    steady = (rng <= rel_tol * np.abs(vs) + tol_abs) & (np.abs(vs) > min_speed)
    sign = np.sign(vs) * steady
    segments: List[Segment] = []
    # runs of constant non-zero sign
    change = np.flatnonzero(np.diff(sign) != 0) + 1
    bounds = np.concatenate([[0], change, [len(v)]])
    min_n = int(np.ceil(min_duration / dt))
    for a, b in zip(bounds[:-1], bounds[1:]):
        if sign[a] == 0 or b - a < min_n:
            continue
        med = float(np.median(vs[a:b]))
        ok = np.abs(vs[a:b] - med) <= rel_tol * abs(med) + tol_abs
        # longest contiguous run of ok samples
        idx = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
        starts, stops = idx[0::2], idx[1::2]
        if starts.size == 0:
            continue
        j = int(np.argmax(stops - starts))
        a2, b2 = a + int(starts[j]), a + int(stops[j])
        if b2 - a2 < min_n:
            continue
        seg_v = v[a2:b2]
        segments.append(Segment(start=a2, stop=b2, t_start=float(t[a2]), t_end=float(t[b2 - 1]),
                                velocity=float(np.mean(seg_v)),
                                velocity_std=float(np.std(seg_v))))
    return segments


def _pair_segments(segments: Sequence[Segment], speed_match: float
                   ) -> List[Tuple[Segment, Segment]]:
    """Pair time-adjacent segments of opposite sign and similar speed (each used once)."""
    pairs = []
    i = 0
    while i < len(segments) - 1:
        a, b = segments[i], segments[i + 1]
        sa, sb = abs(a.velocity), abs(b.velocity)
        if np.sign(a.velocity) != np.sign(b.velocity) and \
                abs(sa - sb) <= speed_match * max(sa, sb):
            pairs.append((a, b))
            i += 2
        else:
            i += 1
    return pairs


def _pair_level(a: Segment, b: Segment, y: np.ndarray, x: Optional[np.ndarray],
                v: np.ndarray,
                trim_start: float, trim_end: float, position_correction: bool
                ) -> Dict[str, float]:
    """Friction level from one opposite-velocity pair.

    Fits ``y = c0 + s f + g x`` over the two trimmed segments (``s = sign(v)``, ``x`` the
    position) and returns ``f`` with its standard error: ``f`` is half the difference of the
    two direction means at equal position, i.e. friction with any dc offset ``c0`` and any
    position-proportional load ``g x`` removed. ``offset`` is ``c0`` at ``x = 0`` (the
    sensor's dc offset when the position load is a spring about x = 0).
    """
    idx, sgn = [], []
    for seg in (a, b):
        n = seg.stop - seg.start
        lo = seg.start + int(round(trim_start * n))
        hi = seg.stop - int(round(trim_end * n))
        if hi - lo < 5:
            lo, hi = seg.start, seg.stop
        idx.append(np.arange(lo, hi))
        sgn.append(np.full(hi - lo, np.sign(seg.velocity)))
    ii = np.concatenate(idx)
    ss = np.concatenate(sgn)
    cols = [np.ones(ii.size), ss]
    use_pos = position_correction and x is not None
    xm = 0.0
    if use_pos:
        xp = x[ii]
        xm = float(np.mean(xp))
        if np.ptp(xp) > 0:
            cols.append(xp - xm)
        else:
            use_pos = False
    X = np.column_stack(cols)
    fit = linear_fit(X, y[ii])
    f = float(fit.coef[1])
    f_std = float(max(fit.std[1], 0.0))
    # Steady state is approached, never reached: the level of the late halves of the two legs
    # differs from that of the whole legs by the remaining transient. That difference is
    # carried as a systematic uncertainty (and reported as transient_drift), not ignored.
    late = np.concatenate([ix[ix.size // 2:] for ix in idx])
    s_late = np.concatenate([sg[sg.size // 2:] for sg in sgn])
    if late.size > len(cols) + 5 and np.unique(s_late).size == 2:
        cols_l = [np.ones(late.size), s_late]
        if use_pos:
            cols_l.append(x[late] - xm)
        f_late = float(linear_fit(np.column_stack(cols_l), y[late]).coef[1])
        drift = abs(f_late - f)
    else:
        drift = 0.0
    f_std = float(math.hypot(f_std, drift))
    g = float(fit.coef[2]) if use_pos else 0.0
    return {
        "friction": f,
        "friction_std": f_std,
        "transient_drift": drift,
        # direction-independent level extrapolated to x1 = 0: the sensor's dc offset
        "offset": float(fit.coef[0]) - g * xm,
        "position_gain": g,
        # speed over the same (trimmed) samples as the level
        "speed": float(np.mean(np.abs(v[ii]))),
        "n_samples": int(ii.size),
        "t_start": a.t_start,
        "t_end": b.t_end,
    }


def _split_records(t, *signals):
    """Accept one record (arrays) or several (sequences of arrays); return list of tuples."""
    first = t
    multi = isinstance(first, (list, tuple)) and len(first) > 0 and np.ndim(first[0]) == 1
    if not multi:
        return [(t,) + tuple(signals)]
    n = len(t)
    for s in signals:
        if s is not None and (not isinstance(s, (list, tuple)) or len(s) != n):
            raise ExperimentError(
                "t is a list of records but another signal is not a list of the same length; "
                "pass one array per record for every signal")
    return [tuple([t[i]] + [None if s is None else s[i] for s in signals]) for i in range(n)]


def friction_points(t, x1, y, *, velocity=None, min_duration: float = 0.2,
                    rel_tol: float = 0.05, trim_start: float = 0.25, trim_end: float = 0.05,
                    speed_match: float = 0.15, position_correction: bool = True,
                    velocity_window: float = 0.02, known_stiffness: float = 0.0
                    ) -> List[Dict[str, float]]:
    """(speed, friction level) points from one or several triangle-profile records.

    Parameters
    ----------
    t, x1, y : array_like or list of array_like
        Times [s], actuator position x1 [m] and the force-like signal (motor current [A] or
        load force [N]); lists for several records.
    velocity : array_like or list, optional
        v1 [m/s]; default: derivative of x1 (:func:`velocity_from_position`).
    min_duration, rel_tol
        Passed to :func:`steady_segments`.
    trim_start, trim_end : float
        Fractions of each segment dropped at its start (settling after the reversal, Fig. 6)
        and end.
    speed_match : float
        Largest relative speed difference for two segments to form a pair.
    position_correction : bool
        Fit a term linear in x1 over each pair (removes the gravity spring's contribution).
    known_stiffness : float
        A position-proportional load known beforehand (the gravity spring k2 of eq. 12, from
        design data), in units of ``y`` per metre: ``known_stiffness * x1`` is subtracted
        from ``y``. Prefer it to ``position_correction`` in closed loop: the loop follows a
        ramp with a slowly decaying velocity error (the PID integral's pole near 3.5 1/s, the
        paper's "suboptimal" loop), which a fitted position term partly absorbs; on the paper's
        rig that biased b1 + b2 by +0.4 %, against -0.06 % with the known spring.

    Returns
    -------
    list of dict
        One per pair: ``speed``, ``friction``, ``friction_std``, ``offset``,
        ``position_gain``, ``n_samples``, ``t_start``, ``t_end``.
    """
    points: List[Dict[str, float]] = []
    records = _split_records(t, x1, y, velocity)
    for k, (tr, xr, yr, vr) in enumerate(records):
        tr, s = check_signals(tr, min_samples=50, x1=xr, y=yr, velocity=vr)
        v = s["velocity"]
        if v is None:
            if s["x1"] is None:
                raise ExperimentError(
                    "pass x1 or velocity so constant-velocity segments can be found")
            v = velocity_from_position(tr, s["x1"], velocity_window)
        y_level = s["y"]
        if known_stiffness:
            if s["x1"] is None:
                raise ExperimentError("known_stiffness needs x1")
            y_level = y_level - known_stiffness * s["x1"]
        segs = steady_segments(tr, v, min_duration=min_duration, rel_tol=rel_tol)
        for a, b in _pair_segments(segs, speed_match):
            p = _pair_level(a, b, y_level, s["x1"], v, trim_start, trim_end,
                            position_correction)
            p["record"] = k
            points.append(p)
    return points


def _fit_block(speed: np.ndarray, level: np.ndarray, scale: float, unit_level: str,
               name_b: str, name_c: str) -> Tuple[Dict[str, Estimate], Dict, Dict]:
    """Origin and offset fits of level vs speed; returns estimates, flags, details."""
    est: Dict[str, Estimate] = {}
    flags: Dict = {}
    details: Dict = {}
    n = speed.size
    # Fit 1: through the origin (viscous only)
    f0 = linear_fit(speed[:, None], level)
    est[name_b] = make_estimate(name_b, f0.coef[0] * scale, "N s/m", f0.std[0] * scale,
                                "regression", dof=f0.dof)
    flags["origin_fit_rms"] = float(np.sqrt(np.mean(f0.residuals ** 2)))
    details["origin_fit"] = {"slope": float(f0.coef[0]), "slope_std": float(f0.std[0]),
                             "residuals": f0.residuals.tolist()}
    spread = (np.max(speed) - np.min(speed)) / max(np.max(speed), 1e-300)
    if n >= 3 and spread >= 0.2:
        X = np.column_stack([np.ones(n), speed])
        f1 = linear_fit(X, level)
        est[name_b + "_offset_fit"] = make_estimate(name_b + "_offset_fit", f1.coef[1] * scale,
                                                    "N s/m", f1.std[1] * scale, "regression",
                                                    dof=f1.dof)
        est[name_c] = make_estimate(name_c, f1.coef[0] * scale, "N", f1.std[0] * scale,
                                    "regression", dof=f1.dof)
        lo, hi = est[name_c].ci95
        flags["offset_significant"] = bool(lo > 0 or hi < 0)
        flags["offset_fit_rms"] = float(np.sqrt(np.mean(f1.residuals ** 2)))
        details["offset_fit"] = {"intercept": float(f1.coef[0]), "slope": float(f1.coef[1]),
                                 "residuals": f1.residuals.tolist()}
        flags["preferred_fit"] = "offset" if flags["offset_significant"] else "origin"
        # Curvature test (Fig. 7: "a viscous-friction model is not completely accurate")
        if n >= 4 and len(np.unique(np.round(speed, 12))) >= 3:
            Xq = np.column_stack([np.ones(n), speed, speed ** 2])
            fq = linear_fit(Xq, level)
            tq = fq.coef[2] / fq.std[2] if fq.std[2] > 0 else np.inf
            p = 2 * stats.t.sf(abs(tq), fq.dof)
            flags["curvature_p_value"] = float(p)
            flags["nonlinear"] = bool(p < 0.01)
        else:
            flags["nonlinear"] = False
    else:
        flags["offset_significant"] = False
        flags["preferred_fit"] = "origin"
        flags["nonlinear"] = False
        flags["offset_fit_skipped"] = (
            "fewer than 3 points" if n < 3 else "speeds span less than 20 %; run more speeds")
    return est, flags, details


def fit_friction(speeds, friction_levels, k_t_over_N: float = 1.0, *,
                 level_unit: str = "A", name_b: str = "b1_plus_b2",
                 name_c: str = "F_coulomb", experiment: str = "friction") -> ExperimentResult:
    """Fit friction level vs speed with and without a static offset (Fig. 7).

    Parameters
    ----------
    speeds : array_like
        |v| of each point [m/s].
    friction_levels : array_like
        Friction current [A] (then ``k_t_over_N`` = k_t/N [N/A], eq. 9) or friction force
        [N] (then ``k_t_over_N`` = 1).
    name_b, name_c : str
        Names of the viscous coefficient and the Coulomb force estimates.

    Returns
    -------
    ExperimentResult
        Estimates ``name_b`` (origin fit, ``b = slope k_t/N``), ``name_b + "_offset_fit"``
        and ``name_c`` (``F_c = offset k_t/N``), with regression std and Student-t 95 % CI.
        Flags: ``offset_significant``, ``nonlinear`` (significant curvature),
        ``preferred_fit``, residual rms of both fits.
    """
    sp = np.asarray(speeds, dtype=float).ravel()
    lv = np.asarray(friction_levels, dtype=float).ravel()
    if sp.size != lv.size:
        raise ExperimentError(
            f"{sp.size} speeds but {lv.size} friction levels; pass one per point")
    if not (np.all(np.isfinite(sp)) and np.all(np.isfinite(lv))):
        raise ExperimentError("speeds or friction levels contain NaN/inf; drop those points")
    if sp.size < 2:
        raise ExperimentError(
            f"{sp.size} friction point(s); need at least 2 (opposite-velocity pairs), "
            "run more constant-velocity legs")
    if np.any(sp <= 0):
        raise ExperimentError("speeds must be > 0 (use |v| of each pair)")
    scale = check_positive(k_t_over_N=k_t_over_N)["k_t_over_N"]
    est, flags, details = _fit_block(sp, lv, scale, level_unit, name_b, name_c)
    flags["n_points"] = int(sp.size)
    details["speed"] = sp.tolist()
    details["friction_level"] = lv.tolist()
    details["level_unit"] = level_unit
    ok = True
    msg = f"{sp.size} points; preferred fit: {flags['preferred_fit']}"
    if flags.get("nonlinear"):
        msg += "; friction vs speed is curved (viscous model only approximate)"
    return ExperimentResult(experiment=experiment, estimates=est, flags=flags, ok=ok,
                            message=msg, details=details)


def friction_from_triangles(t, x1, current, k_t_over_N: float, *, velocity=None,
                            name_b: str = "b1_plus_b2", name_c: str = "F_coulomb",
                            experiment: str = "friction_triangles",
                            **kwargs) -> ExperimentResult:
    """Rigid-body friction ``b1 + b2`` and Coulomb force from triangle-profile runs (Figs. 6-7).

    Parameters
    ----------
    t, x1, current : array_like or list of array_like
        Times [s], ``actuator_position`` x1 [m] and ``motor_current`` I [A]; a list of
        arrays for several experiments (one speed each, as in the paper).
    k_t_over_N : float
        k_t / N [N/A] (eq. 9), 511.2 for the paper's motor and screw.
    velocity : optional
        ``actuator_velocity`` v1; default the derivative of x1.
    **kwargs
        Passed to :func:`friction_points` (``min_duration``, ``rel_tol``, ``trim_start``,
        ``trim_end``, ``speed_match``, ``position_correction``).

    Returns
    -------
    ExperimentResult
        See :func:`fit_friction`; ``flags["current_offset_A"]`` is the mean dc offset of the
        current seen across pairs; ``details["points"]`` the per-pair table.
    """
    check_positive(k_t_over_N=k_t_over_N)
    pts = friction_points(t, x1, current, velocity=velocity, **kwargs)
    if len(pts) < 2:
        raise ExperimentError(
            f"found {len(pts)} opposite-velocity steady pairs; need at least 2 - check the "
            "record holds constant-velocity legs in both directions (or lower min_duration)")
    res = fit_friction([p["speed"] for p in pts], [p["friction"] for p in pts], k_t_over_N,
                       level_unit="A", name_b=name_b, name_c=name_c, experiment=experiment)
    res.flags["current_offset_A"] = float(np.mean([p["offset"] for p in pts]))
    res.details["points"] = pts
    return _with_transient_systematic(res, pts, (name_b, name_b + "_offset_fit"))


def _with_transient_systematic(res: ExperimentResult, pts: Sequence[Dict[str, float]],
                               names: Sequence[str]) -> ExperimentResult:
    """Widen the slope estimates by the legs' remaining transient (see :func:`_pair_level`).

    The transient biases every point the same way, so the regression's scatter does not see
    it; its mean relative size is a systematic uncertainty of the slope.
    """
    rel = [p.get("transient_drift", 0.0) / abs(p["friction"]) for p in pts if p["friction"]]
    sys_rel = float(np.mean(rel)) if rel else 0.0
    res.flags["transient_systematic_rel"] = sys_rel
    for name in names:
        e = res.estimates.get(name)
        if e is None or sys_rel == 0.0:
            continue
        std = math.hypot(e.std, sys_rel * abs(e.value))
        res.estimates[name] = make_estimate(name, e.value, e.unit, std,
                                            e.method + "+transient")
    return res


def actuator_only_friction(t, x1, current, k_t_over_N: float, **kwargs) -> ExperimentResult:
    """Actuator friction ``b1`` from the same experiment with the pendulum detached.

    Identical analysis to :func:`friction_from_triangles`; with no load attached the viscous
    coefficient is ``b1`` alone (the paper's first alternative for splitting the friction).
    Estimates: ``b1``, ``b1_offset_fit``, ``F_coulomb_1``.
    """
    return friction_from_triangles(t, x1, current, k_t_over_N, name_b="b1",
                                   name_c="F_coulomb_1", experiment="actuator_only_friction",
                                   **kwargs)


def pendulum_damping_from_load_cell(t, velocity, load_force, *, x1=None,
                                    **kwargs) -> ExperimentResult:
    """Pendulum damping ``b2`` from the load cell during constant-velocity runs.

    With the actuator attached, the load cell carries the force transmitted to the pendulum,
    ``Ft = m2 x2'' + b2 x2' + k2 x2`` (eq. 11 driven); at constant velocity the inertia term
    vanishes, so the direction-difference of ``Ft`` over an opposite-velocity pair is the
    pendulum's friction ``b2 |v|`` (plus its Coulomb part). The gravity spring ``k2 x2`` is
    removed by the position term when ``x1`` is given, and by the pair symmetry otherwise.

    Parameters
    ----------
    t : array_like or list
        Times [s].
    velocity : array_like or list, or None
        v1 [m/s]; may be None when ``x1`` is given.
    load_force : array_like or list
        Ft [N].
    x1 : optional
        x1 [m] (enables the position correction and, without ``velocity``, gives it).

    Returns
    -------
    ExperimentResult
        Estimates ``b2`` (origin fit), ``b2_offset_fit``, ``F_coulomb_2`` [N].
    """
    pts = friction_points(t, x1, load_force, velocity=velocity, **kwargs)
    if len(pts) < 2:
        raise ExperimentError(
            f"found {len(pts)} opposite-velocity steady pairs; need at least 2 - check the "
            "record holds constant-velocity legs in both directions")
    res = fit_friction([p["speed"] for p in pts], [p["friction"] for p in pts], 1.0,
                       level_unit="N", name_b="b2", name_c="F_coulomb_2",
                       experiment="pendulum_damping_from_load_cell")
    res.flags["load_cell_offset_N"] = float(np.mean([p["offset"] for p in pts]))
    res.details["points"] = pts
    return _with_transient_systematic(res, pts, ("b2", "b2_offset_fit"))
