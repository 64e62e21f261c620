"""The compiled closed loop (:mod:`tvc_estimator.model.closed_loop_compiled`) against the
Python one (the nodes' own cores, ``TVC_PURE_PYTHON=1``): every signal of the trace agrees to
round-off on every element, rig, sensor, controller build, current loop, profile and mode;
the profiles' compiled values equal :meth:`Profile.setpoint`'s bit for bit; and what the
compiled loop cannot run falls back to Python, provably."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tvc_common.trace import TRACE_SIGNALS, HammerBlow
from tvc_controller.compiled import profile_values
from tvc_controller.controller import Controller, Mode, Setpoint
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.diagnosis.resimulate import SampledSetpoints
from tvc_estimator.model import closed_loop, closed_loop_compiled
from tvc_plant_sim import compiled as plant_compiled
from tvc_plant_sim.nonlinear import Element
from tvc_plant_sim.parameters import PlantParameters
from tvc_plant_sim.simulator import PlantSimulator

RTOL = 1e-9
CTRL = ControllerParameters.from_mapping(paper_controller_values())
SINE = {"kind": "sine", "mode": "position", "amplitude": 1e-3, "frequency": 8.0}
STEP = {"kind": "step", "mode": "position", "amplitude": 2e-3, "t_start": 0.01}
BIG_STEP = {"kind": "step", "mode": "position", "amplitude": 0.01, "t_start": 0.001}
ALL_ELEMENTS = dict(gear_backlash=20e-6, mount_backlash=50e-6, nonlinear_stiffness=1e12,
                    hard_stop=1.5e-3, coulomb_friction=300.0, static_friction=400.0,
                    friction_asymmetry=0.2, coulomb_asymmetry=0.1)
NOISY = dict(seed=7, current_noise=0.05, load_noise=2.0, position_noise=2e-6,
             resolver_noise=1e-6, voltage_noise=0.1, hammer_noise=0.5, current_offset=0.03,
             force_offset=1.0, position_offset=1e-5, resolver_offset=2e-6, voltage_offset=0.1,
             hammer_offset=0.2, current_resolution=1e-3, load_resolution=0.1,
             position_resolution=1e-7, voltage_resolution=0.01, hammer_resolution=0.05,
             resolver_bits=16)

#: id -> (plant fields, controller fields, profile spec, hammer blows, duration [s])
CASES = {
    "linear": ({}, {}, SINE, (), 0.15),
    "gear_backlash": (dict(gear_backlash=20e-6), {}, SINE, (), 0.1),
    "mount_backlash": (dict(mount_backlash=50e-6), {}, SINE, (), 0.15),
    "cubic_stiffness": (dict(nonlinear_stiffness=1e12), {}, SINE, (), 0.15),
    "hard_stop": (dict(hard_stop=1.2e-3), {}, STEP, (), 0.1),
    "stick_slip": (dict(coulomb_friction=300.0, static_friction=400.0), {}, SINE, (), 0.2),
    "stick_slip_asymmetric": (dict(coulomb_friction=300.0, coulomb_asymmetry=0.2), {}, SINE,
                              (), 0.15),
    "asymmetric_viscous": (dict(friction_asymmetry=0.3), {}, SINE, (), 0.15),
    "all_elements": (ALL_ELEMENTS, {}, SINE, (), 0.15),
    "detached": (dict(attachment="detached"), {}, SINE, (), 0.15),
    "braced": (dict(attachment="braced"), {}, SINE, (), 0.1),
    "structural_mode_gravity": (dict(mode_frequency=80.0, gravity_spring=True), {}, SINE, (),
                                0.15),
    "rigid_rig": (dict(rig="rigid", load_mass=5.0, coulomb_friction=100.0), {}, SINE, (), 0.15),
    "delays_voltage_limit": (dict(actuation_delay=7.5e-4, sensor_delay=5e-4, voltage_limit=20.0),
                             {}, STEP, (), 0.1),
    "sensors": (dict(NOISY), {}, SINE, (), 0.15),
    "sensors_offset_not_in_loop": (dict(NOISY, current_offset_in_loop=False), {}, SINE, (),
                                   0.1),
    "fixed_substeps": (dict(coulomb_friction=200.0, substeps=6), {}, SINE, (), 0.1),
    "dff_highpass": ({}, dict(dff_enabled=True), SINE, (), 0.15),
    "dff_lowpass": ({}, dict(dff_enabled=True, dff_form="lowpass"), SINE, (), 0.1),
    "dff_off_by_profile": ({}, dict(dff_enabled=True), dict(SINE, dff=False), (), 0.1),
    "dff_on_by_profile": (dict(ALL_ELEMENTS), {}, dict(SINE, dff=True), (), 0.1),
    "backward_euler": ({}, dict(integrator="backward_euler", dff_enabled=True,
                                derivative_discretisation="backward_euler",
                                dff_discretisation="backward_euler"), STEP, (), 0.1),
    "forward_euler": ({}, dict(integrator="forward_euler", dff_enabled=True,
                               derivative_discretisation="forward_euler",
                               derivative_filter_hz=100.0, dff_discretisation="forward_euler"),
                      STEP, (), 0.1),
    "unfiltered_derivative_on_measurement": ({}, dict(derivative_filter_hz=0.0,
                                                      derivative_on="measurement"), STEP, (),
                                             0.1),
    "pendulum_feedback": ({}, dict(position_feedback="pendulum"), SINE, (), 0.1),
    "rate_and_current_limits": ({}, dict(rate_limit=0.02, current_limit=3.0,
                                         voltage_limit=10.0), STEP, (), 0.1),
    "analog_current_loop": ({}, dict(current_loop="analog"), SINE, (), 0.1),
    "analog_current_loop_clamped": ({}, dict(current_loop="analog", voltage_limit=5.0,
                                             integrator_rail=3.0), STEP, (), 0.1),
    "analog_loop_at_rate_elements": (dict(ALL_ELEMENTS), dict(current_loop="analog",
                                                             current_loop_rate=20000.0),
                                     SINE, (), 0.1),
    "analog_loop_hammer": (dict(attachment="detached"), dict(current_loop="analog"), SINE,
                           (HammerBlow(0.03, 500.0, 2e-3),), 0.1),
    "digital_loop_in_drive": ({}, dict(current_loop_rate=12000.0), SINE, (), 0.1),
    "digital_loop_in_drive_elements": (dict(ALL_ELEMENTS, voltage_limit=30.0),
                                       dict(current_loop_rate=8000.0,
                                            integrator="backward_euler"), STEP, (), 0.1),
    "hammer_attached": ({}, {}, None, (HammerBlow(0.02, 800.0, 2e-3),), 0.08),
    "hammer_overlapping_detached": (dict(attachment="detached", hammer_noise=0.3, seed=3), {},
                                    None, (HammerBlow(0.02, 800.0, 3e-3),
                                           HammerBlow(0.021, 300.0, 1e-3)), 0.08),
    "no_profile_hold": (dict(coulomb_friction=300.0), {}, None,
                        (HammerBlow(0.01, 2000.0, 2e-3),), 0.05),
    "profile_off": ({}, {}, {"kind": "hold", "mode": "off"}, (), 0.05),
    "position_chirp": (dict(ALL_ELEMENTS), {}, {"kind": "chirp", "mode": "position",
                                                 "amplitude": 1e-3, "f0": 2.0, "f1": 40.0,
                                                 "duration": 0.1}, (), 0.12),
    "position_stepped_sine": ({}, {}, {"kind": "stepped_sine", "mode": "position",
                                       "amplitude": 5e-4, "frequencies": [20, 40],
                                       "cycles": 2, "settle_cycles": 1, "t_start": 0.01},
                              (), 0.2),
    "position_triangle": (dict(coulomb_friction=300.0), {}, {"kind": "triangle",
                                                              "mode": "position",
                                                              "amplitude": 1e-3,
                                                              "speed": 0.05, "periods": 1,
                                                              "offset": 1e-4}, (), 0.12),
    "current_mode": ({}, {}, {"kind": "sine", "mode": "current", "amplitude": 1.0,
                              "frequency": 20.0}, (), 0.1),
    "current_mode_hold_gain": (dict(coulomb_friction=200.0), {}, {
        "kind": "chirp", "mode": "current", "amplitude": 1.0, "f0": 5.0, "f1": 50.0,
        "duration": 0.1, "hold_gain": 500.0}, (), 0.1),
    "current_ramp_in_drive": ({}, dict(current_loop="analog"), {
        "kind": "ramp", "mode": "current", "rate": 20.0, "limit": 1.5, "duration": 0.08},
        (), 0.1),
    # the drive's current limit (simulator.current_fold_back) acting: a step that asks for
    # more current than the drive gives, with the voltage from the controller, an analog
    # loop (its one-step period with no element, and its sub-steps), a digital one
    "drive_current_limit": (dict(drive_current_limit=5.0), {}, BIG_STEP, (), 0.03),
    "drive_current_limit_elements": (dict(ALL_ELEMENTS, drive_current_limit=5.0), {},
                                     BIG_STEP, (), 0.03),
    "drive_current_limit_analog": (dict(drive_current_limit=4.0),
                                   dict(current_loop="analog"), BIG_STEP, (), 0.03),
    # no element: the analog loop's one-step period, declined on the sub-steps where the
    # current would pass the limit (an integral gain high enough to overshoot it)
    "drive_current_limit_analog_one_step_period": (
        dict(drive_current_limit=4.0, hard_stop=math.inf),
        dict(current_loop="analog", k_ii=10.0 * CTRL.k_ii), BIG_STEP, (), 0.03),
    "drive_current_limit_analog_elements": (dict(ALL_ELEMENTS, drive_current_limit=4.0),
                                            dict(current_loop="analog"), BIG_STEP, (), 0.03),
    "drive_current_limit_digital": (dict(ALL_ELEMENTS, drive_current_limit=4.0),
                                    dict(current_loop_rate=12000.0), BIG_STEP, (), 0.03),
    "drive_current_limit_not_reached": (dict(drive_current_limit=35.0),
                                        dict(current_loop="analog"), SINE, (), 0.05),
}


def _simulate(monkeypatch, pure: bool, plant_fields, ctrl_fields, spec, hammer, duration,
              **kw):
    if pure:
        monkeypatch.setenv(closed_loop.PURE_PYTHON_ENV, "1")
    else:
        monkeypatch.delenv(closed_loop.PURE_PYTHON_ENV, raising=False)
    plant = PlantParameters().with_(**plant_fields)
    ctrl = CTRL.replace(**ctrl_fields).validate()
    prof = Profile.from_spec(spec) if isinstance(spec, dict) else spec
    return closed_loop.simulate(plant, ctrl, prof, duration, hammer=hammer, **kw)


def assert_same_trace(compiled, python):
    """Every signal equal to ``RTOL`` of its own scale (NaN where the other is NaN)."""
    assert set(compiled.signals) == set(python.signals)
    np.testing.assert_array_equal(compiled.t, python.t)
    assert compiled.description == python.description
    for name, ref in python.signals.items():
        got = compiled.signals[name]
        assert got.shape == ref.shape, name
        np.testing.assert_array_equal(np.isnan(got), np.isnan(ref), err_msg=name)
        finite = ~np.isnan(ref)
        scale = float(np.max(np.abs(ref[finite]), initial=0.0))
        err = float(np.max(np.abs(got[finite] - ref[finite]), initial=0.0))
        assert err <= RTOL * max(scale, 1e-300), f"{name}: {err:.3g} against scale {scale:.3g}"


def _spy(monkeypatch):
    """Record whether the compiled loop ran (returned arrays) in each simulate call."""
    calls = []
    real = closed_loop_compiled.run

    def spy(*args, **kw):
        result = real(*args, **kw)
        calls.append(result is not None)
        return result

    monkeypatch.setattr(closed_loop_compiled, "run", spy)
    return calls


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_compiled_matches_python(monkeypatch, case):
    plant_fields, ctrl_fields, spec, hammer, duration = CASES[case]
    calls = _spy(monkeypatch)
    compiled = _simulate(monkeypatch, False, plant_fields, ctrl_fields, spec, hammer, duration)
    assert calls == [True], "the compiled loop did not run this configuration"
    python = _simulate(monkeypatch, True, plant_fields, ctrl_fields, spec, hammer, duration)
    assert calls == [True], "TVC_PURE_PYTHON=1 still ran the compiled loop"
    assert_same_trace(compiled, python)
    # the case exercises something: the rig moved
    moved = [np.ptp(python.signals[k]) > 0 for k in ("actuator_position", "pendulum_position")]
    assert any(moved) or case == "profile_off"


@pytest.mark.parametrize("case", ["all_elements", "detached_release", "rigid"],
                         ids=["all_elements", "detached_release", "rigid"])
def test_truth_and_release_match(monkeypatch, case):
    fields = {"all_elements": ALL_ELEMENTS, "detached_release": dict(attachment="detached"),
              "rigid": dict(rig="rigid")}[case]
    kw = dict(truth=True)
    if case == "detached_release":
        kw["initial_pendulum_position"] = 2e-3
    compiled = _simulate(monkeypatch, False, fields, {}, SINE, (), 0.1, **kw)
    python = _simulate(monkeypatch, True, fields, {}, SINE, (), 0.1, **kw)
    assert any(k.startswith("true_") for k in compiled.signals)
    assert_same_trace(compiled, python)


def test_sampled_setpoints_match(monkeypatch):
    """The diagnosis's recorded setpoints (vectorised ``values``) give the Python run's
    trace, and their vectorised values are :meth:`SampledSetpoints.value`'s exactly."""
    t_rec = np.arange(0, 0.1, 1e-3)
    cmd = 1e-3 * np.sin(2 * np.pi * 10 * t_rec)
    cmd[40:] += 5e-4              # a step: held across, not interpolated
    prof = SampledSetpoints(t_rec, cmd, "position")
    t = np.arange(500) * CTRL.period - 0.01
    np.testing.assert_array_equal(prof.values(t), [prof.value(x) for x in t])
    calls = _spy(monkeypatch)
    compiled = _simulate(monkeypatch, False, ALL_ELEMENTS, {}, prof, (), 0.12)
    python = _simulate(monkeypatch, True, ALL_ELEMENTS, {}, prof, (), 0.12)
    assert calls == [True]
    assert_same_trace(compiled, python)


