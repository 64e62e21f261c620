"""Issue 12, items 1 and 2, across processes: no participant drives the rig past the drive's
limits, only the run's own controller steps the plant, and no stray message stalls the
lockstep or lands in the bag as the run's data.

Each test plays the foreign participant (or the plant, or the controller) from this process
in the test's own ROS domain (conftest: leased domain, localhost discovery, processes ended by
id). The figures each test saw are printed (``pytest -s``) for the report.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from tvc_common.cdr import (
    FrameEncoders,
    decode_first_vector,
    encode_clock,
    frame_id,
    stamp_ns,
)
from tvc_common.params_file import CONTROLLER_SECTION, PLANT_SECTION, load_params_file
from tvc_controller.controller import Controller, ControllerInputs, Mode, Setpoint
from tvc_controller.parameters import ControllerParameters
from tvc_controller.profiles import Profile
from tvc_estimator.model.closed_loop import simulate
from tvc_estimator.recording.bag import read_bag
from tvc_estimator.ros.runner import LockstepRun
from tvc_plant_sim.parameters import PlantParameters

from conftest import PARAMS_FILE

pytestmark = pytest.mark.ros

PROFILE = {"kind": "sine", "mode": "position", "offset": 0.00254, "amplitude": 0.00127,
           "frequency": 5.0, "t_start": 0.05}
DURATION = 0.25


def _params():
    sections = load_params_file(str(PARAMS_FILE))
    return (PlantParameters.from_mapping(sections[PLANT_SECTION], where=str(PARAMS_FILE)),
            ControllerParameters.from_mapping(sections[CONTROLLER_SECTION]))


def _qos(latched=False, depth=1000):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                      else DurabilityPolicy.VOLATILE)


def _wait(cond, seconds, what, t):
    end = time.monotonic() + seconds
    while not cond():
        assert time.monotonic() < end, what
        t.spin_for(0.02)


# ------------------------------------------------------------------ a rogue in a real run
def test_rogue_voltages_clock_commands_and_a_future_stamp_change_nothing(ros_env):
    """During a lockstep run a rogue answers every resolver sample with 1e4 V (and +-1 m
    position / 1000 A current commands), publishes /clock at 1e6 s, and sends a resolver +
    current sample stamped t = 100 s carrying the run's own id (a stale plant, say). Before
    issue 12 the rogue stepped the plant (34 kA) and the t = 100 s sample deadlocked the run.
    Now: the run completes, equals the in-process run, the rogue's messages are counted and
    not in the bag."""
    from geometry_msgs.msg import Vector3Stamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    plant, ctrl = _params()
    ref = simulate(plant, ctrl, Profile.from_spec(PROFILE), DURATION)
    period_ns = int(round(ctrl.period * 1e9))
    # the rogue publishes resolver samples as a stale plant would: the plant must not take
    # it for a second rig and refuse to start (single_rig), this test is about what it sends
    run = LockstepRun(PARAMS_FILE, DURATION, bag=ros_env.tmp / "bag", group=ros_env.group,
                      work_dir=ros_env.tmp / "run", timeout=60,
                      plant_parameters={"single_rig": False},
                      controller_parameters={"wait_for_profile": True})
    sent = {"volts": 0, "commands": 0, "clock": 0, "future": 0}
    ready = [False]
    rogue = FrameEncoders("")
    with ros_env.node_context() as t:
        # the contract's QoS (transient local), so that the recorder hears the rogue too
        qos = _qos(latched=True)
        pub_v = t.node.create_publisher(Vector3Stamped, "/tvc/motor_voltage", qos)
        pub_pos = t.node.create_publisher(Vector3Stamped, "/tvc/position_command", qos)
        pub_ic = t.node.create_publisher(Vector3Stamped, "/tvc/current_command", qos)
        pub_clock = t.node.create_publisher(Clock, "/clock", qos)
        pub_x1 = t.node.create_publisher(JointState, "/tvc/resolver", qos)
        pub_i = t.node.create_publisher(Vector3Stamped, "/tvc/motor_current", qos)

        def on_resolver(raw):
            stamp = stamp_ns(raw)
            pub_v.publish(rogue.vector3_stamped(stamp, 1.0e4))
            sent["volts"] += 1
            if stamp % (20 * period_ns) == 0:
                pub_pos.publish(rogue.vector3_stamped(stamp, 1.0))
                pub_ic.publish(rogue.vector3_stamped(stamp, 1000.0))
                pub_clock.publish(encode_clock(10**15))
                sent["commands"] += 2
                sent["clock"] += 1
            # at the run's first sample (t = 0, re-sent while the controller waits for the
            # profile, which this process publishes only after this): the controller is
            # matched to these publishers already, so it hears this before any answer
            if ready[0] and not sent["future"]:
                own = FrameEncoders(frame_id(raw))       # the run's id, copied
                future = 100 * 10**9
                pub_x1.publish(own.resolver(100, 0, 0.04, 0.0))
                pub_i.publish(own.vector3_stamped(future, 0.0))
                sent["future"] += 1

        sub = t.node.create_subscription(JointState, "/tvc/resolver", on_resolver,
                                         _qos(depth=1), raw=True)
        pub_profile = t.node.create_publisher(String, "/tvc/profile", _qos(latched=True, depth=1))
        run.start()
        # the run starts (the profile) once every reader the rogue means to reach is matched
        # to it (a reader matched later would miss what it sent, not refuse it) and the
        # rogue has sent its future stamp at the first sample
        readers = {"/tvc/motor_voltage": ("tvc_plant_sim", "tvc_recorder"),
                   "/tvc/position_command": ("tvc_recorder",),
                   "/tvc/current_command": ("tvc_recorder",), "/clock": ("tvc_recorder",),
                   "/tvc/resolver": ("tvc_controller", "tvc_recorder"),
                   "/tvc/motor_current": ("tvc_controller", "tvc_recorder"),
                   "/tvc/profile": ("tvc_controller", "tvc_recorder")}
        pubs = {"/tvc/motor_voltage": pub_v, "/tvc/position_command": pub_pos,
                "/tvc/current_command": pub_ic, "/clock": pub_clock, "/tvc/resolver": pub_x1,
                "/tvc/motor_current": pub_i, "/tvc/profile": pub_profile}

        def matched():
            for topic, names in readers.items():
                seen = {i.node_name for i in t.node.get_subscriptions_info_by_topic(topic)}
                if not set(names) <= seen or pubs[topic].get_subscription_count() < len(names):
                    return False
            return sub.get_publisher_count() >= 1

        _wait(matched, 30, "peers never matched", t)
        ready[0] = True
        _wait(lambda: sent["future"], 30, "the plant's first sample never came", t)
        pub_profile.publish(String(data=json.dumps(PROFILE)))
        _wait(lambda: not run.group.running("plant"), 60, "lockstep run hung", t)
        result = run.wait()
    stats = result.plant_stats
    rec = read_bag(result.bag)
    n = len(ref.t)
    diffs = {}
    for name in ("actuator_position", "motor_current", "motor_voltage", "position_command",
                 "current_command"):
        ros = rec.on_grid(name, ctrl.period, n)
        assert not np.isnan(ros).any(), f"{name}: samples missing"
        diffs[name] = float(np.max(np.abs(ros - ref.signals[name])))
    foreign = rec.info.get("foreign", {})
    print(f"\nrogue run: sent {sent}; plant ignored {stats['ignored_voltages']} voltages "
          f"({stats['foreign_voltages']} foreign); recorder dropped {foreign}; "
          f"peak |I| {np.max(np.abs(rec.signals['motor_current'][1])):.3f} A; diffs {diffs}")
    assert stats["completed"] and stats["samples"] == n
    assert sent["future"] == 1 and sent["volts"] >= 10
    assert diffs["actuator_position"] < 1e-9 and diffs["motor_current"] < 1e-6, diffs
    assert diffs["motor_voltage"] < 1e-6 and diffs["position_command"] < 1e-12, diffs
    assert diffs["current_command"] < 1e-6, diffs
    assert stats["foreign_voltages"] > 0
    assert rec.info["last_clock_ns"] <= n * period_ns
    assert foreign.get("/clock", 0) >= 1 and foreign.get("/tvc/motor_voltage", 0) >= 1
    assert foreign.get("/tvc/position_command", 0) >= 1
    assert "rejected" in result.logs["controller"] and "100.000000" in result.logs["controller"]
    assert "dropped" in result.logs["plant"]


# ------------------------------------------------------------------ the test plays the controller
def _play_controller(ros_env, answer, plant_args, during=None, setup=None):
    """Start the plant alone and answer each sample k with ``answer(k)`` volts (frame_id
    copied from the sample); ``setup(t)`` makes publishers first (waited for until matched),
    ``during(k)`` runs at every sample. Returns (currents by k, plant stats, plant log)."""
    from geometry_msgs.msg import Vector3Stamped, WrenchStamped
    from sensor_msgs.msg import JointState

    stats_path = ros_env.tmp / "plant_stats.json"
    ros_env.group.start("plant", "tvc_plant_sim", "plant_node",
                        ["--params-file", str(PARAMS_FILE), "-p", f"stats_file:={stats_path}",
                         "-p", "resend_timeout:=0.05", *plant_args])
    currents = {}
    with ros_env.node_context() as t:
        if setup is not None:
            pubs = setup(t)
            _wait(lambda: all(p.get_subscription_count() for p in pubs), 30,
                  "the plant never subscribed", t)
        pub_v = t.node.create_publisher(Vector3Stamped, "/tvc/motor_voltage", _qos())
        period_ns = [0]

        def on_current(raw):
            stamp, i, _, _ = decode_first_vector(raw)
            currents[stamp] = i

        def on_resolver(raw):
            stamp = stamp_ns(raw)
            if stamp and not period_ns[0]:
                period_ns[0] = stamp
            k = stamp // period_ns[0] if period_ns[0] else 0
            if during is not None:
                during(k)
            pub_v.publish(FrameEncoders(frame_id(raw)).vector3_stamped(stamp, answer(k)))

        t.node.create_subscription(Vector3Stamped, "/tvc/motor_current", on_current, _qos(),
                                   raw=True)
        t.node.create_subscription(JointState, "/tvc/resolver", on_resolver, _qos(), raw=True)
        # the plant starts once the controller's four sensor subscriptions are matched
        for topic, msgtype in (("/tvc/load_cell", WrenchStamped), ("/tvc/string_pot",
                                                                    JointState)):
            t.node.create_subscription(msgtype, topic, lambda raw: None, _qos(), raw=True)
        _wait(lambda: not ros_env.group.running("plant"), 60, "plant never finished", t)
    assert ros_env.group.wait("plant", 10) == 0
    period = int(round(2.5e-4 * 1e9))
    by_k = {s // period: i for s, i in currents.items()}
    return by_k, json.loads(stats_path.read_text()), ros_env.group.stderr("plant")


def test_nan_voltage_gives_the_drives_safe_state(ros_env):
    """150 V for 200 samples (the actuator at speed), then NaN on every sample with the run's
    id. The drive outputs 0 V and its current limit holds the braking current (before issue
    12: 168 A and more)."""
    by_k, stats, log = _play_controller(
        ros_env, lambda k: 150.0 if k < 200 else math.nan, ["-p", "duration:=0.1"])
    after = [abs(i) for k, i in by_k.items() if k > 200]
    i_max = PlantParameters.from_mapping(
        load_params_file(str(PARAMS_FILE))[PLANT_SECTION]).drive_current_limit
    print(f"\nNaN: peak |I| after the NaNs {max(after):.3f} A (limit {i_max:g} A), "
          f"{stats['rejected_commands']} non-finite commands, "
          f"{stats['current_limited_substeps']} current-limited sub-steps")
    assert stats["completed"] and len(after) > 150
    assert max(after) <= i_max * (1 + 1e-9)
    assert stats["rejected_commands"] == stats["steps"] - 200
    assert stats["current_limited_substeps"] > 0


def test_hammer_and_rig_changes_are_bounded_while_a_run_is_active(ros_env):
    """At sample 50 of a run: a 1e7 N hammer request (accepted before issue 12), a
    rig_config and a voltage_limit raise: all refused with one line; an 800 N blow is
    scheduled."""
    from std_msgs.msg import String

    sent = []
    pubs = {}

    def setup(t):
        pubs["h"] = t.node.create_publisher(String, "/tvc/hammer_request", _qos())
        pubs["r"] = t.node.create_publisher(String, "/tvc/rig_config", _qos())
        return list(pubs.values())

    def during(k):
        if k == 50 and not sent:
            pub_h, pub_r = pubs["h"], pubs["r"]
            pub_h.publish(String(data=json.dumps({"peak": 1.0e7, "duration": 2e-3})))
            pub_h.publish(String(data=json.dumps({"peak": 800.0, "duration": 2e-3})))
            pub_r.publish(String(data=json.dumps({"voltage_limit": 1000.0})))
            pub_r.publish(String(data=json.dumps({"attachment": "detached"})))
            sent.append(k)

    _, stats, log = _play_controller(ros_env, lambda k: 10.0, ["-p", "duration:=0.1"], during,
                                     setup)
    refused = [ln for ln in log.splitlines() if "refused" in ln]
    print("\nhammer/rig:", *refused, sep="\n  ")
    assert stats["completed"] and sent == [50]
    assert any("hammer request refused" in ln and "1e+07" in ln for ln in refused), log
    assert "hammer blow scheduled: peak 800 N" in log
    assert sum("rig change" in ln and "run is active" in ln for ln in refused) == 2, refused
    assert "rig rebuilt" not in log and "1e+07 N," not in log


# ------------------------------------------------------------------ the test plays the plant
def _start_controller(ros_env, t, *extra):
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import JointState

    ros_env.group.start("controller", "tvc_controller", "controller_node",
                        ["--params-file", str(PARAMS_FILE), *extra])
    pub_x1 = t.node.create_publisher(JointState, "/tvc/resolver", _qos())
    pub_i = t.node.create_publisher(Vector3Stamped, "/tvc/motor_current", _qos())
    answers = []
    sub = t.node.create_subscription(
        Vector3Stamped, "/tvc/motor_voltage",
        lambda raw: answers.append((stamp_ns(raw), decode_first_vector(raw)[1],
                                    frame_id(raw))), _qos(), raw=True)
    _wait(lambda: pub_x1.get_subscription_count() and pub_i.get_subscription_count() and
          sub.get_publisher_count(), 30, "controller never subscribed", t)
    return pub_x1, pub_i, answers


def test_future_stamp_and_foreign_samples_are_rejected_not_waited_for(ros_env):
    """Samples 0 and T of run 'tvc-test', then one stamped t = 100 s (same run), one from
    another run at 2T, then the run's 2T: answered as the third sample (before issue 12 the
    100 s sample was answered and every later one ignored: the lockstep deadlocked)."""
    _, ctrl = _params()
    period_ns = int(round(ctrl.period * 1e9))
    with ros_env.node_context() as t:
        pub_x1, pub_i, answers = _start_controller(ros_env, t)
        run, other = FrameEncoders("tvc-test"), FrameEncoders("someone-else")

        def sample(enc, stamp, x1, current):
            sec, nsec = divmod(stamp, 10**9)
            pub_x1.publish(enc.resolver(sec, nsec, x1, 0.0))
            pub_i.publish(enc.vector3_stamped(stamp, current))

        for k in range(2):
            sample(run, k * period_ns, 0.001, 2.0)
            _wait(lambda: len(answers) > k, 10, f"no answer to sample {k}", t)
        sample(run, 100 * 10**9, 0.04, 0.0)
        sample(other, 2 * period_ns, -0.03, -20.0)
        t.spin_for(0.3)
        assert len(answers) == 2, answers
        sample(run, 2 * period_ns, 0.001, 2.0)
        _wait(lambda: len(answers) > 2, 10, "the run's next sample was never answered", t)
        t.spin_for(0.1)
    ref = Controller(ctrl)
    expected = [ref.step(ControllerInputs(0.001, 2.0), Setpoint(Mode.POSITION, 0.0)).voltage
                for _ in range(3)]
    assert ros_env.group.stop("controller", grace=10.0) == 0
    log = ros_env.group.stderr("controller")
    print(f"\nfuture stamp: answers {answers}; controller: "
          f"{[ln for ln in log.splitlines() if 'dropped' in ln or 'rejected' in ln]}")
    assert [a[0] for a in answers] == [0, period_ns, 2 * period_ns]
    assert [a[1] for a in answers] == expected
    assert all(a[2] == "tvc-test" for a in answers)
    assert "t=100.000000 s rejected" in log
    assert "frame_id 'someone-else' dropped" in log
    assert "2 foreign samples and 2 out-of-window stamps dropped" in log


def test_set_parameters_cannot_raise_limits_beyond_the_hardware(ros_env):
    """The issue's attack: current_limit 1000 A, voltage_limit 1000 V (and a 0.5 m stroke);
    each refused with one log line. Lowering a limit is accepted."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    with ros_env.node_context() as t:
        _start_controller(ros_env, t)
        client = AsyncParameterClient(t.node, "tvc_controller")
        assert client.wait_for_services(timeout_sec=20.0)
        results = {}
        for name, value in (("current_limit", 1000.0), ("voltage_limit", 1000.0),
                            ("stroke_limit", 0.5), ("current_limit", 20.0)):
            future = client.set_parameters([Parameter(name, value=value)])
            _wait(future.done, 10, f"set_parameters {name}", t)
            r = future.result().results[0]
            results[(name, value)] = (r.successful, r.reason)
        t.spin_for(0.2)
    assert ros_env.group.stop("controller", grace=10.0) == 0
    log = ros_env.group.stderr("controller")
    lines = [ln for ln in log.splitlines() if "parameter change refused" in ln]
    print("\nset_parameters:", results, *lines, sep="\n  ")
    assert results[("current_limit", 20.0)] == (True, "")
    for key in (("current_limit", 1000.0), ("voltage_limit", 1000.0), ("stroke_limit", 0.5)):
        ok, reason = results[key]
        assert not ok and "hardware maximum" in reason and key[0] in reason, results
    assert len(lines) == 3


