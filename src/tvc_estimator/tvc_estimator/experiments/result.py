"""Shared result types and input checks for the estimation experiments.

Every experiment in :mod:`tvc_estimator.experiments` returns an :class:`ExperimentResult`
holding named :class:`Estimate` objects (value, unit, standard deviation, 95 % confidence
interval and the method that produced them), diagnostic ``flags`` and plot-ready ``details``.
Unusable input raises :class:`ExperimentError` with a one-line message that says what is
wrong and what to do about it.

The helpers at the bottom (input checks, linear regression with t-intervals, noise-level
estimates, hysteresis lobe detection) are shared by the experiment modules. They are pure
numpy/scipy: no ROS, no file I/O.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np
from scipy import stats

__all__ = [
    "Estimate",
    "ExperimentResult",
    "ExperimentError",
    "to_jsonable",
    "make_estimate",
    "LinearFit",
    "linear_fit",
    "jacobian_covariance",
    "check_signals",
    "check_positive",
    "noise_std",
]


# ----------------------------------------------------------------------------------------
# Result types
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Estimate:
    """One estimated quantity.

    Attributes
    ----------
    name : str
        Symbol, e.g. ``"b2"``.
    value : float
        Estimated value in SI units.
    unit : str
        SI unit, e.g. ``"N s/m"``.
    std : float
        One-sigma standard uncertainty (``nan`` when it cannot be stated).
    ci95 : tuple of float
        Two-sided 95 % confidence interval.
    method : str
        How the value and its uncertainty were obtained: ``"regression"``,
        ``"propagated"``, ``"bootstrap"``, ``"jackknife"``, ``"fit"``, ``"design"``...
    """

    name: str
    value: float
    unit: str
    std: float
    ci95: Tuple[float, float]
    method: str

    def contains(self, truth: float) -> bool:
        """True when ``truth`` lies inside the 95 % confidence interval."""
        lo, hi = self.ci95
        return bool(lo <= truth <= hi)


@dataclass
class ExperimentResult:
    """Outcome of one experiment's analysis.

    Attributes
    ----------
    experiment : str
        Name of the experiment, e.g. ``"log_decrement"``.
    estimates : dict of str to Estimate
        The numbers the data supports. Empty when ``ok`` is False for a physical reason
        (e.g. an overdamped swing has no decrement).
    flags : dict
        Diagnostics (booleans, numbers, short strings), e.g. ``{"overdamped": True}``.
    ok : bool
        True when the estimates can be used.
    message : str
        One human-readable line; says why when ``ok`` is False.
    details : dict
        Plot/table material as plain lists and floats (JSON-able).
    """

    experiment: str
    estimates: Dict[str, Estimate]
    flags: Dict[str, Any]
    ok: bool
    message: str = ""
    details: Dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> Estimate:
        return self.estimates[name]

    def value(self, name: str) -> float:
        """Value of the estimate ``name``."""
        return self.estimates[name].value


class ExperimentError(ValueError):
    """Input that cannot be analysed. The message is one line: what is wrong, what to do."""


def to_jsonable(result: Any) -> Any:
    """Convert a result (or any nesting of dataclasses, dicts, arrays) to plain JSON types.

    Dataclasses become dicts, tuples and arrays become lists, numpy scalars become Python
    scalars and non-finite floats become ``None`` (JSON has no NaN).

    Parameters
    ----------
    result : ExperimentResult, Estimate or any nesting of them

    Returns
    -------
    dict or list or scalar
        Something ``json.dumps`` accepts with ``allow_nan=False``.
    """
    if dataclasses.is_dataclass(result) and not isinstance(result, type):
        return {f.name: to_jsonable(getattr(result, f.name)) for f in dataclasses.fields(result)}
    if isinstance(result, Mapping):
        return {str(k): to_jsonable(v) for k, v in result.items()}
    if isinstance(result, np.ndarray):
        return [to_jsonable(v) for v in result.tolist()]
    if isinstance(result, (list, tuple)):
        return [to_jsonable(v) for v in result]
    if isinstance(result, (bool, np.bool_)):
        return bool(result)
    if isinstance(result, (int, np.integer)):
        return int(result)
    if isinstance(result, (float, np.floating)):
        v = float(result)
        return v if math.isfinite(v) else None
    if isinstance(result, (complex, np.complexfloating)):
        return {"re": to_jsonable(result.real), "im": to_jsonable(result.imag)}
    if result is None or isinstance(result, str):
        return result
    return str(result)


def make_estimate(name: str, value: float, unit: str, std: float, method: str,
                  dof: Optional[float] = None) -> Estimate:
    """Build an :class:`Estimate` with a 95 % interval.

    The interval is ``value +/- t_{0.975,dof} std`` (Student t) when ``dof`` is given and
    finite, else ``value +/- 1.96 std`` (normal).
    """
    value = float(value)
    std = float(std)
    if dof is not None and np.isfinite(dof) and dof >= 1:
        q = float(stats.t.ppf(0.975, dof))
    else:
        q = float(stats.norm.ppf(0.975))
    if np.isfinite(std):
        ci = (value - q * std, value + q * std)
    else:
        ci = (float("nan"), float("nan"))
    return Estimate(name=name, value=value, unit=unit, std=std, ci95=ci, method=method)


# ----------------------------------------------------------------------------------------
# Input checks
# ----------------------------------------------------------------------------------------
def _as_1d(name: str, x: Any) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ExperimentError(f"{name} is not numeric; pass a 1-D array of floats") from None
    if a.ndim != 1:
        raise ExperimentError(f"{name} has shape {a.shape}; pass a 1-D array")
    return a


def check_signals(t: Any, min_samples: int = 10, **signals: Any
                  ) -> Tuple[np.ndarray, Dict[str, np.ndarray]]:
    """Check a time vector and signals sampled on it.

    Parameters
    ----------
    t : array_like
        Sample times [s]; must be finite and strictly increasing.
    min_samples : int
        Fewest samples the analysis can work with.
    **signals : array_like
        Signals, same length as ``t``, finite. ``None`` values are passed through.

    Returns
    -------
    t : ndarray
    signals : dict of ndarray

    Raises
    ------
    ExperimentError
        On mismatched lengths, non-finite values, too few samples or non-monotonic time.
    """
    ta = _as_1d("t", t)
    if ta.size < min_samples:
        raise ExperimentError(
            f"only {ta.size} samples; this analysis needs at least {min_samples}, record longer")
    if not np.all(np.isfinite(ta)):
        raise ExperimentError("t contains NaN or inf; drop or interpolate those samples first")
    if np.any(np.diff(ta) <= 0):
        i = int(np.argmax(np.diff(ta) <= 0))
        raise ExperimentError(
            f"t is not strictly increasing (at sample {i + 1}); sort the record and drop "
            "duplicates")
    out: Dict[str, np.ndarray] = {}
    for name, x in signals.items():
        if x is None:
            out[name] = None
            continue
        a = _as_1d(name, x)
        if a.size != ta.size:
            raise ExperimentError(
                f"{name} has {a.size} samples but t has {ta.size}; pass signals on the same "
                "time base")
        if not np.all(np.isfinite(a)):
            n = int(np.sum(~np.isfinite(a)))
            raise ExperimentError(
                f"{name} contains {n} NaN/inf samples; drop or interpolate them first")
        out[name] = a
    return ta, out


def check_positive(**values: Any) -> Dict[str, float]:
    """Check that scalar parameters are finite and > 0; return them as floats."""
    out = {}
    for name, v in values.items():
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ExperimentError(
                f"{name} = {v!r} is not a number; pass a positive float") from None
        if not np.isfinite(f) or f <= 0:
            raise ExperimentError(f"{name} = {v!r} must be finite and > 0")
        out[name] = f
    return out


def check_nonnegative(**values: Any) -> Dict[str, float]:
    """Check that scalar parameters are finite and >= 0; return them as floats."""
    out = {}
    for name, v in values.items():
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ExperimentError(f"{name} = {v!r} is not a number; pass a float >= 0") from None
        if not np.isfinite(f) or f < 0:
            raise ExperimentError(f"{name} = {v!r} must be finite and >= 0")
        out[name] = f
    return out


def sample_period(t: np.ndarray) -> float:
    """Median sample period [s]."""
    return float(np.median(np.diff(t)))


# ----------------------------------------------------------------------------------------
# Regression
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LinearFit:
    """Ordinary (or weighted) least-squares fit ``y = X @ coef``.

    ``cov`` is the coefficient covariance scaled by the residual variance (or, with known
    ``sigma``, by ``max(1, reduced chi^2)``); ``dof`` = samples - parameters.
    ``unscaled_cov`` is ``(X^T W X)^-1`` and ``residual_variance`` the weighted residual sum
    of squares over ``dof`` (the reduced chi^2 with ``sigma``), for callers that scale the
    covariance their own way (a noise floor, a sum of two variances).
    """

    coef: np.ndarray
    cov: np.ndarray
    dof: int
    residuals: np.ndarray
    rss: float
    r2: float
    unscaled_cov: np.ndarray
    residual_variance: float

    @property
    def std(self) -> np.ndarray:
        """The coefficients' standard deviations (square roots of the diagonal of ``cov``)."""
        return np.sqrt(np.diag(self.cov))


