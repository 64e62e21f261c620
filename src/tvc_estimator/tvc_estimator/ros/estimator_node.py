"""``estimator_node``: collect one run from the contract's topics (live or replayed) and
analyse it as the described experiment; writes the JSON result and exits.

``install/tvc_estimator/lib/tvc_estimator/estimator_node --ros-args -p output:=out/est.json``

* Subscribes raw to every topic of the contract (``contract.TOPICS``) with the recorder's QoS
  (reliable; transient local where the writers are; deep history), ``use_sim_time`` true.
* One run: from the first per-sample message until ``duration`` sim seconds after it (0: no
  limit), or until a ``/tvc/description`` different from the run's arrives (a new run
  started), or until no per-sample message arrived for ``idle_timeout`` wall seconds after
  at least one (the replay or the plant ended). SIGINT/SIGTERM ends the run too (what was
  received is analysed).
* The received messages become a :class:`bag_io.Recording` exactly as ``read_bag`` builds
  one from a bag holding the same messages (:func:`recording_from_messages`: same decoder,
  same fields, one sample per stamp), then a Trace by ``recordings.trace_from_recording`` and
  the experiment's analysis (``estimate.analyse_run``; friction: ``analyse_friction`` on the
  run alone), so a bag analysed directly and the same bag replayed into this node give the
  same numbers.
* Result: one log line, the JSON (atomically) at ``output``, exit 0. Bad parameters: one
  line, exit 2. A run that cannot be analysed: one line, the JSON with ``ok: false`` and the
  error, exit 1.

Parameters: ``output`` (JSON path; default ``out/estimator/<experiment>_<wall time>.json``),
``duration`` (0), ``idle_timeout`` (2.0 wall s), ``start_timeout`` (0: wait for the first
sample forever), ``params_file`` (prior model, ROS 2 parameters YAML with a
``tvc_plant_sim`` section; default the paper's), ``experiment`` (overrides the
description's).
"""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import sys
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

NODE_NAME = "tvc_estimator"
#: Reader history depth (as the recorder's): how far this node may fall behind.
READER_DEPTH = 100000
#: After the duration limit is passed: wall s without an in-limit message before closing
#: (the controller's commands of the last samples may still be on their way).
DRAIN_QUIET = 0.2

USAGE = """\
usage: estimator_node [--ros-args -p output:=FILE.json -p duration:=S -p idle_timeout:=S ...]

Collect one run from the topic contract's topics (a live rig or `replay`), analyse it as the
experiment its /tvc/description names, log one line and write the JSON result.

parameters:
  output         JSON file to write (default out/estimator/<experiment>_<time>.json)
  duration       sim s from the first sample to take (default 0: until the run ends)
  idle_timeout   wall s without samples that end the run (default 2.0)
  start_timeout  wall s to wait for the first sample (default 0: forever)
  params_file    prior model: ROS 2 parameters YAML with a tvc_plant_sim section
                 (default: the paper's values)
  experiment     experiment to analyse as (default: the description's "experiment")

example:
  install/tvc_estimator/lib/tvc_estimator/estimator_node --ros-args \\
      -p output:=out/spring.json -p params_file:=src/tvc_plant_sim/config/paper.yaml &
  install/tvc_estimator/lib/tvc_estimator/replay bags/spring_braced_0 --ros-args -p rate:=0.0
"""

PARAMETERS = {
    "output": ("", "JSON result file (default out/estimator/<experiment>_<time>.json)"),
    "duration": (0.0, "sim s from the first sample to take (0: until the run ends)"),
    "idle_timeout": (2.0, "wall s without samples, after the first, that end the run"),
    "start_timeout": (0.0, "wall s to wait for the first sample (0: forever)"),
    "params_file": ("", "prior model parameters YAML (default: the paper's values)"),
    "experiment": ("", "experiment to analyse as (default: the description's)"),
}


class StartupError(Exception):
    """Bad configuration; one line (exit 2)."""


class RunFailed(Exception):
    """No usable run; one line (exit 1)."""


# ------------------------------------------------------------------------------------------
# Analysis
# ------------------------------------------------------------------------------------------


