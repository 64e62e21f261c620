"""Issue 12, item 5: live faults injected into real lockstep runs (plant, controller and
recorder as processes, conftest's isolated domain), each asserting the safe state, the exit
codes and messages, and that the bag is whole (every sample of the run present, readable).

| fault | here |
| --- | --- |
| controller killed mid-run, then restarted | test_controller_killed_and_restarted |
| controller stopped (SIGSTOP) mid-run, continued | test_stopped_nodes_change_nothing |
| plant stopped (SIGSTOP) mid-run, continued | test_stopped_nodes_change_nothing |
| plant killed mid-run | test_plant_killed_mid_run |
| plant killed mid-run, then restarted | test_plant_killed_and_restarted |
| 10 % of the controller's answers lost (a relay) | test_ten_percent_of_answers_lost |
| two rigs on one domain | test_two_rigs_on_one_domain |
| tvc-estimate --live interrupted (SIGINT, SIGTERM) | test_live_estimate_interrupted |
| rogue voltages, /clock, commands, future stamps, NaN, rogue set_parameters, hammer and |
| rig changes: test_ros_limits.py (not repeated here) | |

The figures each test saw are printed (``pytest -s``); docs/faults.md has them as a table.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_ros_limits import _params, _qos, _wait

from tvc_common.errors import RunError
from tvc_controller.profiles import Profile
from tvc_estimator.model.closed_loop import simulate
from tvc_estimator.recording.bag import read_bag
from tvc_estimator.ros import runner as runner_module
from tvc_estimator.ros.domain import allocate_domain_id, domain_users
from tvc_estimator.ros.runner import NODES, LockstepRun

from conftest import PARAMS_FILE

pytestmark = pytest.mark.ros

PROFILE = {"kind": "sine", "mode": "position", "offset": 0.00254, "amplitude": 0.00127,
           "frequency": 5.0, "t_start": 0.02}
DURATION = 0.25
#: runs with a fault injected at a sim time this process sees on its /clock: long enough
#: that the fault lands mid-run however far this process's view lags the plant on a
#: loaded machine (0.9 sim s, about 2 wall s, after AT)
FAULT_DURATION = 1.0
#: sim s at which the fault is injected
AT = 0.1
PERIOD_NS = 250_000
HARD_STOP = 0.06          # m, paper.yaml
DRIVE_CURRENT_LIMIT = 35.0  # A, paper.yaml


def _reference(duration=DURATION):
    plant, ctrl = _params()
    return simulate(plant, ctrl, Profile.from_spec(PROFILE), duration)


def _run(ros_env, duration=DURATION, **kwargs):
    """A run whose controller waits for the profile on /tvc/profile (:meth:`_Clock.begin`):
    the plant starts as soon as its peers match, which may be before this process hears it."""
    kwargs.setdefault("plant_parameters", {"resend_timeout": 0.05})
    kwargs.setdefault("controller_parameters", {"wait_for_profile": True})
    return LockstepRun(PARAMS_FILE, duration, bag=ros_env.tmp / "bag",
                       group=ros_env.group, work_dir=ros_env.tmp / "run", timeout=90, **kwargs)


class _Clock:
    """The plant's /clock as this process sees it (best effort: it never slows the run)."""

    def __init__(self, t):
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock

        self.t = t
        self.stamps = []
        self.sub = t.node.create_subscription(
            Clock, "/clock", lambda m: self.stamps.append(m.clock.sec * 10**9 + m.clock.nanosec),
            QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))

    def begin(self, run):
        """Start ``run``; once this process hears the plant's /clock and the controller and
        the recorder hear this process's profile, publish it: the run begins."""
        from std_msgs.msg import String

        pub = self.t.node.create_publisher(String, "/tvc/profile", _qos(latched=True, depth=1))
        run.start()
        _wait(lambda: self.sub.get_publisher_count() >= 1 and pub.get_subscription_count() >= 2,
              30, "the run's nodes never matched this process", self.t)
        pub.publish(String(data=json.dumps(PROFILE)))

    def latest(self):
        return self.stamps[-1] if self.stamps else -1

    def wait_for(self, sim_s, seconds=60):
        _wait(lambda: self.latest() >= sim_s * 1e9, seconds, f"/clock never reached {sim_s} s",
              self.t)

    def settle(self, quiet=0.3, limit=15.0):
        """Spin until no new /clock stamp has come for ``quiet`` wall s (what was in flight
        has arrived, however loaded the machine), at most ``limit`` s."""
        end = time.monotonic() + limit
        last, since = self.latest(), time.monotonic()
        while time.monotonic() < end:
            self.t.spin_for(0.05)
            if self.latest() != last:
                last, since = self.latest(), time.monotonic()
            elif time.monotonic() - since >= quiet:
                return

    def advance_during(self, seconds):
        """Sim ns the clock moved during ``seconds`` of wall time."""
        before = self.latest()
        self.t.spin_for(seconds)
        return self.latest() - before


