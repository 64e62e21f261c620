"""tvc_plant_sim.diagnostics: the counts of the drive's limits against what the simulator did
(its commands, its measured position), and the levels of the plant's /diagnostics report."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tvc_common.diagnostic_status import Level, key_has_unit
from tvc_plant_sim.diagnostics import (
    STALL_WAIT,
    DriveLimitCounter,
    PlantSnapshot,
    plant_statuses,
)
from tvc_plant_sim.parameters import DRIVE_HARDWARE_LIMITS, PlantParameters
from tvc_plant_sim.simulator import PlantSimulator

T = 2.5e-4
NODE = "tvc_plant_sim"


def _drive(params, commands):
    sim = PlantSimulator(params, T)
    counter = DriveLimitCounter()
    x1 = []
    for v in commands:
        x1.append(sim.step(v).actuator_position)
        counter.observe(v, sim)
    return sim, counter, np.array(x1)


def test_voltage_clips_are_the_finite_commands_beyond_the_limit():
    commands = [10.0, 30.0, -30.0, math.nan, 20.0, -20.0, math.inf, 25.0]
    sim, counter, _ = _drive(PlantParameters(voltage_limit=20.0), commands)
    expected = sum(1 for v in commands if math.isfinite(v) and abs(v) > 20.0)
    assert counter.voltage_clipped_periods == expected == 3
    assert sim.rejected_commands == 2             # the non-finite ones: the simulator's count
    _, none, _ = _drive(PlantParameters(), commands)      # no voltage limit: nothing clipped
    assert none.voltage_clipped_periods == 0


def test_hard_stop_contacts_are_where_the_resolver_reads_beyond_the_stop():
    """Full voltage back and forth against stops 2 mm out: the nut bounces at each; the
    counted contact samples and contacts are those of the measured (noise-free) position."""
    params = PlantParameters(**DRIVE_HARDWARE_LIMITS, hard_stop=0.002)
    commands = [100.0] * 400 + [-100.0] * 800 + [100.0] * 800
    _, counter, x1 = _drive(params, commands)
    beyond = np.abs(x1) > params.hard_stop
    onsets = int(beyond[0]) + int(np.sum(beyond[1:] & ~beyond[:-1]))
    assert counter.hard_stop_contact_samples == int(beyond.sum()) > 0
    assert counter.hard_stop_contacts == onsets >= 3        # at least once per stroke end
    # the same run with the stops out of reach, and with none: no contact
    _, far, x_far = _drive(dataclasses.replace(params, hard_stop=0.06), commands)
    assert np.max(np.abs(x_far)) < 0.06 and far.hard_stop_contacts == 0
    _, off, _ = _drive(dataclasses.replace(params, hard_stop=math.inf), commands)
    assert off.hard_stop_contacts == off.hard_stop_contact_samples == 0


def _snapshot(**changes):
    base = dict(real_time=False, started=True, done=False, sim_time_s=0.25,
                voltage_limit_V=160.0, drive_current_limit_A=35.0, hard_stop_m=0.06,
                resend_timeout_s=0.25, answer_wait_s=0.001, voltage_clipped_periods=0,
                current_limited_substeps=0, hard_stop_contacts=0, hard_stop_contact_samples=0,
                nonfinite_command_periods=0, resent_samples=0, ignored_voltage_messages=0,
                foreign_voltage_messages=0, missed_answer_periods=0, zero_voltage_periods=0)
    base.update(changes)
    return PlantSnapshot(**base)


def _by_component(statuses):
    return {s.name.split(": ", 1)[1]: s for s in statuses}


def test_a_clean_run_is_ok_with_its_limits_in_si():
    s = _by_component(plant_statuses(_snapshot(), None, NODE, "tvc-1"))
    assert set(s) == {"drive limits", "commands"}
    assert all(st.level is Level.OK and st.hardware_id == "tvc-1" for st in s.values())
    assert s["drive limits"].name == "tvc_plant_sim: drive limits"
    lim = s["drive limits"]
    assert (lim.value("voltage_limit_V"), lim.value("drive_current_limit_A"),
            lim.value("hard_stop_m"), lim.value("sim_time_s")) == ("160", "35", "0.06", "0.25")
    assert s["commands"].value("mode") == "lockstep"
    off = _by_component(plant_statuses(_snapshot(voltage_limit_V=math.inf), None, NODE, ""))
    assert off["drive limits"].value("voltage_limit_V") == "inf"


def test_every_counter_of_the_snapshot_is_reported_with_its_unit():
    statuses = plant_statuses(_snapshot(), None, NODE, "")
    keys = {k for st in statuses for k, _ in st.values}
    assert all(key_has_unit(k) for k in keys)
    numbers = {f.name for f in dataclasses.fields(PlantSnapshot)} - {"real_time", "started",
                                                                     "done"}
    assert numbers <= keys, numbers - keys


@pytest.mark.parametrize("field, level, words", [
    ("current_limited_substeps", Level.WARN, "current limit 35 A acted on 12 sub-steps"),
    ("voltage_clipped_periods", Level.WARN, "voltage limit 160 V clipped 12 commands"),
    ("hard_stop_contact_samples", Level.ERROR, "hard stop at 0.06 m hit"),
    ("nonfinite_command_periods", Level.ERROR, "12 non-finite commands given 0 V"),
])
def test_drive_limits_level_by_what_happened_since_the_last_report(field, level, words):
    before = _snapshot(**{field: 3})
    now = _snapshot(**{field: 15})
    lim = _by_component(plant_statuses(now, before, NODE, ""))["drive limits"]
    assert lim.level is level and words in lim.message, lim.message
    assert lim.value(field) == "15"                      # the value is the run's total
    # nothing new since: OK again, the total still there
    calm = _by_component(plant_statuses(now, now, NODE, ""))["drive limits"]
    assert calm.level is Level.OK and calm.value(field) == "15"
    # the final report (before=None) sums up the run: the limit shows again
    final = _by_component(plant_statuses(now, None, NODE, ""))["drive limits"]
    assert final.level is level


def test_errors_outrank_warnings_and_both_are_said():
    now = _snapshot(current_limited_substeps=5, nonfinite_command_periods=1)
    lim = _by_component(plant_statuses(now, None, NODE, ""))["drive limits"]
    assert lim.level is Level.ERROR
    assert "non-finite" in lim.message and "current limit" in lim.message


def test_lockstep_commands_levels():
    cmd = lambda now, before=None: _by_component(  # noqa: E731
        plant_statuses(now, before, NODE, ""))["commands"]
    assert cmd(_snapshot(started=False)).level is Level.OK
    assert "waiting for the peers" in cmd(_snapshot(started=False)).message
    resent = cmd(_snapshot(resent_samples=4), _snapshot(resent_samples=1))
    assert resent.level is Level.WARN and "3 samples re-sent" in resent.message
    stalled = cmd(_snapshot(answer_wait_s=STALL_WAIT + 1.0))
    assert stalled.level is Level.ERROR and "stalled" in stalled.message
    # a run that is done waits for nothing
    assert cmd(_snapshot(done=True, answer_wait_s=STALL_WAIT + 1.0)).level is Level.OK
    foreign = cmd(_snapshot(foreign_voltage_messages=2, ignored_voltage_messages=2))
    assert foreign.level is Level.WARN and "2 foreign voltages dropped" in foreign.message
    # duplicates after a re-send are normal: ignored voltages alone are no warning
    assert cmd(_snapshot(ignored_voltage_messages=9)).level is Level.OK


def test_real_time_commands_levels():
    cmd = lambda **c: _by_component(  # noqa: E731
        plant_statuses(_snapshot(**{"real_time": True, **c}), _snapshot(real_time=True),
                       NODE, ""))["commands"]
    assert cmd().level is Level.OK and cmd().value("mode") == "real time"
    assert cmd(missed_answer_periods=7).level is Level.WARN
    zero = cmd(missed_answer_periods=7, zero_voltage_periods=2)
    assert zero.level is Level.ERROR and "2 periods at 0 V" in zero.message
    # lockstep's stall rule is not real time's: no answer wait there
    assert cmd(answer_wait_s=STALL_WAIT + 1.0).level is Level.OK
