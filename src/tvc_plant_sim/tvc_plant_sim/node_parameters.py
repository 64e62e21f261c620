"""The plant node's ROS parameters: every field of
:class:`~tvc_plant_sim.parameters.PlantParameters` and the node's own, with their descriptors
(ranges, units, read-only) and the one-line messages for values the node refuses.

Parameter messages only (rcl_interfaces); the node is :mod:`tvc_plant_sim.plant_node`.
"""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any, Dict, List, Mapping, Tuple

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from tvc_common.errors import StartupError
from tvc_plant_sim.parameters import (
    ATTACHMENTS,
    DRIVE_HARDWARE_LIMITS,
    RIGS,
    VOLTAGE_MEASURED,
    PlantParameters,
)

__all__ = [
    "PLANT_RANGES", "PLANT_INT_RANGES", "PLANT_OTHER_DOCS", "NODE_PARAMETERS", "NODE_RANGES",
    "PLANT_FIELDS", "declarations", "descriptor", "out_of_range", "plant_value",
    "check_node_values",
]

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
    "brace_damping": (0.0, INF, "N s/m", "brace damping to ground (attachment=braced)"),
    "b2_detached": (0.0, INF, "N s/m", "pendulum damping when detached (0: = b2)"),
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
    "voltage_limit": (0.0, INF, "V", "the drive's output voltage limit (null/inf: none)"),
    "drive_current_limit": (0.0, INF, "A", "the drive's own current limit, acting every "
                                           "sub-step (null/inf: none)"),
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
    "resolver_noise": (0.0, INF, "m", "resolver noise, rms"),
    "resolver_offset": (-INF, INF, "m", "resolver offset"),
    "current_resolution": (0.0, INF, "A", "current sensor quantisation step (0: ideal)"),
    "load_resolution": (0.0, INF, "N", "load-cell quantisation step (0: ideal)"),
    "position_offset": (-INF, INF, "m", "string potentiometer offset"),
    "position_resolution": (0.0, INF, "m", "string potentiometer quantisation step (0: ideal)"),
    "voltage_noise": (0.0, INF, "V", "logged motor-voltage noise, rms (in-process runs)"),
    "voltage_offset": (-INF, INF, "V", "logged motor-voltage offset (in-process runs)"),
    "voltage_resolution": (0.0, INF, "V", "logged motor-voltage quantisation step (0: ideal)"),
    "hammer_noise": (0.0, INF, "N", "hammer force transducer noise, rms"),
    "hammer_offset": (-INF, INF, "N", "hammer force transducer offset"),
    "hammer_resolution": (0.0, INF, "N", "hammer force quantisation step (0: ideal)"),
    "sensor_delay": (0.0, INF, "s", "transport delay on the load cell"),
    "voltage_delay": (0.0, INF, "s", "transport delay of the logged voltage, measured after "
                                     "the drive (in-process runs)"),
    "resolver_log_delay": (0.0, INF, "s", "transport delay of the logged resolver channel "
                                          "only (in-process runs)"),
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
    "current_offset_in_loop": "the controller sees the current offset too (false: the logged "
                              "channel only; in-process runs)",
    "voltage_measured": "where the logged voltage is measured: " + " | ".join(VOLTAGE_MEASURED)
                        + " (after_drive: in-process runs)",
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
    "run_id": ("", "the run's identity, sent as header.frame_id of every sample; only "
                   "voltages carrying it step the plant (empty: a random one)", True),
    "hold_periods": (4, "real time: periods a missed answer holds the last voltage, then 0 V",
                     True),
    "hammer_peak_limit": (2.2e4, "largest hammer peak accepted [N] (an impulse hammer's "
                                 "range)", True),
    "hammer_duration_limit": (0.05, "longest hammer pulse accepted [s]", True),
    "single_rig": (True, "refuse to start (exit 1) while another node publishes the plant's "
                         "samples on this domain: two rigs on one domain would cross-talk",
                   True),
    "hammer_schedule": ("", "JSON list of hammer blows [{t, peak, duration}] in sim time, "
                            "scheduled before the first sample (deterministic, unlike "
                            "/tvc/hammer_request, which acts when it arrives)", True),
}
#: Ranges of the node's own times: name -> (lo, hi, unit). check_node_values() adds what a
#: range cannot say (finite; the timeouts > 0).
NODE_RANGES: Dict[str, Tuple[float, float, str]] = {
    "duration": (0.0, INF, "s"),
    "start_timeout": (0.0, INF, "s"),
    "resend_timeout": (0.0, INF, "s"),
    "command_timeout": (0.0, INF, "s"),
    "hammer_peak_limit": (0.0, INF, "N"),
    "hammer_duration_limit": (0.0, INF, "s"),
}

