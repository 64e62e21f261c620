"""Each nonlinear element against a hand-computed case, and the rig configurations."""
import math

import numpy as np
import pytest

from tvc_common.errors import InvalidParameter
from tvc_plant_sim.nonlinear import (
    Backlash,
    HardStop,
    build_elements,
    dead_zone,
)
from tvc_plant_sim.parameters import PlantParameters
from tvc_plant_sim.simulator import PlantSimulator
from tvc_plant_sim.structure import build_structure

P = PlantParameters()
T = 2.5e-4


@pytest.mark.parametrize("x,half,expected", [(0.0, 1.0, 0.0), (0.9, 1.0, 0.0), (1.5, 1.0, 0.5),
                                             (-3.0, 1.0, -2.0), (2.0, 0.0, 2.0)],
                         ids=["zero", "inside", "above", "below", "no-play"])
def test_dead_zone(x, half, expected):
    assert dead_zone(x, half) == pytest.approx(expected)


def test_mount_backlash_transmits_nothing_inside_the_gap_and_k_times_excess_outside():
    p = P.with_(mount_backlash=100e-6)
    s = build_structure(p)
    el = Backlash("mount_backlash", s, s.spring, 100e-6)
    x = np.zeros(s.n_states)
    x[0] = 40e-6                     # inside the +/-50 um gap
    assert el.transmitted(x) == 0.0
    x[0] = 80e-6                     # 30 um past the edge
    assert el.transmitted(x) == pytest.approx(p.spring_rate * 30e-6)
    f = np.zeros(s.n_bodies)
    el.forces(x, f, None)
    # correction = linear spring force minus transmitted, equal and opposite
    assert f[0] == pytest.approx(p.spring_rate * 50e-6)
    assert f[1] == pytest.approx(-p.spring_rate * 50e-6)


def test_hard_stop_pushes_back_only_beyond_the_limit():
    s = build_structure(P)
    el = HardStop(s, 0, 0.06, 1e9, 0.0)
    x = np.zeros(s.n_states)
    f = np.zeros(s.n_bodies)
    x[0] = 0.059
    el.forces(x, f, None)
    assert f[0] == 0.0
    x[0] = 0.0601
    el.forces(x, f, None)
    assert f[0] == pytest.approx(-1e9 * 1e-4)


def free_actuator(**kw):
    """Detached actuator, motor open (no voltage): a mass with viscous + Coulomb friction."""
    return P.with_(attachment="detached", **kw)


def test_coulomb_friction_decelerates_a_sliding_mass_as_computed_by_hand():
    # m1 v' = -b1 v - Fc (back emf through the shorted amplifier is tiny at this speed);
    # solution v(t) = (v0 + Fc/b1) exp(-t b1/m1) - Fc/b1
    fc, v0 = 2000.0, 0.05
    p = free_actuator(coulomb_friction=fc, k_b=0.0)
    sim = PlantSimulator(p, T)
    x = np.zeros(sim.structure.n_states)
    x[1] = v0
    sim.reset(x)
    for _ in range(100):
        m = sim.step(0.0)
    t = 100 * T
    tau = p.m1 / p.b1
    expected = (v0 + fc / p.b1) * math.exp(-t / tau) - fc / p.b1
    # the current loop is open but the electrical state still couples a little: 0.1 %
    assert m.actuator_velocity == pytest.approx(expected, rel=1e-3)


def test_static_friction_holds_below_break_away_and_slips_above():
    fs = 1000.0
    held = PlantSimulator(free_actuator(coulomb_friction=800.0, static_friction=fs), T)
    # constant current of ~1.5 A would give 767 N < Fs: stuck; 3 A ~ 1534 N > Fs: slips
    for volts, moves in ((0.38 * 1.5, False), (0.38 * 3.0, True)):
        held.reset()
        for _ in range(2000):
            m = held.step(volts)
        assert bool(abs(m.actuator_position) > 1e-6) == moves, volts
    # a stuck body is held at exactly zero velocity, not creeping
    held.reset()
    for _ in range(2000):
        m = held.step(0.38 * 1.5)
    assert m.actuator_velocity == 0.0


def test_stick_slip_without_friction_negative_control_creeps():
    sim = PlantSimulator(free_actuator(), T)
    for _ in range(2000):
        m = sim.step(0.38 * 1.5)
    assert abs(m.actuator_position) > 1e-6


