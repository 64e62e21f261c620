"""``plant_node``: the simulated TVC rig as a ROS 2 node (``ros2 run tvc_plant_sim plant_node``).

Wraps :class:`tvc_plant_sim.simulator.PlantSimulator`. Topics and QoS: ``docs/topics.md``.

Lockstep (default)
------------------
At step ``k`` the node publishes the sensors of sample ``k`` (``header.stamp`` =
``k * period``, sim time): ``/tvc/resolver``, ``/tvc/string_pot`` and ``/tvc/load_cell`` (not on
the rigid rig), ``/tvc/motor_current``, ``/tvc/hammer``, then ``/clock``. It advances to
``k + 1`` only when a ``/tvc/motor_voltage`` whose stamp equals ``t_k`` arrives; voltages with any
other stamp (late, duplicate, stray) are counted and ignored, never queued. If no answer comes
within ``resend_timeout`` (wall s) it publishes sample ``k`` again (same values, same stamp),
so a lost message or a late-starting controller cannot change the result. It starts only when
the controller's (and, with ``wait_for_recorder``, the recorder's) subscriptions are matched,
stops after ``duration`` sim seconds (samples ``0 .. round(duration/period)``, the last one
answered too) or runs until shut down if 0, waits until every published message is
acknowledged, and exits 0.

Real time (``real_time: true``)
-------------------------------
Steps on a wall (steady-clock) timer of ``period`` with the newest answer of the run (a
voltage stamped with a sample already published); a missed answer holds the previous one for
at most ``hold_periods`` periods, then 0 V, as does no voltage for ``command_timeout`` wall
seconds (an amplifier whose command stream stopped). The drive's own limits act every
sample, whatever arrives. If Python cannot keep the timer's pace, sim time runs slower than
wall time (logged once); if most periods get 0 V, the loop is not closed at this rate (logged
once after 2000 periods; ``missed_answers`` and ``zero_holds`` in the statistics).

Run identity
------------
Every sample carries the run's ``run_id`` (parameter; empty: a random one, logged) as
``header.frame_id``; only voltages carrying it step the plant. Others are counted
(``foreign_voltages``, within ``ignored_voltages``), logged once and dropped. A foreign
participant that copies the id from the traffic is not stopped by this (that needs SROS2); the
drive's limits (:mod:`tvc_plant_sim.simulator`) bound what it can do.

Inputs
------
``/tvc/hammer_request`` (JSON ``{"peak": N, "duration": s, "t": sim s (optional)}``) schedules a
blow (``t`` absent: now); a peak beyond ``hammer_peak_limit`` or a duration beyond
``hammer_duration_limit`` is refused with one line. Rig changes (``/tvc/rig_config``, ``ros2
param set`` on a plant field) are refused with one line while a run is active (stepped at
least once, not done). Before that, ``/tvc/rig_config`` (JSON ``{"attachment": ..., <any plant
parameter>: value}``) and ``ros2 param set`` on a plant parameter rebuild the simulator before
the next step: the state (positions, velocities, current) is kept when the new rig has the same
bodies (e.g. attached <-> detached <-> braced, any coefficient change), else the new rig starts
at rest; sim time, pending hammer blows and the noise generator carry on; transport-delay
queues (``actuation_delay``, ``sensor_delay``) restart empty.

Parameters: every field of :class:`~tvc_plant_sim.parameters.PlantParameters` (defaults
``PlantParameters()``, the paper's rig; YAML ``null`` = +inf for ``voltage_limit`` and
``hard_stop``), plus the node's own (``period``, ``duration``, ...; see
:mod:`tvc_plant_sim.node_parameters`). Invalid values are refused with one line at start (exit
code 2, no traceback), and at run time (``set_parameters`` result); so is a parameter the node
does not have.

Life cycle: :meth:`PlantNode.configure` (parameters, simulator), :meth:`~PlantNode.activate`
(publishers, subscriptions, timers), :meth:`~PlantNode.deactivate`, :meth:`~PlantNode.cleanup`;
the constructor configures and activates. With ``--lifecycle`` (``plant_node --lifecycle
--ros-args ...``) it is a managed node instead (:mod:`tvc_common.lifecycle`): it starts
unconfigured and its manager drives it through ``/tvc_plant_sim/change_state``; deactivate
is the drive's safe state (:meth:`~PlantNode.safe_state`, 0 V, no more steps), then the
acknowledgements and ``stats_file``; ``shutdown`` (or SIGINT/SIGTERM) exits with the last
run's code. SIGINT/SIGTERM end the run: the node waits until
what it published is acknowledged, writes ``stats_file`` and exits 0 (a second signal: 130).

Diagnostics: ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``) every wall second and
once at the end of the run, statuses ``tvc_plant_sim: drive limits`` and ``tvc_plant_sim:
commands`` (:mod:`tvc_plant_sim.diagnostics`, which says what each level means).

The sensor messages are published as serialized CDR (:mod:`tvc_common.cdr`: the same bytes as
the typed messages, about 3x cheaper in Python); the voltage is decoded the same way.
"""