# ------------------------------------------------------------------ real time
@pytest.mark.slow
def test_real_time_sine_stays_inside_the_drive_limits(ros_env):
    """The issue's real-time run: a 10 mm sine reached 588 A (limit 30 A) with thousands of
    answers missing. Now the drive's current limit holds every sample and a missed answer
    is held for at most hold_periods, then 0 V."""
    plant, _ = _params()
    profile = {"kind": "sine", "mode": "position", "amplitude": 0.01, "frequency": 2.0}
    run = LockstepRun(PARAMS_FILE, 1.0, bag=ros_env.tmp / "bag", group=ros_env.group,
                      work_dir=ros_env.tmp / "run", timeout=60, profile=profile,
                      real_time=True)
    result = run.start().wait()
    rec = read_bag(result.bag)
    current = np.abs(rec.signals["motor_current"][1])
    x1 = np.abs(rec.signals["actuator_position"][1])
    stats = result.plant_stats
    print(f"\nreal time: peak |I| {current.max():.3f} A, max |x1| {x1.max():.5f} m, "
          f"{stats['missed_answers']} answers missed, {stats['zero_holds']} periods at 0 V, "
          f"{stats['steps_per_s']:.0f} steps/s, missing in the bag "
          f"{rec.info.get('missing_samples')}")
    assert stats["completed"]
    assert current.max() <= plant.drive_current_limit * (1 + 1e-9)
    assert x1.max() < plant.hard_stop
    # an open loop is said, not hidden
    if stats["zero_holds"] > 0.2 * stats["steps"]:
        assert "the loop is not closed at this rate" in result.logs["plant"]
