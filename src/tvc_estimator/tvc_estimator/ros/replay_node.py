"""``replay``: publish a recorded bag's messages on their topics, paced in sim time, so the
nodes listening (the estimator node) see what they saw at the rig.

``install/tvc_estimator/lib/tvc_estimator/replay bags/run1 --ros-args -p rate:=0.0``
(``ros2 run tvc_estimator replay ...`` where the CLI exists).

* Messages go out as recorded: the raw CDR bytes (never decoded), in the bag's order (log
  time = sample stamp), on publishers with the topic contract's QoS (``bag_io.TOPICS`` /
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
subscribers missing or not acknowledging: exit 1.
"""

from __future__ import annotations

import json
import struct
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

NODE_NAME = "tvc_replay"
#: Messages a publisher may have out before waiting for its subscribers' acknowledgements:
#: well inside the writers' keep-last-10000 history, so nothing is ever overwritten unsent.
FLOW_BLOCK = 2000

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

PARAMETERS = {
    "bag": ("", "bag directory to replay"),
    "rate": (1.0, "sim seconds per wall second (0: as fast as subscribers acknowledge)"),
    "wait_for_subscribers": (1, "matched subscriptions each topic needs before starting"),
    "wait_timeout": (30.0, "wall s to wait for the subscribers"),
    "ack_timeout": (30.0, "wall s to wait for the final acknowledgements"),
}


class StartupError(Exception):
    """The replay cannot start; one line (exit 2)."""


class ReplayError(Exception):
    """The replay failed while running; one line (exit 1)."""


def _message_class(msgtype: str):
    from tvc_common.ros_runtime import message_class

    return message_class(msgtype)


def _writer_qos(profile: str):
    from tvc_common.ros_runtime import contract_qos

    return contract_qos(profile)


def _string_payload(raw: bytes) -> Any:
    try:
        e = "<" if raw[1] == 1 else ">"
        (n,) = struct.unpack_from(e + "I", raw, 4)
        text = raw[8:8 + n - 1].decode("utf-8")
    except Exception:
        return None
    try:
        return json.loads(text)
    except ValueError:
        return text


def open_bag(bag: str):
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
        from rosbags.rosbag2 import Reader

        reader = Reader(path)
        reader.open()
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise StartupError(f"bag {bag}: cannot open ({first}); if its recorder was killed, "
                           f"run: tvc-bag-recover {bag}") from None
    return reader


def bag_description(reader) -> Dict[str, Any]:
    """The run's description as ``read_bag`` finds it: the last ``/tvc/description``
    message, else the metadata's ``tvc_description``."""
    from tvc_common.contract import DESCRIPTION_KEY, DESCRIPTION_TOPIC

    desc: Dict[str, Any] = {}
    custom = dict(getattr(getattr(reader.storage, "metadata", None), "custom", None) or {})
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
            payload = _string_payload(raw)
            if isinstance(payload, dict):
                desc = payload
    return desc


