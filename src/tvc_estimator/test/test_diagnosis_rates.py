"""The diagnosis on recordings logged at another rate than the model's control period
(issue 11, item 1): the model is simulated at its own period and compared where the samples
are; relations whose inputs change between samples reconstruct them; what cannot be
observed is refused in one line.

These recordings come from the suite's own plant (decimated), so they are a regression
check of the mechanics, not a proof: the proof runs on the independent reference rig.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from tvc_common.errors import UnusableInput
from tvc_common.trace import Trace
from tvc_estimator.diagnosis import generator as G
from tvc_estimator.diagnosis import model_floor
from tvc_estimator.diagnosis.library import CANDIDATES, observable
from tvc_estimator.diagnosis.relations.controller import controller_prediction, how_it_differs
from tvc_estimator.diagnosis.report import _context, diagnose
from tvc_estimator.diagnosis.resimulate import resimulate

LOG_EVERY = 4        # 1 kHz logging of the 4 kHz loop


def _decimate(tr: Trace, m: int) -> Trace:
    return Trace(t=tr.t[::m].copy(), signals={k: np.asarray(v)[::m].copy()
                                              for k, v in tr.signals.items()},
                 description=dict(tr.description))


@pytest.fixture(scope="module")
def null_logged_slow():
    plant, ctrl = G.model_parameters()
    traces, _ = G.make_case(7, [], [], suite=G.CI_SUITE)
    return plant, ctrl, traces, [(n, _decimate(tr, LOG_EVERY)) for n, tr in traces]


def test_resimulation_runs_at_the_control_period_and_is_read_at_the_samples(
        null_logged_slow):
    plant, ctrl, full, slow = null_logged_slow
    name, tr = full[0]
    fast = resimulate(plant, ctrl, tr)
    logged = resimulate(plant, ctrl, dict(slow)[name])
    assert len(logged.t) == len(dict(slow)[name].t)
    for sig in ("actuator_position", "motor_current", "motor_voltage"):
        # the same closed loop, read every fourth control instant
        np.testing.assert_allclose(logged.signals[sig],
                                   np.asarray(fast.signals[sig])[::LOG_EVERY][:len(logged.t)],
                                   rtol=0, atol=1e-12)


def test_the_controller_rerun_at_its_own_period_tracks_the_logged_command(null_logged_slow):
    plant, ctrl, _, slow = null_logged_slow
    ctx = _context(slow, plant, ctrl, 0.3, "blocks")
    assert not ctx.controller_exact
    for i, pr in enumerate(ctx.preps):
        pred = controller_prediction(pr, ctrl)
        r = (pr.Ic - pred)[pr.skip:]
        # the re-run on interpolated sensors is not exact, but within a few of its predicted
        # noise (the controller saw its own noise between the logged samples)
        assert math.sqrt(np.mean(r ** 2)) < 1.6 * ctx.sigma["controller"], pr.name
    # and the predicted noise is not an arbitrary floor: within a factor of the measured
    rms = [math.sqrt(np.mean(((pr.Ic - controller_prediction(pr, ctrl))[pr.skip:]) ** 2))
           for pr in ctx.preps]
    assert 0.6 < ctx.sigma["controller"] / float(np.median(rms)) < 1.6


def test_relations_on_slow_logging_stay_near_their_noise(null_logged_slow):
    plant, ctrl, _, slow = null_logged_slow
    ctx = _context(slow, plant, ctrl, 0.3, "blocks")
    for s in ("motor_electrics", "pendulum"):
        for i, rel in ctx.relations(plant, ctrl, [s])[s]:
            r = rel.r[rel.valid]
            ratio = math.sqrt(np.mean(r ** 2)) / ctx.sigma[s]
            # step transients at 1 kHz leave the electrics at ~2x; a zero-order hold of the
            # logged voltage left 5x on the sweep, point-sampled hammer blows 2x on the hammer
            assert ratio < 2.5, (s, ctx.preps[i].name, ratio)


def test_a_recording_too_slow_to_observe_the_pendulum_is_refused_in_one_line(
        null_logged_slow):
    plant, ctrl, full, _ = null_logged_slow
    slow = [(n, _decimate(tr, 16)) for n, tr in full]      # 250 Hz
    with pytest.raises(UnusableInput) as err:
        diagnose(slow, plant, ctrl, log=None)
    msg = str(err.value)
    assert "250 Hz" in msg and "log at 1 kHz" in msg and "\n" not in msg


def test_closed_loop_in_worker_processes_is_the_same_run(null_logged_slow, monkeypatch):
    plant, ctrl, _, slow = null_logged_slow
    ctx = _context(slow[:2], plant, ctrl, 0.3, "blocks", jobs=2)
    monkeypatch.setattr(model_floor, "PARALLEL_MIN_STEPS", 0)
    parallel = model_floor.closed_loop(ctx, plant, ctrl)
    ctx.jobs = 1
    serial = model_floor.closed_loop(ctx, plant, ctrl)
    assert list(parallel) == list(serial)
    for name in serial:
        for sig, v in serial[name].signals.items():
            assert np.array_equal(v, parallel[name].signals[sig], equal_nan=True), (name, sig)


@pytest.mark.parametrize("kind", ["gain", "lag", "dff", "none"])
def test_how_a_recorded_command_differs_from_the_model_is_said(kind):
    rng = np.random.default_rng(8)
    T = 1e-3
    t = np.arange(3000) * T
    pred = 5.0 * np.sin(2 * np.pi * 3.0 * t) + 2.0 * np.sin(2 * np.pi * 11.0 * t)
    Ft = 200.0 * rng.standard_normal(t.size)
    fast = Ft - np.convolve(Ft, np.ones(25) / 25.0, mode="same")
    rec = {"gain": 1.3 * pred, "lag": np.r_[np.full(4, pred[0]), pred[:-4]],
           "dff": pred - 0.2 * fast, "none": pred + 0.05 * rng.standard_normal(t.size)}[kind]
    pr = SimpleNamespace(Ic=rec, Ft=Ft, T=T)
    said = how_it_differs(pr, pred, np.ones(t.size, dtype=bool))
    expected = {"gain": "1.3x the model's command", "lag": "lagging it by 4 ms",
                "dff": "-0.2 A/N of the load force's fast part",
                "none": "no gain, lag or load-force term explains it"}[kind]
    assert expected in said, said


def test_a_mode_above_what_the_recording_observes_is_not_searched():
    def mode_top(T):
        (mode,) = [c for c in observable(CANDIDATES, T) if c.name == "unmodeled_mode"]
        return mode.params[0].hi

    assert mode_top(2.5e-4) == 300.0                     # 4 kHz: the library's own bound
    assert mode_top(2.5e-3) == pytest.approx(160.0)      # 400 Hz: 0.4 fs
    assert len(observable(CANDIDATES, 2.5e-3)) == len(CANDIDATES)


@pytest.mark.parametrize("t0", [0.1, 0.1003, 0.10071], ids=["on_sample", "off_0.3", "off_0.71"])
def test_an_unresolved_blow_enters_the_pendulum_smoother_with_its_whole_impulse(t0):
    """A 5 ms half sine logged at 1 kHz: the trapezoid of its samples misses its impulse
    (``2 peak w / pi``) by up to 3 %, by where it falls between samples; the smoother's
    input carries it whole, wherever it falls, and nothing outside the blow."""
    from tvc_common.trace import HammerBlow
    from tvc_estimator.diagnosis.relations.smoother import hammer_interval_means
    T = 1e-3
    t = np.arange(400) * T
    blow = HammerBlow(t=t0, peak=4500.0, duration=0.005)
    pr = SimpleNamespace(t=t, T=T, n=len(t), inputs=SimpleNamespace(hammer=[blow]))
    u = hammer_interval_means(pr)
    assert float(np.sum(u) * T) == pytest.approx(2 * 4500.0 * 0.005 / math.pi, rel=1e-12)
    outside = (t + T <= t0) | (t >= t0 + 0.005)
    assert not np.any(u[outside])
    samples = 4500.0 * np.sin(np.pi * np.clip(t - t0, 0, 0.005) / 0.005)
    trapezoid = float(np.trapezoid(samples, dx=T))
    if t0 == 0.1:           # on a sample: the samples' trapezoid is 3 % short
        assert trapezoid == pytest.approx(0.967 * float(np.sum(u) * T), rel=2e-3)
    # a blow the samples resolve keeps the samples' own trapezoid
    slow = SimpleNamespace(t=t, T=T, n=len(t),
                           inputs=SimpleNamespace(hammer=[HammerBlow(t0, 4500.0, 0.02)]))
    assert hammer_interval_means(slow) is None


def test_the_compiled_controller_rerun_is_the_controllers_own(null_logged_slow, monkeypatch):
    """The controller relation's re-run (compiled kernels) gives what stepping the
    Controller gives (TVC_PURE_PYTHON=1), on every recording, at the control period."""
    plant, ctrl, _, slow = null_logged_slow
    ctx = _context(slow, plant, ctrl, 0.3, "blocks")
    compiled = [controller_prediction(pr, ctrl) for pr in ctx.preps]
    monkeypatch.setenv("TVC_PURE_PYTHON", "1")
    for pr, got in zip(ctx.preps, compiled):
        np.testing.assert_allclose(got, controller_prediction(pr, ctrl), rtol=0, atol=1e-9)