def _signal(run, label, sig):
    # each node is its own process group (ProcessGroup): only that one is signalled
    os.killpg(run.group.pid(label), sig)


#: The controller's command topics published after its voltage: a controller killed
#: between the two publishes leaves its last answer's commands out (one sample each).
COMMAND_TOPICS = ("/tvc/current_command", "/tvc/position_command")
MOTOR_VOLTAGE = "/tvc/motor_voltage"


def _whole_bag(rec, n, killed_controller_at=None):
    """Every sample 0..n-1 of the run is in the bag, once per stamp, inside the limits.
    ``killed_controller_at``: the first sample the restarted controller answered. The
    answers the killed one had published that had not reached the recorder died with it
    (in flight, as on any rig): its outputs may lack one block of samples just before that
    one, never after it, and the recorder reports the block as missing, not silently."""
    x1 = rec.on_grid("actuator_position", PERIOD_NS * 1e-9, n)
    current = rec.on_grid("motor_current", PERIOD_NS * 1e-9, n)
    volts = rec.on_grid("motor_voltage", PERIOD_NS * 1e-9, n)
    lost = 0
    for name, arr in (("x1", x1), ("I", current), ("V", volts)):
        gone = np.flatnonzero(np.isnan(arr))
        if name == "V" and killed_controller_at is not None and gone.size:
            block = np.arange(killed_controller_at - gone.size, killed_controller_at)
            assert np.array_equal(gone, block), (gone, killed_controller_at)
            lost = gone.size
            continue
        assert not gone.size, (f"{name}: {gone.size} samples missing, k = {gone[0]}.."
                               f"{gone[-1]}; {rec.info}")
    missing = dict(rec.info["missing_samples"])
    if killed_controller_at is not None:
        # the commands are published after the voltage: one more may be lost
        assert missing.get("/tvc/motor_voltage", 0) == lost, (lost, rec.info)
        missing = {k: v for k, v in missing.items()
                   if not (k in (MOTOR_VOLTAGE, *COMMAND_TOPICS) and v <= lost + 1)}
    assert missing == {}, rec.info
    assert np.max(np.abs(x1)) < HARD_STOP and np.max(np.abs(current)) <= DRIVE_CURRENT_LIMIT
    return lost


def _equal_to_reference(rec, ref, upto=None):
    """max |ROS - in-process| per signal over samples 0..upto-1 (where the bag has them)."""
    n = len(ref.t) if upto is None else upto
    diffs = {}
    for name in ("actuator_position", "motor_current", "motor_voltage"):
        ros = rec.on_grid(name, PERIOD_NS * 1e-9, n)
        have = ~np.isnan(ros)
        diffs[name] = float(np.max(np.abs(ros[have] - ref.signals[name][:n][have]),
                                   initial=0.0))
    return diffs


