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
Steps on a wall (steady-clock) timer of ``period`` with the latest voltage received, whatever
its stamp; if none arrived for ``command_timeout`` wall seconds it applies 0 V (as an amplifier
whose command stream stopped). If Python cannot keep the timer's pace, sim time runs slower
than wall time (logged once).

Inputs
------
``/tvc/hammer_request`` (JSON ``{"peak": N, "duration": s, "t": sim s (optional)}``) schedules a
blow (``t`` absent: now). ``/tvc/rig_config`` (JSON ``{"attachment": ..., <any plant
parameter>: value}``) and ``ros2 param set`` on a plant parameter rebuild the simulator before
the next step: the state (positions, velocities, current) is kept when the new rig has the same
bodies (e.g. attached <-> detached <-> braced, any coefficient change), else the new rig starts
at rest; sim time, pending hammer blows and the noise generator carry on; transport-delay
queues (``actuation_delay``, ``sensor_delay``) restart empty.

Parameters: every field of :class:`~tvc_plant_sim.parameters.PlantParameters` (defaults
``PlantParameters()``, the paper's rig; YAML ``null`` = +inf for ``voltage_limit`` and
``hard_stop``), plus the node's own (``period``, ``duration``, ...; see ``NODE_PARAMETERS``).
Invalid values are refused with one line at start (exit code 2, no traceback) and at run time
(``set_parameters`` result).