def load_model(params_file: str):
    """The prior model: the ``tvc_plant_sim`` section of ``params_file``, else the paper's."""
    from tvc_common.params_file import PLANT_SECTION, load_params_file
    from tvc_common.errors import InvalidParameter
    from tvc_plant_sim.parameters import PlantParameters

    if not params_file:
        return PlantParameters()
    if not os.path.isfile(params_file):
        raise StartupError(f"params_file {params_file}: no such file; give a parameters YAML "
                           "with a tvc_plant_sim section (e.g. src/tvc_plant_sim/config/"
                           "paper.yaml)")
    try:
        sections = load_params_file(params_file)
        return PlantParameters.from_mapping(sections.get(PLANT_SECTION, {}), where=params_file)
    except InvalidParameter as exc:
        raise StartupError(str(exc)) from None
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise StartupError(f"params_file {params_file}: cannot load ({first})") from None


def analyse(trace, model, source: str) -> Dict[str, Any]:
    """The described experiment's analysis of one trace, as JSON-able results by name.

    Raises ``estimate.UnusableRun`` / ``ExperimentError`` (one line) for an unusable run."""
    from tvc_estimator.experiments.campaign import Run, analyse_friction, analyse_run, check_run
    from tvc_estimator.experiments.result import to_jsonable

    run = Run(source, trace)
    check_run(run)
    if run.experiment == "friction":
        results = analyse_friction([run], model)
    else:
        results = {run.experiment: analyse_run(run, model)}
    return {name: to_jsonable(r) for name, r in results.items()}


def summary_line(results: Mapping[str, Any]) -> str:
    parts = []
    for name, r in results.items():
        if not r.get("ok"):
            parts.append(f"{name}: not ok ({r.get('message', '')})")
            continue
        est = ", ".join(f"{k} = {e['value']:.6g} {e['unit']}".rstrip()
                        for k, e in (r.get("estimates") or {}).items()
                        if e.get("value") is not None)
        parts.append(f"{name}: {est or r.get('message', 'ok')}")
    return "; ".join(parts)


from tvc_common.output import json_safe  # noqa: E402  (one JSON policy)


def write_result(path: str, obj: Mapping[str, Any]) -> None:
    from tvc_common.output import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


# ------------------------------------------------------------------------------------------
# The node
# ------------------------------------------------------------------------------------------


def _message_class(msgtype: str):
    from tvc_common.ros_runtime import message_class

    return message_class(msgtype)


def _reader_qos(profile: str):
    from tvc_common.ros_runtime import contract_qos

    return contract_qos(profile, None if profile == "latched" else READER_DEPTH)


def _string_payload(raw: bytes) -> Any:
    try:
        e = "<" if raw[1] == 1 else ">"
        (n,) = struct.unpack_from(e + "I", raw, 4)
        return json.loads(raw[8:8 + n - 1].decode("utf-8"))
    except Exception:
        return None


