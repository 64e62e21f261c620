"""Stepped-sine frequency response on a synthetic closed loop (paper Figs. 8, 11).

Plant: a 5 Hz position loop with some peaking times a lightly damped 27 Hz mode, simulated
continuously through every frequency step (transients included, first-order-hold
discretisation at 1 kHz). The measured output is the resolver: quantised at 1.24e-6 m,
plus 0.3e-6 m rms electrical noise. The command is 2.54 mm (0.1 in) except 0.5 mm near the
resonance, as in the paper.

Tolerance per frequency: the fundamental's amplitude from a least-squares fit over N samples
has std sigma sqrt(2/N) (sigma^2 = q^2/12 + noise^2); as a relative error of |Y| that is the
magnitude (in nepers) and phase (rad) std; 5 such sigmas plus 0.02 dB / 0.1 deg for what is
left of each step's transient after settling.
"""

import json
import math

import numpy as np
import pytest
from scipy import optimize, signal

from tvc_estimator.experiments.frequency_response import (
    bandwidth_3db,
    compare_with_model,
    detect_segments,
    resonant_peak,
    stepped_sine_response,
)
from tvc_estimator.experiments.result import ExperimentError, quantise, to_jsonable

FS = 1000.0
Q = 5.08e-3 / 4096
NOISE = 0.3e-6
SIG = math.sqrt(Q ** 2 / 12 + NOISE ** 2)
FREQS = np.unique(np.r_[np.round(np.geomspace(1.0, 40.0, 16), 3), 24.0, 25.5, 27.0, 28.5, 30.0])
SETTLE = 1.0


def model_tf(wb_scale=1.0):
    wb = 2 * np.pi * 5.0 * wb_scale
    wr = 2 * np.pi * 27.0
    num = np.polymul([wb ** 2], [1, 2 * 0.3 * wr, wr ** 2])
    den = np.polymul([1, 2 * 0.35 * wb, wb ** 2], [1, 2 * 0.06 * wr, wr ** 2])
    return num, den


def G(f, wb_scale=1.0):
    num, den = model_tf(wb_scale)
    s = 2j * np.pi * np.asarray(f, dtype=float)
    return np.polyval(num, s) / np.polyval(den, s)


def G_sim(f):
    """What the simulated record really contains: the first-order hold feeds the model the
    piecewise-linear interpolation of the sampled command, whose fundamental is the sine's
    times sinc^2(f / fs) (-0.046 dB at 40 Hz, zero phase)."""
    f = np.asarray(f, dtype=float)
    return G(f) * np.sinc(f / FS) ** 2


def record(rng, nonlinear=0.0, freqs=FREQS):
    segs, parts = [], []
    t0 = 0.0
    for f in freqs:
        amp = 0.5e-3 if 20 <= f <= 35 else 2.54e-3
        dur = max(3.0, SETTLE + 6.0 / f)
        n = int(round(dur * FS))
        tt = np.arange(n) / FS
        parts.append(amp * np.sin(2 * np.pi * f * tt))
        segs.append((float(f), t0, t0 + n / FS))
        t0 += n / FS
    xc = np.concatenate(parts)
    t = np.arange(xc.size) / FS
    num, den = model_tf()
    b, a, _ = signal.cont2discrete((num, den), 1 / FS, method="foh")
    x = signal.lfilter(np.ravel(b), a, xc)
    if nonlinear:
        # output dead zone (backlash-like) of half-width `nonlinear`
        x = np.sign(x) * np.maximum(np.abs(x) - nonlinear, 0.0)
    x1 = quantise(x + rng.normal(0, NOISE, t.size), Q)
    return t, xc, x1, segs


def tolerances(res):
    d = res.details
    out = []
    for f, ya, nc in zip(d["frequency_hz"], d["output_amplitude"], d["n_cycles"]):
        n = nc / f * FS
        rel = SIG * math.sqrt(2 / n) / ya
        out.append((5 * rel * 20 / math.log(10) + 0.02, 5 * math.degrees(rel) + 0.1))
    return np.array(out)


def test_gain_and_phase_match_model():
    t, xc, x1, segs = record(np.random.default_rng(51))
    res = stepped_sine_response(t, xc, x1, segments=segs, settle_time=SETTLE)
    d = res.details
    f = np.array(d["frequency_hz"])
    gm = G_sim(f)
    mag_err = np.array(d["magnitude_db"]) - 20 * np.log10(np.abs(gm))
    ph_err = (np.array(d["phase_deg"]) - np.degrees(np.angle(gm)) + 180) % 360 - 180
    tol = tolerances(res)
    assert np.all(np.abs(mag_err) < tol[:, 0]), np.c_[f, mag_err, tol[:, 0]]
    assert np.all(np.abs(ph_err) < tol[:, 1]), np.c_[f, ph_err, tol[:, 1]]
    # negative control: a loop with 1.3x the bandwidth is outside the tolerance somewhere
    g13 = G(f, 1.3)
    assert np.any(np.abs(np.array(d["magnitude_db"]) - 20 * np.log10(np.abs(g13))) > tol[:, 0])
    assert min(d["quality"]) > 0.99 and max(d["thd"]) < 0.01
    assert not res.flags["distorted"]
    # reported stds are honest: errors within 4 reported sigmas (plus transient allowance)
    assert np.all(np.abs(mag_err) < 4 * np.array(d["magnitude_db_std"]) + 0.02)