def _clock_cdr(ns: int) -> bytes:
    """A serialized rosgraph_msgs/Clock (little-endian CDR)."""
    return b"\x00\x01\x00\x00" + struct.pack("<iI", ns // 1_000_000_000, ns % 1_000_000_000)


def _string_cdr(text: str) -> bytes:
    data = text.encode("utf-8") + b"\x00"
    return b"\x00\x01\x00\x00" + struct.pack("<I", len(data)) + data


def _params(node) -> Dict[str, Any]:
    from rcl_interfaces.msg import ParameterDescriptor

    out = {}
    for name, (default, desc) in PARAMETERS.items():
        node.declare_parameter(name, default, ParameterDescriptor(name=name, description=desc))
        out[name] = node.get_parameter(name).value
    return out


def _make_node(bag_arg: Optional[str]):
    from rclpy.node import Node

    class ReplayNode(Node):
        def __init__(self) -> None:
            super().__init__(NODE_NAME)
            p = _params(self)
            self.bag = str(p["bag"] or bag_arg or "")
            self.rate = float(p["rate"])
            self.n_subs = int(p["wait_for_subscribers"])
            self.wait_timeout = float(p["wait_timeout"])
            self.ack_timeout = float(p["ack_timeout"])
            if not self.rate >= 0 or self.rate == float("inf"):
                raise StartupError(f"rate={p['rate']!r}: must be >= 0 (sim s per wall s; "
                                   "0 = as fast as subscribers acknowledge)")
            if self.n_subs < 0 or self.wait_timeout <= 0 or self.ack_timeout <= 0:
                raise StartupError("wait_for_subscribers must be >= 0, wait_timeout and "
                                   "ack_timeout > 0 (s)")
            self.reader = open_bag(self.bag)
            self.description = bag_description(self.reader)
            self._make_publishers()

        def _make_publishers(self) -> None:
            from tvc_common.contract import DESCRIPTION_TOPIC, TOPICS

            self.pubs: Dict[str, Any] = {}
            self.conns = list(self.reader.connections)
            for conn in self.conns:
                if conn.topic in self.pubs:
                    continue
                spec = TOPICS.get(conn.topic)
                try:
                    cls = _message_class(conn.msgtype)
                except (ImportError, AttributeError, ValueError):
                    raise StartupError(f"bag {self.bag}: topic {conn.topic} has type "
                                       f"{conn.msgtype}, which is not installed here; "
                                       "install its message package") from None
                self.pubs[conn.topic] = self.create_publisher(
                    cls, conn.topic, _writer_qos(spec.qos if spec else "lockstep"))
            self.synth_clock = "/clock" not in self.pubs
            if self.synth_clock:
                from rosgraph_msgs.msg import Clock

                self.pubs["/clock"] = self.create_publisher(Clock, "/clock",
                                                            _writer_qos("lockstep"))
            if self.description and DESCRIPTION_TOPIC not in self.pubs:
                from std_msgs.msg import String

                self.pubs[DESCRIPTION_TOPIC] = self.create_publisher(
                    String, DESCRIPTION_TOPIC, _writer_qos("latched"))

        # ------------------------------------------------------------------ phases
        def wait_for_subscribers(self, ok) -> None:
            if self.n_subs <= 0:
                return
            t_end = time.monotonic() + self.wait_timeout
            while ok():
                short = {t: p.get_subscription_count() for t, p in self.pubs.items()
                         if p.get_subscription_count() < self.n_subs}
                if not short:
                    return
                if time.monotonic() > t_end:
                    names = ", ".join(f"{t} ({n})" for t, n in sorted(short.items()))
                    raise ReplayError(f"fewer than {self.n_subs} subscriber(s) after "
                                      f"{self.wait_timeout:g} s on {names}; start the "
                                      "listener first or set wait_for_subscribers:=0")
                time.sleep(0.02)

        def _acked(self, timeout: float, topics: Optional[Sequence[str]] = None) -> List[str]:
            from rclpy.duration import Duration

            late = []
            t_end = time.monotonic() + timeout
            for topic in topics or list(self.pubs):
                left = max(t_end - time.monotonic(), 0.0)
                if not self.pubs[topic].wait_for_all_acked(Duration(seconds=left)):
                    late.append(topic)
            return late

        def replay(self, ok) -> Dict[str, Any]:
            from tvc_common.contract import DESCRIPTION_TOPIC

            desc_pub = self.pubs.get(DESCRIPTION_TOPIC)
            if self.description:
                desc_pub.publish(_string_cdr(json.dumps(self.description, sort_keys=True)))
                if self.n_subs > 0:
                    self._acked(self.ack_timeout, [DESCRIPTION_TOPIC])
            clock_pub = self.pubs["/clock"]
            pubs = self.pubs
            rate = self.rate
            out = {t: 0 for t in pubs}
            n = 0
            first_ns = None
            last_ns = None
            wall0 = time.monotonic()
            monotonic, sleep = time.monotonic, time.sleep
            for conn, ts, raw in self.reader.messages(connections=self.conns):
                topic = conn.topic
                if topic == DESCRIPTION_TOPIC and self.description and \
                        _string_payload(raw) == self.description:
                    continue
                if first_ns is None:
                    first_ns = ts
                    wall0 = monotonic()
                if self.synth_clock and last_ns is not None and ts != last_ns:
                    clock_pub.publish(_clock_cdr(last_ns))
                    out["/clock"] += 1
                last_ns = ts
                if rate > 0:
                    delay = wall0 + (ts - first_ns) * 1e-9 / rate - monotonic()
                    if delay > 5e-4:
                        sleep(delay)
                pubs[topic].publish(raw)
                out[topic] += 1
                n += 1
                if out[topic] % FLOW_BLOCK == 0:
                    if not ok():
                        raise KeyboardInterrupt
                    late = self._acked(self.ack_timeout)
                    if late:
                        raise ReplayError(f"subscribers did not acknowledge within "
                                          f"{self.ack_timeout:g} s on {', '.join(late)} "
                                          f"(at t={ts * 1e-9:.6g} s)")
            if self.synth_clock and last_ns is not None:
                clock_pub.publish(_clock_cdr(last_ns))
                out["/clock"] += 1
            late = self._acked(self.ack_timeout)
            if late:
                raise ReplayError(f"subscribers did not acknowledge everything within "
                                  f"{self.ack_timeout:g} s on {', '.join(late)}")
            return {"messages": n, "per_topic": out, "first_ns": first_ns, "last_ns": last_ns,
                    "wall_s": monotonic() - wall0}

        def close(self) -> None:
            try:
                self.reader.close()
            except Exception:
                pass

    return ReplayNode()


def _split_args(argv: Sequence[str]):
    """(help wanted, positional bag or None, error line or None) from the non-ROS args."""
    from rclpy.utilities import remove_ros_args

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


def main(args: Optional[List[str]] = None) -> int:
    argv = list(sys.argv if args is None else args)
    want_help, bag_arg, error = _split_args(argv)
    if want_help:
        print(USAGE, end="")
        return 0
    if error:
        print(f"[ERROR] [{NODE_NAME}]: {error}", file=sys.stderr)
        return 2
    import signal

    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    def interrupted(signum, frame):
        raise KeyboardInterrupt

    # SIGINT/SIGTERM stop the replay between two messages (the context stays valid, so
    # the node is closed cleanly), not rclpy's handler (which invalidates it mid-publish)
    signal.signal(signal.SIGINT, interrupted)
    signal.signal(signal.SIGTERM, interrupted)
    try:
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:
        line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        print(f"[ERROR] [{NODE_NAME}]: cannot start: {line}", file=sys.stderr)
        return 2
    log = rclpy.logging.get_logger(NODE_NAME)
    node = None
    code = 0
    try:
        try:
            node = _make_node(bag_arg)
        except StartupError as exc:
            log.error(str(exc))
            return 2
        node.wait_for_subscribers(rclpy.ok)
        stats = node.replay(rclpy.ok)
        span = 0.0 if stats["first_ns"] is None else (stats["last_ns"] - stats["first_ns"]) * 1e-9
        node.get_logger().info(f"replayed {node.bag}: {stats['messages']} messages, {span:.6g} "
                               f"sim s in {stats['wall_s']:.3g} wall s")
    except ReplayError as exc:
        log.error(str(exc))
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        log.warning(f"interrupted before the end of the bag {getattr(node, 'bag', '')}")
        code = 1
    except Exception as exc:     # a bag that fails mid-way (damaged chunk ...): one line
        first = (str(exc).strip().splitlines() or [""])[0]
        log.error(f"bag {getattr(node, 'bag', '')}: replay failed ({type(exc).__name__}: "
                  f"{first})")
        code = 1
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
