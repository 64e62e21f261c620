"""Hammer-impulse ring-down of the transmitted force (the paper's Figs. 9 and 10).

An impulse hammer strikes the pendulum at arm d2; the load cell records the force
transmitted through the actuator, which rings at the mechanical resonance and decays. The
hammer's own load cell gives the impulse area ``int F_h dt``; at the actuator's arm the
equivalent disturbance is ``F_d = F_h d2 / d1`` (eq. 10 as corrected in NOTES.md: torque
balance ``F_h d2 = F_d d1``).

:func:`ring_down` detects each impulse, then fits every ring-down: the damped frequency and
damping ratio from a damped sinusoid (with offset and linear drift, since the slow pendulum
swing rides under the ring), the log decrement over the peaks as a cross-check, and the
per-cycle frequency and amplitude. Backlash makes the spring softer at small amplitude, so
the ring's frequency falls as it decays (Fig. 9): :func:`frequency_vs_amplitude` pools the
per-cycle points and regresses frequency on log amplitude; a significantly positive slope
signals backlash.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
from scipy import optimize, signal

from .result import (
    Estimate,
    ExperimentError,
    ExperimentResult,
    check_positive,
    check_signals,
    jacobian_covariance,
    linear_fit,
    make_estimate,
    noise_std,
    refine_extremum,
    sample_period,
    schmitt_lobes,
)

__all__ = ["detect_impulses", "ring_down", "frequency_vs_amplitude"]

TWO_PI = 2 * math.pi


def detect_impulses(t, hammer_force, threshold: Optional[float] = None,
                    dead_time: float = 0.02) -> List[Dict[str, float]]:
    """Hammer impulses: start/end indices, peak force and area ``int F_h dt`` [N s].

    An impulse starts where ``hammer_force`` (less its median) rises past ``threshold``
    (default: 10 noise rms or 5 % of the largest hit, whichever is larger) and spans the
    samples around it above 2 noise rms. Hits closer than ``dead_time`` [s] are merged
    (hammer bounce).
    """
    t, s = check_signals(t, min_samples=20, hammer_force=hammer_force)
    fh = s["hammer_force"]
    base = float(np.median(fh))
    y = fh - base
    sig = max(noise_std(fh, order=1), 1e-12)
    peak = float(np.max(y))
    if threshold is None:
        threshold = max(10 * sig, 0.05 * peak)
    if peak < max(threshold, 10 * sig):
        raise ExperimentError(
            f"no hammer impulse: largest hammer force {peak:.3g} N is below the threshold "
            f"{max(threshold, 10 * sig):.3g} N; check the hammer channel")
    dt = sample_period(t)
    above = y > threshold
    starts = np.flatnonzero(above[1:] & ~above[:-1]) + 1
    if above[0]:
        starts = np.r_[0, starts]
    hits: List[Dict[str, float]] = []
    low = 2 * sig
    for i0 in starts:
        if hits and t[i0] - t[hits[-1]["end"]] < dead_time:
            # bounce: extend the previous hit
            j = i0
            while j + 1 < y.size and y[j + 1] > low:
                j += 1
            hits[-1]["end"] = int(j)
            continue
        a = int(i0)
        while a > 0 and y[a - 1] > low:
            a -= 1
        b = int(i0)
        while b + 1 < y.size and y[b + 1] > low:
            b += 1
        hits.append({"start": a, "end": b})
    out = []
    for h in hits:
        a, b = h["start"], h["end"]
        lo, hi = max(0, a - 1), min(y.size, b + 2)
        area = float(np.trapezoid(y[lo:hi], t[lo:hi])) if hasattr(np, "trapezoid") else \
            float(np.trapz(y[lo:hi], t[lo:hi]))
        out.append({"start": a, "end": b, "t_hit": float(t[a]),
                    "duration": float(t[b] - t[a] + dt),
                    "peak_force": float(np.max(y[a:b + 1])), "impulse_area": area,
                    "samples": int(b - a + 1),
                    # fewer than 4 samples across the pulse: the area (trapezoid) is unreliable
                    "under_resolved": bool(b - a + 1 < 4)})
    return out


def _fit_ring(tt: np.ndarray, y: np.ndarray, amp: float, sig0: float, w0: float):
    """Fit ``c0 + c1 tau + c2 tau^2 + exp(-s tau)(a cos w tau + b sin w tau)``.

    The quadratic baseline absorbs the slow pendulum swing under the ring. Returns
    (params [c0, c1, c2, a, b, s, w], cov, rms, dof) or None.
    """
    tau = tt - tt[0]

    def resid(p):
        c0, c1, c2, a, b, s_, w = p
        e = np.exp(-s_ * tau)
        return c0 + c1 * tau + c2 * tau ** 2 + e * (a * np.cos(w * tau) + b * np.sin(w * tau)) - y

    p0 = np.array([0.0, 0.0, 0.0, amp, 0.0, max(sig0, 1e-3), w0])
    try:
        sol = optimize.least_squares(resid, p0, method="lm", x_scale="jac", max_nfev=400)
    except (ValueError, np.linalg.LinAlgError):
        return None
    if not sol.success or not np.all(np.isfinite(sol.x)):
        return None
    fit = jacobian_covariance(sol)
    if fit is None:
        return None
    cov, s2, dof = fit
    return sol.x, cov, math.sqrt(s2), dof


def _analyse_one(t: np.ndarray, ft: np.ndarray, i0: int, i1: int, sig_f: float,
                 f_guess: Optional[float], min_peaks: int) -> Dict:
    """Peaks, per-cycle data and the damped-sinusoid fit of one ring-down window."""
    tt, y = t[i0:i1], ft[i0:i1]
    dt = sample_period(tt)
    # baseline: the window's tail (the ring has decayed there), refined by the fit's offset
    y0 = y - float(np.median(y[int(0.7 * y.size):]))
    if f_guess is None:
        Y = np.abs(np.fft.rfft((y0 - y0.mean()) * np.hanning(y0.size)))
        fr = np.fft.rfftfreq(y0.size, dt)
        Y[fr < 2.0 / (tt[-1] - tt[0])] = 0
        f_guess = float(fr[int(np.argmax(Y))])
    if f_guess <= 0:
        return {"ok": False, "reason": "no oscillation found"}
    good = _ring_peaks(tt, y0, f_guess, dt, sig_f)
    if len(good) < min_peaks:
        return {"ok": False, "reason": f"only {len(good)} peaks above 5x noise"}
    tp = np.array([p[0] for p in good])
    vp = np.array([p[1] for p in good])
    vs = np.array([p[2] for p in good])
    pp = np.abs(np.diff(vp))                      # peak-to-peak, offset-free
    pp_std = np.sqrt(vs[:-1] ** 2 + vs[1:] ** 2)
    # decrement over the peaks: ln pp vs half-cycle index, slope = -delta/2
    out: Dict = {"ok": True, "n_peaks": int(len(good))}
    if pp.size >= 3:
        X = np.column_stack([np.ones(pp.size), np.arange(pp.size, dtype=float)])
        lf = linear_fit(X, np.log(pp), sigma=pp_std / pp)
        d = -2 * float(lf.coef[1])
        out["delta_peaks"] = d
        out["zeta_peaks"] = d / math.sqrt(TWO_PI ** 2 + d * d) if d > 0 else float("nan")
    # per-cycle frequency and amplitude (same-sign peaks two apart)
    cf, ca = [], []
    for i in range(len(good) - 2):
        cf.append(1.0 / (tp[i + 2] - tp[i]))
        ca.append(0.25 * (pp[i] + pp[i + 1]))
    out["cycle_frequency_hz"] = cf
    out["cycle_amplitude_N"] = ca
    out["amplitude_N"] = 0.5 * float(pp[0])
    out.update(_ring_fit(tt, y0, y.size, tp, vp, pp, f_guess, sig_f))
    if "frequency_hz" not in out:
        out.update({"frequency_hz": 1.0 / (2.0 * float(np.mean(np.diff(tp)))),
                    "frequency_hz_std": float("nan"),
                    "zeta": out.get("zeta_peaks", float("nan")), "zeta_std": float("nan")})
    return out


def _ring_peaks(tt: np.ndarray, y0: np.ndarray, f_guess: float, dt: float,
                sig_f: float) -> List[Tuple[float, float, float]]:
    """The leading run of the ring's extrema well above the noise: (t, value, std) each."""
    # parabola over +/- a tenth of a period: wide enough to average the noise on small
    # peaks (its bias is the same fraction of every peak, so ratios are unaffected)
    half_w = max(3, int(round(1.0 / (f_guess * dt) / 10)))
    # Lobes are found on a high-passed copy: the slow pendulum swing under the ring would
    # otherwise hide the zero crossings once the ring is small. Peak values are taken from
    # the unfiltered signal (peak-to-peak differences cancel the slow baseline).
    fc = f_guess / 4.0
    if fc < 0.45 / dt and y0.size > 30:
        bb, aa = signal.butter(2, fc * 2 * dt, btype="high")
        yh = signal.filtfilt(bb, aa, y0, padlen=min(3 * max(len(aa), len(bb)), y0.size - 1))
    else:
        yh = y0
    lobes = schmitt_lobes(yh, 3.0 * sig_f)
    peaks = []
    for a, b, sg in lobes:
        if b >= y0.size - 1:
            continue
        j = a + int(np.argmax(sg * yh[a:b]))
        if j == 0:
            continue
        tp, vp, vs, interior = refine_extremum(tt, y0, j, half_w, sig_f)
        if not interior:
            # noise-dominated curvature: keep the raw extremum so peaks still alternate
            tp, vp, vs = float(tt[j]), float(y0[j]), sig_f
        peaks.append((tp, vp, vs))
    # keep the leading run of peaks well above the noise
    good = []
    for p in peaks:
        if abs(p[1]) < 5 * sig_f:
            break
        good.append(p)
    return good


