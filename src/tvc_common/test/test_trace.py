"""tvc_common.trace: a trace saved and loaded back is the same trace."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tvc_common.errors import RecordingError
from tvc_common.trace import TRACE_SIGNALS, HammerBlow, Trace, load_trace, save_trace


def _trace(n=257):
    rng = np.random.default_rng(11)
    t = np.arange(n) * 2.5e-4
    signals = {name: rng.standard_normal(n) * 10.0 ** float(rng.integers(-6, 4))
               for name in TRACE_SIGNALS}
    signals["pendulum_position"][[0, 5, n - 1]] = np.nan       # a rigid rig's gaps
    signals["load_force"][3] = np.inf
    desc = {"source": "test", "period": 2.5e-4, "profile": {"kind": "sine", "f": 5.0},
            "gains": (1, 2), "k": np.float64(8.4e6), "n": np.int64(n)}
    return Trace(t=t, signals=signals, description=desc)


def test_save_then_load_is_the_same_trace_bit_for_bit(tmp_path):
    trace = _trace()
    path = tmp_path / "run.npz"
    save_trace(str(path), trace)
    back = load_trace(str(path))
    np.testing.assert_array_equal(back.t, trace.t)
    assert set(back.signals) == set(trace.signals)
    for name, values in trace.signals.items():
        # float64 to the bit, NaN and inf where they were
        assert back.signals[name].tobytes() == values.tobytes(), name
    assert back.description == {"source": "test", "period": 2.5e-4,
                                 "profile": {"kind": "sine", "f": 5.0}, "gains": [1, 2],
                                 "k": 8.4e6, "n": 257}
    assert back["motor_voltage"] is back.signals["motor_voltage"]


def test_description_nan_and_objects(tmp_path):
    trace = Trace(t=np.zeros(1), signals={}, description={
        "nan": math.nan, "blow": HammerBlow(t=0.3, peak=800.0)})
    save_trace(str(tmp_path / "x.npz"), trace)
    back = load_trace(str(tmp_path / "x.npz"))
    assert back.description == {"nan": None,
                                "blow": {"t": 0.3, "peak": 800.0, "duration": 2.0e-3}}
    assert back.signals == {}


def test_saved_at_exactly_the_given_path(tmp_path):
    """np.savez would add ``.npz`` to a bare name; the atomic write does not."""
    save_trace(str(tmp_path / "trace"), _trace(8))
    assert [p.name for p in tmp_path.iterdir()] == ["trace"]
    assert len(load_trace(str(tmp_path / "trace")).t) == 8


def test_negative_control_a_changed_sample_is_seen(tmp_path):
    trace = _trace()
    save_trace(str(tmp_path / "a.npz"), trace)
    trace.signals["motor_current"][100] = np.nextafter(trace.signals["motor_current"][100], 0)
    back = load_trace(str(tmp_path / "a.npz"))
    assert back.signals["motor_current"].tobytes() != trace.signals["motor_current"].tobytes()


@pytest.mark.parametrize("content", [None, b"not a zip", b"", "cut"],
                         ids=["missing", "junk", "empty", "truncated"])
def test_not_a_trace_is_one_recording_error_naming_the_file(tmp_path, content):
    path = tmp_path / "bad.npz"
    if content == "cut":
        save_trace(str(path), _trace())
        content = path.read_bytes()[:300]
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(RecordingError) as err:
        load_trace(str(path))
    assert str(err.value).startswith(f"{path}: not a trace saved by save_trace")


def test_npz_without_time_is_refused(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, x=np.zeros(3))
    with pytest.raises(RecordingError, match="other.npz"):
        load_trace(str(path))
