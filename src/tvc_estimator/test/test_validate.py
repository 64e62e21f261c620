"""Validation of a model on recordings (tvc_estimator.diagnosis.validate, tvc-validate): the
relative error against a hand computation, a model on its own noise-free simulation (NRMSE
~0) against a wrong one, the rigid-axis params.yaml of tvc-estimate carrying the force offset
(written, read back), the command line, and the EMPS cross-validation across the two halves
of DATA_EMPS (estimate on one, validate on the other).

The EMPS file is read from ../shared/data/emps/ beside the repository (or the nearest
ancestor's shared/data/emps/: a git worktree sits deeper); the test needing it skips, naming
the path, where it is absent. Nothing of it is written into the repository.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from tvc_common.params_file import RIGID_AXIS_SECTION, load_params_file
from tvc_common.trace import Trace, save_trace
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.apps.diagnose import load_rigid_model
from tvc_estimator.apps.validate import load_validation_model, main
from tvc_estimator.diagnosis.rigid.model import RigidModel
from tvc_estimator.diagnosis.validate import (
    ValidationModel,
    inverse_model_force,
    relative_error,
    validate,
)
from tvc_estimator.experiments.campaign import Run, estimate_campaign
from tvc_estimator.experiments.campaign_report import write_outputs
from tvc_estimator.model.closed_loop import simulate
from tvc_estimator.model.rigid_axis import (
    PUBLISHED_EMPS,
    PUBLISHED_EMPS_REL_ERROR,
    AxisRecording,
    CascadedPPV,
    IdimOptions,
    RigidAxisParams,
    idim_ls,
    simulate_closed_loop,
)
from tvc_estimator.recording.importer import trace_from_file
from tvc_plant_sim.parameters import PlantParameters

CTRL = CascadedPPV(kp=150.0, kv=200.0, gain=30.0)
TRUTH = RigidAxisParams(M=50.0, Fv=120.0, Fc=15.0, offset=-2.0)


def _emps_file() -> Path:
    for parent in Path(__file__).resolve().parents:
        if (parent / "shared/data/emps/DATA_EMPS.mat").is_file():
            return parent / "shared/data/emps/DATA_EMPS.mat"
    return Path(__file__).parents[3].parent / "shared/data/emps/DATA_EMPS.mat"


def _rigid(m: RigidAxisParams) -> RigidModel:
    return RigidModel(M=m.M, Fv=m.Fv, Fc=m.Fc, offset=m.offset)


def _axis_trace(truth=TRUTH, n=12000, quantum=None, experiment=None) -> Trace:
    """A rigid-axis closed loop (noise-free) as a recording: trapezoidal moves both ways from
    rest, the description a rigid axis's (drive gain, cascaded P/PV controller)."""
    t = np.arange(n) * CTRL.dt
    v = np.interp(t % 4.0, [0, 0.3, 1.5, 1.8, 2.0, 2.3, 3.5, 3.8, 4.0],
                  [0, 0.1, 0.1, 0, 0, -0.1, -0.1, 0, 0])
    qref = np.cumsum(v) * CTRL.dt
    sim = simulate_closed_loop(truth, CTRL, qref, quantum=quantum)
    desc = {"rig": "rigid", "drive_gain_N_per_V": CTRL.gain, "controller": CTRL.to_dict()}
    if quantum:
        desc["encoder_resolution_m"] = quantum
    if experiment:
        desc["experiment"] = experiment
    return Trace(t=sim.t, signals={"actuator_position": sim.q, "position_command": qref,
                                   "motor_voltage": sim.u}, description=desc)


# ------------------------------------------------------------------------- the measures

def test_relative_error_against_a_hand_computation():
    # 100 ||m - s|| / ||m||: m = (1, 2, 3), s = (1, 2, 2) -> 100 * 1 / sqrt(14)
    assert relative_error([1.0, 2.0, 3.0], [1.0, 2.0, 2.0]) == pytest.approx(100 / math.sqrt(14))
    # not offset-free, unlike the NRMSE: a constant error of 1 on a signal of rms 10 is 10 %
    assert relative_error(np.full(50, 10.0), np.full(50, 9.0)) == pytest.approx(10.0)
    # the mask and non-finite samples leave samples out
    assert relative_error([3.0, 4.0, 100.0, np.nan], [0.0, 0.0, 0.0, 1.0],
                          mask=np.array([True, True, False, True])) == pytest.approx(100.0)
    assert math.isnan(relative_error([0.0, 0.0], [1.0, 1.0]))