def _ring_fit(tt: np.ndarray, y0: np.ndarray, n: int, tp: np.ndarray, vp: np.ndarray,
              pp: np.ndarray, f_guess: float, sig_f: float) -> Dict:
    """The damped-sinusoid fit from the first good peak to one half-cycle past the last:
    frequency, damping and their stds (nothing when the fit fails or does not decay)."""
    k0 = int(np.searchsorted(tt, tp[0]))
    k1 = min(n, int(np.searchsorted(tt, tp[-1] + 0.5 / f_guess)) + 1)
    w0 = math.pi / float(np.mean(np.diff(tp)))
    rr = min(max(pp[1] / pp[0], 1e-3), 0.999) if pp.size >= 2 else 0.5
    s0 = -math.log(rr) * w0 / math.pi
    fit = _fit_ring(tt[k0:k1], y0[k0:k1], vp[0], s0, w0)
    if fit is None:
        return {}
    p, cov, rms, dof = fit
    s_, w = p[5], p[6]
    if not (s_ > 0 and w > 0):
        return {}
    wn = math.hypot(s_, w)
    zeta = s_ / wn
    # d zeta / d s = w^2 / wn^3, d zeta / d w = -s w / wn^3
    g = np.array([w * w / wn ** 3, -s_ * w / wn ** 3])
    zstd = math.sqrt(max(g @ cov[5:, 5:] @ g, 0.0))
    return {"frequency_hz": w / TWO_PI,
            "frequency_hz_std": math.sqrt(max(cov[6, 6], 0)) / TWO_PI,
            "zeta": zeta, "zeta_std": zstd, "fit_rms_N": rms, "fit_dof": dof,
            "fit_amplitude_N": float(math.hypot(p[3], p[4])),
            "fit_excess_rms": rms / sig_f}


