"""ros_runtime.spin_until_done: returns as soon as the node's future is done (the
EventsExecutor alone would not); a shut-down context ends it with ExternalShutdownException."""

from __future__ import annotations

import os
import time

import pytest
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.task import Future

from tvc_common.ros_runtime import make_executor, spin_until_done

#: A domain of its own (the test's node only runs a timer; nothing is exchanged).
DOMAIN_ID = 150 + os.getpid() % 50


def _node_with_ticks(monkeypatch, on_tick):
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    rclpy.init(domain_id=DOMAIN_ID)
    node = rclpy.create_node("tvc_spin_test")
    node.create_timer(0.02, on_tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
    executor = make_executor()
    executor.add_node(node)
    return node, executor


@pytest.mark.timeout(30)      # a spin that never returns fails instead of hanging
def test_returns_once_the_future_is_done(monkeypatch):
    done = Future()
    ticks = []

    def tick():
        ticks.append(time.monotonic())
        if len(ticks) == 3:
            done.set_result(True)

    node, executor = _node_with_ticks(monkeypatch, tick)
    try:
        t0 = time.monotonic()
        spin_until_done(executor, done)
        elapsed = time.monotonic() - t0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    assert done.done() and len(ticks) == 3
    assert elapsed < 0.5, elapsed          # not a whole slice: returned when done


@pytest.mark.timeout(30)
def test_a_shut_down_context_ends_it(monkeypatch):
    never = Future()

    def tick():
        rclpy.shutdown()

    node, executor = _node_with_ticks(monkeypatch, tick)
    try:
        t0 = time.monotonic()
        with pytest.raises(ExternalShutdownException):
            spin_until_done(executor, never)
        elapsed = time.monotonic() - t0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    assert not never.done()
    assert elapsed < 3.0, elapsed
