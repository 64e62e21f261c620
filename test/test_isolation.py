"""Issue 12, item 3: isolation and security defaults.

* ``scripts/env.sh`` and every documented command that starts nodes by hand use localhost-only
  discovery and domain 42, which the runner never leases;
* the nodes as managed (lifecycle) nodes: configure, activate, deactivate to 0 V, cleanup,
  shutdown, driven over their lifecycle services from this process;
* SROS2: the Fast DDS in the Jazzy wheels has no security plugins; a node asked to enable
  security says so in one line and exits 2 (when a wheel brings them, this test fails and
  the README's SROS2 paragraph is to be redone).

The runner's domain check (foreign participants, two rigs on one domain) is in
``test_faults.py``.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
from pathlib import Path

import pytest

from tvc_common.cdr import decode_first_vector, stamp_ns
from tvc_common.errors import RunError
from tvc_estimator.ros.domain import INTERACTIVE_DOMAIN_ID, allocate_domain_id, domain_ports
from tvc_estimator.ros.processes import flock_holders, resolve_executable

from conftest import PARAMS_FILE, ROOT


# ------------------------------------------------------------------ the defaults (pure)
def test_env_sh_sets_localhost_discovery_and_the_reserved_domain():
    """Sourcing scripts/env.sh gives LOCALHOST discovery, domain 42, no ROS_LOCALHOST_ONLY;
    TVC_DOMAIN_ID picks another."""
    def sourced(extra):
        out = subprocess.run(
            ["bash", "-c", "source scripts/env.sh && echo \"$ROS_DOMAIN_ID "
             "$ROS_AUTOMATIC_DISCOVERY_RANGE ${ROS_LOCALHOST_ONLY-unset}\""],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
            env={**os.environ, "ROS_LOCALHOST_ONLY": "1", "ROS_DOMAIN_ID": "0", **extra})
        assert out.returncode == 0, out.stderr
        return out.stdout.split()
    assert sourced({}) == [str(INTERACTIVE_DOMAIN_ID), "LOCALHOST", "unset"]
    assert sourced({"TVC_DOMAIN_ID": "77"}) == ["77", "LOCALHOST", "unset"]


def test_leases_never_hand_out_the_interactive_domain(tmp_path):
    """All 101 ids leased at once: 100 leases, 42 never among them, then one line."""
    leases = []
    try:
        with pytest.raises(RunError, match="no free ROS_DOMAIN_ID"):
            while True:
                leases.append(allocate_domain_id(lock_dir=str(tmp_path)))
        ids = sorted(lease.domain_id for lease in leases)
        assert ids == [d for d in range(1, 102) if d != INTERACTIVE_DOMAIN_ID]
    finally:
        for lease in leases:
            lease.release()


def test_lock_holders_and_domain_ports_are_read_right():
    """/proc/locks lines -> pids per inode (flock only; a waiter's "->" line is not a
    holder); a domain's RTPS ports (7400 + 250 d ...)."""
    text = ("1: POSIX  ADVISORY  WRITE 99 00:1c:5 0 EOF\n"
            "2: FLOCK  ADVISORY  WRITE 10614 00:1c:126823 0 EOF\n"
            "2: -> FLOCK  ADVISORY  WRITE 10700 00:1c:126823 0 EOF\n"
            "3: FLOCK  ADVISORY  READ 12 fd:01:7 0 EOF\n")
    assert flock_holders(text) == {126823: [10614], 7: [12]}
    assert domain_ports(0) == range(7400, 7650)
    assert domain_ports(97).start == 31650 and 31661 in domain_ports(97)


def _sh_blocks(path: Path):
    text = path.read_text(encoding="utf-8")
    return re.findall(r"```sh\n(.*?)```", text, flags=re.S)


def test_every_documented_node_command_is_isolated():
    """Each shell block in README.md and docs/ that starts a node (``ros2 run``, an
    ``install/.../lib/`` executable, ``$L/...``) sources scripts/env.sh or exports LOCALHOST
    discovery and domain 42 first."""
    starts = re.compile(r"^\s*(ros2 run |\$L/|install/\w+/lib/)", re.M)
    isolated = re.compile(r"source scripts/env\.sh|export ROS_DOMAIN_ID=42 "
                          r"ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST")
    checked = 0
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for block in _sh_blocks(path):
            m = starts.search(block)
            if m is None:
                continue
            checked += 1
            head = block[:m.start()]
            assert isolated.search(head), f"{path.name}: a node is started without the " \
                f"isolation defaults:\n{block}"
    assert checked >= 3


# ------------------------------------------------------------------ lifecycle
def _change_state(t, node_name, transition_id, timeout=20.0):
    from lifecycle_msgs.srv import ChangeState
    client = t.node.create_client(ChangeState, f"/{node_name}/change_state")
    end = time.monotonic() + timeout
    while not client.service_is_ready():
        assert time.monotonic() < end, f"/{node_name}/change_state never came up"
        t.spin_for(0.05)
    req = ChangeState.Request()
    req.transition.id = transition_id
    future = client.call_async(req)
    while not future.done():
        assert time.monotonic() < end, f"{node_name}: transition {transition_id} unanswered"
        t.spin_for(0.02)
    t.node.destroy_client(client)
    return future.result().success


def _state(t, node_name, timeout=20.0):
    from lifecycle_msgs.srv import GetState
    client = t.node.create_client(GetState, f"/{node_name}/get_state")
    end = time.monotonic() + timeout
    while not client.service_is_ready():
        assert time.monotonic() < end
        t.spin_for(0.05)
    future = client.call_async(GetState.Request())
    while not future.done():
        assert time.monotonic() < end
        t.spin_for(0.02)
    t.node.destroy_client(client)
    return future.result().current_state.label


