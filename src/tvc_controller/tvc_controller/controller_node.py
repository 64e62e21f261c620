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
A profile whose setpoints leave the stroke (position) or current limit is refused with one
line; the core still clips every setpoint and limits rate, current and voltage, so nothing a
publisher sends can bypass them. Non-finite setpoints are refused by the core (fault, last
valid setpoint kept) and logged.

Lockstep checks: a stamp that is not a multiple of ``period``, or that does not follow the
last answered one by exactly one period, means the plant runs another period: the node answers
0 V with a fault (and logs it once). Real time (``real_time: true``): samples may be skipped;
if none arrives for ``watchdog_timeout`` wall seconds the node publishes 0 V and resets the
controller (it re-enters its mode from rest when samples resume).

Parameters: every field of :class:`~tvc_controller.parameters.ControllerParameters`; the gains
have no default, so a missing gain stops the node with one line (exit 2). Run-time changes are
validated the same way and take effect at the next sample with the controller reset.
"""

from __future__ import annotations

import json
import math
import signal
import struct
import sys
import time
from collections import OrderedDict
from dataclasses import MISSING, fields
from typing import Any, Dict, List, Optional, Tuple

import rclpy
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.duration import Duration
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterException)
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from tvc_controller.controller import Controller, ControllerInputs, ControllerOutput, Mode, \
    Setpoint
from tvc_controller.parameters import (BOOLEAN_PARAMETERS, PARAMETER_CHOICES, PARAMETER_RANGES,
                                       ControllerParameters, InvalidParameter)
from tvc_controller.profiles import InvalidProfile, Profile

NODE_NAME = "tvc_controller"

# QoS: docs/topics.md
LOCKSTEP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
SENSOR_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

_FIELDS = {f.name: f for f in fields(ControllerParameters)}
#: Fields without a default: the gains, which must come from a parameters file.
_REQUIRED = tuple(n for n, f in _FIELDS.items()
                  if f.default is MISSING and f.default_factory is MISSING)

#: The node's own parameters: name -> (default, description, read_only).
NODE_PARAMETERS: Dict[str, Tuple[Any, str, bool]] = {
    "real_time": (False, "real-time mode: samples may be skipped, wall watchdog active", True),
    "profile": ("", "command profile as JSON (same as /tvc/profile); empty: none", False),
    "wait_for_profile": (False, "answer no sample before a profile is set", False),
}
HOLD = Setpoint(mode=Mode.POSITION, position=0.0)
_CACHE = 16             # answered stamps kept for re-sending


def _descriptor(name: str) -> ParameterDescriptor:
    if name in PARAMETER_RANGES:
        lo, hi, unit, desc = PARAMETER_RANGES[name]
        return ParameterDescriptor(
            name=name, description=f"{desc} [{unit}]", dynamic_typing=True,
            floating_point_range=[FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                     step=0.0)])
    if name in PARAMETER_CHOICES:
        choices, desc = PARAMETER_CHOICES[name]
        return ParameterDescriptor(name=name, description=f"{desc}: {' | '.join(choices)}",
                                   additional_constraints=f"one of {', '.join(choices)}")
    return ParameterDescriptor(name=name, description=BOOLEAN_PARAMETERS.get(name, name))


def cli_parameter_overrides(node: Node) -> Dict[str, Any]:
    """Parameters given to this node on the command line / params file (name -> value)."""
    overrides = getattr(node, "_parameter_overrides", {}) or {}
    return {name: p.value for name, p in overrides.items()}


# ------------------------------------------------------------------------------------------
# CDR (XCDR1) decoders for the sensor messages, encoder for Vector3Stamped
# ------------------------------------------------------------------------------------------

def _header(raw: bytes) -> Tuple[str, int, int]:
    """(endianness prefix, stamp ns, body offset after the header)."""
    e = "<" if raw[1] == 1 else ">"
    sec, nsec, n = struct.unpack_from(e + "iII", raw, 4)
    return e, sec * 1_000_000_000 + nsec, 12 + n


def decode_joint_state(raw: bytes, joint: str) -> Tuple[int, float, float]:
    """(stamp ns, position, velocity) of ``joint`` in a serialized sensor_msgs/JointState
    (the only joint if the names do not say; NaN where absent)."""
    e, stamp, off = _header(raw)
    off += (-off) % 4
    (count,) = struct.unpack_from(e + "I", raw, 4 + off)
    off += 4
    names = []
    for _ in range(count):
        off += (-off) % 4
        (n,) = struct.unpack_from(e + "I", raw, 4 + off)
        names.append(raw[4 + off + 4: 4 + off + 3 + n].decode("utf-8", "replace"))
        off += 4 + n
    if joint in names:
        idx = names.index(joint)
    elif len(names) <= 1:
        idx = 0
    else:
        return stamp, math.nan, math.nan
    out = []
    for _ in range(2):                  # position, velocity
        off += (-off) % 4
        (n,) = struct.unpack_from(e + "I", raw, 4 + off)
        off += 4
        if n:
            off += (-off) % 8
        value = struct.unpack_from(e + "d", raw, 4 + off + 8 * idx)[0] if idx < n else math.nan
        out.append(value)
        off += 8 * n
    return stamp, out[0], out[1]


def decode_first_vector(raw: bytes) -> Tuple[int, float, float, float]:
    """(stamp ns, x, y, z) of the first Vector3 after the header: Vector3Stamped.vector,
    WrenchStamped.wrench.force."""
    e, stamp, off = _header(raw)
    off += (-off) % 8
    x, y, z = struct.unpack_from(e + "3d", raw, 4 + off)
    return stamp, x, y, z


_V3 = struct.Struct("<4siII4x3d")


def encode_vector3_stamped(stamp_ns: int, x: float, y: float = 0.0, z: float = 0.0) -> bytes:
    """Serialized geometry_msgs/Vector3Stamped with an empty frame_id."""
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return _V3.pack(b"\x00\x01\x00\x00", sec, nsec, 1, x, y, z)


# ------------------------------------------------------------------------------------------
# The node
# ------------------------------------------------------------------------------------------


class StartupError(Exception):
    """The node cannot start; the message is the one line to log."""


class ControllerNode(Node):
    """The controller; see the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        if "use_sim_time" not in cli_parameter_overrides(self):
            self.set_parameters([Parameter("use_sim_time", value=True)])
        self._declare_parameters()
        self._check_unknown_overrides()
        self.params = self._read_params({n: self.get_parameter(n).value for n in _FIELDS})
        self.controller = Controller(self.params)
        self.period = float(self.params.period)
        self.period_ns = int(round(self.period * 1e9))
        if abs(self.period * 1e9 - self.period_ns) > 1e-6:
            raise StartupError(f"period={self.period!r}: must be a whole number of ns")
        self.real_time = bool(self.get_parameter("real_time").value)
        self.profile: Optional[Profile] = None
        text = str(self.get_parameter("profile").value or "")
        if text:
            try:
                self.profile = self._load_profile(text, self.params)
            except InvalidProfile as exc:
                raise StartupError(str(exc)) from None
        self._pending_params: Optional[ControllerParameters] = None

        self._pub_voltage = self.create_publisher(Vector3Stamped, "/tvc/motor_voltage",
                                                  LOCKSTEP_QOS)
        self._pub_position = self.create_publisher(Vector3Stamped, "/tvc/position_command",
                                                   LOCKSTEP_QOS)
        self._pub_current = self.create_publisher(Vector3Stamped, "/tvc/current_command",
                                                  LOCKSTEP_QOS)
        self._pub_state = self.create_publisher(String, "/tvc/controller_state", STATE_QOS)
        self._publishers_all = [self._pub_voltage, self._pub_position, self._pub_current,
                                self._pub_state]
        self.create_subscription(JointState, "/tvc/resolver", self._on_resolver, SENSOR_QOS,
                                 raw=True)
        self.create_subscription(Vector3Stamped, "/tvc/motor_current", self._on_current,
                                 SENSOR_QOS, raw=True)
        self.create_subscription(WrenchStamped, "/tvc/load_cell", self._on_load_cell,
                                 SENSOR_QOS, raw=True)
        self.create_subscription(JointState, "/tvc/string_pot", self._on_string_pot,
                                 SENSOR_QOS, raw=True)
        self.create_subscription(String, "/tvc/profile", self._on_profile, LATCHED_QOS)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._samples: Dict[int, Dict[str, float]] = {}
        self._answers: "OrderedDict[int, bytes]" = OrderedDict()
        self._last_answered: Optional[int] = None
        self._state: Optional[Tuple[str, bool, str]] = None
        self._logged_faults: set = set()
        self._last_sample_wall = -math.inf
        self._watchdog_tripped = False
        self._waiting_logged = False
        self.answered = 0
        self.resent = 0
        self.stale = 0
        self.get_logger().info(
            f"period={self.period:g} s, feedback={self.params.position_feedback}, "
            f"dff_enabled={self.params.dff_enabled}, profile="
            f"{self.profile.spec.get('kind') if self.profile else 'none (hold 0)'}, "
            f"mode={'real time' if self.real_time else 'lockstep'}")

    # ------------------------------------------------------------------ parameters
    def _declare_parameters(self) -> None:
        given = cli_parameter_overrides(self)
        # the gains have no default: they come from the parameters file
        todo = [(n, None if n in _REQUIRED else f.default, _descriptor(n))
                for n, f in _FIELDS.items()]
        todo += [(n, d, ParameterDescriptor(name=n, description=t, read_only=ro))
                 for n, (d, t, ro) in NODE_PARAMETERS.items()]
        for name, default, descriptor in todo:
            try:
                self.declare_parameter(name, default, descriptor)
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

    def _check_unknown_overrides(self) -> None:
        known = set(_FIELDS) | set(NODE_PARAMETERS) | {"use_sim_time",
                                                        "start_type_description_service"}
        unknown = sorted(n for n in cli_parameter_overrides(self) if n not in known
                         and not n.startswith("qos_overrides."))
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
                "tvc_plant_sim/config/paper.yaml")
        try:
            return ControllerParameters.from_mapping(mapping)
        except InvalidParameter as exc:
            raise StartupError(str(exc)) from None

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
        self._on_sensor(stamp, "I", i)

    def _on_load_cell(self, raw: bytes) -> None:
        try:
            stamp, f, _, _ = decode_first_vector(raw)
        except struct.error:
            return
        self._on_sensor(stamp, "Ft", f)

    def _on_string_pot(self, raw: bytes) -> None:
        try:
            stamp, x2, _ = decode_joint_state(raw, "pendulum")
        except (struct.error, IndexError):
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
        if now - getattr(self, "_incomplete_logged", -math.inf) < 5.0:
            return
        self._incomplete_logged = now
        s = self._samples.get(stamp, {})
        topics = {"x1": "/tvc/resolver", "I": "/tvc/motor_current", "Ft": "/tvc/load_cell",
                  "x2": "/tvc/string_pot"}
        missing = [f"{k} ({t})" for k, t in topics.items() if k not in s]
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
        s = self._samples.get(stamp)
        if s is None or "x1" not in s or "I" not in s:
            return
        if self.profile is None and self.get_parameter("wait_for_profile").value:
            if not self._waiting_logged:
                self._waiting_logged = True
                self.get_logger().info("waiting for a profile before answering")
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
        v = encode_vector3_stamped(stamp, out.voltage)
        self._pub_voltage.publish(v)
        self._pub_position.publish(encode_vector3_stamped(stamp, out.position_command))
        self._pub_current.publish(encode_vector3_stamped(stamp, out.current_command,
                                                         out.dff_term))
        self.answered += 1
        self._answers[stamp] = v
        while len(self._answers) > _CACHE:
            self._answers.popitem(last=False)
        self._last_answered = stamp
        for old in [x for x in self._samples if x <= stamp]:
            del self._samples[old]
        self._publish_state(out, dff_on and out.mode is Mode.POSITION, t)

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
    def poll(self) -> None:
        """Real time: stop the motor when sensors stop for ``watchdog_timeout`` (wall)."""
        if not self.real_time or self._last_answered is None or self._watchdog_tripped:
            return
        if time.monotonic() - self._last_sample_wall > self.params.watchdog_timeout:
            self._watchdog_tripped = True
            self.controller.reset()
            stamp = self._last_answered
            self._pub_voltage.publish(encode_vector3_stamped(stamp, 0.0))
            fault = f"watchdog: no sensor samples for {self.params.watchdog_timeout:g} s"
            self._publish_state(ControllerOutput(0.0, 0.0, 0.0, 0.0, Mode.OFF, fault), False,
                                stamp * 1e-9)

    def flush(self, timeout: float = 3.0) -> bool:
        """Wait until the published messages are acknowledged (or ``timeout`` wall s)."""
        deadline = time.monotonic() + timeout
        ok = True
        for pub in self._publishers_all:
            ok &= pub.wait_for_all_acked(Duration(seconds=max(0.0, deadline - time.monotonic())))
        return ok


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------


