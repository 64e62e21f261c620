"""tvc-export: a model file to MATLAB (.mat) and python-control.

The exported systems are read back the way a user reads them (``scipy.io.loadmat`` of the
.mat, the written Python file run for its python-control ``StateSpace``) and their frequency
responses, evaluated by python-control's own ``frequency_response`` and by numpy from the
.mat matrices, are compared per named output and input with the suite's own:
:func:`tvc_plant_sim.linear_model.frequency_response` of the linear plant,
:meth:`ClosedLoop.response` of the closed loop, and the rigid axis's force balance
``q/F = 1/(M s^2 + Fv s)`` written out here.
"""

import dataclasses
import os
import runpy

import control
import numpy as np
import pytest
import scipy.io

from tvc_common.params_file import (
    CONTROLLER_SECTION,
    PLANT_SECTION,
    RIGID_AXIS_SECTION,
    write_params_file,
)
from tvc_controller.parameters import ControllerParameters
from tvc_estimator.apps.export import main as export_main
from tvc_estimator.model.linear_closed_loop import closed_loop
from tvc_estimator.model.paper_params import load_models, paper_controller_values
from tvc_plant_sim.linear_model import frequency_response, linear_plant

ROOT = os.path.dirname(
    os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
PAPER_YAML = os.path.join(ROOT, "src", "tvc_plant_sim", "config", "paper.yaml")
#: a few frequencies around the loop's bandwidth and the spring-mass resonance
FREQS_HZ = np.array([0.3, 3.0, 17.0, 45.0, 110.0, 400.0])
RTOL = 1e-9


def _close(got, want, what):
    """Every element within RTOL of the suite's, relative to the largest of its pair."""
    scale = max(float(np.max(np.abs(want))), 1e-300)
    err = float(np.max(np.abs(got - want))) / scale
    assert err <= RTOL, f"{what}: relative error {err:.3g}"


def _export(tmp_path, model):
    mat, py = tmp_path / "model.mat", tmp_path / "model_cs.py"
    assert export_main([str(model), "--mat", str(mat), "--python-control", str(py)]) == 0
    return scipy.io.loadmat(mat, simplify_cells=True), runpy.run_path(str(py))


def _mat_response(sysmat):
    A, B, C, D = (np.atleast_2d(np.asarray(sysmat[k], dtype=float)) for k in "ABCD")
    B = B.reshape(A.shape[0], -1)
    C = C.reshape(-1, A.shape[0])
    D = D.reshape(C.shape[0], B.shape[1])
    return frequency_response(A, B, C, D, FREQS_HZ)        # (n_freq, n_out, n_in)


def _names(cell):
    return [str(x) for x in np.atleast_1d(cell)]


def _check_system(mat, py, name, own):
    """``own(output, input) -> complex array over FREQS_HZ``: the suite's response."""
    sysmat, ss = mat[name], py[name]
    assert isinstance(ss, control.StateSpace) and ss.isctime()
    outs, ins = _names(sysmat["OutputName"]), _names(sysmat["InputName"])
    assert ss.output_labels == outs and ss.input_labels == ins
    assert _names(sysmat["StateName"]) == ss.state_labels
    H_cs = control.frequency_response(ss, omega=2 * np.pi * FREQS_HZ).complex
    H_mat = _mat_response(sysmat)
    for i, out in enumerate(outs):
        for j, inp in enumerate(ins):
            want = own(out, inp)
            _close(H_cs[i, j, :], want, f"{name} {out}/{inp} python-control")
            _close(H_mat[:, i, j], want, f"{name} {out}/{inp} .mat")


def _check_pendulum_model(tmp_path, path, plant, ctrl):
    mat, py = _export(tmp_path, path)
    lp = linear_plant(plant)
    H = frequency_response(lp.A, lp.B, lp.C, np.zeros((lp.C.shape[0], 2)), FREQS_HZ)
    plant_in = {"motor_voltage": 0, "disturbance_force": 1}
    _check_system(mat, py, "plant",
                  lambda out, inp: H[:, lp.output_index(out), plant_in[inp]])
    cl = closed_loop(plant, ctrl)
    cl_in = {"position_command": 0, "disturbance_force": 1, "feedback_offset": 2}
    _check_system(mat, py, "closed_loop",
                  lambda out, inp: cl.response(FREQS_HZ, out, cl_in[inp]))
    # the parameters, in SI with their units
    pm = mat["parameters"][PLANT_SECTION]
    assert pm["m1"] == plant.m1 and pm["spring_rate"] == plant.spring_rate
    assert mat["units"][PLANT_SECTION]["spring_rate"] == "N/m"
    assert mat["parameters"][CONTROLLER_SECTION]["k_p"] == ctrl.k_p
    assert mat["units"][CONTROLLER_SECTION]["k_p"] == "A/m"
    assert py["PARAMETERS"][PLANT_SECTION]["b2"] == plant.b2
    assert _names(mat["plant"]["OutputUnit"])[lp.output_index("load_force")] == "N"
    return mat, py


def test_the_shipped_paper_model_exports_with_the_suites_responses(tmp_path):
    plant, ctrl, _ = load_models(PAPER_YAML, require_plant=True)
    mat, py = _check_pendulum_model(tmp_path, PAPER_YAML, plant, ctrl)
    assert _names(mat["closed_loop"]["StateName"])[-4:] == [
        "pid_integral", "pid_derivative_filter", "dff_filter", "current_integral"]
    assert _names(mat["systems"]) == ["plant", "closed_loop"]


def test_an_estimated_model_with_more_bodies_and_another_controller(tmp_path):
    # what tvc-estimate / tvc-diagnose write: the plant's full mapping and the controller's;
    # here with the gear mesh and a structural mode (two more bodies), braced, DFF off,
    # pendulum feedback, so a wrong state or output order cannot pass
    paper_plant, _, _ = load_models(PAPER_YAML, require_plant=True)
    plant = dataclasses.replace(paper_plant, m1=2300.0, b1=24000.0, spring_rate=8.1e6,
                                spring_damping=150.0, gravity_spring=True, gear_backlash=2e-5,
                                mode_frequency=85.0, attachment="braced")
    ctrl = ControllerParameters.from_mapping({**paper_controller_values(),
                                              "dff_enabled": False,
                                              "position_feedback": "pendulum",
                                              "derivative_on": "error"})
    path = tmp_path / "params_fitted.yaml"
    write_params_file(str(path), {PLANT_SECTION: plant.to_mapping(),
                                  CONTROLLER_SECTION: ctrl.to_mapping()})
    mat, _ = _check_pendulum_model(tmp_path, path, plant, ctrl)
    assert _names(mat["plant"]["StateName"])[:4] == [
        "motor_position", "motor_velocity", "screw_position", "screw_velocity"]


def test_a_rigid_axis_model_exports_its_force_balance(tmp_path):
    M, Fv = 95.1163, 203.3735
    path = tmp_path / "viscous.yaml"
    write_params_file(str(path), {RIGID_AXIS_SECTION: {"M": M, "Fv": Fv, "Fc": 20.4,
                                                       "offset": -3.17}})
    mat, py = _export(tmp_path, path)
    s = 2j * np.pi * FREQS_HZ
    own = {"actuator_position": 1.0 / (M * s**2 + Fv * s),
           "actuator_velocity": s / (M * s**2 + Fv * s)}
    _check_system(mat, py, "rigid_axis", lambda out, inp: own[out])
    assert mat["parameters"][RIGID_AXIS_SECTION]["Fc"] == 20.4
    assert mat["units"][RIGID_AXIS_SECTION]["Fv"] == "N s/m"
    assert _names(mat["systems"]) == ["rigid_axis"]


def test_not_a_model_file_is_one_line(tmp_path, capsys):
    design = os.path.join(ROOT, "src", "tvc_plant_sim", "config", "rig_design.yaml")
    other = tmp_path / "recorder.yaml"
    write_params_file(str(other), {"tvc_recorder": {"bag": "x"}})
    for path, words in ((design, "no ros__parameters"),
                        (str(other), "no tvc_plant_sim or tvc_rigid_axis section"),
                        (str(tmp_path / "none.yaml"), "cannot read")):
        out = tmp_path / "x.mat"
        assert export_main([path, "--mat", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0] and path in err[0]
        assert not out.exists()


@pytest.mark.parametrize("flag", ["--mat", "--python-control"])
def test_an_output_that_is_a_directory_is_one_line(tmp_path, capsys, flag):
    assert export_main([PAPER_YAML, flag, str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_an_unwritable_output_leaves_both_outputs_as_they_were(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("not a directory")
    mat = tmp_path / "model.mat"
    mat.write_bytes(b"previous export")
    bad = afile / "model.py"
    assert export_main([PAPER_YAML, "--mat", str(mat), "--python-control", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "nothing was written" in err[0]
    assert mat.read_bytes() == b"previous export"
    assert sorted(os.listdir(tmp_path)) == ["afile", "model.mat"]      # no temporary left