@pytest.mark.ros
def test_lifecycle_nodes_configure_activate_deactivate_to_zero_volts(ros_env):
    """plant_node and controller_node with --lifecycle: nothing is published until both are
    configured and activated; then the run steps; the controller's deactivate answers the
    pending sample with 0 V and answers nothing more (the plant holds, re-sending its sample);
    the plant's deactivate writes its statistics (run not completed); shutdown: both exit 0.
    Without the flag the nodes start as before (every other ROS test)."""
    from geometry_msgs.msg import Vector3Stamped
    from lifecycle_msgs.msg import Transition
    from sensor_msgs.msg import JointState
    from test_ros_limits import _qos, _wait

    stats = ros_env.tmp / "plant_stats.json"
    profile = json.dumps({"kind": "step", "mode": "position", "amplitude": 0.005,
                          "t_start": 0.0})
    common = ["--params-file", str(PARAMS_FILE)]
    for label, pkg, exe, extra in (
            ("controller", "tvc_controller", "controller_node",
             ["-p", f"profile:={json.dumps(profile)}"]),
            ("plant", "tvc_plant_sim", "plant_node",
             ["-p", f"stats_file:={stats}", "-p", "duration:=0.0", "-p", "resend_timeout:=0.05"])):
        ros_env.group.start_command(label, [resolve_executable(pkg, exe, ros_env.env),
                                            "--lifecycle", "--ros-args", *common, *extra])
    volts, samples = [], []
    with ros_env.node_context() as t:
        t.node.create_subscription(
            Vector3Stamped, "/tvc/motor_voltage",
            lambda raw: volts.append((stamp_ns(raw), decode_first_vector(raw)[1])), _qos(),
            raw=True)
        t.node.create_subscription(JointState, "/tvc/resolver",
                                   lambda raw: samples.append(stamp_ns(raw)), _qos(), raw=True)
        for node in ("tvc_controller", "tvc_plant_sim"):
            assert _state(t, node) == "unconfigured"
            assert _change_state(t, node, Transition.TRANSITION_CONFIGURE)
            assert _state(t, node) == "inactive"
        t.spin_for(0.5)
        assert samples == [] and volts == [], "an inactive node published"
        for node in ("tvc_controller", "tvc_plant_sim"):
            assert _change_state(t, node, Transition.TRANSITION_ACTIVATE)
        _wait(lambda: len(volts) > 200, 60, "the activated nodes never stepped", t)
        assert max(abs(v) for _, v in volts) > 1.0          # it is driving the step
        assert _change_state(t, "tvc_controller", Transition.TRANSITION_DEACTIVATE)
        t.spin_for(1.0)           # what was in flight
        n_volts = len(volts)
        t.spin_for(0.5)
        last_stamp, last_v = volts[-1]
        # the 0 V answer (to the sample pending, else again to the last one answered) is the
        # controller's last word: nothing answered after it
        assert last_v == 0.0, f"the controller's last answer was {last_v} V, not 0"
        assert len(volts) == n_volts
        # the plant, unanswered, re-sends its sample: no step after the 0 V
        assert samples[-1] == samples[-2] and samples[-1] > last_stamp
        assert _change_state(t, "tvc_plant_sim", Transition.TRANSITION_DEACTIVATE)
        assert _state(t, "tvc_plant_sim") == "inactive"
        written = json.loads(stats.read_text())
        # the plant stepped exactly to the sample it is re-sending
        assert written["completed"] is False and written["steps"] == samples[-1] // 250_000
        assert written["resends"] >= 5
        for node in ("tvc_controller", "tvc_plant_sim"):
            assert _change_state(t, node, Transition.TRANSITION_CLEANUP)
            assert _state(t, node) == "unconfigured"
            assert _change_state(t, node, Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
    for label in ("controller", "plant"):
        assert ros_env.group.wait(label, 20) == 0, ros_env.group.stderr(label)
    log = ros_env.group.stderr("controller")
    assert "lifecycle: deactivate -> inactive" in log and "deactivated: 0 V" in log
    print(f"\nlifecycle: {len(set(samples))} samples stepped, last answer 0 V at "
          f"t={last_stamp * 1e-9:.6f} s, then {written['resends']} re-sends unanswered")


# ------------------------------------------------------------------ SROS2
@pytest.mark.ros
def test_security_enabled_is_refused_in_one_line_no_security_plugins(ros_env):
    """ROS_SECURITY_ENABLE=true, Enforce, with a keystore holding the node's enclave: rcl
    finds the enclave and hands it to rmw_fastrtps, whose Fast DDS was built without
    -DSECURITY=ON. The plant says so in one line, exit 2."""
    keystore = ros_env.tmp / "keystore"
    (keystore / "enclaves" / "tvc").mkdir(parents=True)
    env = {**ros_env.env, "ROS_SECURITY_ENABLE": "true", "ROS_SECURITY_STRATEGY": "Enforce",
           "ROS_SECURITY_KEYSTORE": str(keystore)}
    exe = resolve_executable("tvc_plant_sim", "plant_node", env)
    out = subprocess.run([exe, "--ros-args", "--enclave", "/tvc", "--params-file",
                          str(PARAMS_FILE)], env=env, capture_output=True, text=True,
                         timeout=60)
    # rcl's INFO "Found security directory" and rclpy's RuntimeWarning about the node it
    # could not make come first; the node's own word is one line
    err = [ln for ln in out.stderr.splitlines() if "[ERROR]" in ln]
    assert out.returncode == 2, out.stderr
    assert len(err) == 1 and "Traceback" not in out.stderr, out.stderr
    assert "This Fast DDS version doesn't have the security libraries" in err[0], err
    print(f"\nsecurity: {err[0]}")
