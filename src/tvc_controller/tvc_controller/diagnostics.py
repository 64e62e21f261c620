"""The controller node's ``/diagnostics`` report, as plain data (no rclpy): its watchdog, the
limits its commands ran into, and the inputs it refused or missed.

:class:`ControllerCounters` counts, per answer, what the core's output says
(:class:`~tvc_controller.controller.ControllerOutput`: the clamps it reached, the faults it
reported, read by the fault texts the core documents); :class:`ControllerSnapshot` is the
node's counters at one report; :func:`controller_statuses` turns two snapshots into the
statuses. Conventions (names, levels, units in the keys, the report rate):
:mod:`tvc_common.diagnostic_status`; the node converts and publishes
(:mod:`tvc_controller.controller_node`).

Levels, by what happened since the previous report:

* watchdog: ERROR while tripped (real time: no sensor samples for ``watchdog_timeout``, 0 V
  published, the core reset); else OK. In lockstep there is no wall watchdog: the plant
  waits for every answer (and re-sends), so OK with that said.
* limits: WARN when a command sat at its clamp (position command at ``stroke_limit``, current
  command at ``current_limit``, voltage at ``voltage_limit``); else OK.
* inputs: ERROR on a non-finite sensor value (the core answered 0 V) or an internal overflow
  (the core dropped to OFF); WARN on a refused setpoint, a sample whose stamp was off the
  period grid (answered 0 V), real-time samples skipped, or samples dropped as foreign or out
  of the stamp window; else OK.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional

from tvc_common.diagnostic_status import Level, Status, increase, status, worst
from tvc_controller.controller import ControllerOutput, Mode
from tvc_controller.parameters import ControllerParameters

__all__ = ["ControllerCounters", "ControllerSnapshot", "controller_statuses"]

#: Fault prefixes of :meth:`tvc_controller.controller.Controller.step` -> the count they add to
#: (its module docstring lists them; "internal non-finite" before "non-finite").
_FAULT_COUNTS = (("internal non-finite", "internal_fault_samples"),
                 ("non-finite ", "nonfinite_sensor_samples"),
                 ("setpoint refused", "refused_setpoint_samples"))


@dataclass
class ControllerCounters:
    """What the node's answers did, counted per answered sample (totals of the run)."""

    position_clipped_samples: int = 0     # position command at +-stroke_limit
    current_saturated_samples: int = 0    # current command at +-current_limit
    voltage_saturated_samples: int = 0    # voltage at +-voltage_limit
    nonfinite_sensor_samples: int = 0     # a needed sensor not finite: 0 V, laws held
    internal_fault_samples: int = 0       # a law overflowed: 0 V, core to OFF
    refused_setpoint_samples: int = 0     # a non-finite or invalid setpoint: the last kept
    period_fault_samples: int = 0         # stamp off the period grid (or a period skipped in
    #                                       lockstep): answered 0 V, the lockstep not moved
    missed_samples: int = 0               # real time: samples between two answered ones
    watchdog_trips: int = 0

    def count_output(self, out: ControllerOutput, params: ControllerParameters) -> None:
        """Count one answer of the core (``out`` of ``Controller.step`` with ``params``)."""
        for part in out.fault.split("; ") if out.fault else ():
            for prefix, name in _FAULT_COUNTS:
                if part.startswith(prefix):
                    setattr(self, name, getattr(self, name) + 1)
                    break
        if out.mode is Mode.POSITION and abs(out.position_command) >= params.stroke_limit:
            self.position_clipped_samples += 1
        if out.mode is not Mode.OFF and abs(out.current_command) >= params.current_limit:
            self.current_saturated_samples += 1
        # the clamps return the limit itself, so "at the limit" is exact
        if math.isfinite(out.voltage) and abs(out.voltage) >= params.voltage_limit:
            self.voltage_saturated_samples += 1

    def count_gap(self, stamp_ns: int, last_ns: Optional[int], period_ns: int) -> None:
        """An answer to ``stamp_ns`` after one to ``last_ns`` (None: the first): count the
        samples of the period grid between them that got no answer."""
        if last_ns is not None and stamp_ns > last_ns + period_ns:
            self.missed_samples += (stamp_ns - last_ns) // period_ns - 1


@dataclass(frozen=True)
class ControllerSnapshot:
    """The controller node's counters at one report (totals of the run so far)."""

    real_time: bool
    sim_time_s: float                   # stamp of the last answered sample
    answered_samples: int
    #: wall s since the last sensor sample (inf: none yet)
    sample_age_s: float
    watchdog_timeout_s: float
    watchdog_tripped: bool
    stroke_limit_m: float
    current_limit_A: float
    voltage_limit_V: float
    counters: ControllerCounters
    foreign_samples: int                # not the run's id: dropped
    out_of_window_samples: int          # stamped beyond stamp_window: dropped
    stale_samples: int                  # older than the last answer: ignored
    resent_answer_messages: int         # cached answers re-sent to a re-sent sample