def ring_down(t, load_force, hammer_force, *, threshold: Optional[float] = None,
              window: Optional[float] = None, min_peaks: int = 4,
              frequency_guess_hz: Optional[float] = None, d1: Optional[float] = None,
              d2: Optional[float] = None) -> ExperimentResult:
    """Fit the transmitted-force ring-down after each hammer impulse (Figs. 9, 10).

    Parameters
    ----------
    t : array_like
        Times [s].
    load_force : array_like
        ``load_force`` Ft [N].
    hammer_force : array_like
        ``hammer_force`` Fh [N].
    threshold : float, optional
        Hammer-force detection level [N] (default from the noise, see
        :func:`detect_impulses`).
    window : float, optional
        Longest ring-down analysed after each impulse [s] (default: to the next impulse).
    min_peaks : int
        Fewest peaks above 5x the load-cell noise for a ring-down to be analysed.
    frequency_guess_hz : float, optional
        Expected ring frequency (default from the spectrum of each window).
    d1, d2 : float, optional
        Actuator and hammer arms [m]; with both, the equivalent disturbance impulse at the
        actuator, ``area d2 / d1`` (eq. 10 corrected), is reported.

    Returns
    -------
    ExperimentResult
        Estimates ``frequency_hz`` (damped, mean over ring-downs), ``zeta``,
        ``impulse_area`` [N s] (mean), and ``disturbance_impulse`` [N s] with d1, d2.
        ``details["ringdowns"]``: one dict per impulse with ``t_hit``, ``impulse_area``,
        ``peak_hammer_force``, ``frequency_hz`` (+ ``_std``), ``zeta`` (+ ``_std``),
        ``zeta_peaks`` (log decrement over peaks), ``amplitude_N`` (first half peak-to-peak),
        ``cycle_frequency_hz`` and ``cycle_amplitude_N`` lists; ``ok`` and ``reason`` when
        a ring-down could not be analysed.
    """
    t, s = check_signals(t, min_samples=50, load_force=load_force, hammer_force=hammer_force)
    ft = s["load_force"]
    if min_peaks < 3:
        raise ExperimentError("min_peaks must be >= 3")
    if window is not None:
        check_positive(window=window)
    if (d1 is None) != (d2 is None):
        raise ExperimentError("pass both d1 and d2 (or neither) for the disturbance impulse")
    if d1 is not None:
        check_positive(d1=d1, d2=d2)
    hits = detect_impulses(t, s["hammer_force"], threshold)
    sig_f = max(noise_std(ft, order=2), 1e-12)
    dt = sample_period(t)
    rings: List[Dict] = []
    for k, h in enumerate(hits):
        i0 = h["end"] + 2
        i1 = hits[k + 1]["start"] - 2 if k + 1 < len(hits) else t.size
        if window is not None:
            i1 = min(i1, i0 + int(round(window / dt)))
        rec = {"t_hit": h["t_hit"], "impulse_area": h["impulse_area"],
               "peak_hammer_force": h["peak_force"], "impulse_duration": h["duration"],
               "impulse_under_resolved": h["under_resolved"]}
        if i1 - i0 < 50:
            rec.update({"ok": False, "reason": "too short before the next impulse"})
        else:
            rec["baseline_N"] = (
                float(np.mean(ft[max(0, h["start"] - int(0.05 / dt)):h["start"]]))
                if h["start"] > 0 else float("nan"))
            rec.update(_analyse_one(t, ft, i0, i1, sig_f, frequency_guess_hz, min_peaks))
        if d1 is not None:
            rec["disturbance_impulse"] = h["impulse_area"] * d2 / d1
        rings.append(rec)
    good = [r for r in rings if r.get("ok")]
    flags = {"n_impulses": len(hits), "n_analysed": len(good), "noise_N": sig_f,
             "impulse_under_resolved": any(h["under_resolved"] for h in hits)}
    est: Dict[str, Estimate] = {}
    areas = np.array([r["impulse_area"] for r in rings])
    est["impulse_area"] = make_estimate(
        "impulse_area", float(np.mean(areas)), "N s",
        float(np.std(areas, ddof=1) / math.sqrt(areas.size)) if areas.size > 1 else float("nan"),
        "mean", areas.size - 1 if areas.size > 1 else None)
    if d1 is not None:
        est["disturbance_impulse"] = make_estimate(
            "disturbance_impulse", est["impulse_area"].value * d2 / d1, "N s",
            est["impulse_area"].std * d2 / d1, "propagated")
    if not good:
        return ExperimentResult("ring_down", est, flags, False,
                                f"{len(hits)} impulses but no ring-down with {min_peaks} peaks "
                                "above 5x noise; hit harder or check the load cell",
                                {"ringdowns": rings})
    for q, unit in (("frequency_hz", "Hz"), ("zeta", "1")):
        vals = np.array([r[q] for r in good])
        stds = np.array([r.get(q + "_std", float("nan")) for r in good])
        if vals.size == 1:
            est[q] = make_estimate(q, float(vals[0]), unit, float(stds[0]), "fit")
        else:
            # mean over ring-downs; the scatter includes any amplitude dependence
            est[q] = make_estimate(q, float(np.mean(vals)), unit,
                                   float(np.std(vals, ddof=1) / math.sqrt(vals.size)),
                                   "mean", vals.size - 1)
    msg = (f"{len(good)}/{len(hits)} ring-downs: {est['frequency_hz'].value:.4g} Hz, "
           f"zeta {est['zeta'].value:.3g}")
    return ExperimentResult("ring_down", est, flags, True, msg, {"ringdowns": rings})


