"""The nodes' ``/diagnostics`` reports as plain data (no rclpy): a :class:`Status` per component,
with a level, a short message and key/values, from which a node builds
``diagnostic_msgs/DiagnosticArray`` (:func:`tvc_common.ros_runtime.diagnostic_array`).

The convention is ROS's (``diagnostic_updater``, read by ``rqt_robot_monitor``,
``diagnostic_aggregator`` and Foxglove): status name ``"<node name>: <component>"``, level
OK / WARN / ERROR (STALE is the aggregator's, never sent), ``hardware_id`` the run's id.

Keys carry their unit at the end: an SI unit symbol (``sim_time_s``, ``voltage_limit_V``,
``drive_current_limit_A``, ``hard_stop_m``) or, for counts, the thing counted
(``..._samples``, ``..._periods``, ``..._substeps``, ``..._messages``, ``..._contacts``,
``..._trips``); a few keys hold text (:data:`TEXT_KEYS`). :func:`status` refuses any other key,
so a key without its unit cannot reach the topic. Values are text (the message's type):
integers as such, floats to 6 significant digits, ``inf`` for a limit that is off.

When the nodes report (the one rate, :data:`REPORT_PERIOD`): every wall second, on a
steady-clock timer, whatever sim time does; and once more at the end of a run, summing up the
whole run. Wall, not sim time: in lockstep sim time runs at whatever rate the loop achieves
(faster or slower than wall time) and stands still while the plant waits for an answer, so a
sim-time 1 Hz would flood a monitor in a fast run and fall silent exactly when the lockstep
stalls; and the monitors' staleness (``diagnostic_aggregator``, rqt) is measured in wall time.
The sim time reached is in every status (``sim_time_s``); ``header.stamp`` is wall time, as
``diagnostic_updater`` stamps it.

Levels are decided by what happened since the previous report (a monitor shows the condition
now: a current limit that acted once a minute ago is not a WARN for ever); the counts are the
run's totals. The final report's window is the whole run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Iterable, Mapping, Optional, Tuple

__all__ = ["Level", "Status", "REPORT_PERIOD", "UNIT_SUFFIXES", "COUNT_SUFFIXES", "TEXT_KEYS",
           "key_has_unit", "value_text", "status", "worst", "increase"]

#: Wall seconds between two reports of a node (module docstring: why wall time).
REPORT_PERIOD = 1.0


class Level(IntEnum):
    """``diagnostic_msgs/DiagnosticStatus`` levels (the message's byte values)."""

    OK = 0
    WARN = 1
    ERROR = 2


#: Key endings that are SI units (``_V`` before ``_s``: each key ends in exactly one).
UNIT_SUFFIXES = ("_s", "_V", "_A", "_m", "_Hz")
#: Key endings that name what a count counts.
COUNT_SUFFIXES = ("_samples", "_periods", "_substeps", "_messages", "_contacts", "_trips")
#: Keys whose value is text, not a quantity.
TEXT_KEYS = ("mode", "state", "run_id")


def key_has_unit(key: str) -> bool:
    """Whether ``key`` ends in a unit (:data:`UNIT_SUFFIXES`), a counted thing
    (:data:`COUNT_SUFFIXES`) or is one of the :data:`TEXT_KEYS`."""
    return key in TEXT_KEYS or key.endswith(UNIT_SUFFIXES + COUNT_SUFFIXES)


def value_text(value: Any) -> str:
    """A key's value as the message's text: ``bool`` as ``true``/``false``, ``int`` as is,
    ``float`` to 6 significant digits (``inf``, ``nan`` spelled so), anything else ``str``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else str(value)
    return str(value)


@dataclass(frozen=True)
class Status:
    """One component's report: a ``diagnostic_msgs/DiagnosticStatus`` as plain data."""

    name: str
    level: Level
    message: str
    hardware_id: str
    values: Tuple[Tuple[str, str], ...]

    def value(self, key: str) -> str:
        """The value of ``key`` (KeyError if the status has none)."""
        for k, v in self.values:
            if k == key:
                return v
        raise KeyError(f"{self.name}: no key {key!r}")


def status(node: str, component: str, level: Level, message: str, hardware_id: str,
           values: Mapping[str, Any]) -> Status:
    """The :class:`Status` named ``"<node>: <component>"``; ``values`` in order.

    Raises ``ValueError`` for a key without its unit (:func:`key_has_unit`): a programming
    error, caught by the tests of each node's report.
    """
    bad = [k for k in values if not key_has_unit(k)]
    if bad:
        raise ValueError(f"diagnostic keys without a unit ending: {', '.join(bad)} (end them in "
                         f"one of {', '.join(UNIT_SUFFIXES + COUNT_SUFFIXES)})")
    return Status(f"{node}: {component}", Level(level), message, hardware_id,
                  tuple((k, value_text(v)) for k, v in values.items()))


def worst(levels: Iterable[Level]) -> Level:
    """The highest of ``levels`` (OK if none)."""
    return max(levels, default=Level.OK)


def increase(now: Any, before: Optional[Any], name: str) -> int:
    """How much the count ``name`` of the snapshot ``now`` grew since ``before`` (None: since
    the start, i.e. its value)."""
    return getattr(now, name) - (getattr(before, name) if before is not None else 0)

