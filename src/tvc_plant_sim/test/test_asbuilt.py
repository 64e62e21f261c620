"""The rig as built (issue 11 item 2): the drive's current loop integrated by the plant against
the continuous solutions, the detached damping, the brace damping, and each sensor's
datasheet on its published channel."""

import math

import numpy as np
import pytest

from tvc_common.errors import InvalidParameter
from tvc_controller.laws import AnalogPICurrent, PICurrent
from tvc_plant_sim.parameters import SENSOR_FIELDS, PlantParameters
from tvc_plant_sim.simulator import PlantSimulator
from tvc_plant_sim.structure import build_structure

P = PlantParameters()
K_PI, K_II = 0.2922, 358.14
T = 2.5e-4


def _electrical_only():
    # rigid rig, no back-emf: L dI/dt = V - R I alone, whatever the mechanics do
    return P.with_(rig="rigid", k_b=0.0, hard_stop=math.inf)


def _pi_step_response(t, R, L, k_pi, k_ii):
    """I(t) / I_c for a step of I_c through the continuous PI around L s + R:
    (k_pi s + k_ii) / (L s^2 + (R + k_pi) s + k_ii), by residues."""
    p1, p2 = np.roots([L, R + k_pi, k_ii])
    y = k_ii / (L * p1 * p2) + sum(
        (k_pi * p + k_ii) / (L * p * (p - q)) * np.exp(p * t) for p, q in ((p1, p2), (p2, p1)))
    return np.real(y)


@pytest.mark.parametrize("k_ii", [K_II, 5000.0])   # near pole-zero cancellation, and not
def test_analog_current_loop_step_matches_the_continuous_solution(k_ii):
    p = _electrical_only()
    sim = PlantSimulator(p, T)
    drive = AnalogPICurrent(K_PI, k_ii, voltage_limit=150.0)
    ic = 0.5
    got = [sim.step_drive(ic, drive).motor_current for _ in range(40)]
    t = T * np.arange(1, 41)
    want = ic * _pi_step_response(t, p.R, p.L, K_PI, k_ii)
    assert np.max(np.abs(np.array(got) - want)) < 1e-9 * ic
    assert got[-1] == pytest.approx(ic, rel=1e-3)       # the integrator removes the error


def test_analog_loop_clamped_follows_the_rl_charge_curve():
    # 30 A asked, 5 V available: V stays at 5 V (k_pi (30 - I) > 5 until I > 12.9 A) and the
    # integrator is frozen, so I = (5 / R)(1 - exp(-R t / L)) exactly
    p = _electrical_only()
    sim = PlantSimulator(p, T)
    drive = AnalogPICurrent(K_PI, K_II, voltage_limit=5.0)
    got = [sim.step_drive(30.0, drive).motor_current for _ in range(8)]
    t = T * np.arange(1, 9)
    assert np.array(got) == pytest.approx(5.0 / p.R * (1 - np.exp(-p.R / p.L * t)), rel=1e-9)
    assert drive.integral == 0.0
    assert sim.last.motor_voltage == pytest.approx(5.0)


def test_digital_drive_at_its_own_rate_by_hand():
    # a 20 kHz PI in the drive under a 4 kHz controller: the RL circuit's exact hold by hand
    p = _electrical_only()
    sim = PlantSimulator(p, T)
    Tc = T / 5
    drive = PICurrent(K_PI, K_II, Tc, voltage_limit=150.0)
    ref = PICurrent(K_PI, K_II, Tc, voltage_limit=150.0)
    a = math.exp(-p.R / p.L * Tc)
    current = 0.0
    for _ in range(6):
        got = sim.step_drive(1.0, drive).motor_current
        for _ in range(5):
            v = ref.step(1.0, current)
            current = a * current + (1 - a) / p.R * v
        assert got == pytest.approx(current, rel=1e-9, abs=1e-12)


def test_drive_period_must_divide_the_control_period():
    sim = PlantSimulator(_electrical_only(), T)
    with pytest.raises(ValueError, match="drive period"):
        sim.step_drive(1.0, PICurrent(K_PI, K_II, T / 2.5, 150.0))


def _free_swing(p, n=400):
    """x2 of a free swing from x2 = 1 cm at rest, actuator detached, 0 V."""
    sim = PlantSimulator(p, T)
    s = sim.structure
    x0 = np.zeros(s.n_states)
    x0[2 * s.pendulum_body] = 0.01
    sim.reset(x0)
    return np.array([sim.step(0.0).pendulum_position for _ in range(n)])


def _damped(t, m, b, k, x0=0.01):
    """m x'' + b x' + k x = 0 from x0 at rest: x0 (r2 e^{r1 t} - r1 e^{r2 t}) / (r2 - r1),
    r1, r2 the roots of m s^2 + b s + k (under- or over-damped)."""
    r1, r2 = np.roots([m, b, k]).astype(complex)
    return np.real(x0 * (r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r2 - r1))


