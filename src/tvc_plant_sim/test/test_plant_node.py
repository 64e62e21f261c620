"""The plant node in this process, without peers: its parameters (start and run time) and
its life cycle (ROS: needs rclpy)."""

from __future__ import annotations

import pytest

rclpy = pytest.importorskip("rclpy", reason="needs rclpy (ROS 2 wheels)")
from rclpy.parameter import Parameter  # noqa: E402

from tvc_common.errors import StartupError  # noqa: E402
from tvc_plant_sim.plant_node import PlantNode  # noqa: E402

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
        ctx.shutdown()


@pytest.fixture
def make(context):
    nodes = []

    def make_node(**overrides):
        node = PlantNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        nodes.append(node)
        return node

    yield make_node
    for node in nodes:
        node.destroy_node()


@pytest.mark.parametrize("overrides, words", [
    ({"junk": 1, "m1": 2000.0}, ["unknown parameter(s) junk", "tvc_plant_sim"]),
    ({"m1": -1.0}, ["m1=-1.0", "out of range"]),
    ({"duration": -1.0}, ["duration=-1.0", "out of range"]),
    ({"resend_timeout": 0.0}, ["resend_timeout=0.0", "> 0"]),
    ({"period": 1.0e-10}, ["period=1e-10", "whole number"]),
    ({"seed": "x"}, ["seed='x'", "wrong type"]),
    ({"hammer_schedule": "[{\"peak\": 1}]"}, ["hammer_schedule="]),
])
def test_a_bad_start_value_is_one_line_naming_it(make, overrides, words):
    with pytest.raises(StartupError) as info:
        make(**overrides)
    line = str(info.value)
    assert "\n" not in line and all(w in line for w in words), line


def test_qos_overrides_are_accepted_and_the_node_is_configured(make):
    node = make(**{"qos_overrides./tvc/resolver.publisher.depth": 5, "duration": 0.5,
                   "voltage_limit": "null"})
    assert node.last_step == 2000 and node.plant_params.voltage_limit == float("inf")
    assert not node.started and not node.finished.done()
    assert not node.get_parameter("use_sim_time").value


def test_run_time_changes_are_checked(make):
    node = make(duration=0.5)
    assert not node.set_parameters([Parameter("period", value=5.0e-4)])[0].successful
    assert not node.set_parameters([Parameter("resend_timeout", value=0.0)])[0].successful
    assert not node.set_parameters([Parameter("duration", value=-2.0)])[0].successful
    assert not node.set_parameters([Parameter("m1", value=-5.0)])[0].successful
    assert node.last_step == 2000 and node._pending is None
    assert node.set_parameters([Parameter("duration", value=1.0)])[0].successful
    assert node.last_step == 4000
    assert node.set_parameters([Parameter("b2", value=2.0e4)])[0].successful
    assert node._pending is not None and node._pending[0].b2 == 2.0e4


def test_life_cycle_steps_can_be_repeated(make):
    node = make(duration=0.25)
    publishers, subscriptions = len(list(node.publishers)), len(list(node.subscriptions))
    timers = len(list(node.timers))
    node.deactivate()
    assert len(list(node.subscriptions)) == subscriptions - 3
    assert len(list(node.timers)) == timers - 2         # the poll and the diagnostics
    node.cleanup()
    # the contract topics and /diagnostics
    assert len(list(node.publishers)) == publishers - 7 and node.sim is None
    node.configure()
    node.activate()
    assert (len(list(node.publishers)), len(list(node.subscriptions)),
            len(list(node.timers))) == (publishers, subscriptions, timers)
    assert node.last_step == 1000 and node.sim is not None
    # a stop request ends the run at the next poll, not completed
    node.stop()
    node.poll()
    assert node.finished.done() and not node.stats()["completed"]
