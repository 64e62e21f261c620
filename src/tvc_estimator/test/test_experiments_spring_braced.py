"""Braced-pendulum spring rate, on synthetic quasi-static torque ramps.

Imperfections: load cell 40 N rms (0.2 % of 20 kN) with a 30 N offset; resolver x1 quantised
at 1.24e-6 m; string pot x2 with 20e-6 m rms noise and 12-bit (24.4e-6 m) steps over 0.1 m;
the brace itself yields (x2 moves F / 2e8 m).

Tolerance: the slope's white-noise std is sigma_eff / (sqrt(n) std(d)) with the effective
force noise sigma_eff^2 = sigma_F^2 + k^2 sigma_d^2 (deflection noise mapped through k);
estimates must land within 5 of those sigmas plus 0.1 % for the imperfectly corrected
errors-in-variables bias (itself ~0.1 %).
"""

import json
import math

import numpy as np
import pytest

from tvc_estimator.experiments.result import ExperimentError, quantise, to_jsonable
from tvc_estimator.experiments.spring_braced import spring_rate_braced

K = 8.40609e6
SIG_F, OFF_F = 40.0, 30.0
Q1 = 5.08e-3 / 4096
SIG_X2, Q2 = 20e-6, 0.1 / 4096
K_BRACE = 2e8
FS = 500.0
SIG_D = math.sqrt(SIG_X2 ** 2 + Q2 ** 2 / 12 + Q1 ** 2 / 12)


def ramp(rng, bipolar=True, fmax=10e3, T=20.0, gap=0.0, soft=0.0):
    t = np.arange(0, T, 1 / FS)
    if bipolar:   # 0 -> +F -> -F -> 0
        F = fmax * np.interp(t, [0, T / 4, 3 * T / 4, T], [0, 1, -1, 0])
    else:         # 0 -> +F -> 0
        F = fmax * np.interp(t, [0, T / 2, T], [0, 1, 0])
    x2 = F / K_BRACE
    d = F / K + 0.5 * gap * np.sign(F)             # dead band: nut crosses the gap at F = 0
    if soft > 0:
        # progressive contact: dF/dd = k (1 - exp(-d/s)), solved for d given F numerically
        dd = np.linspace(0, 10 * fmax / K, 20001)
        ff = K * (dd - soft * (1 - np.exp(-dd / soft)))
        d = np.interp(F, ff, dd)
    x1 = x2 + d
    x1m = quantise(x1, Q1)
    x2m = quantise(x2 + rng.normal(0, SIG_X2, t.size), Q2)
    Fm = F + OFF_F + rng.normal(0, SIG_F, t.size)
    return t, x1m, x2m, Fm, d


def k_tol(d, frac=1.0):
    n = d.size * frac
    sig_eff = math.sqrt(SIG_F ** 2 + (K * SIG_D) ** 2)
    return 5 * sig_eff / (math.sqrt(n) * np.std(d)) + 1e-3 * K


def test_linear_spring():
    t, x1, x2, F, d = ramp(np.random.default_rng(21))
    res = spring_rate_braced(t, x1, x2, F)
    tol = k_tol(d)
    assert abs(res["k"].value - K) < tol
    assert abs(res["k"].value - 1.3 * K) > tol            # negative control
    # offset: 5 sigma of the intercept (force and mapped deflection noise) + 10 N for the
    # errors-in-variables correction's shift of the line
    off_tol = 5 * math.sqrt(SIG_F ** 2 + (K * SIG_D) ** 2) / math.sqrt(d.size) + 10
    assert abs(res["force_offset"].value - OFF_F) < off_tol
    assert not res.flags["dead_band"] and not res.flags["soft_near_zero"]
    assert not res.flags["nonlinear"]
    assert res.flags["fraction_used"] == 1.0
    assert 0 < res.flags["eiv_correction"] < 0.01
    assert res["k"].contains(K)


@pytest.mark.parametrize("gap", [60e-6, 150e-6], ids=["gap_60um", "gap_150um"])
def test_dead_band_detected_and_excluded(gap):
    t, x1, x2, F, d = ramp(np.random.default_rng(22), gap=gap)
    res = spring_rate_braced(t, x1, x2, F)
    assert res.flags["dead_band"]
    json.dumps(to_jsonable(res), allow_nan=False)
    w = res["dead_band_width"]
    # width tolerance: 5 sigma of a two-intercept difference divided by k, plus 2 steps
    sig_eff = math.sqrt(SIG_F ** 2 + (K * SIG_D) ** 2)
    wtol = 5 * 2 * sig_eff / math.sqrt(d.size * 0.75 / 2) / K + 2 * Q1
    assert abs(w.value - gap) < wtol
    assert abs(w.value - 1.3 * gap) > wtol
    tol = k_tol(d, 0.75)
    assert abs(res["k"].value - K) < tol
    assert res.flags["fraction_used"] < 0.8
    # a naive single-line fit through the gap would be badly off
    naive = np.polyfit(x1 - x2, F, 1)[0]
    assert abs(naive - K) > 3 * tol


def test_no_dead_band_width_is_zero():
    t, x1, x2, F, d = ramp(np.random.default_rng(23))
    res = spring_rate_braced(t, x1, x2, F)
    assert abs(res["dead_band_width"].value) < 3 * res["dead_band_width"].std + 2 * Q1


def test_soft_contact_one_sided():
    t, x1, x2, F, d = ramp(np.random.default_rng(24), bipolar=False, soft=60e-6)
    res = spring_rate_braced(t, x1, x2, F)
    assert res.flags["soft_near_zero"] and not res.flags["bipolar"]
    tol = k_tol(d, 0.75)
    assert abs(res["k"].value - K) < tol
    assert abs(res["k"].value - 1.3 * K) > tol


def test_curvature_flagged():
    rng = np.random.default_rng(25)
    t, x1, x2, F, d = ramp(rng, bipolar=False)
    # hardening spring: 20 % more force at the top of the range
    dd = x1 - x2
    F2 = F + 0.2 * K * dd ** 2 / np.max(dd)
    res = spring_rate_braced(t, x1, x2, F2)
    assert res.flags["nonlinear"]


def test_ci_coverage():
    # T = 8.7 s, not 8 s: at 8 s the ramp moves x1 by exactly one resolver step per sample,
    # and the (undithered) quantisation error then beats slowly against the ramp and biases
    # the slope by 0.05 % (found while testing; a real actuator's vibration dithers it).
    hits = 0
    for seed in range(20):
        t, x1, x2, F, d = ramp(np.random.default_rng(300 + seed), T=8.7)
        hits += spring_rate_braced(t, x1, x2, F)["k"].contains(K)
    assert hits >= 16, hits


@pytest.mark.parametrize("bad", ["length", "nan", "time", "no_load", "no_motion"])
def test_input_errors(bad):
    t, x1, x2, F, d = ramp(np.random.default_rng(26))
    if bad == "length":
        x2 = x2[:-1]
    elif bad == "nan":
        F = F.copy()
        F[3] = np.inf
    elif bad == "time":
        t = t.copy()
        t[100] = t[99] - 1e-3
    elif bad == "no_load":
        F = np.random.default_rng(0).normal(0, SIG_F, t.size)
    elif bad == "no_motion":
        x1 = x2.copy()
    with pytest.raises(ExperimentError) as e:
        spring_rate_braced(t, x1, x2, F)
    assert "\n" not in str(e.value)
