"""``controller_node``: the TVC-EMA controller as a ROS 2 node (``ros2 run tvc_controller
controller_node --ros-args --params-file <file with a tvc_controller section>``).

Wraps :class:`tvc_controller.controller.Controller`. Topics and QoS: ``docs/topics.md``.

Per-stamp collection
--------------------
Each sensor topic carries its sample time in ``header.stamp``. The node keeps the values it
has for each stamp and answers a stamp exactly once, as soon as it has what that sample needs:
``x1`` (``/tvc/resolver``) and ``I`` (``/tvc/motor_current``) always, ``Ft``
(``/tvc/load_cell``) when the DFF is on for that sample, ``x2`` (``/tvc/string_pot``) when the
PID feeds back the pendulum. (The controller's output does not depend on the others, so waiting
for them would only cost time; the rigid rig publishes neither.) The answer is
``/tvc/motor_voltage`` (stamp = the sample's), then ``/tvc/position_command`` and
``/tvc/current_command``. A resolver sample for a stamp already answered (the plant re-sent the
sample after a timeout) gets the cached voltage re-sent, never recomputed; samples older than
the last answer are ignored, except stamp 0, which means the plant restarted (the controller is
reset).

The profile (``/tvc/profile``, latched JSON, or parameter ``profile``) is evaluated at
``t = k * period`` with ``k = stamp / period``, the same float the in-process loop uses, so a
ROS run reproduces :func:`tvc_estimator.model.closed_loop.simulate` exactly. Before any profile the
setpoint is "hold position 0" (``wait_for_profile: true`` holds the answers back instead).
With ``wait_for_recorder: true`` (the runner sets it when a bag is recorded) no sample is
answered before the recorder's subscriptions to the four outputs are matched: a controller
started (or restarted) after the recorder would otherwise publish answers the bag never sees;
the plant re-sends the sample meanwhile, so nothing steps unrecorded.
A profile whose setpoints leave the stroke (position) or current limit is refused with one
line; the core still clips every setpoint and limits rate, current and voltage, so nothing a
publisher sends can bypass them. Non-finite setpoints are refused by the core (fault, last
valid setpoint kept) and logged.

Run identity: only samples whose ``header.frame_id`` is the run's ``run_id`` are used (not
given: the frame_id of the first sample at t=0, again after a plant restart); the answers
carry it. A sample stamped more than ``stamp_window`` sim s ahead of the last answer (of 0
before the first) is rejected, not waited for. Both are counted, logged once and dropped.

Lockstep checks: a stamp that is not a multiple of ``period``, or that does not follow the
last answered one by exactly one period, means the plant runs another period (or a stray
sample): the node answers 0 V with a fault (and logs it once), and keeps waiting for the next
sample, so a stray cannot stall the lockstep. Real time (``real_time: true``): samples may be
skipped; if none arrives for ``watchdog_timeout`` wall seconds the node publishes 0 V and
resets the controller (it re-enters its mode from rest when samples resume).

Hardware maxima: ``current_limit``, ``voltage_limit`` and ``stroke_limit`` may be lowered at
run time but never raised above the read-only ``max_current_limit`` (default the drive's
35 A), ``max_voltage_limit`` (160 V) and ``max_stroke_limit`` (the 0.06 m hard stops): such a
change is refused with one log line (and the ``set_parameters`` reason), as is a start
beyond them. (The plant's drive enforces its own limits anyway.)

Parameters: every field of :class:`~tvc_controller.parameters.ControllerParameters`; the gains
have no default, so a missing gain stops the node with one line (exit 2). Run-time changes are
validated the same way and take effect at the next sample with the controller reset, except
``period`` (read-only: it is the stamp grid). A parameter the node does not have is refused with
one line too. ``use_sim_time`` is true unless given.

Diagnostics: ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``) every wall second and once
when the node stops, statuses ``tvc_controller: watchdog``, ``tvc_controller: limits`` and
``tvc_controller: inputs`` (:mod:`tvc_controller.diagnostics`, which says what each level
means).

Life cycle: :meth:`ControllerNode.configure` (parameters, controller core, profile),
:meth:`~ControllerNode.activate` (publishers, subscriptions, the watchdog timer),
:meth:`~ControllerNode.deactivate`, :meth:`~ControllerNode.cleanup`; the constructor configures
and activates. With ``--lifecycle`` (``controller_node --lifecycle --ros-args ...``) it is a
managed node instead (:mod:`tvc_common.lifecycle`): it starts unconfigured and its manager
drives it through ``/tvc_controller/change_state``; deactivate is the safe state first
(:meth:`~ControllerNode.safe_state`: 0 V for the pending sample, the core reset), then no
more answers. SIGINT/SIGTERM: the node waits until its answers are acknowledged and exits 0.
"""

