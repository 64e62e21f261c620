"""tvc_controller.diagnostics: the counts of the clamps and faults against what the core did
(the rate limit's arithmetic, its fault texts), and the levels of the controller's report."""

from __future__ import annotations

import dataclasses
import math

import pytest

from tvc_common.diagnostic_status import Level, key_has_unit
from tvc_controller.controller import (
    Controller,
    ControllerInputs,
    ControllerOutput,
    Mode,
    Setpoint,
)
from tvc_controller.diagnostics import (
    ControllerCounters,
    ControllerSnapshot,
    controller_statuses,
)
from tvc_controller.parameters import ControllerParameters

GAINS = dict(k_p=2695.67, k_i=6828.0, k_d=166.14, k_pi=0.2922, k_ii=358.14,
             k_f=0.219370, p_f=1633.0)
NODE = "tvc_controller"


def _params(**changes):
    return ControllerParameters(**dict(GAINS, **changes))


def _inputs(x=0.0, i=0.0):
    return ControllerInputs(actuator_position=x, motor_current=i, load_force=0.0)


def test_position_clipped_once_the_rate_limit_reaches_the_stroke():
    """A 1 m request with stroke_limit 0.05 m and rate_limit 0.25 m/s: the command ramps
    0.25 m/s * T per sample and sits at the stroke from sample ceil(0.05 / (0.25 T)) on."""
    p = _params()
    ctl, counts = Controller(p), ControllerCounters()
    n = 1000
    for _ in range(n):
        counts.count_output(ctl.step(_inputs(), Setpoint(mode=Mode.POSITION, position=1.0)), p)
    ramp = math.ceil(p.stroke_limit / (p.rate_limit * p.period))        # 800 samples
    assert abs(counts.position_clipped_samples - (n - ramp + 1)) <= 1, counts
    assert counts.current_saturated_samples > 0          # a 5 cm error saturates the PID
    assert counts.nonfinite_sensor_samples == counts.refused_setpoint_samples == 0


def test_current_request_beyond_the_limit_saturates_every_sample_and_the_voltage_too():
    p = _params(current_limit=5.0, voltage_limit=20.0)
    ctl, counts = Controller(p), ControllerCounters()
    outs = [ctl.step(_inputs(), Setpoint(mode=Mode.CURRENT, current=50.0)) for _ in range(200)]
    for out in outs:
        counts.count_output(out, p)
    assert counts.current_saturated_samples == 200
    # the PI with no current flowing winds up to the voltage clamp and stays there
    at_rail = sum(1 for o in outs if abs(o.voltage) == p.voltage_limit)
    assert counts.voltage_saturated_samples == at_rail > 100
    assert counts.position_clipped_samples == 0          # current mode has no position clip
    # within the limits: nothing counted
    calm = ControllerCounters()
    ctl = Controller(p)
    for _ in range(50):
        calm.count_output(ctl.step(_inputs(i=1.0), Setpoint(mode=Mode.CURRENT, current=1.0)), p)
    assert calm == ControllerCounters()


def test_the_cores_faults_are_counted_by_kind():
    p = _params()
    ctl, counts = Controller(p), ControllerCounters()
    hold = Setpoint(mode=Mode.POSITION, position=0.0)
    counts.count_output(ctl.step(_inputs(), hold), p)
    for _ in range(3):
        counts.count_output(ctl.step(_inputs(i=math.nan), hold), p)
    for _ in range(2):
        counts.count_output(ctl.step(_inputs(), Setpoint(mode=Mode.POSITION,
                                                         position=math.inf)), p)
    assert (counts.nonfinite_sensor_samples, counts.refused_setpoint_samples,
            counts.internal_fault_samples) == (3, 2, 0)
    # the core's overflow fault, and two faults in one answer
    counts.count_output(ControllerOutput(0.0, 0.0, 0.0, 0.0, Mode.OFF,
                                         "internal non-finite: overflow"), p)
    counts.count_output(ControllerOutput(0.0, 0.0, 0.0, 0.0, Mode.POSITION,
                                         "non-finite motor_current; setpoint refused: "
                                         "position nan"), p)
    assert (counts.nonfinite_sensor_samples, counts.refused_setpoint_samples,
            counts.internal_fault_samples) == (4, 3, 1)


def test_gaps_count_the_samples_between_two_answers():
    counts, period = ControllerCounters(), 250_000
    counts.count_gap(0, None, period)
    counts.count_gap(period, 0, period)
    assert counts.missed_samples == 0
    counts.count_gap(5 * period, period, period)          # 2, 3, 4 never answered
    assert counts.missed_samples == 3


