"""``replay``: publish a recorded bag's messages on their topics, paced in sim time, so the
nodes listening (the estimator node) see what they saw at the rig.

``install/tvc_estimator/lib/tvc_estimator/replay bags/run1 --ros-args -p rate:=0.0``
(``ros2 run tvc_estimator replay ...`` where the CLI exists).

* Messages go out as recorded: the raw CDR bytes (never decoded), in the bag's order (log
  time = sample stamp), on publishers with the topic contract's QoS (``contract.TOPICS`` /
  ``QOS_PROFILES``: per-sample topics reliable, transient local, keep last 10000; topics the
  contract does not know get that profile too).
* ``/clock``: the bag's own ``/clock`` messages (the plant's, one per sample, after its
  sensors); a bag without ``/clock`` gets one synthesized from the sample stamps, published
  after the last message of each stamp.
* ``/tvc/description``: the bag's description (the last ``/tvc/description`` message, else
  the metadata's, as ``read_bag``) is published latched before anything else; description
  messages in the stream equal to it are not repeated, others are replayed in order (for a
  listener, a different description means a new run).
* Pacing: ``rate`` sim seconds per wall second (1.0: as recorded; 2.0: twice as fast);
  ``rate: 0`` publishes as fast as the subscribers acknowledge. Either way no publisher runs
  more than 2000 messages ahead of its subscribers' acknowledgements (a reliable keep-last
  writer would otherwise overwrite samples not yet delivered), and the order is kept.
* Start: waits until every publisher has ``wait_for_subscribers`` matched subscriptions
  (``wait_timeout`` wall s; 0 subscribers: start at once). End: ``wait_for_all_acked`` on
  every publisher (``ack_timeout``), then exit 0.

Parameters: ``bag`` (or the first plain argument), ``rate`` (1.0), ``wait_for_subscribers``
(1), ``wait_timeout`` (30 s), ``ack_timeout`` (30 s). Bad input: one line on stderr, exit 2;
subscribers missing or not acknowledging: exit 1. ``bag``, ``rate`` and
``wait_for_subscribers`` are read-only once the node runs; the timeouts may be changed.

The node's phases are methods, as a lifecycle node's would be: :meth:`ReplayNode.configure`
(parameters, open the bag, publishers), :meth:`~ReplayNode.activate` (the timers: wait for
the subscribers, then stream), :meth:`~ReplayNode.deactivate` (stop publishing),
:meth:`~ReplayNode.close`.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from rclpy.utilities import remove_ros_args
from rosbags.rosbag2 import Reader

from tvc_common.cdr import encode_clock, encode_string, string_json
from tvc_common.contract import DESCRIPTION_KEY, DESCRIPTION_TOPIC, TOPICS
from tvc_common.ros_runtime import (
    contract_qos,
    make_executor,
    message_class,
    one_line,
    spin_until_done,
)
from tvc_estimator.recording.bag import bag_custom_data

NODE_NAME = "tvc_replay"
#: Messages a publisher may have out before waiting for its subscribers' acknowledgements:
#: well inside the writers' keep-last-10000 history, so nothing is ever overwritten unsent.
FLOW_BLOCK = 2000
#: Wall s between two looks at the subscriptions while waiting for them.
WAIT_PERIOD = 0.02
#: Wall s between two streaming ticks (the pacing's resolution), and the most one tick
#: publishes for before it gives the executor back.
TICK_PERIOD = 0.001
TICK_BUDGET = 0.05
#: A message due within this many wall s is published now.
EARLY = 5e-4

USAGE = """\
usage: replay [BAG] [--ros-args -p bag:=BAG -p rate:=R -p wait_for_subscribers:=N ...]

Publish a recorded bag's messages on their topics (raw, in order), with /clock from the
sample stamps and the run's description latched on /tvc/description, paced at `rate` sim
seconds per wall second. Exits 0 at the end of the bag, once every subscriber acknowledged.

parameters:
  bag                   bag directory (or give it as the first argument)
  rate                  sim s per wall s (default 1.0); 0: as fast as subscribers acknowledge
  wait_for_subscribers  matched subscriptions each topic needs before starting (default 1;
                        0: start at once)
  wait_timeout          wall s to wait for them (default 30)
  ack_timeout           wall s to wait for the final acknowledgements (default 30)

example:
  install/tvc_estimator/lib/tvc_estimator/estimator_node --ros-args -p output:=out/est.json &
  install/tvc_estimator/lib/tvc_estimator/replay bags/run1 --ros-args -p rate:=0.0