def test_inverse_model_force_error_is_the_idim_ls_relative_error():
    """For the least-squares estimate itself, the inverse-model force error (the benchmark's
    measure, computed here from the model's terms) is idim_ls's own relative error."""
    tr = _axis_trace(quantum=5e-8)
    rec = AxisRecording.from_trace(tr)
    est = idim_ls(rec, draws=0)
    y, y_model = inverse_model_force(rec, _rigid(est.params))
    assert relative_error(y, y_model) == pytest.approx(100 * est.relative_error, rel=1e-9)


# --------------------------------------------------------------- own simulation vs wrong

def test_rigid_model_on_its_own_simulation_fits_and_a_wrong_one_does_not():
    tr = _axis_trace()
    own = validate(ValidationModel("truth", rigid=_rigid(TRUTH)), tr, "axis")
    assert own.rig == "rigid"
    # not exactly 0: the simulation starts from the initial velocity estimated from the
    # filtered position (8.4e-6 m/s here; the truth is 0), which leaves NRMSE 2e-5 (with
    # v0 = 0 the force is reproduced to the last bit)
    for sig in ("actuator_position", "tracking_error", "drive_force"):
        assert own.signals[sig].nrmse < 1e-4, (sig, own.signals[sig])
        assert own.signals[sig].relative_error_percent < 1e-2
    wrong = validate(ValidationModel("no Coulomb", rigid=_rigid(
        RigidAxisParams(M=TRUTH.M, Fv=TRUTH.Fv, Fc=0.0, offset=TRUTH.offset))), tr, "axis")
    assert wrong.signals["drive_force"].nrmse > 0.05
    assert wrong.signals["tracking_error"].nrmse > 100 * own.signals["tracking_error"].nrmse
    assert wrong.inverse_force_error_percent > 3 * own.inverse_force_error_percent


def test_pendulum_model_on_its_own_simulation_fits_and_a_wrong_one_does_not():
    plant = PlantParameters()
    ctrl = ControllerParameters.from_mapping(paper_controller_values())
    prof = Profile.from_spec({"kind": "sine", "mode": "position", "amplitude": 1e-3,
                              "frequency": 3.0})
    tr = simulate(plant, ctrl, prof, 0.6)
    own = validate(ValidationModel("paper", plant=plant, ctrl=ctrl), tr, "sine")
    assert own.rig == "pendulum"
    assert {"actuator_position", "pendulum_position", "motor_current",
            "load_force"} <= set(own.signals)
    for sig, f in own.signals.items():
        assert f.nrmse < 1e-9, (sig, f)
    wrong = validate(ValidationModel("stiffer", plant=plant.with_(
        spring_rate=2 * plant.spring_rate, b1=0.5 * plant.b1), ctrl=ctrl), tr, "sine")
    assert wrong.signals["load_force"].nrmse > 0.05
    assert wrong.signals["load_force"].relative_error_percent > 5.0


def test_a_recording_the_model_cannot_simulate_is_one_clear_error():
    with pytest.raises(ValueError, match="no tvc_rigid_axis section"):
        validate(ValidationModel("plant.yaml", plant=PlantParameters(),
                                 ctrl=ControllerParameters.from_mapping(
                                     paper_controller_values())), _axis_trace(n=2000), "axis")
    with pytest.raises(ValueError, match="no tvc_plant_sim section"):
        validate(ValidationModel("rigid.yaml", rigid=_rigid(TRUTH)),
                 Trace(t=np.arange(10) * 2.5e-4, signals={"actuator_position": np.zeros(10)},
                       description={}), "pend")


# ------------------------------------------------------- the model file, written and read

def test_estimated_rigid_axis_params_file_carries_the_force_offset(tmp_path):
    """tvc-estimate's params.yaml for a rigid-axis campaign: the tvc_rigid_axis section with
    every IDIM-LS estimate, the force offset too; tvc-diagnose's and tvc-validate's readers
    take it back as it was estimated."""
    tr = _axis_trace(quantum=5e-8, experiment="rigid_axis")
    campaign = estimate_campaign([Run("axis.npz", tr)], PlantParameters())
    est = campaign.report.parameters
    assert est["force_offset"]["value"] == pytest.approx(TRUTH.offset, abs=0.3)
    write_outputs(campaign, str(tmp_path), ControllerParameters.from_mapping(
        paper_controller_values()))
    path = str(tmp_path / "params.yaml")
    sections = load_params_file(path)
    assert set(sections[RIGID_AXIS_SECTION]) == {"M", "Fv", "Fc", "offset"}
    for reader in (lambda: load_rigid_model(path, False),
                   lambda: load_validation_model(path).rigid):
        m = reader()
        assert m.offset == est["force_offset"]["value"] != 0.0
        assert (m.M, m.Fv, m.Fc) == (est["m1"]["value"], est["b1"]["value"],
                                     est["coulomb_friction"]["value"])
    # the plant section is still there for the plant sim
    assert load_validation_model(path).plant.rig == "rigid"


