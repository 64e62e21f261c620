"""Spring rate k from the mechanical resonance, eqs. (15)-(20).

The two-mass-spring model (Fig. 3) has the characteristic polynomial (eq. 15, left side)

    s^3 + (m1 b2 + m2 b1)/(m1 m2) s^2 + (m1 k + m2 k + b1 b2)/(m1 m2) s + k (b1 + b2)/(m1 m2)

and, if lightly damped, factors as ``(s + a)(s^2 + 2 zeta omega_n s + omega_n^2)``. Equating
coefficients and eliminating ``a`` and ``zeta`` gives ``c1 k^2 + c2 k + c3 = 0`` (eq. 16)
with c1, c2, c3 of eqs. (17)-(19); one root is normally negative and discarded. When the
motor's equivalent mass dominates, ``k ~ m2 omega_n^2`` (eq. 20).

:func:`resonance_from_sweep` estimates ``omega_n`` from a small-amplitude sinusoidal sweep of
the current command: the load-force / current frequency response is estimated with the H1
estimator (Welch-averaged cross- and auto-spectra, with coherence and a per-bin noise
variance), the peak is located by parabolic interpolation, and ``omega_n`` is taken from a
local second-order fit ``(n1 s + n0) / (s^2 + d1 s + d0)`` around the peak (Sanathanan-
Koerner iterations, weighted by the per-bin variance). ``omega_n`` is the pole's modulus, the
quantity eq. (16) needs; the magnitude peak itself sits slightly below it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np
from scipy import signal

from tvc_plant_sim.linear_model import characteristic_polynomial

from .result import (
    Estimate,
    ExperimentError,
    ExperimentResult,
    check_positive,
    check_signals,
    linear_fit,
    make_estimate,
    sample_period,
)

__all__ = [
    "characteristic_coefficients",
    "QuadraticSpringRate",
    "spring_rate_quadratic",
    "spring_rate_approx",
    "frequency_response_h1",
    "resonance_from_sweep",
]


def characteristic_coefficients(m1: float, m2: float, b1: float, b2: float, k: float
                                ) -> np.ndarray:
    """Monic cubic of eq. (15), left side: ``[1, a2, a1, a0]`` (highest power first).

    ``a2 = (m1 b2 + m2 b1)/(m1 m2)``, ``a1 = (m1 k + m2 k + b1 b2)/(m1 m2)``,
    ``a0 = k (b1 + b2)/(m1 m2)``. Use ``numpy.roots`` on it for the poles.
    """
    p = check_positive(m1=m1, m2=m2, k=k)
    return characteristic_polynomial(p["m1"], p["m2"], float(b1), float(b2), p["k"])


@dataclass(frozen=True)
class QuadraticSpringRate:
    """Solution of eq. (16).

    Attributes
    ----------
    c1, c2, c3 : float
        Coefficients of eqs. (17)-(19).
    roots : tuple
        Both roots of ``c1 k^2 + c2 k + c3 = 0`` (complex if the discriminant is negative).
    k : float or None
        The usable root: the single positive one; None otherwise.
    status : str
        ``"one_positive"``, ``"both_positive"``, ``"none_positive"`` or ``"complex"``.
    message : str
    """

    c1: float
    c2: float
    c3: float
    roots: Tuple[complex, complex]
    k: Optional[float]
    status: str
    message: str


def spring_rate_quadratic(m1: float, m2: float, b1: float, b2: float, omega_n: float
                          ) -> QuadraticSpringRate:
    """Both roots of eq. (16) for the spring rate, with c1, c2, c3 of eqs. (17)-(19).

    Parameters
    ----------
    m1, m2 : float
        Equivalent masses [kg] (eqs. 1, 8).
    b1, b2 : float
        Damping [N s/m].
    omega_n : float
        Natural frequency of the complex pole pair [rad/s].

    Returns
    -------
    QuadraticSpringRate
        ``k`` is the positive root when exactly one root is positive (the paper: "one of the
        roots ... can be discarded because it is negative"); when both or none are positive,
        or the roots are complex, ``k`` is None and ``message`` says so.
    """
    p = check_positive(m1=m1, m2=m2, omega_n=omega_n)
    m1, m2, w = p["m1"], p["m2"], p["omega_n"]
    b1, b2 = float(b1), float(b2)
    if b1 < 0 or b2 < 0 or not (np.isfinite(b1) and np.isfinite(b2)):
        raise ExperimentError("b1 and b2 must be finite and >= 0")
    mm = m1 * m2
    c1 = (b1 + b2) ** 2 / (mm ** 2 * w ** 4)                                 # eq. 17
    c2 = (m1 + m2) / mm - (m1 * b2 + m2 * b1) * (b1 + b2) / (mm ** 2 * w ** 2)  # eq. 18
    c3 = b1 * b2 / mm - w ** 2                                               # eq. 19
    if c1 == 0.0:
        # undamped: eq. 16 degenerates to c2 k + c3 = 0
        kk = -c3 / c2
        roots = (complex(kk), complex(float("nan")))
        ok = kk > 0
        return QuadraticSpringRate(c1, c2, c3, roots, kk if ok else None,
                                   "one_positive" if ok else "none_positive",
                                   "undamped: linear equation" if ok else "no positive root")
    disc = c2 * c2 - 4.0 * c1 * c3
    if disc < 0:
        r = np.roots([c1, c2, c3])
        return QuadraticSpringRate(c1, c2, c3, (complex(r[0]), complex(r[1])), None, "complex",
                                   "eq. 16 has complex roots: the system is not lightly damped "
                                   "or omega_n is inconsistent with m1, m2, b1, b2")
    sq = math.sqrt(disc)
    # numerically stable pair of roots
    q = -0.5 * (c2 + math.copysign(sq, c2))
    r1 = q / c1
    r2 = c3 / q if q != 0 else -c2 / c1 - r1
    roots = tuple(sorted((r1, r2), reverse=True))
    npos = sum(1 for r in roots if r > 0)
    if npos == 1:
        return QuadraticSpringRate(c1, c2, c3, (complex(roots[0]), complex(roots[1])),
                                   float(roots[0]), "one_positive",
                                   "one positive root (the negative one is discarded)")
    if npos == 2:
        return QuadraticSpringRate(c1, c2, c3, (complex(roots[0]), complex(roots[1])), None,
                                   "both_positive",
                                   "both roots of eq. 16 are positive: k is ambiguous (heavily "
                                   "damped system, eq. 16 is meant for zeta < 0.3)")
    return QuadraticSpringRate(c1, c2, c3, (complex(roots[0]), complex(roots[1])), None,
                               "none_positive", "no positive root of eq. 16: check omega_n and "
                               "the damping values")


def spring_rate_approx(m2: float, omega_n: float) -> float:
    """Spring rate by eq. (20): ``k ~ m2 omega_n^2`` (motor mass dominant) [N/m]."""
    p = check_positive(m2=m2, omega_n=omega_n)
    return p["m2"] * p["omega_n"] ** 2


# ----------------------------------------------------------------------------------------
# Frequency response
# ----------------------------------------------------------------------------------------
def frequency_response_h1(t, u, y, nperseg: Optional[int] = None,
                          smooth_bins: int = 9) -> Dict[str, np.ndarray]:
    """H1 estimate ``Syu / Suu`` with coherence and per-bin variance.

    Welch averaging with a Hann window and 50 % overlap. The variance of H1 at each bin is
    ``S_nn / sum |U_i|^2`` with the output-noise power ``S_nn`` estimated from the per-segment
    residuals ``Y_i - H U_i`` (valid for any excitation, chirps included) and smoothed over
    ``smooth_bins`` neighbouring bins. Default ``nperseg``: a quarter of the record (a power
    of two), long enough that window leakage does not bias a resonance sweep.

    Returns
    -------
    dict
        ``f`` [Hz], ``H`` (complex), ``coherence``, ``var`` (complex variance of H),
        ``input_power`` (sum of |U_i|^2, to find the excited band), ``n_segments``.
    """
    t, s = check_signals(t, min_samples=64, u=u, y=y)
    dt = sample_period(t)
    n = t.size
    if nperseg is None:
        nperseg = int(2 ** math.floor(math.log2(max(64, n / 4))))
    nperseg = int(nperseg)
    if nperseg < 16 or nperseg > n:
        raise ExperimentError(f"nperseg={nperseg} must be between 16 and the record length {n}")
    step = nperseg // 2
    starts = np.arange(0, n - nperseg + 1, step)
    if starts.size < 2:
        raise ExperimentError(
            "record shorter than two Welch segments; record longer or lower nperseg")
    win = signal.windows.hann(nperseg, sym=False)
    idx = starts[:, None] + np.arange(nperseg)[None, :]
    U = np.fft.rfft(signal.detrend(s["u"][idx], axis=1, type="constant") * win, axis=1)
    Y = np.fft.rfft(signal.detrend(s["y"][idx], axis=1, type="constant") * win, axis=1)
    Suu = np.sum(np.abs(U) ** 2, axis=0)
    Syy = np.sum(np.abs(Y) ** 2, axis=0)
    Syu = np.sum(Y * np.conj(U), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        H = Syu / Suu
        coh = np.abs(Syu) ** 2 / (Suu * Syy)
        resid = np.sum(np.abs(Y - H[None, :] * U) ** 2, axis=0) / max(1, starts.size - 1)
        # the output-noise spectrum is smooth: average it over neighbouring bins so the
        # weights of later fits are not themselves noisy (noisy weights understate errors)
        resid = np.convolve(resid, np.ones(smooth_bins) / smooth_bins, mode="same")
        var = resid / Suu
    f = np.fft.rfftfreq(nperseg, dt)
    return {"f": f, "H": H, "coherence": coh, "var": var, "input_power": Suu,
            "n_segments": int(starts.size)}


def _local_second_order(w: np.ndarray, H: np.ndarray, var: np.ndarray, iters: int = 12):
    """Weighted Sanathanan-Koerner fit of ``(n1 s + n0)/(s^2 + d1 s + d0)``.

    Returns (d0, d1, n0, n1, cov of [n0, n1, d0, d1], reduced chi^2).
    """
    s = 1j * w
    Dprev = np.ones_like(s)
    p = None
    wt = 1.0 / np.sqrt(var)
    for _ in range(iters):
        # n0 + n1 s - d0 H - d1 s H = s^2 H, weighted by 1/(|Dprev| sigma)
        A = np.column_stack([np.ones_like(s), s, -H, -s * H])
        b = s ** 2 * H
        sc = wt / np.abs(Dprev)
        Ar = np.vstack([(A * sc[:, None]).real, (A * sc[:, None]).imag])
        br = np.concatenate([(b * sc).real, (b * sc).imag])
        # column scaling for conditioning
        cs = np.linalg.norm(Ar, axis=0)
        cs[cs == 0] = 1.0
        pn, *_ = np.linalg.lstsq(Ar / cs, br, rcond=None)
        p_new = pn / cs
        Dprev = s ** 2 + p_new[3] * s + p_new[2]
        if p is not None and np.allclose(p_new, p, rtol=1e-10, atol=0):
            p = p_new
            break
        p = p_new
    n0, n1, d0, d1 = p
    # covariance: at convergence the weighted residual is (model - H)/sigma
    sc = wt / np.abs(Dprev)
    A = np.column_stack([np.ones_like(s), s, -H, -s * H])
    Ar = np.vstack([(A * sc[:, None]).real, (A * sc[:, None]).imag]) * math.sqrt(2.0)
    model = (n0 + n1 * s) / (s ** 2 + d1 * s + d0)
    r = (model - H) * wt
    dof = max(1, 2 * s.size - 4)
    chi2 = float(np.sum(np.abs(r) ** 2)) / dof
    cs = np.linalg.norm(Ar, axis=0)
    cs[cs == 0] = 1.0
    M = (Ar / cs).T @ (Ar / cs)
    cov = np.linalg.pinv(M) / np.outer(cs, cs) * max(1.0, chi2)
    return d0, d1, n0, n1, cov, chi2


def _k_from_eq16(m1, m2, b1, b2, w) -> Optional[float]:
    try:
        return spring_rate_quadratic(m1, m2, b1, b2, w).k
    except ExperimentError:
        return None


def resonance_from_sweep(t, current_command, load_force, *, m1: Optional[float] = None,
                         m2: Optional[float] = None, b1: Optional[float] = None,
                         b2: Optional[float] = None,
                         param_std: Optional[Mapping[str, float]] = None,
                         nperseg: Optional[int] = None,
                         f_range: Optional[Tuple[float, float]] = None,
                         band: float = 0.3, min_coherence: float = 0.8) -> ExperimentResult:
    """Resonant frequency from a current-command sweep, and k by eqs. (16) and (20).

    Parameters
    ----------
    t : array_like
        Times [s], uniform sampling.
    current_command : array_like
        ``current_command`` Ic [A] (or the measured ``motor_current``): the sweep input, a
        small-amplitude chirp or stepped sine.
    load_force : array_like
        ``load_force`` Ft [N].
    m1, m2, b1, b2 : float, optional
        Model parameters; with all four, k is solved from eq. (16); with ``m2``, eq. (20).
    param_std : mapping, optional
        Standard uncertainties of ``m1, m2, b1, b2`` (propagated into k).
    nperseg : int, optional
        Welch segment length (default: record / 4, a power of two).
    f_range : (float, float), optional
        Frequency band [Hz] searched for the peak; default: the excited band.
    band : float
        Half-width of the local fit around the peak, as a fraction of its frequency.
    min_coherence : float
        Below this coherence at the peak the result is flagged ``low_coherence``.

    Returns
    -------
    ExperimentResult
        Estimates ``omega_n`` [rad/s] (local fit), ``f_n`` [Hz], ``omega_peak`` [rad/s]
        (magnitude peak, parabola over the top 1 dB), ``zeta_resonance``, and when the
        parameters are given
        ``k_eq16``, ``k_eq20`` [N/m]; ``flags["eq20_error_pct"]`` = (k_eq20 / k_eq16 - 1) 100,
        ``flags["eq16_status"]``. ``details``: f, |H| dB, phase, coherence.
    """
    if not 0 < band < 1:
        raise ExperimentError(f"band = {band} must be a fraction between 0 and 1")
    if not 0 < min_coherence <= 1:
        raise ExperimentError(f"min_coherence = {min_coherence} must be in (0, 1]")
    fr = frequency_response_h1(t, current_command, load_force, nperseg=nperseg)
    f, H, coh, var, P = fr["f"], fr["H"], fr["coherence"], fr["var"], fr["input_power"]
    excited = (P > 1e-3 * np.max(P[1:])) & (f > 0) & np.isfinite(H) & (var > 0)
    if f_range is not None:
        lo, hi = float(f_range[0]), float(f_range[1])
        if not 0 <= lo < hi:
            raise ExperimentError("f_range must be (low, high) with 0 <= low < high [Hz]")
        excited &= (f >= lo) & (f <= hi)
    if np.sum(excited) < 7:
        raise ExperimentError(
            "fewer than 7 excited frequency bins; sweep a wider band, record longer or "
            "raise nperseg")
    mag = np.where(excited, np.abs(H), 0.0)
    ip = int(np.argmax(mag))
    flags: Dict = {"n_segments": fr["n_segments"], "frequency_resolution_hz": float(f[1] - f[0])}
    if ip == 0 or ip == f.size - 1 or not excited[ip - 1] or not excited[ip + 1]:
        raise ExperimentError(
            f"the largest response is at the edge of the excited band ({f[ip]:.3g} Hz); sweep "
            "past the resonance on both sides")
    f_peak, peak_db, f_peak_std = _magnitude_peak(f, H, excited, ip)
    flags["coherence_at_peak"] = float(coh[ip])
    flags["low_coherence"] = bool(coh[ip] < min_coherence)

    lf = _local_fit(t, current_command, load_force, f, H, var, excited, f_peak, band)
    d0, d1, n0, n1, chi2 = lf["d0"], lf["d1"], lf["n0"], lf["n1"], lf["chi2"]
    wn, wn_stat, wn_sys, wn_std = lf["wn"], lf["wn_stat"], lf["wn_sys"], lf["wn_std"]
    zeta, zeta_std = lf["zeta"], lf["zeta_std"]
    flags["local_fit_chi2"] = chi2
    flags["omega_n_std_statistical"] = wn_stat
    flags["omega_n_std_resolution"] = wn_sys
    flags["fit_bins"] = lf["bins"]
    # the peak estimate's uncertainty: a fraction of a bin; take the bin width / sqrt(12)
    est: Dict[str, Estimate] = {
        "omega_n": make_estimate("omega_n", wn, "rad/s", wn_std, "fit"),
        "f_n": make_estimate("f_n", wn / (2 * np.pi), "Hz", wn_std / (2 * np.pi), "fit"),
        "omega_peak": make_estimate("omega_peak", 2 * np.pi * f_peak, "rad/s",
                                    2 * np.pi * f_peak_std, "regression"),
        "zeta_resonance": make_estimate("zeta_resonance", zeta, "1", zeta_std, "fit"),
    }
    flags["peak_magnitude_db"] = peak_db

    sd = dict(param_std or {})
    for key in sd:
        if key not in ("m1", "m2", "b1", "b2"):
            raise ExperimentError(f"param_std has unknown key {key!r}; use m1, m2, b1, b2")
    msg = f"resonance {wn / (2 * np.pi):.4g} Hz (peak {f_peak:.4g} Hz), zeta {zeta:.3g}"
    k_msg, k_ok, details_q = _spring_rates(est, flags, m1, m2, b1, b2, wn, wn_std, sd)
    msg += k_msg
    ok = not flags["low_coherence"] and k_ok
    if flags["low_coherence"]:
        msg += (f"; coherence at the peak only {coh[ip]:.2f}: raise the sweep amplitude or "
                "average more")
    keep = excited
    details = {
        "f_hz": f[keep].tolist(),
        "magnitude_db": (20 * np.log10(np.abs(H[keep]))).tolist(),
        "phase_deg": np.degrees(np.angle(H[keep])).tolist(),
        "coherence": coh[keep].tolist(),
        "f_peak_hz": f_peak,
        "local_fit": {"d0": d0, "d1": d1, "n0": n0, "n1": n1},
        "eq16": details_q,
    }
    return ExperimentResult("resonance_from_sweep", est, flags, ok, msg, details)


def _local_fit(t, current_command, load_force, f: np.ndarray, H: np.ndarray, var: np.ndarray,
               excited: np.ndarray, f_peak: float, band: float) -> Dict[str, Any]:
    """The local second-order fit within ``band`` of the peak: its coefficients, omega_n
    with its statistical and resolution errors, zeta with its std, the bins used."""
    sel = excited & (f >= f_peak * (1 - band)) & (f <= f_peak * (1 + band))
    if np.sum(sel) < 5:
        raise ExperimentError(
            f"only {int(np.sum(sel))} bins within +/-{100 * band:.0f} % of the peak; raise "
            "nperseg (finer resolution) or band")
    w = 2 * np.pi * f[sel]
    d0, d1, n0, n1, cov, chi2 = _local_second_order(w, H[sel], np.real(var[sel]))
    if not (d0 > 0 and d1 > 0):
        raise ExperimentError("the local resonance fit found no stable lightly damped pole; "
                              "check the sweep covers the resonance with good coherence")
    wn = math.sqrt(d0)
    if not (w.min() <= wn <= w.max()):
        raise ExperimentError(
            f"the fitted resonance ({wn / (2 * np.pi):.3g} Hz) lies outside the analysed band "
            f"({w.min() / (2 * np.pi):.3g}-{w.max() / (2 * np.pi):.3g} Hz); sweep across the "
            "resonance or widen f_range")
    wn_stat = math.sqrt(max(cov[2, 2], 0.0)) / (2 * wn)
    wn_sys = _resolution_error(t, current_command, load_force, f, f_peak, band, wn)
    wn_std = math.sqrt(wn_stat ** 2 + wn_sys ** 2)
    zeta = d1 / (2 * wn)
    g = np.array([0, 0, -d1 / (4 * wn ** 3), 1 / (2 * wn)])
    zeta_std = math.sqrt(max(g @ cov @ g, 0.0))
    return {"d0": d0, "d1": d1, "n0": n0, "n1": n1, "chi2": chi2, "wn": wn, "wn_stat": wn_stat,
            "wn_sys": wn_sys, "wn_std": wn_std, "zeta": zeta, "zeta_std": zeta_std,
            "bins": int(np.sum(sel))}


def _spring_rates(est: Dict[str, Estimate], flags: Dict, m1, m2, b1, b2, wn: float,
                  wn_std: float, sd: Mapping[str, float]) -> Tuple[str, bool, Dict]:
    """k by eq. 20 (with m2) and eq. 16 (with all four parameters) into ``est``: (what the
    message adds, whether eq. 16 gave a root, eq. 16's details)."""
    if m2 is not None:
        m2f = check_positive(m2=m2)["m2"]
        k20 = spring_rate_approx(m2f, wn)
        rel = math.sqrt((2 * wn_std / wn) ** 2 + (sd.get("m2", 0.0) / m2f) ** 2)
        est["k_eq20"] = make_estimate("k_eq20", k20, "N/m", k20 * rel, "propagated")
    if None in (m1, m2, b1, b2):
        return "", True, {}
    q = spring_rate_quadratic(m1, m2, b1, b2, wn)
    flags["eq16_status"] = q.status
    details_q = {"c1": q.c1, "c2": q.c2, "c3": q.c3,
                 "roots": [[r.real, r.imag] for r in q.roots]}
    if q.k is None:
        return "; eq. 16: " + q.message, False, details_q
    est["k_eq16"] = make_estimate("k_eq16", q.k, "N/m",
                                  _k_eq16_std(m1, m2, b1, b2, wn, wn_std, sd), "propagated")
    if "k_eq20" in est:
        flags["eq20_error_pct"] = 100.0 * (est["k_eq20"].value / q.k - 1.0)
    msg = f"; k = {q.k:.4g} N/m (eq. 16)"
    if "eq20_error_pct" in flags:
        msg += f", eq. 20 is {flags['eq20_error_pct']:+.1f} % off"
    return msg, True, details_q


def _magnitude_peak(f: np.ndarray, H: np.ndarray, excited: np.ndarray,
                    ip: int) -> Tuple[float, float, float]:
    """(frequency, dB, frequency std) of the magnitude peak at bin ``ip``: the vertex of a
    parabola fitted to the dB magnitude over the contiguous bins within 1 dB of the maximum
    (a three-bin interpolation is at the mercy of the estimator's ripple when the resonance
    spans many bins); the bin itself when the parabola has no vertex there."""
    mdb = np.full(f.size, -np.inf)
    mdb[excited] = 20 * np.log10(np.abs(H[excited]))
    lo_i = ip
    while lo_i - 1 >= 0 and excited[lo_i - 1] and mdb[lo_i - 1] >= mdb[ip] - 1.0:
        lo_i -= 1
    hi_i = ip
    while hi_i + 1 < f.size and excited[hi_i + 1] and mdb[hi_i + 1] >= mdb[ip] - 1.0:
        hi_i += 1
    lo_i, hi_i = min(lo_i, ip - 1), max(hi_i, ip + 1)
    df = float(f[1] - f[0])
    fx = f[lo_i:hi_i + 1] - f[ip]
    X = np.column_stack([np.ones_like(fx), fx, fx ** 2])
    yy = mdb[lo_i:hi_i + 1]
    # three bins determine the parabola exactly (no residual, no covariance)
    fit = linear_fit(X, yy) if X.shape[0] > 3 else None
    cq = fit.coef if fit is not None else np.linalg.lstsq(X, yy, rcond=None)[0]
    if not (cq[2] < 0 and abs(-cq[1] / (2 * cq[2])) <= (hi_i - lo_i) * df):
        return float(f[ip]), float(mdb[ip]), df / math.sqrt(12)
    vtx = -cq[1] / (2 * cq[2])
    f_peak = float(f[ip] + vtx)
    peak_db = float(cq[0] + cq[1] * vtx + cq[2] * vtx ** 2)
    if fit is None:
        return f_peak, peak_db, df / math.sqrt(12)
    cov_q = fit.unscaled_cov * fit.rss / fit.dof
    gq = np.array([0.0, -1 / (2 * cq[2]), cq[1] / (2 * cq[2] ** 2)])
    return f_peak, peak_db, max(math.sqrt(max(gq @ cov_q @ gq, 0.0)), df / math.sqrt(12))


def _resolution_error(t, current_command, load_force, f: np.ndarray, f_peak: float,
                      band: float, wn: float) -> float:
    """Sensitivity of omega_n to the spectral resolution: the local fit repeated with
    half-length segments. Window leakage and the sweep's non-stationarity move the estimate
    with the segment length; that movement is added to the statistical error as a
    systematic term (0 when the repeat is not possible)."""
    wn_half = None
    nseg = int(2 * (f.size - 1))
    if nseg >= 64:
        try:
            fr2 = frequency_response_h1(t, current_command, load_force, nperseg=nseg // 2)
            f2 = fr2["f"]
            sel2 = ((f2 >= f_peak * (1 - band)) & (f2 <= f_peak * (1 + band))
                    & np.isfinite(fr2["H"]) & (np.real(fr2["var"]) > 0)
                    & (fr2["input_power"] > 1e-3 * np.max(fr2["input_power"][1:])))
            if np.sum(sel2) >= 5:
                r2 = _local_second_order(2 * np.pi * f2[sel2], fr2["H"][sel2],
                                         np.real(fr2["var"][sel2]))
                if r2[0] > 0:
                    wn_half = math.sqrt(r2[0])
        except ExperimentError:
            wn_half = None
    return abs(wn_half - wn) if wn_half is not None else 0.0


def _k_eq16_std(m1, m2, b1, b2, wn: float, wn_std: float, sd: Mapping[str, float]) -> float:
    """Standard uncertainty of eq. 16's k: central differences in omega_n and in each
    parameter with a stated uncertainty."""
    base = {"m1": float(m1), "m2": float(m2), "b1": float(b1), "b2": float(b2)}
    var_k = 0.0
    h = 1e-6 * wn
    kp = _k_from_eq16(base["m1"], base["m2"], base["b1"], base["b2"], wn + h)
    km = _k_from_eq16(base["m1"], base["m2"], base["b1"], base["b2"], wn - h)
    if kp is not None and km is not None:
        var_k += ((kp - km) / (2 * h) * wn_std) ** 2
    for name, sdev in sd.items():
        if sdev <= 0:
            continue
        pp = dict(base)
        pm = dict(base)
        hh = 1e-6 * max(abs(base[name]), 1.0)
        pp[name] += hh
        pm[name] -= hh
        a_ = _k_from_eq16(pp["m1"], pp["m2"], pp["b1"], pp["b2"], wn)
        b_ = _k_from_eq16(pm["m1"], pm["m2"], pm["b1"], pm["b2"], wn)
        if a_ is not None and b_ is not None:
            var_k += ((a_ - b_) / (2 * hh) * sdev) ** 2
    return math.sqrt(var_k)
