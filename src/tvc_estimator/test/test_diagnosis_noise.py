"""The diagnosis on noisy sensors: no effect fitted to noise, and the fit gate.

A string pot with 5 um rms noise (the main job's rig) used to give a false 45 Hz mode and
9 um of mount play on a rig with neither: both were errors-in-variables fits (a nonlinearity
or a filter applied to a noisy measurement removes some of its noise). These tests pin the
fixes: the smoothed pendulum position, the mode on the force side with its noise-energy
correction, and the closed-loop fit gate.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import chirp, lfilter

from tvc_controller.profiles import Profile
from tvc_estimator.diagnosis import generator as G
from tvc_estimator.diagnosis.context import resolver_step
from tvc_estimator.diagnosis.fit_gate import GATE_GAIN, GATE_WORSEN, gate_passes
from tvc_estimator.diagnosis.intervals import width_systematic
from tvc_estimator.diagnosis.prepared import READ_OPTIONS, prepare
from tvc_estimator.diagnosis.relations.pendulum import (
    PENDULUM_BAND,
    mode_force_filter,
    pendulum,
    pendulum_noise_variance,
)
from tvc_estimator.diagnosis.relations.smoother import smoothed_pendulum_position
from tvc_estimator.diagnosis.report import diagnose
from tvc_estimator.diagnosis.signal_tools import frequency_response, lowpass
from tvc_estimator.model.closed_loop import simulate
from tvc_estimator.recording.bag import Recording
from tvc_estimator.recording.reader import trace_from_recording

POT = 5e-6          # m rms, string-pot noise of the main job's rig


def _case(seed, effects=(), magnitudes=(), pot=POT, suite=G.CI_SUITE):
    """A benchmark case with string-pot noise added to the issue's sensor set."""
    plant, ctrl = G.model_parameters()
    traces, labels = G.make_case(seed, list(effects), list(magnitudes), suite=suite)
    if pot:
        # re-record with pot noise (same seeds: everything else identical in distribution)
        rig = plant.with_(**G.SENSORS, current_offset=labels["sensors"]["current_offset"],
                          position_noise=pot, **{k: v for e in labels["effects"]
                                                 for k, v in e["plant"].items()})
        out = []
        for i, exp in enumerate(suite):
            p = rig.with_(seed=seed * 100 + i, **dict(exp.rig))
            tr = simulate(p, ctrl, Profile.from_spec(exp.profile), exp.duration,
                          hammer=exp.hammer)
            tr.description = exp.describe()
            out.append((exp.name, tr))
        traces = out
    return traces, labels, plant, ctrl


def test_smoothed_pendulum_position_beats_the_pot_as_predicted():
    plant, ctrl = G.model_parameters()
    exp = next(e for e in G.SUITE if e.name == "sweep")
    base = plant.with_(**G.SENSORS, seed=3)
    # the first second of the sweep (4000 samples): the pot's noise and the smoother's
    # error are stationary, so a longer record only refines the same figures
    duration = 1.0
    # the same run with a vanishing pot noise draws the same random numbers: the truth
    noisy = simulate(base.with_(position_noise=POT), ctrl, Profile.from_spec(exp.profile),
                     duration)
    clean = simulate(base.with_(position_noise=1e-15), ctrl, Profile.from_spec(exp.profile),
                     duration)
    noisy.description = clean.description = exp.describe()
    pr = prepare(noisy, plant, "sweep")
    x2s, sd = smoothed_pendulum_position(pr, pr.plant, POT, G.SENSORS["load_noise"])
    err_raw = np.std((pr.x2 - clean["pendulum_position"])[200:])
    err_s = np.std((x2s - clean["pendulum_position"])[200:])
    assert err_raw == pytest.approx(POT, rel=0.05)
    assert err_s < err_raw / 5.0
    # the smoother's own covariance predicts its error
    assert err_s == pytest.approx(sd, rel=0.25)


