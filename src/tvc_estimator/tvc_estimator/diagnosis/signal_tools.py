"""Signal tools of the diagnosis: filters, shifts and runs, whiteness, correlation, spectra,
frequency response.

Generic numpy/scipy functions on sampled signals (no model, no recording): the relations
(:mod:`.relations`) filter and shift with them, the localisation (:mod:`.localise`) finds a
window's band with :func:`dominant_band`, the fit and the selection weigh coloured residuals
by :func:`integrated_time`, and the standard diagnostics report :func:`whiteness`,
:func:`cross_correlation`, :func:`spectrum` and :func:`frequency_response`.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Tuple

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import butter, csd, sosfiltfilt, welch
from scipy.stats import chi2

# ------------------------------------------------------------------------------------------
# filters, shifts, runs
# ------------------------------------------------------------------------------------------

_SOS: Dict[Tuple[float, float], np.ndarray] = {}


def lowpass_sos(T: float, band: float):
    """The 4th-order Butterworth low-pass at ``band`` [Hz] for period ``T`` (second-order
    sections, cached)."""
    key = (T, band)
    if key not in _SOS:
        _SOS[key] = butter(4, band, fs=1.0 / T, output="sos")
    return _SOS[key]


def lowpass(a: np.ndarray, T: float, band: float) -> np.ndarray:
    """Zero-phase low-pass at ``band`` [Hz] (Butterworth, 4th order, forward-backward);
    records shorter than 64 samples are returned as they are."""
    if len(a) < 64:
        return a
    return sosfiltfilt(lowpass_sos(T, band), a)


def moving_average(a: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average of odd length n (shorter at the ends)."""
    n = max(1, int(n) | 1)
    if len(a) < n:
        return np.full_like(a, np.mean(a))
    c = np.cumsum(np.r_[0.0, a])
    h = n // 2
    idx = np.arange(len(a))
    lo = np.clip(idx - h, 0, len(a))
    hi = np.clip(idx + h + 1, 0, len(a))
    return (c[hi] - c[lo]) / (hi - lo)


def long_runs(mask: np.ndarray, n: int) -> np.ndarray:
    """Keep only runs of True of length >= n."""
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return m
    edges = np.flatnonzero(np.diff(np.r_[0, m.astype(int), 0]))
    out = np.zeros_like(m)
    for a, b in zip(edges[::2], edges[1::2]):
        if b - a >= n:
            out[a:b] = True
    return out


def shift_back(a: np.ndarray, n: int) -> np.ndarray:
    """a delayed by n samples (zeros first), as the simulator's queues do."""
    if n <= 0:
        return a
    out = np.zeros_like(a)
    out[n:] = a[:-n]
    return out


def shift_forward(a: np.ndarray, n: int) -> np.ndarray:
    """a advanced by n samples (last value held at the end)."""
    if n <= 0:
        return a
    out = np.empty_like(a)
    out[:-n] = a[n:]
    out[-n:] = a[-1]
    return out


# ------------------------------------------------------------------------------------------
# whiteness, correlation, spectra, bands
# ------------------------------------------------------------------------------------------

