"""CI subset of the blind benchmark (bench/bench_diagnosis.py): a null case, three clear
single effects, and a negative control, on the generator's short suite; plus the CLI."""
import json
import os

import pytest

from tvc_estimator.apps.diagnose import main
from tvc_estimator.diagnosis import generator as G
from tvc_estimator.diagnosis.report import diagnose
from tvc_estimator.diagnosis.select import STAT_MIN, STAT_PER_PARAM
from tvc_plant_sim.parameters import plant_parameters_from_file

PLANT, CTRL = G.model_parameters()
CONTRACT_EFFECT_KEYS = {"name", "where", "parameters", "evidence"}


def _case(seed, effects, magnitudes):
    traces, labels = G.make_case(seed, effects, magnitudes, suite=G.CI_SUITE)
    return traces, labels


def _check_contract(out):
    assert set(out) >= {"verdict", "located", "effects", "fit"}
    assert out["verdict"] in ("consistent", "mismatch")
    for w in out["located"]:
        assert set(w) == {"bag", "subsystem", "signal", "t_start", "t_end", "band_hz",
                          "regime", "score"}
        assert 0.0 <= w["score"] <= 1.0 and w["t_end"] > w["t_start"]
    for e in out["effects"]:
        assert set(e) == CONTRACT_EFFECT_KEYS
        for p in e["parameters"].values():
            assert set(p) == {"value", "unit", "ci95"}
    assert out["fit"]["held_out"] is True


@pytest.fixture(scope="module")
def mount_case():
    return _case(31, ["mount_backlash"], [20e-6])


@pytest.mark.slow
def test_null_case_is_consistent():
    traces, labels = _case(30, [], [])
    d = diagnose(traces, PLANT, CTRL, simulate_fit=False)
    out = d.contract()
    _check_contract(out)
    assert out["verdict"] == "consistent", [e["name"] for e in out["effects"]]
    # a negative control of the statistic itself (a consistent verdict already implies
    # that nothing passed): no candidate comes near its threshold on data without effects
    for t in d.selection.trials:
        assert t.stat < STAT_PER_PARAM * t.n_params + STAT_MIN, t.summary()


@pytest.mark.slow
def test_mount_backlash_is_found_located_and_fitted(mount_case):
    traces, labels = mount_case
    d = diagnose(traces, PLANT, CTRL)
    out = d.contract()
    _check_contract(out)
    assert out["verdict"] == "mismatch"
    assert [e["name"] for e in out["effects"]] == ["mount_backlash"]
    w = out["effects"][0]["parameters"]["width_m"]
    assert w["value"] == pytest.approx(20e-6, rel=0.2)
    assert w["ci95"][0] <= 20e-6 <= w["ci95"][1], w
    assert {x["subsystem"] for x in out["located"]} == {"transmission"}
    # held-out NRMSE of the load force falls
    assert out["fit"]["after"]["load_force"] < 0.9 * out["fit"]["before"]["load_force"]


@pytest.mark.slow
def test_coulomb_friction_is_found_and_fitted():
    traces, labels = _case(32, ["coulomb_friction"], [300.0])
    d = diagnose(traces, PLANT, CTRL, simulate_fit=False)
    names = [e["name"] for e in d.effects]
    assert names == ["coulomb_friction"]
    fc = d.effects[0]["parameters"]["coulomb_N"]["value"]
    assert fc == pytest.approx(300.0, rel=0.2)
    truth_static = labels["effects"][0]["parameters"]["static_N"]
    static = d.effects[0]["parameters"]["static_N"]["value"]
    assert static is not None and static == pytest.approx(truth_static, rel=0.2)


@pytest.mark.slow
def test_saturation_is_found_with_its_limit():
    traces, labels = _case(33, ["saturation"], [0.4])
    truth = labels["effects"][0]["parameters"]
    d = diagnose(traces, PLANT, CTRL, simulate_fit=False)
    assert [e["name"] for e in d.effects] == ["saturation"]
    found = d.effects[0]["parameters"]
    (name, value), = truth.items()
    assert found[name]["value"] == pytest.approx(value, rel=0.2)


@pytest.mark.slow
def test_negative_control_the_right_model_is_consistent(mount_case):
    traces, labels = mount_case
    right = PLANT.with_(mount_backlash=20e-6)
    d = diagnose(traces, right, CTRL, simulate_fit=False)
    assert d.verdict == "consistent", [e["name"] for e in d.effects]


@pytest.mark.slow
def test_cli_writes_the_contract_and_the_fitted_parameters(tmp_path, mount_case):
    traces, _ = mount_case
    paths = G.write_case(str(tmp_path / "recs"), [t for t in traces if t[0] == "step"])
    out_json = str(tmp_path / "diag.json")
    rc = main(["--json", out_json, "--out", str(tmp_path / "out"), "--quiet", *paths])
    assert rc == 0
    with open(out_json) as fh:
        out = json.load(fh)
    _check_contract(out)
    assert os.path.exists(tmp_path / "out" / "params_fitted.yaml")
    assert any(f.endswith(".png") for f in os.listdir(tmp_path / "out"))
    fitted = plant_parameters_from_file(str(tmp_path / "out" / "params_fitted.yaml"))
    if out["effects"]:
        assert fitted.mount_backlash > 0


def test_cli_unusable_input_is_one_line(tmp_path, capsys):
    rc = main(["--json", str(tmp_path / "x.json"), str(tmp_path / "missing.npz")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error:")
    bad = tmp_path / "bad.yaml"
    bad.write_text("tvc_plant_sim:\n  ros__parameters:\n    no_such_field: 1\n")
    rc = main(["--params", str(bad), "--json", str(tmp_path / "x.json"),
               str(tmp_path / "missing.npz")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no_such_field" in err[0]


def test_cli_help_has_an_example(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "example:" in capsys.readouterr().out