# ------------------------------------------------------------------ kill, restart
def test_controller_killed_and_restarted(ros_env):
    """SIGKILL to the controller at t = 0.1 s: the plant holds (sim time stands, the sample
    is re-sent, nothing stepped without an answer), then a new controller process with the
    same parameters takes over from the re-sent sample and the run completes. The bag holds
    every sample, identical to the in-process run up to the kill, except the killed
    controller's last answers that were still on their way to the recorder (the plant had
    them; they die with their writer, and the recorder reports them missing); every answer
    of the new one is there (it waits for the recorder, ``wait_for_recorder``). The new
    controller starts from rest (its integrator state is gone), so after it the run is its
    own."""
    ref = _reference(FAULT_DURATION)
    run = _run(ros_env, FAULT_DURATION)
    with ros_env.node_context() as t:
        clock = _Clock(t)
        clock.begin(run)
        clock.wait_for(AT)
        _signal(run, "controller", signal.SIGKILL)
        assert ros_env.group.wait("controller", 10) == -signal.SIGKILL
        clock.settle()             # the samples already in flight
        k_kill = clock.latest() // PERIOD_NS
        moved = clock.advance_during(0.6)
        assert moved <= PERIOD_NS, f"the plant stepped {moved} ns without a controller"
        assert ros_env.group.running("plant")
        ros_env.group.start("controller", *NODES["controller"], run.node_args["controller"])
        result = run.wait()
    assert result.returncodes == {"plant": 0, "controller": 0, "recorder": 0}
    stats = result.plant_stats
    assert stats["completed"] and stats["samples"] == len(ref.t) and stats["resends"] >= 5
    rec = read_bag(result.bag)
    lost = _whole_bag(rec, len(ref.t), killed_controller_at=int(k_kill))
    diffs = _equal_to_reference(rec, ref, upto=int(k_kill))
    # the plant node steps the Python core, the in-process reference the compiled one: the
    # same arithmetic to round-off (test_closed_loop_compiled.py)
    assert max(diffs.values()) < 1e-9, diffs
    print(f"\ncontroller killed at sample {k_kill}: plant moved {moved} ns in 0.6 s, "
          f"{stats['resends']} re-sends, run completed ({stats['samples']} samples), "
          f"identical to in-process up to the kill: {diffs}; {lost} answers of the killed "
          "controller lost in flight to the recorder (reported missing)")


def test_stopped_nodes_change_nothing(ros_env):
    """SIGSTOP to the controller at t = 0.1 s for 0.7 s, SIGCONT, then the same to the plant
    at t = 0.15 s: the lockstep waits (no step while either is stopped) and the run completes
    identical to the in-process run."""
    ref = _reference(FAULT_DURATION)
    run = _run(ros_env, FAULT_DURATION)
    moved = {}
    with ros_env.node_context() as t:
        clock = _Clock(t)
        clock.begin(run)
        for label, at in (("controller", AT), ("plant", AT + 0.05)):
            clock.wait_for(at)
            _signal(run, label, signal.SIGSTOP)
            try:
                clock.settle()         # what was in flight
                moved[label] = clock.advance_during(0.5)
            finally:
                _signal(run, label, signal.SIGCONT)
        result = run.wait()
    assert all(m <= PERIOD_NS for m in moved.values()), f"stepped while stopped: {moved}"
    assert result.returncodes == {"plant": 0, "controller": 0, "recorder": 0}
    assert result.plant_stats["completed"]
    rec = read_bag(result.bag)
    _whole_bag(rec, len(ref.t))
    diffs = _equal_to_reference(rec, ref)
    assert max(diffs.values()) < 1e-9, diffs
    print(f"\ncontroller, then plant stopped 0.7 s each: sim ns stepped meanwhile {moved}, "
          f"{result.plant_stats['resends']} re-sends, max |ROS - in-process| {diffs}")


def test_plant_killed_mid_run(ros_env):
    """SIGKILL to the plant at t = 0.1 s: the runner says so in one line (RunError, the
    plant's exit code), stops the controller and the recorder cleanly (exit 0), and the bag
    is readable: every sample from t = 0 to the last one the recorder received, no gap, none
    beyond what the plant had published. (What was still in flight to the recorder dies with
    the plant, as on a rig whose logger loses its source: how much that is depends on load,
    so it is printed, not bounded.)"""
    run = _run(ros_env, FAULT_DURATION)
    with ros_env.node_context() as t:
        clock = _Clock(t)
        clock.begin(run)
        clock.wait_for(AT)
        _signal(run, "plant", signal.SIGKILL)
        k_kill = clock.latest() // PERIOD_NS
        with pytest.raises(RunError) as err:
            run.wait()
    msg = str(err.value)
    assert msg.startswith("plant_node was killed by SIGKILL: ") and "\n" not in msg, msg
    assert ros_env.group.returncode("controller") == 0
    assert ros_env.group.returncode("recorder") == 0, ros_env.group.stderr("recorder")
    rec = read_bag(ros_env.tmp / "bag")
    stamps = rec.signals["actuator_position"][0]
    # the last sample may have been cut mid-publication by the kill: the ones before it
    n = int(round(float(np.max(stamps)) / (PERIOD_NS * 1e-9)))
    assert n >= 1, "nothing of the run was recorded"
    assert n * PERIOD_NS * 1e-9 < FAULT_DURATION, "the kill did not cut the run short"
    _whole_bag(rec, n)
    print(f"\nplant killed when this process's /clock showed sample {k_kill} (it lags the "
          f"plant): {msg}; bag readable, samples 0..{n - 1} all present, no gap")