def _make_node():
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.node import Node

    from tvc_common.contract import DESCRIPTION_TOPIC, TOPICS
    from tvc_common.cdr import stamp_ns

    class EstimatorNode(Node):
        def __init__(self) -> None:
            super().__init__(NODE_NAME)
            p = {}
            for name, (default, desc) in PARAMETERS.items():
                self.declare_parameter(name, default,
                                       ParameterDescriptor(name=name, description=desc))
                p[name] = self.get_parameter(name).value
            self.output = str(p["output"] or "")
            self.duration = float(p["duration"])
            self.idle_timeout = float(p["idle_timeout"])
            self.start_timeout = float(p["start_timeout"])
            self.experiment = str(p["experiment"] or "")
            if not (self.duration >= 0 and self.idle_timeout > 0 and self.start_timeout >= 0) \
                    or math.inf in (self.duration, self.idle_timeout, self.start_timeout):
                raise StartupError("duration and start_timeout must be >= 0, idle_timeout > 0 "
                                   "(finite seconds)")
            from tvc_estimator.experiments.campaign import NEEDS

            if self.experiment and self.experiment not in NEEDS:
                raise StartupError(f"experiment={self.experiment!r}: not one of "
                                   f"{', '.join(NEEDS)}")
            self.params_file = str(p["params_file"] or "")
            self.model = load_model(self.params_file)
            _check_writable(self.output or "out/estimator/result.json")
            self.messages: List[Tuple[str, str, int, bytes]] = []
            self.description: Optional[Dict[str, Any]] = None
            self.first_ns: Optional[int] = None
            self.last_ns: Optional[int] = None
            self._limit_ns: Optional[int] = None
            self._clock_ns = 0
            self.samples = 0
            self.t_start = time.monotonic()
            self._last_rx = 0.0
            self._first_rx: Optional[float] = None
            self._beyond_since: Optional[float] = None
            self.ended: Optional[str] = None
            self._subs = [self.create_subscription(
                _message_class(spec.msgtype), topic, self._callback(topic, spec),
                _reader_qos(spec.qos), raw=True) for topic, spec in TOPICS.items()]
            self.get_logger().info(f"waiting for a run on {len(TOPICS)} topics")

        def _callback(self, topic: str, spec):
            store = self.messages.append
            msgtype = spec.msgtype
            duration_ns = int(round(self.duration * 1e9))
            per_sample = spec.qos == "lockstep"
            monotonic = time.monotonic

            def on_sample(raw: bytes) -> None:
                if self.ended:
                    return
                ns = stamp_ns(raw)
                if topic == "/clock":
                    self._clock_ns = ns
                if self.first_ns is None or ns < self.first_ns:
                    self.first_ns = ns
                    if duration_ns:
                        self._limit_ns = ns + duration_ns
                if self._limit_ns is not None and ns > self._limit_ns:
                    if self._beyond_since is None:
                        self._beyond_since = monotonic()
                    return
                self._last_rx = monotonic()
                if self._first_rx is None:
                    self._first_rx = self._last_rx
                self.samples += 1
                if self.last_ns is None or ns > self.last_ns:
                    self.last_ns = ns
                store((topic, msgtype, ns, raw))

            def on_plain(raw: bytes) -> None:
                if self.ended:
                    return
                if topic == DESCRIPTION_TOPIC:
                    desc = _string_payload(raw)
                    if isinstance(desc, dict):
                        if self.description is not None and desc != self.description \
                                and self.samples:
                            self.ended = "new run"       # the next run's description
                            return
                        self.description = desc
                store((topic, msgtype, self._clock_ns, raw))

            return on_sample if (spec.stamped or topic == "/clock") and per_sample \
                else on_plain

        def poll(self) -> None:
            if self.ended:
                return
            now = time.monotonic()
            if self.samples and now - self._last_rx > self.idle_timeout:
                self.ended = f"idle {self.idle_timeout:g} s"
            elif self._beyond_since is not None and now - self._last_rx > DRAIN_QUIET \
                    and now - self._beyond_since > DRAIN_QUIET:
                self.ended = f"duration {self.duration:g} s"
            elif not self.samples and self.start_timeout and \
                    now - self.t_start > self.start_timeout:
                raise RunFailed(f"no sample on the contract's topics within "
                                f"{self.start_timeout:g} s (domain "
                                f"{os.environ.get('ROS_DOMAIN_ID', '0')}); is the rig or the "
                                "replay running?")

        def finish(self) -> int:
            """Analyse what was collected; log one line; write the JSON. Exit status."""
            log = self.get_logger()
            if not self.samples:
                raise RunFailed("interrupted before any sample arrived; nothing to analyse")
            from tvc_common.errors import RecordingError
            from tvc_estimator.recording.reader import trace_from_recording

            source = f"ROS topics (node {self.get_fully_qualified_name()}, domain " \
                     f"{os.environ.get('ROS_DOMAIN_ID', '0')})"
            from tvc_common.errors import BagError
            from tvc_estimator.recording.bag import recording_from_messages

            try:
                rec = recording_from_messages(self.messages, path=source)
            except BagError as exc:
                raise RunFailed(str(exc)) from None
            description = dict(rec.description)
            if self.experiment:
                description["experiment"] = self.experiment
            rec.description = description
            experiment = str(description.get("experiment", ""))
            output = self.output or time.strftime(
                f"out/estimator/{experiment or 'run'}_%Y%m%d_%H%M%S.json")
            out: Dict[str, Any] = {
                "experiment": experiment, "source": source, "ended": self.ended,
                "samples": 0, "messages": len(self.messages),
                "t_first": None if self.first_ns is None else self.first_ns * 1e-9,
                "t_last": None if self.last_ns is None else self.last_ns * 1e-9,
                "wall_s": None if self._first_rx is None else self._last_rx - self._first_rx,
                "params_file": self.params_file or None, "description": json_safe(description),
            }
            from tvc_estimator.experiments.campaign import UnusableRun
            from tvc_estimator.experiments.result import ExperimentError

            try:
                trace = trace_from_recording(rec)
                out["samples"] = n = len(trace.t)
                results = analyse(trace, self.model, source)
            except (RecordingError, UnusableRun, ExperimentError) as exc:
                out.update(ok=False, error=str(exc), results={})
                write_result(output, out)
                log.error(f"run not usable: {exc} (written to {output})")
                return 1
            out.update(ok=all(r.get("ok") for r in results.values()), error=None,
                       results=results)
            write_result(output, out)
            log.info(f"{experiment} over {n} samples ({self.ended}): {summary_line(results)}"
                     f" -> {output}")
            return 0

    return EstimatorNode()


