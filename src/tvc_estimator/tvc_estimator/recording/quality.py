"""What a recording lacks or holds that no analysis may take for physics: data faults.

One place for every check of a recording's data, each a :class:`Finding` (kind, signal,
where in time, how many, one line naming the recording): gaps and dropped messages,
duplicated stamps (which sample was kept), NaN stretches, a recording cut short or too short,
and positions whose scale is implausible for the rig (an inch/metre mix-up). The tools print
one line per finding; ``tvc-estimate`` refuses a recording with an ``error`` finding and uses
the others flagged; ``tvc-diagnose`` reports them as data faults at ``where: sensors``.

:func:`check_recording` reads a bag's stamps (:class:`~tvc_estimator.recording.bag.Recording`:
what the trace's interpolation or hold would hide), :func:`check_trace` the trace any
recording becomes (an ``.npz`` has only that).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from tvc_common import paper
from tvc_common.trace import Trace
from tvc_estimator.recording.bag import Recording

__all__ = ["Finding", "KINDS", "MIN_DURATION_S", "check_recording", "check_trace",
           "unit_mixup"]

#: The kinds of finding, and what each means.
KINDS = {
    "gap": "no sample for longer than GAP_FACTOR sample periods (dropped messages, a stall)",
    "duplicate_stamps": "two or more samples with one stamp (the first received is kept)",
    "nan": "samples that are NaN or infinite",
    "cut_short": "the recording ends before its described duration, or was recovered",
    "too_short": "shorter than any experiment can use",
    "implausible_scale": "values impossible on the rig in SI (an inch/metre mix-up)",
}
#: A stamp interval longer than this many median intervals is a gap (as the reader's).
GAP_FACTOR = 1.5
#: The shortest recording any analysis of the suite uses [s] (the hammer run: 0.5 s).
MIN_DURATION_S = 0.25
#: Position signals and how far beyond the hard stops they may read before the scale is
#: impossible (a sensor offset, the pot's range: 2x the stops).
POSITIONS = ("actuator_position", "pendulum_position", "position_command")
POSITION_MARGIN = 2.0
#: Unit factors a value off by which is a unit mix-up, not physics (value / SI value).
UNIT_FACTORS = {"inches": 1.0 / paper.INCH, "millimetres": 1.0e3}


@dataclass(frozen=True)
class Finding:
    """One data fault: ``kind`` (:data:`KINDS`), the recording (``source``) and ``signal``
    ("" for the whole recording), ``severity`` (``error``: not usable as it is; ``warning``:
    used, flagged), when (``t_start``, ``t_end`` [s from the recording's start]), how many
    samples (``count``), and ``message``, the one line a tool prints."""

    kind: str
    source: str
    signal: str
    severity: str
    message: str
    t_start: Optional[float] = None
    t_end: Optional[float] = None
    count: int = 0

    def to_json(self) -> Dict[str, Any]:
        """The finding as JSON-able data."""
        return asdict(self)


def _runs(mask: np.ndarray) -> List[tuple]:
    """(start, stop) index pairs of the True runs of ``mask``."""
    if not mask.any():
        return []
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _gaps(source: str, signal: str, t: np.ndarray, t0: float) -> List[Finding]:
    if t.size < 3:
        return []
    dt = np.diff(t)
    med = float(np.median(dt))
    if not med > 0:
        return []
    big = np.flatnonzero(dt > GAP_FACTOR * med)
    if big.size == 0:
        return []
    missing = int(np.sum(np.round(dt[big] / med) - 1))
    worst = int(big[np.argmax(dt[big])])
    return [Finding("gap", source, signal, "warning",
                    f"{source}: {signal}: {big.size} gap(s), about {missing} sample(s) missing "
                    f"(dropped messages?); the longest {dt[worst] * 1e3:.3g} ms at "
                    f"t = {t[worst] - t0:.6g} s",
                    float(t[big[0]] - t0), float(t[big[-1] + 1] - t0), missing)]


def _nan(source: str, signal: str, t: np.ndarray, x: np.ndarray, t0: float
         ) -> List[Finding]:
    bad = ~np.isfinite(x)
    if not bad.any() or bad.all():
        return []     # all NaN: the signal is absent, which each analysis says itself
    runs = _runs(bad)
    i0, i1 = max(runs, key=lambda r: r[1] - r[0])
    return [Finding("nan", source, signal, "warning",
                    f"{source}: {signal}: {int(bad.sum())} NaN/inf sample(s) in "
                    f"{len(runs)} stretch(es), the longest {i1 - i0} from t = "
                    f"{t[i0] - t0:.6g} s", float(t[runs[0][0]] - t0),
                    float(t[runs[-1][1] - 1] - t0), int(bad.sum()))]


def _scale(source: str, signal: str, x: np.ndarray, hard_stop: float) -> List[Finding]:
    finite = x[np.isfinite(x)]
    if finite.size == 0 or not np.isfinite(hard_stop):
        return []
    peak = float(np.max(np.abs(finite)))
    if peak <= POSITION_MARGIN * hard_stop:
        return []
    return [Finding("implausible_scale", source, signal, "error",
                    f"{source}: {signal} reaches {peak:.4g} m, beyond {POSITION_MARGIN:g}x "
                    f"the hard stops ({hard_stop:g} m): not metres (inches? millimetres?); "
                    "give the scale to SI in the mapping file (signals: ... scale:)",
                    count=int(np.sum(np.abs(finite) > POSITION_MARGIN * hard_stop)))]


def _velocity_scale(source: str, t: np.ndarray, x: np.ndarray, v: np.ndarray
                    ) -> List[Finding]:
    """The position against its own velocity signal: a ratio of 39.37 or 1000 between
    dx/dt and v is a position in inches or millimetres (or a velocity in metres of them)."""
    ok = np.isfinite(x) & np.isfinite(v)
    if ok.sum() < 10:
        return []
    with np.errstate(divide="ignore", invalid="ignore"):     # repeated times: no rate
        dxdt = np.gradient(x[ok], t[ok])
    good = np.isfinite(dxdt)
    dxdt, v = dxdt[good], v[ok][good]
    if dxdt.size < 10:
        return []
    vv = v
    if not np.sum(vv * vv) > 0 or not np.std(vv) > 0:
        return []
    ratio = float(np.sum(dxdt * vv) / np.sum(vv * vv))
    unit = unit_mixup(ratio)
    if unit is None:
        return []
    return [Finding("implausible_scale", source, "actuator_position", "error",
                    f"{source}: actuator_position changes {ratio:.4g}x as fast as "
                    f"actuator_velocity says: one of them is in {unit}, not metres; give the "
                    "scale to SI in the mapping file (signals: ... scale:)")]


#: The least share of the load cell's variance the spring's compression must explain for
#: their ratio to say anything about the positions' scale (the suite's simulated runs: braced
#: 0.9997, hammer 0.96, verification 0.92, resonance and friction 0.5-0.8; detached, the load
#: cell reads ~0 and the check says nothing; a reversal run, 0.07, neither).
SPRING_R2 = 0.5


def _spring_scale(source: str, trace: Trace, spring_rate: float) -> List[Finding]:
    """The load cell against the spring's compression ``x1 - x2`` (the transmitted force,
    ``Ft = k (x1 - x2)`` plus the spring path's damping): a slope 0.0254 or 0.001 times the
    model's ``k`` is positions in inches or millimetres. The one scale check of a recording
    without a velocity signal whose positions stay inside the stops (a braced run moves
    0.5 mm: 0.02 "m" in inches); ``x2`` is 0 where the description says braced and no
    pendulum position was recorded."""
    sig = trace.signals
    if "load_force" not in sig or "actuator_position" not in sig or not (
            np.isfinite(spring_rate) and spring_rate > 0):
        return []
    x2 = sig.get("pendulum_position")
    if x2 is None:
        rig = trace.description.get("rig") if isinstance(trace.description, dict) else None
        if not (isinstance(rig, dict) and rig.get("attachment") == "braced"):
            return []
        x2 = np.zeros(np.shape(sig["actuator_position"]))
    d = np.asarray(sig["actuator_position"], dtype=float) - np.asarray(x2, dtype=float)
    F = np.asarray(sig["load_force"], dtype=float)
    ok = np.isfinite(d) & np.isfinite(F)
    if ok.sum() < 10:
        return []
    d, F = d[ok] - np.mean(d[ok]), F[ok] - np.mean(F[ok])
    if not (np.sum(d * d) > 0 and np.sum(F * F) > 0):
        return []
    k = float(np.sum(d * F) / np.sum(d * d))
    if 1.0 - float(np.sum((F - k * d) ** 2) / np.sum(F * F)) < SPRING_R2:
        return []
    unit = unit_mixup(k / spring_rate)
    if unit is None:
        return []
    return [Finding("implausible_scale", source, "actuator_position", "error",
                    f"{source}: load_force against the spring's compression (actuator_position"
                    f" - pendulum_position) gives {k:.4g} N/m, {k / spring_rate:.4g}x the "
                    f"model's spring_rate {spring_rate:.6g} N/m: the positions look like "
                    f"{unit}, not metres; give their scale to SI in the mapping file (signals: "
                    "... scale:), or the rig's own spring_rate in --params if it is that")]


def unit_mixup(ratio: float, tolerance: float = 0.1) -> Optional[str]:
    """The unit (``"inches"``, ``"millimetres"``) whose factor ``ratio`` is within
    ``tolerance`` of (either way round: the value in that unit, or its inverse), else None."""
    if not np.isfinite(ratio) or ratio <= 0:
        return None
    for unit, factor in UNIT_FACTORS.items():
        for f in (factor, 1.0 / factor):
            if abs(ratio / f - 1.0) < tolerance:
                return unit
    return None


def check_trace(source: str, trace: Trace, *, hard_stop: float = paper.chosen("hard_stop"),
                spring_rate: float = paper.si("k"), signals: Sequence[str] = (),
                time_checks: bool = True, trimmed: str = "") -> List[Finding]:
    """The findings of a trace (``signals``: the ones to check; default all): gaps and
    duplicated times of ``t`` (unless ``time_checks`` is False: a bag's stamps are
    :func:`check_recording`'s), NaN stretches, too short, cut short against the described
    duration, positions beyond the rig's stops (a pendulum rig's: one with a pendulum or a
    load cell), position against velocity, and failing both, the load cell against the
    compression of a spring of ``spring_rate`` (the model's; default the paper's).
    ``trimmed``: what the reader cut off the end (:func:`~tvc_estimator.recording.reader.
    trim_partial_end`), said in the cut-short line."""
    t = np.asarray(trace.t, dtype=float)
    out: List[Finding] = []
    if t.size < 2:
        return [Finding("too_short", source, "", "error",
                        f"{source}: {t.size} sample(s); too short for any experiment")]
    t0 = float(t[0])
    dup = int(np.sum(np.diff(t) == 0)) if time_checks else 0
    if dup:
        out.append(Finding("duplicate_stamps", source, "", "error",
                           f"{source}: {dup} duplicated sample time(s) in t; re-export the "
                           "trace with one sample per time", count=dup))
    if time_checks:
        out += _gaps(source, "t", t, t0)
    names = list(signals) or list(trace.signals)
    # the stops bound the pendulum rig's actuator; a rigid axis (no pendulum, no load cell:
    # EMPS travels 0.2 m) has its own travel, unknown here
    pendulum_rig = any(np.isfinite(np.asarray(trace.signals[k], dtype=float)).any()
                       for k in ("pendulum_position", "load_force") if k in trace.signals)
    for name in names:
        x = trace.signals.get(name)
        if x is None:
            continue
        x = np.asarray(x, dtype=float)
        out += _nan(source, name, t, x, t0)
        if name in POSITIONS and pendulum_rig:
            out += _scale(source, name, x, hard_stop)
    if "actuator_position" in trace.signals and "actuator_velocity" in trace.signals:
        out += _velocity_scale(source, t, np.asarray(trace.signals["actuator_position"]),
                               np.asarray(trace.signals["actuator_velocity"]))
    if not any(f.kind == "implausible_scale" for f in out):     # one line per recording
        out += _spring_scale(source, trace, spring_rate)
    out += _duration(source, float(t[-1] - t0), trace.description, trimmed)
    return out


def _duration(source: str, span: float, description: Dict[str, Any], trimmed: str = ""
              ) -> List[Finding]:
    if span < MIN_DURATION_S:
        return [Finding("too_short", source, "", "error",
                        f"{source}: {span:.3g} s long; the shortest experiment needs "
                        f"{MIN_DURATION_S:g} s (record the whole experiment)", 0.0, span)]
    try:
        duration = float(description.get("duration") or 0.0)
    except (TypeError, ValueError):
        duration = 0.0
    if duration > 0 and span < 0.95 * duration - 1e-3:
        return [Finding("cut_short", source, "", "warning",
                        f"{source}: cut short: {span:.6g} s of the described {duration:.6g} s "
                        f"({100 * span / duration:.0f} %)" + (f"; {trimmed}" if trimmed
                                                              else ""), span, duration)]
    return []


def check_recording(rec: Recording, t0_ns: Optional[int] = None, trimmed: str = ""
                    ) -> List[Finding]:
    """The findings a bag's stamps show before they become a trace: duplicated stamps
    (``rec.info["duplicates"]``: the first received kept), NaN samples dropped at reading
    (``rec.info["nan_samples"]``), gaps per sensor signal, a recovered (incomplete) bag
    (``trimmed``: what the reader cut off its end, said in that line)."""
    out: List[Finding] = []
    src = rec.path
    stamps = [s for s in rec.stamps_ns.values() if len(s)]
    if t0_ns is None:
        t0_ns = int(min(int(s[0]) for s in stamps)) if stamps else 0
    t0 = t0_ns * 1e-9
    for name, (count, differing) in sorted((rec.info.get("duplicates") or {}).items()):
        out.append(Finding("duplicate_stamps", src, name, "warning",
                           f"{src}: {name}: {count} duplicated stamp(s), the first received "
                           f"of each kept ({differing} with a different value dropped)",
                           count=count))
    for name, count in sorted((rec.info.get("nan_samples") or {}).items()):
        out.append(Finding("nan", src, name, "warning",
                           f"{src}: {name}: {count} NaN sample(s) dropped (read as gaps)",
                           count=count))
    gaps: Dict[tuple, List[str]] = {}
    for name, (t, values) in rec.signals.items():
        if np.asarray(values).dtype.kind != "f" or name not in _SENSORS:
            continue
        for f in _gaps(src, name, np.asarray(t, dtype=float), t0):
            # one line for the signals that miss the same samples (whole messages dropped)
            gaps.setdefault((f.count, f.t_start, f.t_end, f.message.split(": ", 2)[2]),
                            []).append(name)
    for (count, t_start, t_end, what), names in gaps.items():
        out.append(Finding("gap", src, ", ".join(names), "warning",
                           f"{src}: {', '.join(names)}: {what}", t_start, t_end, count))
    if rec.info.get("incomplete"):
        out.append(Finding("cut_short", src, "", "warning",
                           f"{src}: cut short (recovered: "
                           f"{rec.info.get('incomplete_reason', 'incomplete')})"
                           + (f"; {trimmed}" if trimmed else "")))
    return out


#: The signals a data fault matters in (sensors and the controller's outputs logged).
_SENSORS = ("actuator_position", "actuator_velocity", "pendulum_position", "motor_current",
            "load_force", "hammer_force", "motor_voltage", "current_command")
