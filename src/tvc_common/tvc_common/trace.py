"""The one trace type: sample times and named SI signals of a run, simulated or recorded,
and its one file format (``.npz``).
"""

from __future__ import annotations

import io
import json
import zipfile
import zlib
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
    """Inverse of :func:`save_trace`. Raises :class:`~tvc_common.errors.RecordingError` (one
    line naming the file) for anything that is not such a trace: empty, cut or damaged,
    without ``t``, a description that is not a JSON object, signals of another length."""
    def bad(why: str) -> RecordingError:
        return RecordingError(f"{path}: not a trace saved by save_trace ({why}); re-export "
                              "it, or give the bag it came from")
    try:
        z = np.load(path, allow_pickle=False)
        if not hasattr(z, "files"):
            raise bad("a bare .npy array, not an .npz archive")
        with z:
            t = np.asarray(z["t"], dtype=float)
            signals = {k[5:]: np.asarray(z[k], dtype=float) for k in z.files
                       if k.startswith("sig__")}
            desc = json.loads(str(z["description"])) if "description" in z.files else {}
    except RecordingError:
        raise
    # an empty file (EOFError), a cut one (BadZipFile), a damaged member (zlib.error, CRC)
    except (OSError, ValueError, KeyError, EOFError, TypeError, zipfile.BadZipFile,
            zlib.error) as exc:
        raise bad(" ".join(str(exc).split()) or type(exc).__name__) from None
    if desc is None:
        desc = {}
    if not isinstance(desc, dict):
        raise bad(f"its description is a JSON {type(desc).__name__}, not an object")
    if t.ndim != 1:
        raise bad(f"t has shape {t.shape}, not one dimension")
    for name, x in signals.items():
        if x.shape != t.shape:
            raise bad(f"signal {name!r} has {x.size} samples, t has {t.size}")
    return Trace(t=t, signals=signals, description=desc)
