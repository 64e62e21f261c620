"""Hammer ring-down (Figs. 9, 10) on synthetic records.

The struck structure is a single mode at the actuator arm: m2 = 315.228 kg on the lumped
spring k = 8.406e6 N/m (26 Hz), zeta = 0.03, driven by F_d = F_h d2 / d1 (eq. 10 as
corrected), with the transmitted force Ft = k x (linear) or k * deadzone(x, gap) plus a
weak 5 % spring through the gap (backlash). Imperfections: load cell 40 N rms with a 25 N
offset and a 30 N, 0.5 Hz pendulum swing riding under the ring; hammer load cell 5 N rms.

Tolerances from the Cramer-Rao bound of a decaying sinusoid in white noise:
var(omega) = var(decay rate) = 8 sigma^2 dt s^3 / A^2 (A initial amplitude, s decay rate);
5 such sigmas, for the hit with the smallest A.
"""

import json
import math

import numpy as np
import pytest
from scipy import signal

from tvc_estimator.experiments.hammer import detect_impulses, frequency_vs_amplitude, ring_down
from tvc_estimator.experiments.result import ExperimentError, to_jsonable

M, K, ZETA = 315.228, 8.40609e6, 0.03
D1, D2 = 0.5, 1.0
FS = 1000.0
SIG_F, SIG_H = 40.0, 5.0
WN = math.sqrt(K / M)
WD = WN * math.sqrt(1 - ZETA ** 2)
C = 2 * ZETA * math.sqrt(K * M)
HIT_T = 5e-3                   # half-sine hammer pulse (soft tip, big hammer) [s]


def hammer_signal(t, hits):
    fh = np.zeros_like(t)
    for th, peak in hits:
        m = (t >= th) & (t < th + HIT_T)
        fh[m] += peak * np.sin(np.pi * (t[m] - th) / HIT_T)
    return fh


def simulate(rng, hits=((0.5, 2000.0), (2.5, 4000.0), (4.5, 8000.0)), T=6.5, gap=0.0):
    """Ft and Fh sampled at 1 kHz; fine-step integration (20 kHz) for the nonlinear case."""
    sub = 20
    dtf = 1 / (FS * sub)
    tf = np.arange(0, T, dtf)
    fd = hammer_signal(tf, hits) * D2 / D1
    if gap == 0.0:
        sysd = signal.cont2discrete(([K], [M, C, K]), dtf, method="foh")
        ftf = signal.lfilter(np.ravel(sysd[0]), sysd[1], fd)
    else:
        x = v = 0.0
        ftf = np.empty_like(tf)
        kw = 0.05 * K

        def spring(x):
            dz = np.sign(x) * max(abs(x) - gap / 2, 0.0)
            return K * dz + kw * x

        for i in range(tf.size):        # semi-implicit Euler, omega dt = 8e-3
            a = (fd[i] - C * v - spring(x)) / M
            v += a * dtf
            x += v * dtf
            ftf[i] = spring(x)
    t = tf[::sub]
    ft = ftf[::sub] + 25.0 + 30.0 * np.sin(2 * np.pi * 0.5 * t) + rng.normal(0, SIG_F, t.size)
    fh = hammer_signal(t, hits) + rng.normal(0, SIG_H, t.size)
    return t, ft, fh


def crb(amp):
    s = ZETA * WN
    var = 8 * SIG_F ** 2 / FS * s ** 3 / amp ** 2
    return math.sqrt(var)           # rad/s, for both omega and the decay rate


def first_amplitude(peak):
    """Initial transmitted-force amplitude for a half-sine hit: k * impulse_d / (m wd)."""
    imp = peak * 2 * HIT_T / np.pi * D2 / D1
    return K * imp / (M * WD)