def autocorrelation(r: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalised autocorrelation of ``r`` (mean removed) at lags 0..max_lag (FFT)."""
    r = np.asarray(r, dtype=float) - np.mean(r)
    n = len(r)
    if n < 2 or not np.any(r):
        return np.zeros(max_lag + 1)
    f = np.fft.rfft(r, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:max_lag + 1]
    return ac / ac[0]


def whiteness(r: np.ndarray, first_lag: int = 3, max_lag: int = 50) -> Dict[str, float]:
    """Ljung-Box test on lags ``first_lag..max_lag`` (lags below are the relation's own
    averaging kernel), and the integrated autocorrelation time (samples)."""
    r = np.asarray(r, dtype=float)
    n = len(r)
    ac = autocorrelation(r, max_lag)
    lags = np.arange(first_lag, max_lag + 1)
    q = float(n * (n + 2) * np.sum(ac[lags] ** 2 / (n - lags))) if n > max_lag else 0.0
    dof = len(lags)
    tau = integrated_time(r)
    return {"ljung_box_q": q, "dof": dof, "p_value": float(chi2.sf(q, dof)),
            "integrated_time": tau, "white": bool(chi2.sf(q, dof) > 1e-3)}


def integrated_time(r: np.ndarray, max_lag: int = 2000) -> float:
    """1 + 2 sum of autocorrelations up to the first negative one (Geyer-style cut)."""
    n = len(r)
    if n < 10:
        return 1.0
    ac = autocorrelation(r, min(max_lag, n // 4))
    s = 0.0
    for k in range(1, len(ac)):
        if ac[k] <= 0:
            break
        s += ac[k]
    return float(1.0 + 2.0 * s)


def cross_correlation(r: np.ndarray, u: np.ndarray, T: float, max_lag_s: float = 0.05
                      ) -> Dict[str, float]:
    """Largest normalised cross-correlation of the residual with an input, and its lag (s);
    a residual a model explains should not correlate with the inputs."""
    r = np.asarray(r, dtype=float) - np.mean(r)
    u = np.asarray(u, dtype=float) - np.mean(u)
    n = min(len(r), len(u))
    r, u = r[:n], u[:n]
    den = math.sqrt(float(np.sum(r * r)) * float(np.sum(u * u)))
    if den == 0:
        return {"max_abs": 0.0, "lag_s": 0.0, "bound_95": 1.96 / math.sqrt(max(n, 1))}
    L = int(round(max_lag_s / T))
    f = np.fft.rfft(r, 2 * n) * np.conj(np.fft.rfft(u, 2 * n))
    cc = np.fft.irfft(f)
    cc = np.r_[cc[-L:], cc[:L + 1]] / den
    k = int(np.argmax(np.abs(cc)))
    return {"max_abs": float(abs(cc[k])), "lag_s": float((k - L) * T),
            "bound_95": 1.96 / math.sqrt(n)}


def spectrum(r: np.ndarray, T: float, nperseg: int = 1024) -> Tuple[np.ndarray, np.ndarray]:
    """Welch power spectral density of a residual (one-sided, unit^2/Hz)."""
    nperseg = min(nperseg, len(r))
    return welch(np.asarray(r, dtype=float), fs=1.0 / T, nperseg=nperseg)


def octave_bands(fs: float) -> List[Tuple[float, float]]:
    """[0, 1) Hz, then octaves [1, 2), [2, 4), ... up to the Nyquist frequency fs / 2."""
    bands = [(0.0, 1.0)]
    lo = 1.0
    while lo < fs / 2:
        bands.append((lo, min(2 * lo, fs / 2)))
        lo *= 2
    return bands


def dominant_band(r: np.ndarray, T: float, noise_var: float) -> Optional[List[float]]:
    """The octave band with most of the window's excess energy (None when broadband)."""
    n = len(r)
    if n < 8:
        return None
    x = np.asarray(r, dtype=float)
    X = np.fft.rfft(x * np.hanning(n))
    f = np.fft.rfftfreq(n, T)
    P = np.abs(X) ** 2
    P = P / max(np.sum(np.hanning(n) ** 2), 1e-30)      # periodogram ~ energy per bin
    white = noise_var          # expected per-bin level for white noise of variance noise_var
    excess = np.clip(P - white, 0.0, None)
    tot = excess.sum()
    if tot <= 0:
        return None
    bands = octave_bands(1.0 / T)
    res = 1.0 / (n * T)
    best, share = None, 0.0
    for lo, hi in bands:
        sel = ((f >= lo - 0.5 * res) & (f < hi + 0.5 * res) if hi - lo < res
               else (f >= lo) & (f < hi))
        s = excess[sel].sum() / tot
        if s > share:
            best, share = [float(lo), float(hi)], s
    # a window resolves frequencies only down to 1/(n T): merge the bands below that
    if best is not None and best[1] <= res:
        best = [0.0, float(res)]
    return best if share >= 0.4 else None


# ------------------------------------------------------------------------------------------
# frequency response of a swept-sine run
# ------------------------------------------------------------------------------------------

def frequency_response(t: np.ndarray, u: np.ndarray, y: np.ndarray, f_lo: float, f_hi: float,
                       points: int = 16, segment_s: float = 0.5) -> Dict[str, List[float]]:
    """Empirical frequency response ``y / u`` of a swept-sine run (H1 = P_uy / P_uu, Welch
    segments of ``segment_s``), magnitude in dB and phase in degrees at ``points``
    log-spaced frequencies inside the sweep's band, with the coherence."""
    T = float(np.median(np.diff(t)))
    n = max(64, int(round(segment_s / T)))
    u = np.asarray(u, float) - np.mean(u)
    y = np.asarray(y, float) - np.mean(y)
    f, Puu = welch(u, fs=1.0 / T, nperseg=n)
    _, Pyy = welch(y, fs=1.0 / T, nperseg=n)
    _, Puy = csd(u, y, fs=1.0 / T, nperseg=n)
    out = {"frequency_hz": [], "magnitude_db": [], "phase_deg": [], "coherence": []}
    for fq in np.exp(np.linspace(math.log(f_lo), math.log(f_hi), points)):
        k = int(np.argmin(np.abs(f - fq)))
        if Puu[k] <= 0:
            continue
        H = Puy[k] / Puu[k]
        out["frequency_hz"].append(float(f[k]))
        out["magnitude_db"].append(float(20 * math.log10(max(abs(H), 1e-300))))
        out["phase_deg"].append(float(math.degrees(math.atan2(H.imag, H.real))))
        out["coherence"].append(float(abs(Puy[k]) ** 2 / (Puu[k] * Pyy[k]))
                                if Pyy[k] > 0 else 0.0)
    return out


def control_grid(t: np.ndarray, Tc: float) -> Tuple[np.ndarray, np.ndarray]:
    """The control instants ``tc`` (period ``Tc``, from 0) over sample times ``t`` [s, from
    0], and for each sample the index of the last control instant at or before it: what a
    logger that reads the latest published value records."""
    tc = np.arange(int(np.floor(t[-1] / Tc + 1e-6)) + 1) * Tc
    k = np.clip(np.floor(t / Tc + 1e-6).astype(int), 0, len(tc) - 1)
    return tc, k


def between_noise(t: np.ndarray, tc: np.ndarray, k: np.ndarray, rng: np.random.Generator,
                  cubic: bool = False) -> np.ndarray:
    """Unit white noise at the control instants ``tc`` less its interpolation from the
    logged samples ``t`` (``k``: the control instant of each sample; linear, or a cubic
    spline with ``cubic``): the error a reconstruction from logged noisy samples makes
    between them, per unit noise, with its correlation (neighbouring control instants
    share the interpolated part) and 0 at the logged instants (the log holds them).

    A re-run on reconstructed inputs plus this noise scaled by the sensor's rms, against
    the re-run on the reconstruction alone, is the residual a correct model leaves there.
    Independent draws of the same marginal rms (``sqrt(1 + w^2 + (1-w)^2)``) would be
    wrong for filters with memory: the DFF's washout on a 1 kHz log of a 5 kHz loop gave
    0.93 A where the recording left 1.33 A, and this 1.32 A."""
    z = rng.standard_normal(len(tc))
    at = z[k]
    if cubic and len(t) >= 4:
        return z - CubicSpline(t, at)(tc)
    return z - np.interp(tc, t, at)


#: A departure sample stands this many robust noise rms above the floor; samples closer
#: than ``EVENT_MERGE_S`` belong to one event [s].
EVENT_Z = 8.0
EVENT_MERGE_S = 0.005


def robust_floor(d: np.ndarray) -> float:
    """The rms a difference signal has without its events: its 90th percentile of ``|d|``
    over 1.645 (the normal's; up to 10 % of the samples may be events without moving it)."""
    a = np.abs(np.asarray(d, float))
    a = a[np.isfinite(a)]
    return float(np.percentile(a, 90.0)) / 1.645 if a.size else 0.0


def departure_events(t: np.ndarray, d: np.ndarray, floor: float, z: float = EVENT_Z,
                     merge_s: float = EVENT_MERGE_S) -> List[Dict[str, float]]:
    """Where a difference signal ``d`` (recorded input less the modelled one) stands out of
    its noise ``floor``: contiguous runs of ``|d| > z floor`` (gaps under ``merge_s``
    merged), each with its start and end [s], the signed peak and its time, and the area
    (``sum d dt``, in ``d``'s unit times s)."""
    t = np.asarray(t, float)
    d = np.asarray(d, float)
    over = np.isfinite(d) & (np.abs(d) > z * max(floor, 1e-300))
    idx = np.flatnonzero(over)
    if not idx.size:
        return []
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    splits = np.flatnonzero(np.diff(t[idx]) > merge_s) + 1
    events = []
    for run in np.split(idx, splits):
        a, b = int(run[0]), int(run[-1])
        seg = d[a:b + 1]
        k = a + int(np.argmax(np.abs(seg)))
        events.append({"t_start": float(t[a]), "t_end": float(t[b]), "t_peak": float(t[k]),
                       "peak": float(d[k]), "area": float(np.sum(seg) * dt)})
    return events