"""

#: name -> (default, description, read-only while running)
PARAMETERS = {
    "bag": ("", "bag directory to replay", True),
    "rate": (1.0, "sim seconds per wall second (0: as fast as subscribers acknowledge)", True),
    "wait_for_subscribers": (1, "matched subscriptions each topic needs before starting",
                             True),
    "wait_timeout": (30.0, "wall s to wait for the subscribers", False),
    "ack_timeout": (30.0, "wall s to wait for the final acknowledgements", False),
}


class StartupError(Exception):
    """The replay cannot start; one line (exit 2)."""


class ReplayError(Exception):
    """The replay failed while running; one line (exit 1)."""


def check_settings(values: Mapping[str, Any]) -> None:
    """``rate``, ``wait_for_subscribers`` and the timeouts usable; StartupError otherwise."""
    rate = float(values["rate"])
    if not rate >= 0 or rate == float("inf"):
        raise StartupError(f"rate={values['rate']!r}: must be >= 0 (sim s per wall s; "
                           "0 = as fast as subscribers acknowledge)")
    if int(values["wait_for_subscribers"]) < 0 or float(values["wait_timeout"]) <= 0 \
            or float(values["ack_timeout"]) <= 0:
        raise StartupError("wait_for_subscribers must be >= 0, wait_timeout and "
                           "ack_timeout > 0 (s)")


def open_bag(bag: str) -> Reader:
    """An open rosbags Reader of ``bag``; StartupError (one line, what to do) otherwise."""
    path = Path(bag)
    if not bag:
        raise StartupError("no bag given: replay BAG (or --ros-args -p bag:=BAG)")
    if not path.exists():
        raise StartupError(f"bag {bag}: no such file or directory; give a recorded bag "
                           "directory (e.g. bags/run1)")
    if path.is_dir() and not (path / "metadata.yaml").exists():
        if any(path.glob("*.mcap")):
            raise StartupError(f"bag {bag}: no metadata.yaml, the recording was not closed "
                               f"(writer killed?); run: tvc-bag-recover {bag}")
        raise StartupError(f"bag {bag}: not a rosbag2 bag (no metadata.yaml)")
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:
        raise StartupError(f"bag {bag}: cannot open ({one_line(exc)}); if its recorder was "
                           f"killed, run: tvc-bag-recover {bag}") from None
    return reader


def bag_description(reader: Reader) -> Dict[str, Any]:
    """The run's description as ``read_bag`` finds it: the last ``/tvc/description``
    message, else the metadata's ``tvc_description``."""
    desc: Dict[str, Any] = {}
    custom = bag_custom_data(reader)
    if DESCRIPTION_KEY in custom:
        try:
            value = json.loads(custom[DESCRIPTION_KEY])
            if isinstance(value, dict):
                desc = value
        except (TypeError, ValueError):
            pass
    conns = [c for c in reader.connections if c.topic == DESCRIPTION_TOPIC]
    if conns:
        for _conn, _t, raw in reader.messages(connections=conns):
            payload = string_json(raw)
            if isinstance(payload, dict):
                desc = payload
    return desc