from __future__ import annotations

import json
import math
import struct
import sys
import time
from collections import OrderedDict
from dataclasses import MISSING, fields, replace
from typing import Any, Dict, List, Optional, Tuple

import rclpy
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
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

from tvc_common import errors, paper
from tvc_common.cdr import (
    FrameEncoders,
    decode_first_vector,
    decode_joint_state,
    encode_vector3_stamped,
    frame_id,
    frame_id_is,
)
from tvc_common.config import config_file
from tvc_common.contract import (
    CONTROLLER_STATE_TOPIC,
    DIAGNOSTICS_TOPIC,
    PROFILE_TOPIC,
    SIGNAL_TOPICS,
    STATUS_TOPICS,
    TOPICS,
)
from tvc_common.diagnostic_status import REPORT_PERIOD, Status
from tvc_common.errors import StartupError
from tvc_common.lifecycle import managed_variant, wants_lifecycle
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
from tvc_controller.controller import (
    Controller,
    ControllerInputs,
    ControllerOutput,
    Mode,
    Setpoint,
)
from tvc_controller.diagnostics import ControllerCounters, ControllerSnapshot, controller_statuses
from tvc_controller.parameters import (
    BOOLEAN_PARAMETERS,
    PARAMETER_CHOICES,
    PARAMETER_RANGES,
    ControllerParameters,
    InvalidParameter,
)
from tvc_controller.profiles import InvalidProfile, Profile

NODE_NAME = "tvc_controller"

# The contract's topics this node uses (tvc_common.contract, docs/topics.md).
RESOLVER, MOTOR_CURRENT, LOAD_CELL, STRING_POT, MOTOR_VOLTAGE, POSITION_COMMAND, \
    CURRENT_COMMAND = (SIGNAL_TOPICS[s][0] for s in (
        "actuator_position", "motor_current", "load_force", "pendulum_position",
        "motor_voltage", "position_command", "current_command"))
#: Wall s between two looks at the watchdog and a stop request.
POLL_PERIOD = 0.05

_FIELDS = {f.name: f for f in fields(ControllerParameters)}
#: Fields without a default: the gains, which must come from a parameters file.
_REQUIRED = tuple(n for n, f in _FIELDS.items()
                  if f.default is MISSING and f.default_factory is MISSING)

#: The node's own parameters: name -> (default, description, read_only).
NODE_PARAMETERS: Dict[str, Tuple[Any, str, bool]] = {
    "real_time": (False, "real-time mode: samples may be skipped, wall watchdog active", True),
    "profile": ("", "command profile as JSON (same as /tvc/profile); empty: none", False),
    "wait_for_profile": (False, "answer no sample before a profile is set", False),
    "wait_for_recorder": (False, "answer no sample before the recorder's subscriptions to "
                                 "the outputs are matched (a bag is recorded)", True),
    # the plant's sim time (/clock); rclpy's own parameter, with this node's default
    "use_sim_time": (True, "take the node's time from /clock (the plant's sim time)", False),
    "run_id": ("", "the run's identity (the plant's header.frame_id): only samples carrying "
                   "it are answered, answers carry it (empty: the one of the first sample "
                   "at t=0)", True),
    "stamp_window": (1.0, "sim s: a sample stamped further than this ahead of the last "
                          "answered one (or of 0 before the first) is rejected", True),
    # the hardware's maxima: the limits can be lowered at run time, never raised beyond these
    "max_current_limit": (paper.chosen("drive_current_limit"),
                          "hardware maximum of current_limit [A] (the drive's)", True),
    "max_voltage_limit": (paper.chosen("drive_voltage_limit"),
                          "hardware maximum of voltage_limit [V] (the drive's)", True),
    "max_stroke_limit": (paper.chosen("hard_stop"),
                         "hardware maximum of stroke_limit [m] (the hard stops)", True),
}
#: Limit field -> the node parameter holding its hardware maximum.
HARDWARE_MAXIMA = {"current_limit": "max_current_limit", "voltage_limit": "max_voltage_limit",
                   "stroke_limit": "max_stroke_limit"}
HOLD = Setpoint(mode=Mode.POSITION, position=0.0)
_CACHE = 16             # answered stamps kept for re-sending
#: Fields the node itself uses beyond the core (the stamp grid): fixed once configured.
_READ_ONLY_FIELDS = frozenset({"period"})
#: sample key -> the topic it comes from (for the log)
_SAMPLE_TOPICS = {"x1": RESOLVER, "I": MOTOR_CURRENT, "Ft": LOAD_CELL, "x2": STRING_POT}