def test_compare_with_model():
    t, xc, x1, segs = record(np.random.default_rng(52))
    res = stepped_sine_response(t, xc, x1, segments=segs, settle_time=SETTLE)
    good = compare_with_model(res, G_sim)
    json.dumps(to_jsonable(res), allow_nan=False)
    json.dumps(to_jsonable(good), allow_nan=False)
    bad = compare_with_model(res, lambda f: G(f, 1.3))
    assert good.flags["max_abs_magnitude_error_db"] < 0.1
    assert good.flags["max_abs_phase_error_deg"] < 0.5
    assert bad.flags["max_abs_magnitude_error_db"] > 1.0
    # scalar-only callables work too
    scalar = compare_with_model(res, lambda f: complex(G_sim(np.array([f]))[0]))
    assert scalar.flags["rms_phase_error_deg"] == pytest.approx(good.flags["rms_phase_error_deg"])


def test_bandwidth_and_peak():
    t, xc, x1, segs = record(np.random.default_rng(53))
    res = stepped_sine_response(t, xc, x1, segments=segs, settle_time=SETTLE)
    # analytic -3 dB point of the model
    g0 = abs(G([1e-3])[0])
    f3 = optimize.brentq(lambda f: 20 * np.log10(abs(G([f])[0]) / g0) + 3, 5.0, 20.0)
    f = np.array(res.details["frequency_hz"])
    interp_truth = bandwidth_3db(f, 20 * np.log10(np.abs(G(f))), 20 * np.log10(g0))
    assert interp_truth == pytest.approx(f3, rel=0.03)        # sparse-grid interpolation
    bw = bandwidth_3db(f, res.details["magnitude_db"], 20 * np.log10(g0))
    assert bw == pytest.approx(interp_truth, rel=0.005)
    assert abs(bw / (1.3 * f3) - 1) > 0.1
    assert "bandwidth_3db" in res.estimates
    # resonance bump of the 27 Hz mode
    pk = resonant_peak(f, res.details["magnitude_db"], f_range=(15.0, 40.0))
    assert pk.interior and pk.frequency_hz == pytest.approx(27.0, rel=0.08)
    dense = np.geomspace(15, 40, 4001)
    true_pk = dense[np.argmax(np.abs(G(dense)))]
    assert abs(pk.frequency_hz / true_pk - 1) < 0.05


def test_segments_detected_from_frequency_list():
    t, xc, x1, segs = record(np.random.default_rng(54))
    found = detect_segments(t, xc, FREQS)
    assert [s[0] for s in found] == [s[0] for s in segs]
    for (f, a, b), (_, a0, b0) in zip(found, segs):
        assert a0 - 1e-9 <= a < a0 + 2.5 / f and b0 - 2.5 / f < b <= b0 + 2 / FS
    res = stepped_sine_response(t, xc, x1, frequencies_hz=FREQS, settle_time=SETTLE)
    assert res.flags["n_frequencies"] == FREQS.size


def test_distortion_flagged():
    t, xc, x1, segs = record(np.random.default_rng(55), nonlinear=0.2e-3)
    res = stepped_sine_response(t, xc, x1, segments=segs, settle_time=SETTLE)
    assert res.flags["distorted"] and res.flags["max_thd"] > 0.05


def test_short_segment_skipped_and_errors():
    t, xc, x1, segs = record(np.random.default_rng(56))
    segs2 = list(segs) + [(3.0, 0.0, 0.5)]
    res = stepped_sine_response(t, xc, x1, segments=segs2, settle_time=SETTLE)
    assert "3" in res.flags["skipped"]
    with pytest.raises(ExperimentError):                      # nothing to find the steps in
        stepped_sine_response(t, np.full_like(xc, 1e-3), x1)
    with pytest.raises(ExperimentError):
        stepped_sine_response(t, xc, x1[:-1], segments=segs)
    with pytest.raises(ExperimentError):
        stepped_sine_response(t, xc, x1, segments=[(600.0, 0.0, 1.0)])
    with pytest.raises(ExperimentError):
        bandwidth_3db([1, 1, 2], [0, -1, -5])
