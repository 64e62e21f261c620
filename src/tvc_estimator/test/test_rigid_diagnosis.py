"""Rigid-axis mismatch diagnosis (tvc_estimator.diagnosis.rigid, tvc-diagnose on a rigid-axis
recording): a synthetic closed loop with a hidden Coulomb friction diagnosed from a
viscous-only model, the null case (model = truth), and the EMPS benchmark's real data.

The EMPS file is read from ../shared/data/emps/ relative to the repository root (or from the
nearest ancestor directory's shared/data/emps/: a git worktree sits deeper) and never copied
into the repository; the bag the command-line test makes goes to tmp_path.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from tvc_common.trace import Trace
from tvc_estimator.apps.diagnose import main
from tvc_estimator.apps.importing import emps_main
from tvc_estimator.diagnosis.rigid.axis_diagnosis import diagnose_axis
from tvc_estimator.diagnosis.rigid.model import (
    RigidModel,
    model_from_mapping,
    model_to_mapping,
    subsystem_coverage,
)
from tvc_estimator.diagnosis.rigid.simulate import simulate_model
from tvc_estimator.model.rigid_axis import (
    AxisRecording,
    CascadedPPV,
    IdimOptions,
    RigidAxisParams,
    idim_ls,
    simulate_closed_loop,
)
from tvc_estimator.recording.importer import EMPS_MAPPING, convert, import_file


def _emps_dir() -> Path:
    """shared/data/emps/ beside the repository, or beside the nearest ancestor that has one."""
    for parent in Path(__file__).resolve().parents:
        if (parent / "shared/data/emps").is_dir():
            return parent / "shared/data/emps"
    return Path(__file__).parents[3].parent / "shared/data/emps"


EMPS_DIR = _emps_dir()
EMPS = EMPS_DIR / "DATA_EMPS.mat"
#: the EMPS controller (kp 1/s, kv V/(m/s), gtau N/V)
CTRL = CascadedPPV(kp=160.18, kv=243.45, gain=35.15065, v_max=10.0, dt=1e-3)
TRUTH = RigidAxisParams(M=95.0, Fv=200.0, Fc=20.0, offset=0.0)


def _reference(duration=12.0, dt=1e-3):
    """Back-and-forth moves at three speeds (trapezoidal velocity, 1.5 m/s^2) with short
    rests, like the EMPS trajectory."""
    t = np.arange(int(round(duration / dt))) * dt
    v = np.zeros_like(t)
    acc, k, sign = 1.5, 0, 1.0
    speeds = (0.04, 0.08, 0.125)
    t0 = 0.3
    while t0 < duration - 0.5:
        vp = sign * speeds[k % 3]
        ramp = abs(vp) / acc
        plateau = 0.6
        seg = (t >= t0) & (t < t0 + 2 * ramp + plateau)
        tau = t[seg] - t0
        v[seg] = vp * np.clip(np.minimum(tau, 2 * ramp + plateau - tau) / ramp, 0, 1)
        t0 += 2 * ramp + plateau + 0.15
        sign, k = -sign, k + 1
    return t, np.cumsum(v) * dt + 0.05


def _recording(truth, seed=0, noise_q=2e-8, noise_f=0.3, drive_input=None):
    t, qg = _reference()
    sim = simulate_closed_loop(truth, CTRL, qg, float(qg[0]), 0.0, 10, 5e-8,
                               drive_input=drive_input)
    rng = np.random.default_rng(seed)
    q = sim.q + rng.normal(0.0, noise_q, sim.q.size)
    u = sim.u + rng.normal(0.0, noise_f / CTRL.gain, sim.u.size)
    return AxisRecording(t=t, q=q, force=CTRL.gain * u, q_ref=qg, u=u, gain=CTRL.gain,
                         controller=CTRL, quantum=5e-8, source="synthetic")


@pytest.fixture(scope="module")
def synthetic():
    return _recording(TRUTH)


def test_synthetic_names_hidden_coulomb_friction(synthetic):
    visc = idim_ls(synthetic, IdimOptions(coulomb=False, offset=False), draws=0).params
    d = diagnose_axis(synthetic, RigidModel(M=visc.M, Fv=visc.Fv), "synthetic", block=1.0)
    c = d.contract()
    names = [e["name"] for e in c["effects"]]
    assert c["verdict"] == "mismatch"
    assert names[0] == "coulomb_friction", names
    fc = c["effects"][0]["parameters"]["coulomb_N"]
    assert abs(fc["value"] - TRUTH.Fc) <= 0.2 * TRUTH.Fc, fc
    assert fc["ci95"][0] <= TRUTH.Fc <= fc["ci95"][1], fc
    assert "asymmetric_friction" not in names and "saturation" not in names
    # located: in the force balance, scores are shares
    assert c["located"] and all(w["subsystem"] == "actuator_mechanics" for w in c["located"])
    assert all(0.0 <= w["score"] <= 1.0 for w in c["located"])
    fit = c["fit"]
    assert fit["held_out"] is True
    for sig in ("drive_force", "tracking_error", "drive_force_relation"):
        assert fit["after"][sig] < 0.7 * fit["before"][sig], (sig, fit)
    # the augmented model's M, Fv come back to the truth
    after = d.model_after
    assert abs(after.M - TRUTH.M) < 0.03 * TRUTH.M and abs(after.Fv - TRUTH.Fv) < 0.1 * TRUTH.Fv


def test_null_case_is_consistent(synthetic):
    truth = RigidModel(M=TRUTH.M, Fv=TRUTH.Fv, Fc=TRUTH.Fc, offset=TRUTH.offset)
    d = diagnose_axis(synthetic, truth, "synthetic", block=1.0)
    c = d.contract()
    assert c["verdict"] == "consistent", (c["effects"], d.diagnostics["trials"])
    # negative controls beyond the verdict (which already implies no effect and an
    # unchanged model): the true model's residual is located nowhere, and no candidate's
    # statistic comes near its threshold
    assert c["located"] == [], c["located"]
    for t in d.diagnostics["trials"]:
        assert t["stat"] < t["threshold"], t


#: Force pulses added at the drive (as the EMPS benchmark's validation set has): start [s],
#: width [s], height [V].
PULSES = ((1.10, 0.02, 3.0), (2.85, 0.03, -2.5), (4.40, 0.02, 4.0), (6.05, 0.04, -3.5),
          (8.70, 0.02, 2.0), (10.30, 0.03, -4.5))


def test_pulses_added_at_the_drive_are_said_as_a_controller_departure_with_their_events():
    """An input the documented controller law does not make is a controller mismatch, told
    with its events (times, sizes in V and N), and never becomes a plant effect: the force
    relation uses the recorded input, and the closed loop is re-simulated under it."""
    t, _ = _reference()
    added = np.zeros(t.size)
    for t0, w, h in PULSES:
        added[(t >= t0) & (t < t0 + w)] = h
    rec = _recording(TRUTH, drive_input=added)
    truth = RigidModel(M=TRUTH.M, Fv=TRUTH.Fv, Fc=TRUTH.Fc, offset=TRUTH.offset)
    d = diagnose_axis(rec, truth, "pulses", block=1.0)
    c = d.contract()
    assert c["verdict"] == "mismatch"
    assert [(e["name"], e["where"]) for e in c["effects"]] == [("unexplained", "controller")]
    eff = c["effects"][0]
    assert "departs from the documented controller law" in eff["evidence"]
    check = d.diagnostics["controller_check"]
    assert check["departs"] and check["events"] == len(PULSES)
    for (t0, w, h), ev in zip(PULSES, sorted(eff["events"], key=lambda e: e["t_peak_s"])):
        assert t0 - 0.002 <= ev["t_peak_s"] <= t0 + w + 0.002, (t0, ev)
        assert ev["peak_V"] == pytest.approx(h, rel=0.05)
        assert ev["peak_N"] == pytest.approx(h * CTRL.gain, rel=0.05)
        assert ev["impulse_N_s"] == pytest.approx(h * w * CTRL.gain, rel=0.15)
    # the closed loop under the recorded input follows the recording as well as without
    # pulses does (the pulses' motion is the plant's response, explained)
    quiet = diagnose_axis(_recording(TRUTH), truth, "quiet", block=1.0).contract()
    assert c["fit"]["after"]["tracking_error"] < 1.5 * quiet["fit"]["after"]["tracking_error"]


def test_model_file_round_trip():
    m = RigidModel(M=95.0, Fv=160.0, Fc=20.9, Fv_neg=239.0, delay_s=0.001)
    assert model_from_mapping(model_to_mapping(m)) == m
    with pytest.raises(ValueError, match="unknown"):
        model_from_mapping({"M": 1.0, "Fv": 2.0, "mass": 3.0})
    with pytest.raises(ValueError, match="M"):
        model_from_mapping({"M": -1.0, "Fv": 2.0})


def test_extended_simulation_matches_benchmark_simulation(synthetic):
    """The augmented-model simulator reduces to rigid_axis.simulate_closed_loop."""
    qg = synthetic.q_ref[:3000]
    a = simulate_closed_loop(TRUTH, CTRL, qg, float(qg[0]), 0.0, 10, 5e-8)
    # a zero-width asymmetry forces the extended path
    m = RigidModel(M=TRUTH.M, Fv=TRUTH.Fv, Fc=TRUTH.Fc, Fv_neg=TRUTH.Fv)
    b = simulate_model(m, CTRL, qg, float(qg[0]), 0.0, 5e-8)
    assert np.max(np.abs(a.u - b.u)) < 1e-9


# ------------------------------------------------------------------------------ EMPS

def _emps_recording():
    if not EMPS.is_file():
        pytest.skip(f"EMPS data not found at {EMPS} (expected ../shared/data/emps/DATA_EMPS.mat "
                    "relative to the repository root)")
    samples, desc = convert(str(EMPS), EMPS_MAPPING)
    t = samples.pop("t")
    return AxisRecording.from_trace(Trace(t=t, signals=samples, description=desc),
                                    source=str(EMPS))


def test_emps_recorded_voltage_follows_the_documented_law():
    """On the benchmark's estimation set the recorded voltage is the documented law's (to
    its 0.01 V step): no departure, so no controller mismatch is said there."""
    from tvc_estimator.diagnosis.rigid.controller_check import law_departure
    law = law_departure(_emps_recording())
    assert not law.departs, law.summary()
    assert 0.001 < law.rms < 0.01 and law.floor < 0.01


def test_emps_from_viscous_only():
    rec = _emps_recording()
    visc = idim_ls(rec, IdimOptions(coulomb=False, offset=False), draws=0).params
    d = diagnose_axis(rec, RigidModel(M=visc.M, Fv=visc.Fv), "DATA_EMPS", block=1.0)
    c = d.contract()
    assert c["verdict"] == "mismatch"
    eff = {e["name"]: e for e in c["effects"]}
    assert "coulomb_friction" in eff
    fc = eff["coulomb_friction"]["parameters"]["coulomb_N"]["value"]
    assert abs(fc - 20.3935) <= 0.15 * 20.3935, fc
    fb, fa = c["fit"]["before"], c["fit"]["after"]
    assert fa["drive_force"] <= 0.9 * fb["drive_force"], c["fit"]
    assert fa["drive_force_relation"] <= 0.9 * fb["drive_force_relation"]
    assert fa["tracking_error"] < fb["tracking_error"]
    # no delay, no saturation on this record (|vir| <= 4.3 V of 10 V)
    assert "time_delay" not in eff and "saturation" not in eff


def test_cli_emps_bag(tmp_path):
    """tvc-diagnose on the imported EMPS bag with the viscous-only model tvc-emps writes;
    the updated model file runs again; bad input is one line and exit 2."""
    if not EMPS.is_file():
        pytest.skip(f"EMPS data not found at {EMPS}")
    bag = str(tmp_path / "DATA_EMPS")
    import_file(str(EMPS), EMPS_MAPPING, bag)
    visc = tmp_path / "viscous.yaml"
    assert emps_main([str(EMPS), "--out", str(tmp_path / "emps"), "--draws", "0", "--no-sim",
                      "--no-plots", "--viscous-only-model", str(visc)]) == 0
    out = tmp_path / "diag"
    assert main(["--params", str(visc), "--json", str(tmp_path / "d.json"), "--out", str(out),
                 "--quiet", bag]) == 0
    c = json.loads((tmp_path / "d.json").read_text())
    assert set(c) == {"verdict", "located", "effects", "fit"}
    assert "coulomb_friction" in [e["name"] for e in c["effects"]]
    assert (out / "fit_DATA_EMPS.png").stat().st_size > 1000
    fitted = out / "params_fitted.yaml"
    assert main(["--params", str(fitted), "--json", str(tmp_path / "d2.json"), "--quiet",
                 "--no-sim", bag]) == 0
    c2 = json.loads((tmp_path / "d2.json").read_text())
    assert "coulomb_friction" not in [e["name"] for e in c2["effects"]]


def test_cli_bad_input(tmp_path, capsys):
    bad = tmp_path / "m.yaml"
    bad.write_text("tvc_rigid_axis:\n  ros__parameters:\n    M: -3.0\n    Fv: 1.0\n")
    rec = tmp_path / "x.mat"
    rec.write_bytes(b"not a mat file")
    assert main(["--params", str(bad), "--json", str(tmp_path / "o.json"), str(rec)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:"), err
    assert main(["--viscous-only", "--json", str(tmp_path / "o.json"), str(rec)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "Traceback" not in err[0]


def test_subsystem_coverage_says_what_the_rigid_axis_cannot_assess():
    rows = {r["subsystem"]: r for r in subsystem_coverage(
        ["actuator_position", "position_command", "motor_voltage"])}
    assert rows["actuator_mechanics"]["assessable"]
    assert not rows["motor_electrics"]["assessable"]
    assert "motor_current" in rows["motor_electrics"]["why_not"]
    assert "no spring" in rows["transmission"]["why_not"]
    assert "no pendulum" in rows["pendulum"]["why_not"]
    rows = {r["subsystem"]: r for r in subsystem_coverage(
        ["actuator_position", "motor_current", "motor_voltage"])}
    assert rows["motor_electrics"]["assessable"]


@pytest.mark.parametrize("values", [{"M": None, "Fv": 1.0}, {"M": 95.0, "Fv": None},
                                    {"M": 95.0}], ids=["M-null", "Fv-null", "Fv-missing"])
def test_model_file_without_mass_or_viscous_friction_is_one_clear_error(values):
    with pytest.raises(ValueError, match="needs"):
        model_from_mapping(values, where="m.yaml")