# ------------------------------------------------------------------------ the command line

def test_cli_help_has_an_example(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "example" in out and "tvc-validate --params" in out


def test_cli_bad_recording_is_one_line_and_the_batch_goes_on(tmp_path, capsys):
    model = tmp_path / "m.yaml"
    model.write_text("tvc_rigid_axis:\n  ros__parameters:\n"
                     f"    M: {TRUTH.M}\n    Fv: {TRUTH.Fv}\n    Fc: {TRUTH.Fc}\n"
                     f"    offset: {TRUTH.offset}\n")
    good = str(tmp_path / "axis.npz")
    save_trace(good, _axis_trace(n=3000))
    missing = str(tmp_path / "missing.npz")
    out_json = str(tmp_path / "v.json")
    rc = main(["--params", str(model), "--json", out_json, missing, good])
    cap = capsys.readouterr()
    assert rc == 1
    assert cap.err.splitlines()[0] == f"error: {missing}: no such recording"
    assert "Traceback" not in cap.err and len(cap.err.splitlines()) == 2
    assert "axis: rigid axis, 3000 samples" in cap.out
    doc = json.loads(Path(out_json).read_text())
    assert list(doc["recordings"]) == ["axis"] and len(doc["failed"]) == 1
    assert doc["recordings"]["axis"]["signals"]["drive_force"]["nrmse"] < 1e-4


def test_cli_unusable_model_file_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("tvc_controller:\n  ros__parameters:\n    k_p: 1.0\n")
    rc = main(["--params", str(bad), str(tmp_path / "x.npz")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.splitlines()) == 1 and "no tvc_plant_sim or tvc_rigid_axis" in err


# ----------------------------------------------------------------------------------- EMPS

def test_emps_cross_validation_across_the_two_halves():
    """IDIM-LS on one half of DATA_EMPS, validated on the other, both ways. Measured (docs/
    emps.md): inverse-model force error 4.20 % (first -> second) and 3.98 % (second ->
    first), against 4.17 % and 3.95 % for the half's own estimate; closed-loop drive force
    NRMSE 0.047 and 0.045. The halves repeat one trajectory, so the price of not having fitted
    the data is small, but it must not be negative on average, and both stay near the
    published 4.08 %."""
    path = _emps_file()
    if not path.is_file():
        pytest.skip(f"EMPS data not found at {path} (expected shared/data/emps/DATA_EMPS.mat "
                    "beside the repository)")
    tr = trace_from_file(str(path))
    n = len(tr.t)
    halves = []
    for sl in (slice(0, n // 2), slice(n // 2, n)):
        halves.append(Trace(t=tr.t[sl] - tr.t[sl][0],
                            signals={k: np.asarray(v)[sl] for k, v in tr.signals.items()},
                            description=dict(tr.description)))
    models = [_rigid(idim_ls(AxisRecording.from_trace(h), draws=0).params) for h in halves]
    cross, own = [], []
    for i, j in ((0, 1), (1, 0)):
        other = validate(ValidationModel(f"half {i}", rigid=models[i]), halves[j], f"half {j}")
        mine = validate(ValidationModel(f"half {j}", rigid=models[j]), halves[j], f"half {j}")
        cross.append(other.inverse_force_error_percent)
        own.append(mine.inverse_force_error_percent)
        assert abs(other.inverse_force_error_percent - 100 * PUBLISHED_EMPS_REL_ERROR) < 0.5
        assert other.signals["drive_force"].nrmse < 0.06
        assert other.signals["tracking_error"].nrmse < 0.004
        # the published model on the same half, for scale: within 0.1 points of it
        pub = validate(ValidationModel("published", rigid=_rigid(PUBLISHED_EMPS)), halves[j],
                       f"half {j}")
        assert abs(other.inverse_force_error_percent - pub.inverse_force_error_percent) < 0.1
    assert sum(cross) >= sum(own)
    # a viscous-only model, validated the same way, is far worse: the measure tells models
    # apart
    visc = idim_ls(AxisRecording.from_trace(halves[0]), IdimOptions(coulomb=False, offset=False),
                   draws=0).params
    bad = validate(ValidationModel("viscous", rigid=_rigid(visc)), halves[1], "half 1")
    assert bad.inverse_force_error_percent > 3 * cross[0]