def _check_writable(path: str) -> None:
    directory = os.path.dirname(os.path.abspath(path)) or "."
    if os.path.isdir(path):
        raise StartupError(f"output {path}: is a directory; give a file name (e.g. "
                           f"{os.path.join(path, 'result.json')})")
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError as exc:
        raise StartupError(f"output {path}: cannot create {directory} ({exc.strerror})") \
            from None
    if not os.access(directory, os.W_OK):
        raise StartupError(f"output {path}: {directory} is not writable")


class _StopFlag:
    """SIGINT/SIGTERM end the run (what arrived is analysed); a second one aborts."""

    def __init__(self) -> None:
        self.stop = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def _handler(self, signum, frame) -> None:
        if self.stop:
            raise KeyboardInterrupt
        self.stop = True


def _split_args(argv: Sequence[str]):
    from rclpy.utilities import remove_ros_args

    plain = remove_ros_args(list(argv))[1:]
    if any(a in ("-h", "--help") for a in plain):
        return True, None
    if plain:
        return False, f"unexpected argument {plain[0]!r}: settings are ROS parameters " \
                      "(--ros-args -p output:=FILE.json ...); see estimator_node --help"
    return False, None


def main(args: Optional[List[str]] = None) -> int:
    argv = list(sys.argv if args is None else args)
    want_help, error = _split_args(argv)
    if want_help:
        print(USAGE, end="")
        return 0
    if error:
        print(f"[ERROR] [{NODE_NAME}]: {error}", file=sys.stderr)
        return 2
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future

    # sim time by default; a -p use_sim_time:=false of the user's comes later and wins
    ros_argv = [argv[0], "--ros-args", "-p", "use_sim_time:=true", "--", *argv[1:]]
    try:
        rclpy.init(args=ros_argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:
        line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        print(f"[ERROR] [{NODE_NAME}]: cannot start: {line}", file=sys.stderr)
        return 2
    log = rclpy.logging.get_logger(NODE_NAME)
    flag = _StopFlag()
    node = None
    code = 0
    try:
        try:
            node = _make_node()
        except StartupError as exc:
            log.error(f"invalid configuration: {exc}")
            return 2
        try:
            from rclpy.experimental import EventsExecutor

            executor = EventsExecutor()
        except Exception:  # pragma: no cover
            from rclpy.executors import SingleThreadedExecutor

            executor = SingleThreadedExecutor()
        executor.add_node(node)
        never = Future()
        while not flag.stop and not node.ended and rclpy.ok():
            executor.spin_until_future_complete(never, timeout_sec=0.05)
            node.poll()
        if not node.ended:
            node.ended = "interrupted"
        code = node.finish()
    except RunFailed as exc:
        log.error(str(exc))
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        log.warning("interrupted; no result written")
        code = 1
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