def test_gear_backlash_delays_the_screw_behind_the_motor():
    p = P.with_(gear_backlash=200e-6)
    sim = PlantSimulator(p, T)
    s = sim.structure
    assert [b.name for b in s.bodies][:2] == ["motor", "screw"]
    assert sum(b.mass for b in s.bodies[:2]) == pytest.approx(P.m1)
    # a small voltage pulse moves the motor through the gap before the screw follows
    for _ in range(40):
        sim.step(3.0)
    truth = sim.true_signals()
    assert abs(truth["x_motor"] - truth["x1"]) <= 100e-6 + 1e-5
    assert truth["x_motor"] > truth["x1"]


def test_every_effect_off_builds_no_element_but_the_end_stop():
    assert [e.name for e in build_elements(P, build_structure(P))] == ["hard_stop"]


def test_configurations():
    assert build_structure(P.with_(attachment="detached")).spring is None
    braced = build_structure(P.with_(attachment="braced"))
    assert braced.bodies[braced.pendulum_body].stiffness == pytest.approx(P.brace_stiffness)
    rigid = build_structure(P.with_(rig="rigid", load_mass=50.0))
    assert rigid.n_bodies == 1 and rigid.pendulum_body is None
    assert rigid.bodies[0].mass == pytest.approx(P.m1 + 50.0)
    m = PlantSimulator(P.with_(rig="rigid"), T).step(1.0)
    assert math.isnan(m.load_force) and math.isnan(m.pendulum_position)


def test_detached_pendulum_swings_at_its_gravity_frequency():
    # light damping so that it swings: omega = sqrt(k2/m2)
    p = P.with_(attachment="detached", gravity_spring=True, b2=50.0)
    sim = PlantSimulator(p, 1e-3)
    x = np.zeros(sim.structure.n_states)
    x[2] = 0.01
    sim.reset(x)
    xs = np.array([sim.step(0.0).pendulum_position for _ in range(8000)])
    crossings = np.nonzero(np.diff(np.sign(xs)) != 0)[0]
    period = 2 * np.mean(np.diff(crossings)) * 1e-3
    assert period == pytest.approx(2 * math.pi / math.sqrt(p.k2 / p.m2), rel=0.01)


def _pushed_at_20_volts(p, steps=10000):
    """Actuator positions under a steady 20 V push (~38 mm/s free: at the 60 mm stop by
    ~1.6 s), one per period for 2.5 s."""
    sim = PlantSimulator(p, T)
    return np.array([sim.step(20.0).actuator_position for _ in range(steps)])


def test_end_stop_holds_the_nut():
    x = _pushed_at_20_volts(P.with_(attachment="detached"))
    arrived = int(np.argmax(x > P.hard_stop))
    assert 0 < arrived < 0.8 * len(x)                  # held for the last 0.5 s at least
    held = x[arrived:]
    assert np.all((P.hard_stop < held) & (held < P.hard_stop + 2e-3)), \
        (held.min(), held.max())


def test_negative_control_without_the_end_stop_the_nut_runs_past_it():
    x = _pushed_at_20_volts(P.with_(attachment="detached", hard_stop=math.inf))
    assert x[-1] > P.hard_stop + 2e-3


SENSOR_CASES = {"current-noise": dict(current_noise=0.15), "load-noise": dict(load_noise=40.0)}


def test_sensor_imperfections():
    p = P.with_(current_noise=0.15, current_offset=0.3, load_noise=40.0, resolver_bits=12,
                seed=3)
    sim = PlantSimulator(p, T)
    ms = [sim.step(0.0) for _ in range(4000)]
    cur = np.array([m.motor_current for m in ms])
    assert np.mean(cur) == pytest.approx(0.3, abs=0.02)
    assert np.std(cur) == pytest.approx(0.15, rel=0.1)
    assert np.std([m.load_force for m in ms]) == pytest.approx(40.0, rel=0.1)
    q = p.screw_lead / 4096
    x = np.array([m.actuator_position for m in ms])
    np.testing.assert_allclose(x / q, np.round(x / q), atol=1e-6)


@pytest.mark.parametrize("bad", [dict(m1=-1.0), dict(attachment="glued"), dict(b1=float("nan")),
                                 dict(static_friction=10.0, coulomb_friction=20.0)],
                         ids=["negative-mass", "unknown-attachment", "nan-damping",
                              "static-below-coulomb"])
def test_invalid_parameters_are_one_line(bad):
    with pytest.raises(InvalidParameter) as err:
        P.with_(**bad)
    assert "\n" not in str(err.value) and list(bad)[0] in str(err.value)


def test_unresolvable_fixed_substeps_are_refused():
    with pytest.raises(ValueError, match="substeps"):
        PlantSimulator(P.with_(gear_backlash=1e-4, substeps=1), 1e-2)
