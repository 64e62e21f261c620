"""Stepped-sine frequency response (the paper's Figs. 8 and 11).

The closed-loop response is measured one frequency at a time: after the transient of each
step has settled, sine and cosine at the test frequency (plus an offset and a few
harmonics) are fitted by least squares to the command and to the output over a whole
number of cycles. The ratio of the fundamental phasors is the complex gain; the share of
the output's variance carried by the fundamental is a coherence-like quality figure and the
harmonics give the distortion (backlash and friction show there).

Phasor convention: a signal ``a cos(w t) + b sin(w t)`` has phasor ``a - j b``, so that the
signal is ``Re(X exp(j w t))``; the gain ``Y / X`` has the usual meaning of ``G(j w)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
from scipy.optimize import minimize_scalar

from .result import (
    ExperimentError,
    ExperimentResult,
    check_signals,
    linear_fit,
    make_estimate,
    schmitt_lobes,
)

__all__ = ["Peak", "detect_segments", "find_segments", "stepped_sine_response", "bandwidth_3db",
           "resonant_peak", "compare_with_model"]

DB = 20.0 / math.log(10.0)     # dB per neper


@dataclass(frozen=True)
class Peak:
    """A magnitude peak: frequency [Hz], magnitude [dB], magnitude above the first point [dB]."""

    frequency_hz: float
    magnitude_db: float
    relative_db: float
    interior: bool


def _upward_crossings(t: np.ndarray, c: np.ndarray, h: float) -> np.ndarray:
    """Times of upward zero crossings of ``c`` that are confirmed by hysteresis ``h``."""
    out = []
    for a, b, sg in schmitt_lobes(c, h):
        if sg != 1 or a == 0:
            continue
        j = a
        while j > 0 and c[j - 1] >= 0:
            j -= 1
        if j == 0:
            continue
        # linear interpolation between samples j-1 (< 0) and j (>= 0)
        c0, c1 = c[j - 1], c[j]
        frac = -c0 / (c1 - c0) if c1 != c0 else 0.0
        out.append(t[j - 1] + frac * (t[j] - t[j - 1]))
    return np.asarray(out)


def detect_segments(t, command, frequencies_hz: Sequence[float], rel_tol: float = 0.05,
                    min_cycles: int = 3) -> List[Tuple[float, float, float]]:
    """Find the stretch of a stepped-sine command at each listed frequency.

    Upward zero crossings of the (mean-removed) command, confirmed by hysteresis, give the
    local period; consecutive periods within ``rel_tol`` of a listed frequency form that
    frequency's segment, less its first and last periods (which may straddle a step).

    Returns
    -------
    list of (f_hz, t_start, t_end)
        In time order; a frequency with fewer than ``min_cycles`` detected cycles is left out.
    """
    t, s = check_signals(t, min_samples=20, command=command)
    c = s["command"] - np.median(s["command"])
    freqs = np.asarray(frequencies_hz, dtype=float)
    if freqs.size == 0 or np.any(~np.isfinite(freqs)) or np.any(freqs <= 0):
        raise ExperimentError("frequencies_hz must be a non-empty list of positive numbers")
    amp = float(np.percentile(np.abs(c), 99))
    if amp <= 0:
        raise ExperimentError("the command is constant; pass the stepped-sine command signal")
    tc = _upward_crossings(t, c, 0.02 * amp)
    if tc.size < 2:
        raise ExperimentError("fewer than two cycles found in the command; is it a sine sweep?")
    per_f = 1.0 / np.diff(tc)
    # nearest listed frequency for each period
    idx = np.argmin(np.abs(np.log(per_f[:, None] / freqs[None, :])), axis=1)
    match = np.abs(per_f / freqs[idx] - 1) <= rel_tol
    segs = []
    i = 0
    while i < per_f.size:
        if not match[i]:
            i += 1
            continue
        j = i
        while j + 1 < per_f.size and match[j + 1] and idx[j + 1] == idx[i]:
            j += 1
        # the first and last matched periods may straddle a step between frequencies (a
        # mixed period can look right by chance): drop both
        ncyc = j - i - 1
        if ncyc >= min_cycles:
            segs.append((float(freqs[idx[i]]), float(tc[i + 1]), float(tc[j])))
        i = j + 1
    return segs


def command_cycles(t: np.ndarray, command: np.ndarray, hysteresis: float = 0.01
                   ) -> np.ndarray:
    """The start of each cycle of a (median-removed) command [s]: its upward zero crossings,
    confirmed by a hysteresis of ``hysteresis`` times its 99th-percentile amplitude.

    A sine that starts from a hold starts its first cycle where it leaves the hold, and one
    that ends in a hold ends its last cycle where it comes back: both count as upward
    crossings, or a stepped sine's first and last steps would each lose a cycle. (Within the
    hysteresis band a hold stays put, a crossing sweeps through it.) The hysteresis is small
    because a command is clean; it must stay below the smallest step's amplitude (the
    stepped sines cut it to 7 % of the largest near the resonance).
    """
    t = np.asarray(t, dtype=float)
    c = np.asarray(command, dtype=float) - float(np.median(command))
    amp = float(np.percentile(np.abs(c), 99))
    if amp <= 0:
        return np.zeros(0)
    h = hysteresis * amp
    state = np.where(c > h, 1, np.where(c < -h, -1, 0))
    starts = np.flatnonzero(np.r_[True, state[1:] != state[:-1]])
    ends = np.r_[starts[1:], c.size]
    # a hold stays put in the band; a crossing sweeps through it (three samples of a sweep
    # span more than half of it)
    hold = [state[a] == 0 and b - a >= 3 and np.ptp(c[a:b]) < 0.5 * h
            for a, b in zip(starts, ends)]
    out = []
    for r, (a, b) in enumerate(zip(starts, ends)):
        if state[a] == 1:
            j = int(a)
            while j > 0 and c[j - 1] > 0:
                j -= 1
            if j == 0:
                continue
            held = r > 0 and hold[r - 1]
            # out of a hold, the line through the first two rising samples: the hold's
            # last sample is not on the sine
            out.append(_crossing(t, c, j, j + 1, (j - 1, j)) if held and j + 1 < c.size
                       else _crossing(t, c, j - 1, j, (j - 1, j)))
        elif hold[r] and r > 0 and state[starts[r - 1]] == -1:
            # a hold after a negative lobe: the last cycle ends where the lobe comes back
            j = int(a) - 1
            while j + 1 < c.size and c[j + 1] < 0:
                j += 1
            if j + 1 < c.size and j > 0:
                out.append(_crossing(t, c, j - 1, j, (j, j + 1)))
    return np.unique(np.asarray(out, dtype=float))


def _crossing(t: np.ndarray, c: np.ndarray, i: int, j: int, within: Tuple[int, int]) -> float:
    """Where the line through samples ``i`` and ``j`` of ``c`` reaches zero, kept between
    the times of samples ``within``."""
    c0, c1 = c[i], c[j]
    tz = t[i] - c0 * (t[j] - t[i]) / (c1 - c0) if c1 != c0 else t[i]
    return float(min(max(tz, t[within[0]]), t[within[1]]))


def find_segments(t, command, rel_tol: float = 0.005, min_cycles: int = 4
                  ) -> List[Tuple[float, float, float]]:
    """The steps of a stepped-sine command and each one's frequency, from the command alone.

    Consecutive cycles (between upward zero crossings, :func:`command_cycles`) whose periods
    agree within ``rel_tol`` of their running median form one step; a step of fewer than
    ``min_cycles`` cycles is dropped (a cycle straddling two frequencies has a period of
    neither, so it falls out on its own). Each step's frequency is first the mean over its
    whole cycles, then refined by least squares: the frequency whose sine, cosine and offset
    fit the command best over the step (within ``rel_tol``).

    Returns
    -------
    list of (f_hz, t_start, t_end)
        In time order: the frequency and the first and last upward crossing of each step, the
        form :func:`stepped_sine_response` takes as ``segments``. Empty when no step holds
        ``min_cycles`` cycles of one frequency (not a stepped sine).
    """
    t, s = check_signals(t, min_samples=20, command=command)
    c = s["command"]
    tc = command_cycles(t, c)
    if tc.size < min_cycles + 1:
        return []
    per = np.diff(tc)
    segs = []
    i = 0
    while i < per.size:
        j = i + 1
        while j < per.size and abs(per[j] / np.median(per[i:j]) - 1.0) <= rel_tol:
            j += 1
        if j - i >= min_cycles:
            t0, t1 = float(tc[i]), float(tc[j])
            segs.append((_refine_frequency(t, c, t0, t1, (j - i) / (t1 - t0), rel_tol),
                         t0, t1))
        i = j
    return segs


def _refine_frequency(t: np.ndarray, c: np.ndarray, t0: float, t1: float, f0: float,
                      rel_tol: float) -> float:
    """The frequency in ``f0 (1 +- rel_tol)`` whose sine fits ``c`` on [t0, t1] best."""
    m = (t >= t0) & (t <= t1)
    tt, cc = t[m] - t0, c[m]

    def residual(f: float) -> float:
        w = 2.0 * np.pi * f
        a = np.column_stack([np.ones_like(tt), np.cos(w * tt), np.sin(w * tt)])
        coef, *_ = np.linalg.lstsq(a, cc, rcond=None)
        return float(np.sum((cc - a @ coef) ** 2))

    if tt.size < 8:
        return float(f0)
    res = minimize_scalar(residual, bounds=(f0 * (1 - rel_tol), f0 * (1 + rel_tol)),
                          method="bounded", options={"xatol": f0 * 1e-7})
    return float(res.x) if res.success and res.fun <= residual(f0) else float(f0)


def _fit_harmonics(tt: np.ndarray, x: np.ndarray, f: float, n_harm: int):
    """LS fit of offset + harmonics 1..n_harm; returns phasors, their variances, residual."""
    w = 2 * np.pi * f
    cols = [np.ones_like(tt)]
    for h in range(1, n_harm + 1):
        cols += [np.cos(h * w * tt), np.sin(h * w * tt)]
    fit = linear_fit(np.column_stack(cols), x)
    coef, XtX_inv, s2 = fit.coef, fit.unscaled_cov, fit.residual_variance
    ph = np.array([coef[2 * h - 1] - 1j * coef[2 * h] for h in range(1, n_harm + 1)])
    var = np.array([(XtX_inv[2 * h - 1, 2 * h - 1] + XtX_inv[2 * h, 2 * h]) * s2
                    for h in range(1, n_harm + 1)])
    return coef[0], ph, var, fit.residuals


def stepped_sine_response(t, command, output, frequencies_hz: Optional[Sequence[float]] = None,
                          segments: Optional[Sequence[Tuple[float, float, float]]] = None,
                          settle_cycles: float = 3.0, settle_time: float = 0.0,
                          n_harmonics: int = 5) -> ExperimentResult:
    """Complex gain output/command at each step of a stepped-sine test.

    Parameters
    ----------
    t : array_like
        Times [s].
    command : array_like
        Input, e.g. ``position_command`` xc [m] (or ``current_command``).
    output : array_like
        Response, e.g. ``actuator_position`` x1 [m] or ``load_force`` [N].
    frequencies_hz : sequence of float, optional
        Test frequencies; their segments are found with :func:`detect_segments`.
    segments : sequence of (f_hz, t_start, t_end), optional
        The protocol's own schedule (takes precedence over ``frequencies_hz``). With neither,
        the steps and their frequencies are found from the command (:func:`find_segments`).
    settle_cycles, settle_time : float
        Discarded at the start of each segment: ``max(settle_cycles / f, settle_time)`` [s].
    n_harmonics : int
        Harmonics fitted (the fundamental included); harmonics above Nyquist are skipped.

    Returns
    -------
    ExperimentResult
        ``details`` holds per-frequency lists: ``frequency_hz``, ``gain_re``, ``gain_im``,
        ``magnitude_db``, ``magnitude_db_std``, ``phase_deg`` (wrapped), ``phase_unwrapped_deg``,
        ``phase_deg_std``, ``quality`` (fraction of the output variance in the fundamental),
        ``thd`` (harmonic rms / fundamental), ``n_cycles``, ``command_amplitude``,
        ``output_amplitude``. Estimates: ``bandwidth_3db`` [Hz] and ``resonant_frequency``
        [Hz], ``resonant_peak_db`` when found. ``flags["skipped"]`` lists segments too short.
    """
    t, s = check_signals(t, min_samples=20, command=command, output=output)
    u, y = s["command"], s["output"]
    if segments is None and frequencies_hz is not None:
        segments = detect_segments(t, u, frequencies_hz)
        if not segments:
            raise ExperimentError("no stepped-sine segment matched frequencies_hz; check the list")
    elif segments is None:
        segments = find_segments(t, u)
        if not segments:
            raise ExperimentError("no step of one frequency (4 cycles or more) found in the "
                                  "command; is it a stepped sine? (or pass frequencies_hz)")
    if n_harmonics < 1:
        raise ExperimentError("n_harmonics must be >= 1")
    dt = float(np.median(np.diff(t)))
    nyq = 0.5 / dt
    rows: Dict[str, list] = {k: [] for k in _ROWS}
    skipped = []
    for seg in segments:
        row = _segment_gain(t, u, y, seg, nyq, settle_cycles, settle_time, n_harmonics)
        if isinstance(row, float):
            skipped.append(row)
            continue
        for k in _ROWS:
            rows[k].append(row[k])
    if not rows["frequency_hz"]:
        raise ExperimentError("every segment was too short after settling; lengthen the steps "
                              "or lower settle_cycles/settle_time")
    order = np.argsort(rows["frequency_hz"])
    for k in rows:
        rows[k] = [rows[k][i] for i in order]
    ph = np.unwrap(np.radians(rows["phase_deg"]))
    rows["phase_unwrapped_deg"] = np.degrees(ph).tolist()
    freqs = np.asarray(rows["frequency_hz"])
    est, flags = _response_figures(freqs, np.asarray(rows["magnitude_db"]), rows, skipped)
    msg = f"{freqs.size} frequencies {freqs[0]:.3g}-{freqs[-1]:.3g} Hz"
    if "bandwidth_3db" in est:
        msg += f"; -3 dB at {est['bandwidth_3db'].value:.3g} Hz"
    if flags["distorted"]:
        msg += f"; distortion up to {100 * flags['max_thd']:.1f} % THD (nonlinearity)"
    return ExperimentResult("stepped_sine_response", est, flags, True, msg, rows)


#: per-frequency rows of :func:`stepped_sine_response` (``details``), in this order
_ROWS = ("frequency_hz", "gain_re", "gain_im", "magnitude_db", "magnitude_db_std", "phase_deg",
         "phase_deg_std", "quality", "thd", "n_cycles", "command_amplitude",
         "output_amplitude", "command_quality")


def _segment_gain(t: np.ndarray, u: np.ndarray, y: np.ndarray, seg, nyq: float,
                  settle_cycles: float, settle_time: float, n_harmonics: int):
    """One segment's row (gain, its uncertainty, quality, distortion), or its frequency when
    the segment is too short once settled. Raises ExperimentError for a malformed one."""
    try:
        f, t0, t1 = (float(v) for v in seg)
    except (TypeError, ValueError):
        raise ExperimentError("each segment must be (f_hz, t_start, t_end)") from None
    if not (f > 0 and t1 > t0):
        raise ExperimentError(f"segment {seg!r}: need f > 0 and t_end > t_start")
    if f >= nyq:
        raise ExperimentError(f"{f} Hz is above the Nyquist frequency {nyq:.4g} Hz")
    ts = t0 + max(settle_cycles / f, settle_time)
    ncyc = int(math.floor((t1 - ts) * f + 1e-9))
    if ncyc < 1:
        return f
    te = ts + ncyc / f
    m = (t >= ts) & (t < te)
    if np.sum(m) < 8:
        return f
    nh = max(1, min(n_harmonics, int(nyq / f - 1e-9)))
    tt = t[m]
    _, U, Uv, ures = _fit_harmonics(tt, u[m], f, nh)
    yoff, Y, Yv, yres = _fit_harmonics(tt, y[m], f, nh)
    if abs(U[0]) == 0:
        return f
    G = Y[0] / U[0]
    rel2 = Yv[0] / max(abs(Y[0]) ** 2, 1e-300) + Uv[0] / abs(U[0]) ** 2
    rel = math.sqrt(rel2 / 2.0)       # per component (magnitude or phase)
    vy = float(np.var(y[m]))
    fund = 0.5 * abs(Y[0]) ** 2
    vu = float(np.var(u[m]))
    return {
        "frequency_hz": f, "gain_re": float(G.real), "gain_im": float(G.imag),
        "magnitude_db": float(20 * np.log10(abs(G))) if abs(G) > 0 else float("-inf"),
        "magnitude_db_std": DB * rel, "phase_deg": float(np.degrees(np.angle(G))),
        "phase_deg_std": float(np.degrees(rel)),
        "quality": float(fund / vy) if vy > 0 else 0.0,
        "thd": (float(np.sqrt(np.sum(np.abs(Y[1:]) ** 2)) / abs(Y[0]))
                if abs(Y[0]) > 0 else float("nan")),
        "n_cycles": ncyc, "command_amplitude": float(abs(U[0])),
        "output_amplitude": float(abs(Y[0])),
        "command_quality": float(0.5 * abs(U[0]) ** 2 / vu) if vu > 0 else 0.0}


def _response_figures(freqs: np.ndarray, mag: np.ndarray, rows: Dict[str, list],
                      skipped: List[float]) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """The -3 dB bandwidth (with its std from the magnitude's), the resonant peak, and the
    quality flags of a measured response."""
    est = {}
    flags: Dict = {"n_frequencies": int(freqs.size),
                   "skipped": ",".join(f"{f:g}" for f in skipped)}
    if freqs.size >= 2:
        bw = bandwidth_3db(freqs, mag)
        if bw is not None:
            # std from the magnitude uncertainty at the crossing over the local slope
            i = int(np.searchsorted(freqs, bw))
            i = min(max(i, 1), freqs.size - 1)
            slope = (mag[i] - mag[i - 1]) / (math.log(freqs[i]) - math.log(freqs[i - 1]))
            sd = math.hypot(rows["magnitude_db_std"][i], rows["magnitude_db_std"][i - 1])
            bw_std = bw * sd / abs(slope) if slope != 0 else float("nan")
            est["bandwidth_3db"] = make_estimate("bandwidth_3db", bw, "Hz", bw_std,
                                                 "interpolation")
        flags["bandwidth_found"] = bw is not None
    if freqs.size >= 3:
        pk = resonant_peak(freqs, mag)
        flags["peak_interior"] = pk.interior
        if pk.interior:
            est["resonant_frequency"] = make_estimate("resonant_frequency", pk.frequency_hz,
                                                      "Hz", float("nan"), "interpolation")
            est["resonant_peak_db"] = make_estimate("resonant_peak_db", pk.relative_db, "dB",
                                                    float("nan"), "interpolation")
    flags["min_quality"] = float(np.min(rows["quality"]))
    flags["max_thd"] = float(np.max(rows["thd"]))
    flags["distorted"] = bool(flags["max_thd"] > 0.1 or flags["min_quality"] < 0.9)
    return est, flags


def bandwidth_3db(freqs, mag_db, reference_db: Optional[float] = None) -> Optional[float]:
    """First frequency where the magnitude falls 3 dB below the reference.

    Parameters
    ----------
    freqs : array_like
        Increasing frequencies [Hz].
    mag_db : array_like
        Magnitude [dB].
    reference_db : float, optional
        Default: the lowest-frequency magnitude (the closed loop's dc gain).

    Returns
    -------
    float or None
        Crossing frequency [Hz], interpolated linearly in log-frequency; None if the
        magnitude never falls 3 dB below the reference in the measured band.
    """
    f = np.asarray(freqs, dtype=float)
    m = np.asarray(mag_db, dtype=float)
    if f.size != m.size or f.size < 2:
        raise ExperimentError("freqs and mag_db must have the same length (>= 2)")
    if np.any(np.diff(f) <= 0) or np.any(f <= 0):
        raise ExperimentError("freqs must be positive and strictly increasing")
    ref = m[0] if reference_db is None else float(reference_db)
    lvl = ref - 3.0
    below = np.flatnonzero(m < lvl)
    if below.size == 0:
        return None
    i = int(below[0])
    if i == 0:
        return float(f[0])
    lf0, lf1 = math.log(f[i - 1]), math.log(f[i])
    frac = (m[i - 1] - lvl) / (m[i - 1] - m[i])
    return float(math.exp(lf0 + frac * (lf1 - lf0)))


def resonant_peak(freqs, mag_db, f_range: Optional[Tuple[float, float]] = None) -> Peak:
    """Largest magnitude, refined by a parabola in log-frequency through three points.

    ``relative_db`` is the peak above the lowest-frequency point; ``interior`` is False when
    the maximum is at an end of the searched band (then no refinement is done). ``f_range``
    (Hz) restricts the search, e.g. to the mechanical resonance of Fig. 8 rather than the
    position loop's own peaking.
    """
    f = np.asarray(freqs, dtype=float)
    m = np.asarray(mag_db, dtype=float)
    if f.size != m.size or f.size < 3:
        raise ExperimentError("freqs and mag_db must have the same length (>= 3)")
    if np.any(np.diff(f) <= 0) or np.any(f <= 0):
        raise ExperimentError("freqs must be positive and strictly increasing")
    lo_i, hi_i = 0, f.size - 1
    if f_range is not None:
        inside = np.flatnonzero((f >= f_range[0]) & (f <= f_range[1]))
        if inside.size == 0:
            raise ExperimentError(f"no measured frequency inside f_range={f_range}")
        lo_i, hi_i = int(inside[0]), int(inside[-1])
    i = lo_i + int(np.argmax(m[lo_i:hi_i + 1]))
    if i == lo_i or i == hi_i:
        return Peak(float(f[i]), float(m[i]), float(m[i] - m[0]), False)
    x = np.log(f[i - 1:i + 2])
    yv = m[i - 1:i + 2]
    A = np.column_stack([np.ones(3), x - x[1], (x - x[1]) ** 2])
    c0, c1, c2 = np.linalg.solve(A, yv)
    if c2 >= 0:
        return Peak(float(f[i]), float(m[i]), float(m[i] - m[0]), True)
    u = -c1 / (2 * c2)
    u = min(max(u, x[0] - x[1]), x[2] - x[1])
    pk = c0 + c1 * u + c2 * u * u
    return Peak(float(math.exp(x[1] + u)), float(pk), float(pk - m[0]), True)


def compare_with_model(measured: Union[ExperimentResult, Mapping],
                       model_complex_gain: Union[Callable, Sequence[complex]]) -> ExperimentResult:
    """Magnitude [dB] and phase [deg] errors of a measured response against a model.

    Parameters
    ----------
    measured : ExperimentResult or mapping
        The result of :func:`stepped_sine_response` (or a mapping with ``frequency_hz``,
        ``gain_re``, ``gain_im``).
    model_complex_gain : callable or sequence of complex
        ``G(f_hz) -> complex`` (vectorised or not), or the model gains at the measured
        frequencies.

    Returns
    -------
    ExperimentResult
        ``details``: ``frequency_hz``, ``magnitude_error_db`` (measured - model),
        ``phase_error_deg`` (wrapped to +/-180). ``flags``: rms and max-abs of both.
    """
    rows = measured.details if isinstance(measured, ExperimentResult) else measured
    try:
        f = np.asarray(rows["frequency_hz"], dtype=float)
        G = (np.asarray(rows["gain_re"], dtype=float)
             + 1j * np.asarray(rows["gain_im"], dtype=float))
    except KeyError as e:
        raise ExperimentError(f"measured response lacks {e.args[0]!r}; pass the result of "
                              "stepped_sine_response") from None
    if callable(model_complex_gain):
        try:
            Gm = np.asarray(model_complex_gain(f), dtype=complex)
            if Gm.shape != f.shape:
                raise ValueError
        except (TypeError, ValueError):
            Gm = np.array([complex(model_complex_gain(float(x))) for x in f])
    else:
        Gm = np.asarray(model_complex_gain, dtype=complex)
    if Gm.shape != f.shape:
        raise ExperimentError(f"model gives {Gm.size} gains for {f.size} measured frequencies")
    if np.any(Gm == 0) or np.any(~np.isfinite(Gm)):
        raise ExperimentError("model gain is zero or non-finite at some measured frequency")
    ratio = G / Gm
    mag_err = 20 * np.log10(np.abs(ratio))
    ph_err = np.degrees(np.angle(ratio))
    flags = {
        "rms_magnitude_error_db": float(np.sqrt(np.mean(mag_err ** 2))),
        "max_abs_magnitude_error_db": float(np.max(np.abs(mag_err))),
        "rms_phase_error_deg": float(np.sqrt(np.mean(ph_err ** 2))),
        "max_abs_phase_error_deg": float(np.max(np.abs(ph_err))),
    }
    details = {"frequency_hz": f.tolist(), "magnitude_error_db": mag_err.tolist(),
               "phase_error_deg": ph_err.tolist(),
               "model_magnitude_db": (20 * np.log10(np.abs(Gm))).tolist(),
               "model_phase_deg": np.degrees(np.angle(Gm)).tolist()}
    msg = (f"rms error {flags['rms_magnitude_error_db']:.2f} dB, "
           f"{flags['rms_phase_error_deg']:.1f} deg over {f.size} frequencies")
    return ExperimentResult("compare_with_model", {}, flags, True, msg, details)
