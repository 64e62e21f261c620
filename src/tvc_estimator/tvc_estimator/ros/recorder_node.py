"""``recorder``: records every ``/tvc/*`` topic and ``/clock`` to a rosbag2 MCAP bag
(``ros2 run tvc_estimator recorder --ros-args -p output:=bags/run1``).

Subscriptions are raw (the serialized CDR is written as received, nothing is decoded), with
the contract's QoS (``docs/topics.md``): per-step topics reliable and transient-local, so a
recorder matched a little after the plant started still gets the first samples; the reader
history is deep (100000) so a recorder that falls behind for a while loses nothing.

Log time of a message = its ``header.stamp`` (``/clock``: its clock), i.e. sim time in ns;
messages without a header (profile, requests, controller state) get the latest ``/clock``
received. Parameters:

``output``       bag directory to create (default ``bags/tvc_<wall time>``); must not exist.
``duration``     stop once ``/clock`` has reached this sim time and nothing arrived for
                 ``idle_timeout`` wall seconds (0: record until shut down).
``idle_timeout`` wall seconds of silence after ``duration`` before closing (default 0.5).
``description``  JSON object describing the run, stored as ``/tvc/description`` and in the
                 bag's metadata (a ``/tvc/description`` message received is stored too).

On SIGINT/SIGTERM it first takes every message already received (drain), then closes the
bag (index and metadata.yaml written), so a run stopped right after the plant exits is
complete. Recorder statistics go to the metadata's ``custom_data`` (``tvc_recorder``):
messages per topic, repeated stamps (re-sent samples), and samples missing per topic (gaps in
the stamps, one sample per period expected; logged as a warning, never silent).
"""

from __future__ import annotations

import json
import signal
import struct
import sys
import time
from typing import Any, Dict, List, Optional

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from tvc_common.contract import TOPICS
from tvc_common.cdr import stamp_ns
from tvc_estimator.recording.bag import BagWriter
from tvc_common.errors import BagError
from tvc_common.ros_runtime import contract_qos, message_class

NODE_NAME = "tvc_recorder"
#: Reader history depth: how far the recorder may fall behind without losing a sample.
READER_DEPTH = 100000

PARAMETERS = {
    "output": ("", "bag directory to create (default bags/tvc_<wall time>)"),
    "duration": (0.0, "sim s after which to stop, once idle (0: until shut down)"),
    "idle_timeout": (0.5, "wall s without messages, after duration, before closing"),
    "description": ("", "JSON object describing the run (stored in the bag)"),
}


def _message_class(msgtype: str):
    return message_class(msgtype)


def _reader_qos(profile: str) -> QoSProfile:
    return contract_qos(profile, READER_DEPTH if profile in ("lockstep", "state", "event")
                        else None)


class StartupError(Exception):
    """The recorder cannot start; one line."""


class RecorderNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for name, (default, desc) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(name=name,
                                                                      description=desc))
        output = str(self.get_parameter("output").value or "")
        if not output:
            output = time.strftime("bags/tvc_%Y%m%d_%H%M%S")
        self.duration = float(self.get_parameter("duration").value)
        self.idle_timeout = float(self.get_parameter("idle_timeout").value)
        if self.duration < 0 or self.idle_timeout <= 0:
            raise StartupError("duration must be >= 0 and idle_timeout > 0 (s)")
        text = str(self.get_parameter("description").value or "")
        description: Dict[str, Any] = {}
        if text:
            try:
                description = json.loads(text)
            except ValueError as exc:
                raise StartupError(f"description is not valid JSON ({exc})") from None
            if not isinstance(description, dict):
                raise StartupError("description must be a JSON object")
        try:
            self.bag = BagWriter(output, description)
        except BagError as exc:
            raise StartupError(str(exc)) from None
        self.output = output
        if description:
            self.bag.write_json("/tvc/description", description, 0)
        self._clock_ns = 0
        self._period_ns = 1 << 62          # smallest /clock step seen: the sample period
        self._last_stamp: Dict[str, int] = {}
        self._first_stamp: Dict[str, int] = {}
        self._unique: Dict[str, int] = {}
        self.repeated: Dict[str, int] = {}
        self.received = 0
        self._last_rx = time.monotonic()
        self._duration_ns = int(round(self.duration * 1e9))
        self.done = False
        self._subs = []
        for topic, spec in TOPICS.items():
            self._subs.append(self.create_subscription(
                _message_class(spec.msgtype), topic, self._callback(topic, spec.stamped),
                _reader_qos(spec.qos), raw=True))
        self.get_logger().info(f"recording {len(TOPICS)} topics to {output}")

    def _callback(self, topic: str, stamped: bool):
        """The raw callback for ``topic``: stamp, bookkeeping, one fast bag write."""
        conn = self.bag.connection(topic)
        write = self.bag.write_to
        last = self._last_stamp
        repeated = self.repeated
        unpack = struct.Struct("<iI").unpack_from
        monotonic = time.monotonic

        def stamp(raw: bytes) -> int:
            if raw[1] == 1:
                sec, nsec = unpack(raw, 4)
                return sec * 1_000_000_000 + nsec
            return stamp_ns(raw)

        first = self._first_stamp
        unique = self._unique

        def on_stamped(raw: bytes) -> None:
            ns = stamp(raw)
            self.received += 1
            self._last_rx = monotonic()
            if ns <= last.get(topic, -1):
                repeated[topic] = repeated.get(topic, 0) + 1
            else:
                if topic not in first:
                    first[topic] = ns
                last[topic] = ns
                unique[topic] = unique.get(topic, 0) + 1
            write(conn, raw, ns)

        def on_clock(raw: bytes) -> None:
            ns = stamp(raw)
            step = ns - self._clock_ns
            if 0 < step < self._period_ns:
                self._period_ns = step
            self._clock_ns = ns
            on_stamped(raw)

        def on_plain(raw: bytes) -> None:
            self.received += 1
            self._last_rx = monotonic()
            if topic == "/tvc/description":
                try:
                    desc = json.loads(_string_data(raw))
                    if isinstance(desc, dict):
                        self.bag.set_description(desc)
                except ValueError:
                    pass
            write(conn, raw, self._clock_ns)

        if topic == "/clock":
            return on_clock
        return on_stamped if stamped else on_plain

    def poll(self) -> None:
        if self._duration_ns and self._clock_ns >= self._duration_ns and \
                time.monotonic() - self._last_rx > self.idle_timeout:
            self.done = True

    def missing(self) -> Dict[str, int]:
        """Per stamped topic, samples missing between its first and last stamp (a sample
        every period, the smallest /clock step). Lockstep: must be all zero."""
        if self._period_ns >= 1 << 62:
            return {}
        out = {}
        for topic, n in self._unique.items():
            expected = (self._last_stamp[topic] - self._first_stamp[topic]) // self._period_ns + 1
            if expected > n:
                out[topic] = int(expected - n)
        return out

    def close(self) -> None:
        missing = self.missing()
        self.bag.set_info(counts=dict(self.bag.counts), repeated_stamps=dict(self.repeated),
                          missing_samples=missing, last_clock_ns=self._clock_ns,
                          period_ns=self._period_ns if self._period_ns < 1 << 62 else None)
        self.bag.close()
        if missing:
            self.get_logger().warning(f"samples missing from the bag: {missing}")
        self.get_logger().info(f"bag closed: {self.output} ({self.received} messages)")


def _string_data(raw: bytes) -> str:
    """std_msgs/String payload of a serialized message."""
    e = "<" if raw[1] == 1 else ">"
    (n,) = struct.unpack_from(e + "I", raw, 4)
    return raw[8:8 + n - 1].decode("utf-8", "replace")


def make_executor():
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    except Exception:  # pragma: no cover
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor()


class StopFlag:
    def __init__(self) -> None:
        self.stop = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def _handler(self, signum, frame) -> None:
        if self.stop:
            raise KeyboardInterrupt
        self.stop = True


def drain(executor, node: RecorderNode, quiet: float = 0.2, limit: float = 30.0) -> None:
    """Take every message already received: spin until ``quiet`` wall s pass without one."""
    t_end = time.monotonic() + limit
    last_count, last_change = node.received, time.monotonic()
    while time.monotonic() < t_end:
        executor.spin_once(timeout_sec=0.02)
        if node.received != last_count:
            last_count, last_change = node.received, time.monotonic()
        elif time.monotonic() - last_change > quiet:
            return


def main(args: Optional[List[str]] = None) -> int:
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:
        line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        print(f"[ERROR] [{NODE_NAME}]: cannot start: {line}", file=sys.stderr)
        return 2
    flag = StopFlag()
    node = None
    code = 0
    try:
        try:
            node = RecorderNode()
        except StartupError as exc:
            rclpy.logging.get_logger(NODE_NAME).error(f"invalid configuration: {exc}")
            return 2
        executor = make_executor()
        executor.add_node(node)
        never = Future()          # spin in C++ for up to 50 ms at a time (cheaper per message)
        while not flag.stop and not node.done and rclpy.ok():
            executor.spin_until_future_complete(never, timeout_sec=0.05)
            node.poll()
        if rclpy.ok():
            drain(executor, node)
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    except BagError as exc:
        rclpy.logging.get_logger(NODE_NAME).error(str(exc))
        code = 1
    finally:
        if node is not None:
            try:
                node.close()
            except BagError as exc:
                rclpy.logging.get_logger(NODE_NAME).error(str(exc))
                code = 1
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
