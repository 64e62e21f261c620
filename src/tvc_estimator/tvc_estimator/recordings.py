"""Recordings -> named SI arrays on one time base, whatever they came from.

A recording is a rosbag2 bag (the suite's own topics, or the user's through a mapping file), or
an ``.npz`` trace saved by the in-process tools. Either way it becomes a
:class:`~tvc_estimator.closed_loop.Trace`: sample times and the foundation's signals, SI.

Mapping file (YAML), for bring-your-own recordings; every key is optional, the suite's topics
are the default::

    signals:
      actuator_position: {topic: /rig/encoder, field: position[0], scale: 0.001}   # mm -> m
      load_force:        {topic: /rig/loadcell, field: wrench.force.z, scale: -1.0}
    description: {experiment: friction}      # used when the bag carries no description
"""

from __future__ import annotations

import json
import os
from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np

from tvc_estimator.closed_loop import TRACE_SIGNALS, Trace
from tvc_estimator.errors import BagError


class RecordingError(ValueError):
    """A recording or mapping that cannot be used; the message names the file."""


def load_mapping(path: Optional[str]) -> Tuple[Optional[Dict[str, Tuple[str, str]]],
                                                Dict[str, float], Dict[str, Any]]:
    """Read a mapping file: (bag_io mapping, scales, default description)."""
    if path is None:
        return None, {}, {}
    import yaml

    try:
        with open(path, encoding="utf-8") as fh:
            raw = yaml.safe_load(fh) or {}
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read mapping file ({exc.strerror})") from None
    except yaml.YAMLError:
        raise RecordingError(f"{path}: mapping file is not valid YAML") from None
    from tvc_estimator.bag_io import DEFAULT_MAPPING

    mapping = dict(DEFAULT_MAPPING)
    scales: Dict[str, float] = {}
    for name, spec in (raw.get("signals") or {}).items():
        if name not in DEFAULT_MAPPING:
            raise RecordingError(f"{path}: unknown signal {name!r} (signals are: "
                                 f"{', '.join(DEFAULT_MAPPING)})")
        if not isinstance(spec, dict) or "topic" not in spec or "field" not in spec:
            raise RecordingError(f"{path}: signal {name!r} needs 'topic' and 'field'")
        mapping[name] = (str(spec["topic"]), str(spec["field"]))
        try:
            scales[name] = float(spec.get("scale", 1.0))
        except (TypeError, ValueError):
            raise RecordingError(f"{path}: signal {name!r}: scale must be a number") from None
    return mapping, scales, dict(raw.get("description") or {})


def trace_from_recording(rec, scales: Mapping[str, float] = (),
                         description: Optional[Mapping[str, Any]] = None) -> Trace:
    """Put every signal of a :class:`bag_io.Recording` on the time base of the first
    sensor present (the resolver's stamps, normally), interpolating where stamps differ."""
    scales = dict(scales)
    base_name = next((n for n in ("actuator_position", "motor_current", "load_force",
                                  "pendulum_position") if n in rec.signals), None)
    if base_name is None:
        raise RecordingError(f"{rec.path}: no sensor signal found (expected /tvc/resolver, "
                             "/tvc/motor_current, ... or a mapping file naming your topics)")
    t, _ = rec.signals[base_name]
    if t.size < 2:
        raise RecordingError(f"{rec.path}: only {t.size} samples; too short")
    if np.any(np.diff(t) <= 0):
        raise RecordingError(f"{rec.path}: time stamps of {base_name} are not increasing")
    signals: Dict[str, np.ndarray] = {}
    for name in TRACE_SIGNALS:
        if name not in rec.signals:
            signals[name] = np.full(t.size, np.nan)
            continue
        ts, vs = rec.signals[name]
        vs = np.asarray(vs, dtype=float) * scales.get(name, 1.0)
        if ts.size == t.size and np.array_equal(ts, t):
            signals[name] = vs
        elif ts.size >= 2:
            signals[name] = np.interp(t, ts, vs, left=np.nan, right=np.nan)
        else:
            signals[name] = np.full(t.size, np.nan)
    desc = dict(description or {})
    desc.update(rec.description or {})
    return Trace(t=t - t[0], signals=signals, description=desc)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if np.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if hasattr(obj, "__dict__") and not isinstance(obj, type):
        return _jsonable(obj.__dict__)
    return obj


def save_trace(path: str, trace: Trace) -> None:
    """Save a trace as ``.npz`` (atomically): ``t``, one ``sig__<name>`` array per signal,
    the description as JSON."""
    import io

    from tvc_plant_sim.parameters import atomic_write_bytes

    buf = io.BytesIO()
    arrays = {f"sig__{k}": np.asarray(v, dtype=float) for k, v in trace.signals.items()}
    np.savez_compressed(buf, t=np.asarray(trace.t, dtype=float),
                        description=np.array(json.dumps(_jsonable(trace.description))),
                        **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_trace(path: str) -> Trace:
    """Inverse of :func:`save_trace`."""
    try:
        with np.load(path, allow_pickle=False) as z:
            t = np.asarray(z["t"], dtype=float)
            signals = {k[5:]: np.asarray(z[k], dtype=float) for k in z.files
                       if k.startswith("sig__")}
            desc = json.loads(str(z["description"])) if "description" in z.files else {}
    except (OSError, ValueError, KeyError) as exc:
        raise RecordingError(f"{path}: not a trace saved by save_trace ({exc})") from None
    return Trace(t=t, signals=signals, description=dict(desc or {}))


def load_recording(path: str, mapping_file: Optional[str] = None) -> Trace:
    """A bag directory, an ``.mcap`` file or an ``.npz`` trace -> :class:`Trace`.

    Raises :class:`RecordingError` (one line, with the path) for anything unusable.
    """
    if path.endswith(".npz"):
        return load_trace(path)
    if not os.path.exists(path):
        raise RecordingError(f"{path}: no such file or directory")
    mapping, scales, desc = load_mapping(mapping_file)
    from tvc_estimator.bag_io import read_bag

    try:
        rec = read_bag(path, mapping)
    except BagError as exc:
        raise RecordingError(str(exc)) from None
    return trace_from_recording(rec, scales, desc)