def linear_fit(X: np.ndarray, y: np.ndarray, sigma: Optional[np.ndarray] = None) -> LinearFit:
    """Least squares ``y ~ X coef`` with coefficient covariance.

    Parameters
    ----------
    X : ndarray, shape (n, p)
        Design matrix.
    y : ndarray, shape (n,)
    sigma : ndarray, optional
        Known per-sample standard deviations (weighted fit). The covariance is then
        ``(X^T W X)^-1`` times ``max(1, chi^2/dof)``, so an underfitting model widens it.

    Returns
    -------
    LinearFit
    """
    X = np.asarray(X, dtype=float)
    if X.ndim == 1:
        X = X[:, None]
    y = np.asarray(y, dtype=float)
    n, p = X.shape
    if n <= p:
        raise ExperimentError(
            f"{n} points for a {p}-parameter fit; need at least {p + 1}, collect more data")
    if sigma is None:
        w = np.ones(n)
    else:
        w = 1.0 / np.asarray(sigma, dtype=float) ** 2
    sw = np.sqrt(w)
    Xw = X * sw[:, None]
    yw = y * sw
    coef, *_ = np.linalg.lstsq(Xw, yw, rcond=None)
    res = y - X @ coef
    rss_w = float(np.sum(w * res ** 2))
    dof = n - p
    XtX_inv = np.linalg.pinv(Xw.T @ Xw)
    if sigma is None:
        cov = XtX_inv * (rss_w / dof)
    else:
        cov = XtX_inv * max(1.0, rss_w / dof)
    ss_tot = float(np.sum(w * (y - np.average(y, weights=w)) ** 2))
    r2 = 1.0 - rss_w / ss_tot if ss_tot > 0 else float("nan")
    return LinearFit(coef=coef, cov=cov, dof=dof, residuals=res, rss=float(np.sum(res ** 2)),
                     r2=r2, unscaled_cov=XtX_inv, residual_variance=rss_w / dof)


