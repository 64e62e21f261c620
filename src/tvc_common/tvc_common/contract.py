"""The topic contract, as data: every topic, its message type, QoS and publisher; every signal,
its topic, field and SI unit (REP 103).

This is the one place the contract lives. The nodes publish and subscribe from it, the bag
reader and writer map signals with it, the importers write it, and the README's and
``docs/topics.md``'s topic tables are checked against it by a test.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Tuple

__all__ = [
    "TopicSpec", "TOPICS", "QOS_PROFILES", "DEFAULT_MAPPING", "SIGNAL_TOPICS", "SIGNAL_UNITS",
    "EVENT_TOPICS", "DESCRIPTION_TOPIC", "CLOCK_TOPIC", "PROFILE_TOPIC", "CONTROLLER_STATE_TOPIC",
    "HAMMER_REQUEST_TOPIC", "RIG_CONFIG_TOPIC", "DESCRIPTION_KEY", "RECORDER_KEY",
    "DIAGNOSTICS_TOPIC", "STATUS_TOPICS",
]


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the contract.

    ``qos`` names a profile: ``lockstep`` (reliable, transient-local, keep last 10000: the
    per-step samples), ``latched`` (reliable, transient-local, keep last 1: profile and run
    description), ``state`` (reliable, transient-local, keep last 100: controller state on
    change), ``event`` (reliable, volatile, keep last 100: requests), ``status`` (reliable,
    volatile, keep last 10: ``/diagnostics``). ``QOS_PROFILES`` also names the readers'
    profile that differs from the writers': ``node_reader``.
    """

    topic: str
    msgtype: str          # rosbags / ROS 2 type name, e.g. "sensor_msgs/msg/JointState"
    stamped: bool         # has std_msgs/Header as its first field
    qos: str
    publisher: str        # node that publishes it in the suite (or "user")


TOPICS: Dict[str, TopicSpec] = {s.topic: s for s in (
    TopicSpec("/tvc/resolver", "sensor_msgs/msg/JointState", True, "lockstep", "tvc_plant_sim"),
    TopicSpec("/tvc/string_pot", "sensor_msgs/msg/JointState", True, "lockstep", "tvc_plant_sim"),
    TopicSpec("/tvc/load_cell", "geometry_msgs/msg/WrenchStamped", True, "lockstep",
              "tvc_plant_sim"),
    TopicSpec("/tvc/motor_current", "geometry_msgs/msg/Vector3Stamped", True, "lockstep",
              "tvc_plant_sim"),
    TopicSpec("/tvc/hammer", "geometry_msgs/msg/WrenchStamped", True, "lockstep",
              "tvc_plant_sim"),
    TopicSpec("/clock", "rosgraph_msgs/msg/Clock", False, "lockstep", "tvc_plant_sim"),
    TopicSpec("/tvc/motor_voltage", "geometry_msgs/msg/Vector3Stamped", True, "lockstep",
              "tvc_controller"),
    TopicSpec("/tvc/position_command", "geometry_msgs/msg/Vector3Stamped", True, "lockstep",
              "tvc_controller"),
    TopicSpec("/tvc/current_command", "geometry_msgs/msg/Vector3Stamped", True, "lockstep",
              "tvc_controller"),
    TopicSpec("/tvc/controller_state", "std_msgs/msg/String", False, "state", "tvc_controller"),
    TopicSpec("/tvc/profile", "std_msgs/msg/String", False, "latched", "user"),
    TopicSpec("/tvc/description", "std_msgs/msg/String", False, "latched", "user"),
    TopicSpec("/tvc/hammer_request", "std_msgs/msg/String", False, "event", "user"),
    TopicSpec("/tvc/rig_config", "std_msgs/msg/String", False, "event", "user"),
)}

#: QoS profiles by name: (reliable, transient_local, depth).
QOS_PROFILES: Dict[str, Tuple[bool, bool, int]] = {
    "lockstep": (True, True, 10000),
    "latched": (True, True, 1),
    "state": (True, True, 100),
    "event": (True, False, 100),
    # /diagnostics: what diagnostic_updater uses (reliable, volatile); a few reports deep, so
    # the periodic one and the end-of-run one just after it both reach a slow reader
    "status": (True, False, 10),
    # the plant's voltage reader and the controller's sensor readers: volatile, so a
    # restarted node is never fed old samples from the writers' history
    "node_reader": (True, False, 1000),
}

#: signal -> (topic, field path) for the topic contract. A path is dotted attribute names,
#: each optionally indexed: ``position[0]``, ``wrench.force.x``.
DEFAULT_MAPPING: Dict[str, Tuple[str, str]] = {
    "actuator_position": ("/tvc/resolver", "position[0]"),
    "actuator_velocity": ("/tvc/resolver", "velocity[0]"),
    "pendulum_position": ("/tvc/string_pot", "position[0]"),
    "motor_current": ("/tvc/motor_current", "vector.x"),
    "load_force": ("/tvc/load_cell", "wrench.force.x"),
    "hammer_force": ("/tvc/hammer", "wrench.force.x"),
    "position_command": ("/tvc/position_command", "vector.x"),
    "current_command": ("/tvc/current_command", "vector.x"),
    "dff_term": ("/tvc/current_command", "vector.y"),
    "motor_voltage": ("/tvc/motor_voltage", "vector.x"),
}
SIGNAL_TOPICS = DEFAULT_MAPPING

SIGNAL_UNITS: Dict[str, str] = {
    "actuator_position": "m", "actuator_velocity": "m/s", "pendulum_position": "m",
    "motor_current": "A", "load_force": "N", "hammer_force": "N", "position_command": "m",
    "current_command": "A", "dff_term": "A", "motor_voltage": "V",
}

#: Topics whose messages are JSON events (kept in :attr:`Recording.events`).
EVENT_TOPICS = ("/tvc/controller_state", "/tvc/profile", "/tvc/hammer_request",
                "/tvc/rig_config", "/tvc/description")

#: The topics that carry no signal, by role (the signals' topics: ``SIGNAL_TOPICS``).
DESCRIPTION_TOPIC = "/tvc/description"
CLOCK_TOPIC = "/clock"
PROFILE_TOPIC = "/tvc/profile"
CONTROLLER_STATE_TOPIC = "/tvc/controller_state"
HAMMER_REQUEST_TOPIC = "/tvc/hammer_request"
RIG_CONFIG_TOPIC = "/tvc/rig_config"
#: The nodes' health reports (diagnostic_msgs/DiagnosticArray, the ROS convention read by
#: rqt_robot_monitor, diagnostic_aggregator and Foxglove; :mod:`tvc_common.diagnostic_status`).
#: Not run data, so not in TOPICS, which is what the recorder records, the estimator and replay
#: take and the domain check watches: the reports are stamped in wall time, carry no sample
#: and no run id, and any ROS node on the domain may publish on /diagnostics.
DIAGNOSTICS_TOPIC = "/diagnostics"
STATUS_TOPICS: Dict[str, TopicSpec] = {DIAGNOSTICS_TOPIC: TopicSpec(
    DIAGNOSTICS_TOPIC, "diagnostic_msgs/msg/DiagnosticArray", True, "status",
    "tvc_plant_sim, tvc_controller")}

#: metadata.yaml custom_data keys
DESCRIPTION_KEY = "tvc_description"
RECORDER_KEY = "tvc_recorder"