def test_plant_killed_and_restarted(ros_env):
    """SIGKILL to the plant at t = 0.1 s, then a new plant process with the same parameters
    (the same run id, the same seeded noise): it starts again at t = 0, the controller resets
    on the stamp 0, and the run completes identical to the in-process run; the recorder
    reports the samples it heard twice as repeated stamps (equal values), none missing."""
    ref = _reference(FAULT_DURATION)
    run = _run(ros_env, FAULT_DURATION)
    with ros_env.node_context() as t:
        clock = _Clock(t)
        clock.begin(run)
        clock.wait_for(AT)
        _signal(run, "plant", signal.SIGKILL)
        assert ros_env.group.wait("plant", 10) == -signal.SIGKILL
        t.spin_for(0.3)
        k_kill = clock.latest() // PERIOD_NS
        assert ros_env.group.running("controller") and ros_env.group.running("recorder")
        ros_env.group.start("plant", *NODES["plant"], run.node_args["plant"])
        result = run.wait()
    assert result.returncodes == {"plant": 0, "controller": 0, "recorder": 0}
    assert result.plant_stats["completed"] and result.plant_stats["samples"] == len(ref.t)
    rec = read_bag(result.bag)
    _whole_bag(rec, len(ref.t))
    diffs = _equal_to_reference(rec, ref)
    assert max(diffs.values()) < 1e-9, diffs
    # heard twice: what the recorder got from the first plant before the kill, never the
    # whole run (how much of it per topic depends on when each was last delivered; this
    # process's view of the clock lags it: no tighter bound holds on a loaded machine)
    repeated = rec.info["repeated_stamps"]
    assert repeated and all(0 < v < len(ref.t) - 1 for v in repeated.values()), \
        (repeated, k_kill)
    print(f"\nplant killed at sample {k_kill} and restarted: run completed, max |ROS - "
          f"in-process| {diffs}; repeated stamps {repeated}")


# ------------------------------------------------------------------ message loss
def test_ten_percent_of_answers_lost(ros_env):
    """The controller's voltages go through a relay in this process that drops 10 % of
    them (seeded): each lost answer costs a re-send, never a step, and the run is identical
    to the in-process run."""
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    ref = _reference()
    rng = np.random.default_rng(12)
    # the relay, not the controller, publishes the recorded voltage: the controller's raw
    # topic has no recorder to wait for (the relay's history is transient local instead)
    run = _run(ros_env, plant_parameters={"resend_timeout": 0.02},
               controller_parameters={"wait_for_profile": True, "wait_for_recorder": False},
               ros_args={"controller": ["-r", "/tvc/motor_voltage:=/tvc/motor_voltage_raw"]})
    counts = {"passed": 0, "dropped": 0}
    with ros_env.node_context() as t:
        lockstep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        out = t.node.create_publisher(Vector3Stamped, "/tvc/motor_voltage", lockstep)

        def relay(raw):
            if rng.random() < 0.10:
                counts["dropped"] += 1
                return
            counts["passed"] += 1
            out.publish(raw)

        t.node.create_subscription(Vector3Stamped, "/tvc/motor_voltage_raw", relay, _qos(),
                                   raw=True)
        _Clock(t).begin(run)
        _wait(lambda: not ros_env.group.running("plant"), 80, "the run never ended", t)
        result = run.wait()
    assert result.returncodes == {"plant": 0, "controller": 0, "recorder": 0}
    stats = result.plant_stats
    n = len(ref.t)
    assert stats["completed"] and stats["samples"] == n
    share = counts["dropped"] / (counts["dropped"] + counts["passed"])
    assert 0.07 < share < 0.13, counts
    # each answer dropped was re-sent at the plant's request: one re-send per drop at least
    # (the relay may drop a re-sent answer too)
    assert stats["resends"] >= counts["dropped"] - 1, (stats, counts)
    rec = read_bag(result.bag)
    _whole_bag(rec, n)
    diffs = _equal_to_reference(rec, ref)
    assert max(diffs.values()) < 1e-9, diffs
    print(f"\n10 % loss: {counts['dropped']} of {counts['dropped'] + counts['passed']} answers "
          f"dropped ({share:.3f}), {stats['resends']} re-sends, max |ROS - in-process| {diffs}")


