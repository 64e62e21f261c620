"""The drive's own limits in the plant core (issue 12): whatever command arrives, the
simulated drive clips its voltage, gives garbage its safe state and folds its voltage back at
its current limit every sub-step; the hard stops hold the nut. Inside the limits nothing
changes, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tvc_controller.laws import AnalogPICurrent, PICurrent
from tvc_plant_sim.parameters import DRIVE_HARDWARE_LIMITS, PlantParameters
from tvc_plant_sim.simulator import PlantSimulator

T = 2.5e-4
V_MAX = DRIVE_HARDWARE_LIMITS["voltage_limit"]
I_MAX = DRIVE_HARDWARE_LIMITS["drive_current_limit"]
HARDWARE = PlantParameters(**DRIVE_HARDWARE_LIMITS)


def _run(params, commands):
    sim = PlantSimulator(params, T)
    out = [sim.step(v) for v in commands]
    return sim, out


def test_the_shipped_limits_are_real_hardware_values():
    assert 150.0 < V_MAX <= 200.0 and 30.0 < I_MAX <= 40.0
    assert math.isinf(PlantParameters().voltage_limit)       # defaults: off, as before


def test_a_rogue_1e4_volt_command_stays_inside_the_drive_and_the_stops():
    """The issue's rogue: 1e4 V on every stamp drove 34 kA and x1 = 0.086 m (beyond the
    0.06 m hard stop). The same commands without the drive's limits reproduce that."""
    commands = [1.0e4] * 400
    sim, out = _run(HARDWARE, commands)
    current = np.array([m.motor_current for m in out])
    x1 = np.array([m.actuator_position for m in out])
    volts = np.array([m.motor_voltage for m in out])
    assert np.max(np.abs(current)) <= I_MAX * (1 + 1e-9)
    assert np.max(np.abs(current)) > 0.99 * I_MAX          # it pushed as hard as allowed
    assert np.max(np.abs(volts)) <= V_MAX
    assert np.max(np.abs(x1)) < HARDWARE.hard_stop
    assert sim.current_limited > 0
    # ... and the old behaviour (no drive limits) is what the issue saw
    _, free = _run(PlantParameters(), commands)
    assert max(abs(m.motor_current) for m in free) > 1.0e4
    assert max(abs(m.actuator_position) for m in free) > HARDWARE.hard_stop


@pytest.mark.parametrize("garbage", [math.nan, math.inf, -math.inf])
def test_garbage_gives_the_safe_state_and_braking_stays_inside_the_current_limit(garbage):
    """Moving at speed, then NaN/inf: 0 V demanded (counted), the short-circuit braking
    current folded back at the limit (without the limit it exceeds 100 A)."""
    commands = [150.0] * 200 + [garbage] * 200
    sim, out = _run(HARDWARE, commands)
    after = out[200:]
    assert sim.rejected_commands == 200
    assert max(abs(m.motor_current) for m in after) <= I_MAX * (1 + 1e-9)
    assert all(math.isfinite(m.actuator_position) for m in after)
    # the drive regulated toward 0 V: once the braking current is inside the limit, 0 V
    assert after[-1].motor_voltage == 0.0
    _, free = _run(PlantParameters(), commands)
    assert max(abs(m.motor_current) for m in free[200:]) > 100.0


def test_the_fold_back_is_a_voltage_the_plant_then_integrates_exactly():
    """Independent check of the fold-back: stepping a limit-free plant with the voltages the
    limited drive reports (one sub-step a period, so the reported mean is the voltage held)
    gives the same states; and where the limit acts the current ends exactly at it."""
    commands = list(np.linspace(0.0, 1.0e3, 120)) + [-1.0e3] * 120
    sim, out = _run(HARDWARE, commands)
    assert sim._substeps() == 1
    ref = PlantSimulator(PlantParameters(), T)
    for m in out:
        r = ref.step(m.motor_voltage)
        assert abs(r.motor_current - m.motor_current) < 1e-9 * I_MAX
        assert abs(r.actuator_position - m.actuator_position) < 1e-12
    at_limit = [m for m in out if abs(m.motor_voltage) < V_MAX - 1e-9 and
                abs(abs(m.motor_current) - I_MAX) < 1e-9]
    assert len(at_limit) > 50


def test_inside_the_limits_the_trace_is_bit_identical():
    """A trace that never reaches 160 V or 35 A: the same floats with and without limits, for
    a voltage command, a digital drive loop and an analog one (its one-step fast path too)."""
    rng = np.random.default_rng(3)
    commands = 20.0 * np.sin(np.arange(800) * 0.02) + rng.normal(0.0, 2.0, 800)
    _, a = _run(PlantParameters(), commands)
    _, b = _run(HARDWARE, commands)
    assert max(abs(m.motor_current) for m in a) < I_MAX
    assert a == b
    for make in (lambda: PICurrent(0.2922, 358.14, T / 4, voltage_limit=150.0),
                 lambda: AnalogPICurrent(0.2922, 358.14, voltage_limit=150.0)):
        traces = []
        for params in (PlantParameters(), HARDWARE):
            sim = PlantSimulator(params, T)
            drive = make()
            traces.append([sim.step_drive(5.0 * math.sin(0.01 * k), drive) for k in range(800)])
        assert traces[0] == traces[1]


@pytest.mark.parametrize("analog", [False, True])
def test_a_current_command_beyond_the_drive_limit_is_held_to_it(analog):
    """The drive's own loop (step_drive) asked for 1e4 A: at most its limit, every sample."""
    sim = PlantSimulator(HARDWARE, T)
    drive = AnalogPICurrent(0.2922, 358.14, voltage_limit=150.0) if analog else \
        PICurrent(0.2922, 358.14, T / 4, voltage_limit=150.0)
    out = [sim.step_drive(1.0e4 if k < 300 else math.nan, drive) for k in range(400)]
    peak = max(abs(m.motor_current) for m in out)
    assert peak <= I_MAX * (1 + 1e-6)
    assert peak > 0.8 * I_MAX                 # it pushed (back-emf caps it below)
    assert sim.rejected_commands == 100


def test_limits_must_be_positive():
    with pytest.raises(Exception, match="drive_current_limit"):
        PlantParameters(drive_current_limit=0.0).validate()
    with pytest.raises(Exception, match="voltage_limit"):
        PlantParameters(voltage_limit=-1.0).validate()


def test_the_default_plant_round_trips_through_its_mapping():
    """A params file written from the default plant (no limit: null) is read back (the
    drive's current limit, like the voltage limit and the hard stop, may be 'none')."""
    from tvc_plant_sim.parameters import PlantParameters
    p = PlantParameters()
    assert PlantParameters.from_mapping(p.to_mapping()) == p