def test_mode_force_filter_is_the_plants_mode():
    """With the plant's own mode, noise-free, the pendulum relation is balanced exactly."""
    plant, ctrl = G.model_parameters()
    mode = dict(mode_frequency=60.0, mode_damping=0.03, mode_mass_ratio=0.2)
    exp = next(e for e in G.SUITE if e.name == "hammer")
    tr = simulate(plant.with_(**mode), ctrl, Profile.from_spec(exp.profile), exp.duration,
                  hammer=exp.hammer)
    tr.description = exp.describe()
    pr = prepare(tr, plant, "hammer")
    without = pendulum(pr, pr.plant)
    with_mode = pendulum(pr, pr.plant.with_(**mode))
    sel = without.valid
    rms = lambda a: float(np.sqrt(np.mean(a[sel] ** 2)))  # noqa: E731
    assert rms(with_mode.r) < 0.03 * rms(without.r), (rms(with_mode.r), rms(without.r))


@pytest.mark.parametrize("ratio", [0.0, 0.3], ids=["no-mode", "mode-0.3"])
def test_pendulum_noise_variance_matches_simulated_white_noise(ratio):
    plant, _ = G.model_parameters()
    p = plant.with_(mode_frequency=60.0, mode_damping=0.03,
                    mode_mass_ratio=ratio) if ratio else plant
    T = 2.5e-4
    rng = np.random.default_rng(0)
    n = 200000
    sF, sx = 40.0, POT
    nF, nx = sF * rng.standard_normal(n), sx * rng.standard_normal(n)
    K = lambda a: (a[:-2] + 10 * a[1:-1] + a[2:]) / 12  # noqa: E731
    a2 = (nx[2:] - 2 * nx[1:-1] + nx[:-2]) / T ** 2
    v2 = (nx[2:] - nx[:-2]) / (2 * T)
    f_net = K(nF) - p.b2 * v2 - p.k2 * K(nx)
    if ratio:
        f_net = mode_force_filter(f_net, T, 60.0, 0.03, ratio)
    r = lowpass(f_net - p.m2 * a2, T, PENDULUM_BAND)
    assert np.var(r[5000:-5000]) == pytest.approx(pendulum_noise_variance(p, T, sF, sx),
                                                  rel=0.03)


@pytest.mark.slow
def test_null_rig_with_a_noisy_pot_is_consistent():
    traces, labels, plant, ctrl = _case(41)
    d = diagnose(traces, plant, ctrl)
    assert d.verdict == "consistent", [(e["name"], e["evidence"]) for e in d.effects]
    assert d.diagnostics["below_fit_gate"] == []


@pytest.mark.slow
def test_mount_backlash_under_pot_noise_is_not_inflated():
    traces, labels, plant, ctrl = _case(42, ["mount_backlash"], [20e-6])
    d = diagnose(traces, plant, ctrl)
    found = {e["name"]: e for e in d.effects + d.diagnostics["below_fit_gate"]}
    assert set(found) == {"mount_backlash"}, [e["name"] for e in d.effects]
    w = found["mount_backlash"]["parameters"]["width_m"]
    assert w["value"] == pytest.approx(20e-6, rel=0.1)


@pytest.mark.slow
def test_fit_gate_reports_a_significant_but_immaterial_effect_apart():
    """3 um of mount play behind a noisy pot: found by the relation, but it hardly changes
    the closed loop's held-out NRMSE."""
    traces, labels, plant, ctrl = _case(43, ["mount_backlash"], [3e-6])
    d = diagnose(traces, plant, ctrl)
    gate = d.diagnostics["fit_gate"]["effects"]
    assert "mount_backlash" in gate
    red = gate["mount_backlash"]["reduction"]
    red_rel = gate["mount_backlash"]["relation_reduction"]
    passes = gate_passes(red, red_rel["transmission"], red_rel)
    # the rule as documented, restated: >= 10 % on a signal or the own relation, none worse
    # than 2 %
    restated = (max(list(red.values()) + [red_rel["transmission"]]) >= GATE_GAIN
                and min(list(red.values()) + list(red_rel.values())) >= -GATE_WORSEN)
    assert passes == restated
    below = [e["name"] for e in d.diagnostics["below_fit_gate"]]
    kept = [e["name"] for e in d.effects]
    # the rule is applied as stated, whichever side of it this case falls
    assert ("mount_backlash" in kept) == passes and ("mount_backlash" in below) != passes
    assert not passes, red          # and at 3 um it falls below
    assert d.verdict == "consistent" and d.plant_after.mount_backlash == 0.0
    w = d.diagnostics["below_fit_gate"][0]["parameters"]["width_m"]["value"]
    assert w == pytest.approx(3e-6, rel=0.2)
    # significant though immaterial: it does explain part of its own relation
    assert red_rel["transmission"] > 0.0, red_rel
    assert "below the fit gate" in d.diagnostics["below_fit_gate"][0]["evidence"]
    assert math.isfinite(sum(red.values()))


