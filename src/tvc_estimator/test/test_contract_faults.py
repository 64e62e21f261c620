"""The tools' contract on bad input (issue 12, item 4): one line on stderr naming what, where
and what to do, a non-zero exit, no traceback, nothing half-written; a bad file in a batch is
reported and the others go on; data faults are flagged, not taken for physics.

Each row of the tables is one bad input that gave a traceback, a silent wrong result or a
half-written output set before (docs/faults.md lists them with the lines the tools print).
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import zlib

import numpy as np
import pytest

from tvc_common.contract import DEFAULT_MAPPING
from tvc_common.errors import BagError
from tvc_common.trace import Trace, save_trace
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.apps import cli, diagnose
from tvc_estimator.experiments import campaign_report
from tvc_estimator.experiments.protocols import spring_braced_protocol
from tvc_estimator.model.closed_loop import simulate
from tvc_estimator.model.rigid_axis import AxisError, AxisRecording, idim_ls
from tvc_estimator.recording import recover as recover_mod
from tvc_estimator.recording.bag import Recording, read_bag, write_bag
from tvc_estimator.recording.quality import check_recording, check_trace
from tvc_plant_sim.parameters import PlantParameters

C = ControllerParameters.from_mapping(paper_controller_values())


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A good braced run (4 s, simulated with sensor noise) and the bad inputs made of it."""
    d = tmp_path_factory.mktemp("inputs")
    p = spring_braced_protocol()
    truth = PlantParameters(current_noise=0.15, load_noise=40.0, resolver_bits=12)
    tr = simulate(truth.with_(**p.rig), C, Profile.from_spec(p.profile), p.duration,
                  hammer=p.hammer)
    tr.description = p.describe()
    out = {"good": d / "braced.npz"}
    save_trace(str(out["good"]), tr)
    data = out["good"].read_bytes()
    (d / "empty.npz").write_bytes(b"")
    (d / "truncated.npz").write_bytes(data[: len(data) // 2])
    out["empty"], out["truncated"] = d / "empty.npz", d / "truncated.npz"
    z = dict(np.load(out["good"]))
    z["description"] = np.array(json.dumps([1, 2]))
    np.savez(d / "desc_list.npz", **z)
    out["desc_list"] = d / "desc_list.npz"

    def variant(name, fn):
        t = copy.deepcopy(tr)
        fn(t)
        save_trace(str(d / f"{name}.npz"), t)
        out[name] = d / f"{name}.npz"

    def inches(t):
        for k in ("actuator_position", "pendulum_position", "position_command"):
            t.signals[k] = t.signals[k] / 0.0254

    def inches_no_velocity(t):
        inches(t)
        del t.signals["actuator_velocity"]

    def cut(n):
        def f(t):
            t.t = t.t[:n]
            t.signals = {k: v[:n] for k, v in t.signals.items()}
        return f

    def duplicated(t):
        idx = np.sort(np.r_[np.arange(t.t.size), np.arange(100, 200)])
        t.t = t.t[idx]
        t.signals = {k: v[idx] for k, v in t.signals.items()}

    def dropped(t):
        keep = np.random.default_rng(1).random(t.t.size) > 0.1
        keep[[0, -1]] = True
        t.t = t.t[keep]
        t.signals = {k: v[keep] for k, v in t.signals.items()}

    def no_inputs(t):          # an import without the run's profile or its commands
        t.description = {k: v for k, v in t.description.items() if k != "profile"}
        for k in ("position_command", "current_command"):
            del t.signals[k]

    variant("inches", inches)
    variant("inches_no_velocity", inches_no_velocity)
    variant("no_inputs", no_inputs)
    variant("short", cut(400))                      # 0.1 s
    variant("cut_short", cut(12000))                # 3 s of the described 4 s
    variant("duplicated", duplicated)
    variant("dropped", dropped)
    out["dir"] = d
    return out


def _params(tmp_path, text):
    path = tmp_path / "params.yaml"
    path.write_text(text)
    return str(path)


PLANT = "tvc_plant_sim:\n  ros__parameters:\n"
CTRL = "tvc_controller:\n  ros__parameters:\n"

#: tvc-estimate: (id, argv builder, exit code, what the one line must say)
ESTIMATE_CASES = [
    ("npz-empty", lambda f, t: [f["empty"]], 1, "not a trace saved by save_trace"),
    ("npz-truncated", lambda f, t: [f["truncated"]], 1, "not a trace saved by save_trace"),
    ("npz-description-a-list", lambda f, t: [f["desc_list"]], 1,
     "description is a JSON list"),
    ("out-is-a-file", lambda f, t: [f["good"], "--out", f["good"]], 2,
     "exists and is not a directory"),
    ("params-bool-mass", lambda f, t: [f["good"], "--params",
                                       _params(t, PLANT + "    m1: true\n")], 2,
     "m1=True has the wrong type"),
    ("params-inf-spring-rate", lambda f, t: [f["good"], "--params",
                                             _params(t, PLANT + "    spring_rate: .inf\n")],
     2, "spring_rate=inf must be a finite number"),
    ("params-nan-resistance", lambda f, t: [f["good"], "--params",
                                            _params(t, PLANT + "    R: .nan\n")], 2,
     "must be a finite number"),
    ("params-string-mass", lambda f, t: [f["good"], "--params",
                                         _params(t, PLANT + "    m1: \"2400\"\n")], 2,
     "m1='2400' has the wrong type"),
    ("params-parameters-key-typo", lambda f, t: [f["good"], "--params", _params(
        t, "tvc_plant_sim:\n  ros_parameters:\n    m1: 2400.0\n")], 2,
     "did you mean 'ros__parameters'"),
    ("params-duplicated-key", lambda f, t: [f["good"], "--params", _params(
        t, PLANT + "    m1: 2400.0\n    m1: 3000.0\n")], 2, "key 'm1' given twice"),
    ("params-null-mass", lambda f, t: [f["good"], "--params",
                                       _params(t, PLANT + "    m2: null\n")], 2,
     "m2=None has the wrong type"),
    ("params-section-typo", lambda f, t: [f["good"], "--params", _params(
        t, "tvc_plant_sm:\n  ros__parameters:\n    m1: 3.0\n")], 2,
     "did you mean 'tvc_plant_sim'"),
    ("params-key-typo", lambda f, t: [f["good"], "--params",
                                      _params(t, PLANT + "    spring_rat: 8.0e6\n")], 2,
     "did you mean 'spring_rate'"),
    ("params-controller-key-typo", lambda f, t: [f["good"], "--params", _params(
        t, PLANT + "    m1: 3.0\n" + CTRL + "    k_pp: 1.0\n")], 2, "did you mean 'k_p'"),
    ("params-missing-plant-section", lambda f, t: [f["good"], "--params",
                                                   _params(t, CTRL + "    k_p: 2000.0\n")],
     2, "no tvc_plant_sim section"),
    ("params-stroke-beyond-hard-stop", lambda f, t: [f["good"], "--params", _params(
        t, PLANT + "    hard_stop: 0.04\n")], 2, "not inside the hard stops"),
    ("positions-in-inches", lambda f, t: [f["inches"]], 1, "inches, not metres"),
    ("positions-in-inches-no-velocity", lambda f, t: [f["inches_no_velocity"]], 1,
     "look like inches"),
    ("recording-0.1-s", lambda f, t: [f["short"]], 1, "the shortest experiment needs"),
    ("duplicated-times", lambda f, t: [f["duplicated"]], 1, "duplicated sample time"),
]


def _run(main, argv, capsys):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, [ln for ln in err.splitlines() if ln.strip()]


def _assert_one_line(rc, code, err, needle):
    assert rc == code, (rc, err)
    assert len(err) == 1, err
    assert err[0].startswith("error: ") and needle in err[0], err
    assert "Traceback" not in err[0]


@pytest.mark.slow
@pytest.mark.parametrize("name,argv,code,needle", ESTIMATE_CASES,
                         ids=[c[0] for c in ESTIMATE_CASES])
def test_tvc_estimate_bad_input_is_one_line(files, tmp_path, capsys, name, argv, code,
                                            needle):
    out = tmp_path / "out"
    args = argv(files, tmp_path)
    if "--out" not in args:
        args += ["--out", out]
    rc, _, err = _run(cli.estimate_main, args, capsys)
    _assert_one_line(rc, code, err, needle)
    if rc == 2:     # refused before any work: nothing written
        assert not out.exists() or not any(out.iterdir())
    else:           # nothing staged is left behind
        assert not [p for p in out.rglob(".staging-*")] if out.exists() else True


def test_plant_infinity_is_kept_where_it_disables():
    """hard_stop and voltage_limit document inf as "disabled" (null in the file)."""
    p = PlantParameters.from_mapping({"hard_stop": None, "voltage_limit": float("inf")})
    assert p.hard_stop == float("inf") and p.voltage_limit == float("inf")
    with pytest.raises(ValueError, match="wrong type"):
        PlantParameters.from_mapping({"resolver_bits": 12.5})


@pytest.mark.slow
def test_a_read_only_output_directory_is_one_line_and_nothing_is_written(
        files, tmp_path, capsys, monkeypatch):
    """Root ignores permission bits, so the read-only directory is what the OS answers."""
    out = tmp_path / "ro"
    out.mkdir()

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied", str(out))

    monkeypatch.setattr(tempfile, "mkdtemp", denied)
    for main, argv in ((cli.estimate_main, [files["good"], "--out", out]),
                       (cli.model_report_main, ["--no-sim", "--out", out])):
        rc, _, err = _run(main, argv, capsys)
        _assert_one_line(rc, 2, err, "cannot write there (Permission denied)")
        assert list(out.iterdir()) == []


@pytest.mark.slow
def test_a_rerun_whose_summary_cannot_be_written_keeps_the_old_set(files, tmp_path, capsys,
                                                                   monkeypatch):
    out = tmp_path / "est"
    rc, _, _ = _run(cli.estimate_main, [files["good"], "--out", out], capsys)
    assert rc == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(before) == {"params.yaml", "summary.json", "report.html"}

    def disk_full(path, obj):
        raise OSError(28, "No space left on device", path)

    monkeypatch.setattr(campaign_report, "write_json", disk_full)
    rc, _, err = _run(cli.estimate_main, [files["cut_short"], "--out", out], capsys)
    _assert_one_line(rc, 2, err, "No space left on device")
    assert "nothing was changed there" in err[0]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_model_report_output_path_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "f"
    f.write_text("x")
    rc, _, err = _run(cli.model_report_main, ["--no-sim", "--out", f], capsys)
    _assert_one_line(rc, 2, err, "exists and is not a directory")
    assert f.read_text() == "x"


@pytest.mark.slow
def test_warnings_flag_faulty_data_and_the_estimate_goes_on(files, tmp_path, capsys):
    """Dropped messages and a recording cut short are used, each flagged in one line."""
    for name, needle in (("dropped", "sample(s) missing (dropped messages?)"),
                         ("cut_short", "cut short: 2.99975 s of the described 4 s")):
        rc, out, err = _run(cli.estimate_main, [files[name], "--out", tmp_path / name],
                            capsys)
        assert rc == 0, err
        assert any(ln.startswith("warning: ") and needle in ln for ln in out.splitlines()), out
        summary = json.loads((tmp_path / name / "summary.json").read_text())
        assert summary["provenance"]["recording_findings"]
        assert "spring_rate" in summary["parameters"]


@pytest.mark.slow
def test_positions_in_inches_without_velocity_write_no_model(files, tmp_path, capsys):
    """The braced run in inches, no velocity channel: exit 1 with the inch suspicion, but
    params.yaml was written with k = 2.1e5 N/m and summary.json said nothing. The recording
    is now refused by its scale (the load cell against the compression), as one in inches
    with a velocity is: nothing is written (not even an empty --out)."""
    out = tmp_path / "out"
    rc, _, err = _run(cli.estimate_main, [files["inches_no_velocity"], "--out", out], capsys)
    _assert_one_line(rc, 1, err, "0.0254x the model's spring_rate")
    assert "inches_no_velocity.npz: load_force against the spring's compression" in err[0]
    assert not out.exists()
    # beside a good recording: the good one is estimated, the model has its spring rate
    rc, _, err = _run(cli.estimate_main, [files["inches_no_velocity"], files["good"],
                                          "--out", out], capsys)
    assert rc == 1 and len(err) == 1 and "look like inches" in err[0], err
    summary = json.loads((out / "summary.json").read_text())
    assert abs(summary["model_after"]["spring_rate"] / 8.40609e6 - 1) < 0.01
    assert summary["provenance"]["recording_findings"][0]["kind"] == "implausible_scale"


def test_an_estimate_off_by_a_unit_factor_is_not_the_model(files, tmp_path):
    """The estimate-level check, for what the recording check cannot see: an estimate off
    the prior by 0.0254 is refused as a NOT USABLE result is (the prior's value stays in
    params.yaml, the line in summary.json's errors, the estimate under refused_parameters),
    not written as the model beside an exit 1."""
    from tvc_common.params_file import load_params_file
    from tvc_common.trace import load_trace
    from tvc_estimator.experiments.campaign import Run, estimate_campaign
    prior = PlantParameters()
    run = Run(str(files["inches_no_velocity"]), load_trace(str(files["inches_no_velocity"])),
              findings=[])                   # as if the recording check had passed it
    camp = estimate_campaign([run], prior)
    rep = camp.report
    assert "spring_rate" not in rep.parameters and camp.updated.spring_rate == prior.spring_rate
    k = rep.refused["spring_rate"]["value"]
    assert abs(k / prior.spring_rate - 0.0254) < 0.001            # what inches give
    assert len(rep.errors) == 1 and "0.0254x the prior's" in rep.errors[0]
    assert "not used (the model keeps the prior's value)" in rep.errors[0]
    paths = campaign_report.write_outputs(camp, str(tmp_path), C)
    assert sorted(os.path.basename(p) for p in paths)[:2] == ["params.yaml", "summary.json"]
    written = load_params_file(str(tmp_path / "params.yaml"))["tvc_plant_sim"]["spring_rate"]
    assert written == prior.spring_rate
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["errors"] == rep.errors
    assert summary["refused_parameters"]["spring_rate"]["reason"] == rep.errors[0]
    assert summary["model_after"]["spring_rate"] == prior.spring_rate


def test_the_positions_scale_against_the_spring():
    """Without a velocity channel, a braced run's positions in inches or millimetres show in
    the load cell against the compression; a detached run (no spring force) says nothing,
    and a rig whose spring really is that soft passes with its own spring_rate."""
    t = np.arange(0, 2.0, 2.5e-4)
    k = 8.40609e6
    x1 = 5e-5 * np.sin(np.pi * t)       # 0.05 mm: in millimetres still inside the stops
    x2 = 1e-6 * np.sin(np.pi * t)
    noise = np.random.default_rng(3).normal(0, 40.0, t.size)
    braced = {"rig": {"attachment": "braced"}}

    def trace(scale, with_x2=True, force=None, desc=braced):
        sig = {"actuator_position": x1 * scale, "load_force":
               k * (x1 - x2) + noise if force is None else force}
        if with_x2:
            sig["pendulum_position"] = x2 * scale
        return Trace(t, sig, desc)

    assert check_trace("m.npz", trace(1.0)) == []
    for scale, unit in ((1 / 0.0254, "inches"), (1000.0, "millimetres")):
        found = check_trace("r.npz", trace(scale))
        assert [f.kind for f in found] == ["implausible_scale"], found
        assert found[0].severity == "error" and f"look like {unit}" in found[0].message
    # no pendulum position: x2 = 0 where the description says braced, nothing otherwise
    assert [f.kind for f in check_trace("r.npz", trace(1 / 0.0254, with_x2=False))] == [
        "implausible_scale"]
    assert check_trace("r.npz", trace(1 / 0.0254, with_x2=False, desc={})) == []
    assert check_trace("r.npz", trace(1 / 0.0254, force=noise)) == []   # detached: no spring
    soft = 0.0254 * k * (x1 - x2) + 0.0254 * noise
    assert check_trace("soft.npz", trace(1.0, force=soft)) != []
    assert check_trace("soft.npz", trace(1.0, force=soft), spring_rate=0.0254 * k) == []


def test_unusable_results_exit_non_zero():
    """A NOT USABLE result that nothing superseded makes the campaign fail; one another
    experiment replaced (the overdamped swing's b2 by the load cell's) does not."""
    from tvc_estimator.experiments.campaign import EstimationReport
    from tvc_estimator.experiments.result import ExperimentResult
    rep = EstimationReport()
    rep.results["decrement"] = [ExperimentResult("log_decrement", {}, {}, False, "overdamped")]
    assert campaign_report.unusable_results(rep) == ["decrement: NOT USABLE: overdamped"]
    rep.parameters["b2"] = {"value": 1.0}
    assert campaign_report.unusable_results(rep) == []
    rep.results["hammer"] = [ExperimentResult("ring_down", {}, {}, False, "no blow")]
    assert campaign_report.unusable_results(rep) == ["hammer: NOT USABLE: no blow"]


def test_bootstrap_with_too_few_blocks_is_refused():
    """--block-s 1e6 gave a bootstrap std of 0.0: one block resampled into itself."""
    t = np.arange(0, 20.0, 1e-3)
    q = 0.1 * np.sin(2 * np.pi * 0.5 * t)
    rng = np.random.default_rng(0)
    force = 95 * np.gradient(np.gradient(q, t), t) + 200 * np.gradient(q, t) \
        + rng.normal(0, 1.0, t.size)
    rec = AxisRecording(t=t, q=q, force=force)
    assert np.all(idim_ls(rec, draws=20, block_s=1.0).bootstrap > 0)
    with pytest.raises(AxisError, match="the spread needs 10; use --block-s"):
        idim_ls(rec, draws=20, block_s=1e6)
    # inf gave an OverflowError traceback, nan "cannot convert float NaN to integer", one
    # draw a nan std with numpy's warnings
    for block_s in (np.inf, np.nan, 0.0):
        with pytest.raises(AxisError, match="give a finite length > 0 s"):
            idim_ls(rec, draws=20, block_s=block_s)
    with pytest.raises(AxisError, match="one draw has no spread"):
        idim_ls(rec, draws=1)
    assert np.all(np.isnan(idim_ls(rec, draws=0, block_s=np.inf).bootstrap))   # no bootstrap


#: Every float option of the suite's command lines: (the command's main, argv, what the one
#: line must say). argparse's float takes inf and nan.
FLOAT_OPTIONS = [
    ("tvc-emps --block-s inf", "tvc_estimator.apps.importing:emps_main",
     ["x.mat", "--block-s", "inf"], "argument --block-s: 'inf' is not a finite number"),
    ("tvc-emps --block-s nan", "tvc_estimator.apps.importing:emps_main",
     ["x.mat", "--block-s=nan"], "argument --block-s: 'nan' is not a finite number"),
    ("tvc-emps --drive-gain inf", "tvc_estimator.apps.importing:emps_main",
     ["x.mat", "--drive-gain", "inf"], "argument --drive-gain: 'inf' is not a finite"),
    ("tvc-emps --force-constant nan", "tvc_estimator.apps.importing:emps_main",
     ["x.mat", "--force-constant", "nan"], "argument --force-constant: 'nan' is not"),
    ("tvc-diagnose --block inf", "tvc_estimator.apps.diagnose:main",
     ["r.npz", "--json", "d.json", "--block", "inf"], "argument --block: 'inf' is not"),
    ("tvc-diagnose --block -1", "tvc_estimator.apps.diagnose:main",
     ["r.npz", "--json", "d.json", "--block=-1"], "argument --block: '-1' must be > 0"),
    ("domain_check --seconds nan", "tvc_estimator.ros.domain_check:main",
     ["--seconds", "nan"], "argument --seconds: 'nan' is not a finite number"),
    ("generator --magnitude inf", "tvc_estimator.diagnosis.generator:main",
     ["--out", "o", "--labels", "l.json", "--magnitude", "inf"],
     "argument --magnitude: 'inf' is not a finite number"),
    ("reference_rig --loop-rate inf", "bench.reference_rig.__main__:_parse",
     ["--out", "o", "--seed", "1", "--loop-rate", "inf"], "argument --loop-rate: 'inf'"),
    ("reference_rig --jitter -1", "bench.reference_rig.__main__:_parse",
     ["--out", "o", "--seed", "1", "--jitter=-1"], "argument --jitter: '-1' must be >= 0"),
]


@pytest.mark.parametrize("name,entry,argv,needle", FLOAT_OPTIONS,
                         ids=[c[0] for c in FLOAT_OPTIONS])
def test_float_options_refuse_inf_and_nan_in_one_line(tmp_path, capsys, monkeypatch, name,
                                                      entry, argv, needle):
    import importlib
    module, func = entry.split(":")
    main = getattr(importlib.import_module(module), func)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert exc.value.code == 2 and out == ""
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], lines
    assert lines[0].endswith("--help)") and not os.listdir(tmp_path)


def test_one_bootstrap_draw_is_refused(capsys):
    """--draws 1 printed a nan std and numpy's warnings, exit 0."""
    from tvc_estimator.apps import importing
    rc, out, err = _run(importing.emps_main, ["x.mat", "--draws", "1"], capsys)
    _assert_one_line(rc, 2, err, "--draws 1: give 0 (no bootstrap) or 2 or more")


# ---------------------------------------------------------------------------- tvc-diagnose

@pytest.mark.slow
def test_tvc_diagnose_batch_reports_bad_files_and_goes_on(files, tmp_path, capsys):
    js = tmp_path / "d.json"
    argv = [files["short"], files["empty"], files["good"], "--json", js, "--out",
            tmp_path / "diag", "--no-sim", "--quiet", "--jobs", "1"]
    rc, _, err = _run(diagnose.main, argv, capsys)
    assert rc == 1
    assert len(err) == 2 and all(ln.startswith("error: ") for ln in err), err
    assert "short.npz: 0.0998 s long" in err[0] and "empty.npz: not a trace" in err[1]
    contract = json.loads(js.read_text())
    assert {w["bag"] for w in contract["located"]} <= {"braced"}
    assert (tmp_path / "diag" / "params_fitted.yaml").exists()


def test_tvc_diagnose_names_a_recording_without_inputs_and_goes_on(files, tmp_path, capsys):
    """"error: recording has no profile and no recorded position_command" named no recording
    and stopped the whole batch in the re-simulation."""
    js = tmp_path / "d.json"
    rc, _, err = _run(diagnose.main, [files["no_inputs"], files["good"], "--json", js,
                                      "--no-sim", "--quiet"], capsys)
    assert rc == 1 and len(err) == 1, err
    assert err[0].startswith(f"error: {files['no_inputs']}: no profile in its description "
                             "and no recorded position_command"), err
    assert {w["bag"] for w in json.loads(js.read_text())["located"]} <= {"braced"}


@pytest.mark.parametrize("name,needle", [
    ("short", "0.0998 s long"), ("dropped", "the diagnosis needs one sample per control"),
    ("duplicated", "duplicated sample time"), ("inches", "inches, not metres"),
    # exit 0, `mismatch: asymmetric_friction@actuator_mechanics, unexplained@motor_electrics`
    ("inches_no_velocity", "0.0254x the model's spring_rate")],
    ids=["0.1-s-not-consistent", "dropped-messages", "duplicated-times", "inches",
         "inches-no-velocity"])
@pytest.mark.slow
def test_tvc_diagnose_refuses_faulty_recordings(files, tmp_path, capsys, name, needle):
    js = tmp_path / "d.json"
    rc, _, err = _run(diagnose.main, [files[name], "--json", js, "--no-sim", "--quiet"],
                      capsys)
    _assert_one_line(rc, 2, err, needle)
    assert not js.exists()


def test_data_faults_are_reported_at_the_sensors():
    """The hook: a gap becomes a data_fault effect at where: sensors, never 'consistent'."""
    t = np.r_[np.arange(0, 1.0, 1e-3), np.arange(1.2, 2.0, 1e-3)]
    rec = Recording("bags/run", signals={"actuator_position": (t, np.zeros(t.size))},
                    stamps_ns={"actuator_position": np.rint(t * 1e9).astype(np.int64)},
                    info={"duplicates": {"motor_current": (3, 1)}})
    found = check_recording(rec)
    kinds = sorted(f.kind for f in found)
    assert kinds == ["duplicate_stamps", "gap"], found
    gap = next(f for f in found if f.kind == "gap")
    assert gap.count == 200 and abs(gap.t_start - 0.999) < 1e-9
    dup = next(f for f in found if f.kind == "duplicate_stamps")
    assert "3 duplicated stamp(s), the first received of each kept (1 with a different" \
        in dup.message
    base = {"verdict": "consistent", "located": [], "effects": [], "fit": {}}
    out = diagnose.with_data_faults(base, {"run": found})
    assert out["verdict"] == "mismatch"
    assert {(e["name"], e["where"]) for e in out["effects"]} == {("data_fault", "sensors")}
    assert all(w["subsystem"] == "sensors" for w in out["located"])
    assert diagnose.with_data_faults(base, {}) == base
    # structure no physics explains, in the faulty recording: the data's, not the pendulum's
    physics = {**base, "verdict": "mismatch", "effects": [
        {"name": "unexplained", "where": "pendulum", "parameters": {},
         "evidence": "residual structure left in pendulum (run): ..."},
        {"name": "gear_backlash", "where": "transmission", "parameters": {}, "evidence": ""}]}
    out = diagnose.with_data_faults(physics, {"run": found})
    where = [(e["name"], e["where"]) for e in out["effects"]]
    assert ("unexplained", "pendulum") not in where and ("unexplained", "sensors") in where
    assert ("gear_backlash", "transmission") in where       # a kept effect stays


def test_check_trace_nan_stretch_and_cut_short():
    t = np.arange(0, 2.0, 1e-3)
    x = np.zeros(t.size)
    x[500:700] = np.nan
    found = check_trace("r.npz", Trace(t, {"load_force": x}, {"duration": 3.0}))
    assert sorted(f.kind for f in found) == ["cut_short", "nan"]
    nan = next(f for f in found if f.kind == "nan")
    assert nan.count == 200 and nan.t_start == pytest.approx(0.5)


def test_bag_duplicates_are_counted(tmp_path):
    """read_bag keeps the first of a re-sent stamp; it now says how many it dropped."""
    n = 200
    t = np.arange(n) * 2.5e-4
    samples = {"t": np.r_[t, t[50:60]],
               **{k: np.r_[np.arange(n, dtype=float), np.full(10, -1.0)]
                  for k in DEFAULT_MAPPING}}
    try:
        write_bag(tmp_path / "b", samples, {"experiment": "x"})
    except Exception as exc:      # the writer may refuse unsorted stamps: then say so
        pytest.fail(f"write_bag refused re-sent stamps: {exc}")
    rec = read_bag(tmp_path / "b")
    assert rec.info["duplicates"]["actuator_position"] == (10, 10)
    kinds = {f.kind for f in check_recording(rec)}
    assert "duplicate_stamps" in kinds


# ------------------------------------------------------------------------- tvc-bag-recover

def _bag(tmp_path, n=4000):
    t = np.arange(n) * 2.5e-4
    rng = np.random.default_rng(7)
    write_bag(tmp_path / "full", {"t": t, **{k: rng.standard_normal(n)
                                             for k in DEFAULT_MAPPING}}, {"experiment": "x"})
    return (tmp_path / "full" / "full.mcap").read_bytes()


def _chunks(data):
    pos, out = 8, []
    while pos < len(data):
        op = data[pos]
        (ln,) = struct.unpack_from("<Q", data, pos + 1)
        if op == 0x06:
            out.append(pos)
        if op in (0x0F, 0x02):
            break
        pos += 9 + ln
    return out


def test_recover_does_not_take_a_chunk_that_does_not_decode(tmp_path):
    """A flipped bit in a CRC-less chunk (a string length of a message): the old recovery
    said "recovered" and read_bag then failed on that message."""
    data = _bag(tmp_path)
    c = _chunks(data)
    assert len(c) >= 3
    b = bytearray(data[:c[2]])
    b[c[1] + 9 + 40 + 9 + 34 + 3] ^= 0x40      # frame_id length of the chunk's first message
    bag = tmp_path / "flip"
    bag.mkdir()
    (bag / "flip.mcap").write_bytes(bytes(b))
    rec = recover_mod.recover(str(bag))
    assert rec is not None and "does not decode" in rec.reason
    back = read_bag(bag)         # decodes: what was recovered is readable
    n = len(back.signals["actuator_position"][0])
    assert 0 < n < 4000


def _first_message(data, chunk):
    """(offset of the chunk's records, their length, offset and length of its first Message
    record) of the Chunk record at ``chunk``."""
    h = chunk + 9
    (clen,) = struct.unpack_from("<I", data, h + 28)          # compression name (empty)
    (rlen,) = struct.unpack_from("<Q", data, h + 32 + clen)
    rs = r = h + 32 + clen + 8
    while r < rs + rlen:
        (ln,) = struct.unpack_from("<Q", data, r + 1)
        if data[r] == 0x05:
            return rs, rlen, r, ln
        r += 9 + ln
    raise AssertionError("no message in the chunk")


def _complete_bag(tmp_path, name, edit):
    """The complete bag of :func:`_bag` (metadata.yaml, summary: rosbags opens it) with its
    .mcap bytes changed by ``edit(bytearray, chunk offsets)``."""
    if not (tmp_path / "full").exists():
        _bag(tmp_path)
    data = (tmp_path / "full" / "full.mcap").read_bytes()
    bag = tmp_path / name
    shutil.copytree(tmp_path / "full", bag)
    b = bytearray(data)
    edit(b, _chunks(data))
    (bag / "full.mcap").write_bytes(bytes(b))
    return bag


def _set_crc(b, chunk):
    """Give the chunk the CRC of its records, as rosbag2's C++ writer does (rosbags' writes
    none)."""
    rs, rlen, _, _ = _first_message(b, chunk)
    struct.pack_into("<I", b, chunk + 9 + 24, zlib.crc32(bytes(b[rs:rs + rlen])))


def test_a_complete_bag_with_a_flipped_bit_is_recovered_not_called_readable(tmp_path):
    """tvc-bag-recover said "readable as it is; nothing to recover" of a complete bag with a
    flipped string length (tvc-estimate then: cannot decode) or a flipped data byte in a
    chunk whose CRC is set (tvc-estimate used the corrupted value, exit 0). Both now show:
    the reader refuses the bag in one line naming it, the chunk and tvc-bag-recover, and the
    recovery leaves that chunk out and keeps the rest."""
    def flip_length(b, c):
        b[c[1] + 9 + 40 + 9 + 34 + 3] ^= 0x40

    def flip_data(b, c):
        for chunk in c:
            _set_crc(b, chunk)
        _, _, r, ln = _first_message(b, c[1])
        b[r + 9 + ln - 3] ^= 0x01          # inside the message's last float64

    for name, edit, needle in (("length", flip_length, "cannot decode"),
                               ("data", flip_data, "fails its CRC")):
        bag = _complete_bag(tmp_path, name, edit)
        with pytest.raises(BagError) as err:
            read_bag(bag)
        line = str(err.value)
        assert needle in line and f"tvc-bag-recover {bag}" in line and "\n" not in line
        if name == "data":
            assert f"the chunk at byte {_chunks((bag / 'full.mcap').read_bytes())[1]}" in line
        rec = recover_mod.recover(str(bag))
        assert rec is not None, f"{name}: called readable as it is"
        assert "1 damaged chunk(s) left out" in rec.reason and needle.split()[-1] in rec.reason
        back = read_bag(bag)                    # decodes, and is marked incomplete
        assert back.info["incomplete"] is True
        t, x = back.signals["actuator_position"]
        assert 0 < t.size < 4000 and t[-1] == pytest.approx(3999 * 2.5e-4)   # the rest kept
        gaps = [f for f in check_recording(back) if f.kind == "gap"]
        assert gaps, "the chunk left out is a gap the reader flags"
        assert (tmp_path / f"{name}.broken" / "full.mcap").exists()


def test_a_complete_bag_with_correct_crcs_is_readable_as_it_is(tmp_path):
    """The CRC check itself: every chunk's CRC set and right, nothing is refused."""
    bag = _complete_bag(tmp_path, "crc", lambda b, c: [_set_crc(b, chunk) for chunk in c])
    assert read_bag(bag).signals["actuator_position"][0].size == 4000
    assert recover_mod.recover(str(bag)) is None


def test_a_recovered_bag_is_trimmed_to_the_last_instant_all_its_signals_have(tmp_path):
    """A cut inside a sample's messages left one topic a sample ahead (/tvc/resolver at
    0.3545 s, the other nine at 0.35425 s): NaN in every other signal there, and tvc-estimate
    refused the whole run for NaN. The reader trims it, and the cut-short line says so."""
    from tvc_estimator.recording.reader import load_recording_checked
    data = _bag(tmp_path)
    c = _chunks(data)
    bag = tmp_path / "cut"
    bag.mkdir()
    (bag / "cut.mcap").write_bytes(data[:c[2]])
    assert recover_mod.recover(str(bag)) is not None
    rec = read_bag(bag)
    ends = {n: int(s[-1]) for n, s in rec.stamps_ns.items() if len(s)}
    assert len(set(ends.values())) == 2, ends           # the case: a sample cut in two
    for base in ("sensor", "grid"):
        tr, found = load_recording_checked(str(bag), time_base=base)
        last = {k: v[-1] for k, v in tr.signals.items() if np.isfinite(v).any()}
        assert all(np.isfinite(v) for v in last.values()), (base, last)
        assert not [f for f in found if f.kind == "nan"], found
        cut = [f.message for f in found if f.kind == "cut_short"]
        assert len(cut) == 1 and "trimmed to t = " in cut[0] and \
            "the last instant all its signals have" in cut[0], cut
        assert tr.t[-1] == pytest.approx((min(ends.values()) - min(
            int(s[0]) for s in rec.stamps_ns.values() if len(s))) * 1e-9)


def test_trim_only_a_sample_cut_in_two_of_a_recording_cut_short():
    from tvc_estimator.recording.reader import trim_partial_end
    ns = np.arange(100, dtype=np.int64) * 250_000

    def rec(b_end, **info):
        s = {"actuator_position": ns, "load_force": ns[:b_end]}
        return Recording("r", signals={k: (v * 1e-9, np.zeros(v.size)) for k, v in s.items()},
                         stamps_ns=dict(s), info=info)

    r = rec(99, incomplete=True)
    assert "1 later sample(s) of actuator_position dropped" in trim_partial_end(r)
    assert r.stamps_ns["actuator_position"][-1] == ns[98]
    assert trim_partial_end(rec(99)) == ""                        # whole, not described short
    assert trim_partial_end(rec(99), {"duration": 1.0}) != ""      # 25 ms of the described 1 s
    assert trim_partial_end(rec(50, incomplete=True)) == ""       # a sensor that stopped early


def test_an_unrecovered_truncated_bag_points_to_tvc_bag_recover(tmp_path):
    _bag(tmp_path)
    mcap = tmp_path / "full" / "full.mcap"
    mcap.write_bytes(mcap.read_bytes()[:-5000])       # metadata.yaml kept: the summary cut
    with pytest.raises(BagError) as err:
        read_bag(tmp_path / "full")
    assert "cannot open bag" in str(err.value)
    assert f"tvc-bag-recover {tmp_path / 'full'} makes it readable" in str(err.value)


@pytest.mark.slow
def test_recover_streams_a_4_gib_file_in_bounded_memory(tmp_path):
    data = _bag(tmp_path)
    c = _chunks(data)
    bag = tmp_path / "huge"
    bag.mkdir()
    with open(bag / "huge.mcap", "wb") as fh:      # sparse: 4 GiB on disk costs nothing
        fh.write(data[:c[2]])
        fh.truncate(4 * 1024 ** 3)
    # tvc-bag-recover's main in a fresh process: its peak memory is the recovery's
    code = ("import resource, sys\n"
            "from tvc_estimator.recording.recover import main\n"
            "rc = main([sys.argv[1]])\n"
            "print('maxrss_kb', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n"
            "sys.exit(rc)\n")

    def peak_kb(path):
        p = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True,
                           text=True, timeout=120, env={**os.environ})
        assert p.returncode == 0, p.stderr
        assert "recovered" in p.stdout
        return p.stdout, int(p.stdout.split("maxrss_kb")[1].split()[0])

    # the reference: the same recovery of the same chunks without the 4 GiB after them
    small = tmp_path / "small"
    small.mkdir()
    (small / "small.mcap").write_bytes(data[:c[2]])
    _, ref_kb = peak_kb(small)
    out, rss_kb = peak_kb(bag)
    assert "invalid record opcode 0x00" in out
    # the old scan read the whole 4 GiB file: its peak was 4 GiB over the reference's
    assert rss_kb < ref_kb + 150_000, (rss_kb, ref_kb)
    assert read_bag(bag).signals["actuator_position"][0].size > 0
    shutil.rmtree(tmp_path / "huge.broken")