from __future__ import annotations

import json
import math
import secrets
import struct
import sys
import time
from typing import Any, Dict, List, Optional, Tuple

import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy._rclpy_pybind11 import RCLError
from rclpy.duration import Duration
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterException,
)
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from std_msgs.msg import String

from tvc_common.cdr import FrameEncoders, decode_first_vector, encode_clock, frame_id, frame_id_is
from tvc_common.contract import (
    CLOCK_TOPIC,
    DIAGNOSTICS_TOPIC,
    HAMMER_REQUEST_TOPIC,
    RIG_CONFIG_TOPIC,
    SIGNAL_TOPICS,
    STATUS_TOPICS,
    TOPICS,
)
from tvc_common.diagnostic_status import REPORT_PERIOD, Status
from tvc_common.errors import InvalidParameter, StartupError
from tvc_common.lifecycle import managed_variant, wants_lifecycle
from tvc_common.output import write_json
from tvc_common.ros_runtime import (
    StopFlag,
    contract_qos,
    declare_with_descriptor,
    diagnostic_array,
    given_parameters,
    make_executor,
    message_class,
    one_line,
    spin_until_done,
    unknown_parameters,
    wall_timer,
)
from tvc_plant_sim.diagnostics import DriveLimitCounter, PlantSnapshot, plant_statuses
from tvc_plant_sim.node_parameters import (
    NODE_PARAMETERS,
    PLANT_FIELDS,
    check_node_values,
    declarations,
    out_of_range,
    plant_value,
)
from tvc_plant_sim.parameters import PlantParameters
from tvc_plant_sim.simulator import Measurement, PlantSimulator

NODE_NAME = "tvc_plant_sim"

# The contract's topics this node uses (tvc_common.contract, docs/topics.md).
RESOLVER, STRING_POT, LOAD_CELL, MOTOR_CURRENT, HAMMER, MOTOR_VOLTAGE = (
    SIGNAL_TOPICS[s][0] for s in ("actuator_position", "pendulum_position", "load_force",
                                   "motor_current", "hammer_force", "motor_voltage"))
#: The controller's per-step answers: the recorder must be subscribed to them too.
CONTROLLER_OUTPUTS = tuple(s.topic for s in TOPICS.values()
                           if s.publisher == "tvc_controller" and s.qos == "lockstep")
#: Wall s between two looks at the peers (start), the resend timeout and a stop request.
POLL_PERIOD = 0.05


