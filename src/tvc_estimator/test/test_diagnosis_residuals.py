"""Diagnosis building blocks: recordings I/O, re-simulation from recorded inputs, the
subsystem relations at the noise level on a correct model, NRMSE, blocks, regimes."""

import numpy as np
import pytest

from tvc_common.errors import UnusableInput
from tvc_common.trace import HammerBlow, Trace, save_trace
from tvc_controller.profiles import Profile
from tvc_estimator.diagnosis import generator as G
from tvc_estimator.diagnosis.context import Context
from tvc_estimator.diagnosis.localise import REGIMES, classify_regime
from tvc_estimator.diagnosis.prepared import READ_OPTIONS, prepare
from tvc_estimator.diagnosis.resimulate import (
    block_masks,
    hammer_from_signal,
    nrmse,
    recorded_inputs,
    resimulate,
)
from tvc_estimator.diagnosis.signal_tools import cross_correlation, whiteness
from tvc_estimator.model.closed_loop import simulate
from tvc_estimator.recording.reader import load_recording

PLANT, CTRL = G.model_parameters()


@pytest.fixture(scope="module")
def null_case():
    traces, labels = G.make_case(11, [], [], suite=G.CI_SUITE)
    assert labels["effects"] == []
    return traces


def test_save_and_load_trace_round_trip(tmp_path, null_case):
    name, tr = null_case[0]
    path = str(tmp_path / "rec.npz")
    save_trace(path, tr)
    back = load_recording(path, **READ_OPTIONS)
    assert np.array_equal(back.t, tr.t)
    for k, v in tr.signals.items():
        assert np.array_equal(back.signals[k], v), k
    assert back.description["profile"] == tr.description["profile"]


def test_recording_description_carries_no_hidden_parameters(null_case):
    _, tr = null_case[0]
    assert set(tr.description) >= {"experiment", "rig", "profile", "hammer", "duration"}
    assert "plant" not in tr.description and "controller" not in tr.description


@pytest.mark.parametrize("path,msg", [("/nonexistent/rec.npz", "no such recording"),
                                      (__file__, "unknown recording format")])
def test_unusable_recordings_give_one_line(path, msg):
    with pytest.raises(UnusableInput) as exc:
        load_recording(path, **READ_OPTIONS)
    assert msg in str(exc.value) and "\n" not in str(exc.value)


def test_a_bag_path_goes_through_bag_io(tmp_path):
    bag = tmp_path / "not_a_bag"
    bag.mkdir()
    with pytest.raises(UnusableInput) as exc:
        load_recording(str(bag), **READ_OPTIONS)
    assert "\n" not in str(exc.value)


def test_resimulation_from_recorded_setpoints_matches_the_profile():
    spec = {"kind": "sine", "mode": "position", "amplitude": 1e-3, "frequency": 3.0}
    tr = simulate(PLANT, CTRL, Profile.from_spec(spec), 0.5)
    tr.description = {"profile": None, "hammer": [], "rig": {}}
    inputs = recorded_inputs(tr)
    assert inputs.source == "sampled"
    again = resimulate(PLANT, CTRL, tr, 0.0, inputs)
    err = np.max(np.abs(again["actuator_position"] - tr["actuator_position"]))
    assert err < 1e-3 * np.max(np.abs(tr["actuator_position"]))


def test_hammer_blows_are_rebuilt_from_the_recorded_force():
    tr = simulate(PLANT, CTRL, None, 0.3, hammer=[HammerBlow(0.1, 1000.0, 2e-3)])
    blows = hammer_from_signal(tr.t, tr["hammer_force"])
    assert len(blows) == 1
    assert blows[0].t == pytest.approx(0.1, abs=5e-4)
    assert blows[0].peak == pytest.approx(1000.0, rel=0.02)
    assert blows[0].duration == pytest.approx(2e-3, rel=0.1)


def test_relations_are_at_the_noise_level_on_the_right_model(null_case):
    preps = [prepare(tr, PLANT, n) for n, tr in null_case]
    ctx = Context(preps, PLANT, CTRL)
    # the estimated sensor noise is the generator's
    assert ctx.noise.current == pytest.approx(G.SENSORS["current_noise"], rel=0.1)
    assert ctx.noise.load == pytest.approx(G.SENSORS["load_noise"], rel=0.1)
    for s in ("motor_electrics", "actuator_mechanics", "transmission", "pendulum"):
        v = ctx.vector(PLANT, CTRL, [s], "all")
        assert 0.8 < float(np.mean(v * v)) < 1.25, s
    # the controller relation is exact: the same controller on the same inputs
    for i, pr in enumerate(preps):
        rel = ctx.relation(i, "controller", PLANT, CTRL, 0.0)
        assert np.max(np.abs(rel.r)) < 1e-9