PROFILES = {
    "hold": {"kind": "hold", "mode": "position", "offset": 1e-3},
    "step": {"kind": "step", "mode": "position", "amplitude": 2e-3, "t_start": 0.1,
             "duration": 0.3, "offset": -1e-4},
    "sine": {"kind": "sine", "mode": "position", "amplitude": 1e-3, "frequency": 7.3,
             "t_start": 0.05, "duration": 0.4},
    "chirp": {"kind": "chirp", "mode": "current", "amplitude": 0.5, "f0": 5, "f1": 60,
              "duration": 0.4},
    "stepped_sine": {"kind": "stepped_sine", "mode": "position", "amplitude": 1e-3,
                     "frequencies": [3, 11, 17], "amplitudes": [1e-3, 5e-4, 2e-4],
                     "cycles": 2, "settle_cycles": 1, "min_settle": 0.01, "t_start": 0.02},
    "triangle": {"kind": "triangle", "mode": "position", "amplitude": 0.01, "speed": 0.2,
                 "periods": 2},
    "ramp": {"kind": "ramp", "mode": "current", "rate": 2.0, "limit": -0.3},
    "ramp_unlimited": {"kind": "ramp", "mode": "current", "rate": -3.0, "t_start": 0.2},
}


@pytest.mark.parametrize("name", list(PROFILES), ids=list(PROFILES))
def test_profile_values_are_setpoints_exactly(name):
    prof = Profile.from_spec(PROFILES[name])
    t = np.arange(4000) * 2.5e-4
    got = profile_values(prof, t)
    want = [(sp.current if prof.mode is Mode.CURRENT else sp.position)
            for sp in (prof.setpoint(x) for x in t)]
    np.testing.assert_array_equal(got, want)
    assert np.ptp(got) > 0 or name == "hold"


