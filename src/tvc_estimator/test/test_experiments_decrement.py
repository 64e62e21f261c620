"""Free-swing logarithmic decrement, eqs. (11)-(14), on synthetic string-pot records.

String pot: 12-bit over a 0.1 m span (24.4e-6 m steps) plus 10e-6 m rms noise and a 3 mm
zero offset; 200 Hz; released at rest from 20 mm. Tolerances are derived from the peak-value
noise: a parabola through n = 2 half_w + 1 samples estimates a peak with std
~ 1.5 sigma_eff / sqrt(n), sigma_eff^2 = noise^2 + step^2 / 12; that std is propagated into
the decrement (two-peak: sqrt(1/p1^2 + 1/p3^2); all peaks: weighted slope, inflated for the
neighbour correlation) and each estimate must land within 5 such sigmas.
"""

import json
import math

import numpy as np
import pytest

from tvc_estimator.experiments.decrement import b2_from_delta, log_decrement, zeta_from_delta
from tvc_estimator.experiments.result import ExperimentError, quantise, to_jsonable

M2 = 315.228
K2 = 9.80665 * 150.0 * 0.6 / 0.5 ** 2     # eq. 12, 3530.4 N/m
B2_PAPER = 10507.6
WN = math.sqrt(K2 / M2)
FS = 200.0
NOISE = 10e-6
STEP = 0.1 / 4096
X0 = 0.02
SIG_EFF = math.sqrt(NOISE ** 2 + STEP ** 2 / 12)
HALF_W = int(2 * math.pi / WN * FS / 16)
SIG_PEAK = 1.5 * SIG_EFF / math.sqrt(2 * HALF_W + 1)


def swing(zeta, rng, x0=X0, T=30.0, fs=FS, noise=NOISE, off=3e-3, t_hold=0.0):
    """Exact free response of eq. 11 released at rest from x0 (after an optional hold)."""
    t = np.arange(0.0, T, 1.0 / fs)
    tau = np.clip(t - t_hold, 0.0, None)
    if zeta < 1:
        wd = WN * math.sqrt(1 - zeta ** 2)
        s = zeta * WN
        x = x0 * np.exp(-s * tau) * (np.cos(wd * tau) + s / wd * np.sin(wd * tau))
    else:
        r = math.sqrt(zeta ** 2 - 1)
        s1, s2 = -WN * (zeta - r), -WN * (zeta + r)
        x = x0 * (s2 * np.exp(s1 * tau) - s1 * np.exp(s2 * tau)) / (s2 - s1)
    return t, quantise(x + off + rng.normal(0, noise, t.size), STEP)


def delta_of(zeta):
    return 2 * math.pi * zeta / math.sqrt(1 - zeta ** 2)


def tol_two_peak(zeta):
    d = delta_of(zeta)
    p1, p3 = X0, X0 * math.exp(-d)
    return 5 * SIG_PEAK * math.sqrt(1 / p1 ** 2 + 1 / p3 ** 2)


def tol_all_peaks(zeta, n_max=40):
    """5 sigma of the weighted regression slope of ln|peak-to-peak| (slope = -delta/2).

    Neighbouring peak-to-peak values share a peak (error correlation +0.5), which inflates
    the slope variance of a smooth trend by ~(1 + 2 * 0.5) = 2: hence the sqrt(2).
    """
    r = math.exp(-delta_of(zeta) / 2)
    i = np.arange(n_max)
    pp = X0 * (1 + r) * r ** i
    w = pp ** 2 / (2 * SIG_PEAK ** 2)
    keep = pp > 10 * SIG_PEAK
    i, w = i[keep], w[keep]
    ib = np.sum(w * i) / np.sum(w)
    return 5 * 2 * math.sqrt(2) / math.sqrt(np.sum(w * (i - ib) ** 2))


def test_eq14_helpers():
    # zeta = delta / sqrt(4 pi^2 + delta^2) inverts delta = 2 pi zeta / sqrt(1 - zeta^2)
    for z in (0.01, 0.1, 0.5):
        assert zeta_from_delta(delta_of(z)) == pytest.approx(z, rel=1e-12)
    assert b2_from_delta(delta_of(0.1), M2, K2) == pytest.approx(0.1 * 2 * math.sqrt(K2 * M2))


