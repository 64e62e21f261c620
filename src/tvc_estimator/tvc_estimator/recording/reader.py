"""Recordings -> named SI arrays on one time base, whatever they came from.

A recording is a rosbag2 bag (the suite's own topics, or the user's through a mapping file), or
an ``.npz`` trace saved by the in-process tools. Either way it becomes a
:class:`~tvc_estimator.model.closed_loop.Trace`: sample times and the foundation's signals, SI.

Mapping file (YAML), for bring-your-own recordings; every key is optional, the suite's topics
are the default::

    signals:
      actuator_position: {topic: /rig/encoder, field: position[0], scale: 0.001}   # mm -> m
      load_force:        {topic: /rig/loadcell, field: wrench.force.z, scale: -1.0}
    description: {experiment: friction}      # used when the bag carries no description
    experiments:                             # another rig's experiment names -> the suite's
      braced: spring_braced                  # (glob patterns on the description's name or
      triangle_*: friction                   # the recording's; first match wins; see
      step: skip                             # tvc_estimator.experiments.recognise)
"""

from __future__ import annotations

import os
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np
import yaml

from tvc_common.contract import DEFAULT_MAPPING
from tvc_common.errors import BagError, RecordingError
from tvc_common.params_file import safe_load_unique, yaml_problem
from tvc_common.trace import TRACE_SIGNALS, Trace, load_trace
from tvc_estimator.recording.bag import Recording, read_bag
from tvc_estimator.recording.quality import Finding, check_recording, check_trace

#: How samples are placed in time (:func:`trace_from_recording`).
TIME_BASES = ("sensor", "grid")
#: What a missing sample becomes on a grid.
GAP_POLICIES = ("nan", "hold")


def _read_mapping_file(path: str) -> Dict[str, Any]:
    try:
        with open(path, encoding="utf-8") as fh:
            raw = safe_load_unique(fh) or {}
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read mapping file ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise RecordingError(f"{path}: mapping file is not valid YAML{yaml_problem(exc)}"
                             ) from None
    if not isinstance(raw, dict):
        raise RecordingError(f"{path}: mapping file must be a mapping (signals:, "
                             "description:, experiments:)")
    return raw


def load_experiment_names(path: Optional[str]) -> List[Tuple[str, Any]]:
    """The mapping file's ``experiments:`` section, in file order: (name pattern, what it
    maps to) pairs, unchecked (the experiments layer knows the experiments' names)."""
    if path is None:
        return []
    section = _read_mapping_file(path).get("experiments") or {}
    if not isinstance(section, dict):
        raise RecordingError(f"{path}: 'experiments' must map names to experiments "
                             "(e.g. braced: spring_braced)")
    return [(str(k), v) for k, v in section.items()]


def load_mapping(path: Optional[str]) -> Tuple[Optional[Dict[str, Tuple[str, str]]],
                                                Dict[str, float], Dict[str, Any]]:
    """Read a mapping file: (bag_io mapping, scales, default description). Its
    ``experiments:`` section is :func:`load_experiment_names`'."""
    if path is None:
        return None, {}, {}
    raw = _read_mapping_file(path)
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


def trace_from_recording(rec: Recording, scales: Mapping[str, float] = (),
                         description: Optional[Mapping[str, Any]] = None, *,
                         time_base: str = "sensor", gaps: str = "nan",
                         period: Optional[float] = None) -> Trace:
    """A :class:`~tvc_estimator.recording.bag.Recording` as a :class:`Trace`.

    Parameters
    ----------
    rec : Recording
        What :func:`~tvc_estimator.recording.bag.read_bag` returned.
    scales : mapping, optional
        Signal -> factor to SI (from a mapping file).
    description : mapping, optional
        Default description, updated with the recording's own.
    time_base : {"sensor", "grid"}
        ``"sensor"``: the stamps of the first sensor present (the resolver's, normally), the
        other signals interpolated onto them, ``t`` from 0 (the estimator's view).
        ``"grid"``: a uniform grid in whole nanoseconds at ``period`` (default: the resolver's
        median period) from sim time 0 (or from the first resolver stamp, for a logger whose
        clock starts elsewhere), each signal placed at the sample its stamp names (the
        controller re-run on it sees exactly the stamps the nodes saw: the diagnosis's
        view); a signal logged at another rate or with jittered stamps is interpolated
        onto the grid, never across a gap (:func:`_signal_on_grid`).
    gaps : {"nan", "hold"}
        What a sample missing on the grid becomes: NaN, or the last sample before it (short
        gaps, a dropped message). Only ``time_base="grid"`` has missing samples to fill.
    period : float, optional
        Grid period in s (``time_base="grid"`` only).
    """
    if time_base not in TIME_BASES:
        raise ValueError(f"time_base must be one of {TIME_BASES}, got {time_base!r}")
    if gaps not in GAP_POLICIES:
        raise ValueError(f"gaps must be one of {GAP_POLICIES}, got {gaps!r}")
    if time_base == "grid":
        return _on_grid(rec, period, gaps, dict(scales), description)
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


