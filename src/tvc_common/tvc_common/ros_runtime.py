"""What every node of the suite needs from rclpy, in one place: the topic contract as rclpy
objects (message classes by type name, the contract's QoS profiles as ``QoSProfile``), the
node's parameters declared from its overrides, the executor and the spin, the stop flag that
lets a node flush before it exits, the one-line error, and the ``/diagnostics`` message of a
node's statuses.

Imports rclpy: nodes only. The pure cores never import this module.
"""

from __future__ import annotations

import importlib
import signal
import time
from typing import Any, Callable, Collection, Dict, Iterable, List, Optional

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future

from tvc_common.contract import QOS_PROFILES
from tvc_common.diagnostic_status import Status

#: Parameters rclpy declares on every node itself (its time source, its type description
#: service), whether they were given or not.
RCLPY_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})
#: Overrides rclpy reads only for publishers and subscriptions created with QoS overriding
#: options (none here); accepted and ignored, as rclpy does.
QOS_OVERRIDES_PREFIX = "qos_overrides."
#: Wall seconds per executor spin; the spin is renewed until its future is done.
SPIN_SLICE = 3600.0


def message_class(msgtype: str):
    """``"sensor_msgs/msg/JointState"`` -> the rclpy message class."""
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def diagnostic_array(statuses: Iterable[Status],
                     stamp_ns: Optional[int] = None) -> DiagnosticArray:
    """``statuses`` (:mod:`tvc_common.diagnostic_status`) as the ``/diagnostics`` message,
    ``header.stamp`` = ``stamp_ns`` (default: wall time now, as ``diagnostic_updater``
    stamps it)."""
    msg = DiagnosticArray()
    sec, nsec = divmod(time.time_ns() if stamp_ns is None else int(stamp_ns), 1_000_000_000)
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
    msg.status = [DiagnosticStatus(level=bytes([int(s.level)]), name=s.name,
                                   message=s.message, hardware_id=s.hardware_id,
                                   values=[KeyValue(key=k, value=v) for k, v in s.values])
                  for s in statuses]
    return msg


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


# ------------------------------------------------------------------------------------------
# Parameters
# ------------------------------------------------------------------------------------------
# A node that refuses unknown parameters is created with
# ``automatically_declare_parameters_from_overrides=True``: every override it was given is then
# a declared parameter (rclpy's public view of the overrides). It declares its own parameters
# with declare_with_descriptor, then asks unknown_parameters for the overrides left over.


def given_parameters(node: Node) -> Dict[str, Any]:
    """Name -> value of the overrides (command line, parameters files) the node was given.

    Call it on a node created with ``automatically_declare_parameters_from_overrides=True``
    before it declares its own parameters: then every declared parameter is an override,
    except :data:`RCLPY_PARAMETERS`, which are listed whether given or not.
    """
    return {name: p.value for name, p in node.get_parameters_by_prefix("").items()}


def declare_with_descriptor(node: Node, name: str, default: Any,
                            descriptor: ParameterDescriptor) -> Parameter:
    """Declare ``name`` with ``default`` and ``descriptor``; an override wins over
    ``default`` and is checked against ``descriptor`` (as ``declare_parameter`` does).

    A declaration made from the overrides (without descriptor) is replaced. Raises what
    ``declare_parameter`` raises for a value the descriptor refuses.
    """
    if node.has_parameter(name):
        node.undeclare_parameter(name)
    return node.declare_parameter(name, default, descriptor)


def unknown_parameters(node: Node, known: Collection[str]) -> List[str]:
    """Declared parameters that are neither ``known`` nor rclpy's own, sorted: on a node
    created with ``automatically_declare_parameters_from_overrides=True``, the overrides it
    has no parameter for (``qos_overrides.*`` aside)."""
    return sorted(n for n in node.get_parameters_by_prefix("")
                  if n not in known and n not in RCLPY_PARAMETERS
                  and not n.startswith(QOS_OVERRIDES_PREFIX))


# ------------------------------------------------------------------------------------------
# Executor, spin, stop
# ------------------------------------------------------------------------------------------


def make_executor(context: Optional[Context] = None) -> Any:
    """The EventsExecutor (about 1.5x the SingleThreadedExecutor here), else the default."""
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    except ImportError:  # pragma: no cover - an rclpy without the experimental executor
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)


def wall_timer(node: Node, period: float, callback: Callable[[], None]) -> Any:
    """A timer of ``node`` every ``period`` wall seconds (steady clock): the node's own clock
    may be the plant's sim time, which stands still while the lockstep waits."""
    return node.create_timer(period, callback, clock=Clock(clock_type=ClockType.STEADY_TIME))


def spin_until_done(executor: Any, future: Future, context: Optional[Context] = None) -> None:
    """Run the executor's callbacks until ``future`` is done.

    Spun without a timeout, the EventsExecutor of this rclpy ran none of the nodes' timers
    (checked here), so it is spun in long slices. Raises ``ExternalShutdownException`` if
    the context is shut down first.
    """
    context = context or rclpy.get_default_context()
    while not future.done():
        if not context.ok():
            raise ExternalShutdownException()
        executor.spin_until_future_complete(future, timeout_sec=SPIN_SLICE)


class StopFlag:
    """SIGINT/SIGTERM set :attr:`stop` (so the node can flush and exit cleanly) and call the
    callbacks given to :meth:`notify`; a second signal raises KeyboardInterrupt.

    A signal handler runs in the main thread between two Python instructions, so while the
    executor waits in C++ it runs at the next callback: a node that must notice the flag
    while idle keeps a timer.
    """

    def __init__(self) -> None:
        self.stop = False
        self._callbacks: List[Callable[[], None]] = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def notify(self, callback: Callable[[], None]) -> None:
        """Call ``callback`` (no arguments; it should only set a flag) on the first signal,
        or now if it came already."""
        self._callbacks.append(callback)
        if self.stop:
            callback()

    def _handler(self, signum: int, frame: Any) -> None:
        if self.stop:
            raise KeyboardInterrupt
        self.stop = True
        for callback in self._callbacks:
            callback()


def one_line(exc: BaseException) -> str:
    """The first line of an exception's message, whitespace folded (for a node's log)."""
    text = str(exc).strip().splitlines()
    return " ".join(text[0].split()) if text else type(exc).__name__
