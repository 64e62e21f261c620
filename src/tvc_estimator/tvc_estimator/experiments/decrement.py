"""Pendulum damping b2 from the free swing, eqs. (11)-(14).

With the actuator removed the pendulum obeys ``m2 x2'' + b2 x2' + k2 x2 = 0`` (eq. 11) with
the gravity spring ``k2 = m_p g d_cg / d1^2`` (eq. 12). Released from a displacement it
rings down; the logarithmic decrement of two successive peaks ``delta = ln(x2(t1)/x2(t2))``
(eq. 13) gives the damping ratio and ``b2 = delta / sqrt(4 pi^2 + delta^2) 2 sqrt(k2 m2)``
(eq. 14).

:func:`log_decrement` reports the paper's two-peak decrement and two better ones that use
every peak: a weighted regression of the log peak-to-peak amplitude against the half-period
index (immune to an offset in the string-pot zero, because the peak-to-peak difference of
alternate-sign peaks does not depend on it) and a least-squares fit of a damped sinusoid to
the samples. It refuses to print a number when the swing is overdamped (no peaks: the
paper's own ``b2``, ``m2`` and any plausible ``k2`` give zeta ~ 5) or when the swing is
buried in noise.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional

import numpy as np
from scipy import optimize

from .result import (
    Estimate,
    ExperimentError,
    ExperimentResult,
    check_nonnegative,
    check_positive,
    check_signals,
    jacobian_covariance,
    linear_fit,
    make_estimate,
    moving_average,
    noise_std,
    refine_extremum,
    sample_period,
    schmitt_lobes,
)

__all__ = ["zeta_from_delta", "b2_from_delta", "log_decrement"]

TWO_PI = 2.0 * math.pi


def zeta_from_delta(delta: float) -> float:
    """Damping ratio from the decrement, eq. (14): ``delta / sqrt(4 pi^2 + delta^2)``."""
    return delta / math.sqrt(TWO_PI ** 2 + delta ** 2)


def b2_from_delta(delta: float, m2: float, k2: float) -> float:
    """Pendulum damping from the decrement, eq. (14): ``zeta 2 sqrt(k2 m2)`` [N s/m]."""
    return zeta_from_delta(delta) * 2.0 * math.sqrt(k2 * m2)


def _b2_estimates(tag: str, delta: float, delta_std: float, m2: float, m2_std: float,
                  k2: float, k2_std: float, method: str, dof=None) -> Dict[str, Estimate]:
    """delta, zeta and b2 estimates with first-order propagated uncertainty."""
    zeta = zeta_from_delta(delta)
    dz_dd = TWO_PI ** 2 / (TWO_PI ** 2 + delta ** 2) ** 1.5
    zeta_std = abs(dz_dd) * delta_std
    b2 = zeta * 2.0 * math.sqrt(k2 * m2)
    rel = math.sqrt((zeta_std / zeta) ** 2 + (0.5 * k2_std / k2) ** 2 + (0.5 * m2_std / m2) ** 2) \
        if zeta > 0 else float("nan")
    sfx = "" if tag == "" else "_" + tag
    return {
        "delta" + sfx: make_estimate("delta" + sfx, delta, "1", delta_std, method, dof),
        "zeta" + sfx: make_estimate("zeta" + sfx, zeta, "1", zeta_std, "propagated", dof),
        "b2" + sfx: make_estimate("b2" + sfx, b2, "N s/m", abs(b2) * rel, "propagated", dof),
    }


def _damped_sine_fit(t: np.ndarray, y: np.ndarray, t0: float, amp: float, sigma: float,
                     omega_d: float):
    """Least-squares fit of ``c + exp(-s tau) (a cos(w tau) + b sin(w tau))``, tau = t - t0.

    Returns (params [c, a, b, s, w], covariance) or None if the fit fails.
    """
    tau = t - t0

    def model(p):
        c, a, b, s, w = p
        e = np.exp(-s * tau)
        return c + e * (a * np.cos(w * tau) + b * np.sin(w * tau))

    def resid(p):
        return model(p) - y

    p0 = np.array([0.0, amp, 0.0, max(sigma, 1e-6), omega_d])
    try:
        sol = optimize.least_squares(resid, p0, method="lm", x_scale="jac", max_nfev=200)
    except (ValueError, np.linalg.LinAlgError):
        return None
    if not sol.success or not np.all(np.isfinite(sol.x)):
        return None
    fit = jacobian_covariance(sol)
    if fit is None:
        return None
    cov, _, dof = fit
    return sol.x, cov, dof


def log_decrement(t, x2, m2: float, k2: float, *, m2_std: float = 0.0, k2_std: float = 0.0,
                  noise: Optional[float] = None, min_snr: float = 5.0,
                  t_start: Optional[float] = None) -> ExperimentResult:
    """Logarithmic decrement of the free swing and the pendulum damping b2 (eqs. 11-14).

    Parameters
    ----------
    t : array_like
        Times [s]; the record should start at (or after) the release.
    x2 : array_like
        ``pendulum_position`` [m] (string pot, translation at arm d1), any zero offset.
    m2 : float
        Pendulum equivalent mass [kg] (eq. 8).
    k2 : float
        Gravity spring [N/m] (eq. 12).
    m2_std, k2_std : float
        Their standard uncertainties (propagated into b2).
    noise : float, optional
        Per-sample noise rms of x2 [m]; default estimated from the second difference.
    min_snr : float
        Smallest swing amplitude, in noise rms, that is analysed (default 5).
    t_start : float, optional
        Ignore samples before this time (e.g. before the release).

    Returns
    -------
    ExperimentResult
        On success, estimates (``delta``, ``zeta``, ``b2`` are the preferred ones: damped-
        sinusoid fit, else the all-peak regression, else two-peak):

        - ``delta_two_peak``, ``zeta_two_peak``, ``b2_two_peak``: eq. (13) on the first two
          same-sign peaks (uncertainty propagated from the peak-value noise);
        - ``delta_all_peaks``, ``zeta_all_peaks``, ``b2_all_peaks``: regression (GLS, the
          shared peaks correlate neighbours) of ln|peak-to-peak| on half-period index
          (slope = -delta/2);
        - ``delta_fit``, ``zeta_fit``, ``b2_fit``: damped-sinusoid least squares;
        - ``omega_d`` [rad/s] and ``omega_n`` [rad/s] of the swing.

        ``flags["overdamped"]`` or ``flags["noise_dominated"]`` with ``ok = False`` and no
        estimates when no decrement exists. ``flags["k2_over_m2_ratio"]`` = m2 omega_n^2 / k2
        checks the design values of eqs. (8) and (12) against the swing.
    """
    t, x, m2, k2, omega0, T0, dt, sigma = _checked_swing(t, x2, m2, k2, m2_std, k2_std,
                                                          noise, t_start)
    flags: Dict = {"overdamped": False, "noise_dominated": False, "noise_rms_m": sigma}
    details: Dict = {"design_omega0_rad_s": omega0}

    # Equilibrium guess: median of the final quarter (the swing is symmetric about it, and
    # an overdamped release has settled there).
    x_eq0 = float(np.median(x[-max(10, x.size // 4):]))
    y = x - x_eq0
    w = max(1, int(T0 / dt / 50))
    ys = moving_average(y, w)
    sig_s = sigma / math.sqrt(w)
    amp0 = float(np.max(np.abs(ys)))
    flags["initial_amplitude_m"] = amp0
    flags["snr"] = amp0 / sigma
    if amp0 < min_snr * sigma:
        flags["noise_dominated"] = True
        return ExperimentResult(
            "log_decrement", {}, flags, False,
            f"swing amplitude {amp0:.3g} m is below {min_snr:g}x the noise ({sigma:.3g} m rms); "
            "release from a larger displacement or use a quieter sensor", details)

    peaks = _swing_peaks(t, y, ys, T0, dt, sigma, sig_s, min_snr, flags)
    flags["n_peaks"] = len(peaks)
    details["peaks_t"] = [p_["t"] for p_ in peaks]
    details["peaks_value_m"] = [p_["value"] + x_eq0 for p_ in peaks]
    if len(peaks) < 2:
        flags["overdamped"] = True
        return ExperimentResult(
            "log_decrement", {}, flags, False,
            f"overdamped: the swing (amplitude {amp0:.3g} m, {amp0 / sigma:.0f}x noise) does not "
            "overshoot its rest position, so no logarithmic decrement exists (eq. 13); estimate "
            "b2 from the load cell at constant velocity instead", details)

    est: Dict[str, Estimate] = {}
    design = (m2, m2_std, k2, k2_std)
    vals = np.array([p_["value"] for p_ in peaks])
    stds = np.array([p_["std"] for p_ in peaks])
    fitted, x_eq, omega_d_fit, omega_d_std = _decay_fit(t, y, peaks, vals, x_eq0, design, est,
                                                        details)
    est.update(_two_peak(vals, stds, x_eq - x_eq0, design, flags))
    if len(peaks) >= 4:
        est.update(_all_peaks(vals, stds, design, flags, details))
    _prefer(est, flags)
    if "delta" not in est:
        flags["overdamped"] = True
        return ExperimentResult(
            "log_decrement", {}, flags, False,
            "overdamped or distorted swing: peaks do not decay consistently, no decrement "
            "can be taken; estimate b2 from the load cell at constant velocity instead", details)
    return _swing_result(est, flags, details, len(peaks), m2, k2, omega_d_fit, omega_d_std,
                         fitted)


def _checked_swing(t, x2, m2: float, k2: float, m2_std: float, k2_std: float,
                   noise: Optional[float], t_start: Optional[float]):
    """The inputs checked: (t, x2 from t_start, m2, k2, the design's omega0 and period T0,
    the sample period, the noise rms). Raises ExperimentError."""
    t, s = check_signals(t, min_samples=50, x2=x2)
    x = s["x2"]
    p = check_positive(m2=m2, k2=k2)
    m2, k2 = p["m2"], p["k2"]
    check_nonnegative(m2_std=m2_std, k2_std=k2_std)
    if t_start is not None:
        keep = t >= t_start
        if np.sum(keep) < 50:
            raise ExperimentError(f"fewer than 50 samples after t_start={t_start}; check t_start")
        t, x = t[keep], x[keep]
    dt = sample_period(t)
    omega0 = math.sqrt(k2 / m2)              # undamped, from the design data
    T0 = TWO_PI / omega0
    if (t[-1] - t[0]) < 0.5 * T0:
        raise ExperimentError(
            f"record is {t[-1] - t[0]:.3g} s but the swing period sqrt(m2/k2) 2 pi is "
            f"{T0:.3g} s; record at least a few periods")
    if T0 / dt < 20:
        raise ExperimentError(
            f"sampling ({1 / dt:.3g} Hz) too slow for a {1 / T0:.3g} Hz swing; sample at "
            "least 20 times per period")
    if noise is not None:
        check_positive(noise=noise)
    sigma = float(noise) if noise is not None else noise_std(x, order=2)
    sigma = max(sigma, 1e-15)
    return t, x, m2, k2, omega0, T0, dt, sigma


def _swing_peaks(t: np.ndarray, y: np.ndarray, ys: np.ndarray, T0: float, dt: float,
                 sigma: float, sig_s: float, min_snr: float, flags: Dict) -> List[Dict]:
    """The swing's extrema well above their noise: one per lobe between hysteresis crossings
    of the equilibrium, refined by a parabola; the release itself when too few others."""
    h = max(4.0 * sig_s, 3.0 * sigma / math.sqrt(max(1, int(T0 / dt / 16))))
    lobes = schmitt_lobes(ys, h)
    half_w = max(2, int(T0 / dt / 16))
    peaks: List[Dict] = []
    edge_peak: Optional[Dict] = None
    for a, b, sg in lobes:
        seg = sg * ys[a:b]
        j = a + int(np.argmax(seg))
        if j >= len(ys) - 2:
            continue                                   # lobe cut by the end of the record
        tp, vp, vstd, interior = refine_extremum(t, y, j, half_w, sigma)
        if not interior and a == 0 and j < half_w and not peaks:
            # Extremum at the record start: the release itself (a peak, if released at
            # rest). Its value is the mean of the first T0/200 samples, where the swing has
            # moved by < 0.05 %; used only when too few interior peaks exist.
            n0 = max(3, int(T0 / dt / 200))
            edge_peak = {"t": float(t[0]), "value": float(np.mean(y[:n0])),
                         "std": sigma / math.sqrt(n0) + 5e-4 * abs(float(y[0])),
                         "sign": sg, "index": 0}
            continue
        if not interior or sg * vp <= 0:
            # no vertex inside the window: the record starts (or ends) mid-slope
            continue
        peaks.append({"t": tp, "value": vp, "std": vstd, "sign": sg, "index": j})
    if edge_peak is not None and len(peaks) < 3 and \
            (not peaks or peaks[0]["sign"] != edge_peak["sign"]):
        peaks.insert(0, edge_peak)
        flags["release_peak_used"] = True
    # keep peaks well above their own noise; stop at the first that is not
    good = []
    for pk in peaks:
        if abs(pk["value"]) < max(min_snr * pk["std"], 3.0 * sigma):
            break
        good.append(pk)
    return good


def _decay_fit(t: np.ndarray, y: np.ndarray, peaks: List[Dict], vals: np.ndarray,
               x_eq0: float, design, est: Dict[str, Estimate], details: Dict):
    """The damped-sinusoid fit over the span of the usable peaks, into ``est``: (whether it
    holds, the equilibrium, omega_d and its std)."""
    m2, m2_std, k2, k2_std = design
    half_periods = np.diff([p_["t"] for p_ in peaks])
    omega_d_peaks = math.pi / float(np.mean(half_periods))
    i0 = int(np.searchsorted(t, peaks[0]["t"]))
    i1 = int(np.searchsorted(t, peaks[-1]["t"] + 0.5 * math.pi / omega_d_peaks))
    i1 = min(max(i1, i0 + 20), len(t))
    rr = abs(vals[1] / vals[0]) if len(vals) > 1 else 0.5
    rr = min(max(rr, 1e-3), 0.999)
    sig0 = -math.log(rr) * omega_d_peaks / math.pi
    fit = _damped_sine_fit(t[i0:i1], y[i0:i1], t[i0], vals[0], sig0, omega_d_peaks)
    if fit is not None:
        pf, cov, dof_fit = fit
        c, a_, b_, sg_, wd = pf
        if sg_ > 0 and wd > 0:
            fit_delta = TWO_PI * sg_ / wd
            g = np.array([0, 0, 0, TWO_PI / wd, -TWO_PI * sg_ / wd ** 2])
            fit_delta_std = float(math.sqrt(max(g @ cov @ g, 0.0)))
            est.update(_b2_estimates("fit", fit_delta, fit_delta_std, m2, m2_std, k2, k2_std,
                                     "fit", dof_fit))
            x_eq = x_eq0 + c
            details["fit"] = {"offset_m": float(x_eq), "decay_rate_1_s": float(sg_),
                              "omega_d_rad_s": float(wd)}
            return True, x_eq, float(wd), float(math.sqrt(max(cov[4, 4], 0.0)))
    return False, x_eq0, omega_d_peaks, float("nan")


def _two_peak(vals: np.ndarray, stds: np.ndarray, shift: float, design,
              flags: Dict) -> Dict[str, Estimate]:
    """The paper's two-peak decrement (eq. 13) on peaks 1 and 3 (``shift``: the fitted
    equilibrium's offset); with only two opposite peaks, the half-period decrement doubled."""
    m2, m2_std, k2, k2_std = design
    if len(vals) >= 3:
        p1 = vals[0] - shift
        p3 = vals[2] - shift
        if p1 * p3 > 0 and abs(p3) < abs(p1):
            d2 = math.log(p1 / p3)
            d2_std = math.sqrt((stds[0] / p1) ** 2 + (stds[2] / p3) ** 2)
            return _b2_estimates("two_peak", d2, d2_std, m2, m2_std, k2, k2_std, "propagated")
        return {}
    # only two opposite peaks: half-period decrement, doubled
    p1 = vals[0] - shift
    p2 = vals[1] - shift
    if p1 * p2 < 0 and abs(p2) < abs(p1):
        d2 = 2.0 * math.log(abs(p1 / p2))
        d2_std = 2.0 * math.sqrt((stds[0] / p1) ** 2 + (stds[1] / p2) ** 2)
        flags["half_period_decrement"] = True
        return _b2_estimates("two_peak", d2, d2_std, m2, m2_std, k2, k2_std, "propagated")
    return {}


