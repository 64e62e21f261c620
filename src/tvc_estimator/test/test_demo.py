"""The main job's stages (tvc_estimator.apps.demo) and what tvc-demo prints of them."""
import os

import numpy as np

from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_estimator.apps import demo
from tvc_estimator.apps.cli import campaign_lines, stage_lines
from tvc_estimator.experiments.campaign import Campaign, EstimationReport
from tvc_estimator.experiments.result import ExperimentResult
from tvc_plant_sim.parameters import PlantParameters


def _param(value, unit, source):
    return {"value": value, "unit": unit, "std": 0.01 * value,
            "ci95": [0.98 * value, 1.02 * value], "source": source}


def _campaign():
    rep = EstimationReport()
    rep.parameters = {
        "b1_plus_b2": _param(35731.8, "N s/m", "friction triangles (Fig. 7)"),
        "coulomb_friction": _param(147.573, "N", "friction triangles, static offset"),
        "b2_load_cell": _param(10514.7, "N s/m", "load cell during constant velocity"),
        "b2": _param(10514.7, "N s/m", "load cell during constant velocity"),
        "b1": _param(25217.1, "N s/m", "b1 = (b1 + b2) - b2"),
        "spring_rate": _param(8.39537e6, "N/m", "braced pendulum, F vs x1 - x2"),
        "spring_rate_eq16": _param(6.79e6, "N/m", "resonance, eq. 16"),
    }
    rep.results = {
        "friction": [ExperimentResult("friction", {}, {}, True, "6 points")],
        "decrement": [ExperimentResult("log_decrement", {}, {}, False, "overdamped: ...")],
        "spring_braced": [ExperimentResult("spring_rate_braced", {}, {}, True, "k = 8.395e+06")],
        "resonance": [ExperimentResult("resonance_from_sweep", {}, {}, True, "resonance")],
    }
    return Campaign(rep, PlantParameters(), PlantParameters(), {})


def test_concealed_estimation_shows_the_linear_model_and_why():
    stage = demo.ConcealedEstimation(bags=["b"] * 9, recording_s=151.4, campaign=_campaign(),
                                     directory="out/estimate", model="out/estimate/params.yaml",
                                     bag_dir="out/bags/estimation")
    lines = stage_lines(stage)
    assert lines[0] == ("estimation on a rig with concealed effects: 9 experiments recorded "
                        "over ROS (151 s), estimated from the paper's model as prior:")
    shown = [ln.split()[0].rstrip(":") for ln in lines[1:]]
    assert shown == ["coulomb_friction", "b2", "b1", "spring_rate", "decrement",
                     "spring_braced"]
    # what the main job printed before it called library functions: tvc-estimate's lines
    # that start with these names (b1_plus_b2, b2_load_cell, spring_rate_eq16 do not)
    keep = ("b1 ", "b2 ", "coulomb_friction", "spring_rate ", "spring_braced", "decrement")
    old = ["  " + ln.strip() for ln in campaign_lines(stage.campaign)
           if ln.strip().startswith(keep)]
    assert lines[1:] == old


def test_concealed_diagnosis_lines():
    contract = {"verdict": "mismatch",
                "effects": [{"name": "mount_backlash", "where": "transmission",
                             "parameters": {"width_m": {"value": 4.948e-6, "unit": "m",
                                                        "ci95": [4.332e-6, 5.564e-6]},
                                            "unfitted": None}}],
                "fit": {"before": {"actuator_position": 0.00299},
                        "after": {"actuator_position": 0.0022}}}
    stage = demo.ConcealedDiagnosis(
        bags=["b"] * 7, recording_s=61.0, model="est/params.yaml", contract=contract,
        diagnostics={"below_fit_gate": []}, json_path="diagnosis.json", directory="diag",
        bag_dir="bags/concealed", hidden=dict(demo.HIDDEN_EFFECTS),
        truth={"b1": 25218.3, "b2": 10507.6})
    lines = stage_lines(stage)
    assert lines[1:4] == [
        "  verdict: mismatch",
        "  effect: mount_backlash at transmission: width_m 4.948e-06 m [4.332e-06, 5.564e-06]",
        "  held-out NRMSE before -> after: actuator_position 0.00299 -> 0.0022"]
    assert lines[-1] == ("  (hidden in the rig: {'coulomb_friction': 150.0, 'mount_backlash': "
                         "5e-06}; its linear part: b1 25218.3, b2 10507.6)")


def test_scenario_stage_in_process(tmp_path):
    ctrl = ControllerParameters.from_mapping(paper_controller_values())
    lin = PlantParameters()
    run = demo.scenario_stage(demo.SCENARIOS[0], lin, lin.with_(**demo.NONLINEAR_EFFECTS),
                              ctrl, str(tmp_path), ros=False)
    assert run.ros is None and stage_lines(run) == []
    assert list(run.peaks) == ["linear", "backlash+friction"]
    assert all(np.isfinite(v) and v > 100.0 for v in run.peaks.values())
    assert run.peaks["linear"] != run.peaks["backlash+friction"]
    assert os.path.getsize(run.plot) > 1000
