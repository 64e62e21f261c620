"""/diagnostics across processes: a short lockstep run (plant, controller, recorder) with a
drive current limit far below what the step needs reports it on /diagnostics as a WARN with
its count, the count the plant's stats_file has too, and the bag holds no /diagnostics.

The test listens from this process in the test's own ROS domain (conftest: leased domain,
localhost discovery, processes ended by id, a wall-clock timeout).
"""

from __future__ import annotations

import json
import time

import pytest

from tvc_common.params_file import PLANT_SECTION, load_params_file, write_params_file
from tvc_estimator.ros.runner import LockstepRun

from conftest import PARAMS_FILE

pytestmark = pytest.mark.ros

#: a 2.54 mm position step at t=0: the PID asks for far more than DRIVE_CURRENT_LIMIT
PROFILE = {"kind": "step", "mode": "position", "amplitude": 0.00254, "t_start": 0.0}
DURATION = 0.25
#: A; paper.yaml has 35 A, which this step never reaches (it peaks at 24 A in-process)
DRIVE_CURRENT_LIMIT = 2.0
EXPECTED = {"tvc_plant_sim: drive limits", "tvc_plant_sim: commands",
            "tvc_controller: watchdog", "tvc_controller: limits", "tvc_controller: inputs"}


def _values(status):
    return {kv.key: kv.value for kv in status.values}


@pytest.mark.timeout(60)
def test_a_forced_drive_limit_shows_as_warn_with_its_count(ros_env):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosbags.rosbag2 import Reader
    from std_msgs.msg import String

    sections = load_params_file(str(PARAMS_FILE))
    sections[PLANT_SECTION]["drive_current_limit"] = DRIVE_CURRENT_LIMIT
    params = ros_env.tmp / "tiny_current_limit.yaml"
    write_params_file(str(params), sections)
    # the controller holds its answers until the profile comes, which this process sends
    # only once its /diagnostics subscription has matched both nodes' publishers: a short
    # run could otherwise end before this process hears the plant at all
    run = LockstepRun(params, DURATION, bag=ros_env.tmp / "bag",
                      controller_parameters={"wait_for_profile": True},
                      group=ros_env.group, work_dir=ros_env.tmp / "run", timeout=45)
    reports = []          # (wall s received, DiagnosticArray)
    t0 = time.monotonic()
    with ros_env.node_context() as t:
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        sub = t.node.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda m: reports.append((time.monotonic() - t0, m)), qos)
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        pub_profile = t.node.create_publisher(String, "/tvc/profile", latched)
        run.start()
        end = time.monotonic() + 40
        while sub.get_publisher_count() < 2 or pub_profile.get_subscription_count() < 2:
            assert time.monotonic() < end and run.group.running("plant"), \
                "the nodes never matched this process"
            t.spin_for(0.05)
        pub_profile.publish(String(data=json.dumps(PROFILE)))
        while run.group.running("plant"):
            assert time.monotonic() < end, "lockstep run hung"
            t.spin_for(0.05)
        result = run.wait()          # stops the controller (its final report) and the recorder
        t.spin_for(1.0)
    wall = time.monotonic() - t0
    statuses = [(rx, s) for rx, m in reports for s in m.status]
    names = {s.name for _, s in statuses}
    print(f"{len(reports)} reports in {wall:.1f} s wall; names {sorted(names)}")
    assert EXPECTED <= names, EXPECTED - names

    last = {s.name: s for _, s in statuses}
    for name in sorted(last):
        print(f"  last {name}: level {last[name].level[0]}, {last[name].message!r}, "
              f"{_values(last[name])}")
    drive = [s for _, s in statuses if s.name == "tvc_plant_sim: drive limits"]
    print("  drive limits over the run:", [(s.level[0], _values(s)["current_limited_substeps"])
                                           for s in drive])
    warned = [s for s in drive if s.level == DiagnosticStatus.WARN]
    assert warned, [(s.level, s.message) for s in drive]
    final = _values(drive[-1])      # the end-of-run report sums up the run
    assert drive[-1].level == DiagnosticStatus.WARN
    assert int(final["current_limited_substeps"]) > 0
    assert f"current limit {DRIVE_CURRENT_LIMIT:g} A acted on" in drive[-1].message
    assert final["drive_current_limit_A"] == f"{DRIVE_CURRENT_LIMIT:g}"
    # the same totals reached the runner by the stats file
    stats = result.plant_stats
    assert stats["completed"], stats
    assert int(final["current_limited_substeps"]) == stats["current_limited_substeps"]
    assert int(final["voltage_clipped_periods"]) == stats["voltage_clipped_periods"]
    # the rest of the run was clean: nothing hit a stop, nothing non-finite, no foreign
    assert final["hard_stop_contacts"] == final["nonfinite_command_periods"] == "0"
    assert abs(float(final["sim_time_s"]) - DURATION) < 1e-9
    assert drive[-1].hardware_id == run.run_id
    commands = [s for _, s in statuses if s.name == "tvc_plant_sim: commands"][-1]
    assert _values(commands)["mode"] == "lockstep" and _values(commands)["state"] == "run done"
    assert commands.level != DiagnosticStatus.ERROR, commands.message
    ctl_inputs = [s for _, s in statuses if s.name == "tvc_controller: inputs"][-1]
    assert int(_values(ctl_inputs)["answered_samples"]) == stats["samples"]
    assert ctl_inputs.level == DiagnosticStatus.OK, ctl_inputs.message
    watchdog = [s for _, s in statuses if s.name == "tvc_controller: watchdog"][-1]
    assert watchdog.level == DiagnosticStatus.OK and "no wall watchdog" in watchdog.message

    # /diagnostics is not run data: the recorder left it out of the bag
    with Reader(result.bag) as bag:
        topics = {c.topic for c in bag.connections}
    assert "/tvc/resolver" in topics and "/diagnostics" not in topics, topics
    assert wall < 30, f"{wall:.1f} s: keep this test short"
