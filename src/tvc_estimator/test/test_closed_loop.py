"""The closed loop: continuous design, sampled-data prediction, and the in-process simulation."""

import numpy as np
import pytest

from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.model import linear_closed_loop as lcl
from tvc_estimator.model.closed_loop import simulate
from tvc_estimator.model.report import stepped_sine
from tvc_plant_sim.linear_model import frequency_response, linear_plant
from tvc_plant_sim.parameters import PlantParameters

P = PlantParameters()
C = ControllerParameters.from_mapping(paper_controller_values())


def test_loop_transfer_matches_hand_product():
    """L = PID * (closed current loop) * plant, built from the laws' formulas by hand."""
    f = np.array([1.0, 4.0, 27.0])
    s = 2j * np.pi * f
    lp = linear_plant(P)
    H = frequency_response(lp.A, lp.B, lp.C, np.zeros((lp.C.shape[0], 2)), f)
    x1_V = H[:, lp.output_index("actuator_position"), 0]
    I_V = H[:, lp.output_index("motor_current"), 0]
    tau = 1 / (2 * np.pi * C.derivative_filter_hz)
    pid = C.k_p + C.k_i / s + C.k_d * s / (tau * s + 1)
    pi = C.k_pi + C.k_ii / s
    L_hand = pid * pi / (1 + pi * I_V) * x1_V
    np.testing.assert_allclose(lcl.loop_transfer(P, C, f), L_hand, rtol=1e-9)


def test_paper_design_figures():
    f = np.logspace(-1, 2.3, 800)
    cl = lcl.closed_loop(P, C, dff=False)
    assert np.max(cl.poles().real) < 0
    bw = lcl.bandwidth_3db(f, cl.response(f, "pendulum_position"))
    assert 4.5 < bw < 5.5            # the paper's 5 Hz design
    m = lcl.margins(f, lcl.loop_transfer(P, C, f, dff=False))
    assert 60 < m["phase_margin_deg"] < 90


def test_sampled_prediction_is_what_the_simulation_does():
    freqs = [3.0, 27.0]
    sim = stepped_sine(P, C, freqs, dff=True, outputs=("pendulum_position", "load_force"))
    for name in ("pendulum_position", "load_force"):
        H_pred = lcl.sampled_response(P, C, freqs, name, dff=True)
        np.testing.assert_allclose(np.asarray(sim[name]), H_pred, rtol=2e-4)


def test_negative_control_perturbed_plant_breaks_the_agreement():
    freqs = [27.0]
    sim = stepped_sine(P.with_(spring_rate=1.05 * P.spring_rate), C, freqs, dff=False,
                       outputs=("pendulum_position",))
    H_pred = lcl.sampled_response(P, C, freqs, "pendulum_position", dff=False)
    assert abs(sim["pendulum_position"][0] / H_pred[0] - 1) > 1e-2


def test_dff_cuts_the_resonance_and_keeps_the_bandwidth():
    f = np.logspace(0, 2, 600)
    H_off = lcl.closed_loop(P, C, dff=False).response(f, "pendulum_position")
    H_on = lcl.closed_loop(P, C, dff=True).response(f, "pendulum_position")
    i = np.argmax(np.abs(H_off) * (f > 10))
    assert 20 * np.log10(abs(H_off[i]) / abs(H_on[i])) > 10
    assert abs(lcl.bandwidth_3db(f, H_on) - lcl.bandwidth_3db(f, H_off)) < 0.5
    # static stiffness unchanged: the high-pass has no DC gain
    dc = [1e-4]
    ratio = (lcl.closed_loop(P, C, dff=True).response(dc, "pendulum_position")[0]
             / lcl.closed_loop(P, C, dff=False).response(dc, "pendulum_position")[0])
    assert abs(ratio - 1) < 1e-3


def test_lowpass_dff_is_refuted_by_the_model():
    """The other DFF form feeds back static force: with the paper's gains the loop goes
    unstable."""
    c = ControllerParameters.from_mapping({**paper_controller_values(), "dff_form": "lowpass"})
    assert np.max(lcl.closed_loop(P, c, dff=True).poles().real) > 0


def test_simulation_is_deterministic_for_a_seed():
    noisy = P.with_(current_noise=0.15, load_noise=40.0, resolver_bits=12, seed=7)
    prof = Profile.from_spec({"kind": "step", "mode": "position", "amplitude": 1e-3})
    a = simulate(noisy, C, prof, 0.05)
    b = simulate(noisy, C, prof, 0.05)
    c = simulate(noisy.with_(seed=8), C, prof, 0.05)
    np.testing.assert_array_equal(a["motor_current"], b["motor_current"])
    assert not np.array_equal(a["motor_current"], c["motor_current"])


def test_step_response_settles_at_the_command():
    prof = Profile.from_spec({"kind": "step", "mode": "position", "amplitude": 2.54e-3})
    tr = simulate(P, C, prof, 2.0)
    assert tr["actuator_position"][-1] == pytest.approx(2.54e-3, rel=2e-3)
    assert np.max(np.abs(tr["motor_current"])) <= C.current_limit + 1e-9