# ------------------------------------------------------------------ the live tool stopped
def _children(pid):
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_live_estimate_interrupted(ros_env, sig):
    """tvc-estimate --live interrupted during its first run (SIGINT, SIGTERM): one line,
    exit 130, no traceback; its processes are gone; the partial bag is closed, readable and
    renamed <bag>.interrupted, so it is never taken for a whole run. (Before: a traceback
    and an unmarked bag on SIGINT; the children went on after a SIGTERM.)"""
    out = ros_env.tmp / "live"
    bag = out / "bags" / "friction_0"
    proc = subprocess.Popen(["tvc-estimate", "--live", "--experiments", "friction", "--out",
                             str(out)], env=ros_env.env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        # the run is under way once the recorder has written a chunk or two of samples
        while sum(f.stat().st_size for f in bag.glob("*.mcap")) < 300_000:
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.1)
        children = _children(proc.pid)
        proc.send_signal(sig)
        t_signal = time.monotonic()
        # the run's processes are stopped together: SIGINT, 3 s, SIGTERM, 3 s, SIGKILL
        stdout, stderr = proc.communicate(timeout=60)
        took = time.monotonic() - t_signal
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert proc.returncode == 130, stderr
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    marked = Path(str(bag) + ".interrupted")
    assert lines[0] == (f"error: interrupted during friction (triangle at 4 mm/s): its "
                        f"partial bag is {marked}; 0 complete bag(s) before it in "
                        f"{out / 'bags'}"), lines
    assert not bag.exists() and marked.is_dir()
    for child in children:
        assert not Path(f"/proc/{child}").exists() or \
            Path(f"/proc/{child}/stat").read_text().split()[2] == "Z", f"{child} left running"
    rec = read_bag(marked)
    stamps = rec.signals["actuator_position"][0]
    assert rec.info["missing_samples"] == {} and len(stamps) > 100
    print(f"\n{signal.Signals(sig).name}: exit after {took:.1f} s: {lines[0]}; "
          f"{len(stamps)} samples (t <= {stamps[-1]:.3f} s) readable")