def _descriptor(name: str) -> ParameterDescriptor:
    if name in PARAMETER_RANGES:
        lo, hi, unit, desc = PARAMETER_RANGES[name]
        return ParameterDescriptor(
            name=name, description=f"{desc} [{unit}]", dynamic_typing=True,
            read_only=name in _READ_ONLY_FIELDS,
            floating_point_range=[FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                     step=0.0)])
    if name in PARAMETER_CHOICES:
        choices, desc = PARAMETER_CHOICES[name]
        return ParameterDescriptor(name=name, description=f"{desc}: {' | '.join(choices)}",
                                   additional_constraints=f"one of {', '.join(choices)}")
    if name in NODE_PARAMETERS:
        _, desc, read_only = NODE_PARAMETERS[name]
        return ParameterDescriptor(name=name, description=desc, read_only=read_only)
    return ParameterDescriptor(name=name, description=BOOLEAN_PARAMETERS.get(name, name))


def _declarations() -> List[Tuple[str, Any, ParameterDescriptor]]:
    """(name, default, descriptor): the controller's fields (the gains without a default:
    they come from the parameters file), then the node's own."""
    out = [(n, None if n in _REQUIRED else f.default, _descriptor(n)) for n, f in _FIELDS.items()]
    out += [(n, default, _descriptor(n)) for n, (default, _, _) in NODE_PARAMETERS.items()]
    return out


def _example_params_file() -> str:
    try:
        return config_file("tvc_plant_sim", "paper.yaml")
    except errors.InvalidParameter:     # the shared base: tvc_plant_sim need not be installed
        return "tvc_plant_sim's config/paper.yaml"