def jacobian_covariance(solution: Any) -> Optional[Tuple[np.ndarray, float, int]]:
    """Covariance of a nonlinear least-squares fit (a ``scipy.optimize.least_squares``
    solution) from its Jacobian at the optimum: ``(J^T J)^-1 s^2`` with the residual variance
    ``s^2 = sum(r^2) / dof``. Returns (covariance, s^2, dof), or None if ``J^T J`` is
    singular."""
    dof = max(1, solution.fun.size - solution.x.size)
    s2 = float(np.sum(solution.fun ** 2)) / dof
    try:
        cov = np.linalg.inv(solution.jac.T @ solution.jac) * s2
    except np.linalg.LinAlgError:
        return None
    return cov, s2, dof


# ----------------------------------------------------------------------------------------
# Signal helpers
# ----------------------------------------------------------------------------------------
def noise_std(x: np.ndarray, order: int = 2, robust: bool = True) -> float:
    """White-noise level of a smooth signal plus noise.

    Uses the ``order``-th difference: for white noise of standard deviation s it has
    standard deviation ``s * sqrt(binom(2 order, order))``. Slow signal content contributes
    little when the signal is sampled much faster than it changes. ``robust`` uses the median
    absolute deviation (immune to spikes and steps, but it underestimates quantisation
    noise, which is not Gaussian); otherwise the rms of the differences after discarding
    those beyond 6 robust sigmas (unless they are more than 1 % of the samples: then they are
    the distribution, e.g. quantisation steps, not outliers). Quantisation without dither
    (noise well below one step on a slow signal) is not white and is not measured correctly
    by either estimate.
    """
    d = np.diff(np.asarray(x, dtype=float), n=order)
    if d.size == 0:
        return 0.0
    scale = math.sqrt(math.comb(2 * order, order))
    mad = 1.4826 * float(np.median(np.abs(d - np.median(d))))
    if not robust:
        if mad > 0:
            keep = np.abs(d - np.median(d)) <= 6 * mad
            if np.mean(~keep) <= 0.01:
                d = d[keep]
        return float(np.sqrt(np.mean((d - np.mean(d)) ** 2))) / scale
    if mad == 0.0:
        # Quantised, nearly constant signals: the MAD can vanish; fall back to the rms.
        mad = float(np.std(d))
    return mad / scale


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average of odd length ``n`` (edges use the available samples)."""
    n = int(max(1, n))
    if n % 2 == 0:
        n += 1
    if n == 1:
        return np.asarray(x, dtype=float).copy()
    k = np.ones(n)
    num = np.convolve(x, k, mode="same")
    den = np.convolve(np.ones_like(x, dtype=float), k, mode="same")
    return num / den


def schmitt_lobes(x: np.ndarray, h: float) -> List[Tuple[int, int, int]]:
    """Split a zero-mean oscillation into lobes with hysteresis.

    A lobe starts when ``x`` passes ``+h`` (or ``-h``) and ends when it passes the opposite
    level, so noise around zero cannot create spurious crossings.

    Returns
    -------
    list of (start, stop, sign)
        ``x[start:stop]`` is one lobe of sign ``+1`` or ``-1``. The last lobe is closed by
        the end of the record (the caller decides whether to keep it).
    """
    lobes: List[Tuple[int, int, int]] = []
    state = 0
    start = 0
    above = x > h
    below = x < -h
    for i in np.flatnonzero(above | below):
        s = 1 if above[i] else -1
        if state == 0:
            state, start = s, 0
        elif s != state:
            lobes.append((start, int(i), state))
            state, start = s, int(i)
    if state != 0:
        lobes.append((start, len(x), state))
    return lobes


def refine_extremum(t: np.ndarray, x: np.ndarray, i: int, half_width: int,
                    noise: float) -> Tuple[float, float, float, bool]:
    """Time, value and value-std of an extremum by a parabola fit around sample ``i``.

    A parabola through ``2 half_width + 1`` samples averages the noise on the peak value;
    its standard error is taken from the fit (with ``noise`` as the per-sample level).
    The last item is False when the parabola has no vertex inside the window (then the raw
    sample is returned): the extremum is at a record edge or is not a smooth peak.
    """
    lo = max(0, i - half_width)
    hi = min(len(x), i + half_width + 1)
    if hi - lo < 5:
        return float(t[i]), float(x[i]), float(noise), False
    tt = t[lo:hi] - t[i]
    scale = max(float(np.max(np.abs(tt))), 1e-12)
    u = tt / scale
    X = np.column_stack([np.ones_like(u), u, u ** 2])
    fit = linear_fit(X, x[lo:hi])
    c0, c1, c2 = fit.coef
    if c2 == 0 or not np.isfinite(c2):
        return float(t[i]), float(x[i]), float(noise), False
    u0 = -c1 / (2 * c2)
    # vertex must lie inside the samples (a little slack at a record edge: released at rest)
    if not (float(np.min(u)) - 0.05 <= u0 <= float(np.max(u)) + 0.05):
        return float(t[i]), float(x[i]), float(noise), False
    val = c0 + c1 * u0 + c2 * u0 ** 2
    g = np.array([1.0, u0, u0 ** 2])
    # the stated noise is the floor: a parabola that fits too well does not shrink it
    s2 = max(noise ** 2, fit.rss / fit.dof)
    cov = fit.unscaled_cov * s2
    vstd = float(np.sqrt(max(g @ cov @ g, 0.0)))
    return float(t[i] + u0 * scale), float(val), vstd, True


def quantise(x: np.ndarray, step: float) -> np.ndarray:
    """Round ``x`` to multiples of ``step`` (used to model a resolver or ADC)."""
    return np.round(np.asarray(x, dtype=float) / step) * step
