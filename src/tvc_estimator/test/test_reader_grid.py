"""The diagnosis's grid time base on recordings the suite did not make: other logging rates,
per-topic rates, jittered stamps, a clock that starts elsewhere, gaps (issue 11, item 1)."""

import numpy as np
import pytest

from tvc_estimator.recording.bag import Recording
from tvc_estimator.recording.reader import trace_from_recording

F = 7.0          # Hz, a smooth test signal: sin(2 pi F t)


def _signal(stamps_ns):
    t = np.asarray(stamps_ns) * 1e-9
    return t, np.sin(2 * np.pi * F * t)


def _recording(**topics):
    rec = Recording(path="test.bag")
    for name, stamps in topics.items():
        stamps = np.asarray(stamps, dtype=np.int64)
        rec.signals[name] = _signal(stamps)
        rec.stamps_ns[name] = stamps
    return rec


def test_stamps_on_the_grid_are_placed_exactly():
    stamps = np.arange(2000) * 1_000_000
    tr = trace_from_recording(_recording(actuator_position=stamps), time_base="grid")
    assert np.array_equal(tr.signals["actuator_position"], _signal(stamps)[1])


def test_jittered_stamps_are_interpolated_onto_the_grid():
    rng = np.random.default_rng(3)
    stamps = np.arange(2000) * 1_000_000 + rng.integers(-20_000, 20_000, 2000)   # +/-20 us
    stamps[0] = 0
    tr = trace_from_recording(_recording(actuator_position=stamps), time_base="grid")
    truth = np.sin(2 * np.pi * F * tr.t)
    assert tr.t[1] == pytest.approx(1e-3, abs=1e-7)
    # linear interpolation of a 7 Hz sine at 1 kHz: error <= (2 pi F)^2 h^2 / 8 ~ 2.4e-4
    assert np.nanmax(np.abs(tr.signals["actuator_position"] - truth)) < 3e-4
    # placing samples at the nearest grid point instead would be off by up to 2 pi F * 20 us
    assert not np.isnan(tr.signals["actuator_position"][1:-1]).any()


def test_a_slower_topic_is_interpolated_and_a_faster_one_sampled():
    x = np.arange(4000) * 500_000              # resolver at 2 kHz: the grid
    load = np.arange(0, 2_000_000_000, 4_000_000) + 1_300_000   # 250 Hz, offset 1.3 ms
    tr = trace_from_recording(_recording(actuator_position=x, load_force=load),
                              time_base="grid", gaps="nan")
    truth = np.sin(2 * np.pi * F * tr.t)
    f = tr.signals["load_force"]
    inside = (tr.t > 1.3e-3) & (tr.t < load[-1] * 1e-9)
    assert np.isfinite(f[inside]).all()
    # linear interpolation's bound (2 pi F)^2 (4 ms)^2 / 8 = 3.9e-3; holding would be 0.18
    assert np.max(np.abs(f[inside] - truth[inside])) < 3.9e-3
    assert np.isnan(f[tr.t < 1.3e-3]).all()                     # before its first sample


def test_a_clock_that_starts_elsewhere_starts_the_grid_at_its_first_stamp():
    t0 = 1_765_000_000_123_456_789                             # a wall clock, ns
    stamps = t0 + np.arange(1000) * 1_000_000
    tr = trace_from_recording(_recording(actuator_position=stamps), time_base="grid")
    assert tr.t[0] == 0.0 and len(tr.t) == 1000
    assert tr.description["time_origin_s"] == pytest.approx(t0 * 1e-9)
    np.testing.assert_allclose(tr.signals["actuator_position"], _signal(stamps)[1], atol=1e-12)


@pytest.mark.parametrize("gaps", ["nan", "hold"])
def test_nothing_is_interpolated_across_a_gap(gaps):
    rng = np.random.default_rng(5)
    stamps = np.arange(1000) * 1_000_000 + rng.integers(-10_000, 10_000, 1000)
    stamps[0] = 0
    keep = np.ones(1000, dtype=bool)
    keep[400:420] = False                                     # a 20 ms logger stall
    rec = _recording(actuator_position=stamps, motor_current=stamps[keep])
    tr = trace_from_recording(rec, time_base="grid", gaps=gaps)
    cur = tr.signals["motor_current"]
    inside = (tr.t > stamps[399] * 1e-9 + 1e-9) & (tr.t < stamps[420] * 1e-9 - 1e-9)
    if gaps == "nan":
        assert np.isnan(cur[inside]).all()
    else:
        last = _signal(stamps[399:400])[1][0]
        # held at the last value before the gap, never a line drawn through it
        assert np.all(np.abs(cur[inside] - last) < 1e-3 + 2 * np.pi * F * 1e-3)
    assert np.isfinite(cur[~inside][1:-1]).all()


def test_the_controller_state_dff_flag_reaches_the_description():
    stamps = np.arange(500) * 1_000_000
    rec = _recording(actuator_position=stamps)
    rec.signals["dff_enabled"] = (np.array([0.0, 0.1]), np.array([False, True]))
    tr = trace_from_recording(rec, time_base="grid")
    assert tr.description["dff"] is True
    rec.description = {"dff": False}                            # the description wins
    assert trace_from_recording(rec, time_base="grid").description["dff"] is False
