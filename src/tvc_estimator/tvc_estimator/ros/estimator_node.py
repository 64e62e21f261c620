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
* The received messages become a :class:`~tvc_estimator.recording.bag.Recording` by
  :func:`~tvc_estimator.recording.bag.recording_from_messages`, the function ``read_bag``
  reads a bag with (same decoder, same fields, one sample per stamp), then a Trace by
  ``reader.trace_from_recording`` and the experiment's analysis (``campaign.analyse_run``;
  friction: ``analyse_friction`` on the run alone), so a bag analysed directly and the same
  bag replayed into this node give the same numbers.
* Result: one log line, the JSON (atomically) at ``output``, exit 0. Bad parameters: one
  line, exit 2. A run that cannot be analysed: one line, the JSON with ``ok: false`` and the
  error, exit 1.

Parameters: ``output`` (JSON path; default ``out/estimator/<experiment>_<wall time>.json``),
``duration`` (0), ``idle_timeout`` (2.0 wall s), ``start_timeout`` (0: wait for the first
sample forever), ``params_file`` (prior model, ROS 2 parameters YAML with a
``tvc_plant_sim`` section; default the paper's), ``experiment`` (overrides the
description's). ``output``, ``duration`` and ``params_file`` are read-only once the node
runs; the others may be changed with ``ros2 param set`` (checked first).

The node's phases are methods, as a lifecycle node's would be:
:meth:`EstimatorNode.configure` (parameters, prior model, output checked),
:meth:`~EstimatorNode.activate` (subscriptions, the watch timer),
:meth:`~EstimatorNode.deactivate`, :meth:`~EstimatorNode.finish` (analysis, JSON).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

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
from rclpy.utilities import remove_ros_args

from tvc_common.cdr import stamp_ns, string_json
from tvc_common.contract import DESCRIPTION_TOPIC, TOPICS, TopicSpec
from tvc_common.errors import BagError, InvalidParameter, RecordingError
from tvc_common.output import atomic_write_text, json_safe
from tvc_common.params_file import PLANT_SECTION, load_params_file
from tvc_common.ros_runtime import (
    StopFlag,
    contract_qos,
    make_executor,
    message_class,
    one_line,
    spin_until_done,
)
from tvc_estimator.experiments.campaign import (
    NEEDS,
    Run,
    UnusableRun,
    analyse_friction,
    analyse_run,
    check_run,
)
from tvc_estimator.experiments.result import ExperimentError, to_jsonable
from tvc_estimator.recording.bag import recording_from_messages
from tvc_estimator.recording.reader import trace_from_recording
from tvc_plant_sim.parameters import PlantParameters

NODE_NAME = "tvc_estimator"
#: Reader history depth (as the recorder's): how far this node may fall behind.
READER_DEPTH = 100000
#: After the duration limit is passed: wall s without an in-limit message before closing
#: (the controller's commands of the last samples may still be on their way).
DRAIN_QUIET = 0.2
#: Wall s between two looks at the end-of-run conditions (steady clock, not sim time).
WATCH_PERIOD = 0.05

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

#: name -> (default, description, read-only while running)
PARAMETERS = {
    "output": ("", "JSON result file (default out/estimator/<experiment>_<time>.json)", True),
    "duration": (0.0, "sim s from the first sample to take (0: until the run ends)", True),
    "idle_timeout": (2.0, "wall s without samples, after the first, that end the run", False),
    "start_timeout": (0.0, "wall s to wait for the first sample (0: forever)", False),
    "params_file": ("", "prior model parameters YAML (default: the paper's values)", True),
    "experiment": ("", "experiment to analyse as (default: the description's)", False),
}


class StartupError(Exception):
    """Bad configuration; one line (exit 2)."""


class RunFailed(Exception):
    """No usable run; one line (exit 1)."""


# ------------------------------------------------------------------------------------------
# Configuration and analysis (no ROS)
# ------------------------------------------------------------------------------------------


def check_settings(values: Mapping[str, Any]) -> None:
    """The timing parameters and ``experiment`` usable; StartupError (one line) otherwise."""
    duration = float(values["duration"])
    idle_timeout = float(values["idle_timeout"])
    start_timeout = float(values["start_timeout"])
    if not (duration >= 0 and idle_timeout > 0 and start_timeout >= 0) \
            or math.inf in (duration, idle_timeout, start_timeout):
        raise StartupError("duration and start_timeout must be >= 0, idle_timeout > 0 "
                           "(finite seconds)")
    experiment = str(values["experiment"] or "")
    if experiment and experiment not in NEEDS:
        raise StartupError(f"experiment={experiment!r}: not one of {', '.join(NEEDS)}")


def load_model(params_file: str) -> PlantParameters:
    """The prior model: the ``tvc_plant_sim`` section of ``params_file``, else the paper's."""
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


def check_writable(path: str) -> None:
    """``path`` can be written (its directory created if need be); StartupError otherwise."""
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


def analyse(trace: Any, model: PlantParameters, source: str) -> Dict[str, Any]:
    """The described experiment's analysis of one trace, as JSON-able results by name.

    Raises ``campaign.UnusableRun`` / ``ExperimentError`` (one line) for an unusable run."""
    run = Run(source, trace)
    check_run(run)
    if run.experiment == "friction":
        results = analyse_friction([run], model)
    else:
        results = {run.experiment: analyse_run(run, model)}
    return {name: to_jsonable(r) for name, r in results.items()}


def summary_line(results: Mapping[str, Any]) -> str:
    """One line for the log: each experiment's estimates with their units, or why it is not ok."""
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


def write_result(path: str, obj: Mapping[str, Any]) -> None:
    """Write ``obj`` to ``path`` as JSON, atomically (NaN and inf refused)."""
    atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def _domain() -> str:
    return os.environ.get("ROS_DOMAIN_ID", "0")


# ------------------------------------------------------------------------------------------
# The node
# ------------------------------------------------------------------------------------------


def _reader_qos(profile: str) -> QoSProfile:
    return contract_qos(profile, None if profile == "latched" else READER_DEPTH)


class EstimatorNode(Node):
    """Collects one run; ``stop`` (a :class:`StopFlag`) ends it early.

    :attr:`finished` is done once the run has ended (:attr:`ended` says why) or cannot
    start (:attr:`failure`); then :meth:`finish` analyses it.
    """

    def __init__(self, stop: Optional[StopFlag] = None, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for name, (default, desc, read_only) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(
                name=name, description=desc, read_only=read_only))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._stop = stop
        self.finished = Future()
        self.failure: Optional[RunFailed] = None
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
        self._subs: List[Any] = []
        self._timer: Any = None

    # ------------------------------------------------------------------ parameters
    def _values(self) -> Dict[str, Any]:
        return {name: self.get_parameter(name).value for name in PARAMETERS}

    def _apply(self, values: Mapping[str, Any]) -> None:
        self.idle_timeout = float(values["idle_timeout"])
        self.start_timeout = float(values["start_timeout"])
        self.experiment = str(values["experiment"] or "")

    def _on_set_parameters(self, params: List[Parameter]) -> SetParametersResult:
        values = self._values()
        values.update({p.name: p.value for p in params})
        try:
            check_settings(values)
        except StartupError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self._apply(values)
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ phases
    def configure(self) -> None:
        """Check the parameters, load the prior model, check the output can be written;
        StartupError (one line) otherwise."""
        values = self._values()
        check_settings(values)
        self._apply(values)
        self.output = str(values["output"] or "")
        self.duration = float(values["duration"])
        self.params_file = str(values["params_file"] or "")
        self.model = load_model(self.params_file)
        check_writable(self.output or "out/estimator/result.json")

    def activate(self) -> None:
        """Subscribe to every topic of the contract and start watching for the run's end."""
        self.t_start = time.monotonic()
        self._subs = [self.create_subscription(
            message_class(spec.msgtype), topic, self._callback(topic, spec),
            _reader_qos(spec.qos), raw=True) for topic, spec in TOPICS.items()]
        self._timer = self.create_timer(WATCH_PERIOD, self._watch,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f"waiting for a run on {len(TOPICS)} topics")

    def deactivate(self) -> None:
        """Stop receiving (what was received is kept for :meth:`finish`)."""
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None

    # ------------------------------------------------------------------ receiving
    def _end(self, why: str) -> None:
        self.ended = why
        if not self.finished.done():
            self.finished.set_result(why)

    def _callback(self, topic: str, spec: TopicSpec) -> Callable[[bytes], None]:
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
                desc = string_json(raw)
                if isinstance(desc, dict):
                    if self.description is not None and desc != self.description \
                            and self.samples:
                        self._end("new run")             # the next run's description
                        return
                    self.description = desc
            store((topic, msgtype, self._clock_ns, raw))

        return on_sample if (spec.stamped or topic == "/clock") and per_sample \
            else on_plain

    def _watch(self) -> None:
        """Timer: idle after samples, past the duration limit, no sample in time, stop."""
        if self.ended or self.finished.done():
            return
        now = time.monotonic()
        if self.samples and now - self._last_rx > self.idle_timeout:
            self._end(f"idle {self.idle_timeout:g} s")
        elif self._beyond_since is not None and now - self._last_rx > DRAIN_QUIET \
                and now - self._beyond_since > DRAIN_QUIET:
            self._end(f"duration {self.duration:g} s")
        elif not self.samples and self.start_timeout and \
                now - self.t_start > self.start_timeout:
            self.failure = RunFailed(f"no sample on the contract's topics within "
                                     f"{self.start_timeout:g} s (domain {_domain()}); is the "
                                     "rig or the replay running?")
            self.finished.set_result(None)
        elif self._stop is not None and self._stop.stop:
            self._end("interrupted")

    # ------------------------------------------------------------------ result
    def finish(self) -> int:
        """Analyse what was collected; log one line; write the JSON. Exit status."""
        log = self.get_logger()
        if not self.samples:
            raise RunFailed("interrupted before any sample arrived; nothing to analyse")
        source = f"ROS topics (node {self.get_fully_qualified_name()}, domain {_domain()})"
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
        try:
            trace = trace_from_recording(rec)
            out["samples"] = n = len(trace.t)
            results = analyse(trace, self.model, source)
        except (RecordingError, UnusableRun, ExperimentError) as exc:
            out.update(ok=False, error=str(exc), results={})
            write_result(output, out)
            log.error(f"run not usable: {exc} (written to {output})")
            return 1
        out.update(ok=all(r.get("ok") for r in results.values()), error=None, results=results)
        write_result(output, out)
        log.info(f"{experiment} over {n} samples ({self.ended}): {summary_line(results)}"
                 f" -> {output}")
        return 0


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------


def _split_args(argv: Sequence[str]) -> Tuple[bool, Optional[str]]:
    """(help wanted, error line or None) from the non-ROS arguments."""
    plain = remove_ros_args(list(argv))[1:]
    if any(a in ("-h", "--help") for a in plain):
        return True, None
    if plain:
        return False, f"unexpected argument {plain[0]!r}: settings are ROS parameters " \
                      "(--ros-args -p output:=FILE.json ...); see estimator_node --help"
    return False, None


def main(args: Optional[List[str]] = None) -> int:
    """Collect and analyse one run; exit 0, 1 (no usable run), 2 (bad configuration)."""
    argv = list(sys.argv if args is None else args)
    want_help, error = _split_args(argv)
    if want_help:
        print(USAGE, end="")
        return 0
    if error:
        print(f"[ERROR] [{NODE_NAME}]: {error}", file=sys.stderr)
        return 2
    # sim time by default; a -p use_sim_time:=false of the user's comes later and wins
    ros_argv = [argv[0], "--ros-args", "-p", "use_sim_time:=true", "--", *argv[1:]]
    try:
        rclpy.init(args=ros_argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:
        print(f"[ERROR] [{NODE_NAME}]: cannot start: {one_line(exc)}", file=sys.stderr)
        return 2
    log = rclpy.logging.get_logger(NODE_NAME)
    stop = StopFlag()
    node = None
    code = 0
    try:
        node = EstimatorNode(stop)
        node.configure()
        node.activate()
        executor = make_executor()
        executor.add_node(node)
        spin_until_done(executor, node.finished)
        node.deactivate()
        if node.failure is not None:
            raise node.failure
        code = node.finish()
    except (StartupError, ParameterException) as exc:
        log.error(f"invalid configuration: {one_line(exc)}")
        code = 2
    except RunFailed as exc:
        log.error(str(exc))
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        log.warning("interrupted; no result written")
        code = 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