def make_executor():
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    except Exception:  # pragma: no cover
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor()


class StopFlag:
    """SIGINT/SIGTERM set a flag (flush, then exit); a second one raises KeyboardInterrupt."""

    def __init__(self) -> None:
        self.stop = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def _handler(self, signum, frame) -> None:
        if self.stop:
            raise KeyboardInterrupt
        self.stop = True


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return " ".join(text[0].split()) if text else type(exc).__name__


def main(args: Optional[List[str]] = None) -> int:
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:
        print(f"[ERROR] [{NODE_NAME}]: cannot start: {_one_line(exc)}", file=sys.stderr)
        return 2
    flag = StopFlag()
    node = None
    code = 0
    try:
        try:
            node = ControllerNode()
        except StartupError as exc:
            rclpy.logging.get_logger(NODE_NAME).error(f"invalid configuration: {exc}")
            return 2
        executor = make_executor()
        executor.add_node(node)
        never = Future()          # callbacks run in C++ for up to 50 ms at a time
        while not flag.stop and rclpy.ok():
            executor.spin_until_future_complete(never, timeout_sec=0.05)
            node.poll()
        node.flush()
        node.get_logger().info(f"stopping: {node.answered} samples answered, {node.resent} "
                               f"answers re-sent, {node.stale} stale samples ignored")
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