def test_a_rigid_axis_travel_is_not_taken_for_inches():
    """The stops bound the pendulum rig's actuator only: EMPS travels 0.2 m."""
    t = np.arange(0, 2.0, 1e-3)
    tr = Trace(t, {"actuator_position": 0.2 * np.sin(t)}, {})
    assert [f.kind for f in check_trace("axis.npz", tr)] == []
    tr.signals["load_force"] = np.zeros(t.size)
    assert [f.kind for f in check_trace("rig.npz", tr)] == ["implausible_scale"]


@pytest.fixture(scope="module")
def axis_npz(tmp_path_factory):
    """A synthetic rigid-axis recording tvc-emps reads (cascaded P/PV loop, 3 s)."""
    from tvc_estimator.model.rigid_axis import CascadedPPV, RigidAxisParams, simulate_closed_loop
    ctrl = CascadedPPV(kp=150.0, kv=200.0, gain=30.0)
    t = np.arange(12000) * ctrl.dt
    qref = 0.05 * np.sin(2 * np.pi * 0.5 * t)
    sim = simulate_closed_loop(RigidAxisParams(M=50.0, Fv=120.0, Fc=15.0, offset=-2.0), ctrl,
                               qref, quantum=5e-8)
    path = tmp_path_factory.mktemp("axis") / "axis.npz"
    save_trace(str(path), Trace(t=sim.t, signals={"actuator_position": sim.q,
                                                  "position_command": qref,
                                                  "motor_voltage": sim.u},
                                description={"drive_gain_N_per_V": ctrl.gain,
                                             "controller": ctrl.to_dict()}))
    return path