def test_a_wrong_model_shows_in_its_own_subsystem(null_case):
    preps = [prepare(tr, PLANT, n) for n, tr in null_case]
    ctx = Context(preps, PLANT, CTRL)
    wrong = PLANT.with_(spring_rate=0.9 * PLANT.spring_rate)
    excess = {s: float(np.mean(ctx.vector(wrong, CTRL, [s], "all") ** 2)) - 1.0
              for s in ("motor_electrics", "actuator_mechanics", "transmission")}
    assert excess["transmission"] > 1.0
    assert abs(excess["motor_electrics"]) < 0.2 and abs(excess["actuator_mechanics"]) < 0.2


def test_nrmse_definition():
    m = np.array([1.0, 2.0, 3.0, 4.0])
    assert nrmse(m, m) == 0.0
    s = m + 0.5
    assert nrmse(m, s) == pytest.approx(0.5 / np.std(m))
    mask = np.array([True, True, False, False])
    assert nrmse(m, s, mask) == pytest.approx(0.5 / 0.5)


def test_held_out_blocks_are_contiguous_and_alternate():
    t = np.arange(0, 2.0, 2.5e-4)
    held_in, held_out = block_masks(t, 0.0, 0.3)
    assert not np.any(held_in & held_out) and np.all(held_in | held_out)
    edges = np.flatnonzero(np.diff(held_out.astype(int)))
    runs = np.diff(np.r_[0, edges + 1, len(t)])
    assert np.all(runs[:-1] == int(round(0.3 / 2.5e-4)))


def test_regimes(null_case):
    preps = {n: prepare(tr, PLANT, n) for n, tr in null_case}
    rev = preps["reversal"]
    i = int(round(0.6 / rev.T))            # the top of the slow triangle
    assert classify_regime(rev, CTRL, i - 200, i + 200) == "velocity_reversal"
    ham = preps["hammer"]
    i = int(round(0.51 / ham.T))            # between the first blow's ring-down and the next
    assert classify_regime(ham, CTRL, i, i + 320) == "rest"
    i = int(round(0.62 / ham.T))
    assert classify_regime(ham, CTRL, i, i + 400) == "free_ring_down"
    step = preps["step"]
    i = int(round(0.1 / step.T))
    assert classify_regime(step, CTRL, i, i + 200) == "near_limits"
    assert set(REGIMES) >= {"velocity_reversal", "small_amplitude", "large_amplitude",
                              "near_limits", "steady_velocity", "free_ring_down"}


def test_whiteness_and_cross_correlation():
    rng = np.random.default_rng(0)
    w = rng.standard_normal(20000)
    assert whiteness(w)["white"]
    coloured = np.convolve(w, np.ones(20) / 20, mode="same")
    assert not whiteness(coloured)["white"]
    u = rng.standard_normal(20000)
    r = np.r_[np.zeros(8), u[:-8]] + 0.1 * w
    xc = cross_correlation(r, u, 2.5e-4)
    assert xc["lag_s"] == pytest.approx(8 * 2.5e-4) and xc["max_abs"] > 0.9
    # negative control: a residual that does not contain the input does not correlate
    xc0 = cross_correlation(w, u, 2.5e-4)
    assert xc0["max_abs"] < 3.0 * xc0["bound_95"], xc0


def test_the_hammer_channels_noise_is_not_a_blow():
    rng = np.random.default_rng(4)
    t = np.arange(3000) * 1e-3
    fh = 3.0 * rng.standard_normal(t.size)                 # the channel's own noise, N
    assert hammer_from_signal(t, fh) == []
    for t0, peak in ((0.5, 300.0), (1.7, 2000.0)):          # two 5 ms half sines
        on = (t >= t0) & (t < t0 + 5e-3)
        fh[on] += peak * np.sin(np.pi * (t[on] - t0) / 5e-3)
    blows = hammer_from_signal(t, fh)
    assert len(blows) == 2
    assert [round(b.t, 2) for b in blows] == [0.5, 1.7]
    assert blows[1].peak == pytest.approx(2000.0, rel=0.05)


def test_a_description_that_lists_no_blows_is_believed():
    t = np.arange(1000) * 1e-3
    sig = {"actuator_position": np.zeros(1000), "position_command": np.zeros(1000),
           "hammer_force": np.r_[np.zeros(500), 500.0 * np.ones(3), np.zeros(497)]}
    listed = recorded_inputs(Trace(t=t, signals=sig, description={"hammer": []}))
    assert listed.hammer == []
    unlisted = recorded_inputs(Trace(t=t, signals=sig, description={}))
    assert len(unlisted.hammer) == 1
