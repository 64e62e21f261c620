"""Small shifts of the linear parameters are re-estimated, not reported as missing physics
(issue 11, item 5). The recordings come from the suite's own plant (a regression check; the
independent reference rig's benchmark is the proof)."""

from __future__ import annotations

import pytest

from tvc_estimator.diagnosis import generator as G
from tvc_estimator.diagnosis.report import diagnose, final_linear_parameters
from tvc_plant_sim.parameters import PlantParameters

#: the model given to the diagnosis, relative to the rig that made the recordings
OFF = {"b1": 1.05, "spring_rate": 0.96, "b2": 1.04}


@pytest.fixture(scope="module")
def shifted_model_diagnosis():
    plant, ctrl = G.model_parameters()
    traces, _ = G.make_case(11, [], [], suite=G.CI_SUITE)
    model = plant.with_(**{k: getattr(plant, k) * f for k, f in OFF.items()})
    return plant, diagnose(traces, model, ctrl)


@pytest.mark.slow
def test_a_model_a_few_percent_off_is_corrected_not_called_a_mismatch(shifted_model_diagnosis):
    truth, d = shifted_model_diagnosis
    assert d.verdict == "consistent", [(e["name"], e["where"]) for e in d.effects]
    up = d.contract()["fit"]["updated_parameters"]
    for name in ("b1", "spring_rate"):
        u = up[name]
        assert u["shifted"], u
        assert u["from"] == pytest.approx(getattr(truth, name) * OFF[name])
        assert u["ci95"][0] <= getattr(truth, name) <= u["ci95"][1], (name, u)
        assert u["to"] == pytest.approx(getattr(truth, name), rel=0.01)
    # the corrected model is the one written out, and it fits the held-out data better
    assert d.plant_after.spring_rate == pytest.approx(truth.spring_rate, rel=0.01)
    fit = d.contract()["fit"]
    assert fit["after"]["load_force"] < 0.9 * fit["before"]["load_force"]


@pytest.mark.slow
def test_a_right_model_is_left_as_it_is():
    plant, ctrl = G.model_parameters()
    traces, _ = G.make_case(12, [], [], suite=G.CI_SUITE)
    d = diagnose(traces, plant, ctrl)
    up = d.contract()["fit"]["updated_parameters"]
    assert up and not any(u["shifted"] for u in up.values()), up
    assert d.plant_after.b1 == plant.b1 and d.plant_after.spring_rate == plant.spring_rate


def test_a_parameter_refit_with_a_kept_effect_reports_the_joint_fit():
    """The linear update runs before any effect is looked for, so it can take up an effect
    that acts like a linear term (b1 -> 47166 N s/m where 611 N of Coulomb friction was
    concealed, on a reference-rig case whose b1 is 24472 N s/m); the joint fit with the
    kept effect puts it back (26107). ``updated_parameters`` reports what the final model
    holds, the joint interval, ``shifted`` against the model as given, and the effect."""
    update = {"b1": {"from": 25218.0, "to": 47166.0, "estimate": 47166.0, "unit": "N s/m",
                     "ci95": [45101.0, 49231.0], "shifted": True},
              "spring_rate": {"from": 8.406e6, "to": 8.277e6, "estimate": 8.277e6,
                              "unit": "N/m", "ci95": [8.18e6, 8.37e6], "shifted": True}}
    final = PlantParameters().with_(b1=26107.0, spring_rate=8.277e6)
    refit = {"b1": {"from": 47166.0, "to": 26107.0, "ci95": [24000.0, 28000.0]}}
    got = final_linear_parameters(update, final, refit, {"b1": ["coulomb_friction"]})
    assert got["b1"] == {"from": 25218.0, "to": 26107.0, "estimate": 26107.0,
                         "unit": "N s/m", "ci95": [24000.0, 28000.0], "shifted": False,
                         "refit_with": ["coulomb_friction"]}
    assert got["spring_rate"] == update["spring_rate"]       # not re-fitted: as updated
    # the joint interval excluding the model's value: shifted
    refit["b1"]["ci95"] = [26000.0, 26200.0]
    assert final_linear_parameters(update, final, refit, {})["b1"]["shifted"] is True
    assert update["b1"]["to"] == 47166.0                      # the input is not changed
