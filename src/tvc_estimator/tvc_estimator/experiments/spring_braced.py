"""Spring rate k from the braced-pendulum quasi-static test.

With the pendulum braced against the test stand and the motor torque raised slowly, the
load cell reads the force transmitted in the lumped spring and the spring's compression is
the difference of the two positions, ``x1 - x2`` (paper, section "Parameter Estimation":
"The difference between the two positions is the compression distance of the spring. The
load force is the force transmitted in the spring."). The spring rate is the slope of
``Ft`` against ``x1 - x2``.

:func:`spring_rate_braced` fits ``Ft = k (x1 - x2) + F0`` by least squares and checks the
linearity the model assumes:

- a dead band (backlash in the screw/mount between the resolver and the load cell) shows as
  the compression and tension branches being parallel but shifted; the shift is the dead-band
  width (needs a bipolar ramp);
- a soft region near zero force (progressive contact) shows as a low local slope there;
- curvature over the range shows as a significant quadratic term.

When the data are not linear, k is fitted on the samples above ``low_force_fraction`` of the
peak force only, and the fraction of samples used is reported. Noise in the deflection
biases an ordinary least-squares slope low by ``sigma_d^2 / var(d)`` (errors in variables);
this is corrected with the noise estimated from the data.
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Tuple

import numpy as np
from scipy import stats

from .result import (
    Estimate,
    ExperimentError,
    ExperimentResult,
    check_positive,
    check_signals,
    linear_fit,
    make_estimate,
    noise_std,
)

__all__ = ["spring_rate_braced"]

RESOLVER_STEP = 5.08e-3 / 4096      # 12 bits per screw revolution, lead 5.08 mm


def _lag1_inflation(res: np.ndarray) -> float:
    """sqrt(n / n_eff) for AR(1)-correlated residuals (>= 1)."""
    r = res - np.mean(res)
    den = float(np.sum(r * r))
    if den <= 0 or r.size < 10:
        return 1.0
    rho = float(np.sum(r[1:] * r[:-1])) / den
    rho = min(max(rho, 0.0), 0.99)
    return math.sqrt((1 + rho) / (1 - rho))


def _fit_branches(d: np.ndarray, F: np.ndarray, groups: np.ndarray, sig_d: float,
                  eiv: bool) -> Dict:
    """Fit ``F = k d + c_g`` (one intercept per group) with the errors-in-variables fix.

    The OLS slope is attenuated by ``lambda = 1 - sigma_d^2 / var(d | groups)``; the slope
    is divided by lambda and each intercept moved so that its line still passes through its
    group's centroid. The covariance is inflated for lag-1 correlated residuals.
    """
    labels = np.unique(groups)
    X = np.column_stack([d] + [(groups == g).astype(float) for g in labels])
    fit = linear_fit(X, F)
    infl = _lag1_inflation(fit.residuals)
    cov = fit.cov * infl ** 2
    k_ols = float(fit.coef[0])
    means = np.array([float(np.mean(d[groups == g])) for g in labels])
    var_d = float(np.mean((d - means[np.searchsorted(labels, groups)]) ** 2))
    lam = 1.0 - sig_d ** 2 / var_d if (eiv and var_d > 0) else 1.0
    lam = min(max(lam, 0.5), 1.0)
    k = k_ols / lam
    # the attenuation itself is uncertain through sigma_d (relative std ~ sqrt(2/n) on
    # sigma_d^2): add that to the slope's variance
    n = d.size
    k_std = math.sqrt(cov[0, 0] / lam ** 2 + (k * (1 - lam) * math.sqrt(2.0 / n)) ** 2)
    offs = fit.coef[1:] - (k - k_ols) * means
    return {"k": k, "k_std": k_std, "k_ols": k_ols, "offsets": offs, "labels": labels,
            "cov": cov, "fit": fit, "lam": lam, "infl": infl}


def spring_rate_braced(t, x1, x2, load_force, *, low_force_fraction: float = 0.25,
                       resolver_step: float = RESOLVER_STEP,
                       deflection_noise: Optional[float] = None,
                       errors_in_variables: bool = True) -> ExperimentResult:
    """Spring rate k from load force vs spring compression ``x1 - x2`` (braced pendulum).

    Parameters
    ----------
    t : array_like
        Times [s].
    x1 : array_like
        ``actuator_position`` [m] (resolver, nut translation).
    x2 : array_like
        ``pendulum_position`` [m] (string pot at arm d1).
    load_force : array_like
        ``load_force`` Ft [N], positive in compression.
    low_force_fraction : float
        Samples with |Ft| below this fraction of the peak |Ft| form the "low" region used
        for the dead-band / soft-zero checks, and are dropped from the fit when the data are
        nonlinear there.
    resolver_step : float
        Position resolution [m]; a dead band narrower than two steps is not claimed.
    deflection_noise : float, optional
        Per-sample noise rms of ``x1 - x2`` [m]; default estimated from the data.
    errors_in_variables : bool
        Correct the slope for the attenuation caused by deflection noise.

    Returns
    -------
    ExperimentResult
        Estimates: ``k`` [N/m]; ``force_offset`` [N] (intercept; for a bipolar ramp with a
        dead band ``force_offset_compression`` and ``force_offset_tension`` instead) and
        ``dead_band_width`` [m] when a bipolar ramp is given. Flags: ``dead_band``,
        ``soft_near_zero``, ``nonlinear``, ``fraction_used``, ``eiv_correction`` (relative
        slope correction), ``bipolar``, ``r2``, ``residual_rms_N``.
    """
    t, s = check_signals(t, min_samples=30, x1=x1, x2=x2, load_force=load_force)
    d = s["x1"] - s["x2"]
    F = s["load_force"]
    sig_F, sig_d, Fmax = _braced_noise(d, F, low_force_fraction, resolver_step,
                                       deflection_noise)
    n = d.size
    flags: Dict = {"noise_F_N": sig_F, "noise_deflection_m": sig_d}
    details: Dict = {}
    thr = low_force_fraction * Fmax
    pos = F > thr
    neg = F < -thr
    low = np.abs(F) <= thr
    upper = pos | neg
    bipolar = bool(np.sum(pos) >= 10 and np.sum(neg) >= 10)
    flags["bipolar"] = bipolar
    branch = np.where(F >= 0, 1, -1)          # +1 compression, -1 tension

    # 1) dead band from the offset between the compression and tension branches
    db_est = None
    if bipolar:
        db_est = _dead_band_width(d[upper], F[upper], branch[upper], sig_d,
                                  errors_in_variables)
    dead_band = bool(db_est is not None
                     and db_est.value > max(3 * db_est.std, 2 * resolver_step))
    if db_est is not None:
        flags["dead_band_width_m"] = float(db_est.value)
    flags["dead_band"] = dead_band

    # 2) soft region near zero force: local slope vs the slope above it
    ratio = _low_force_slope_ratio(d, F, low, upper, branch, sig_d, errors_in_variables,
                                   resolver_step)
    flags["low_force_slope_ratio"] = ratio
    everything = np.ones(n, bool)
    rel_all, curved_all = _curvature(d, F, branch, bipolar, everything)
    rel_up, curved_up = (_curvature(d, F, branch, bipolar, upper) if np.sum(upper) >= 20
                         else (rel_all, curved_all))
    soft = (not dead_band) and (bool(ratio < 0.9) or (curved_all and not curved_up))
    flags["soft_near_zero"] = soft

    # 3) choose the samples and fit
    restrict = dead_band or soft
    sel = upper if restrict else everything
    if np.sum(sel) < 20:
        raise ExperimentError(
            f"only {int(np.sum(sel))} samples above {low_force_fraction:g} of the peak force; "
            "ramp higher or record longer")
    grp = branch[sel] if (restrict and bipolar) else np.ones(int(np.sum(sel)))
    ff = _fit_branches(d[sel], F[sel], grp, sig_d, errors_in_variables)
    fit = ff["fit"]
    k = ff["k"]
    flags["eiv_correction"] = float(1.0 / ff["lam"] - 1.0)
    est = _spring_estimates(ff)
    if db_est is not None:
        est["dead_band_width"] = db_est

    # 4) curvature over the fitted range
    rel_change, curved = (rel_up, curved_up) if restrict else (rel_all, curved_all)
    flags["slope_change_over_range"] = rel_change
    flags["nonlinear"] = curved

    flags["fraction_used"] = float(np.sum(sel) / n)
    flags["r2"] = float(fit.r2)
    flags["residual_rms_N"] = float(np.sqrt(np.mean(fit.residuals ** 2)))
    details["deflection_range_m"] = [float(np.min(d)), float(np.max(d))]
    details["force_range_N"] = [float(np.min(F)), float(np.max(F))]
    # a decimated force-deflection curve for plots
    step = max(1, n // 500)
    details["deflection_m"] = d[::step].tolist()
    details["load_force_N"] = F[::step].tolist()

    msg = f"k = {k:.4g} N/m from {100 * flags['fraction_used']:.0f} % of the samples"
    if dead_band:
        msg += f"; dead band {1e6 * db_est.value:.1f} um (backlash) between the branches"
    if soft:
        msg += "; soft near zero force (progressive contact), fitted above it"
    if flags["nonlinear"]:
        msg += f"; slope changes {100 * rel_change:+.1f} % over the range (nonlinear spring)"
    return ExperimentResult("spring_rate_braced", est, flags, True, msg, details)


def _low_force_slope_ratio(d: np.ndarray, F: np.ndarray, low: np.ndarray, upper: np.ndarray,
                           branch: np.ndarray, sig_d: float, eiv: bool,
                           resolver_step: float) -> float:
    """Slope near zero force over the slope above it (nan when either region is too
    small): well below 1 for a soft, progressive contact."""
    if not (np.sum(low) >= 20 and np.ptp(d[low]) > 4 * resolver_step and np.sum(upper) >= 20):
        return float("nan")
    f_lo = _fit_branches(d[low], F[low], np.ones(int(np.sum(low))), sig_d, eiv)
    f_hi = _fit_branches(d[upper], F[upper], branch[upper], sig_d, eiv)
    return f_lo["k"] / f_hi["k"] if f_hi["k"] != 0 else float("nan")


def _braced_noise(d: np.ndarray, F: np.ndarray, low_force_fraction: float,
                  resolver_step: float, deflection_noise: Optional[float]
                  ) -> Tuple[float, float, float]:
    """(load-cell noise, deflection noise, peak |F|) of a usable braced record. Raises
    ExperimentError when the ramp is too small for the noise or the resolver."""
    check_positive(low_force_fraction=low_force_fraction, resolver_step=resolver_step)
    if not 0 < low_force_fraction < 0.8:
        raise ExperimentError("low_force_fraction must be between 0 and 0.8")
    sig_F = noise_std(F, order=2)
    # not the robust (MAD) estimate: it underestimates the (non-Gaussian) quantisation noise
    sig_d = (float(deflection_noise) if deflection_noise is not None
             else noise_std(d, order=2, robust=False))
    Fmax = float(np.max(np.abs(F)))
    if Fmax < 20 * sig_F:
        raise ExperimentError(
            f"peak load force {Fmax:.3g} N is under 20x the load-cell noise ({sig_F:.3g} N); "
            "ramp the motor torque higher")
    if np.ptp(d) < 20 * resolver_step:
        raise ExperimentError(
            f"spring compression spans only {np.ptp(d):.3g} m (< 20 resolver steps); load higher")
    return sig_F, sig_d, Fmax


def _dead_band_width(d: np.ndarray, F: np.ndarray, branch: np.ndarray, sig_d: float,
                     eiv: bool) -> Estimate:
    """The dead band between the compression and tension branches, from their offsets."""
    fb = _fit_branches(d, F, branch, sig_d, eiv)
    c_neg, c_pos = fb["offsets"]          # labels sorted: -1, +1
    kb = fb["k"]
    # F = k (d - a+) on compression, k (d - a-) on tension: width = a+ - a- = (c- - c+)/k
    width = (c_neg - c_pos) / kb
    cv = fb["cov"][1:, 1:]              # intercept covariance
    wstd = math.sqrt(max(cv[0, 0] + cv[1, 1] - 2 * cv[0, 1], 0.0)) / kb
    return make_estimate("dead_band_width", width, "m", wstd, "regression", fb["fit"].dof)


def _curvature(d: np.ndarray, F: np.ndarray, branch: np.ndarray, bipolar: bool,
               sel: np.ndarray) -> Tuple[float, bool]:
    """(relative slope change over the range, whether significant) of ``F`` against ``d`` on
    ``sel``, from a quadratic term."""
    dd = d[sel] - np.mean(d[sel])
    grp = branch[sel] if (bipolar and sel is not None) else np.ones(int(np.sum(sel)))
    labels = np.unique(grp)
    X = np.column_stack([d[sel], dd ** 2] + [(grp == g).astype(float) for g in labels])
    fq = linear_fit(X, F[sel])
    q_std = math.sqrt(fq.cov[1, 1]) * _lag1_inflation(fq.residuals)
    tq = fq.coef[1] / q_std if q_std > 0 else 0.0
    rel = float(2 * fq.coef[1] * np.ptp(d[sel]) / fq.coef[0]) if fq.coef[0] != 0 else 0.0
    sig = bool(abs(rel) > 0.05 and 2 * stats.t.sf(abs(tq), fq.dof) < 0.01)
    return rel, sig


def _spring_estimates(ff: Dict) -> Dict[str, Estimate]:
    """k and the force offset(s) of the chosen fit (one per branch when fitted apart)."""
    fit, cov = ff["fit"], ff["cov"]
    est: Dict[str, Estimate] = {"k": make_estimate("k", ff["k"], "N/m", ff["k_std"],
                                                   "regression", fit.dof)}
    if len(ff["labels"]) == 1:
        est["force_offset"] = make_estimate("force_offset", float(ff["offsets"][0]), "N",
                                            math.sqrt(cov[1, 1]), "regression", fit.dof)
    else:
        for j, (lab, name) in enumerate(((-1, "force_offset_tension"),
                                         (1, "force_offset_compression"))):
            est[name] = make_estimate(name, float(ff["offsets"][j]), "N",
                                      math.sqrt(cov[1 + j, 1 + j]), "regression", fit.dof)
    return est
