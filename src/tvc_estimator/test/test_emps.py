"""The rigid single-axis rig on real data: the EMPS benchmark (DATA_EMPS.mat), plus a synthetic
check of the same code that needs no data file.

The data file is read from ../shared/data/emps/ relative to the repository root (CI has it);
tests that need it skip, naming the path, where it is absent. It is never copied into the repo:
the bag made from it goes to tmp_path.

Measured on DATA_EMPS.mat (tvc-emps, docs/emps.md): M = 95.116 kg, Fv = 203.37 N s/m,
Fc = 20.409 N, offset = -3.170 N (published 95.1089, 203.5034, 20.3935, -3.1648); relative
force error 4.04 %. Closed loop with the published parameters: NRMSE position 2.0e-5,
tracking error 0.0028, velocity 0.0012, drive force 0.046; viscous-only model: 8.5e-5,
0.012, 0.0016, 0.18.
"""

import os

import numpy as np
import pytest

from tvc_common.trace import Trace, save_trace
from tvc_estimator.apps.importing import emps_benchmark
from tvc_estimator.model.rigid_axis import (
    PUBLISHED_EMPS,
    PUBLISHED_EMPS_REL_STD,
    AxisError,
    AxisExtension,
    AxisRecording,
    CascadedPPV,
    IdimOptions,
    RigidAxisParams,
    compare_closed_loop,
    idim_ls,
    negative_control,
    sensor_coverage,
    simulate_closed_loop,
)
from tvc_estimator.recording.importer import EMPS_MAPPING, convert, import_file
from tvc_estimator.recording.reader import load_recording