def test_resolver_step_is_read_from_the_recording():
    # two of the short suite's recordings (the slow reversal moves a count at a time)
    suite = tuple(e for e in G.CI_SUITE if e.name in ("reversal", "step"))
    traces, labels, plant, ctrl = _case(44, pot=0.0, suite=suite)
    preps = [prepare(tr, plant, name) for name, tr in traces]
    q = G.SENSORS["screw_lead"] / 2 ** G.SENSORS["resolver_bits"]
    assert resolver_step(preps) == pytest.approx(q, rel=1e-9)
    # an unquantised position has no resolution to allow for
    tr = traces[0][1]
    tr.signals["actuator_position"] = tr["actuator_position"] + np.linspace(0, 1e-9,
                                                                            len(tr.t)) ** 2
    assert resolver_step([prepare(tr, plant, "smooth")]) == 0.0
    # the allowance: a quarter count for any play, plus the mesh compliance for the gear's
    assert width_systematic("mount_backlash", 5e-6, q) == pytest.approx(0.25 * q)
    assert width_systematic("gear_backlash", 5e-6, q) == pytest.approx(
        math.hypot(0.25 * q, 0.03 * 5e-6))
    assert width_systematic("coulomb_friction", 100.0, q) == 0.0


def test_frequency_response_of_a_known_filter():
    """A chirp through a first-order low-pass (pole 20 Hz): the estimate is the filter's."""
    T = 2.5e-4
    t = np.arange(0.0, 6.0, T)
    u = chirp(t, 1.0, t[-1], 120.0, method="logarithmic")
    a = math.exp(-2 * math.pi * 20.0 * T)
    y = lfilter([1 - a], [1, -a], u)
    fr = frequency_response(t, u, y, 2.0, 100.0, points=8)
    z = np.exp(1j * 2 * np.pi * np.asarray(fr["frequency_hz"]) * T)
    truth = 20 * np.log10(np.abs((1 - a) / (1 - a / z)))
    assert np.max(np.abs(np.asarray(fr["magnitude_db"]) - truth)) < 0.3
    assert min(fr["coherence"]) > 0.95


def test_bag_time_grid_is_whole_nanoseconds():
    """A bag's grid must put each sample exactly where the nodes' ns stamps did: a period
    from float stamps drifted 1.1e-14 s by t = 0.1 s and moved a step of the profile onto
    the wrong sample when the controller was re-run (a false 'unexplained' at controller)."""
    n = 4001
    stamps = np.arange(n, dtype=np.int64) * 250_000
    t = stamps * 1e-9
    rec = Recording(path="fake", signals={"actuator_position": (t, np.zeros(n))},
                    stamps_ns={"actuator_position": stamps})
    tr = trace_from_recording(rec, **READ_OPTIONS)
    assert np.array_equal(tr.t, t)
    assert tr.t[400] == 0.1


@pytest.mark.slow
def test_static_friction_interval_contains_the_sliding_one_when_no_breakaway_is_seen():
    """No break-away above the sliding friction (static = Coulomb): the static interval
    spans the Coulomb interval, so it covers the truth whenever that one does."""
    plant, ctrl = G.model_parameters()
    rig = plant.with_(**G.SENSORS, coulomb_friction=150.0, static_friction=0.0)
    traces = []
    for i, exp in enumerate(G.CI_SUITE):
        tr = simulate(rig.with_(seed=4500 + i, **dict(exp.rig)), ctrl,
                      Profile.from_spec(exp.profile), exp.duration, hammer=exp.hammer)
        tr.description = exp.describe()
        traces.append((exp.name, tr))
    d = diagnose(traces, plant, ctrl)
    eff = {e["name"]: e for e in d.effects}
    p = eff["coulomb_friction"]["parameters"]
    c, st = p["coulomb_N"], p["static_N"]
    assert c["value"] == pytest.approx(150.0, rel=0.05)
    if st["value"] == c["value"]:
        assert st["ci95"][0] <= c["ci95"][0] and st["ci95"][1] >= c["ci95"][1]
    assert st["ci95"][0] <= 150.0 <= st["ci95"][1]