def _new(now: ControllerSnapshot, before: Optional[ControllerSnapshot], name: str) -> int:
    if hasattr(now.counters, name):
        return increase(now.counters, before.counters if before else None, name)
    return increase(now, before, name)


def _watchdog(now: ControllerSnapshot, before: Optional[ControllerSnapshot], node: str,
              hardware_id: str) -> Status:
    if not now.real_time:
        level, state = Level.OK, "lockstep: no wall watchdog (the plant waits for each answer)"
    elif now.watchdog_tripped:
        level, state = Level.ERROR, (f"tripped: no sensor samples for "
                                     f"{now.watchdog_timeout_s:g} s, 0 V")
    elif not math.isfinite(now.sample_age_s):
        level, state = Level.OK, "armed: waiting for the first sample"
    else:
        level, state = Level.OK, "armed"
    trips = _new(now, before, "watchdog_trips")
    message = state + (f"; tripped {trips} times" if trips and now.real_time else "")
    return status(node, "watchdog", level, message, hardware_id, {
        "mode": "real time" if now.real_time else "lockstep",
        "state": "tripped" if now.watchdog_tripped else "armed" if now.real_time else "off",
        "sim_time_s": now.sim_time_s,
        "watchdog_timeout_s": now.watchdog_timeout_s,
        "sample_age_s": now.sample_age_s,
        "watchdog_trips": now.counters.watchdog_trips,
    })


def _limits(now: ControllerSnapshot, before: Optional[ControllerSnapshot], node: str,
            hardware_id: str) -> Status:
    c = now.counters
    parts = []
    for name, what, limit in (
            ("position_clipped_samples", "position command at", f"{now.stroke_limit_m:g} m"),
            ("current_saturated_samples", "current command at", f"{now.current_limit_A:g} A"),
            ("voltage_saturated_samples", "voltage at", f"{now.voltage_limit_V:g} V")):
        n = _new(now, before, name)
        if n:
            parts.append(f"{what} {limit} on {n} samples")
    return status(node, "limits", Level.WARN if parts else Level.OK,
                  "; ".join(parts) or "commands within their limits", hardware_id, {
                      "sim_time_s": now.sim_time_s,
                      "stroke_limit_m": now.stroke_limit_m,
                      "current_limit_A": now.current_limit_A,
                      "voltage_limit_V": now.voltage_limit_V,
                      "answered_samples": now.answered_samples,
                      "position_clipped_samples": c.position_clipped_samples,
                      "current_saturated_samples": c.current_saturated_samples,
                      "voltage_saturated_samples": c.voltage_saturated_samples,
                  })


def _inputs(now: ControllerSnapshot, before: Optional[ControllerSnapshot], node: str,
            hardware_id: str) -> Status:
    c = now.counters
    parts = []
    for name, level, what in (
            ("nonfinite_sensor_samples", Level.ERROR, "non-finite sensor samples (0 V)"),
            ("internal_fault_samples", Level.ERROR, "internal overflows (core to OFF)"),
            ("refused_setpoint_samples", Level.WARN, "setpoints refused (last valid kept)"),
            ("period_fault_samples", Level.WARN, "samples off the period grid (0 V)"),
            ("missed_samples", Level.WARN, "samples skipped"),
            ("foreign_samples", Level.WARN, "foreign samples dropped"),
            ("out_of_window_samples", Level.WARN, "samples beyond stamp_window dropped")):
        n = _new(now, before, name)
        if n:
            parts.append((level, f"{n} {what}"))
    return status(node, "inputs", worst(lv for lv, _ in parts),
                  "; ".join(m for _, m in parts) or "every input used", hardware_id, {
                      "sim_time_s": now.sim_time_s,
                      "answered_samples": now.answered_samples,
                      "nonfinite_sensor_samples": c.nonfinite_sensor_samples,
                      "internal_fault_samples": c.internal_fault_samples,
                      "refused_setpoint_samples": c.refused_setpoint_samples,
                      "period_fault_samples": c.period_fault_samples,
                      "missed_samples": c.missed_samples,
                      "foreign_samples": now.foreign_samples,
                      "out_of_window_samples": now.out_of_window_samples,
                      "stale_samples": now.stale_samples,
                      "resent_answer_messages": now.resent_answer_messages,
                  })


def controller_statuses(now: ControllerSnapshot, before: Optional[ControllerSnapshot],
                        node: str, hardware_id: str) -> List[Status]:
    """The controller's statuses (``"<node>: watchdog"``, ``"<node>: limits"``,
    ``"<node>: inputs"``), leveled by what happened between ``before`` (None: the start)
    and ``now``."""
    return [_watchdog(now, before, node, hardware_id), _limits(now, before, node, hardware_id),
            _inputs(now, before, node, hardware_id)]
