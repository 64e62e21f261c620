"""``recorder``: records every ``/tvc/*`` topic and ``/clock`` to a rosbag2 MCAP bag
(``ros2 run tvc_estimator recorder --ros-args -p output:=bags/run1``).

Subscriptions are raw (the serialized CDR is written as received, nothing is decoded), with
the contract's QoS (``docs/topics.md``): per-step topics reliable and transient-local, so a
recorder matched a little after the plant started still gets the first samples; the reader
history is deep (100000) so a recorder that falls behind for a while loses nothing.

Only the run's data is recorded: a stamped message must carry the run's ``run_id`` as
``header.frame_id`` (parameter; empty: the frame_id of the first stamped message at t=0) and a
stamp at most ``stamp_window`` sim s ahead of the run's newest; ``/clock``, which has no
frame_id, must lie within ``stamp_window`` of it. Others are counted per topic (metadata
``custom_data`` ``foreign``), logged once and not written. Unstamped topics (profile,
requests, controller state) are recorded from whoever sends them: they are the run's inputs.
The nodes' ``/diagnostics`` (``tvc_common.contract.STATUS_TOPICS``) is not subscribed: health
reports stamped in wall time, without a run id, from any node on the domain, not run data.

Log time of a message = its ``header.stamp`` (``/clock``: its clock), i.e. sim time in ns;
messages without a header (profile, requests, controller state) get the latest ``/clock``
received. Parameters:

``output``       bag directory to create (default ``bags/tvc_<wall time>``, under
                 :data:`~tvc_estimator.recording.bag.BAGS_DIR` of the current directory);
                 must not exist.
``duration``     stop once ``/clock`` has reached this sim time and nothing arrived for
                 ``idle_timeout`` wall seconds (0: record until shut down).
``idle_timeout`` wall seconds of silence after ``duration`` before closing (default 0.5).
``description``  JSON object describing the run, stored as ``/tvc/description`` and in the
                 bag's metadata (a ``/tvc/description`` message received is stored too).

``output`` and ``description`` are read-only once the node runs (they name the open bag);
``duration`` and ``idle_timeout`` may be changed with ``ros2 param set`` (checked first).

On SIGINT/SIGTERM it first takes every message already received (drain), then closes the
bag (index and metadata.yaml written), so a run stopped right after the plant exits is
complete. Recorder statistics go to the metadata's ``custom_data`` (``tvc_recorder``):
messages per topic, repeated stamps (re-sent samples), and samples missing per topic (gaps in
the stamps, one sample per period expected; logged as a warning, never silent).

The node's phases are methods, as a lifecycle node's would be: :meth:`RecorderNode.configure`
(parameters, open the bag), :meth:`~RecorderNode.activate` (subscriptions, the watch timer),
:meth:`~RecorderNode.deactivate`, :meth:`~RecorderNode.close` (statistics, close the bag).
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any, Callable, Dict, List, Mapping, Optional

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from tvc_common.cdr import frame_id, frame_id_is, stamp_ns, string_json
from tvc_common.contract import DESCRIPTION_TOPIC, TOPICS
from tvc_common.errors import BagError
from tvc_common.ros_runtime import (
    StopFlag,
    contract_qos,
    make_executor,
    message_class,
    one_line,
    spin_until_done,
)
from tvc_estimator.recording.bag import BAGS_DIR, BagWriter

NODE_NAME = "tvc_recorder"
#: Reader history depth: how far the recorder may fall behind without losing a sample.
READER_DEPTH = 100000
#: Wall s between two looks at the stop flag and the end-of-run condition.
WATCH_PERIOD = 0.05
#: Drain: wall s without a message that end it, and at most this long in all.
DRAIN_QUIET = 0.2
DRAIN_LIMIT = 30.0
_NO_PERIOD = 1 << 62                  # no /clock step seen yet

#: name -> (default, description, read-only while running)
PARAMETERS = {
    "output": ("", "bag directory to create (default bags/tvc_<wall time>)", True),
    "duration": (0.0, "sim s after which to stop, once idle (0: until shut down)", False),
    "idle_timeout": (0.5, "wall s without messages, after duration, before closing", False),
    "description": ("", "JSON object describing the run (stored in the bag)", True),
    "run_id": ("", "the run's identity (header.frame_id): stamped messages without it are "
                   "not the run's data (empty: the frame_id of the first message at t=0)",
               True),
    "stamp_window": (1.0, "sim s: a stamp further than this ahead of the run's newest (for "
                          "/clock: either way) is not the run's", True),
}


class StartupError(Exception):
    """The recorder cannot start; one line."""


def _reader_qos(profile: str) -> QoSProfile:
    return contract_qos(profile, READER_DEPTH if profile in ("lockstep", "state", "event")
                        else None)


def check_timing(values: Mapping[str, Any]) -> None:
    """``duration`` and ``idle_timeout`` usable; StartupError (one line) otherwise."""
    if float(values["duration"]) < 0 or float(values["idle_timeout"]) <= 0:
        raise StartupError("duration must be >= 0 and idle_timeout > 0 (s)")


def parse_description(text: str) -> Dict[str, Any]:
    """The ``description`` parameter as a dict ({} if empty); StartupError otherwise."""
    if not text:
        return {}
    try:
        description = json.loads(text)
    except ValueError as exc:
        raise StartupError(f"description is not valid JSON ({exc})") from None
    if not isinstance(description, dict):
        raise StartupError("description must be a JSON object")
    return description


def default_output() -> str:
    """``bags/tvc_<wall time>``, relative to the current directory."""
    return os.path.join(BAGS_DIR, time.strftime("tvc_%Y%m%d_%H%M%S"))


class RecorderNode(Node):
    """The recorder; ``stop`` (a :class:`StopFlag`) asks it to drain and finish.

    :attr:`finished` is done once the recording is over (stop asked, or the duration
    reached and idle) and every message received was taken: then :meth:`close`.
    """

    def __init__(self, stop: Optional[StopFlag] = None, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for name, (default, desc, read_only) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(
                name=name, description=desc, read_only=read_only))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._stop = stop
        self.finished = Future()
        self.bag: Optional[BagWriter] = None
        self.output = ""
        self._subs: List[Any] = []
        self._timer: Any = None
        self._reset_statistics()

    # ------------------------------------------------------------------ parameters
    def _values(self) -> Dict[str, Any]:
        return {name: self.get_parameter(name).value for name in PARAMETERS}

    def _on_set_parameters(self, params: List[Parameter]) -> SetParametersResult:
        values = self._values()
        values.update({p.name: p.value for p in params})
        try:
            check_timing(values)
        except StartupError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.duration = float(values["duration"])
        self.idle_timeout = float(values["idle_timeout"])
        self._duration_ns = int(round(self.duration * 1e9))
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ phases
    def configure(self) -> None:
        """Check the parameters and open the bag; StartupError (one line) otherwise."""
        values = self._values()
        check_timing(values)
        self.duration = float(values["duration"])
        self.idle_timeout = float(values["idle_timeout"])
        self._duration_ns = int(round(self.duration * 1e9))
        description = parse_description(str(values["description"] or ""))
        output = str(values["output"] or "") or default_output()
        try:
            self.bag = BagWriter(output, description)
        except BagError as exc:
            raise StartupError(str(exc)) from None
        self.output = output
        self.run_id = str(values["run_id"] or "") or None
        self._frame = None if self.run_id is None else self.run_id.encode("utf-8")
        self._window_ns = int(round(float(values["stamp_window"]) * 1e9))
        if description:
            self.bag.write_json(DESCRIPTION_TOPIC, description, 0)

    def activate(self) -> None:
        """Subscribe to every topic of the contract and start watching for the end."""
        self._last_rx = time.monotonic()
        for topic, spec in TOPICS.items():
            self._subs.append(self.create_subscription(
                message_class(spec.msgtype), topic, self._callback(topic, spec.stamped),
                _reader_qos(spec.qos), raw=True))
        self._timer = self.create_timer(WATCH_PERIOD, self._watch,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f"recording {len(TOPICS)} topics to {self.output}")

    def deactivate(self) -> None:
        """Stop receiving (what was received is in the bag)."""
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None

    def close(self) -> None:
        """Statistics into the metadata, close the bag (idempotent); BagError if it fails."""
        if self.bag is None or not self.bag.is_open:
            return
        missing = self.missing()
        self.bag.set_info(counts=dict(self.bag.counts), repeated_stamps=dict(self.repeated),
                          foreign=dict(self.foreign), run_id=self.run_id,
                          missing_samples=missing, last_clock_ns=self._clock_ns,
                          period_ns=self._period_ns if self._period_ns < _NO_PERIOD else None)
        self.bag.close()
        if missing:
            self.get_logger().warning(f"samples missing from the bag: {missing}")
        if self.foreign:
            self.get_logger().warning(f"messages not of run {self.run_id!r}, not recorded: "
                                      f"{self.foreign}")
        self.get_logger().info(f"bag closed: {self.output} ({self.received} messages)")

    # ------------------------------------------------------------------ receiving
    def _reset_statistics(self) -> None:
        self._clock_ns = 0
        self._period_ns = _NO_PERIOD       # smallest /clock step seen: the sample period
        self._last_stamp: Dict[str, int] = {}
        self._first_stamp: Dict[str, int] = {}
        self._unique: Dict[str, int] = {}
        self.repeated: Dict[str, int] = {}
        self.received = 0
        self.foreign: Dict[str, int] = {}        # per topic: not the run's, not recorded
        self._foreign_logged = False
        self._newest_ns = 0                      # newest stamp of the run's own messages
        self._last_rx = time.monotonic()
        self._drain_since: Optional[float] = None
        self._drain_count = 0
        self._drain_change = 0.0

    def _callback(self, topic: str, stamped: bool) -> Callable[[bytes], None]:
        """The raw callback for ``topic``: stamp, bookkeeping, one bag write (the hot path:
        everything it needs is bound once here)."""
        assert self.bag is not None
        conn = self.bag.connection(topic)
        write = self.bag.write_to
        last = self._last_stamp
        first = self._first_stamp
        unique = self._unique
        repeated = self.repeated
        monotonic = time.monotonic

        def on_stamped(raw: bytes) -> None:
            ns = stamp_ns(raw)
            self.received += 1
            self._last_rx = monotonic()
            if topic != "/clock":
                if not self._is_runs(raw, ns, topic):
                    return
                if ns > self._newest_ns:
                    self._newest_ns = ns
            if ns <= last.get(topic, -1):
                repeated[topic] = repeated.get(topic, 0) + 1
            else:
                if topic not in first:
                    first[topic] = ns
                last[topic] = ns
                unique[topic] = unique.get(topic, 0) + 1
            write(conn, raw, ns)

        def on_clock(raw: bytes) -> None:
            ns = stamp_ns(raw)
            if abs(ns - self._newest_ns) > self._window_ns:
                # /clock has no frame_id: the run's own is near the run's own stamps
                self.received += 1
                self._drop(topic, f"/clock at {ns * 1e-9:g} s, "
                                  f"{self._newest_ns * 1e-9:g} s in the run")
                return
            step = ns - self._clock_ns
            if 0 < step < self._period_ns:
                self._period_ns = step
            self._clock_ns = ns
            on_stamped(raw)

        def on_plain(raw: bytes) -> None:
            self.received += 1
            self._last_rx = monotonic()
            if topic == DESCRIPTION_TOPIC:
                desc = string_json(raw)
                if isinstance(desc, dict):
                    self.bag.set_description(desc)
            write(conn, raw, self._clock_ns)

        if topic == "/clock":
            return on_clock
        return on_stamped if stamped else on_plain

    def _is_runs(self, raw: bytes, ns: int, topic: str) -> bool:
        """Whether a stamped message carries the run's id (the first at t=0 names the run
        when ``run_id`` was not given); the others are counted, logged once, dropped."""
        if self._frame is None:
            if ns != 0:
                return self._drop(topic, "before the run's first message (t=0)")
            self.run_id = frame_id(raw) or ""
            self._frame = self.run_id.encode("utf-8")
            self.get_logger().info(f"run_id {self.run_id!r} taken from {topic} at t=0")
            return True
        if not frame_id_is(raw, self._frame):
            return self._drop(topic, f"frame_id {frame_id(raw)!r} is not run {self.run_id!r}")
        if ns > self._newest_ns + self._window_ns:
            return self._drop(topic, f"stamp {ns * 1e-9:g} s beyond stamp_window of the run's "
                                     f"newest, {self._newest_ns * 1e-9:g} s")
        return True

    def _drop(self, topic: str, why: str) -> bool:
        self.foreign[topic] = self.foreign.get(topic, 0) + 1
        if not self._foreign_logged:
            self._foreign_logged = True
            self.get_logger().warning(f"{topic}: message not recorded: {why} (counting the "
                                      "others silently; see custom_data foreign)")
        return False

    def _watch(self) -> None:
        """Timer: the end of the recording (stop asked, or duration reached and idle), then
        the drain (every message already received taken) until :attr:`finished`."""
        now = time.monotonic()
        if self._drain_since is None:
            stop = self._stop is not None and self._stop.stop
            done = self._duration_ns and self._clock_ns >= self._duration_ns and \
                now - self._last_rx > self.idle_timeout
            if stop or done:
                self._drain_since = self._drain_change = now
                self._drain_count = self.received
            return
        if self.received != self._drain_count:
            self._drain_count, self._drain_change = self.received, now
        elif now - self._drain_change > DRAIN_QUIET or now - self._drain_since > DRAIN_LIMIT:
            if not self.finished.done():
                self.finished.set_result(True)

    def missing(self) -> Dict[str, int]:
        """Per stamped topic, samples missing between its first and last stamp (a sample
        every period, the smallest /clock step). Lockstep: must be all zero."""
        if self._period_ns >= _NO_PERIOD:
            return {}
        out = {}
        for topic, n in self._unique.items():
            expected = (self._last_stamp[topic] - self._first_stamp[topic]) // self._period_ns + 1
            if expected > n:
                out[topic] = int(expected - n)
        return out


def main(args: Optional[List[str]] = None) -> int:
    """Record until stopped (SIGINT/SIGTERM) or the duration is reached; exit 0, 1 if the
    bag cannot be written, 2 for a bad configuration."""
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:
        print(f"[ERROR] [{NODE_NAME}]: cannot start: {one_line(exc)}", file=sys.stderr)
        return 2
    log = rclpy.logging.get_logger(NODE_NAME)
    stop = StopFlag()
    node = None
    code = 0
    try:
        node = RecorderNode(stop)
        node.configure()
        node.activate()
        executor = make_executor()
        executor.add_node(node)
        spin_until_done(executor, node.finished)
    except (StartupError, ParameterException) as exc:
        log.error(f"invalid configuration: {one_line(exc)}")
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    except BagError as exc:
        log.error(str(exc))
        code = 1
    finally:
        if node is not None:
            node.deactivate()
            try:
                node.close()
            except BagError as exc:
                log.error(str(exc))
                code = 1
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
