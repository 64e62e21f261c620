"""The plant node's ``/diagnostics`` report, as plain data (no rclpy): what the drive's limits
and the hard stops did, and how the commands arrived (lockstep waits, missed answers and
held voltages, foreign voltages dropped).

:class:`DriveLimitCounter` counts, per step, what the simulator does not count itself (the
voltage clip and the hard-stop contacts); :class:`PlantSnapshot` is the node's counters at one
report; :func:`plant_statuses` turns two snapshots into the statuses. The conventions (names,
levels, units in the keys, the report rate) are :mod:`tvc_common.diagnostic_status`'s; the
node converts and publishes (:mod:`tvc_plant_sim.plant_node`).

Levels, by what happened since the previous report:

* drive limits: ERROR on a non-finite command (given 0 V) or a hard-stop contact (the stroke
  limit of the controller should keep the nut off the stops); WARN when the voltage limit
  clipped a command or the current limit folded the voltage back; else OK.
* commands: ERROR when a real-time period got 0 V (no answer within ``hold_periods``: the loop
  was open) or a lockstep sample has waited :data:`STALL_WAIT` wall s for its answer; WARN on a
  lockstep sample re-sent after ``resend_timeout``, a real-time period that held an older
  answer, or a foreign voltage dropped; else OK.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional

from tvc_common.diagnostic_status import Level, Status, increase, status, worst
from tvc_plant_sim.simulator import PlantSimulator

__all__ = ["STALL_WAIT", "DriveLimitCounter", "PlantSnapshot", "plant_statuses"]

#: Wall s an unanswered lockstep sample may wait before the report calls the lockstep stalled.
STALL_WAIT = 5.0


class DriveLimitCounter:
    """Per step: the commands the drive's voltage limit clipped, and the hard-stop contacts.

    The simulator counts the current limit's fold-backs (``current_limited``, per sub-step)
    and the non-finite commands (``rejected_commands``) itself; these two it does not.
    Contacts are seen at the sample instants (the end of each period), with the hard-stop
    element's own test (:class:`tvc_plant_sim.nonlinear.HardStop`: the body beyond
    ``limit``): a bounce shorter than a period between two samples is not counted.
    """

    def __init__(self) -> None:
        self.voltage_clipped_periods = 0    # finite commands beyond +-voltage_limit
        self.hard_stop_contacts = 0         # contacts begun (a sample in contact after one not)
        self.hard_stop_contact_samples = 0  # samples in contact
        self._in_contact = False

    def observe(self, command: float, sim: PlantSimulator) -> None:
        """After ``sim.step(command)``: count the clip of ``command`` and the contact at the
        sample just reached."""
        # the drive clips exactly these (simulator.drive_input); a non-finite one is refused
        if math.isfinite(command) and abs(command) > sim.params.voltage_limit:
            self.voltage_clipped_periods += 1
        contact = False
        for el in sim.elements:
            if el.name == "hard_stop":
                contact = abs(sim.x[sim.structure.pos(el.body)]) > el.limit
        if contact:
            self.hard_stop_contact_samples += 1
            if not self._in_contact:
                self.hard_stop_contacts += 1
        self._in_contact = contact


@dataclass(frozen=True)
class PlantSnapshot:
    """The plant node's counters at one report (totals of the run so far)."""

    real_time: bool
    started: bool
    done: bool
    sim_time_s: float
    voltage_limit_V: float
    drive_current_limit_A: float
    hard_stop_m: float
    resend_timeout_s: float
    #: lockstep: wall s the sample last published has waited for its answer (0: not waiting)
    answer_wait_s: float
    voltage_clipped_periods: int
    current_limited_substeps: int
    hard_stop_contacts: int
    hard_stop_contact_samples: int
    nonfinite_command_periods: int
    #: lockstep: samples published again after ``resend_timeout`` without an answer
    resent_samples: int
    #: voltages not stepping the plant (late, duplicate, stray; the foreign ones included)
    ignored_voltage_messages: int
    foreign_voltage_messages: int
    #: real time: periods without the answer to the sample just published (an older held)
    missed_answer_periods: int
    #: real time: periods at 0 V (no answer within hold_periods, or command_timeout)
    zero_voltage_periods: int


