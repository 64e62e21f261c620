"""Each sensor's chain from the model file (issue 11, item 4): where the logged voltage is
measured (``voltage_measured``: the controller's command, or after the drive's clip and
delay, ``voltage_delay`` later) and a resolver channel logged late (``resolver_log_delay``),
in the in-process closed loop, the diagnosis and the validation; and the diagnosis's
candidate for a late resolver channel (``time_delay`` at ``actuator_position``).

Recordings come from the plant core through the generator's sensor imperfections (the
model file is the rig's except where a test says the file is wrong); every expected value
is computed here from the recordings themselves (a clip, a shift), not taken from the code
under test.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from tvc_common.errors import InvalidParameter
from tvc_common.params_file import PLANT_SECTION, write_params_file
from tvc_controller.profiles import Profile
from tvc_estimator.diagnosis import generator as G
from tvc_estimator.diagnosis.report import diagnose
from tvc_estimator.diagnosis.validate import ValidationModel, validate_pendulum
from tvc_estimator.experiments.campaign import updated_model
from tvc_estimator.model.closed_loop import PURE_PYTHON_ENV, simulate
from tvc_estimator.model.paper_params import load_models
from tvc_plant_sim.parameters import PlantParameters

PLANT, CTRL = G.model_parameters()
LIMIT = 40.0                  # V: the drive's clip, below the fast sine's ~56 V demand
DELAY_PERIODS = 4             # the logged voltage's delay after the drive [control periods]
FAST_SINE = next(e for e in G.SUITE if e.name == "fast_sine")
#: what the voltage-chain tests record: the fast sine and the large step, into the clip
CLIP_SUITE = tuple(e for e in G.SUITE if e.name in ("fast_sine", "step"))


def _run(plant, exp=FAST_SINE):
    return simulate(plant, CTRL, Profile.from_spec(exp.profile), exp.duration)


# ------------------------------------------------------------------------------------------
# the model file
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("changes,says", [
    ({"voltage_measured": "after_clip"},
     "voltage_measured='after_clip': must be one of commanded, after_drive "
     "(did you mean 'after_drive'?)"),
    ({"voltage_delay": 1e-3},
     "voltage_delay=0.001: a delay of the voltage measured after the drive; set "
     "voltage_measured: after_drive, or the delay to 0"),
    ({"resolver_log_delay": -1e-3}, "resolver_log_delay=-0.001: must be >= 0 (SI units)"),
])
def test_a_bad_sensor_chain_is_refused_in_one_line_naming_the_file(tmp_path, changes, says):
    path = tmp_path / "rig.yaml"
    write_params_file(str(path), {PLANT_SECTION: changes})
    with pytest.raises(InvalidParameter) as exc:
        load_models(str(path))
    assert str(exc.value) == f"{path}: {says}"


def test_the_chain_survives_tvc_estimate_and_a_read_back(tmp_path):
    prior = PlantParameters(voltage_measured="after_drive", voltage_delay=5e-4,
                            resolver_log_delay=1e-3)
    rep = SimpleNamespace(results={}, parameters={"m1": {"value": 2500.0},
                                                  "b1": {"value": 20000.0}})
    est = updated_model(prior, rep)          # what tvc-estimate writes as params.yaml
    assert (est.m1, est.b1) == (2500.0, 20000.0)
    path = tmp_path / "params.yaml"
    write_params_file(str(path), {PLANT_SECTION: est.to_mapping()})
    back = load_models(str(path))[0]
    assert (back.voltage_measured, back.voltage_delay, back.resolver_log_delay) == \
        ("after_drive", 5e-4, 1e-3)


# ------------------------------------------------------------------------------------------
# the in-process closed loop logs each channel as the file says
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("pure", ["0", "1"])
def test_the_loop_logs_the_voltage_after_the_drive_and_the_resolver_late(monkeypatch, pure):
    monkeypatch.setenv(PURE_PYTHON_ENV, pure)
    rig = PLANT.with_(voltage_limit=LIMIT)
    T = CTRL.period
    cmd = _run(rig)
    late = _run(rig.with_(voltage_measured="after_drive", voltage_delay=DELAY_PERIODS * T,
                          resolver_log_delay=6 * T))
    # the loop itself is the same run: only the logged channels differ
    for name in ("motor_current", "load_force", "pendulum_position", "current_command"):
        np.testing.assert_array_equal(late[name], cmd[name])
    v = cmd["motor_voltage"]
    assert np.max(np.abs(v)) > 1.5 * LIMIT           # the command goes far past the clip
    after = np.clip(v, -LIMIT, LIMIT)                 # the drive's output for it
    k = DELAY_PERIODS
    np.testing.assert_allclose(late["motor_voltage"][k:-1], after[:-k - 1], atol=1e-9)
    assert np.all(late["motor_voltage"][:k] == after[0])
    np.testing.assert_array_equal(late["actuator_position"][6:], cmd["actuator_position"][:-6])


def test_validation_compares_the_logged_voltage_with_the_files_channel():
    rig = PLANT.with_(voltage_limit=LIMIT, voltage_measured="after_drive")
    tr = _run(rig)
    tr.description = FAST_SINE.describe()

    def nrmse(model):
        fit = validate_pendulum(ValidationModel("m.yaml", model, CTRL), tr, "fast_sine")
        return fit.signals["motor_voltage"].nrmse

    assert nrmse(rig) < 1e-6
    assert nrmse(rig.with_(voltage_measured="commanded")) > 0.5


# ------------------------------------------------------------------------------------------
# the diagnosis reads the logged voltage where the file says it is measured
# ------------------------------------------------------------------------------------------

def _clip_case(delay_periods: int = 0):
    chain = {"voltage_limit": LIMIT, "voltage_measured": "after_drive",
             "voltage_delay": delay_periods * CTRL.period}
    traces, _ = G.make_case(5, [], [], suite=CLIP_SUITE, sensors={**G.SENSORS, **chain})
    return traces, chain


@pytest.mark.slow
def test_a_voltage_logged_after_the_clip_is_consistent_with_the_file_that_says_so():
    for delay in (0, DELAY_PERIODS):
        traces, chain = _clip_case(delay)
        d = diagnose(traces, PLANT.with_(**chain), CTRL)
        assert d.verdict == "consistent", (delay, d.effects)
        assert d.effects == [] and d.diagnostics["below_fit_gate"] == []
        # the voltage channel was compared, and the file's chain reproduces it exactly
        rows = [r for r in d.diagnostics["relations_after"] if r["subsystem"] == "sensors"]
        assert {r["bag"] for r in rows} == {"fast_sine", "step"}
        assert all(r["rms"] < 1e-6 for r in rows), rows


@pytest.mark.slow
def test_a_file_saying_commanded_is_told_where_the_voltage_departs_at_the_clip():
    traces, chain = _clip_case()
    wrong = PLANT.with_(voltage_limit=LIMIT)           # says nothing: commanded
    d = diagnose(traces, wrong, CTRL, simulate_fit=False)
    assert [(e["name"], e["where"]) for e in d.effects] == [("unexplained", "sensors")], \
        d.effects
    assert d.located
    by_name = dict(traces)
    for w in d.located:
        assert (w.subsystem, w.signal, w.regime) == ("sensors", "motor_voltage", "near_limits")
        tr = by_name[w.bag]
        inside = (tr.t >= w.t_start) & (tr.t <= w.t_end)
        # every located window holds samples the drive clipped
        assert np.max(np.abs(tr["motor_voltage"][inside])) >= LIMIT - 1e-9, w
    # and every run the drive clipped is located
    clipped = {n for n, tr in traces if np.max(np.abs(tr["motor_voltage"])) >= LIMIT - 1e-9}
    assert {w.bag for w in d.located} == clipped


# ------------------------------------------------------------------------------------------
# a resolver channel logged late: the time_delay candidate at actuator_position
# ------------------------------------------------------------------------------------------

LATE = 6 * CTRL.period          # 1.5 ms


@pytest.mark.slow
def test_a_late_resolver_channel_is_found_with_its_delay():
    traces, _ = G.make_case(11, [], [], suite=G.CI_SUITE,
                            sensors={**G.SENSORS, "resolver_log_delay": LATE})
    d = diagnose(traces, PLANT, CTRL)
    assert [(e["name"], e["where"]) for e in d.effects] == [("time_delay", "actuator_position")], \
        d.effects
    got = d.effects[0]["parameters"]["delay_s"]
    assert got["value"] == pytest.approx(LATE, rel=0.2)
    lo, hi = got["ci95"]
    assert lo <= LATE <= hi
    assert d.plant_after.resolver_log_delay == pytest.approx(got["value"])
    assert d.fit["after"]["actuator_position"] < 0.2 * d.fit["before"]["actuator_position"]


@pytest.mark.slow
def test_a_null_gets_no_delay_on_its_resolver():
    traces, _ = G.make_case(11, [], [], suite=G.CI_SUITE)
    d = diagnose(traces, PLANT, CTRL)
    assert d.verdict == "consistent", d.effects
    trial = [t for t in d.selection.trials if t.candidate.key == "time_delay:actuator_position"]
    assert trial and not any(t.passed for t in trial)
    assert math.isfinite(trial[0].stat)