class ReplayNode(Node):
    """Replays one bag. :attr:`finished` is done at the end of the bag, every message
    acknowledged (:attr:`stats`), or when the replay failed (:attr:`failure`)."""

    def __init__(self, bag_arg: Optional[str] = None, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for name, (default, desc, read_only) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(
                name=name, description=desc, read_only=read_only))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._bag_arg = bag_arg
        self.bag = ""
        self.reader: Optional[Reader] = None
        self.pubs: Dict[str, Any] = {}
        self.finished = Future()
        self.failure: Optional[ReplayError] = None
        self.stats: Dict[str, Any] = {}
        self._timer: Any = None
        self._stream: Optional[Iterator[Tuple[Any, int, bytes]]] = None
        self._pending: Optional[Tuple[Any, int, bytes]] = None

    # ------------------------------------------------------------------ parameters
    def _values(self) -> Dict[str, Any]:
        return {name: self.get_parameter(name).value for name in PARAMETERS}

    def _on_set_parameters(self, params: List[Parameter]) -> SetParametersResult:
        values = self._values()
        values.update({p.name: p.value for p in params})
        try:
            check_settings(values)
        except StartupError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.wait_timeout = float(values["wait_timeout"])
        self.ack_timeout = float(values["ack_timeout"])
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ phases
    def configure(self) -> None:
        """Check the parameters, open the bag, create the publishers; StartupError."""
        values = self._values()
        self.bag = str(values["bag"] or self._bag_arg or "")
        check_settings(values)
        self.rate = float(values["rate"])
        self.n_subs = int(values["wait_for_subscribers"])
        self.wait_timeout = float(values["wait_timeout"])
        self.ack_timeout = float(values["ack_timeout"])
        self.reader = open_bag(self.bag)
        self.description = bag_description(self.reader)
        self._make_publishers()

    def _make_publishers(self) -> None:
        assert self.reader is not None
        self.conns = list(self.reader.connections)
        for conn in self.conns:
            if conn.topic in self.pubs:
                continue
            spec = TOPICS.get(conn.topic)
            try:
                cls = message_class(conn.msgtype)
            except (ImportError, AttributeError, ValueError):
                raise StartupError(f"bag {self.bag}: topic {conn.topic} has type "
                                   f"{conn.msgtype}, which is not installed here; "
                                   "install its message package") from None
            self.pubs[conn.topic] = self.create_publisher(
                cls, conn.topic, contract_qos(spec.qos if spec else "lockstep"))
        self.synth_clock = "/clock" not in self.pubs
        for topic, wanted in (("/clock", self.synth_clock),
                              (DESCRIPTION_TOPIC, bool(self.description))):
            if wanted and topic not in self.pubs:
                spec = TOPICS[topic]
                self.pubs[topic] = self.create_publisher(
                    message_class(spec.msgtype), topic, contract_qos(spec.qos))

    def activate(self) -> None:
        """Wait for the subscribers (a timer), then stream (another)."""
        self._wait_end = time.monotonic() + self.wait_timeout
        self._timer = self.create_timer(WAIT_PERIOD, self._wait_tick, clock=_steady())

    def deactivate(self) -> None:
        """Stop publishing: the timer is cancelled (safe from inside its own callback)."""
        if self._timer is not None:
            self._timer.cancel()

    def close(self) -> None:
        """Close the bag reader (errors ignored); a second call does nothing."""
        if self.reader is not None:
            try:
                self.reader.close()
            except Exception:
                pass
            self.reader = None

    def _fail(self, error: ReplayError) -> None:
        self.failure = error
        self.deactivate()
        if not self.finished.done():
            self.finished.set_result(None)

    # ------------------------------------------------------------------ waiting
    def _wait_tick(self) -> None:
        """Timer: every publisher has its subscribers? then the description, then stream."""
        if self.n_subs > 0:
            short = {t: p.get_subscription_count() for t, p in self.pubs.items()
                     if p.get_subscription_count() < self.n_subs}
            if short and time.monotonic() <= self._wait_end:
                return
            if short:
                names = ", ".join(f"{t} ({n})" for t, n in sorted(short.items()))
                self._fail(ReplayError(f"fewer than {self.n_subs} subscriber(s) after "
                                       f"{self.wait_timeout:g} s on {names}; start the "
                                       "listener first or set wait_for_subscribers:=0"))
                return
        self.deactivate()
        if self.description:
            self.pubs[DESCRIPTION_TOPIC].publish(encode_string(json.dumps(self.description,
                                                                          sort_keys=True)))
            if self.n_subs > 0:
                self._acked(self.ack_timeout, [DESCRIPTION_TOPIC])
        assert self.reader is not None
        self._stream = iter(self.reader.messages(connections=self.conns))
        self.counts = {t: 0 for t in self.pubs}
        self.n = 0
        self.first_ns: Optional[int] = None
        self.last_ns: Optional[int] = None
        self.wall0 = time.monotonic()
        self._timer = self.create_timer(TICK_PERIOD, self._stream_tick, clock=_steady())

    def _acked(self, timeout: float, topics: Optional[Sequence[str]] = None) -> List[str]:
        """The topics whose subscribers did not acknowledge everything within ``timeout``."""
        late = []
        t_end = time.monotonic() + timeout
        for topic in topics or list(self.pubs):
            left = max(t_end - time.monotonic(), 0.0)
            if not self.pubs[topic].wait_for_all_acked(Duration(seconds=left)):
                late.append(topic)
        return late

    # ------------------------------------------------------------------ streaming
    def _stream_tick(self) -> None:
        """Timer: publish every message now due (``rate`` 0: all), for at most
        :data:`TICK_BUDGET` s; at the end of the bag, the final acknowledgements."""
        try:
            self._publish_due(time.monotonic() + TICK_BUDGET)
        except ReplayError as exc:
            self._fail(exc)
        except Exception as exc:     # a bag that fails mid-way (damaged chunk ...): one line
            self._fail(ReplayError(f"bag {self.bag}: replay failed ({type(exc).__name__}: "
                                   f"{(str(exc).strip().splitlines() or [''])[0]})"))

    def _next(self) -> Optional[Tuple[Any, int, bytes]]:
        """The next message to publish (description messages equal to the one published
        first skipped), kept until it is published; None at the end of the bag."""
        assert self._stream is not None
        while self._pending is None:
            item = next(self._stream, None)
            if item is None:
                return None
            conn, ts, raw = item
            if conn.topic == DESCRIPTION_TOPIC and self.description and \
                    string_json(raw) == self.description:
                continue
            if self.first_ns is None:
                self.first_ns = ts
                self.wall0 = time.monotonic()
            if self.synth_clock and self.last_ns is not None and ts != self.last_ns:
                self._publish("/clock", encode_clock(self.last_ns))
            self.last_ns = ts
            self._pending = item
        return self._pending

    def _publish(self, topic: str, raw: bytes) -> None:
        self.pubs[topic].publish(raw)
        self.counts[topic] += 1

    def _publish_due(self, t_budget: float) -> None:
        monotonic = time.monotonic
        while True:
            item = self._next()
            if item is None:
                self._end_of_bag()
                return
            conn, ts, raw = item
            if self.rate > 0:
                due = self.wall0 + (ts - self.first_ns) * 1e-9 / self.rate
                if due - monotonic() > EARLY:
                    return                      # not yet: a later tick
            self._pending = None
            topic = conn.topic
            self._publish(topic, raw)
            self.n += 1
            if self.counts[topic] % FLOW_BLOCK == 0:
                late = self._acked(self.ack_timeout)
                if late:
                    raise ReplayError(f"subscribers did not acknowledge within "
                                      f"{self.ack_timeout:g} s on {', '.join(late)} "
                                      f"(at t={ts * 1e-9:.6g} s)")
            if monotonic() > t_budget:
                return

    def _end_of_bag(self) -> None:
        self.deactivate()
        if self.synth_clock and self.last_ns is not None:
            self._publish("/clock", encode_clock(self.last_ns))
        late = self._acked(self.ack_timeout)
        if late:
            raise ReplayError(f"subscribers did not acknowledge everything within "
                              f"{self.ack_timeout:g} s on {', '.join(late)}")
        self.stats = {"messages": self.n, "per_topic": dict(self.counts),
                      "first_ns": self.first_ns, "last_ns": self.last_ns,
                      "wall_s": time.monotonic() - self.wall0}
        self.finished.set_result(self.stats)