def _drive_limits(now: PlantSnapshot, before: Optional[PlantSnapshot], node: str,
                  hardware_id: str) -> Status:
    new = {n: increase(now, before, n) for n in (
        "nonfinite_command_periods", "hard_stop_contacts", "hard_stop_contact_samples",
        "voltage_clipped_periods", "current_limited_substeps")}
    parts = []
    if new["nonfinite_command_periods"]:
        parts.append((Level.ERROR, f"{new['nonfinite_command_periods']} non-finite commands "
                                   "given 0 V"))
    if new["hard_stop_contact_samples"]:
        parts.append((Level.ERROR, f"hard stop at {now.hard_stop_m:g} m hit "
                                   f"({new['hard_stop_contacts']} contacts, "
                                   f"{new['hard_stop_contact_samples']} samples)"))
    if new["voltage_clipped_periods"]:
        parts.append((Level.WARN, f"voltage limit {now.voltage_limit_V:g} V clipped "
                                  f"{new['voltage_clipped_periods']} commands"))
    if new["current_limited_substeps"]:
        parts.append((Level.WARN, f"current limit {now.drive_current_limit_A:g} A acted on "
                                  f"{new['current_limited_substeps']} sub-steps"))
    message = "; ".join(m for _, m in parts) or "within the drive's limits"
    return status(node, "drive limits", worst(lv for lv, _ in parts), message, hardware_id, {
        "sim_time_s": now.sim_time_s,
        "voltage_limit_V": now.voltage_limit_V,
        "drive_current_limit_A": now.drive_current_limit_A,
        "hard_stop_m": now.hard_stop_m,
        "voltage_clipped_periods": now.voltage_clipped_periods,
        "current_limited_substeps": now.current_limited_substeps,
        "hard_stop_contacts": now.hard_stop_contacts,
        "hard_stop_contact_samples": now.hard_stop_contact_samples,
        "nonfinite_command_periods": now.nonfinite_command_periods,
    })


def _commands(now: PlantSnapshot, before: Optional[PlantSnapshot], node: str,
              hardware_id: str) -> Status:
    new = {n: increase(now, before, n) for n in (
        "resent_samples", "foreign_voltage_messages", "missed_answer_periods",
        "zero_voltage_periods")}
    mode = "real time" if now.real_time else "lockstep"
    parts = []
    if not now.started:
        state = "stopped before starting" if now.done else "waiting for the peers"
    else:
        state = "run done" if now.done else "running"
    if now.real_time:
        if new["zero_voltage_periods"]:
            parts.append((Level.ERROR, f"{new['zero_voltage_periods']} periods at 0 V (no "
                                       "answer in time: the loop was open)"))
        if new["missed_answer_periods"]:
            parts.append((Level.WARN, f"{new['missed_answer_periods']} periods without their "
                                      "answer"))
    else:
        if now.started and not now.done and now.answer_wait_s >= STALL_WAIT:
            parts.append((Level.ERROR, f"lockstep stalled: no answer to t={now.sim_time_s:.6f} "
                                       f"s for {now.answer_wait_s:.1f} s"))
        if new["resent_samples"]:
            parts.append((Level.WARN, f"{new['resent_samples']} samples re-sent (no answer "
                                      f"within {now.resend_timeout_s:g} s)"))
    if new["foreign_voltage_messages"]:
        parts.append((Level.WARN, f"{new['foreign_voltage_messages']} foreign voltages dropped"))
    message = "; ".join([f"{mode}, {state}"] + [m for _, m in parts])
    return status(node, "commands", worst(lv for lv, _ in parts), message, hardware_id, {
        "mode": mode,
        "state": state,
        "sim_time_s": now.sim_time_s,
        "resend_timeout_s": now.resend_timeout_s,
        "answer_wait_s": now.answer_wait_s,
        "resent_samples": now.resent_samples,
        "ignored_voltage_messages": now.ignored_voltage_messages,
        "foreign_voltage_messages": now.foreign_voltage_messages,
        "missed_answer_periods": now.missed_answer_periods,
        "zero_voltage_periods": now.zero_voltage_periods,
    })


def plant_statuses(now: PlantSnapshot, before: Optional[PlantSnapshot], node: str,
                   hardware_id: str) -> List[Status]:
    """The plant's statuses (``"<node>: drive limits"``, ``"<node>: commands"``), leveled by
    what happened between ``before`` (None: the start of the run) and ``now``."""
    return [_drive_limits(now, before, node, hardware_id),
            _commands(now, before, node, hardware_id)]