@pytest.mark.parametrize("zeta", [0.01, 0.05, 0.2], ids=["zeta_0.01", "zeta_0.05", "zeta_0.2"])
def test_decrement_accuracy(zeta):
    rng = np.random.default_rng(11)
    t, x = swing(zeta, rng)
    res = log_decrement(t, x, M2, K2)
    assert res.ok, res.message
    d = delta_of(zeta)
    b2 = b2_from_delta(d, M2, K2)
    t2 = tol_two_peak(zeta)
    ta = tol_all_peaks(zeta)
    assert abs(res["delta_two_peak"].value - d) < t2
    assert abs(res["delta_all_peaks"].value - d) < ta
    assert abs(res["delta_fit"].value - d) < ta
    # b2 tolerance follows from delta's (db2/b2 ~ d delta / delta for light damping)
    assert abs(res["b2"].value - b2) < b2 * ta / d * 1.01
    # negative controls: 30 % more damping is outside every tolerance
    assert abs(res["delta_two_peak"].value - 1.3 * d) > t2
    assert abs(res["delta_fit"].value - 1.3 * d) > ta
    assert abs(res["b2"].value - 1.3 * b2) > b2 * ta / d
    assert res.flags["preferred"] == "fit"
    assert abs(res.flags["k2_over_m2_ratio"] - 1) < 1e-3
    assert not res.flags["design_mismatch"]


def test_paper_values_are_overdamped():
    """b2 = 10507.6, m2 = 315.2, k2 = 3530: zeta = 4.98, no decrement exists."""
    zeta = B2_PAPER / (2 * math.sqrt(K2 * M2))
    assert zeta == pytest.approx(4.98, abs=0.01)
    t, x = swing(zeta, np.random.default_rng(12), T=60.0)
    res = log_decrement(t, x, M2, K2)
    assert not res.ok
    assert res.flags["overdamped"] is True
    assert res.estimates == {}
    assert "overdamped" in res.message
    json.dumps(to_jsonable(res), allow_nan=False)


def test_noise_dominated_swing():
    rng = np.random.default_rng(13)
    t, x = swing(0.02, rng, x0=3 * SIG_EFF)
    res = log_decrement(t, x, M2, K2)
    assert not res.ok and res.flags["noise_dominated"] and res.estimates == {}
    assert "noise" in res.message


def test_heavily_damped_but_underdamped_uses_release_peak():
    zeta = 0.7     # overshoot 4.6 %: one clear interior peak, the release is the other
    t, x = swing(zeta, np.random.default_rng(14))
    res = log_decrement(t, x, M2, K2)
    assert res.ok and res.flags["n_peaks"] >= 2
    assert abs(res["zeta"].value - zeta) < 0.01 * zeta


def test_hold_then_release_and_offset_free():
    rng = np.random.default_rng(15)
    t, x = swing(0.03, rng, t_hold=3.0, off=-0.02)
    res = log_decrement(t, x, M2, K2, t_start=2.0)
    d = delta_of(0.03)
    assert res.ok and abs(res["delta_all_peaks"].value - d) < tol_all_peaks(0.03)


def test_design_mismatch_flagged():
    # the swing is at sqrt(K2/M2) but we claim m2 is 20 % larger
    t, x = swing(0.03, np.random.default_rng(16))
    res = log_decrement(t, x, 1.2 * M2, K2)
    assert res.ok and res.flags["design_mismatch"]


def test_all_peak_estimate_beats_two_peak_and_cis_cover():
    zeta = 0.02
    d = delta_of(zeta)
    err2, erra, errf = [], [], []
    cover = {"two_peak": 0, "all_peaks": 0, "fit": 0}
    for seed in range(20):
        t, x = swing(zeta, np.random.default_rng(200 + seed), T=20.0)
        res = log_decrement(t, x, M2, K2)
        err2.append(res["delta_two_peak"].value - d)
        erra.append(res["delta_all_peaks"].value - d)
        errf.append(res["delta_fit"].value - d)
        for k in cover:
            cover[k] += res["delta_" + k].contains(d)
    def rms(e):
        return float(np.sqrt(np.mean(np.square(e))))
    assert rms(erra) < rms(err2) / 5 and rms(errf) < rms(err2) / 5
    assert all(v >= 16 for v in cover.values()), cover


@pytest.mark.parametrize("bad", ["length", "nan", "time", "short", "slow_sampling"])
def test_input_errors(bad):
    t, x = swing(0.02, np.random.default_rng(17))
    if bad == "length":
        x = x[:-3]
    elif bad == "nan":
        x = x.copy()
        x[100] = np.nan
    elif bad == "time":
        t = t[::-1].copy()
    elif bad == "short":
        t, x = t[:100], x[:100]        # 0.5 s of a 1.9 s period
    elif bad == "slow_sampling":
        t, x = t[::20], x[::20]        # 10 Hz
    with pytest.raises(ExperimentError) as e:
        log_decrement(t, x, M2, K2)
    assert "\n" not in str(e.value)
    with pytest.raises(ExperimentError):
        log_decrement(t, x, -1.0, K2)