# ------------------------------------------------------------------------------------
# what falls back
# ------------------------------------------------------------------------------------

class _OnlySetpoint:
    """A profile with nothing but ``setpoint(t)``: it cannot be evaluated ahead."""

    spec = {"kind": "custom"}

    def setpoint(self, t):
        return Setpoint(mode=Mode.POSITION, position=1e-3 * math.sin(40.0 * t))


def test_unknown_profile_falls_back_to_python(monkeypatch):
    calls = _spy(monkeypatch)
    got = _simulate(monkeypatch, False, {}, {}, _OnlySetpoint(), (), 0.05)
    python = _simulate(monkeypatch, True, {}, {}, _OnlySetpoint(), (), 0.05)
    assert calls == [False]       # the compiled loop declined, the Python path ran
    assert_same_trace(got, python)
    assert np.ptp(got.signals["actuator_position"]) > 0


@pytest.mark.parametrize("case", ["drive_current_limit", "drive_current_limit_analog",
                                  "drive_current_limit_analog_one_step_period",
                                  "drive_current_limit_digital"])
def test_the_drive_current_limit_acts_compiled(monkeypatch, case):
    """The compiled loop runs a finite ``drive_current_limit`` and the limit acts: the
    current stays within it (2 %: the sensor's end-of-period sample) and is driven toward it
    (an analog loop regulating the clipped command approaches it more slowly), where the
    same step without the limit draws more than twice as much."""
    plant_fields, ctrl_fields, spec, hammer, duration = CASES[case]
    calls = _spy(monkeypatch)
    got = _simulate(monkeypatch, False, plant_fields, ctrl_fields, spec, hammer, duration)
    free = {k: v for k, v in plant_fields.items() if k != "drive_current_limit"}
    unlimited = _simulate(monkeypatch, False, free, ctrl_fields, spec, hammer, duration)
    assert calls == [True, True]
    limit = plant_fields["drive_current_limit"]
    peak = float(np.max(np.abs(got.signals["motor_current"])))
    assert limit * 0.5 <= peak <= limit * 1.02, peak
    assert np.max(np.abs(unlimited.signals["motor_current"])) > 2.0 * limit