class PlantNode(Node):
    """The simulated rig; see the module docstring."""

    def __init__(self, *, autostart: bool = True, **kwargs: Any) -> None:
        # every override is declared, so the ones this node does not have can be refused
        super().__init__(NODE_NAME, automatically_declare_parameters_from_overrides=True,
                         **kwargs)
        self._declared = False
        self._parameters_callback = None
        self._outputs: List[Any] = []
        self._inputs: List[Any] = []
        self._poll_timer = None
        self._tick_timer = None
        self._diagnostics_timer = None
        self.sim: Optional[PlantSimulator] = None
        if autostart:
            self.configure()
            self.activate()
        else:                 # managed (tvc_common.lifecycle): its manager configures it
            self._declare_parameters()
            self._declared = True

    # ------------------------------------------------------------------ life cycle
    def configure(self) -> None:
        """Parameters, the simulator and the run's state (lifecycle: on_configure).

        Raises :class:`~tvc_common.errors.StartupError` (one line) on a value it refuses.
        """
        if not self._declared:
            self._declare_parameters()
            self._declared = True
        self.plant_params = self._read_plant_parameters()
        if not self.plant_params.current_offset_in_loop and self.plant_params.current_offset:
            # the controller and the recorder read the same /tvc/motor_current here
            raise StartupError("current_offset_in_loop=false: the node publishes one current "
                               "channel, read by the controller too; set it true (or run "
                               "in-process)")
        logged_only = [f"{k}={getattr(self.plant_params, k)!r}" for k, off in
                       (("voltage_measured", "commanded"), ("voltage_delay", 0.0),
                        ("resolver_log_delay", 0.0)) if getattr(self.plant_params, k) != off]
        if logged_only:
            # the recorder logs what the controller reads: the controller's voltage command,
            # the resolver as published
            raise StartupError(f"{', '.join(logged_only)}: describes a logged channel apart "
                               "from the loop's, which the nodes do not have; leave it at "
                               "its default (or run in-process)")
        self.period = float(self.get_parameter("period").value)
        self.period_ns = int(round(self.period * 1e9))
        if not (self.period > 0 and math.isfinite(self.period)) or \
                abs(self.period * 1e9 - self.period_ns) > 1e-6 or self.period_ns <= 0:
            raise StartupError(f"period={self.period!r}: must be a positive whole number of "
                               "nanoseconds (e.g. 2.5e-4)")
        check_node_values({n: self.get_parameter(n).value for n in NODE_PARAMETERS})
        try:
            self.sim = PlantSimulator(self.plant_params, self.period)
        except (InvalidParameter, ValueError) as exc:
            raise StartupError(str(exc)) from None
        self.run_id = str(self.get_parameter("run_id").value or "") or \
            f"tvc-{secrets.token_hex(4)}"
        self._enc = FrameEncoders(self.run_id)
        self._frame = self.run_id.encode("utf-8")
        self.hold_periods = int(self.get_parameter("hold_periods").value)
        self.hammer_peak_limit = float(self.get_parameter("hammer_peak_limit").value)
        self.hammer_duration_limit = float(self.get_parameter("hammer_duration_limit").value)
        self._schedule_hammer(str(self.get_parameter("hammer_schedule").value))
        self.real_time = bool(self.get_parameter("real_time").value)
        self._pending: Optional[Tuple[PlantParameters, PlantSimulator]] = None
        self.duration = float(self.get_parameter("duration").value)
        self.last_step = (int(round(self.duration / self.period)) if self.duration > 0
                          else None)
        self._reset_run()
        self._parameters_callback = self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f"rig={self.plant_params.rig} attachment={self.plant_params.attachment} "
            f"period={self.period:g} s duration={self.duration:g} s "
            f"mode={'real time' if self.real_time else 'lockstep'} run_id={self.run_id} "
            f"drive limits {self.plant_params.voltage_limit:g} V "
            f"{self.plant_params.drive_current_limit:g} A")

    def activate(self) -> None:
        """Publishers, subscriptions and the poll timer (lifecycle: on_activate): the run
        starts when the peers are matched."""
        def publisher(topic: str):
            spec = TOPICS[topic]
            return self.create_publisher(message_class(spec.msgtype), topic,
                                         contract_qos(spec.qos))

        def subscription(topic: str, callback, qos, raw: bool = False):
            return self.create_subscription(message_class(TOPICS[topic].msgtype), topic,
                                            callback, qos, raw=raw)

        # per-step sensor samples (serialized CDR) and the clock
        self._pub_resolver = publisher(RESOLVER)
        self._pub_string_pot = publisher(STRING_POT)
        self._pub_load_cell = publisher(LOAD_CELL)
        self._pub_current = publisher(MOTOR_CURRENT)
        self._pub_hammer = publisher(HAMMER)
        self._pub_clock = publisher(CLOCK_TOPIC)
        self._pub_diagnostics = self.create_publisher(
            message_class(STATUS_TOPICS[DIAGNOSTICS_TOPIC].msgtype), DIAGNOSTICS_TOPIC,
            contract_qos(STATUS_TOPICS[DIAGNOSTICS_TOPIC].qos))
        self._outputs = [self._pub_resolver, self._pub_string_pot, self._pub_load_cell,
                         self._pub_current, self._pub_hammer, self._pub_clock,
                         self._pub_diagnostics]
        self._sub_voltage = subscription(MOTOR_VOLTAGE, self._on_voltage,
                                         contract_qos("node_reader"), raw=True)
        self._inputs = [
            self._sub_voltage,
            subscription(HAMMER_REQUEST_TOPIC, self._on_hammer_request,
                         contract_qos(TOPICS[HAMMER_REQUEST_TOPIC].qos)),
            subscription(RIG_CONFIG_TOPIC, self._on_rig_config,
                         contract_qos(TOPICS[RIG_CONFIG_TOPIC].qos)),
        ]
        self._t_activated = time.monotonic()
        self._poll_timer = wall_timer(self, POLL_PERIOD, self.poll)
        self._diagnostics_timer = wall_timer(self, REPORT_PERIOD, self.report_diagnostics)

    def deactivate(self) -> None:
        """Stop stepping and reading (lifecycle: on_deactivate): the timers and the
        subscriptions go; the publishers stay, so what they sent can still be acknowledged
        (:meth:`flush`)."""
        for timer in (self._poll_timer, self._tick_timer, self._diagnostics_timer):
            if timer is not None:
                self.destroy_timer(timer)
        self._poll_timer = self._tick_timer = self._diagnostics_timer = None
        for sub in self._inputs:
            self.destroy_subscription(sub)
        self._inputs = []

    def cleanup(self) -> None:
        """Drop the publishers and the simulator (lifecycle: on_cleanup); the statistics of
        the run stay readable."""
        for pub in self._outputs:
            self.destroy_publisher(pub)
        self._outputs = []
        if self._parameters_callback is not None:
            self.remove_on_set_parameters_callback(self._parameters_callback)
            self._parameters_callback = None
        self.sim = None
        self._pending = None

    def safe_state(self) -> None:
        """The drive's safe state (lifecycle: first thing of on_deactivate): the voltage held
        is 0 V and no answer received so far is applied; the plant steps no more once
        deactivated (a reactivated real-time plant steps at 0 V until an answer arrives)."""
        self._v_latest = 0.0
        self._v_stamp = -1
        if self.sim is not None:
            self.get_logger().info(f"t={self.sim.t:.6f} s: drive at 0 V, stepping stops")

    def stop(self) -> None:
        """End the run at the next poll (SIGINT/SIGTERM). Only sets a flag, so it may be
        called from a signal handler."""
        self._stop_requested = True

    def _reset_run(self) -> None:
        self.started = False
        self.done = False
        self.finished = Future()          # done when the run is (what main spins for)
        self.exit_code = 0
        self._stop_requested = False
        self._k = 0
        self._m: Measurement = self.sim.last
        self._await_ns = 0
        self._t_published = 0.0
        self._t_start = 0.0
        self._t_end = 0.0
        self.resends = 0
        self.ignored_voltages = 0
        self.foreign_voltages = 0        # not carrying this run's id (counted in ignored too)
        self.missed_answers = 0          # real time: ticks without the current sample's answer
        self.zero_holds = 0              # real time: ticks given 0 V (answer too old or none)
        self.limits = DriveLimitCounter()   # voltage clips, hard-stop contacts (diagnostics)
        self._diagnostics_before: Optional[PlantSnapshot] = None
        self._foreign_logged = False
        self._v_stamp = -1
        self._v_latest = 0.0
        self._v_wall = -math.inf
        self._watchdog_tripped = False
        self._behind_logged = False
        self._last_wait_log = 0.0

    # ------------------------------------------------------------------ parameters
    def _schedule_hammer(self, text: str) -> None:
        if not text.strip():
            return
        try:
            blows = json.loads(text)
            if not isinstance(blows, list):
                raise ValueError("not a list")
            for b in blows:
                peak, duration = self._check_blow(b)
                self.sim.strike(peak, duration, t0=float(b["t"]))
        except (ValueError, TypeError, KeyError) as exc:
            raise StartupError(f"hammer_schedule={text!r}: expected a JSON list of "
                               f"{{\"t\", \"peak\", \"duration\"}} objects ({exc})") from None

    def _check_blow(self, req: Dict[str, Any]) -> Tuple[float, float]:
        """(peak, duration) of a hammer blow, bounded by ``hammer_peak_limit`` and
        ``hammer_duration_limit``; ValueError (one line) otherwise."""
        peak = float(req["peak"])
        duration = float(req.get("duration", 2.0e-3))
        if not abs(peak) <= self.hammer_peak_limit:
            raise ValueError(f"peak {peak:g} N beyond hammer_peak_limit "
                             f"{self.hammer_peak_limit:g} N")
        if not 0.0 < duration <= self.hammer_duration_limit:
            raise ValueError(f"duration {duration:g} s outside (0, hammer_duration_limit "
                             f"{self.hammer_duration_limit:g} s]")
        return peak, duration

    def _run_active(self) -> bool:
        """Whether the plant has stepped and the run is not over: the rig is in use."""
        return self.started and not self.done and self._k > 0

    def _declare_parameters(self) -> None:
        given = given_parameters(self)
        for name, default, descriptor in declarations():
            try:
                declare_with_descriptor(self, name, default, descriptor)
            except InvalidParameterValueException:
                raise StartupError(out_of_range(name, given.get(name))) from None
            except InvalidParameterTypeException:
                raise StartupError(f"{name}={given.get(name)!r}: wrong type (expected "
                                   f"{type(default).__name__})") from None
            except ParameterException as exc:
                raise StartupError(" ".join(str(exc).split())) from None
        unknown = unknown_parameters(self, set(PLANT_FIELDS) | set(NODE_PARAMETERS))
        if unknown:
            raise StartupError(f"unknown parameter(s) {', '.join(unknown)} for {NODE_NAME} "
                               f"(not fields of PlantParameters nor node parameters)")

    def _plant_mapping(self) -> Dict[str, Any]:
        return {n: plant_value(n, self.get_parameter(n).value) for n in PLANT_FIELDS}

    def _read_plant_parameters(self) -> PlantParameters:
        try:
            return PlantParameters.from_mapping(self._plant_mapping(), where=NODE_NAME)
        except InvalidParameter as exc:
            raise StartupError(str(exc)) from None

    def _on_set_parameters(self, params: List[Parameter]) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name in PLANT_FIELDS}
        node_changes = {p.name: p.value for p in params if p.name in NODE_PARAMETERS}
        try:
            check_node_values(node_changes)
        except StartupError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if not changes:
            if "duration" in node_changes:
                self._set_duration(node_changes["duration"])
            return SetParametersResult(successful=True)
        if self._run_active():
            reason = (f"rig change ({', '.join(sorted(changes))}) refused at t="
                      f"{self.sim.t:.6f} s: a run is active (change it before the first step)")
            self.get_logger().error(reason)
            return SetParametersResult(successful=False, reason=reason)
        mapping = self._plant_mapping() if self._pending is None else \
            self._pending[0].to_mapping()
        mapping.update({n: plant_value(n, v) for n, v in changes.items()})
        try:
            new_params = PlantParameters.from_mapping(mapping, where=NODE_NAME)
            new_sim = PlantSimulator(new_params, self.period)
        except (InvalidParameter, ValueError) as exc:
            return SetParametersResult(successful=False, reason=" ".join(str(exc).split()))
        self._pending = (new_params, new_sim)
        if "duration" in node_changes:
            self._set_duration(node_changes["duration"])
        return SetParametersResult(successful=True)

    def _set_duration(self, duration: float) -> None:
        self.duration = float(duration)
        self.last_step = int(round(self.duration / self.period)) if self.duration > 0 else None

    def _apply_pending(self) -> None:
        """Swap in the rebuilt simulator before the next step (module docstring)."""
        if self._pending is None:
            return
        new_params, new = self._pending
        self._pending = None
        old = self.sim
        same_bodies = [b.name for b in old.structure.bodies] == \
            [b.name for b in new.structure.bodies]
        new.reset(state=old.x if same_bodies else None)
        new.t, new.step_index = old.t, old.step_index
        new.rng = old.rng
        for pulse in getattr(old, "_hammers", []):
            new.strike(pulse.peak, pulse.duration, t0=pulse.t0)
        self.sim = new
        self.plant_params = new_params
        self.get_logger().info(
            f"t={old.t:.6f} s: rig rebuilt (rig={new_params.rig}, attachment="
            f"{new_params.attachment}, state {'kept' if same_bodies else 'reset to rest'})")

    # ------------------------------------------------------------------ inputs
    def _on_hammer_request(self, msg: String) -> None:
        try:
            req = json.loads(msg.data)
            if not isinstance(req, dict):
                raise ValueError("expected a JSON object")
            peak, duration = self._check_blow(req)
            t0 = req.get("t")
            t0 = None if t0 is None else float(t0)
            if t0 is not None and not math.isfinite(t0):
                raise ValueError(f"t={t0!r} must be finite")
            pulse = self.sim.strike(peak, duration, t0=t0)
        except (KeyError, TypeError, ValueError) as exc:
            self.get_logger().error(f"hammer request refused: {exc} (got {msg.data!r})")
            return
        if pulse.t0 < self.sim.t:
            self.get_logger().warning(
                f"hammer request for t={pulse.t0:.6f} s arrived at t={self.sim.t:.6f} s: "
                "the blow is cut (send it ahead of time for a reproducible run)")
        self.get_logger().info(f"hammer blow scheduled: peak {peak:g} N, {duration:g} s at "
                               f"t={pulse.t0:.6f} s")

    def _on_rig_config(self, msg: String) -> None:
        try:
            req = json.loads(msg.data)
            if not isinstance(req, dict) or not req:
                raise ValueError("expected a non-empty JSON object")
        except ValueError as exc:
            self.get_logger().error(f"rig_config refused: {exc} (got {msg.data!r})")
            return
        unknown = sorted(k for k in req if k not in PLANT_FIELDS)
        if unknown:
            self.get_logger().error(f"rig_config refused: unknown plant parameter(s) "
                                    f"{', '.join(unknown)}")
            return
        defaults = PlantParameters()
        params = []
        for name, value in req.items():
            default = getattr(defaults, name)
            if value is None and isinstance(default, float):
                value = math.inf
            elif isinstance(default, float) and isinstance(value, int) and \
                    not isinstance(value, bool):
                value = float(value)
            params.append(Parameter(name, value=value))
        try:
            result = self.set_parameters_atomically(params)
        except (ParameterException, TypeError, ValueError) as exc:
            self.get_logger().error(f"rig_config refused: {' '.join(str(exc).split())}")
            return
        if not result.successful:
            if not self._run_active():     # while active the callback logged it already
                self.get_logger().error(f"rig_config refused: {result.reason}")
        else:
            self.get_logger().info(f"rig_config accepted ({', '.join(sorted(req))}); "
                                   "applied before the next step")

    def _on_voltage(self, raw: bytes) -> None:
        if not self._inputs:
            return       # deactivated: a message the executor had queued steps nothing
        if not frame_id_is(raw, self._frame):
            self._foreign(raw)
            return
        try:
            stamp, v, _, _ = decode_first_vector(raw)
        except (struct.error, IndexError):
            self.ignored_voltages += 1
            return
        if self.real_time:
            # the answer to a sample already published, the newest one; a stamp ahead of
            # the plant is no answer at all
            if not self.started or stamp > self._await_ns or stamp < self._v_stamp:
                self.ignored_voltages += 1
                return
            self._v_latest = v
            self._v_stamp = stamp
            self._v_wall = time.monotonic()
            return
        if not self.started or self.done or stamp != self._await_ns:
            self.ignored_voltages += 1
            return
        self._advance(v)

    def _foreign(self, raw: bytes) -> None:
        """A voltage without this run's id: counted, logged once, dropped."""
        self.ignored_voltages += 1
        self.foreign_voltages += 1
        if not self._foreign_logged:
            self._foreign_logged = True
            self.get_logger().warning(
                f"motor voltage from outside run {self.run_id} (frame_id "
                f"{frame_id(raw)!r}) dropped; counting the others silently")

    # ------------------------------------------------------------------ stepping
    def _publish(self, m: Measurement) -> None:
        ns = m.step * self.period_ns
        sec, nsec = divmod(ns, 1_000_000_000)
        # what the controller always needs first, so it computes while the rest goes out
        enc = self._enc
        self._pub_resolver.publish(enc.resolver(sec, nsec, m.actuator_position,
                                                m.actuator_velocity))
        self._pub_current.publish(enc.vector3_stamped(ns, m.motor_current))
        if not math.isnan(m.load_force):
            self._pub_load_cell.publish(enc.wrench_force(sec, nsec, m.load_force))
        if not math.isnan(m.pendulum_position):
            self._pub_string_pot.publish(enc.string_pot(sec, nsec, m.pendulum_position))
        self._pub_hammer.publish(enc.wrench_force(sec, nsec, m.hammer_force))
        self._pub_clock.publish(encode_clock(ns))
        self._await_ns = ns
        self._t_published = time.monotonic()

    def _finished(self) -> bool:
        return self.last_step is not None and self._k >= self.last_step

    def _advance(self, voltage: float) -> None:
        """Sample k was answered with ``voltage``: step to k + 1 and publish it."""
        if self._finished():
            self._finish()
            return
        self._apply_pending()
        self._m = self.sim.step(voltage)
        self.limits.observe(voltage, self.sim)
        self._k = self._m.step
        self._publish(self._m)

    def _finish(self) -> None:
        self.done = True
        self.finished.set_result(True)
        self._t_end = time.monotonic()
        if self._tick_timer is not None:
            self._tick_timer.cancel()
        wall = max(self._t_end - self._t_start, 1e-9)
        self.get_logger().info(
            f"done: {self._k + 1} samples ({self._k} steps) in {wall:.3f} s wall, "
            f"{self._k / wall:.0f} steps/s, {self.resends} resends, "
            f"{self.ignored_voltages} voltages ignored ({self.foreign_voltages} foreign), "
            f"{self.sim.rejected_commands} non-finite, drive current limit on "
            f"{self.sim.current_limited} sub-steps"
            + (f", {self.missed_answers} answers missed, {self.zero_holds} at 0 V"
               if self.real_time else ""))

    def _peers_ready(self) -> bool:
        rec = 1 if self.get_parameter("wait_for_recorder").value else 0
        ctl = 1 if self.get_parameter("wait_for_controller").value else 0
        sensors = [self._pub_resolver, self._pub_current, self._pub_load_cell,
                   self._pub_string_pot]
        if any(p.get_subscription_count() < ctl + rec for p in sensors):
            return False
        if any(p.get_subscription_count() < rec for p in (self._pub_hammer, self._pub_clock)):
            return False
        if ctl and self._sub_voltage.get_publisher_count() < 1:
            return False
        if rec:
            for topic in CONTROLLER_OUTPUTS:
                # the plant's own voltage subscription counts on the voltage topic
                need = 1 + (1 if topic == MOTOR_VOLTAGE else 0)
                if len(self.get_subscriptions_info_by_topic(topic)) < need:
                    return False
        return True

    def _start(self) -> None:
        self.started = True
        self._t_start = time.monotonic()
        self._k = 0
        self._m = self.sim.last
        self.get_logger().info("peers matched: starting at t=0")
        self._publish(self._m)
        if self.real_time:
            self._tick_timer = wall_timer(self, self.period, self._on_tick)

    def _on_tick(self) -> None:
        """Real time: one step with the latest voltage, 0 V once it is too old."""
        if self.done:
            return
        if self._finished():
            self._finish()
            return
        now = time.monotonic()
        # the answer to the sample just published is due; an older one is held for at most
        # hold_periods periods, then 0 V (as is no answer for command_timeout wall s)
        age = (self._await_ns - self._v_stamp) // self.period_ns if self._v_stamp >= 0 \
            else math.inf
        if age > 0:
            self.missed_answers += 1
        if age > self.hold_periods:
            self.zero_holds += 1
        if age > self.hold_periods or \
                now - self._v_wall > float(self.get_parameter("command_timeout").value):
            v = 0.0
            if not self._watchdog_tripped:
                self._watchdog_tripped = True
                self.get_logger().warning(
                    f"t={self.sim.t:.4f} s: no answer to the last {self.hold_periods} "
                    f"samples or none for {self.get_parameter('command_timeout').value:g} s: "
                    "applying 0 V")
        else:
            v = self._v_latest
            if self._watchdog_tripped:
                self._watchdog_tripped = False
                self.get_logger().info(f"t={self.sim.t:.4f} s: motor voltage back")
        self._apply_pending()
        self._m = self.sim.step(v)
        self.limits.observe(v, self.sim)
        self._k = self._m.step
        self._publish(self._m)
        if self._k == 2000 and self.zero_holds > 200:
            self.get_logger().warning(
                f"real time: {self.zero_holds} of the first 2000 periods had no answer within "
                f"{self.hold_periods} periods and got 0 V: the loop is not closed at this "
                "rate (use lockstep, or a longer period)")
        if not self._behind_logged and self._k >= 4000:
            rate = self._k / max(now - self._t_start, 1e-9)
            if rate < 0.9 / self.period:
                self._behind_logged = True
                self.get_logger().warning(f"real time: {rate:.0f} steps/s, below the "
                                          f"{1 / self.period:.0f} Hz asked; sim time lags")

    def poll(self) -> None:
        """The poll timer: end the run on a stop request, start when the peers match (or
        give up after ``start_timeout``), publish sample k again after ``resend_timeout``."""
        if self.finished.done():
            return
        if self._stop_requested:
            self.finished.set_result(False)
            return
        now = time.monotonic()
        if not self.started:
            self._wait_for_peers(now)
            return
        if not self.real_time and now - self._t_published > \
                float(self.get_parameter("resend_timeout").value):
            self.resends += 1
            if self.resends <= 3 or self.resends % 100 == 0:
                self.get_logger().warning(f"t={self._m.t:.6f} s: no answer within "
                                          f"{self.get_parameter('resend_timeout').value:g} s, "
                                          f"publishing the sample again ({self.resends})")
            self._publish(self._m)

    def _other_rig(self) -> str:
        """Who else publishes the plant's resolver samples on this domain ('' if nobody)."""
        others = [f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                  for i in self.get_publishers_info_by_topic(RESOLVER)]
        if len(others) <= 1:
            return ""          # this node's own publisher
        own = f"{self.get_namespace().rstrip('/')}/{self.get_name()}"
        if own in others:
            others.remove(own)
        # a node not yet known by name (rmw's graph info comes after its endpoints)
        return ", ".join(sorted(set(others))).replace(
            "_NODE_NAMESPACE_UNKNOWN_/_NODE_NAME_UNKNOWN_", "a node not named yet")

    def _wait_for_peers(self, now: float) -> None:
        other = self._other_rig() if self.get_parameter("single_rig").value else ""
        if other:
            # a second plant on the domain: its peers would answer both, the bags mix
            self.get_logger().error(
                f"another node publishes {RESOLVER} on ROS domain "
                f"{self.context.get_domain_id()} ({other}): two rigs "
                "on one domain; give this one its own ROS_DOMAIN_ID (TVC_DOMAIN_ID=N source "
                "scripts/env.sh)")
            self.exit_code = 1
            self.done = True
            self.finished.set_result(False)
            return
        if self._peers_ready():
            self._start()
            return
        peers = "controller" + (" and recorder" if self.get_parameter(
            "wait_for_recorder").value else "")
        timeout = float(self.get_parameter("start_timeout").value)
        if timeout > 0 and now - self._t_activated > timeout:
            self.get_logger().error(f"no {peers} matched after {timeout:g} s: giving up")
            self.exit_code = 1
            self.done = True
            self.finished.set_result(False)
        elif now - self._last_wait_log > 5.0:
            self._last_wait_log = now
            self.get_logger().info(f"waiting for the {peers} to subscribe")

    # ------------------------------------------------------------------ the end
    def stats(self) -> Dict[str, Any]:
        """What the run did (``stats_file``; the runner reads it)."""
        wall = (self._t_end or time.monotonic()) - self._t_start if self.started else 0.0
        return {"samples": self._k + 1 if self.started else 0, "steps": self._k,
                "wall_s": wall, "steps_per_s": self._k / wall if wall > 0 else 0.0,
                "resends": self.resends, "ignored_voltages": self.ignored_voltages,
                "foreign_voltages": self.foreign_voltages, "run_id": self.run_id,
                "rejected_commands": self.sim.rejected_commands if self.sim else 0,
                "current_limited_substeps": self.sim.current_limited if self.sim else 0,
                "missed_answers": self.missed_answers, "zero_holds": self.zero_holds,
                "voltage_clipped_periods": self.limits.voltage_clipped_periods,
                "hard_stop_contacts": self.limits.hard_stop_contacts,
                "t_end": self._m.t, "period": self.period, "real_time": self.real_time,
                "completed": bool(self.done and self.exit_code == 0)}

    def diagnostics(self, final: bool = False) -> List[Status]:
        """The statuses of a report (:mod:`tvc_plant_sim.diagnostics`): leveled by what
        happened since the previous report, or over the whole run if ``final``."""
        p = self.plant_params
        waiting = self.started and not self.done and not self.real_time
        now = PlantSnapshot(
            real_time=self.real_time, started=self.started, done=self.done,
            sim_time_s=self._m.t, voltage_limit_V=p.voltage_limit,
            drive_current_limit_A=p.drive_current_limit, hard_stop_m=p.hard_stop,
            resend_timeout_s=float(self.get_parameter("resend_timeout").value),
            answer_wait_s=time.monotonic() - self._t_published if waiting else 0.0,
            voltage_clipped_periods=self.limits.voltage_clipped_periods,
            current_limited_substeps=self.sim.current_limited,
            hard_stop_contacts=self.limits.hard_stop_contacts,
            hard_stop_contact_samples=self.limits.hard_stop_contact_samples,
            nonfinite_command_periods=self.sim.rejected_commands,
            resent_samples=self.resends, ignored_voltage_messages=self.ignored_voltages,
            foreign_voltage_messages=self.foreign_voltages,
            missed_answer_periods=self.missed_answers, zero_voltage_periods=self.zero_holds)
        before, self._diagnostics_before = self._diagnostics_before, now
        return plant_statuses(now, None if final else before, NODE_NAME, self.run_id)

    def report_diagnostics(self, final: bool = False) -> None:
        """Publish :meth:`diagnostics` on ``/diagnostics`` (the report timer; the end of the
        run with ``final``)."""
        if self.sim is not None and self._outputs:
            self._pub_diagnostics.publish(diagnostic_array(self.diagnostics(final)))

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until every published message is acknowledged (or ``timeout`` wall s)."""
        deadline = time.monotonic() + timeout
        ok = True
        for pub in self._outputs:
            left = max(0.0, deadline - time.monotonic())
            ok &= pub.wait_for_all_acked(Duration(seconds=left))
        return ok

    def write_stats(self) -> None:
        """Write :meth:`stats` to the ``stats_file`` parameter's path, if set; an OSError is
        logged."""
        path = str(self.get_parameter("stats_file").value or "")
        if not path:
            return
        try:
            write_json(path, self.stats())
        except OSError as exc:
            self.get_logger().error(f"cannot write stats_file {path}: {exc.strerror}")

    def end_run(self) -> int:
        """After the spin (run done, given up or stopped): wait until what was published is
        acknowledged, write ``stats_file``; returns the exit code."""
        if not self.done:
            self._t_end = time.monotonic()
        self.report_diagnostics(final=True)
        t_flush = time.monotonic()
        if not self.flush():
            self.get_logger().warning("not every message was acknowledged before exit")
        else:
            self.get_logger().info(f"all messages acknowledged "
                                   f"({time.monotonic() - t_flush:.3f} s)")
        self.write_stats()
        return self.exit_code


def main(args: Optional[List[str]] = None) -> int:
    """``plant_node``: 0 when the run is done or stopped, 1 when the peers never matched, 2
    on an invalid configuration, 130 on a second SIGINT/SIGTERM."""
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # bad --ros-args / params file
        print(f"[ERROR] [{NODE_NAME}]: cannot start: {one_line(exc)}", file=sys.stderr)
        return 2
    stop = StopFlag()
    node = None
    try:
        if wants_lifecycle(args):
            node = managed_variant(PlantNode)()
            stop.notify(node.stop)
            executor = make_executor()
            executor.add_node(node)
            spin_until_done(executor, node.lifecycle_done)
            return node.end_managed()
        node = PlantNode()
        stop.notify(node.stop)
        executor = make_executor()
        executor.add_node(node)
        spin_until_done(executor, node.finished)
        node.deactivate()
        code = node.end_run()
        node.cleanup()
        return code
    except StartupError as exc:
        rclpy.logging.get_logger(NODE_NAME).error(f"invalid configuration: {exc}")
        return 2
    except RCLError as exc:   # the node cannot join the domain (e.g. security settings)
        print(f"[ERROR] [{NODE_NAME}]: cannot start: {one_line(exc)}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130 if node is None or not node.done else node.exit_code
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    sys.exit(main())
