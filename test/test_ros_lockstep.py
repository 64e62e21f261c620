"""Plant, controller and recorder as three ROS processes, in lockstep, against the same cores
stepped in one Python loop (tvc_estimator.model.closed_loop.simulate).

The ROS run must agree with the in-process run to numerical precision on every sample
(matched by stamp), a perturbed plant must not, and neither stray voltages nor re-sent
samples may change the result.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from tvc_common.cdr import stamp_ns
from tvc_common.params_file import (
    CONTROLLER_SECTION,
    PLANT_SECTION,
    load_params_file,
    write_params_file,
)
from tvc_common.trace import HammerBlow
from tvc_controller.controller import Controller, ControllerInputs, Mode, Setpoint
from tvc_controller.parameters import ControllerParameters
from tvc_controller.profiles import Profile
from tvc_estimator.model.closed_loop import simulate
from tvc_estimator.recording.bag import read_bag
from tvc_estimator.ros.runner import LockstepRun
from tvc_plant_sim.parameters import PlantParameters

from conftest import PARAMS_FILE

# rclpy and the message packages are imported inside the tests: the module still collects
# (and `-m "not ros"` still runs) where ROS is not installed.
pytestmark = pytest.mark.ros

#: position step (to the offset, at t=0, rate limited) then a 5 Hz sine about it from 0.1 s
PROFILE = {"kind": "sine", "mode": "position", "offset": 0.00254, "amplitude": 0.00127,
           "frequency": 5.0, "t_start": 0.1}
DURATION = 0.6
TOL_X1 = 1e-9      # m
TOL_I = 1e-6       # A


def _params(path=PARAMS_FILE):
    sections = load_params_file(str(path))
    plant = PlantParameters.from_mapping(sections[PLANT_SECTION], where=str(path))
    ctrl = ControllerParameters.from_mapping(sections[CONTROLLER_SECTION])
    return plant, ctrl


def _reference(hammer=()):
    plant, ctrl = _params()
    return simulate(plant, ctrl, Profile.from_spec(PROFILE), DURATION, hammer=hammer), ctrl


def _differences(bag, ref, period):
    """Max |ROS - in-process| per signal over all samples, matched by stamp."""
    rec = read_bag(bag)
    n = len(ref.t)
    out = {}
    for name in ("actuator_position", "motor_current", "load_force", "pendulum_position",
                 "motor_voltage", "position_command", "current_command", "hammer_force"):
        ros = rec.on_grid(name, period, n)
        assert not np.isnan(ros).any(), \
            f"{name}: {int(np.isnan(ros).sum())} of {n} samples missing from the bag"
        out[name] = float(np.max(np.abs(ros - ref.signals[name])))
    return out, rec


def _run(ros_env, params_file=PARAMS_FILE, **kwargs):
    bag = ros_env.tmp / "bag"
    run = LockstepRun(params_file, DURATION, bag=bag, group=ros_env.group,
                      work_dir=ros_env.tmp / "run", timeout=100, **kwargs)
    return run


@pytest.mark.slow
def test_lockstep_matches_in_process(ros_env):
    ref, ctrl = _reference()
    run = _run(ros_env, profile=PROFILE).start()
    result = run.wait()
    assert result.plant_stats["samples"] == len(ref.t)
    diffs, rec = _differences(result.bag, ref, ctrl.period)
    assert diffs["actuator_position"] < TOL_X1, diffs
    assert diffs["motor_current"] < TOL_I, diffs
    assert diffs["motor_voltage"] < 1e-6, diffs
    assert diffs["load_force"] < 1e-3, diffs
    # the run did something: the actuator followed the step and the sine
    assert np.max(ref.signals["actuator_position"]) > 0.003
    assert rec.description["profile"] == PROFILE
    assert rec.signals["controller_mode"][1][0] == "position"
    assert rec.info["missing_samples"] == {} and rec.info["repeated_stamps"] == {}, rec.info


@pytest.mark.slow
def test_perturbed_plant_fails_the_comparison(ros_env):
    """spring_rate * 1.05 in the params file: the same comparison must fail (it has teeth)."""
    sections = load_params_file(str(PARAMS_FILE))
    sections[PLANT_SECTION]["spring_rate"] *= 1.05
    perturbed = ros_env.tmp / "perturbed.yaml"
    write_params_file(str(perturbed), sections)
    ref, ctrl = _reference()
    result = _run(ros_env, params_file=perturbed, profile=PROFILE).start().wait()
    diffs, _ = _differences(result.bag, ref, ctrl.period)
    assert diffs["actuator_position"] > 100 * TOL_X1, diffs
    assert diffs["motor_current"] > 100 * TOL_I, diffs
    # ... and it is the perturbation, reproduced exactly
    plant, _ = _params(perturbed)
    ref_p = simulate(plant, ctrl, Profile.from_spec(PROFILE), DURATION)
    diffs_p, _ = _differences(result.bag, ref_p, ctrl.period)
    assert diffs_p["actuator_position"] < TOL_X1, diffs_p


@pytest.mark.slow
def test_stray_voltages_and_topic_inputs_do_not_change_the_result(ros_env):
    """Profile and hammer blow sent over their topics; during the run the test publishes
    duplicates of the controller's answers (their raw bytes: right stamp, right value) and,
    for every fifth stamp k, a late voltage (k-1, already answered, +500 V) and an off-grid
    one (k + T/2, -500 V). The plant must ignore them all: same result as in-process.

    The test reads only the newest answer (a queue of one), so a loaded machine cannot make
    it fall behind the run: it may see fewer answers, but it always knows how far the plant
    is. The late and off-grid strays are a fixed set, each sent as soon as an answer at or
    after its stamp is seen (several at once after a gap)."""
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    blow = HammerBlow(t=0.3, peak=800.0, duration=2.0e-3)
    ref, ctrl = _reference(hammer=[blow])
    period_ns = int(round(ctrl.period * 1e9))
    n = len(ref.t)
    targets = list(range(5, n, 5))                               # k = 5, 10, ..., 2400
    reliable = dict(history=HistoryPolicy.KEEP_LAST, depth=1000,
                    reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(durability=DurabilityPolicy.TRANSIENT_LOCAL, **dict(reliable, depth=1))
    volatile = QoSProfile(durability=DurabilityPolicy.VOLATILE, **reliable)
    newest = QoSProfile(durability=DurabilityPolicy.VOLATILE, **dict(reliable, depth=1))

    run = _run(ros_env, controller_parameters={"wait_for_profile": True})
    with ros_env.node_context() as t:
        pub_profile = t.node.create_publisher(String, "/tvc/profile", latched)
        pub_hammer = t.node.create_publisher(String, "/tvc/hammer_request", volatile)
        pub_v = t.node.create_publisher(Vector3Stamped, "/tvc/motor_voltage", volatile)
        seen, mine = set(), set()
        pending = list(reversed(targets))
        sent = {"dup": 0, "late": 0, "offgrid": 0}

        def send(stamp_ns, volts):
            m = Vector3Stamped()
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
            m.vector.x = volts
            pub_v.publish(m)
            mine.add(stamp_ns)

        def on_answer(raw):
            stamp = stamp_ns(raw)
            if stamp in mine or stamp in seen:
                return                      # our own strays, or a re-sent answer
            seen.add(stamp)
            pub_v.publish(raw)              # duplicate: the answer's own bytes
            sent["dup"] += 1
            while pending and pending[-1] * period_ns <= stamp:
                k = pending.pop()
                # the controller answered k (or later), so the plant already took k-1's
                send((k - 1) * period_ns, 500.0)
                sent["late"] += 1
                send(k * period_ns + period_ns // 2, -500.0)
                sent["offgrid"] += 1

        t.node.create_subscription(Vector3Stamped, "/tvc/motor_voltage", on_answer, newest,
                                   raw=True)
        run.start()
        deadline = time.monotonic() + 60
        # matched by the plant (hammer) / controller (profile) and the recorder (both)
        while pub_hammer.get_subscription_count() < 2 or pub_profile.get_subscription_count() < 2:
            assert time.monotonic() < deadline, "plant/controller/recorder never subscribed"
            t.spin_for(0.05)
        pub_hammer.publish(String(data=json.dumps({"peak": blow.peak, "duration": blow.duration,
                                                   "t": blow.t})))
        assert pub_hammer.wait_for_all_acked(Duration(seconds=10))
        pub_profile.publish(String(data=json.dumps(PROFILE)))
        while run.group.running("plant"):
            assert time.monotonic() < deadline + 40, "lockstep run hung"
            t.spin_for(0.05)
        result = run.wait()
    # every late and off-grid stray up to 90 % of the run went out while the plant ran, and
    # duplicates of at least one answer in twenty, in every quarter of the run
    dup_k = np.array(sorted(seen)) // period_ns
    assert not pending or pending[-1] > 0.9 * n, (sent, pending[-1])
    assert sent["dup"] >= n // 20, sent
    assert np.histogram(dup_k, bins=4, range=(0, n))[0].min() > 0, dup_k
    assert result.plant_stats["ignored_voltages"] >= sent["late"] + sent["offgrid"]
    diffs, rec = _differences(result.bag, ref, ctrl.period)
    assert diffs["actuator_position"] < TOL_X1, diffs
    assert diffs["motor_current"] < TOL_I, diffs
    assert diffs["hammer_force"] < 1e-9, diffs
    assert np.max(rec.signals["hammer_force"][1]) > 0.9 * blow.peak
    assert "/tvc/profile" in rec.events and "/tvc/hammer_request" in rec.events


def _sensor_bytes(stamp_ns, x1, current):
    """Serialized resolver and motor-current samples, as the plant sends them."""
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    js = JointState(name=["actuator"], position=[x1], velocity=[0.0])
    js.header.stamp.sec, js.header.stamp.nanosec = sec, nsec
    cur = Vector3Stamped()
    cur.header.stamp.sec, cur.header.stamp.nanosec = sec, nsec
    cur.vector.x = current
    return serialize_message(js), serialize_message(cur)


def test_repeated_sample_gets_the_cached_answer(ros_env):
    """The test plays the plant: a sample re-sent for an answered stamp gets the same
    voltage back even with different values (not recomputed); the next stamp is answered
    afresh; a stamp that skips a period is answered with 0 V and a fault."""
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    _, ctrl = _params()
    period_ns = int(round(ctrl.period * 1e9))
    ros_env.group.start("controller", "tvc_controller", "controller_node",
                        ["--params-file", str(PARAMS_FILE)])
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    answers, states = [], []
    with ros_env.node_context() as t:
        pub_x1 = t.node.create_publisher(JointState, "/tvc/resolver", qos)
        pub_i = t.node.create_publisher(Vector3Stamped, "/tvc/motor_current", qos)
        sub = t.node.create_subscription(
            Vector3Stamped, "/tvc/motor_voltage",
            lambda m: answers.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                                      m.vector.x)), qos)
        t.node.create_subscription(String, "/tvc/controller_state",
                                   lambda m: states.append(json.loads(m.data)), qos)
        deadline = time.monotonic() + 30
        while pub_x1.get_subscription_count() < 1 or pub_i.get_subscription_count() < 1 or \
                sub.get_publisher_count() < 1:
            assert time.monotonic() < deadline, "controller never subscribed"
            t.spin_for(0.05)

        def sample(stamp, x1, current, expect):
            b_x1, b_i = _sensor_bytes(stamp, x1, current)
            pub_x1.publish(b_x1)
            pub_i.publish(b_i)
            end = time.monotonic() + 10
            while len(answers) < expect:
                assert time.monotonic() < end, f"no answer for stamp {stamp}"
                t.spin_for(0.02)

        sample(0, 0.001, 2.0, 1)
        sample(0, -0.004, -7.0, 2)          # re-sent with other values: cached answer
        sample(period_ns, 0.001, 2.0, 3)    # next sample: computed
        sample(3 * period_ns, 0.001, 2.0, 4)   # skips two periods: refused
        t.spin_for(0.3)
    ref = Controller(ctrl)
    v0 = ref.step(ControllerInputs(0.001, 2.0), Setpoint(Mode.POSITION, 0.0)).voltage
    v1 = ref.step(ControllerInputs(0.001, 2.0), Setpoint(Mode.POSITION, 0.0)).voltage
    recomputed = Controller(ctrl).step(ControllerInputs(-0.004, -7.0),
                                       Setpoint(Mode.POSITION, 0.0)).voltage
    assert answers[0] == (0, v0)
    assert answers[1] == (0, v0) and recomputed != v0
    assert answers[2] == (period_ns, v1)
    assert answers[3] == (3 * period_ns, 0.0)
    assert any("periods differ" in s["fault"] for s in states), states


def _start_alone(ros_env, label, package, exe, params_file):
    args = ["--params-file", str(params_file)]
    if label == "plant":
        args += ["-p", "start_timeout:=5.0"]
    ros_env.group.start(label, package, exe, args)
    rc = ros_env.group.wait(label, 30)
    return rc, ros_env.group.stderr(label), ros_env.group.stdout(label)


@pytest.mark.parametrize("section, name, value, needle", [
    (PLANT_SECTION, "m1", -1.0, "m1"),
    (PLANT_SECTION, "spring_rat", 1.0, "unknown parameter(s) spring_rat"),
    (CONTROLLER_SECTION, "kp", 1.0, "unknown parameter(s) kp"),
])
def test_bad_params_file_exits_2_with_one_line(ros_env, section, name, value, needle):
    sections = load_params_file(str(PARAMS_FILE))
    sections[section][name] = value
    bad = ros_env.tmp / "bad.yaml"
    write_params_file(str(bad), sections)
    label, package, exe = (("plant", "tvc_plant_sim", "plant_node") if section == PLANT_SECTION
                           else ("controller", "tvc_controller", "controller_node"))
    rc, err, out = _start_alone(ros_env, label, package, exe, bad)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2
    assert len(lines) == 1, err
    assert needle in lines[0]
    assert "Traceback" not in err + out


def test_sigint_while_waiting_flushes_writes_stats_and_exits_0(ros_env):
    """A plant whose controller never comes, stopped with SIGINT: exit 0, the statistics
    written (not completed), no traceback."""
    stats = ros_env.tmp / "stats.json"
    ros_env.group.start("plant", "tvc_plant_sim", "plant_node",
                        ["--params-file", str(PARAMS_FILE), "-p", f"stats_file:={stats}"])
    deadline = time.monotonic() + 30
    while "waiting for the controller" not in ros_env.group.stderr("plant"):
        assert ros_env.group.running("plant") and time.monotonic() < deadline, \
            ros_env.group.stderr("plant")
        time.sleep(0.05)
    assert ros_env.group.stop("plant", grace=10.0) == 0
    err = ros_env.group.stderr("plant")
    assert "all messages acknowledged" in err and "Traceback" not in err, err
    written = json.loads(stats.read_text(encoding="utf-8"))
    assert written["completed"] is False and written["samples"] == 0


def test_missing_gains_exit_nonzero_with_one_line(ros_env):
    sections = load_params_file(str(PARAMS_FILE))
    only_plant = ros_env.tmp / "plant_only.yaml"
    write_params_file(str(only_plant), {PLANT_SECTION: sections[PLANT_SECTION]})
    rc, err, out = _start_alone(ros_env, "controller", "tvc_controller", "controller_node",
                                only_plant)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc != 0
    assert len(lines) == 1, err
    assert "k_p" in lines[0]
    assert "Traceback" not in err + out


@pytest.mark.slow
def test_composed_plant_and_controller_match_in_process(ros_env):
    """Both nodes in one process on one executor (tvc_estimator.ros.composed), recorder apart."""
    ref, ctrl = _reference()
    result = _run(ros_env, profile=PROFILE, composed=True).start().wait()
    assert result.plant_stats["samples"] == len(ref.t)
    diffs, _ = _differences(result.bag, ref, ctrl.period)
    assert diffs["actuator_position"] < TOL_X1, diffs
    assert diffs["motor_current"] < TOL_I, diffs


@pytest.mark.slow
def test_rig_config_rebuilds_the_plant(ros_env):
    """/tvc/rig_config before the first step (the controller waits for its profile):
    detached pendulum with twice its damping, state kept; the run then equals an in-process
    run of that rig. A bad rig_config is refused and changes nothing."""
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    plant, ctrl = _params()
    changed = plant.with_(attachment="detached", b2=2 * plant.b2)
    ref = simulate(changed, ctrl, Profile.from_spec(PROFILE), DURATION)
    qos = dict(history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
    run = _run(ros_env, controller_parameters={"wait_for_profile": True})
    with ros_env.node_context() as t:
        pub_rig = t.node.create_publisher(String, "/tvc/rig_config", QoSProfile(
            depth=100, durability=DurabilityPolicy.VOLATILE, **qos))
        pub_profile = t.node.create_publisher(String, "/tvc/profile", QoSProfile(
            depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, **qos))
        run.start()
        deadline = time.monotonic() + 60
        while pub_rig.get_subscription_count() < 2 or pub_profile.get_subscription_count() < 2:
            assert time.monotonic() < deadline, "plant/controller/recorder never subscribed"
            t.spin_for(0.05)
        pub_rig.publish(String(data=json.dumps({"m1": -5.0})))              # refused
        pub_rig.publish(String(data=json.dumps({"attachment": "detached", "b2": 2 * plant.b2})))
        assert pub_rig.wait_for_all_acked(Duration(seconds=10))
        pub_profile.publish(String(data=json.dumps(PROFILE)))
        result = run.wait()
    diffs, rec = _differences(result.bag, ref, ctrl.period)
    assert diffs["actuator_position"] < TOL_X1, diffs
    assert diffs["pendulum_position"] < TOL_X1, diffs
    assert np.max(np.abs(rec.signals["load_force"][1])) == 0.0      # nothing transmitted
    plant_log = result.logs["plant"]
    assert "rig_config refused" in plant_log and "m1" in plant_log
    assert "rig rebuilt" in plant_log and "state kept" in plant_log
