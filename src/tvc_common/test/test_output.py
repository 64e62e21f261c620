"""tvc_common.output: atomic writes leave the old file or the whole new one; json_safe."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from tvc_common import output
from tvc_common.output import atomic_write_bytes, atomic_write_text, json_safe, write_json

OLD = b"the old file, whole\n"
NEW = b"x" * 100_000


class DiskFull(OSError):
    pass


def _leftovers(directory):
    return sorted(p.name for p in directory.iterdir() if p.name != "out.bin")


def _fail_fsync(fd):
    raise DiskFull(28, "No space left on device")


def test_write_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "out.bin"
    path.write_bytes(OLD)
    atomic_write_bytes(str(path), NEW)
    assert path.read_bytes() == NEW
    assert _leftovers(tmp_path) == []


def test_write_creates_missing_directories(tmp_path):
    path = tmp_path / "a" / "b" / "out.txt"
    atomic_write_text(str(path), "grüße\n")
    assert path.read_bytes() == "grüße\n".encode("utf-8")


@pytest.mark.parametrize("error", [DiskFull(28, "disk full"), KeyboardInterrupt()],
                         ids=["os-error", "interrupt"])
def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch, error):
    """The write fails after the data went to the temporary (fsync: disk full, or Ctrl-C):
    the old file is untouched, nothing half-written is left, the error propagates."""
    path = tmp_path / "out.bin"
    path.write_bytes(OLD)

    def fail(fd):
        raise error
    monkeypatch.setattr(output.os, "fsync", fail)
    with pytest.raises(type(error)):
        atomic_write_bytes(str(path), NEW)
    assert path.read_bytes() == OLD
    assert _leftovers(tmp_path) == []


def test_failed_first_write_creates_no_file(tmp_path, monkeypatch):
    path = tmp_path / "out.bin"
    monkeypatch.setattr(output.os, "fsync", _fail_fsync)
    with pytest.raises(DiskFull):
        atomic_write_bytes(str(path), NEW)
    assert list(tmp_path.iterdir()) == []


def test_negative_control_a_plain_write_is_caught_half_written(tmp_path, monkeypatch):
    """The checks above catch a writer that is not atomic: ``open(path, "wb")`` and the same
    failure leaves a truncated file where the old one was."""
    path = tmp_path / "out.bin"
    path.write_bytes(OLD)
    monkeypatch.setattr(output.os, "fsync", _fail_fsync)

    def plain_write(p, data):
        with open(p, "wb") as fh:
            fh.write(data[:10])
            fh.flush()
            output.os.fsync(fh.fileno())
            fh.write(data[10:])
    with pytest.raises(DiskFull):
        plain_write(str(path), NEW)
    assert path.read_bytes() != OLD


def test_json_safe_nan_and_infinity_become_null():
    got = json_safe({"a": math.nan, "b": [math.inf, -math.inf, 1.5], "c": (0.0, -0.0)})
    assert got == {"a": None, "b": [None, None, 1.5], "c": [0.0, -0.0]}
    json.dumps(got, allow_nan=False)              # strict JSON: raises on NaN/inf


def test_json_safe_numpy_scalars_and_arrays_become_plain_python():
    got = json_safe({"f32": np.float32(0.5), "f64": np.float64(np.nan), "i": np.int64(7),
                     "u8": np.uint8(255), "b": np.bool_(True),
                     "arr": np.array([[1.0, np.inf], [np.nan, 2.0]]),
                     "ints": np.arange(3, dtype=np.int32)})
    assert got == {"f32": 0.5, "f64": None, "i": 7, "u8": 255, "b": True,
                   "arr": [[1.0, None], [None, 2.0]], "ints": [0, 1, 2]}
    types = {k: type(v) for k, v in got.items()}
    assert types == {"f32": float, "f64": type(None), "i": int, "u8": int, "b": bool,
                     "arr": list, "ints": list}
    assert all(type(v) is int for v in got["ints"])
    json.dumps(got, allow_nan=False)


def test_json_safe_keys_become_strings_and_leaves_the_input_alone():
    data = {1: [np.float64(1.0)], (2, 3): "s", "n": None}
    got = json_safe(data)
    assert got == {"1": [1.0], "(2, 3)": "s", "n": None}
    assert type(data[1][0]) is np.float64          # a copy, the input unchanged


def test_negative_control_plain_json_refuses_what_json_safe_accepts():
    with pytest.raises(TypeError):
        json.dumps({"i": np.int64(7)})
    with pytest.raises(ValueError):
        json.dumps({"a": math.nan}, allow_nan=False)


def test_write_json_is_strict_json_read_back(tmp_path):
    path = tmp_path / "r.json"
    write_json(str(path), {"x": np.array([1.0, np.nan]), "k": np.float64(2.5e-4)})
    text = path.read_text()
    assert "NaN" not in text and text.endswith("\n")
    assert json.loads(text) == {"x": [1.0, None], "k": 2.5e-4}
    assert sorted(os.listdir(tmp_path)) == ["r.json"]