def _steady() -> Clock:
    return Clock(clock_type=ClockType.STEADY_TIME)


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------


def _split_args(argv: Sequence[str]) -> Tuple[bool, Optional[str], Optional[str]]:
    """(help wanted, positional bag or None, error line or None) from the non-ROS args."""
    plain = remove_ros_args(list(argv))[1:]
    if any(a in ("-h", "--help") for a in plain):
        return True, None, None
    flags = [a for a in plain if a.startswith("-")]
    if flags:
        return False, None, f"unknown option {flags[0]}; see replay --help"
    if len(plain) > 1:
        return False, None, f"one bag at a time (got {len(plain)}: {' '.join(plain)}); " \
                            "see replay --help"
    return False, (plain[0] if plain else None), None


def _interrupted(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main(args: Optional[List[str]] = None) -> int:
    """Replay one bag; exit 0, 1 (subscribers missing or not acknowledging, a damaged bag),
    2 (bad input)."""
    argv = list(sys.argv if args is None else args)
    want_help, bag_arg, error = _split_args(argv)
    if want_help:
        print(USAGE, end="")
        return 0
    if error:
        print(f"[ERROR] [{NODE_NAME}]: {error}", file=sys.stderr)
        return 2
    # SIGINT/SIGTERM stop the replay between two messages (the context stays valid, so
    # the node is closed cleanly), not rclpy's handler (which invalidates it mid-publish)
    signal.signal(signal.SIGINT, _interrupted)
    signal.signal(signal.SIGTERM, _interrupted)
    try:
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:
        print(f"[ERROR] [{NODE_NAME}]: cannot start: {one_line(exc)}", file=sys.stderr)
        return 2
    log = rclpy.logging.get_logger(NODE_NAME)
    node = None
    code = 0
    try:
        node = ReplayNode(bag_arg)
        node.configure()
        node.activate()
        executor = make_executor()
        executor.add_node(node)
        spin_until_done(executor, node.finished)
        if node.failure is not None:
            raise node.failure
        stats = node.stats
        span = 0.0 if stats["first_ns"] is None else (stats["last_ns"] - stats["first_ns"]) * 1e-9
        node.get_logger().info(f"replayed {node.bag}: {stats['messages']} messages, {span:.6g} "
                               f"sim s in {stats['wall_s']:.3g} wall s")
    except (StartupError, ParameterException) as exc:
        log.error(one_line(exc))
        code = 2
    except ReplayError as exc:
        log.error(str(exc))
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        log.warning(f"interrupted before the end of the bag {getattr(node, 'bag', '')}")
        code = 1
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