PLANT_FIELDS = tuple(f.name for f in fields(PlantParameters))
_INF_WORDS = ("null", "~", "none", "inf", "+inf", ".inf", "infinity")


def plant_value(name: str, value: Any) -> Any:
    """A ROS parameter value as PlantParameters.from_mapping expects it (null -> inf)."""
    if name in PLANT_RANGES and isinstance(value, str) and \
            value.strip().lower() in _INF_WORDS:
        return None
    return value


def descriptor(name: str) -> ParameterDescriptor:
    """The descriptor of plant field or node parameter ``name``."""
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
    if name in NODE_PARAMETERS:
        _, desc, read_only = NODE_PARAMETERS[name]
        ranges = []
        if name in NODE_RANGES:
            lo, hi, _ = NODE_RANGES[name]
            ranges = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
        return ParameterDescriptor(name=name, description=desc, read_only=read_only,
                                   floating_point_range=ranges)
    return ParameterDescriptor(name=name, description=PLANT_OTHER_DOCS.get(name, name))


def declarations() -> List[Tuple[str, Any, ParameterDescriptor]]:
    """(name, default, descriptor) of every parameter: the plant's fields (defaults
    ``PlantParameters()``, the paper's rig, with the drive's hardware limits
    :data:`~tvc_plant_sim.parameters.DRIVE_HARDWARE_LIMITS`: the node is the hardware), then
    the node's own."""
    defaults = PlantParameters(**DRIVE_HARDWARE_LIMITS)
    out = [(n, getattr(defaults, n), descriptor(n)) for n in PLANT_FIELDS]
    out += [(n, default, descriptor(n)) for n, (default, _, _) in NODE_PARAMETERS.items()]
    return out


def out_of_range(name: str, value: Any) -> str:
    """The one line for a value outside ``name``'s range."""
    if name in PLANT_INT_RANGES:
        lo, hi, desc = PLANT_INT_RANGES[name]
        unit = ""
    elif name in NODE_RANGES:
        lo, hi, unit = NODE_RANGES[name]
        desc = NODE_PARAMETERS[name][1]
    elif name in PLANT_RANGES:
        lo, hi, unit, desc = PLANT_RANGES[name]
    else:
        return f"{name}={value!r}: invalid"
    return f"{name}={value!r}: out of range [{lo:g}, {hi:g}]{' ' + unit if unit else ''} ({desc})"


def check_node_values(values: Mapping[str, Any]) -> None:
    """Raise :class:`~tvc_common.errors.StartupError` (one line) for a node time that is not
    a finite number of seconds >= 0, or a timeout that is not > 0."""
    for name in ("duration", "start_timeout", "resend_timeout", "command_timeout"):
        if name in values:
            v = values[name]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or \
                    not math.isfinite(v) or v < 0:
                raise StartupError(f"{name}={v!r}: must be a number of seconds >= 0")
    for name in ("resend_timeout", "command_timeout"):
        if name in values and not values[name] > 0:
            raise StartupError(f"{name}={values[name]!r}: must be > 0 s")
    if "hold_periods" in values:
        v = values["hold_periods"]
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 1000:
            raise StartupError(f"hold_periods={v!r}: must be a whole number 0..1000")
    for name in ("hammer_peak_limit", "hammer_duration_limit"):
        if name in values:
            v = values[name]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or \
                    not (0 < v < math.inf):
                raise StartupError(f"{name}={v!r}: must be a finite number > 0")
