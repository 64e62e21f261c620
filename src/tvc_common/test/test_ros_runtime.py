"""The nodes' rclpy runtime: contract QoS, parameters declared from the overrides, the spin,
the stop flag (ROS: needs rclpy)."""

from __future__ import annotations

import os
import signal
import time

import pytest

rclpy = pytest.importorskip("rclpy", reason="needs rclpy (ROS 2 wheels)")
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor  # noqa: E402
from rclpy.exceptions import InvalidParameterValueException  # noqa: E402
from rclpy.executors import ExternalShutdownException  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy  # noqa: E402
from rclpy.task import Future  # noqa: E402

from tvc_common import ros_runtime  # noqa: E402
from tvc_common.contract import DIAGNOSTICS_TOPIC, STATUS_TOPICS, TOPICS  # noqa: E402
from tvc_common.diagnostic_status import Level, status  # noqa: E402

pytestmark = pytest.mark.ros


@pytest.fixture
def context(monkeypatch):
    # discovery stays on this machine, in a domain the integration tests do not lease
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=[], domain_id=231)
    try:
        yield ctx
    finally:
        if ctx.ok():
            ctx.shutdown()


def _node(context, overrides):
    return Node("tvc_runtime_test", context=context, parameter_overrides=overrides,
                automatically_declare_parameters_from_overrides=True)


@pytest.mark.parametrize("profile, reliable, transient_local, depth", [
    ("lockstep", True, True, 10000), ("latched", True, True, 1), ("state", True, True, 100),
    ("event", True, False, 100), ("node_reader", True, False, 1000),
    ("status", True, False, 10)])
def test_contract_qos_is_the_contracts_profile(profile, reliable, transient_local, depth):
    qos = ros_runtime.contract_qos(profile)
    assert qos.history == HistoryPolicy.KEEP_LAST and qos.depth == depth
    assert qos.reliability == (ReliabilityPolicy.RELIABLE if reliable
                               else ReliabilityPolicy.BEST_EFFORT)
    assert qos.durability == (DurabilityPolicy.TRANSIENT_LOCAL if transient_local
                              else DurabilityPolicy.VOLATILE)
    assert ros_runtime.contract_qos(profile, depth=7).depth == 7


def test_statuses_become_a_diagnostic_array():
    statuses = [status("tvc_plant_sim", "drive limits", Level.WARN, "clipped", "tvc-1",
                       {"voltage_clipped_periods": 3, "voltage_limit_V": 160.0}),
                status("tvc_plant_sim", "commands", Level.ERROR, "stalled", "tvc-1", {})]
    msg = ros_runtime.diagnostic_array(statuses, stamp_ns=12_250_000_000)
    assert isinstance(msg, DiagnosticArray)
    assert ros_runtime.message_class(STATUS_TOPICS[DIAGNOSTICS_TOPIC].msgtype) is DiagnosticArray
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 250_000_000)
    first, second = msg.status
    assert first.level == DiagnosticStatus.WARN and second.level == DiagnosticStatus.ERROR
    assert (first.name, first.message, first.hardware_id) == (
        "tvc_plant_sim: drive limits", "clipped", "tvc-1")
    assert [(kv.key, kv.value) for kv in first.values] == [
        ("voltage_clipped_periods", "3"), ("voltage_limit_V", "160")]
    assert list(second.values) == []
    # default stamp: wall time now
    t = time.time()
    msg = ros_runtime.diagnostic_array([])
    assert abs(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 - t) < 5.0


def test_every_topic_has_a_message_class_and_a_profile():
    for topic, spec in TOPICS.items():
        cls = ros_runtime.message_class(spec.msgtype)
        assert cls.__name__ == spec.msgtype.rsplit("/", 1)[1], topic
        ros_runtime.contract_qos(spec.qos)


def test_parameters_from_overrides(context):
    rng = ParameterDescriptor(floating_point_range=[
        FloatingPointRange(from_value=0.0, to_value=10.0, step=0.0)])
    node = _node(context, [Parameter("a", value=2.0), Parameter("junk", value=1),
                           Parameter("qos_overrides./x.publisher.depth", value=3)])
    try:
        given = ros_runtime.given_parameters(node)
        assert given["a"] == 2.0 and given["junk"] == 1
        assert ros_runtime.RCLPY_PARAMETERS <= set(given)
        # the override wins over the default and now has the descriptor's range
        assert ros_runtime.declare_with_descriptor(node, "a", 1.0, rng).value == 2.0
        assert ros_runtime.declare_with_descriptor(node, "b", 5.0, rng).value == 5.0
        assert not node.set_parameters([Parameter("a", value=11.0)])[0].successful
        assert node.get_parameter("a").value == 2.0
        # a default of the node's own for one of rclpy's parameters, followed by its clock
        assert ros_runtime.declare_with_descriptor(
            node, "use_sim_time", True, ParameterDescriptor()).value is True
        assert node.get_clock().ros_time_is_active
        assert ros_runtime.unknown_parameters(node, {"a", "b"}) == ["junk"]
        assert ros_runtime.unknown_parameters(node, {"a", "b", "junk"}) == []
    finally:
        node.destroy_node()


def test_an_override_out_of_range_is_refused_and_a_given_default_is_kept(context):
    rng = ParameterDescriptor(floating_point_range=[
        FloatingPointRange(from_value=0.0, to_value=1.0, step=0.0)])
    node = _node(context, [Parameter("a", value=2.0), Parameter("use_sim_time", value=False)])
    try:
        with pytest.raises(InvalidParameterValueException):
            ros_runtime.declare_with_descriptor(node, "a", 0.5, rng)
        assert ros_runtime.declare_with_descriptor(
            node, "use_sim_time", True, ParameterDescriptor()).value is False
        assert not node.get_clock().ros_time_is_active
    finally:
        node.destroy_node()


def test_spin_until_done_runs_timers_and_returns_when_the_future_is(context):
    node = Node("tvc_runtime_spin", context=context)
    executor = ros_runtime.make_executor(context)
    done, ticks = Future(), []

    def tick():
        ticks.append(1)
        if len(ticks) == 3:
            done.set_result(True)

    ros_runtime.wall_timer(node, 0.01, tick)
    executor.add_node(node)
    try:
        ros_runtime.spin_until_done(executor, done, context)
        assert done.result() is True and len(ticks) == 3
        context.shutdown()
        with pytest.raises(ExternalShutdownException):
            ros_runtime.spin_until_done(executor, Future(), context)
    finally:
        executor.shutdown()
        node.destroy_node()


def test_stop_flag_calls_back_once_then_interrupts():
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        flag = ros_runtime.StopFlag()
        calls = []
        flag.notify(lambda: calls.append("a"))
        os.kill(os.getpid(), signal.SIGTERM)
        assert flag.stop and calls == ["a"]
        flag.notify(lambda: calls.append("b"))      # after the signal: called at once
        assert calls == ["a", "b"]
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
        assert calls == ["a", "b"]
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)


def test_one_line():
    assert ros_runtime.one_line(ValueError("  a   b\tc\nmore")) == "a b c"
    assert ros_runtime.one_line(ValueError("")) == "ValueError"