def test_unknown_element_is_not_compiled():
    class Spring(Element):
        name = "extra_spring"

        def forces(self, x, f, net_force):
            f[0] -= 1e3 * x[0]

    sim = PlantSimulator(PlantParameters(), CTRL.period)
    assert plant_compiled.pack_plant(sim, 10) is not None
    sim.elements.append(Spring())
    assert plant_compiled.pack_plant(sim, 10) is None
    ctrl = Controller(CTRL)
    assert closed_loop_compiled.run(sim, ctrl, None, None, 10, False) is None


def test_kernel_declines_where_python_raises():
    """A state the Python path raises on (a sensor value that cannot be quantised): the
    kernel declines (None), so :func:`simulate` runs the Python path, which reports it."""
    plant = PlantParameters().with_(current_resolution=1e-3)
    sim = PlantSimulator(plant, CTRL.period)
    sim.x[:] = np.nan
    assert closed_loop_compiled.run(sim, Controller(CTRL), None, None, 10, False) is None
    with pytest.raises(ValueError, match="NaN"):
        sim.step(0.0)


def test_pure_python_switch(monkeypatch):
    calls = _spy(monkeypatch)
    _simulate(monkeypatch, True, {}, {}, SINE, (), 0.01)
    assert calls == []
    monkeypatch.setenv(closed_loop.PURE_PYTHON_ENV, "0")
    closed_loop.simulate(PlantParameters(), CTRL, None, 0.01)
    assert calls == [True]


