"""Shared result types and helpers of tvc_estimator.experiments."""

import json
import math

import numpy as np
import pytest
from scipy import stats

from tvc_estimator.experiments import ExperimentError, ExperimentResult, to_jsonable
from tvc_estimator.experiments.result import (
    check_signals,
    linear_fit,
    make_estimate,
    noise_std,
    quantise,
    schmitt_lobes,
)


def test_estimate_ci_student_t_and_normal():
    e = make_estimate("k", 10.0, "N/m", 1.0, "regression", dof=3)
    q = stats.t.ppf(0.975, 3)
    assert e.ci95 == pytest.approx((10 - q, 10 + q))
    n = make_estimate("k", 10.0, "N/m", 1.0, "propagated")
    assert n.ci95 == pytest.approx((10 - 1.959964, 10 + 1.959964), rel=1e-6)
    assert e.contains(12.0) and not n.contains(12.0)
    with pytest.raises(Exception):
        e.value = 3.0                         # frozen


def test_to_jsonable_roundtrip():
    r = ExperimentResult(
        "x", {"a": make_estimate("a", 1.0, "m", float("nan"), "fit")},
        {"flag": np.bool_(True), "n": np.int64(3), "v": np.float64(2.5)}, True, "msg",
        {"arr": np.arange(3.0), "c": 1 + 2j, "nested": [{"inf": float("inf")}], "tup": (1, 2)})
    d = to_jsonable(r)
    s = json.dumps(d, allow_nan=False)
    back = json.loads(s)
    assert back["estimates"]["a"]["std"] is None
    assert back["flags"] == {"flag": True, "n": 3, "v": 2.5}
    assert back["details"]["arr"] == [0.0, 1.0, 2.0]
    assert back["details"]["c"] == {"re": 1.0, "im": 2.0}
    assert back["details"]["nested"][0]["inf"] is None
    assert r["a"].unit == "m" and r.value("a") == 1.0


@pytest.mark.parametrize("case", ["length", "nan", "dup_time", "short", "2d", "text"])
def test_check_signals_errors(case):
    t = np.arange(100) * 0.01
    x = np.sin(t)
    kw = {"x": x}
    if case == "length":
        kw = {"x": x[:-1]}
    elif case == "nan":
        x = x.copy()
        x[3] = np.nan
        kw = {"x": x}
    elif case == "dup_time":
        t = t.copy()
        t[50] = t[49]
    elif case == "short":
        t, kw = t[:5], {"x": x[:5]}
    elif case == "2d":
        kw = {"x": np.c_[x, x]}
    elif case == "text":
        kw = {"x": ["a"] * 100}
    with pytest.raises(ExperimentError) as e:
        check_signals(t, min_samples=10, **kw)
    msg = str(e.value)
    assert "\n" not in msg and len(msg) < 200
    assert isinstance(e.value, ValueError)


def test_linear_fit_covariance_matches_textbook():
    rng = np.random.default_rng(1)
    x = np.linspace(0, 1, 50)
    y = 2 + 3 * x + rng.normal(0, 0.1, x.size)
    f = linear_fit(np.column_stack([np.ones_like(x), x]), y)
    res = stats.linregress(x, y)
    assert f.coef[1] == pytest.approx(res.slope)
    assert f.std[1] == pytest.approx(res.stderr)
    assert f.dof == 48
    with pytest.raises(ExperimentError):
        linear_fit(np.ones((2, 2)), np.ones(2))


def test_noise_std_and_lobes():
    rng = np.random.default_rng(2)
    t = np.arange(20000) * 1e-3
    x = np.sin(2 * np.pi * 0.5 * t) + rng.normal(0, 0.01, t.size)
    assert noise_std(x) == pytest.approx(0.01, rel=0.05)
    assert noise_std(x, robust=False) == pytest.approx(0.01, rel=0.05)
    # dithered quantisation (noise ~ half a step): sqrt(noise^2 + q^2/12) for the
    # non-robust estimate
    q = 0.02
    xq = quantise(np.sin(2 * np.pi * 0.5 * t) + rng.normal(0, q / 2, t.size), q)
    truth = math.sqrt((q / 2) ** 2 + q ** 2 / 12)
    assert noise_std(xq, robust=False) == pytest.approx(truth, rel=0.05)
    lobes = schmitt_lobes(x, 0.1)
    assert len(lobes) == 20 and [sg for *_, sg in lobes[:2]] == [1, -1]
