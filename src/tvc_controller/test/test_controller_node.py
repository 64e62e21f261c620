"""The controller node in this process, without peers: its parameters (start and run time)
and its life cycle (ROS: needs rclpy)."""

from __future__ import annotations

import json

import pytest

rclpy = pytest.importorskip("rclpy", reason="needs rclpy (ROS 2 wheels)")
from rclpy.parameter import Parameter  # noqa: E402

from tvc_common.errors import StartupError  # noqa: E402
from tvc_controller.controller_node import ControllerNode  # noqa: E402
from tvc_controller.parameters import paper_controller_values  # noqa: E402

pytestmark = pytest.mark.ros

PROFILE = {"kind": "sine", "mode": "position", "amplitude": 0.00254, "frequency": 5.0}


@pytest.fixture
def context(monkeypatch):
    # discovery stays on this machine, in a domain the integration tests do not lease
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=[], domain_id=231)
    try:
        yield ctx
    finally:
        ctx.shutdown()


@pytest.fixture
def make(context):
    nodes = []

    def make_node(gains=True, **overrides):
        values = dict(paper_controller_values()) if gains else {}
        values.update(overrides)
        node = ControllerNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in values.items()])
        nodes.append(node)
        return node

    yield make_node
    for node in nodes:
        node.destroy_node()


def test_missing_gains_unknown_and_bad_values_are_one_line(make):
    for kwargs, words in [
            (dict(gains=False), ["missing controller gain(s) k_p", "--params-file"]),
            (dict(junk=1), ["unknown parameter(s) junk", "tvc_controller"]),
            (dict(k_p=-3.0), ["k_p = -3.0", "out of range"]),
            (dict(derivative_on="nowhere"), ["derivative_on"]),
            (dict(profile=json.dumps({"kind": "step", "mode": "position", "amplitude": 1.0})),
             ["profile refused", "stroke_limit"])]:
        with pytest.raises(StartupError) as info:
            make(**kwargs)
        line = str(info.value)
        assert "\n" not in line and all(w in line for w in words), (kwargs, line)


def test_sim_time_unless_given(make):
    node = make(profile=json.dumps(PROFILE))
    assert node.get_parameter("use_sim_time").value and node.get_clock().ros_time_is_active
    assert node.profile is not None and node.profile.spec["kind"] == "sine"
    assert not make(use_sim_time=False).get_clock().ros_time_is_active


def test_run_time_changes_are_checked(make):
    node = make()
    assert not node.set_parameters([Parameter("period", value=5.0e-4)])[0].successful
    assert not node.set_parameters([Parameter("k_p", value=-1.0)])[0].successful
    bad = json.dumps({"kind": "step", "mode": "position", "amplitude": 1.0})
    assert not node.set_parameters([Parameter("profile", value=bad)])[0].successful
    assert node._pending_params is None and node.profile is None
    assert node.set_parameters([Parameter("k_p", value=1000.0)])[0].successful
    assert node._pending_params.k_p == 1000.0 and node.params.k_p != 1000.0
    assert node.set_parameters([Parameter("profile", value=json.dumps(PROFILE))])[0].successful
    assert node.profile.spec["kind"] == "sine"


def test_life_cycle_steps_can_be_repeated(make):
    node = make()
    counts = (len(list(node.publishers)), len(list(node.subscriptions)), len(list(node.timers)))
    node.deactivate()
    assert len(list(node.subscriptions)) == counts[1] - 5
    assert len(list(node.timers)) == counts[2] - 2       # the poll and the diagnostics
    node.cleanup()
    # the contract topics and /diagnostics
    assert len(list(node.publishers)) == counts[0] - 5 and node.controller is None
    node.configure()
    node.activate()
    assert (len(list(node.publishers)), len(list(node.subscriptions)),
            len(list(node.timers))) == counts
    node.stop()
    node.poll()
    assert node.finished.done()


def test_limits_cannot_go_beyond_the_hardware_maxima(make):
    """Issue 12: set_parameters raised current_limit to 1000 A and voltage_limit to 1000 V.
    Lowering is accepted; raising beyond max_* is refused, at start and at run time."""
    with pytest.raises(StartupError, match="current_limit=40 exceeds the hardware maximum"):
        make(current_limit=40.0)
    node = make()
    for name, value in (("current_limit", 1000.0), ("voltage_limit", 1000.0),
                        ("stroke_limit", 0.5)):
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and "hardware maximum" in result.reason, result
    assert node.set_parameters([Parameter("current_limit", value=20.0)])[0].successful
    assert node._pending_params.current_limit == 20.0
    # the maxima are read-only, and may be given at start for another drive
    assert not node.set_parameters([Parameter("max_current_limit", value=1e3)])[0].successful
    assert make(current_limit=40.0, max_current_limit=50.0).params.current_limit == 40.0