@pytest.mark.parametrize("case,needle", [
    ("out-is-a-file", "exists and is not a directory"),
    ("block-s-1e6", "the spread needs 10; use --block-s"),
    ("disk-full", "No space left on device"),
], ids=["out-is-a-file", "block-s-1e6", "disk-full"])
def test_tvc_emps_bad_output_and_bootstrap(axis_npz, tmp_path, capsys, monkeypatch, case,
                                           needle):
    from tvc_estimator.apps import importing
    out = tmp_path / "emps"
    argv = [axis_npz, "--out", out, "--no-sim", "--no-plots", "--draws", "10",
            "--no-published"]
    if case == "out-is-a-file":
        out.write_text("x")
    if case == "block-s-1e6":
        argv += ["--block-s", "1e6"]
    if case == "disk-full":
        def disk_full(path, text):
            raise OSError(28, "No space left on device", path)
        monkeypatch.setattr(importing, "atomic_write_text", disk_full)
    rc, out_text, err = _run(importing.emps_main, argv, capsys)
    _assert_one_line(rc, 1, err, needle)
    assert out.is_file() and out.read_text() == "x" if case == "out-is-a-file" else \
        not out.exists() or list(out.iterdir()) == []
    assert out_text == ""        # no tables of a run whose outputs were not written