def test_a_detached_run_uses_b2_detached():
    p = P.with_(attachment="detached", gravity_spring=True, b2_detached=400.0)
    t = T * np.arange(1, 401)
    x = _free_swing(p)
    # decay rate b2_detached / (2 m2), eq. (13): far slower than the attached b2's
    assert x == pytest.approx(_damped(t, p.m2, 400.0, p.k2), abs=1e-9)
    assert build_structure(p).bodies[1].damping == 400.0
    # without it (0) the detached pendulum keeps b2, as it always did
    q = P.with_(attachment="detached", gravity_spring=True)
    assert _free_swing(q) == pytest.approx(_damped(t, q.m2, q.b2, q.k2), abs=1e-9)
    # attached and braced ignore it
    assert build_structure(p.with_(attachment="attached")).bodies[1].damping == p.b2


def test_brace_damping_acts_only_braced():
    p = P.with_(brace_damping=3000.0)
    assert build_structure(p.with_(attachment="braced")).bodies[1].damping == p.b2 + 3000.0
    assert build_structure(p).bodies[1].damping == p.b2


def _one_measurement(**sensors):
    sim = PlantSimulator(P.with_(**sensors), T)
    s = sim.structure
    x = np.zeros(s.n_states)
    x[0], x[2], x[s.current_index] = 1.234e-3, 2.345e-3, 1.234
    sim.reset(x)
    return sim, sim.last


def test_offsets_and_resolutions_on_each_channel():
    sim, m = _one_measurement(
        current_offset=0.3, current_resolution=0.1, resolver_offset=1e-4, resolver_bits=10,
        position_offset=-1e-4, position_resolution=1e-4, load_resolution=50.0,
        force_offset=7.0, hammer_offset=2.0, hammer_resolution=0.5,
        voltage_offset=0.25, voltage_resolution=0.5)
    q = P.screw_lead / 1024
    assert m.actuator_position == pytest.approx(q * round((1.234e-3 + 1e-4) / q))
    assert m.motor_current == pytest.approx(1.5)             # 1.534 to 0.1 A
    assert m.loop_current == m.motor_current                 # in the loop by default
    assert m.pendulum_position == pytest.approx(2.2e-3)      # 2.245 mm to 0.1 mm
    ft = P.spring_rate * (1.234e-3 - 2.345e-3)
    assert m.load_force == pytest.approx(50.0 * round((ft + 7.0) / 50.0))
    assert m.hammer_force == pytest.approx(2.0)
    assert sim.measured_voltage(1.2) == pytest.approx(1.5)   # 1.45 to 0.5 V


def test_current_offset_on_the_logged_channel_only():
    _, m = _one_measurement(current_offset=0.3, current_offset_in_loop=False)
    assert m.motor_current == pytest.approx(1.534)
    assert m.loop_current == pytest.approx(1.234)


def test_noise_of_the_new_channels_is_seeded_and_sized():
    p = P.with_(resolver_noise=1e-5, voltage_noise=0.05, hammer_noise=3.0, seed=4)
    sim = PlantSimulator(p, T)
    ms = [sim.step(0.0) for _ in range(4000)]
    v = [sim.measured_voltage(0.0) for _ in range(4000)]
    for values, sd in (([m.actuator_position for m in ms], 1e-5),
                       ([m.hammer_force for m in ms], 3.0), (v, 0.05)):
        assert np.std(values) == pytest.approx(sd, rel=0.05)
    again = PlantSimulator(p, T)
    assert [again.step(0.0).hammer_force for _ in range(10)] == [m.hammer_force for m in ms[:10]]


def test_sensor_fields_exist_and_are_validated():
    names = {n for fields in SENSOR_FIELDS.values() for n in fields}
    assert names <= set(P.to_mapping())
    for bad in (dict(current_resolution=-0.1), dict(voltage_offset=math.inf),
                dict(b2_detached=-1.0), dict(brace_damping=math.nan),
                dict(current_offset_in_loop="no")):
        with pytest.raises(InvalidParameter) as info:
            P.with_(**bad)
        assert next(iter(bad)) in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("limit", [150.0, 8.0], ids=["between-clamps", "clamping"])
def test_analog_period_in_one_step_is_the_sub_step_run(limit, monkeypatch):
    # the linear plant under an analog loop takes a period in one exact step where it stays
    # between the clamps; the sub-steps decide elsewhere: both runs must be the same
    def run():
        p = PlantParameters(current_noise=0.0)
        sim = PlantSimulator(p, T)
        drive = AnalogPICurrent(K_PI, K_II, voltage_limit=limit, rate_hz=16000.0)
        out = []
        for k in range(400):
            ic = 20.0 * math.sin(2 * math.pi * 15.0 * k * T)
            m = sim.step_drive(ic, drive)
            out.append((m.motor_current, m.actuator_position, m.motor_voltage, drive.integral))
        return np.array(out)

    fast = run()
    monkeypatch.setattr(PlantSimulator, "_analog_period", lambda *a, **k: None)
    slow = run()
    np.testing.assert_allclose(fast, slow, rtol=1e-9, atol=1e-12)
    assert np.abs(fast[:, 2]).max() <= limit + 1e-9
    clamped = np.isclose(np.abs(fast[:, 2]), limit).any()
    assert clamped == (limit < 100.0)          # the second case reaches its clamp
