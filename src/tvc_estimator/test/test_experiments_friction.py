"""Friction from constant-velocity triangle runs (paper Figs. 6-7), on synthetic records.

Imperfections in every record: motor-current noise 0.5 % of 30 A rms (0.15 A) plus a 0.3 A
dc offset, load-cell noise 0.2 % of 20 kN rms (40 N), resolver quantised at 12 bits per
screw revolution (5.08e-3 m / 4096 = 1.24e-6 m), a first-order velocity lag after each
reversal, a decaying current transient after each reversal (Fig. 6) and the pendulum's
gravity spring k2 x2 (eq. 12) in the force balance.
"""

import json

import numpy as np
import pytest
from scipy import signal

from tvc_estimator.experiments.friction import (
    actuator_only_friction,
    fit_friction,
    friction_from_triangles,
    pendulum_damping_from_load_cell,
    steady_segments,
    velocity_from_position,
)
from tvc_estimator.experiments.result import ExperimentError, quantise, to_jsonable

KT_N = 0.080504 / 1.57480e-4          # k_t / N = 511.2 N/A (eq. 9)
M1, M2 = 2416.75, 315.228
B1, B2 = 25218.3, 10507.6
K2 = 9.80665 * 150.0 * 0.6 / 0.5 ** 2  # eq. 12: 3530.4 N/m
SIG_I, OFF_I = 0.005 * 30.0, 0.3      # current noise rms, dc offset [A]
SIG_F = 0.002 * 20e3                  # load-cell noise rms [N]
Q = 5.08e-3 / 4096                    # resolver step [m]
SPEEDS = [0.01, 0.025, 0.04, 0.06, 0.08]
FS = 1000.0
LEG = 1.0                             # s per leg; 4 legs (2 pairs) per speed


def triangle_record(rng, b, fc, speeds=SPEEDS, k2=K2, mass=M1 + M2, fs=FS, legs=4):
    """x1, current and load force of a closed-loop triangle profile, one block per speed."""
    dt = 1.0 / fs
    n_leg = int(LEG * fs)
    vcmd = np.concatenate([np.full(n_leg, s * (1 if j % 2 == 0 else -1))
                           for s in speeds for j in range(legs)])
    t = np.arange(vcmd.size) * dt
    tau = 0.03                                    # velocity-loop lag
    a_f = np.exp(-dt / tau)
    v = signal.lfilter([1 - a_f], [1, -a_f], vcmd)
    x = np.cumsum(v) * dt
    acc = np.gradient(v, dt)
    # current transient after each reversal: 0.5 A decaying with 50 ms (Fig. 6)
    rev = np.flatnonzero(np.diff(np.sign(vcmd)) != 0) + 1
    trans = np.zeros_like(t)
    for r in rev:
        trans[r:] += 0.5 * np.sign(vcmd[r]) * np.exp(-(t[r:] - t[r]) / 0.05)
    force = mass * acc + b * v + fc * np.tanh(v / 1e-3) + k2 * x
    current = force / KT_N + trans + OFF_I + rng.normal(0, SIG_I, t.size)
    x1 = quantise(x, Q)
    return t, x1, current


def per_pair_samples():
    # steady part of a 1 s leg after the 30 ms lag (~0.85 s), minus the 25 %/5 % trims
    return 2 * 0.85 * 0.70 * FS


def origin_tol(speeds, sigma_level, scale):
    """5 sigma of the through-origin slope from white noise on each pair's level."""
    s = np.repeat(speeds, 2)
    return 5.0 * scale * sigma_level / np.sqrt(np.sum(s ** 2))


def offset_tols(speeds, sigma_level, scale):
    s = np.repeat(speeds, 2)
    sxx = np.sum((s - s.mean()) ** 2)
    tol_b = 5.0 * scale * sigma_level / np.sqrt(sxx)
    tol_c = 5.0 * scale * sigma_level * np.sqrt(1 / s.size + s.mean() ** 2 / sxx)
    return tol_b, tol_c


SIGMA_PAIR_I = SIG_I / np.sqrt(per_pair_samples())


@pytest.mark.parametrize("fc", [0.0, 400.0], ids=["viscous_only", "viscous_plus_coulomb"])
def test_rigid_body_friction(fc):
    rng = np.random.default_rng(1)
    t, x1, i = triangle_record(rng, B1 + B2, fc)
    res = friction_from_triangles(t, x1, i, KT_N)
    assert res.ok and res.flags["n_points"] == 2 * len(SPEEDS)
    json.dumps(to_jsonable(res), allow_nan=False)
    # dc offset cancelled: the fitted offset is the sensor's 0.3 A
    assert abs(res.flags["current_offset_A"] - OFF_I) < 0.02
    tb, tc = offset_tols(SPEEDS, SIGMA_PAIR_I, KT_N)
    # tolerance is noise-derived, plus 0.2 % for the decayed transient and lag residue
    tb += 0.002 * (B1 + B2)
    tc += 0.002 * (B1 + B2) * np.mean(SPEEDS)
    b = res["b1_plus_b2_offset_fit"].value
    c = res["F_coulomb"].value
    assert abs(b - (B1 + B2)) < tb
    assert abs(c - fc) < tc
    assert abs(b - 1.3 * (B1 + B2)) > tb          # negative control
    assert abs(c - (fc + 300.0)) > tc             # negative control on Coulomb (300 N off)
    if fc == 0.0:
        to = origin_tol(SPEEDS, SIGMA_PAIR_I, KT_N) + 0.002 * (B1 + B2)
        assert abs(res["b1_plus_b2"].value - (B1 + B2)) < to
        assert abs(res["b1_plus_b2"].value - 1.3 * (B1 + B2)) > to
    else:
        assert res.flags["offset_significant"]
        assert res.flags["preferred_fit"] == "offset"
        # the origin fit absorbs Coulomb friction into b: it must be biased high
        assert res["b1_plus_b2"].value > (B1 + B2) * 1.05