The sensor messages are published as serialized CDR built with :mod:`struct` (same bytes as
the typed messages, about 3x cheaper in Python); the voltage is decoded the same way.
"""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import sys
import time
from dataclasses import fields
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import rclpy
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.clock import Clock, ClockType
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
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from tvc_plant_sim.parameters import ATTACHMENTS, RIGS, PlantParameters
from tvc_common.errors import InvalidParameter
from tvc_plant_sim.simulator import Measurement, PlantSimulator

NODE_NAME = "tvc_plant_sim"

# ------------------------------------------------------------------------------------------
# QoS (docs/topics.md)
# ------------------------------------------------------------------------------------------
#: Per-step topics: reliable, keep last 10000, transient local (a late-matched recorder still
#: gets the first samples; a reader that lost a sample in transport gets it re-sent from a
#: history 2.5 s of sim time deep).
LOCKSTEP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: What this node reads per step (the voltage): volatile, so nothing stale is replayed.
COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
#: Requests (hammer, rig config).
EVENT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)

# ------------------------------------------------------------------------------------------
# Parameter descriptors
# ------------------------------------------------------------------------------------------
INF = math.inf
#: Plant fields: name -> (lo, hi, unit, description). Bounds are the descriptor's range
#: (inclusive); PlantParameters.validate() adds the strict ones (e.g. m1 > 0).
PLANT_RANGES: Dict[str, Tuple[float, float, str, str]] = {
    "m1": (0.0, INF, "kg", "actuator equivalent mass at the nut, eq. (1)"),
    "m2": (0.0, INF, "kg", "pendulum equivalent mass at arm d1, eq. (8)"),
    "b1": (0.0, INF, "N s/m", "actuator viscous damping"),
    "b2": (0.0, INF, "N s/m", "pendulum viscous damping"),
    "spring_rate": (0.0, INF, "N/m", "load-path spring rate k"),
    "spring_damping": (0.0, INF, "N s/m", "structural damping of the spring"),
    "d1": (0.0, INF, "m", "actuator arm on the pendulum"),
    "d2": (0.0, INF, "m", "hammer arm on the pendulum"),
    "m_p": (0.0, INF, "kg", "pendulum mass (gravity spring)"),
    "d_cg": (0.0, INF, "m", "pendulum centre-of-gravity arm (gravity spring)"),
    "load_mass": (0.0, INF, "kg", "rigid rig: load moving with the nut"),
    "R": (0.0, INF, "ohm", "motor resistance"),
    "L": (0.0, INF, "H", "motor inductance"),
    "k_t": (0.0, INF, "N m/A", "motor torque constant"),
    "k_b": (0.0, INF, "V s/rad", "motor back-emf constant"),
    "N": (0.0, INF, "m/rad", "screw ratio, nut travel per motor radian, eq. (2)"),
    "brace_stiffness": (0.0, INF, "N/m", "wooden brace stiffness (attachment=braced)"),
    "gear_backlash": (0.0, INF, "m", "gear play as nut travel (0: off)"),
    "gear_motor_fraction": (0.0, 1.0, "1", "share of m1 on the motor side of the gears"),
    "gear_mesh_stiffness": (0.0, INF, "N/m", "gear-mesh contact stiffness at the nut"),
    "mount_backlash": (0.0, INF, "m", "play in the spring path (0: off)"),
    "coulomb_friction": (0.0, INF, "N", "actuator Coulomb friction (0: off)"),
    "static_friction": (0.0, INF, "N", "actuator break-away friction (0: = coulomb)"),
    "stick_velocity": (0.0, INF, "m/s", "below this the actuator may stick"),
    "friction_asymmetry": (0.0, 1.0, "1", "viscous b1 is b1 (1 +/- a) for +/- velocity"),
    "nonlinear_stiffness": (0.0, INF, "N/m^3", "cubic spring term k3 (0: off)"),
    "force_offset": (-INF, INF, "N", "load-cell offset"),
    "voltage_limit": (0.0, INF, "V", "amplifier output limit (null/inf: none)"),
    "actuation_delay": (0.0, INF, "s", "transport delay on the applied voltage"),
    "mode_frequency": (0.0, INF, "Hz", "unmodelled structural mode (0: off)"),
    "mode_damping": (0.0, INF, "1", "damping ratio of the structural mode"),
    "mode_mass_ratio": (0.0, 1.0, "1", "modal mass as a share of m2"),
    "hard_stop": (0.0, INF, "m", "end of stroke (null/inf: none)"),
    "hard_stop_stiffness": (0.0, INF, "N/m", "end-stop contact stiffness"),
    "hard_stop_damping": (0.0, INF, "N s/m", "end-stop contact damping"),
    "current_noise": (0.0, INF, "A", "current sensor noise, rms"),
    "current_offset": (-INF, INF, "A", "current sensor offset"),
    "load_noise": (0.0, INF, "N", "load-cell noise, rms"),
    "position_noise": (0.0, INF, "m", "string potentiometer noise, rms"),
    "screw_lead": (0.0, INF, "m", "screw lead per revolution (resolver quantisation)"),
    "sensor_delay": (0.0, INF, "s", "transport delay on the load cell"),
}
PLANT_INT_RANGES: Dict[str, Tuple[int, int, str]] = {
    "seed": (0, 2**31 - 1, "sensor-noise generator seed"),
    "resolver_bits": (0, 32, "resolver bits per screw revolution (0: ideal)"),
    "substeps": (0, 100000, "integration sub-steps per period (0: automatic)"),
}
PLANT_OTHER_DOCS: Dict[str, str] = {
    "rig": "rig structure: " + " | ".join(RIGS),
    "attachment": "actuator-pendulum attachment: " + " | ".join(ATTACHMENTS),
    "gravity_spring": "add the pendulum's gravity spring k2, eq. (12)",
}

#: The node's own parameters: name -> (default, description, read_only).
NODE_PARAMETERS: Dict[str, Tuple[Any, str, bool]] = {
    "period": (2.5e-4, "control period T [s]: sim time per step; must equal the "
                       "controller's and be a whole number of ns", True),
    "duration": (0.0, "sim seconds to run, then exit 0 (0: until shut down)", False),
    "real_time": (False, "step on a wall timer with the latest voltage instead of lockstep",
                  True),
    "wait_for_controller": (True, "start only when the controller's subscriptions are "
                                  "matched", True),
    "wait_for_recorder": (False, "also wait for the recorder's subscriptions", True),
    "start_timeout": (60.0, "wall s to wait for the peers before giving up, exit 1 "
                            "(0: forever)", True),
    "resend_timeout": (0.25, "lockstep: wall s without an answer before sample k is "
                             "published again", False),
    "command_timeout": (0.05, "real time: wall s without a voltage before 0 V is applied",
                        False),
    "stats_file": ("", "write run statistics (JSON) here at exit", True),
    "hammer_schedule": ("", "JSON list of hammer blows [{t, peak, duration}] in sim time, "
                            "scheduled before the first sample (deterministic, unlike "
                            "/tvc/hammer_request, which acts when it arrives)", True),
}

_FLOAT_FIELDS = tuple(PLANT_RANGES)
_PLANT_FIELDS = tuple(f.name for f in fields(PlantParameters))
_INF_WORDS = ("null", "~", "none", "inf", "+inf", ".inf", "infinity")


def _plant_value(name: str, value: Any) -> Any:
    """A ROS parameter value as PlantParameters.from_mapping expects it (null -> inf)."""
    if name in _FLOAT_FIELDS and isinstance(value, str) and \
            value.strip().lower() in _INF_WORDS:
        return None
    return value


def _descriptor(name: str) -> ParameterDescriptor:
    if name in PLANT_RANGES:
        lo, hi, unit, desc = PLANT_RANGES[name]
        # dynamic typing: a YAML integer (m1: 2400) or null (voltage_limit: null) is accepted
        # and converted; PlantParameters.from_mapping() checks the type.
        return ParameterDescriptor(
            name=name, description=f"{desc} [{unit}]", dynamic_typing=True,
            floating_point_range=[FloatingPointRange(from_value=lo, to_value=hi, step=0.0)])
    if name in PLANT_INT_RANGES:
        lo, hi, desc = PLANT_INT_RANGES[name]
        return ParameterDescriptor(name=name, description=desc,
                                   integer_range=[IntegerRange(from_value=lo, to_value=hi,
                                                               step=1)])
    return ParameterDescriptor(name=name, description=PLANT_OTHER_DOCS.get(name, name))


def cli_parameter_overrides(node: Node) -> Dict[str, Any]:
    """Parameters given to this node on the command line / params file (name -> value)."""
    overrides = getattr(node, "_parameter_overrides", {}) or {}
    return {name: p.value for name, p in overrides.items()}


# ------------------------------------------------------------------------------------------
# CDR (XCDR1, little endian) encoders/decoders for the fixed-shape messages
# ------------------------------------------------------------------------------------------
_ENCAPSULATION = b"\x00\x01\x00\x00"


class _Layout:
    """Builds a :class:`struct.Struct` for a message whose shape is fixed; the variable
    fields are slots filled at pack time, strings and sequence lengths are constants."""

    def __init__(self) -> None:
        self.fmt = "<4s"
        self.off = 0                     # offset in the body: CDR alignment origin
        self.args: List[Any] = [_ENCAPSULATION]
        self.slots: Dict[str, int] = {}

    def _align(self, n: int) -> None:
        pad = (-self.off) % n
        if pad:
            self.fmt += f"{pad}x"
            self.off += pad

    def prim(self, code: str, value: Any = 0, slot: Optional[str] = None) -> "_Layout":
        size = struct.calcsize("<" + code)
        self._align(size)
        self.fmt += code
        self.off += size
        if slot is not None:
            self.slots[slot] = len(self.args)
        self.args.append(value)
        return self

    def string(self, text: str) -> "_Layout":
        data = text.encode() + b"\0"
        self.prim("I", len(data))
        self.fmt += f"{len(data)}s"
        self.off += len(data)
        self.args.append(data)
        return self

    def header(self) -> "_Layout":
        return self.prim("i", 0, "sec").prim("I", 0, "nsec").string("")

    def doubles(self, *slots: str) -> "_Layout":
        for s in slots:
            self.prim("d", 0.0, s)
        return self

    def sequence(self, slots: Sequence[str]) -> "_Layout":
        self.prim("I", len(slots))
        return self.doubles(*slots)

    def encoder(self, *slot_order: str) -> Callable[..., bytes]:
        pad = (-self.off) % 4            # whole 4-byte words, as Fast CDR sends them
        fmt = self.fmt + (f"{pad}x" if pad else "")
        st = struct.Struct(fmt)
        base = list(self.args)
        index = [self.slots[s] for s in slot_order]

        def encode(*values: Any) -> bytes:
            args = base[:]
            for i, v in zip(index, values):
                args[i] = v
            return st.pack(*args)

        return encode


def _joint_state_encoder(joint: str, with_velocity: bool) -> Callable[..., bytes]:
    lay = _Layout().header()
    lay.prim("I", 1).string(joint)
    lay.sequence(["p"])
    lay.sequence(["v"] if with_velocity else [])
    lay.sequence([])                   # effort
    return lay.encoder("sec", "nsec", "p", "v") if with_velocity else \
        lay.encoder("sec", "nsec", "p")


_enc_resolver = _joint_state_encoder("actuator", True)
_enc_string_pot = _joint_state_encoder("pendulum", False)
_enc_vector3 = _Layout().header().doubles("x", "y", "z").encoder("sec", "nsec", "x", "y", "z")
_enc_wrench = _Layout().header().doubles("fx", "fy", "fz", "tx", "ty", "tz").encoder(
    "sec", "nsec", "fx")
_enc_clock = _Layout().prim("i", 0, "sec").prim("I", 0, "nsec").encoder("sec", "nsec")


def decode_vector3_stamped(raw: bytes) -> Tuple[int, float, float, float]:
    """(stamp ns, x, y, z) of a serialized geometry_msgs/Vector3Stamped (any frame_id)."""
    e = "<" if raw[1] == 1 else ">"
    sec, nsec, n = struct.unpack_from(e + "iII", raw, 4)
    body = 12 + n
    body += (-body) % 8
    x, y, z = struct.unpack_from(e + "3d", raw, 4 + body)
    return sec * 1_000_000_000 + nsec, x, y, z


# ------------------------------------------------------------------------------------------
# The node
# ------------------------------------------------------------------------------------------


class StartupError(Exception):
    """The node cannot start; the message is the one line to log."""


class PlantNode(Node):
    """The simulated rig; see the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self._declare_parameters()
        self._check_unknown_overrides()
        self.plant_params = self._read_plant_parameters()
        self.period = float(self.get_parameter("period").value)
        self.period_ns = int(round(self.period * 1e9))
        if not (self.period > 0 and math.isfinite(self.period)) or \
                abs(self.period * 1e9 - self.period_ns) > 1e-6 or self.period_ns <= 0:
            raise StartupError(f"period={self.period!r}: must be a positive whole number of "
                               "nanoseconds (e.g. 2.5e-4)")
        self._check_node_values({n: self.get_parameter(n).value for n in NODE_PARAMETERS})
        try:
            self.sim = PlantSimulator(self.plant_params, self.period)
        except (InvalidParameter, ValueError) as exc:
            raise StartupError(str(exc)) from None
        self._schedule_hammer(str(self.get_parameter("hammer_schedule").value))
        self.real_time = bool(self.get_parameter("real_time").value)
        self._pending: Optional[Tuple[PlantParameters, PlantSimulator]] = None

        # publishers: per-step sensor samples (serialized CDR) and the clock
        self._pub_resolver = self.create_publisher(JointState, "/tvc/resolver", LOCKSTEP_QOS)
        self._pub_string_pot = self.create_publisher(JointState, "/tvc/string_pot",
                                                     LOCKSTEP_QOS)
        self._pub_load_cell = self.create_publisher(WrenchStamped, "/tvc/load_cell",
                                                    LOCKSTEP_QOS)
        self._pub_current = self.create_publisher(Vector3Stamped, "/tvc/motor_current",
                                                  LOCKSTEP_QOS)
        self._pub_hammer = self.create_publisher(WrenchStamped, "/tvc/hammer", LOCKSTEP_QOS)
        self._pub_clock = self.create_publisher(ClockMsg, "/clock", LOCKSTEP_QOS)
        self._publishers_all = [self._pub_resolver, self._pub_string_pot, self._pub_load_cell,
                                self._pub_current, self._pub_hammer, self._pub_clock]
        self._sub_voltage = self.create_subscription(
            Vector3Stamped, "/tvc/motor_voltage", self._on_voltage, COMMAND_QOS, raw=True)
        self.create_subscription(String, "/tvc/hammer_request", self._on_hammer_request,
                                 EVENT_QOS)
        self.create_subscription(String, "/tvc/rig_config", self._on_rig_config, EVENT_QOS)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        # run state
        self.duration = float(self.get_parameter("duration").value)
        self.last_step = (int(round(self.duration / self.period)) if self.duration > 0
                          else None)
        self.started = False
        self.done = False
        self.finished = Future()          # done when the run is (for the spin loop)
        self.exit_code = 0
        self._k = 0
        self._m: Measurement = self.sim.last
        self._await_ns = 0
        self._t_published = 0.0
        self._t_created = time.monotonic()
        self._t_start = 0.0
        self._t_end = 0.0
        self.resends = 0
        self.ignored_voltages = 0
        self._v_latest = 0.0
        self._v_wall = -math.inf
        self._watchdog_tripped = False
        self._timer = None
        self._behind_logged = False
        self._last_wait_log = 0.0
        self.get_logger().info(
            f"rig={self.plant_params.rig} attachment={self.plant_params.attachment} "
            f"period={self.period:g} s duration={self.duration:g} s "
            f"mode={'real time' if self.real_time else 'lockstep'}")

    # ------------------------------------------------------------------ parameters
    def _schedule_hammer(self, text: str) -> None:
        if not text.strip():
            return
        try:
            blows = json.loads(text)
            if not isinstance(blows, list):
                raise ValueError("not a list")
            for b in blows:
                self.sim.strike(float(b["peak"]), float(b.get("duration", 2.0e-3)),
                                t0=float(b["t"]))
        except (ValueError, TypeError, KeyError) as exc:
            raise StartupError(f"hammer_schedule={text!r}: expected a JSON list of "
                               f"{{\"t\", \"peak\", \"duration\"}} objects ({exc})") from None

    def _declare_parameters(self) -> None:
        defaults = PlantParameters()
        given = cli_parameter_overrides(self)
        todo = [(n, getattr(defaults, n), _descriptor(n)) for n in _PLANT_FIELDS]
        todo += [(n, d, ParameterDescriptor(name=n, description=t, read_only=ro))
                 for n, (d, t, ro) in NODE_PARAMETERS.items()]
        for name, default, descriptor in todo:
            try:
                self.declare_parameter(name, default, descriptor)
            except InvalidParameterValueException:
                if name in PLANT_INT_RANGES:
                    lo, hi, desc = PLANT_INT_RANGES[name]
                    unit = ""
                else:
                    lo, hi, unit, desc = PLANT_RANGES.get(name, (None, None, "", name))
                raise StartupError(f"{name}={given.get(name)!r}: out of range [{lo:g}, {hi:g}]"
                                   f"{' ' + unit if unit else ''} ({desc})" if lo is not None
                                   else f"{name}={given.get(name)!r}: invalid") from None
            except InvalidParameterTypeException:
                raise StartupError(f"{name}={given.get(name)!r}: wrong type (expected "
                                   f"{type(default).__name__})") from None
            except ParameterException as exc:
                raise StartupError(" ".join(str(exc).split())) from None

    def _check_unknown_overrides(self) -> None:
        known = set(_PLANT_FIELDS) | set(NODE_PARAMETERS) | {"use_sim_time",
                                                              "start_type_description_service"}
        unknown = sorted(n for n in cli_parameter_overrides(self) if n not in known
                         and not n.startswith("qos_overrides."))
        if unknown:
            raise StartupError(f"unknown parameter(s) {', '.join(unknown)} for {NODE_NAME} "
                               f"(not fields of PlantParameters nor node parameters)")

    def _plant_mapping(self) -> Dict[str, Any]:
        return {n: _plant_value(n, self.get_parameter(n).value) for n in _PLANT_FIELDS}

    def _read_plant_parameters(self) -> PlantParameters:
        try:
            return PlantParameters.from_mapping(self._plant_mapping(), where=NODE_NAME)
        except InvalidParameter as exc:
            raise StartupError(str(exc)) from None

    @staticmethod
    def _check_node_values(values: Dict[str, Any]) -> None:
        for name in ("duration", "start_timeout", "resend_timeout", "command_timeout"):
            if name in values:
                v = values[name]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or \
                        not math.isfinite(v) or v < 0:
                    raise StartupError(f"{name}={v!r}: must be a number of seconds >= 0")
        for name in ("resend_timeout", "command_timeout"):
            if name in values and not values[name] > 0:
                raise StartupError(f"{name}={values[name]!r}: must be > 0 s")

    def _on_set_parameters(self, params: List[Parameter]) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name in _PLANT_FIELDS}
        node_changes = {p.name: p.value for p in params if p.name in NODE_PARAMETERS}
        try:
            self._check_node_values(node_changes)
        except StartupError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if not changes:
            if "duration" in node_changes:
                self.duration = float(node_changes["duration"])
                self.last_step = (int(round(self.duration / self.period))
                                  if self.duration > 0 else None)
            return SetParametersResult(successful=True)
        mapping = self._plant_mapping() if self._pending is None else \
            self._pending[0].to_mapping()
        mapping.update({n: _plant_value(n, v) for n, v in changes.items()})
        try:
            new_params = PlantParameters.from_mapping(mapping, where=NODE_NAME)
            new_sim = PlantSimulator(new_params, self.period)
        except (InvalidParameter, ValueError) as exc:
            return SetParametersResult(successful=False, reason=" ".join(str(exc).split()))
        self._pending = (new_params, new_sim)
        if "duration" in node_changes:
            self.duration = float(node_changes["duration"])
            self.last_step = int(round(self.duration / self.period)) if self.duration > 0 \
                else None
        return SetParametersResult(successful=True)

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
            peak = float(req["peak"])
            duration = float(req.get("duration", 2.0e-3))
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
        unknown = sorted(k for k in req if k not in _PLANT_FIELDS)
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
            self.get_logger().error(f"rig_config refused: {result.reason}")
        else:
            self.get_logger().info(f"rig_config accepted ({', '.join(sorted(req))}); "
                                   "applied before the next step")

    def _on_voltage(self, raw: bytes) -> None:
        try:
            stamp, v, _, _ = decode_vector3_stamped(raw)
        except (struct.error, IndexError):
            self.ignored_voltages += 1
            return
        if self.real_time:
            self._v_latest = v
            self._v_wall = time.monotonic()
            return
        if not self.started or self.done or stamp != self._await_ns:
            self.ignored_voltages += 1
            return
        self._advance(v)

    # ------------------------------------------------------------------ stepping
    def _publish(self, m: Measurement) -> None:
        ns = m.step * self.period_ns
        sec, nsec = divmod(ns, 1_000_000_000)
        # what the controller always needs first, so it computes while the rest goes out
        self._pub_resolver.publish(_enc_resolver(sec, nsec, m.actuator_position,
                                                 m.actuator_velocity))
        self._pub_current.publish(_enc_vector3(sec, nsec, m.motor_current, 0.0, 0.0))
        if not math.isnan(m.load_force):
            self._pub_load_cell.publish(_enc_wrench(sec, nsec, m.load_force))
        if not math.isnan(m.pendulum_position):
            self._pub_string_pot.publish(_enc_string_pot(sec, nsec, m.pendulum_position))
        self._pub_hammer.publish(_enc_wrench(sec, nsec, m.hammer_force))
        self._pub_clock.publish(_enc_clock(sec, nsec))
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
        self._k = self._m.step
        self._publish(self._m)

    def _finish(self) -> None:
        self.done = True
        self.finished.set_result(True)
        self._t_end = time.monotonic()
        if self._timer is not None:
            self._timer.cancel()
        wall = max(self._t_end - self._t_start, 1e-9)
        self.get_logger().info(
            f"done: {self._k + 1} samples ({self._k} steps) in {wall:.3f} s wall, "
            f"{self._k / wall:.0f} steps/s, {self.resends} resends, "
            f"{self.ignored_voltages} voltages ignored")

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
            for topic in ("/tvc/motor_voltage", "/tvc/position_command",
                          "/tvc/current_command"):
                # the plant's own voltage subscription counts on /tvc/motor_voltage
                need = 1 + (1 if topic == "/tvc/motor_voltage" else 0)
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
            self._timer = self.create_timer(self.period, self._on_tick,
                                            clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _on_tick(self) -> None:
        if self.done:
            return
        if self._finished():
            self._finish()
            return
        now = time.monotonic()
        if now - self._v_wall > float(self.get_parameter("command_timeout").value):
            v = 0.0
            if not self._watchdog_tripped:
                self._watchdog_tripped = True
                self.get_logger().warning(
                    f"t={self.sim.t:.4f} s: no motor voltage for "
                    f"{self.get_parameter('command_timeout').value:g} s: applying 0 V")
        else:
            v = self._v_latest
            if self._watchdog_tripped:
                self._watchdog_tripped = False
                self.get_logger().info(f"t={self.sim.t:.4f} s: motor voltage back")
        self._apply_pending()
        self._m = self.sim.step(v)
        self._k = self._m.step
        self._publish(self._m)
        if not self._behind_logged and self._k >= 4000:
            rate = self._k / max(now - self._t_start, 1e-9)
            if rate < 0.9 / self.period:
                self._behind_logged = True
                self.get_logger().warning(f"real time: {rate:.0f} steps/s, below the "
                                          f"{1 / self.period:.0f} Hz asked; sim time lags")

    def poll(self) -> None:
        """Periodic work between callbacks: start when peers match, resend on timeout."""
        if self.done:
            return
        now = time.monotonic()
        if not self.started:
            if self._peers_ready():
                self._start()
                return
            peers = "controller" + (" and recorder" if self.get_parameter(
                "wait_for_recorder").value else "")
            timeout = float(self.get_parameter("start_timeout").value)
            if timeout > 0 and now - self._t_created > timeout:
                self.get_logger().error(f"no {peers} matched after {timeout:g} s: giving up")
                self.exit_code = 1
                self.done = True
                self.finished.set_result(False)
            elif now - self._last_wait_log > 5.0:
                self._last_wait_log = now
                self.get_logger().info(f"waiting for the {peers} to subscribe")
            return
        if not self.real_time and now - self._t_published > \
                float(self.get_parameter("resend_timeout").value):
            self.resends += 1
            if self.resends <= 3 or self.resends % 100 == 0:
                self.get_logger().warning(f"t={self._m.t:.6f} s: no answer within "
                                          f"{self.get_parameter('resend_timeout').value:g} s, "
                                          f"publishing the sample again ({self.resends})")
            self._publish(self._m)

    def stats(self) -> Dict[str, Any]:
        wall = (self._t_end or time.monotonic()) - self._t_start if self.started else 0.0
        return {"samples": self._k + 1 if self.started else 0, "steps": self._k,
                "wall_s": wall, "steps_per_s": self._k / wall if wall > 0 else 0.0,
                "resends": self.resends, "ignored_voltages": self.ignored_voltages,
                "t_end": self._m.t, "period": self.period, "real_time": self.real_time,
                "completed": bool(self.done and self.exit_code == 0)}

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until every published message is acknowledged (or ``timeout`` wall s)."""
        deadline = time.monotonic() + timeout
        ok = True
        for pub in self._publishers_all:
            left = max(0.0, deadline - time.monotonic())
            ok &= pub.wait_for_all_acked(Duration(seconds=left))
        return ok

    def write_stats(self) -> None:
        path = str(self.get_parameter("stats_file").value or "")
        if not path:
            return
        try:
            tmp = path + ".tmp"
            with open(tmp, "w", encoding="utf-8") as fh:
                json.dump(self.stats(), fh)
            os.replace(tmp, path)
        except OSError as exc:
            self.get_logger().error(f"cannot write stats_file {path}: {exc.strerror}")


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------


def make_executor():
    """The EventsExecutor (about 1.5x the SingleThreadedExecutor here), else the default."""
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    except Exception:  # pragma: no cover - older rclpy
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor()


class StopFlag:
    """SIGINT/SIGTERM set a flag (so the node can flush and exit cleanly); a second one
    raises KeyboardInterrupt."""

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
    except Exception as exc:  # bad --ros-args / params file
        print(f"[ERROR] [{NODE_NAME}]: cannot start: {_one_line(exc)}", file=sys.stderr)
        return 2
    flag = StopFlag()
    node = None
    code = 0
    try:
        try:
            node = PlantNode()
        except StartupError as exc:
            rclpy.logging.get_logger(NODE_NAME).error(f"invalid configuration: {exc}")
            return 2
        executor = make_executor()
        executor.add_node(node)
        while not flag.stop and not node.done and rclpy.ok():
            # callbacks run in C++ for up to 50 ms (returns at once when the run is done)
            executor.spin_until_future_complete(node.finished, timeout_sec=0.05)
            node.poll()
        code = node.exit_code
        if not node.done:
            node._t_end = time.monotonic()
        t_flush = time.monotonic()
        if not node.flush():
            node.get_logger().warning("not every message was acknowledged before exit")
        else:
            node.get_logger().info(f"all messages acknowledged "
                                   f"({time.monotonic() - t_flush:.3f} s)")
        node.write_stats()
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 130 if node is None or not node.done else node.exit_code
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