class ControllerNode(Node):
    """The controller; see the module docstring."""

    def __init__(self, *, autostart: bool = True, **kwargs: Any) -> None:
        # every override is declared, so the ones this node does not have can be refused
        super().__init__(NODE_NAME, automatically_declare_parameters_from_overrides=True,
                         **kwargs)
        self._declared = False
        self._parameters_callback = None
        self._outputs: List[Any] = []
        self._inputs: List[Any] = []
        self._poll_timer = None
        self._diagnostics_timer = None
        self.controller: Optional[Controller] = None
        if autostart:
            self.configure()
            self.activate()
        else:                 # managed (tvc_common.lifecycle): its manager configures it
            self._declare_parameters()
            self._declared = True

    # ------------------------------------------------------------------ life cycle
    def configure(self) -> None:
        """Parameters, the controller core and the profile (lifecycle: on_configure).

        Raises :class:`~tvc_common.errors.StartupError` (one line) on a value it refuses.
        """
        if not self._declared:
            self._declare_parameters()
            self._declared = True
        self.params = self._read_params({n: self.get_parameter(n).value for n in _FIELDS})
        beyond = self._beyond_hardware(self.params)
        if beyond:
            raise StartupError(beyond)
        self.controller = Controller(self.params)
        self.period = float(self.params.period)
        self.period_ns = int(round(self.period * 1e9))
        if abs(self.period * 1e9 - self.period_ns) > 1e-6:
            raise StartupError(f"period={self.period!r}: must be a whole number of ns")
        self.real_time = bool(self.get_parameter("real_time").value)
        self.run_id: Optional[str] = str(self.get_parameter("run_id").value or "") or None
        self._adopt = self.run_id is None      # take it from the plant's t=0 sample
        self._set_run_id(self.run_id)
        self.stamp_window_ns = int(round(float(self.get_parameter("stamp_window").value) * 1e9))
        if not self.stamp_window_ns >= self.period_ns:
            raise StartupError(f"stamp_window={self.get_parameter('stamp_window').value!r}: "
                               f"must be at least one period ({self.period:g} s)")
        self.foreign = 0                  # samples without this run's id, dropped
        self.rejected_stamps = 0          # samples stamped outside the window, dropped
        self._foreign_logged = False
        self._window_logged = False
        self.profile: Optional[Profile] = None
        text = str(self.get_parameter("profile").value or "")
        if text:
            try:
                self.profile = self._load_profile(text, self.params)
            except InvalidProfile as exc:
                raise StartupError(str(exc)) from None
        self._pending_params: Optional[ControllerParameters] = None
        self._reset_state()
        self.answered = 0
        self.resent = 0
        self.stale = 0
        self.counts = ControllerCounters()   # saturations, faults, missed samples (diagnostics)
        self._diagnostics_before: Optional[ControllerSnapshot] = None
        self.finished = Future()          # done on a stop request (what main spins for)
        self._stop_requested = False
        self._parameters_callback = self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f"period={self.period:g} s, feedback={self.params.position_feedback}, "
            f"dff_enabled={self.params.dff_enabled}, profile="
            f"{self.profile.spec.get('kind') if self.profile else 'none (hold 0)'}, "
            f"mode={'real time' if self.real_time else 'lockstep'}")

    def activate(self) -> None:
        """Publishers, subscriptions and the watchdog timer (lifecycle: on_activate)."""
        def publisher(topic: str):
            spec = TOPICS[topic]
            return self.create_publisher(message_class(spec.msgtype), topic,
                                         contract_qos(spec.qos))

        def sensor(topic: str, callback):
            return self.create_subscription(message_class(TOPICS[topic].msgtype), topic,
                                            callback, contract_qos("node_reader"), raw=True)

        self._pub_voltage = publisher(MOTOR_VOLTAGE)
        self._pub_position = publisher(POSITION_COMMAND)
        self._pub_current = publisher(CURRENT_COMMAND)
        self._pub_state = publisher(CONTROLLER_STATE_TOPIC)
        self._pub_diagnostics = self.create_publisher(
            message_class(STATUS_TOPICS[DIAGNOSTICS_TOPIC].msgtype), DIAGNOSTICS_TOPIC,
            contract_qos(STATUS_TOPICS[DIAGNOSTICS_TOPIC].qos))
        self._outputs = [self._pub_voltage, self._pub_position, self._pub_current,
                         self._pub_state, self._pub_diagnostics]
        self._inputs = [
            sensor(RESOLVER, self._on_resolver),
            sensor(MOTOR_CURRENT, self._on_current),
            sensor(LOAD_CELL, self._on_load_cell),
            sensor(STRING_POT, self._on_string_pot),
            self.create_subscription(String, PROFILE_TOPIC, self._on_profile,
                                     contract_qos(TOPICS[PROFILE_TOPIC].qos)),
        ]
        # also what lets SIGINT/SIGTERM be seen while no sample arrives (StopFlag)
        self._poll_timer = wall_timer(self, POLL_PERIOD, self.poll)
        self._diagnostics_timer = wall_timer(self, REPORT_PERIOD, self.report_diagnostics)

    def deactivate(self) -> None:
        """Stop answering (lifecycle: on_deactivate): the timer and the subscriptions go;
        the publishers stay, so the answers sent can still be acknowledged (:meth:`flush`)."""
        for timer in (self._poll_timer, self._diagnostics_timer):
            if timer is not None:
                self.destroy_timer(timer)
        self._poll_timer = self._diagnostics_timer = None
        for sub in self._inputs:
            self.destroy_subscription(sub)
        self._inputs = []

    def cleanup(self) -> None:
        """Drop the publishers and the controller core (lifecycle: on_cleanup)."""
        for pub in self._outputs:
            self.destroy_publisher(pub)
        self._outputs = []
        if self._parameters_callback is not None:
            self.remove_on_set_parameters_callback(self._parameters_callback)
            self._parameters_callback = None
        self.controller = None
        self._pending_params = None

    def safe_state(self) -> None:
        """0 V (lifecycle: first thing of on_deactivate): the core is reset and the newest
        sample not answered yet (else the last one answered) is answered 0 V, so a real-time
        plant applies 0 V at once and a lockstep plant's last step is at 0 V."""
        if self.controller is not None:
            self.controller.reset()
        pending = [s for s in self._samples
                   if self._last_answered is None or s > self._last_answered]
        stamp = max(pending) if pending else self._last_answered
        if stamp is None:
            return
        self._pub_voltage.publish(self._encode(stamp, 0.0))
        self._last_answered = stamp
        self._samples.clear()
        self._publish_state(ControllerOutput(0.0, 0.0, 0.0, 0.0, Mode.OFF,
                                             "deactivated: 0 V"), False, stamp * 1e-9)

    def stop(self) -> None:
        """End the spin at the next poll (SIGINT/SIGTERM). Only sets a flag, so it may be
        called from a signal handler."""
        self._stop_requested = True

    def _set_run_id(self, run_id: Optional[str]) -> None:
        """Adopt ``run_id`` (None: not known yet) for the answers and the sample check."""
        self.run_id = run_id
        self._frame = None if run_id is None else run_id.encode("utf-8")
        enc = FrameEncoders(run_id or "")
        self._encode = enc.vector3_stamped if run_id else encode_vector3_stamped

    def _admit(self, raw: bytes, stamp: Optional[int] = None) -> bool:
        """Whether a sample belongs to this run: its frame_id is the run's (the first at
        t=0 sets it when ``run_id`` was not given), and its stamp is within
        ``stamp_window`` of the last answer. Others are counted, logged once, dropped."""
        if self._frame is None or (self._adopt and stamp == 0 and
                                   not frame_id_is(raw, self._frame)):
            # not given: the plant's sample t=0 names the run (again after a plant restart)
            if stamp != 0:
                return self._drop_foreign(raw, "before the run's first sample (t=0)")
            if self._frame is not None:
                self._restart()
            self._set_run_id(frame_id(raw) or "")
            self.get_logger().info(f"run_id {self.run_id!r} taken from the sample at t=0")
        elif not frame_id_is(raw, self._frame):
            return self._drop_foreign(raw, f"not run {self.run_id!r}")
        if stamp is not None:
            last = self._last_answered if self._last_answered is not None else 0
            if stamp > last + self.stamp_window_ns or stamp < 0:
                self.rejected_stamps += 1
                if not self._window_logged:
                    self._window_logged = True
                    self.get_logger().warning(
                        f"sample t={stamp * 1e-9:.6f} s rejected: beyond stamp_window "
                        f"{self.stamp_window_ns * 1e-9:g} s of t={last * 1e-9:.6f} s "
                        "(counting the others silently)")
                return False
        return True

    def _drop_foreign(self, raw: bytes, why: str) -> bool:
        self.foreign += 1
        if not self._foreign_logged:
            self._foreign_logged = True
            self.get_logger().warning(f"sample with frame_id {frame_id(raw)!r} dropped: {why} "
                                      "(counting the others silently)")
        return False

    def _reset_state(self) -> None:
        self._samples: Dict[int, Dict[str, float]] = {}
        self._answers: "OrderedDict[int, bytes]" = OrderedDict()
        self._last_answered: Optional[int] = None
        self._state: Optional[Tuple[str, bool, str]] = None
        self._logged_faults: set = set()
        self._last_sample_wall = -math.inf
        self._watchdog_tripped = False
        self._waiting_logged = False
        self._incomplete_logged = -math.inf
        self._readers_matched = False
        self._readers_logged = False

    # ------------------------------------------------------------------ parameters
    def _declare_parameters(self) -> None:
        given = given_parameters(self)
        for name, default, descriptor in _declarations():
            try:
                declare_with_descriptor(self, name, default, descriptor)
            except InvalidParameterValueException:
                if name in PARAMETER_RANGES:
                    lo, hi, unit, desc = PARAMETER_RANGES[name]
                    raise StartupError(f"{name} = {given.get(name)!r} out of range "
                                       f"[{lo:g}, {hi:g}] {unit} ({desc})") from None
                raise StartupError(f"{name} = {given.get(name)!r}: invalid") from None
            except InvalidParameterTypeException:
                raise StartupError(f"{name} = {given.get(name)!r}: wrong type (expected "
                                   f"{type(default).__name__})") from None
            except ParameterException as exc:
                raise StartupError(" ".join(str(exc).split())) from None
        unknown = unknown_parameters(self, set(_FIELDS) | set(NODE_PARAMETERS))
        if unknown:
            raise StartupError(f"unknown parameter(s) {', '.join(unknown)} for {NODE_NAME} "
                               "(not fields of ControllerParameters nor node parameters)")

    @staticmethod
    def _read_params(values: Dict[str, Any]) -> ControllerParameters:
        mapping = {n: v for n, v in values.items() if v is not None}
        missing = [n for n in _REQUIRED if n not in mapping]
        if missing:
            raise StartupError(
                f"missing controller gain(s) {', '.join(missing)}: give them with --ros-args "
                "--params-file <file with a tvc_controller section>, e.g. "
                f"{_example_params_file()}")
        try:
            params = ControllerParameters.from_mapping(mapping)
        except InvalidParameter as exc:
            raise StartupError(str(exc)) from None
        if params.current_loop_in_drive:
            raise StartupError(
                f"current_loop={params.current_loop}, current_loop_rate="
                f"{params.current_loop_rate:g}: a current loop in the drive runs in-process only "
                "(tvc_estimator's closed loop); the ROS lockstep carries a voltage, so use "
                "current_loop: digital at the control rate here")
        return params

    def _beyond_hardware(self, params: ControllerParameters) -> str:
        """The one line for a limit above its hardware maximum (:data:`HARDWARE_MAXIMA`),
        or ''."""
        for name, maximum in HARDWARE_MAXIMA.items():
            value, top = getattr(params, name), float(self.get_parameter(maximum).value)
            if value > top:
                return (f"{name}={value:g} exceeds the hardware maximum {maximum}={top:g} "
                        "(read-only, set at start)")
        return ""

    def _on_set_parameters(self, params: List[Parameter]) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name in _FIELDS}
        profile = next((p.value for p in params if p.name == "profile"), None)
        if changes:
            values = (self._pending_params or self.params).to_mapping()
            values.update(changes)
            try:
                new = self._read_params(values)
            except StartupError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            beyond = self._beyond_hardware(new)
            if beyond:
                self.get_logger().error(f"parameter change refused: {beyond}")
                return SetParametersResult(successful=False, reason=beyond)
        else:
            new = None
        if profile is not None:
            try:
                prof = self._load_profile(str(profile), new or self.params) if profile else None
            except InvalidProfile as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            self._set_profile(prof, "parameter")
        if new is not None:
            self._pending_params = new
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ profile
    @staticmethod
    def _load_profile(text: str, params: ControllerParameters) -> Profile:
        prof = Profile.from_json(text)
        span = prof.duration if math.isfinite(prof.duration) else 20.0
        span = min(span, 600.0)
        step = max(params.period, span / 20000.0)
        limit, what = ((params.stroke_limit, "position") if prof.mode is Mode.POSITION else
                       (params.current_limit, "current") if prof.mode is Mode.CURRENT else
                       (math.inf, ""))
        if math.isfinite(limit):
            n = int(span / step) + 2
            for i in range(n):
                t = i * step
                sp = prof.setpoint(t)
                v = sp.position if prof.mode is Mode.POSITION else sp.current
                if not math.isfinite(v):
                    raise InvalidProfile(f"profile refused: {what} setpoint {v!r} at t={t:g} s")
                if abs(v) > limit * (1 + 1e-12):
                    unit = "m" if what == "position" else "A"
                    name = "stroke_limit" if what == "position" else "current_limit"
                    raise InvalidProfile(f"profile refused: {what} setpoint {v:.6g} {unit} at "
                                         f"t={t:.6g} s exceeds {name} {limit:g} {unit}")
        return prof

    def _set_profile(self, prof: Optional[Profile], source: str) -> None:
        self.profile = prof
        self.get_logger().info(f"profile from {source}: "
                               + (prof.to_json() if prof is not None else "none (hold 0)"))
        if prof is not None:
            for stamp in sorted(self._samples)[-1:]:
                self._try_answer(stamp)

    def _on_profile(self, msg: String) -> None:
        try:
            prof = self._load_profile(msg.data, self._pending_params or self.params)
        except InvalidProfile as exc:
            self.get_logger().error(f"{exc}; keeping the previous profile")
            return
        self._set_profile(prof, "/tvc/profile")

    # ------------------------------------------------------------------ sensors
    def _on_resolver(self, raw: bytes) -> None:
        try:
            stamp, x1, _ = decode_joint_state(raw, "actuator")
        except (struct.error, IndexError):
            return
        if not self._admit(raw, stamp):
            return
        if stamp in self._answers:        # the plant re-sent the sample: same answer
            self._pub_voltage.publish(self._answers[stamp])
            self.resent += 1
            return
        self._on_sensor(stamp, "x1", x1)

    def _on_current(self, raw: bytes) -> None:
        try:
            stamp, i, _, _ = decode_first_vector(raw)
        except struct.error:
            return
        if not self._admit(raw, stamp):
            return
        self._on_sensor(stamp, "I", i)

    def _on_load_cell(self, raw: bytes) -> None:
        try:
            stamp, f, _, _ = decode_first_vector(raw)
        except struct.error:
            return
        if not self._admit(raw, stamp):
            return
        self._on_sensor(stamp, "Ft", f)

    def _on_string_pot(self, raw: bytes) -> None:
        try:
            stamp, x2, _ = decode_joint_state(raw, "pendulum")
        except (struct.error, IndexError):
            return
        if not self._admit(raw, stamp):
            return
        self._on_sensor(stamp, "x2", x2)

    def _on_sensor(self, stamp: int, key: str, value: float) -> None:
        if stamp in self._answers:
            return
        last = self._last_answered
        if last is not None and stamp < last:
            if stamp == 0:
                self.get_logger().warning("sample t=0 after t="
                                          f"{last * 1e-9:.6f} s: plant restarted, resetting")
                self._restart()
            else:
                self.stale += 1
                return
        sample = self._samples.setdefault(stamp, {})
        resent = key == "x1" and "x1" in sample
        sample[key] = value
        self._last_sample_wall = time.monotonic()
        if self._watchdog_tripped:
            self._watchdog_tripped = False
            self.get_logger().info(f"t={stamp * 1e-9:.6f} s: sensor samples back")
        if len(self._samples) > 64:        # real time: forget incomplete old samples
            for old in sorted(self._samples)[:-16]:
                del self._samples[old]
        self._try_answer(stamp)
        if resent and stamp not in self._answers:
            self._warn_incomplete(stamp)

    def _warn_incomplete(self, stamp: int) -> None:
        """The plant re-sent a sample this node still cannot answer: say what is missing
        (e.g. DFF on with a rig that has no load cell), at most every 5 s."""
        now = time.monotonic()
        if now - self._incomplete_logged < 5.0:
            return
        self._incomplete_logged = now
        s = self._samples.get(stamp, {})
        missing = [f"{k} ({t})" for k, t in _SAMPLE_TOPICS.items() if k not in s]
        why = ("waiting for a profile (wait_for_profile)" if self.profile is None and
               self.get_parameter("wait_for_profile").value else
               f"still missing {', '.join(missing)}" if missing else "")
        if why:
            self.get_logger().warning(f"sample t={stamp * 1e-9:.6f} s re-sent by the plant, "
                                      f"not answered: {why}")

    def _restart(self) -> None:
        self.controller.reset()
        self._samples.clear()
        self._answers.clear()
        self._last_answered = None

    # ------------------------------------------------------------------ the step
    def _try_answer(self, stamp: int) -> None:
        if not self._inputs:
            return       # deactivated: a sample the executor had queued gets no answer
        s = self._samples.get(stamp)
        if s is None or "x1" not in s or "I" not in s:
            return
        if self.profile is None and self.get_parameter("wait_for_profile").value:
            if not self._waiting_logged:
                self._waiting_logged = True
                self.get_logger().info("waiting for a profile before answering")
            return
        if not self._readers_matched and not self._readers_ready():
            return
        k, rem = divmod(stamp, self.period_ns)
        fault = ""
        if rem:
            fault = (f"sample t={stamp * 1e-9:.9f} s is not a multiple of period "
                     f"{self.period:g} s: plant and controller periods differ")
        elif not self.real_time and self._last_answered is not None and \
                stamp != self._last_answered + self.period_ns:
            fault = (f"sample t={stamp * 1e-9:.9f} s follows t={self._last_answered * 1e-9:.9f}"
                     f" s, not one period {self.period:g} s later: plant and controller "
                     "periods differ")
        t = k * self.period
        if fault:
            out = ControllerOutput(0.0, 0.0, 0.0, 0.0, Mode.OFF, fault)
            dff_on = False
        else:
            sp = self.profile.setpoint(t) if self.profile is not None else HOLD
            dff_on = self.params.dff_enabled if sp.dff_enabled is None else bool(sp.dff_enabled)
            if Mode(sp.mode) is Mode.POSITION:
                if dff_on and "Ft" not in s:
                    return
                if self.params.position_feedback == "pendulum" and "x2" not in s:
                    return
            if self._pending_params is not None:
                self.params, self._pending_params = self._pending_params, None
                self.controller = Controller(self.params)
                self.get_logger().info(f"t={t:.6f} s: new parameters, controller reset")
            out = self.controller.step(ControllerInputs(
                actuator_position=s["x1"], motor_current=s["I"],
                load_force=s.get("Ft", 0.0), pendulum_position=s.get("x2", math.nan)), sp)
            self.counts.count_output(out, self.params)
        encode = self._encode
        v = encode(stamp, out.voltage)
        self._pub_voltage.publish(v)
        self._pub_position.publish(encode(stamp, out.position_command))
        self._pub_current.publish(encode(stamp, out.current_command, out.dff_term))
        if fault:
            # a fault answer (0 V) tells the plant, but moves nothing: the run's next sample
            # is still answered normally, so no stray sample can stall the lockstep
            self._samples.pop(stamp, None)
            self._publish_state(out, False, t)
            self.counts.period_fault_samples += 1
            return
        self.counts.count_gap(stamp, self._last_answered, self.period_ns)
        self.answered += 1
        self._answers[stamp] = v
        while len(self._answers) > _CACHE:
            self._answers.popitem(last=False)
        self._last_answered = stamp
        for old in [x for x in self._samples if x <= stamp]:
            del self._samples[old]
        self._publish_state(out, dff_on and out.mode is Mode.POSITION, t)

    def _readers_ready(self) -> bool:
        """Whether the outputs' readers are matched (``wait_for_recorder``): the plant's on
        the voltage, the recorder's on all four; once true, never asked again."""
        if self.get_parameter("wait_for_recorder").value:
            # the run's outputs, which the recorder records (not /diagnostics)
            for pub in (self._pub_voltage, self._pub_position, self._pub_current,
                        self._pub_state):
                if pub.get_subscription_count() < (2 if pub is self._pub_voltage else 1):
                    if not self._readers_logged:
                        self._readers_logged = True
                        self.get_logger().info("waiting for the recorder to subscribe before "
                                               "answering")
                    return False
        self._readers_matched = True
        return True

    def _publish_state(self, out: ControllerOutput, dff: bool, t: float) -> None:
        state = (out.mode.value, bool(dff), out.fault)
        if state == self._state:
            return
        self._state = state
        self._pub_state.publish(String(data=json.dumps(
            {"mode": state[0], "dff_enabled": state[1], "fault": state[2], "t": t},
            sort_keys=True)))
        if out.fault and out.fault not in self._logged_faults:
            self._logged_faults.add(out.fault)
            self.get_logger().warning(f"t={t:.6f} s: {out.fault}")

    # ------------------------------------------------------------------ watchdog

    # ------------------------------------------------------------------ watchdog, the end
    def poll(self) -> None:
        """The poll timer: end the spin on a stop request; real time: stop the motor when
        sensors stop for ``watchdog_timeout`` (wall)."""
        if self._stop_requested and not self.finished.done():
            self.finished.set_result(True)
        if not self.real_time or self._last_answered is None or self._watchdog_tripped:
            return
        if time.monotonic() - self._last_sample_wall > self.params.watchdog_timeout:
            self._watchdog_tripped = True
            self.counts.watchdog_trips += 1
            self.controller.reset()
            stamp = self._last_answered
            self._pub_voltage.publish(self._encode(stamp, 0.0))
            fault = f"watchdog: no sensor samples for {self.params.watchdog_timeout:g} s"
            self._publish_state(ControllerOutput(0.0, 0.0, 0.0, 0.0, Mode.OFF, fault), False,
                                stamp * 1e-9)

    def diagnostics(self, final: bool = False) -> List[Status]:
        """The statuses of a report (:mod:`tvc_controller.diagnostics`): leveled by what
        happened since the previous report, or since the start if ``final``."""
        p = self.params
        last = self._last_answered
        now = ControllerSnapshot(
            real_time=self.real_time, sim_time_s=0.0 if last is None else last * 1e-9,
            answered_samples=self.answered,
            sample_age_s=time.monotonic() - self._last_sample_wall,
            watchdog_timeout_s=p.watchdog_timeout, watchdog_tripped=self._watchdog_tripped,
            stroke_limit_m=p.stroke_limit, current_limit_A=p.current_limit,
            voltage_limit_V=p.voltage_limit, counters=replace(self.counts),
            foreign_samples=self.foreign, out_of_window_samples=self.rejected_stamps,
            stale_samples=self.stale, resent_answer_messages=self.resent)
        before, self._diagnostics_before = self._diagnostics_before, now
        return controller_statuses(now, None if final else before, NODE_NAME,
                                   self.run_id or "")

    def report_diagnostics(self, final: bool = False) -> None:
        """Publish :meth:`diagnostics` on ``/diagnostics`` (the report timer; the end with
        ``final``)."""
        if self.controller is not None and self._outputs:
            self._pub_diagnostics.publish(diagnostic_array(self.diagnostics(final)))

    def flush(self, timeout: float = 3.0) -> bool:
        """Wait until the published messages are acknowledged (or ``timeout`` wall s)."""
        deadline = time.monotonic() + timeout
        ok = True
        for pub in self._outputs:
            ok &= pub.wait_for_all_acked(Duration(seconds=max(0.0, deadline - time.monotonic())))
        return ok

    def end_run(self) -> None:
        """After the spin: the final report, wait until the answers are acknowledged, log what
        was done."""
        self.report_diagnostics(final=True)
        self.flush()
        self.get_logger().info(f"stopping: {self.answered} samples answered, {self.resent} "
                               f"answers re-sent, {self.stale} stale samples ignored, "
                               f"{self.foreign} foreign samples and {self.rejected_stamps} "
                               "out-of-window stamps dropped")


def main(args: Optional[List[str]] = None) -> int:
    """``controller_node``: runs until SIGINT/SIGTERM, then 0; 2 on an invalid
    configuration."""
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # bad --ros-args / params file
        print(f"[ERROR] [{NODE_NAME}]: cannot start: {one_line(exc)}", file=sys.stderr)
        return 2
    stop = StopFlag()
    node = None
    try:
        if wants_lifecycle(args):
            node = managed_variant(ControllerNode)()
            stop.notify(node.stop)
            executor = make_executor()
            executor.add_node(node)
            spin_until_done(executor, node.lifecycle_done)
            return node.end_managed()
        node = ControllerNode()
        stop.notify(node.stop)
        executor = make_executor()
        executor.add_node(node)
        spin_until_done(executor, node.finished)
        node.deactivate()
        node.end_run()
        node.cleanup()
        return 0
    except StartupError as exc:
        rclpy.logging.get_logger(NODE_NAME).error(f"invalid configuration: {exc}")
        return 2
    except RCLError as exc:   # the node cannot join the domain (e.g. security settings)
        print(f"[ERROR] [{NODE_NAME}]: cannot start: {one_line(exc)}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    sys.exit(main())
