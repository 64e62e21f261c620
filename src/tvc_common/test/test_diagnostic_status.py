"""tvc_common.diagnostic_status: keys carry their unit, values are text, levels order."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from tvc_common.diagnostic_status import (
    REPORT_PERIOD,
    Level,
    increase,
    key_has_unit,
    status,
    value_text,
    worst,
)


def test_levels_are_diagnostic_msgs_bytes_in_order():
    # DiagnosticStatus.OK/WARN/ERROR are b'\x00', b'\x01', b'\x02'
    assert [int(v) for v in (Level.OK, Level.WARN, Level.ERROR)] == [0, 1, 2]
    assert worst([]) is Level.OK
    assert worst([Level.WARN, Level.OK]) is Level.WARN
    assert worst([Level.WARN, Level.ERROR, Level.OK]) is Level.ERROR


@pytest.mark.parametrize("key", ["sim_time_s", "voltage_limit_V", "drive_current_limit_A",
                                 "hard_stop_m", "rate_Hz", "resent_samples",
                                 "voltage_clipped_periods", "current_limited_substeps",
                                 "ignored_voltage_messages", "hard_stop_contacts",
                                 "watchdog_trips", "mode", "state", "run_id"])
def test_keys_with_their_unit_are_accepted(key):
    assert key_has_unit(key)


@pytest.mark.parametrize("key", ["voltage_limit", "resends", "current", "sim_time",
                                 "hard_stop_mm", "limit_kV", "Volts", ""])
def test_keys_without_their_unit_are_refused(key):
    assert not key_has_unit(key)
    with pytest.raises(ValueError, match="without a unit"):
        status("n", "c", Level.OK, "", "", {key: 1})


def test_values_are_text_with_six_digits_and_inf_spelled():
    assert value_text(3) == "3"
    assert value_text(True) == "true" and value_text(False) == "false"
    assert value_text(160.0) == "160"
    assert value_text(1.0 / 3.0) == "0.333333"
    assert value_text(2.5e-4) == "0.00025"
    assert value_text(math.inf) == "inf" and value_text(-math.inf) == "-inf"
    assert value_text(math.nan) == "nan"
    assert value_text("lockstep") == "lockstep"


def test_status_is_named_by_node_and_component_and_keeps_the_order():
    s = status("tvc_plant_sim", "drive limits", Level.WARN, "clipped", "tvc-1",
               {"sim_time_s": 0.5, "voltage_clipped_periods": 3, "voltage_limit_V": math.inf})
    assert s.name == "tvc_plant_sim: drive limits" and s.level is Level.WARN
    assert s.hardware_id == "tvc-1" and s.message == "clipped"
    assert [k for k, _ in s.values] == ["sim_time_s", "voltage_clipped_periods",
                                        "voltage_limit_V"]
    assert s.value("voltage_clipped_periods") == "3" and s.value("voltage_limit_V") == "inf"
    with pytest.raises(KeyError):
        s.value("missing_samples")


def test_increase_is_since_before_or_since_the_start():
    now, before = SimpleNamespace(n_samples=7), SimpleNamespace(n_samples=5)
    assert increase(now, before, "n_samples") == 2
    assert increase(now, None, "n_samples") == 7


def test_the_report_rate_is_one_wall_second():
    assert REPORT_PERIOD == 1.0