def _all_peaks(vals: np.ndarray, stds: np.ndarray, design, flags: Dict,
               details: Dict) -> Dict[str, Estimate]:
    """All peaks: ln|peak-to-peak| against half-period index (offset-free), slope
    -delta/2."""
    m2, m2_std, k2, k2_std = design
    out: Dict[str, Estimate] = {}
    pp = np.abs(np.diff(vals))
    idx = np.arange(pp.size, dtype=float)
    X = np.column_stack([np.ones_like(idx), idx])
    # Generalised least squares: adjacent peak-to-peak values share a peak, so the errors
    # of ln|pp_i| and ln|pp_i+1| are correlated (+0.5 for equal peak errors). Whiten
    # with the Cholesky factor of their tridiagonal covariance.
    v = stds ** 2
    C = np.diag((v[:-1] + v[1:]) / pp ** 2)
    off = v[1:-1] / (pp[:-1] * pp[1:])
    C += np.diag(off, 1) + np.diag(off, -1)
    L = np.linalg.cholesky(C)
    Xw = np.linalg.solve(L, X)
    yw = np.linalg.solve(L, np.log(pp))
    lf = linear_fit(Xw, yw, sigma=np.ones(pp.size))
    d_all = -2.0 * float(lf.coef[1])
    d_all_std = 2.0 * float(lf.std[1])
    if d_all > 0:
        out = _b2_estimates("all_peaks", d_all, d_all_std, m2, m2_std, k2, k2_std,
                            "regression", lf.dof)
        chi2 = float(np.sum(lf.residuals ** 2)) / lf.dof
        flags["peak_regression_chi2"] = chi2
        # Coulomb (dry) bearing friction decays linearly, not exponentially
        flags["decay_not_exponential"] = bool(chi2 > 4.0 and lf.dof >= 3)
    details["peak_to_peak_m"] = pp.tolist()
    return out


