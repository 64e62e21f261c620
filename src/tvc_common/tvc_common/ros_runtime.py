"""What every node of the suite needs from rclpy, in one place: the topic contract as rclpy
objects (message classes by type name, the contract's QoS profiles as ``QoSProfile``), the
executor and how to spin it until a node's run is done, the stop flag that lets a node flush
before it exits, and the one-line error.

Imports rclpy: nodes only. The pure cores never import this module.
"""

from __future__ import annotations

import importlib
import signal
from typing import Any, Optional

import rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from tvc_common.contract import QOS_PROFILES


def message_class(msgtype: str):
    """``"sensor_msgs/msg/JointState"`` -> the rclpy message class."""
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def contract_qos(profile: str, depth: Optional[int] = None) -> QoSProfile:
    """The named contract profile; ``depth`` overrides its history depth (readers that must
    not lose samples keep a deeper history than the writers)."""
    reliable, transient_local, default_depth = QOS_PROFILES[profile]
    return QoSProfile(history=HistoryPolicy.KEEP_LAST,
                      depth=default_depth if depth is None else depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable
                      else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if transient_local
                      else DurabilityPolicy.VOLATILE)


def make_executor() -> Any:
    """The EventsExecutor (about 1.5x the SingleThreadedExecutor here), else the default."""
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    except ImportError:  # pragma: no cover - an rclpy without the experimental executor
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor()


class StopFlag:
    """SIGINT/SIGTERM set :attr:`stop` (so the node can flush and exit cleanly); a second
    signal raises KeyboardInterrupt."""

    def __init__(self) -> None:
        self.stop = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def _handler(self, signum: int, frame: Any) -> None:
        if self.stop:
            raise KeyboardInterrupt
        self.stop = True


def one_line(exc: BaseException) -> str:
    """The first line of an exception's message, whitespace folded (for a node's log)."""
    text = str(exc).strip().splitlines()
    return " ".join(text[0].split()) if text else type(exc).__name__


#: Wall seconds of one :func:`spin_until_done` slice.
SPIN_SLICE = 1.0


def spin_until_done(executor: Any, future: Any, context: Optional[Any] = None) -> None:
    """Run ``executor``'s callbacks until ``future`` is done (a node's end of run); a context
    shut down meanwhile raises ``ExternalShutdownException``, as any spin does.

    The EventsExecutor of rclpy 7.1 (Jazzy) never returns from ``spin_until_future_complete``
    without a timeout, even once the future is done (and it spins a core meanwhile), so it is
    given slices of :data:`SPIN_SLICE` s; a done future returns at once either way.
    """
    while not future.done() and rclpy.ok(context=context):
        executor.spin_until_future_complete(future, timeout_sec=SPIN_SLICE)