def test_position_correction_removes_gravity_spring():
    rng = np.random.default_rng(2)
    t, x1, i = triangle_record(rng, B1 + B2, 0.0, k2=20 * K2)   # exaggerated gravity load
    good = friction_from_triangles(t, x1, i, KT_N)
    bad = friction_from_triangles(t, x1, i, KT_N, position_correction=False)
    err_good = abs(good["b1_plus_b2"].value - (B1 + B2))
    err_bad = abs(bad["b1_plus_b2"].value - (B1 + B2))
    assert err_good < 0.003 * (B1 + B2) < err_bad


def test_actuator_only_gives_b1():
    rng = np.random.default_rng(3)
    t, x1, i = triangle_record(rng, B1, 150.0, k2=0.0, mass=M1)
    res = actuator_only_friction(t, x1, i, KT_N)
    tb, _ = offset_tols(SPEEDS, SIGMA_PAIR_I, KT_N)
    tb += 0.002 * B1
    assert abs(res["b1_offset_fit"].value - B1) < tb
    assert abs(res["b1_offset_fit"].value - 1.3 * B1) > tb
    assert "F_coulomb_1" in res.estimates


def test_pendulum_damping_from_load_cell():
    rng = np.random.default_rng(4)
    t, x1, _ = triangle_record(rng, B1 + B2, 0.0)
    x = x1  # quantised; the true motion differs by < 1 resolver step
    v = velocity_from_position(t, x1)
    ft = B2 * v + K2 * x + 25.0 + rng.normal(0, SIG_F, t.size)   # 25 N offset
    res = pendulum_damping_from_load_cell(t, None, ft, x1=x1)
    sigma_pair = SIG_F / np.sqrt(per_pair_samples())
    tol = origin_tol(SPEEDS, sigma_pair, 1.0) + 0.003 * B2
    assert abs(res["b2"].value - B2) < tol
    assert abs(res["b2"].value - 1.3 * B2) > tol
    assert abs(res.flags["load_cell_offset_N"] - 25.0) < 5.0


def test_steady_segments_found():
    rng = np.random.default_rng(5)
    t, x1, _ = triangle_record(rng, B1 + B2, 0.0)
    v = velocity_from_position(t, x1)
    segs = steady_segments(t, v, min_duration=0.3)
    assert len(segs) == 4 * len(SPEEDS)
    speeds = np.repeat(SPEEDS, 4)
    for s, truth in zip(segs, speeds):
        assert abs(abs(s.velocity) - truth) < 0.01 * truth


def test_confidence_intervals_cover_truth():
    hits_b = hits_c = 0
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        t, x1, i = triangle_record(rng, B1 + B2, 400.0, fs=500.0)
        res = friction_from_triangles(t, x1, i, KT_N)
        hits_b += res["b1_plus_b2_offset_fit"].contains(B1 + B2)
        hits_c += res["F_coulomb"].contains(400.0)
    assert hits_b >= 16 and hits_c >= 16, (hits_b, hits_c)


def test_multiple_records_as_lists():
    rng = np.random.default_rng(6)
    recs = [triangle_record(rng, B1 + B2, 0.0, speeds=[s]) for s in SPEEDS]
    res = friction_from_triangles([r[0] for r in recs], [r[1] for r in recs],
                                  [r[2] for r in recs], KT_N)
    assert res.flags["n_points"] == 10
    tol = origin_tol(SPEEDS, SIGMA_PAIR_I, KT_N) + 0.002 * (B1 + B2)
    assert abs(res["b1_plus_b2"].value - (B1 + B2)) < tol


@pytest.mark.parametrize("bad", ["length", "nan", "time", "short", "no_pairs"])
def test_input_errors(bad):
    rng = np.random.default_rng(7)
    t, x1, i = triangle_record(rng, B1 + B2, 0.0, speeds=[0.04])
    if bad == "length":
        i = i[:-1]
    elif bad == "nan":
        i = i.copy()
        i[10] = np.nan
    elif bad == "time":
        t = t.copy()
        t[5] = t[4]
    elif bad == "short":
        t, x1, i = t[:5], x1[:5], i[:5]
    elif bad == "no_pairs":
        x1 = np.zeros_like(x1)
    with pytest.raises(ExperimentError) as e:
        friction_from_triangles(t, x1, i, KT_N)
    assert "\n" not in str(e.value)


def test_fit_friction_rejects_single_point():
    with pytest.raises(ExperimentError):
        fit_friction([0.05], [3.0], KT_N)
