"""The one trace type: sample times and named SI signals of a run, simulated or recorded,
and its one file format (``.npz``).
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass, field
from typing import Dict

import numpy as np

from tvc_common.errors import RecordingError
from tvc_common.output import atomic_write_bytes

__all__ = ["TRACE_SIGNALS", "HammerBlow", "Trace", "save_trace", "load_trace"]


#: Signals of a trace, in the foundation's signal table (SI).
TRACE_SIGNALS = ("actuator_position", "actuator_velocity", "pendulum_position", "motor_current",
                 "load_force", "hammer_force", "position_command", "current_command",
                 "dff_term", "motor_voltage")


@dataclass(frozen=True)
class HammerBlow:
    """An impulse-hammer blow at sim time ``t``: half sine of ``peak`` N over ``duration`` s."""

    t: float
    peak: float
    duration: float = 2.0e-3


@dataclass
class Trace:
    """A simulated (or recorded) run: sample times and named SI arrays."""

    t: np.ndarray
    signals: Dict[str, np.ndarray]
    description: Dict[str, object] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.signals[name]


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
    # an empty file (EOFError) or a cut one (BadZipFile) is as unusable as a missing one
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise RecordingError(f"{path}: not a trace saved by save_trace ({exc})") from None
    return Trace(t=t, signals=signals, description=dict(desc or {}))
