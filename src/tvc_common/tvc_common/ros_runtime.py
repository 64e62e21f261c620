"""The topic contract as rclpy objects, for the estimator package's nodes (recorder, replay,
estimator node): message classes by type name, and the contract's QoS profiles
(:data:`tvc_estimator.recording.bag.QOS_PROFILES`) as ``QoSProfile``. Imports rclpy: nodes only."""

from __future__ import annotations

import importlib
from typing import Optional

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from tvc_common.contract import QOS_PROFILES


def message_class(msgtype: str):
    """``"sensor_msgs/msg/JointState"`` -> the rclpy message class."""
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def contract_qos(profile: str, depth: Optional[int] = None) -> QoSProfile:
    """The named contract profile; ``depth`` overrides its history depth (readers that must
    not lose samples keep a deeper history than the writers)."""
    reliable, transient_local, default_depth = QOS_PROFILES[profile]
    return QoSProfile(history=HistoryPolicy.KEEP_LAST,
                      depth=default_depth if depth is None else depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable
                      else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if transient_local
                      else DurabilityPolicy.VOLATILE)
