"""The controller's build options (issue 11 item 2): each option's law against a value
computed by hand from its difference equation, and the validation of the new fields."""

import math

import numpy as np
import pytest

from tvc_controller.controller import Controller, ControllerInputs, Mode, Setpoint
from tvc_controller.laws import PID, AnalogPICurrent, DFFFilter, PICurrent
from tvc_controller.parameters import (
    ControllerParameters,
    InvalidParameter,
    paper_controller_values,
)

E = [1.0, 2.0, -1.0, 0.5]      # a known error sequence
KI, T = 2.0, 0.1


def _integral(method):
    pid = PID(0.0, KI, 0.0, T, derivative_filter_hz=0.0, derivative_on="error",
              integrator=method)
    return [pid.step(e, 0.0) for e in E]


def test_backward_euler_integrator_by_hand():
    # I_k = I_{k-1} + k_i T e_k: 0.2, 0.2 + 0.4, 0.6 - 0.2, 0.4 + 0.1
    assert _integral("backward_euler") == pytest.approx([0.2, 0.6, 0.4, 0.5], abs=1e-15)


def test_forward_euler_integrator_by_hand():
    # I_k = I_{k-1} + k_i T e_{k-1}, e_{-1} = 0
    assert _integral("forward_euler") == pytest.approx([0.0, 0.2, 0.6, 0.4], abs=1e-15)


def test_tustin_integrator_is_the_default_and_by_hand():
    # I_k = I_{k-1} + k_i T (e_k + e_{k-1}) / 2
    assert _integral("tustin") == pytest.approx([0.1, 0.4, 0.5, 0.45], abs=1e-15)
    default = PID(0.0, KI, 0.0, T, derivative_filter_hz=0.0, derivative_on="error")
    assert [default.step(e, 0.0) for e in E] == _integral("tustin")


def test_unfiltered_derivative_is_the_backward_difference():
    for none in (0.0, None):
        pid = PID(0.0, 0.0, 3.0, T, derivative_filter_hz=none, derivative_on="error")
        out = [pid.step(e, 0.0) for e in E]
        prev = [0.0] + E[:-1]
        assert out == pytest.approx([3.0 * (e - p) / T for e, p in zip(E, prev)], abs=1e-12)


def test_backward_euler_derivative_filter_by_hand():
    k_d, f, T_ = 3.0, 50.0, 1e-3
    tau = 1.0 / (2 * math.pi * f)
    pid = PID(0.0, 0.0, k_d, T_, derivative_filter_hz=f, derivative_on="error",
              derivative_discretisation="backward_euler")
    d, prev = 0.0, 0.0
    for e in E:
        d = (tau * d + k_d * (e - prev)) / (tau + T_)      # k_d s / (tau s + 1), s = (1-q)/T
        prev = e
        assert pid.step(e, 0.0) == pytest.approx(d, rel=1e-12)