def test_trace_signals_order():
    """The kernel's rows are the trace's signals in ``TRACE_SIGNALS`` order (10)."""
    sim = PlantSimulator(PlantParameters(), CTRL.period)
    rows, _ = closed_loop_compiled.run(sim, Controller(CTRL), None,
                                       Profile.from_spec(STEP), 200, False)
    assert rows.shape == (len(TRACE_SIGNALS), 200)
    assert rows[TRACE_SIGNALS.index("position_command")][-1] == pytest.approx(2e-3)


def test_stale_loop_cache_is_dropped(tmp_path):
    """The loop's numba cache goes when the kernel modules it was compiled against change
    (numba itself checks only the loop's own file), and stays while they do not."""
    mine = ["closed_loop_compiled.run_loop-240.py311.nbi",
            "closed_loop_compiled.run_loop-240.py311.1.nbc"]
    other = "compiled.plant_step-400.py311.nbi"
    for name in mine + [other]:
        (tmp_path / name).write_bytes(b"x")
    digest = closed_loop_compiled.kernels_digest()
    assert closed_loop_compiled.drop_stale_cache(str(tmp_path), digest)     # no stamp yet
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted([other, "closed_loop_compiled.kernels"])
    (tmp_path / mine[0]).write_bytes(b"x")                      # compiled against `digest`
    assert not closed_loop_compiled.drop_stale_cache(str(tmp_path), digest)
    assert (tmp_path / mine[0]).exists()
    assert closed_loop_compiled.drop_stale_cache(str(tmp_path), "another digest")
    assert not (tmp_path / mine[0]).exists()
    assert not closed_loop_compiled.drop_stale_cache(None, digest)


def test_warm_up_runs_the_compiled_loop_unless_pure_python(monkeypatch):
    calls = _spy(monkeypatch)
    monkeypatch.delenv(closed_loop.PURE_PYTHON_ENV, raising=False)
    closed_loop.warm_up()
    assert calls == [True]
    monkeypatch.setenv(closed_loop.PURE_PYTHON_ENV, "1")
    closed_loop.warm_up()
    assert calls == [True]