#: A stamp interval longer than this many times the signal's own median interval is a gap
#: (a dropped message, a logger stall): nothing is interpolated across it.
GAP_FACTOR = 1.5


def _on_grid(rec: Recording, period: Optional[float], gaps: str, scales: Dict[str, float],
             description: Optional[Mapping[str, Any]]) -> Trace:
    if "actuator_position" not in rec.signals:
        raise RecordingError(f"{rec.path}: no actuator_position (resolver) samples")
    stamps_x = rec.stamps_ns.get("actuator_position")
    t_x, _ = rec.signals["actuator_position"]
    if t_x.size < 2:
        raise RecordingError(f"{rec.path}: fewer than two resolver samples")
    if period is None:
        period = _logging_period(t_x)
    if not (period > 0):
        raise RecordingError(f"{rec.path}: resolver stamps do not increase")
    # the grid in whole nanoseconds, as the nodes stamp and read time: a period taken from
    # float stamps drifts by ~1e-14 s per sample, enough to put a step of the profile on
    # the wrong sample when the controller is re-run. It starts at the first resolver stamp
    # (sim time 0 for the suite's own bags; a foreign logger's clock starts anywhere).
    period_ns = int(round(period * 1e9))
    t0_ns = int(stamps_x[0]) if stamps_x is not None else int(round(t_x[0] * 1e9))
    if t0_ns % period_ns == 0 and t0_ns <= 10 * period_ns:
        t0_ns = 0       # on the grid from sim time 0: profile times stay where they were
    n = int(round((t_x[-1] - t0_ns * 1e-9) / period)) + 1
    grid_ns = np.arange(n, dtype=np.int64) * period_ns
    signals = {}
    for name in rec.signals:
        values = _signal_on_grid(rec, name, t0_ns, period_ns, grid_ns)
        if values is None:
            continue
        if gaps == "hold":
            good = ~np.isnan(values)
            if not good.all():
                idx = np.where(good, np.arange(n), 0)
                np.maximum.accumulate(idx, out=idx)
                values = values[idx]
        signals[name] = values * scales.get(name, 1.0)
    desc = dict(description or {})
    desc.update(rec.description or {})
    if "dff" not in desc and "dff_enabled" in rec.signals:
        # the DFF state the controller reported (/tvc/controller_state), for a re-run of a
        # recording without a profile: the last state before the run's end
        states = rec.signals["dff_enabled"][1]
        if len(states):
            desc["dff"] = bool(states[-1])
    if t0_ns:
        desc.setdefault("time_origin_s", t0_ns * 1e-9)
    return Trace(t=grid_ns * 1e-9, signals=signals, description=desc)


def _logging_period(t: np.ndarray) -> float:
    """The resolver's logging period [s]: the median interval, or, where stamps jitter
    about it, the span over the whole number of nominal intervals it holds (robust to a
    dropped message; a median of jittered intervals is off by up to the jitter, which
    drifts the grid by that much per sample)."""
    dt = np.diff(t)
    med = float(np.median(dt))
    if med <= 0 or np.max(np.abs(dt - med)) <= 1e-6 * med:
        return med
    span = float(t[-1] - t[0])
    return span / max(1, round(span / med))


def _signal_on_grid(rec: Recording, name: str, t0_ns: int, period_ns: int,
                    grid_ns: np.ndarray) -> Optional[np.ndarray]:
    """One signal on the grid: each stamp that falls on a grid point is placed there
    exactly (the suite's own bags, and any logger in step with the grid); otherwise - another
    logging rate, a per-topic rate, jittered stamps - the grid point is interpolated
    linearly between the two stamps around it, unless they are further apart than
    ``GAP_FACTOR`` times the signal's own median interval (a gap: NaN). None for a signal
    that is not numeric or has no sample."""
    t, values = rec.signals[name]
    values = np.asarray(values)
    if values.dtype.kind != "f" or values.size == 0:
        return None
    stamps = rec.stamps_ns.get(name)
    if stamps is None:
        stamps = np.rint(np.asarray(t) * 1e9).astype(np.int64)
    rel = np.asarray(stamps, dtype=np.int64) - t0_ns
    n = grid_ns.size
    out = np.full(n, np.nan)
    k = rel // period_ns
    if np.all(rel % period_ns == 0):
        sel = (k >= 0) & (k < n)
        out[k[sel]] = values[sel]
    elif rel.size >= 2:
        ok = np.isfinite(values)
        rel, values = rel[ok], values[ok]
        if rel.size < 2:
            return None
        step = np.diff(rel)
        gap = GAP_FACTOR * max(float(np.median(step)), 1.0)
        out = np.interp(grid_ns, rel, values, left=np.nan, right=np.nan)
        j = np.clip(np.searchsorted(rel, grid_ns, side="right"), 1, rel.size - 1)
        spanned = (rel[j] - rel[j - 1]).astype(float)
        on_stamp = rel[j - 1] == grid_ns
        out[(spanned > gap) & ~on_stamp] = np.nan
    if np.isnan(out).all():
        return None
    return out