def frequency_vs_amplitude(ringdowns: Union[ExperimentResult, Sequence]) -> ExperimentResult:
    """Trend of ring frequency with amplitude: the signature of backlash (Fig. 9).

    Parameters
    ----------
    ringdowns : ExperimentResult, or sequence of ring-down dicts / ExperimentResults
        Output of :func:`ring_down` (its ``details["ringdowns"]``), possibly from several
        records.

    Returns
    -------
    ExperimentResult
        Estimate ``slope_hz_per_neper``: d f / d ln(amplitude) by regression over every
        cycle of every ring-down, with Student-t CI; ``frequency_at_max_amplitude`` and
        ``frequency_at_min_amplitude`` [Hz] from the fit. Flags ``backlash_suspected``
        (slope CI above zero and a drop of more than 1 % over the amplitude range) and
        ``frequency_drop_pct``.
    """
    items: List = []
    src = [ringdowns] if isinstance(ringdowns, ExperimentResult) else list(ringdowns)
    for r in src:
        if isinstance(r, ExperimentResult):
            items.extend(r.details.get("ringdowns", []))
        elif isinstance(r, dict):
            items.append(r)
        else:
            raise ExperimentError("pass ring_down results or their details['ringdowns'] dicts")
    f, a = [], []
    for r in items:
        if not r.get("ok", True):
            continue
        f.extend(r.get("cycle_frequency_hz", []))
        a.extend(r.get("cycle_amplitude_N", []))
    f = np.asarray(f, dtype=float)
    a = np.asarray(a, dtype=float)
    keep = np.isfinite(f) & np.isfinite(a) & (a > 0)
    f, a = f[keep], a[keep]
    if f.size < 4:
        raise ExperimentError(f"{f.size} cycles in the ring-downs; need at least 4 - hit "
                              "harder or analyse more impulses")
    la = np.log(a)
    if np.ptp(la) < 0.3:
        raise ExperimentError("the cycles span less than a factor 1.35 in amplitude; the trend "
                              "cannot be resolved - use a longer ring or harder and softer hits")
    fit = linear_fit(np.column_stack([np.ones(f.size), la]), f)
    slope, slope_std = float(fit.coef[1]), float(fit.std[1])
    est = {"slope_hz_per_neper": make_estimate("slope_hz_per_neper", slope, "Hz", slope_std,
                                               "regression", fit.dof)}
    lmax, lmin = float(np.max(la)), float(np.min(la))
    fmax = float(fit.coef[0] + slope * lmax)
    fmin = float(fit.coef[0] + slope * lmin)
    cov = fit.cov
    for name, log_a, val in (("frequency_at_max_amplitude", lmax, fmax),
                             ("frequency_at_min_amplitude", lmin, fmin)):
        g = np.array([1.0, log_a])
        est[name] = make_estimate(name, val, "Hz", math.sqrt(max(g @ cov @ g, 0.0)),
                                  "regression", fit.dof)
    drop = 100.0 * (1 - fmin / fmax) if fmax > 0 else float("nan")
    lo = est["slope_hz_per_neper"].ci95[0]
    flags = {"n_cycles": int(f.size), "frequency_drop_pct": drop,
             "amplitude_range_N": [float(np.min(a)), float(np.max(a))],
             "backlash_suspected": bool(lo > 0 and drop > 1.0)}
    msg = (f"frequency changes {slope:+.3g} Hz per e-fold of amplitude; "
           f"{drop:.1f} % lower at the smallest amplitude")
    if flags["backlash_suspected"]:
        msg += " - backlash suspected (frequency drops at low amplitude)"
    return ExperimentResult("frequency_vs_amplitude", est, flags, True, msg,
                            {"amplitude_N": a.tolist(), "frequency_hz": f.tolist()})