# ------------------------------------------------------------------ two rigs, one domain
def test_two_rigs_on_one_domain(ros_env, monkeypatch, tmp_path):
    """Rig A started by hand in the test's domain (a plant waiting for its controller, no
    lease). A run told to use that domain stops with one line naming A's plant; a run whose
    leases all fall on it gives up with one line; a run whose first lease does takes another
    and completes there; the rclpy check names A's node; a second plant by hand on the
    domain: one of the two plants refuses (one line, exit 1); A was never stepped."""
    domain = ros_env.domain_id
    stats_a = ros_env.tmp / "rig_a_stats.json"
    ros_env.group.start("rig_a", "tvc_plant_sim", "plant_node",
                        ["--params-file", str(PARAMS_FILE), "-p", f"stats_file:={stats_a}",
                         "-p", "start_timeout:=0.0"])
    deadline = time.monotonic() + 30
    while not domain_users(domain):
        assert time.monotonic() < deadline and ros_env.group.running("rig_a"), \
            ros_env.group.stderr("rig_a")
        time.sleep(0.05)
    pid_a = ros_env.group.pid("rig_a")

    with pytest.raises(RunError) as err:
        LockstepRun(PARAMS_FILE, 0.02, domain_id=domain, work_dir=tmp_path / "b1")
    msg = str(err.value)
    assert "\n" not in msg and f"ROS domain {domain} already has participants" in msg
    assert f"pid {pid_a} (" in msg and "plant_node" in msg, msg

    # the runner's first lease is the occupied domain (held under another lock directory,
    # as a lease by someone who did not lease it would be); the next ones are real leases
    real = allocate_domain_id
    first = [True]

    def lease_occupied_first():
        if first[0]:
            first[0] = False
            return allocate_domain_id(lo=domain, hi=domain, lock_dir=str(tmp_path / "locks"))
        return real()

    tries = iter(range(100))
    monkeypatch.setattr(runner_module, "allocate_domain_id", lambda: allocate_domain_id(
        lo=domain, hi=domain, lock_dir=str(tmp_path / f"locks{next(tries)}")))
    with pytest.raises(RunError) as err_all:
        LockstepRun(PARAMS_FILE, 0.02, work_dir=tmp_path / "b0")
    assert str(err_all.value).startswith(f"ROS domains {domain} (leased) all have participants "
                                         f"that took no lease, e.g. pid {pid_a} (")
    monkeypatch.setattr(runner_module, "allocate_domain_id", lease_occupied_first)
    run = LockstepRun(PARAMS_FILE, 0.02, profile=PROFILE, bag=tmp_path / "bag_b",
                      work_dir=tmp_path / "b2", timeout=60)
    try:
        assert run.domain_id != domain and list(run.skipped_domains) == [domain]
        assert any(f"pid {pid_a} " in u for u in run.skipped_domains[domain])
        run.start()
        result = run.wait()
    finally:
        run.close()
    assert result.plant_stats["completed"] and result.plant_stats["samples"] == 81
    assert read_bag(result.bag).info["missing_samples"] == {}

    check = subprocess.run([sys.executable, "-m", "tvc_estimator.ros.domain_check",
                            "--seconds", "4"], env=ros_env.env, capture_output=True,
                           text=True, timeout=60)
    assert check.returncode == 3, check.stderr
    found = json.loads(check.stdout)
    assert "/tvc_plant_sim" in found["nodes"], found

    # a second plant started by hand on the same domain: whichever of the two waiting plants
    # sees the other's samples' publisher first refuses, one line, exit 1 (a plant already
    # running does not look: the newcomer refuses); the other stays, unstepped
    ros_env.group.start("rig_b", "tvc_plant_sim", "plant_node",
                        ["--params-file", str(PARAMS_FILE), "-p", "start_timeout:=0.0"])
    deadline = time.monotonic() + 30
    while ros_env.group.running("rig_a") and ros_env.group.running("rig_b"):
        assert time.monotonic() < deadline, "neither plant noticed the other"
        time.sleep(0.05)
    refused = "rig_a" if not ros_env.group.running("rig_a") else "rig_b"
    stayed = "rig_b" if refused == "rig_a" else "rig_a"
    assert ros_env.group.wait(refused, 10) == 1, ros_env.group.stderr(refused)
    err_b = [ln for ln in ros_env.group.stderr(refused).splitlines() if "[ERROR]" in ln]
    assert len(err_b) == 1 and "another node publishes /tvc/resolver on ROS domain " \
        f"{domain} (" in err_b[0] and "): two rigs on one domain; give this one its own " \
        "ROS_DOMAIN_ID" in err_b[0], err_b
    # both may have looked at once and refused alike; none was stepped
    code = ros_env.group.stop(stayed, grace=10.0)
    assert code == 0 or (code == 1 and "two rigs on one domain" in
                         ros_env.group.stderr(stayed)), ros_env.group.stderr(stayed)
    written = json.loads(stats_a.read_text())
    assert written["samples"] == 0 and written["completed"] is False
    print(f"\ntwo rigs: {msg}\n  leased run moved from domain {domain} to {result.domain_id} "
          f"and completed; domain_check saw {found['nodes']} in {found['seconds']} s\n  "
          f"a second plant by hand: {refused} said {err_b[0]}")