def trim_partial_end(rec: Recording, description: Optional[Mapping[str, Any]] = None) -> str:
    """Cut a recording that ended mid-sample back to the last instant every signal has.

    A writer killed (or a recovery stopping) inside a sample's messages leaves one topic a
    sample ahead of the others (/tvc/resolver at 0.3545 s, the other nine at 0.35425 s):
    on a common time base that last sample is NaN in every other signal, and the whole
    recording was refused for NaN. Only a recording recovered (``info["incomplete"]``) or cut
    short of its described duration is trimmed, and only when the signals' ends lie within
    ``GAP_FACTOR`` of the slowest signal's sample interval of each other (a sensor that
    stopped long before the end is a data fault, which :mod:`~tvc_estimator.recording.
    quality` reports, not a sample cut in two). Returns what was done (for the cut-short
    warning), "" when nothing was dropped."""
    desc = {**dict(description or {}), **(rec.description or {})}
    try:
        duration = float(desc.get("duration") or 0.0)
    except (TypeError, ValueError):
        duration = 0.0
    names = [n for n, (t, v) in rec.signals.items()
             if np.asarray(v).dtype.kind == "f" and len(t) >= 2 and n in rec.stamps_ns]
    if len(names) < 2:
        return ""
    stamps = {n: np.asarray(rec.stamps_ns[n], dtype=np.int64) for n in names}
    first = min(int(s[0]) for s in stamps.values())
    end = max(int(s[-1]) for s in stamps.values())
    cut_short = duration > 0 and (end - first) * 1e-9 < 0.95 * duration - 1e-3
    if not (rec.info.get("incomplete") or cut_short):
        return ""
    common = min(int(s[-1]) for s in stamps.values())
    slack = GAP_FACTOR * max(float(np.median(np.diff(s))) for s in stamps.values())
    if end <= common or end - common > slack:
        return ""
    dropped, which = 0, []
    for n in names:
        keep = stamps[n] <= common
        if keep.all():
            continue
        t, v = rec.signals[n]
        rec.signals[n] = (t[keep], np.asarray(v)[keep])
        rec.stamps_ns[n] = stamps[n][keep]
        dropped += int((~keep).sum())
        which.append(n)
    return (f"trimmed to t = {(common - first) * 1e-9:.6g} s, the last instant all its "
            f"signals have ({dropped} later sample(s) of {', '.join(which)} dropped: a "
            "sample cut in the middle)")


def load_recording(path: str, mapping_file: Optional[str] = None, *, time_base: str = "sensor",
                   gaps: str = "nan", period: Optional[float] = None) -> Trace:
    """:func:`load_recording_checked` without the findings (the one reader)."""
    return load_recording_checked(path, mapping_file, time_base=time_base, gaps=gaps,
                                  period=period)[0]


def load_recording_checked(path: str, mapping_file: Optional[str] = None, *,
                           time_base: str = "sensor", gaps: str = "nan",
                           period: Optional[float] = None,
                           spring_rate: Optional[float] = None
                           ) -> Tuple[Trace, List[Finding]]:
    """The one reader: a bag directory, an ``.mcap`` file or an ``.npz`` trace -> :class:`Trace`.

    ``mapping_file`` maps a foreign bag's topics to the contract's signals (module docstring);
    ``time_base``, ``gaps`` and ``period`` are :func:`trace_from_recording`'s. An ``.npz``
    trace is returned as saved. Raises :class:`RecordingError` (one line, with the path) for
    anything unusable; returns the trace and its data faults
    (:mod:`~tvc_estimator.recording.quality`: gaps, duplicated stamps, NaN, cut short, ...;
    ``spring_rate``: the model's, for the positions' scale, default the paper's).
    """
    scale = {} if spring_rate is None else {"spring_rate": spring_rate}
    if not os.path.exists(path):
        raise RecordingError(f"{path}: no such recording")
    if path.endswith(".npz"):
        trace = load_trace(path)
        return trace, check_trace(path, trace, **scale)
    if not (os.path.isdir(path) or path.endswith((".mcap", ".db3"))):
        raise RecordingError(f"{path}: unknown recording format (expected .npz or a rosbag2 "
                             "bag)")
    mapping, scales, desc = load_mapping(mapping_file)
    try:
        rec = read_bag(path, mapping)
    except BagError as exc:
        raise RecordingError(str(exc)) from None
    trimmed = trim_partial_end(rec, desc)
    trace = trace_from_recording(rec, scales, desc, time_base=time_base, gaps=gaps,
                                 period=period)
    return trace, (check_recording(rec, trimmed=trimmed)
                   + check_trace(path, trace, time_checks=False, **scale,
                                 trimmed="" if rec.info.get("incomplete") else trimmed))
