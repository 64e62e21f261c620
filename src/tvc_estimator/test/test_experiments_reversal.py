"""Lost motion at reversals of a slow triangle, on synthetic records.

Model: the nut follows a closed-loop triangle (+/-0.5 mm, 2 mm/s, with a 20 ms velocity
lag); the pendulum follows through a play (backlash) operator of width `gap` and is
overdamped, so it stops when the nut leaves it. While engaged the load cell carries the
pendulum's friction, F = s (F_c2 + b2 |v|) + k2 x2; inside the gap it reads its own zero.
Optional static friction: a break-away spike of 80 N decaying in 15 ms at re-engagement.
Imperfections: load cell 40 N rms (0.2 % of 20 kN) with a 15 N offset, resolver quantised
at 1.24e-6 m.

Tolerance: the re-engagement is located between two samples (travel v dt apart) and the
travel is read through the resolver (step q). A periodic protocol repeats the same sampling
phase and the same quantised turning point at every reversal, so those errors are shared
(systematic, at most q/2 + v dt/2); the change-point scatter from noise is random (well under
a sample here: the step is ~3x the per-sample noise), ~v dt per reversal, averaged over n.
"""

import json
import math

import numpy as np
import pytest
from scipy import signal

from tvc_estimator.experiments.result import ExperimentError, quantise, to_jsonable
from tvc_estimator.experiments.reversal import find_reversals, lost_motion

FS = 1000.0
Q = 5.08e-3 / 4096
V, AMP = 2e-3, 0.5e-3
B2, FC2, K2 = 10507.6, 100.0, 3530.4
SIG_F = 40.0


def triangle(rng, gap, cycles=6, breakaway=0.0, v=V):
    leg = 2 * AMP / v
    T = cycles * 2 * leg + leg / 2
    t = np.arange(0, T, 1 / FS)
    # command starts at the middle, going up
    ph = (t / leg + 0.5) % 2
    xc = AMP * np.where(ph < 1, 2 * ph - 1, 3 - 2 * ph)
    a = math.exp(-1 / FS / 0.02)
    xn = signal.lfilter([1 - a], [1, -a], xc, zi=[a * xc[0]])[0]
    vn = np.gradient(xn, 1 / FS)
    # play operator: pendulum position x2 follows within +/- gap/2
    x2 = np.empty_like(xn)
    p = xn[0]
    engaged = np.zeros(t.size, dtype=int)       # +1 pushing, -1 pulling, 0 in the gap
    for i, xv in enumerate(xn):
        if xv - p > gap / 2:
            p = xv - gap / 2
            engaged[i] = 1
        elif p - xv > gap / 2:
            p = xv + gap / 2
            engaged[i] = -1
        x2[i] = p
    F = engaged * (FC2 + B2 * np.abs(vn)) + (engaged != 0) * K2 * x2
    if breakaway:
        onset = np.flatnonzero((engaged[1:] != 0) & (engaged[:-1] == 0)) + 1
        for o in onset:
            tt = t[o:] - t[o]
            F[o:] += engaged[o] * breakaway * np.exp(-tt / 0.015) * (engaged[o:] == engaged[o])
    Fm = F + 15.0 + rng.normal(0, SIG_F, t.size)
    return t, quantise(xn, Q), Fm


def tol(n, v=V):
    return Q / 2 + v / FS / 2 + 5 * (v / FS) / math.sqrt(n)


@pytest.mark.parametrize("gap", [40e-6, 100e-6, 250e-6],
                         ids=["gap_40um", "gap_100um", "gap_250um"])
def test_lost_motion_recovers_gap(gap):
    t, x1, F = triangle(np.random.default_rng(71), gap)
    res = lost_motion(t, x1, F)
    n = res.flags["n_reversals"]
    assert n >= 10
    e = res["lost_motion"]
    assert abs(e.value - gap) < tol(n)
    assert abs(e.value - 1.3 * gap) > tol(n)                # negative control
    assert res.flags["dead_band_resolved"]
    assert abs(res.flags["load_cell_zero_N"] - 15.0) < 5 * SIG_F / math.sqrt(gap / V * FS) + 5
    assert e.contains(gap)


def test_no_backlash_not_resolved():
    t, x1, F = triangle(np.random.default_rng(72), 0.0)
    res = lost_motion(t, x1, F)
    assert not res.flags["dead_band_resolved"]
    assert "no dead band resolved" in res.message
    json.dumps(to_jsonable(res), allow_nan=False)
    assert res["lost_motion"].value < 3 * Q
    assert res["lost_motion_upper_bound"].value < 10e-6


def test_gap_below_resolution_not_resolved():
    t, x1, F = triangle(np.random.default_rng(73), 0.8 * Q)
    res = lost_motion(t, x1, F)
    assert not res.flags["dead_band_resolved"]


def test_breakaway_force_visible():
    t, x1, F = triangle(np.random.default_rng(74), 100e-6, breakaway=150.0)
    res = lost_motion(t, x1, F)
    assert res.flags["breakaway_visible"]
    # peak force at re-engagement (relative to the in-band zero) ~ F_c2 + b2 v + 150 N,
    # less the smoothing (10 ms box over a 15 ms decay) -> within 30 %
    truth = FC2 + B2 * V + 150.0
    assert abs(res["breakaway_force"].value - truth) < 0.3 * truth
    assert abs(res["lost_motion"].value - 100e-6) < tol(res.flags["n_reversals"])
    plain = lost_motion(*triangle(np.random.default_rng(74), 100e-6)[:3])
    assert not plain.flags["breakaway_visible"]


def test_ci_coverage():
    hits = 0
    for seed in range(20):
        t, x1, F = triangle(np.random.default_rng(700 + seed), 100e-6, cycles=3)
        hits += lost_motion(t, x1, F)["lost_motion"].contains(100e-6)
    assert hits >= 16, hits


def test_reversals_and_errors():
    t, x1, F = triangle(np.random.default_rng(75), 100e-6, cycles=2)
    revs = find_reversals(t, x1)
    assert [r["kind"] for r in revs] == ["top", "bottom", "top", "bottom"]
    with pytest.raises(ExperimentError):
        lost_motion(t, np.zeros_like(x1), F)
    with pytest.raises(ExperimentError):
        lost_motion(t, x1, F[:-2])
    with pytest.raises(ExperimentError):
        lost_motion(t[:100], x1[:100], F[:100])