def _snapshot(counters=None, **changes):
    base = dict(real_time=False, sim_time_s=0.5, answered_samples=2001, sample_age_s=0.001,
                watchdog_timeout_s=0.05, watchdog_tripped=False, stroke_limit_m=0.05,
                current_limit_A=30.0, voltage_limit_V=150.0,
                counters=counters or ControllerCounters(), foreign_samples=0,
                out_of_window_samples=0, stale_samples=0, resent_answer_messages=0)
    base.update(changes)
    return ControllerSnapshot(**base)


def _by_component(statuses):
    return {s.name.split(": ", 1)[1]: s for s in statuses}


def test_a_clean_lockstep_run_is_ok_and_says_it_has_no_wall_watchdog():
    s = _by_component(controller_statuses(_snapshot(), None, NODE, "tvc-1"))
    assert set(s) == {"watchdog", "limits", "inputs"}
    assert all(st.level is Level.OK for st in s.values())
    assert "no wall watchdog" in s["watchdog"].message
    assert s["watchdog"].value("state") == "off"
    assert (s["limits"].value("current_limit_A"), s["limits"].value("voltage_limit_V"),
            s["limits"].value("stroke_limit_m")) == ("30", "150", "0.05")
    assert s["watchdog"].name == "tvc_controller: watchdog"


def test_every_counter_is_reported_with_its_unit():
    statuses = controller_statuses(_snapshot(), None, NODE, "")
    keys = {k for st in statuses for k, _ in st.values}
    assert all(key_has_unit(k) for k in keys)
    counted = {f.name for f in dataclasses.fields(ControllerCounters)}
    snap = {f.name for f in dataclasses.fields(ControllerSnapshot)} - {
        "real_time", "watchdog_tripped", "counters"}
    assert counted | snap <= keys, (counted | snap) - keys


def test_real_time_watchdog_levels():
    dog = lambda **c: _by_component(  # noqa: E731
        controller_statuses(_snapshot(real_time=True, **c), None, NODE, ""))["watchdog"]
    assert dog().level is Level.OK and dog().value("state") == "armed"
    assert "waiting for the first sample" in dog(sample_age_s=math.inf).message
    tripped = dog(watchdog_tripped=True, sample_age_s=0.2,
                  counters=ControllerCounters(watchdog_trips=1))
    assert tripped.level is Level.ERROR and "no sensor samples for 0.05 s" in tripped.message
    assert tripped.value("watchdog_trips") == "1" and tripped.value("sample_age_s") == "0.2"


@pytest.mark.parametrize("field, component, level", [
    ("position_clipped_samples", "limits", Level.WARN),
    ("current_saturated_samples", "limits", Level.WARN),
    ("voltage_saturated_samples", "limits", Level.WARN),
    ("nonfinite_sensor_samples", "inputs", Level.ERROR),
    ("internal_fault_samples", "inputs", Level.ERROR),
    ("refused_setpoint_samples", "inputs", Level.WARN),
    ("period_fault_samples", "inputs", Level.WARN),
    ("missed_samples", "inputs", Level.WARN),
])
def test_counters_level_by_what_happened_since_the_last_report(field, component, level):
    before = _snapshot(ControllerCounters(**{field: 2}))
    now = _snapshot(ControllerCounters(**{field: 9}))
    st = _by_component(controller_statuses(now, before, NODE, ""))[component]
    assert st.level is level and st.value(field) == "9" and "7" in st.message, st.message
    calm = _by_component(controller_statuses(now, now, NODE, ""))[component]
    assert calm.level is Level.OK and calm.value(field) == "9"


@pytest.mark.parametrize("field", ["foreign_samples", "out_of_window_samples"])
def test_dropped_samples_warn(field):
    st = _by_component(controller_statuses(_snapshot(**{field: 3}), _snapshot(), NODE,
                                           ""))["inputs"]
    assert st.level is Level.WARN and st.value(field) == "3"


def test_stale_samples_and_resent_answers_are_no_warning():
    """Both are the lockstep's normal re-sends (the plant published a sample again)."""
    st = _by_component(controller_statuses(
        _snapshot(stale_samples=4, resent_answer_messages=4), None, NODE, ""))["inputs"]
    assert st.level is Level.OK and st.value("resent_answer_messages") == "4"