def _prefer(est: Dict[str, Estimate], flags: Dict) -> None:
    """``delta``, ``zeta``, ``b2``: the fit's, else the all-peak regression's, else the
    two-peak decrement's."""
    for tag in ("fit", "all_peaks", "two_peak"):
        if "delta_" + tag in est:
            flags["preferred"] = tag
            for q in ("delta", "zeta", "b2"):
                e = est[q + "_" + tag]
                est[q] = Estimate(q, e.value, e.unit, e.std, e.ci95, e.method)
            break


def _swing_result(est: Dict[str, Estimate], flags: Dict, details: Dict, n_peaks: int,
                  m2: float, k2: float, omega_d_fit: float, omega_d_std: float,
                  fitted: bool) -> ExperimentResult:
    """omega_d, omega_n and the design check (m2 omega_n^2 / k2); a swing far slower than
    the pendulum's is refused as an overdamped creep."""
    zeta = est["zeta"].value
    omega_n = omega_d_fit / math.sqrt(max(1e-12, 1 - zeta ** 2))
    est["omega_d"] = make_estimate("omega_d", omega_d_fit, "rad/s", omega_d_std,
                                   "fit" if fitted else "peaks")
    est["omega_n"] = make_estimate("omega_n", omega_n, "rad/s",
                                   omega_d_std / math.sqrt(max(1e-12, 1 - zeta ** 2)),
                                   "propagated")
    flags["k2_over_m2_ratio"] = m2 * omega_n ** 2 / k2
    flags["design_mismatch"] = bool(abs(flags["k2_over_m2_ratio"] - 1.0) > 0.05)
    if flags["k2_over_m2_ratio"] < 0.25 and n_peaks <= 3:
        # A "swing" at less than half the undamped pendulum's frequency, from three peaks or
        # fewer, is an overdamped creep whose noise or release edge was taken for peaks: a
        # damped swing keeps omega_d = omega_n sqrt(1 - zeta^2) close to sqrt(k2/m2) for
        # any zeta the peaks could support.
        flags["overdamped"] = True
        return ExperimentResult(
            "log_decrement", {}, flags, False,
            f"overdamped: the return is {1 / math.sqrt(flags['k2_over_m2_ratio']):.1f}x slower "
            "than the pendulum's undamped swing sqrt(k2/m2) and shows no decaying oscillation, "
            "so no logarithmic decrement exists (eq. 13); estimate b2 from the load cell at "
            "constant velocity instead", details)
    msg = (f"{n_peaks} peaks; zeta = {zeta:.4g}, b2 = {est['b2'].value:.4g} N s/m "
           f"({flags['preferred']})")
    if flags["design_mismatch"]:
        msg += f"; swing frequency disagrees with sqrt(k2/m2) by " \
               f"{100 * (math.sqrt(flags['k2_over_m2_ratio']) - 1):+.1f} %"
    return ExperimentResult("log_decrement", est, flags, True, msg, details)