ROOT = os.path.dirname(
    os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
EMPS = os.path.normpath(os.path.join(ROOT, "..", "shared", "data", "emps", "DATA_EMPS.mat"))


def _need_emps():
    if not os.path.isfile(EMPS):
        pytest.skip(f"EMPS data not found at {EMPS} (expected ../shared/data/emps/DATA_EMPS.mat "
                    "relative to the repository root)")


@pytest.fixture(scope="module")
def emps():
    _need_emps()
    samples, desc = convert(EMPS, EMPS_MAPPING)
    t = samples.pop("t")
    trace = Trace(t=t, signals=samples, description=desc)
    return AxisRecording.from_trace(trace, source=EMPS)


@pytest.fixture(scope="module")
def estimate(emps):
    return idim_ls(emps, draws=200, block_s=1.0, seed=1)


@pytest.fixture(scope="module")
def closed_loop(emps, estimate):
    visc = idim_ls(emps, IdimOptions(coulomb=False, offset=False), draws=0)
    return compare_closed_loop(emps, {"published": PUBLISHED_EMPS, "ours": estimate.params,
                                      "viscous": visc.params})


# ------------------------------------------------------------------------------ EMPS

def test_emps_recording_and_documented_controller(emps):
    assert emps.t.size == 24841 and emps.dt == pytest.approx(1e-3)
    assert emps.gain == pytest.approx(35.15065, rel=1e-6)
    c = emps.controller
    assert (c.kp, c.kv, c.v_max, c.dt) == (160.18, 243.45, 10.0, 0.001)
    # the documented law reproduces the recorded voltage at lag 0 (measured rms 0.0105 V
    # against a signal of std 1.54 V)
    err = c.output(emps.q_ref, emps.q) - emps.u
    assert np.sqrt(np.mean(err ** 2)) < 0.02


def test_idim_ls_matches_the_published_model(estimate):
    p = PUBLISHED_EMPS
    assert estimate.value("M") == pytest.approx(p.M, rel=0.02)
    assert estimate.value("Fv") == pytest.approx(p.Fv, rel=0.05)
    assert estimate.value("Fc") == pytest.approx(p.Fc, rel=0.10)
    assert estimate.value("offset") == pytest.approx(p.offset, rel=0.10)
    assert estimate.relative_error < 0.05                  # published: 4.08 %
    # regression std as published (0.11 %, 0.56 %, 0.50 %, 1.4 %), within a factor 1.5
    rel = estimate.std / np.abs(estimate.theta)
    for i, name in enumerate(estimate.names):
        assert PUBLISHED_EMPS_REL_STD[name] / 1.5 < rel[i] < PUBLISHED_EMPS_REL_STD[name] * 1.5
    # the residuals are correlated: the block bootstrap is wider than the regression
    assert np.all(estimate.bootstrap > estimate.std)
    # and the published values lie within 3 bootstrap standard deviations of ours
    pub = np.array([p.M, p.Fv, p.Fc, p.offset])
    assert np.all(np.abs(estimate.theta - pub) < 3 * estimate.bootstrap)


def test_negative_control_fits_badly(emps, estimate):
    bad = negative_control(emps)               # force shifted 2.48 s against the motion
    assert bad.relative_error > 0.5            # measured 0.91
    assert abs(bad.value("M") - PUBLISHED_EMPS.M) > 0.5 * PUBLISHED_EMPS.M
    assert bad.relative_error > 10 * estimate.relative_error


def test_closed_loop_simulation_tracks_the_measurement(closed_loop):
    for name in ("published", "ours"):
        n = closed_loop[name]["nrmse"]
        assert n["position"] < 1e-4            # measured 2.0e-5
        assert n["tracking_error"] < 0.01      # measured 0.0028
        assert n["velocity"] < 0.005           # measured 0.0012
        assert n["drive_force"] < 0.08         # measured 0.046
        assert closed_loop[name]["max_abs_position_error_m"] < 2e-5
        assert closed_loop[name]["saturated_samples"] == 0


def test_viscous_only_model_fits_worse(closed_loop, estimate, emps):
    good, visc = closed_loop["published"]["nrmse"], closed_loop["viscous"]["nrmse"]
    assert visc["tracking_error"] > 2 * good["tracking_error"]      # 0.012 vs 0.0028
    assert visc["drive_force"] > 2 * good["drive_force"]            # 0.18 vs 0.046
    assert visc["position"] > good["position"] and visc["velocity"] > good["velocity"]
    fit = idim_ls(emps, IdimOptions(coulomb=False, offset=False), draws=0)
    assert fit.relative_error > 3 * estimate.relative_error        # 18 % vs 4 %


def test_emps_through_a_bag_gives_the_same_estimate(tmp_path, estimate):
    _need_emps()
    res = import_file(EMPS, EMPS_MAPPING, tmp_path / "emps")
    trace = load_recording(res.bag)
    rec = AxisRecording.from_trace(trace, source=res.bag)
    again = idim_ls(rec, draws=0)
    np.testing.assert_allclose(again.theta, estimate.theta, rtol=1e-9)
    assert rec.controller == CascadedPPV(kp=160.18, kv=243.45, gain=rec.gain)
    present = [n for n, v in trace.signals.items() if np.isfinite(v).any()]
    cov = {c["experiment"]: c for c in sensor_coverage(present)}
    assert cov["rigid-axis IDIM-LS (M, Fv, Fc, offset)"]["assessable"]
    assert cov["frequency response x1/xc"]["assessable"]
    assert "missing load_force" in cov["hammer ring-down (Figs. 9-10)"]["why_not"]
    assert "missing motor_current" in cov["friction (triangle runs, Figs. 6-7)"]["why_not"]


# ------------------------------------------------------------------------------ synthetic

def _trapezoid(n, dt):
    t = np.arange(n) * dt
    v = np.interp(t % 4.0, [0, 0.3, 1.5, 1.8, 2.0, 2.3, 3.5, 3.8, 4.0],
                  [0, 0.1, 0.1, 0, 0, -0.1, -0.1, 0, 0])
    return np.cumsum(v) * dt


def test_synthetic_closed_loop_then_idim_ls_recovers_the_parameters():
    true = RigidAxisParams(M=50.0, Fv=120.0, Fc=15.0, offset=-2.0)
    ctrl = CascadedPPV(kp=150.0, kv=200.0, gain=30.0)
    n = 12000
    qref = _trapezoid(n, ctrl.dt)
    sim = simulate_closed_loop(true, ctrl, qref, quantum=5e-8)
    assert sim.saturated == 0
    rec = AxisRecording(t=sim.t, q=sim.q, force=sim.force, q_ref=qref, u=sim.u,
                        gain=ctrl.gain, controller=ctrl, quantum=5e-8)
    est = idim_ls(rec, draws=50)
    assert est.value("M") == pytest.approx(true.M, rel=0.02)
    assert est.value("Fv") == pytest.approx(true.Fv, rel=0.03)
    assert est.value("Fc") == pytest.approx(true.Fc, rel=0.05)
    assert est.value("offset") == pytest.approx(true.offset, abs=0.3)
    # re-simulating with the truth reproduces the run (up to the initial velocity, which
    # compare_closed_loop estimates from the filtered position)
    cmp = compare_closed_loop(rec, {"true": true})
    assert cmp["true"]["nrmse"]["position"] < 1e-5
    assert cmp["true"]["nrmse"]["tracking_error"] < 1e-3
    assert cmp["true"]["nrmse"]["drive_force"] < 1e-2


def test_stick_slip_holds_the_axis_within_coulomb_friction():
    p = RigidAxisParams(M=10.0, Fv=0.0, Fc=20.0, offset=0.0)
    ctrl = CascadedPPV(kp=100.0, kv=1.0, gain=1.0, v_max=10.0)  # |force| <= 10 N < Fc
    sim = simulate_closed_loop(p, ctrl, np.full(500, 1.0))
    assert np.all(sim.q == 0.0) and np.all(sim.dq == 0.0)
    assert sim.saturated == 500


def test_trace_without_drive_force_is_one_line():
    t = np.arange(100) * 1e-3
    tr = Trace(t=t, signals={"actuator_position": np.zeros(100)}, description={})
    with pytest.raises(AxisError) as exc:
        AxisRecording.from_trace(tr, source="run.mcap")
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("run.mcap: no drive force")


def test_extension_with_the_benchmark_values_is_the_benchmark_simulation():
    """The one simulator: its extended friction law, given the benchmark's symmetric
    values, reproduces the benchmark model exactly; a voltage limit of 0 V holds the axis."""
    p = RigidAxisParams(M=50.0, Fv=120.0, Fc=15.0, offset=0.0)
    ctrl = CascadedPPV(kp=150.0, kv=200.0, gain=30.0)
    qref = _trapezoid(4000, ctrl.dt)
    a = simulate_closed_loop(p, ctrl, qref, quantum=5e-8)
    b = simulate_closed_loop(p, ctrl, qref, quantum=5e-8,
                             extension=AxisExtension(Fv_neg=120.0, Fc_neg=15.0))
    assert np.array_equal(a.q, b.q) and np.array_equal(a.u, b.u)
    assert np.ptp(a.q) > 0.05
    held = simulate_closed_loop(p, ctrl, qref, extension=AxisExtension(
        Fv_neg=120.0, Fc_neg=15.0, voltage_limit=0.0))
    assert np.all(held.q == 0.0)
    late = simulate_closed_loop(p, ctrl, qref, extension=AxisExtension(
        Fv_neg=120.0, Fc_neg=15.0, delay_s=0.005))
    assert not np.array_equal(late.q, a.q)


def test_emps_benchmark_on_a_synthetic_recording(tmp_path):
    """tvc-emps's library function on a recording it has never seen: estimates near the
    truth, no published comparison (not EMPS), the closed loop against the estimate."""
    true = RigidAxisParams(M=50.0, Fv=120.0, Fc=15.0, offset=-2.0)
    ctrl = CascadedPPV(kp=150.0, kv=200.0, gain=30.0)
    qref = _trapezoid(12000, ctrl.dt)
    sim = simulate_closed_loop(true, ctrl, qref, quantum=5e-8)
    path = str(tmp_path / "axis.npz")
    save_trace(path, Trace(t=sim.t, signals={"actuator_position": sim.q,
                                             "position_command": qref, "motor_voltage": sim.u},
                           description={"drive_gain_N_per_V": ctrl.gain,
                                        "controller": ctrl.to_dict(),
                                        "encoder_resolution_m": 5e-8}))
    run = emps_benchmark(path, draws=20, command="tvc-emps axis.npz")
    est = run.summary["estimate"]["estimates"]
    assert est["M"]["value"] == pytest.approx(true.M, rel=0.02)
    assert est["Fc"]["value"] == pytest.approx(true.Fc, rel=0.05)
    assert "published" not in run.summary and run.summary["command"] == "tvc-emps axis.npz"
    models = run.summary["closed_loop"]["models"]
    assert list(models) == ["this estimate", "viscous only (M, Fv fitted)"]
    assert models["this estimate"]["nrmse"]["tracking_error"] < \
        models["viscous only (M, Fv fitted)"]["nrmse"]["tracking_error"]
    assert set(run.traces) == {"measured_velocity", *models}
    short = str(tmp_path / "short.npz")
    save_trace(short, Trace(t=sim.t[:200], signals={"actuator_position": sim.q[:200],
                                                     "motor_voltage": sim.u[:200]},
                            description={"drive_gain_N_per_V": ctrl.gain}))
    with pytest.raises(AxisError) as exc:
        emps_benchmark(short, draws=0)
    assert str(exc.value).startswith(short + ": only 200 samples")
