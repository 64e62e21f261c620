"""The model file describes the rig as built (issue 11 item 2): the new fields survive a
write and a read back, a foreign build sheet loads, and the in-process closed loop runs the
drive's current loop."""

import math

import numpy as np
import pytest

from tvc_common.params_file import CONTROLLER_SECTION, PLANT_SECTION, write_params_file
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.model.closed_loop import simulate
from tvc_estimator.model.paper_params import load_models, paper_params_sections
from tvc_plant_sim.parameters import PlantParameters

#: bench/reference_rig's build sheet (rig.json "controller.build"), in this file's words
REFERENCE_BUILD = dict(period=2.0e-4, current_loop="analog", current_loop_rate=20000.0,
                       integrator="backward_euler", derivative_on="error",
                       derivative_filter_hz=1000.0, derivative_discretisation="backward_euler",
                       dff_discretisation="backward_euler", current_limit=30.0,
                       integrator_rail=200.0)


def test_write_then_read_back(tmp_path):
    plant = PlantParameters(b2_detached=126.6, brace_damping=2.0e3, resolver_bits=14,
                            resolver_noise=9.3e-8, current_noise=0.04, current_resolution=0.0195,
                            current_offset=0.1, current_offset_in_loop=False, load_noise=12.0,
                            load_resolution=1.526, position_noise=2e-6,
                            position_resolution=1.53e-6, voltage_noise=0.05,
                            voltage_resolution=0.0977, hammer_noise=3.0, hammer_resolution=0.61)
    ctrl = ControllerParameters.from_mapping({**paper_controller_values(), **REFERENCE_BUILD})
    path = tmp_path / "rig.yaml"
    write_params_file(str(path), {PLANT_SECTION: plant.to_mapping(),
                                  CONTROLLER_SECTION: ctrl.to_mapping()})
    plant2, ctrl2, _ = load_models(str(path))
    assert plant2 == plant and ctrl2 == ctrl


def test_a_null_derivative_filter_reads_as_none(tmp_path):
    path = tmp_path / "nofilter.yaml"
    write_params_file(str(path), {CONTROLLER_SECTION: {"derivative_filter_hz": None}})
    assert load_models(str(path))[1].derivative_filter_hz == 0.0


def test_the_shipped_file_has_the_build_at_its_defaults():
    ctrl = paper_params_sections()[CONTROLLER_SECTION]
    assert ctrl["integrator"] == "tustin" and ctrl["current_loop"] == "digital"
    plant = paper_params_sections()[PLANT_SECTION]
    assert plant["b2_detached"] == 0.0 and plant["current_offset_in_loop"] is True


STEP = {"kind": "step", "mode": "position", "amplitude": 0.002, "t_start": 0.01}


def _run(**build):
    ctrl = ControllerParameters.from_mapping({**paper_controller_values(), **build})
    return simulate(PlantParameters(), ctrl, Profile.from_spec(STEP), 0.3)


def test_analog_and_fast_digital_current_loops_track_like_todays():
    base = _run()
    for build in (dict(current_loop="analog"), dict(current_loop_rate=20000.0)):
        tr = _run(**build)
        x = np.asarray(tr.signals["actuator_position"])
        v = np.asarray(tr.signals["motor_voltage"])
        assert np.all(np.isfinite(v)) and np.max(np.abs(v)) <= 150.0 + 1e-9
        # the current loop (150 Hz) is far above the 5 Hz position loop: the same step
        # response within 1 % of the step
        assert np.max(np.abs(x - base.signals["actuator_position"])) < 0.01 * 0.002, build
        # and yet a different build: the current differs somewhere
        assert not np.array_equal(tr.signals["motor_current"], base.signals["motor_current"])


def test_analog_current_loop_is_the_continuous_one():
    # in current mode the analog loop follows a current step held from t = 0 as the
    # continuous PI does, ~ 1 - exp(-t k_pi / L) (k_ii / k_pi ~ R / L)
    spec = {"kind": "step", "mode": "current", "amplitude": 1.0, "t_start": 0.0}
    rigid = PlantParameters(rig="rigid", k_b=0.0, hard_stop=math.inf)
    out = {}
    for name, build in (("digital", {}), ("analog", dict(current_loop="analog"))):
        ctrl = ControllerParameters.from_mapping({**paper_controller_values(), **build})
        out[name] = np.asarray(simulate(rigid, ctrl, Profile.from_spec(spec), 0.004)
                               .signals["motor_current"])
    tau = 3.1e-4 / 0.2922            # ~ L / k_pi: the loop's time constant, 1.06 ms
    t = 2.5e-4 * np.arange(len(out["analog"]))
    assert out["analog"][1:] == pytest.approx(1 - np.exp(-t[1:] / tau), rel=0.01)
    # the digital loop at 4 kHz does not (its sampled PI pushes harder in the first samples)
    assert np.max(np.abs(out["digital"][1:] / (1 - np.exp(-t[1:] / tau)) - 1)) > 0.03