def test_dff_euler_forms_by_hand():
    k_f, p_f, T_ = 0.2, 1633.0, 2e-4
    forces = [0.0, 100.0, 250.0, 250.0, -50.0]
    be = DFFFilter(k_f, p_f, T_, discretisation="backward_euler")
    fe = DFFFilter(k_f, p_f, T_, discretisation="forward_euler")
    y_b = y_f = 0.0
    prev = 0.0
    for F in forces:
        y_b = (y_b + k_f * (F - prev)) / (1.0 + p_f * T_)
        y_f = y_f * (1.0 - p_f * T_) + k_f * (F - prev)
        prev = F
        assert be.step(F) == pytest.approx(y_b, rel=1e-12, abs=1e-15)
        assert fe.step(F) == pytest.approx(y_f, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("method", ["backward_euler", "forward_euler", "tustin"])
@pytest.mark.parametrize("form", ["highpass", "lowpass"])
def test_dff_discretisations_approach_the_continuous_filter(method, form):
    # at 5 Hz, fs = 20 kHz every discretisation is within 1 % of G_f(j w)
    k_f, p_f, T_ = 0.2, 1633.0, 5e-5
    w = 2 * math.pi * 5.0
    g = k_f * (1j * w if form == "highpass" else p_f) / (1j * w + p_f)
    h = DFFFilter(k_f, p_f, T_, form=form, discretisation=method).frequency_response([5.0])[0]
    assert abs(h - g) < 0.01 * abs(g)


def test_pi_current_integrator_and_rail():
    pi = PICurrent(0.0, 10.0, 0.1, voltage_limit=100.0, integrator="backward_euler",
                   integrator_rail=2.5)
    out = [pi.step(e, 0.0) for e in (1.0, 1.0, 1.0, 1.0)]
    assert out == pytest.approx([1.0, 2.0, 2.5, 2.5])   # k_ii T e per step, held at the rail
    num, den = PICurrent(0.3, 10.0, 0.1, 100.0, integrator="forward_euler").transfer_function()
    assert list(num) == pytest.approx([0.3, -0.3 + 1.0]) and list(den) == [1.0, -1.0]


def test_analog_law_closed_loop_matrices():
    law = AnalogPICurrent(0.3, 358.0, 150.0)
    R, L = 0.38, 3.1e-4
    A = np.array([[-R / L]])
    B = np.array([[1.0 / L, 0.0]])
    A_c, B_c = law.closed_loop_matrices(A, B, 0)
    # dI/dt = (k_pi (Ic - I) + x_i - R I) / L, dx_i/dt = k_ii (Ic - I)
    assert A_c == pytest.approx(np.array([[-(R + 0.3) / L, 1.0 / L], [-358.0, 0.0]]))
    assert B_c[:, 0] == pytest.approx([0.3 / L, 358.0])


def params(**changes):
    return ControllerParameters.from_mapping({**paper_controller_values(), **changes})


def test_the_reference_rigs_build_sheet_is_expressible():
    # bench/reference_rig's rig.json "build" (loop_rate 5000, analog current loop at 20 kHz,
    # backward Euler integrator and DFF, derivative on the error filtered at 1000 Hz, 200 V rail)
    p = params(period=1.0 / 5000.0, current_loop="analog", current_loop_rate=20000.0,
               integrator="backward_euler", derivative_on="error", derivative_filter_hz=1000.0,
               derivative_discretisation="backward_euler", dff_discretisation="backward_euler",
               current_limit=30.0, integrator_rail=200.0)
    assert p.current_loop_in_drive
    drive = Controller(p).make_drive()
    assert isinstance(drive, AnalogPICurrent) and drive.integrator_rail == 200.0
    assert drive.substeps(p.period) == 4


def test_defaults_are_todays_build():
    p = params()
    assert (p.integrator, p.derivative_discretisation, p.dff_discretisation, p.current_loop,
            p.current_loop_rate, p.integrator_rail) == ("tustin",) * 3 + ("digital", 0.0, 0.0)
    assert not p.current_loop_in_drive and Controller(p).make_drive() is None
    assert not params(current_loop_rate=4000.0).current_loop_in_drive   # = the control rate


@pytest.mark.parametrize("changes,name", [
    (dict(integrator="trapezoid"), "integrator"),
    (dict(dff_discretisation="zoh"), "dff_discretisation"),
    (dict(current_loop="hybrid"), "current_loop"),
    (dict(current_loop_rate=6000.0), "current_loop_rate"),
    (dict(current_loop_rate=-1.0), "current_loop_rate"),
    (dict(integrator_rail=-5.0), "integrator_rail"),
    (dict(derivative_filter_hz=1500.0), "derivative_filter_hz"),                  # tustin
    (dict(derivative_filter_hz=700.0, derivative_discretisation="forward_euler"),
     "derivative_filter_hz"),
])
def test_invalid_build_is_one_line_naming_the_field(changes, name):
    with pytest.raises(InvalidParameter) as info:
        params(**changes)
    assert info.value.name == name and "\n" not in str(info.value)
    assert str(info.value).startswith(name)


def test_filter_bounds_follow_the_discretisation():
    assert params(derivative_filter_hz=1500.0,
                  derivative_discretisation="backward_euler").derivative_filter_hz == 1500.0
    assert params(derivative_filter_hz=None).derivative_filter_hz == 0.0
    assert params(derivative_filter_hz=0).derivative_filter_hz == 0.0


def test_controller_hands_the_current_command_to_the_drive():
    p = params(current_loop="analog")
    c = Controller(p)
    out = c.step(ControllerInputs(actuator_position=0.0, motor_current=math.nan),
                 Setpoint(mode=Mode.POSITION, position=0.001))
    assert out.drive and math.isnan(out.voltage) and out.current_command != 0.0
    assert out.fault == ""          # the drive senses the current itself
    off = c.step(ControllerInputs(0.0, 0.0), Setpoint(mode=Mode.OFF))
    assert not off.drive and off.voltage == 0.0
    fast = Controller(params(current_loop_rate=20000.0)).make_drive()
    assert isinstance(fast, PICurrent) and fast.period == pytest.approx(5e-5)