def test_linear_ring_down():
    hits = ((0.5, 2000.0), (2.5, 4000.0), (4.5, 8000.0))
    t, ft, fh = simulate(np.random.default_rng(61), hits)
    res = ring_down(t, ft, fh, d1=D1, d2=D2)
    assert res.ok and res.flags["n_impulses"] == 3 and res.flags["n_analysed"] == 3
    sd = crb(first_amplitude(2000.0))
    f_tol = 5 * sd / (2 * np.pi) + 0.002            # + hammer-pulse finite length effects
    z_tol = 5 * sd / WN + 0.002
    for r in res.details["ringdowns"]:
        assert abs(r["frequency_hz"] - WD / (2 * np.pi)) < f_tol
        assert abs(r["zeta"] - ZETA) < z_tol
        assert abs(r["zeta"] - 1.3 * ZETA) > z_tol      # negative control
        assert abs(r["frequency_hz"] - 1.3 * WD / (2 * np.pi)) > f_tol
        assert abs(r["zeta_peaks"] - ZETA) < 4 * z_tol  # coarser, peaks only
    # impulse areas: 2 peak T / pi; 5 samples across the pulse: trapezoid error ~3 %,
    # hammer noise integrated over the pulse < 0.02 N s
    areas = [r["impulse_area"] for r in res.details["ringdowns"]]
    for a, (_, pk) in zip(areas, hits):
        assert a == pytest.approx(2 * pk * HIT_T / np.pi, rel=0.05)
        assert a != pytest.approx(1.3 * 2 * pk * HIT_T / np.pi, rel=0.05)
    assert res["disturbance_impulse"].value == pytest.approx(res["impulse_area"].value * 2)
    # no backlash: the frequency does not depend on amplitude
    trend = frequency_vs_amplitude(res)
    assert not trend.flags["backlash_suspected"]
    slope = trend["slope_hz_per_neper"]
    assert slope.contains(0.0) or abs(slope.value) < 0.02


def test_backlash_frequency_drops_at_low_amplitude():
    t, ft, fh = simulate(np.random.default_rng(62), gap=40e-6)
    res = ring_down(t, ft, fh)
    assert res.flags["n_analysed"] >= 2
    trend = frequency_vs_amplitude(res)
    assert trend.flags["backlash_suspected"], trend.message
    json.dumps(to_jsonable(res), allow_nan=False)
    json.dumps(to_jsonable(trend), allow_nan=False)
    assert trend["slope_hz_per_neper"].ci95[0] > 0
    assert trend.flags["frequency_drop_pct"] > 3.0


def test_fit_ci_coverage():
    hits_f = hits_z = 0
    for seed in range(20):
        t, ft, fh = simulate(np.random.default_rng(600 + seed), hits=((0.3, 4000.0),), T=1.5)
        r = ring_down(t, ft, fh).details["ringdowns"][0]
        zf = abs(r["frequency_hz"] - WD / (2 * np.pi)) / r["frequency_hz_std"]
        zz = abs(r["zeta"] - ZETA) / r["zeta_std"]
        hits_f += zf < 1.96
        hits_z += zz < 1.96
    assert hits_f >= 16 and hits_z >= 16, (hits_f, hits_z)


def test_detect_impulses_and_errors():
    t, ft, fh = simulate(np.random.default_rng(63))
    hits = detect_impulses(t, fh)
    assert [round(h["t_hit"], 2) for h in hits] == [0.5, 2.5, 4.5]
    assert not any(h["under_resolved"] for h in hits)
    # a 2 ms pulse at 1 kHz is flagged: its area is not trustworthy
    t2 = np.arange(0, 1, 1 / FS)
    pulse = np.where((t2 >= 0.3) & (t2 < 0.302), 3000.0, 0.0)
    short = detect_impulses(t2, pulse + np.random.default_rng(1).normal(0, SIG_H, t2.size))
    assert short[0]["under_resolved"]
    with pytest.raises(ExperimentError, match="no hammer impulse"):
        ring_down(t, ft, np.random.default_rng(0).normal(0, SIG_H, t.size))
    with pytest.raises(ExperimentError):
        ring_down(t, ft[:-1], fh)
    with pytest.raises(ExperimentError):
        ring_down(t, ft, fh, d1=0.5)
    with pytest.raises(ExperimentError):
        frequency_vs_amplitude([])
