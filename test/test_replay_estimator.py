"""Replay and the estimator node: a bag analysed directly and the same bag replayed (as a
separate process) into the estimator node (another process) give the same numbers.

The bag is recorded live first (plant + controller + recorder processes, lockstep) with the
braced-spring protocol shortened to 0.5 s. Direct path: ``campaign.analyse_run(Run(bag,
reader.load_recording(bag)), model)``. ROS path: ``estimator_node`` started, then
``replay BAG``; its JSON results must equal the direct ones exactly (JSON keeps floats to
the bit), every estimate, interval, flag and detail.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rosbags.rosbag2 import Reader

from tvc_common import contract
from tvc_common.params_file import (
    CONTROLLER_SECTION,
    PLANT_SECTION,
    load_params_file,
    write_params_file,
)
from tvc_estimator.experiments import protocols
from tvc_estimator.experiments.campaign import Run, analyse_run
from tvc_estimator.experiments.result import to_jsonable
from tvc_estimator.recording.bag import read_bag, recording_from_messages, write_bag
from tvc_estimator.recording.reader import load_recording, trace_from_recording
from tvc_estimator.ros.estimator_node import EstimatorNode
from tvc_estimator.ros.processes import resolve_executable
from tvc_estimator.ros.recorder_node import RecorderNode
from tvc_estimator.ros.replay_node import ReplayNode
from tvc_estimator.ros.runner import LockstepRun
from tvc_plant_sim.parameters import PlantParameters

from conftest import PARAMS_FILE

PKG = "tvc_estimator"
PERIOD = 2.5e-4


@pytest.fixture
def up_to_date(ros_workspace):
    """The executables must run what is in src/: conftest's ros_workspace fails otherwise
    (processes.stale_install_files checks every installed module of the packages)."""


def _model() -> PlantParameters:
    return PlantParameters.from_mapping(load_params_file(str(PARAMS_FILE))[PLANT_SECTION],
                                        where=str(PARAMS_FILE))


def _protocol(duration=0.5):
    return dataclasses.replace(protocols.spring_braced_protocol(), duration=duration)


def _record(ros_env, name="bag", duration=0.5):
    """A live lockstep run of the shortened protocol, recorded in the test's domain."""
    proto = _protocol(duration)
    sections = load_params_file(str(PARAMS_FILE))
    plant = PlantParameters.from_mapping(sections[PLANT_SECTION]).with_(**proto.rig)
    params = ros_env.tmp / f"{name}_model.yaml"
    write_params_file(str(params), {PLANT_SECTION: plant.to_mapping(),
                                    CONTROLLER_SECTION: sections[CONTROLLER_SECTION]})
    bag = ros_env.tmp / name
    run = LockstepRun(params, proto.duration, profile=proto.profile, bag=bag,
                      description=proto.describe(), group=ros_env.group,
                      work_dir=ros_env.tmp / f"{name}_run", timeout=50)
    run.start().wait()
    return str(bag)


def _start_estimator(ros_env, label, output, **params):
    args = ["-p", f"output:={output}", "-p", f"params_file:={PARAMS_FILE}",
            "-p", "idle_timeout:=2.0", "-p", "start_timeout:=40.0"]
    for k, v in params.items():
        args += ["-p", f"{k}:={v}"]
    ros_env.group.start(label, PKG, "estimator_node", args)


def _replay(ros_env, label, bag, *ros_args):
    exe = resolve_executable(PKG, "replay", ros_env.env)
    ros_env.group.start_command(label, [exe, bag, "--ros-args", *ros_args])


def _wait_ok(ros_env, label, timeout=40):
    rc = ros_env.group.wait(label, timeout)
    err = ros_env.group.stderr(label)
    assert rc == 0, f"{label} exited {rc}: {err[-2000:]}"
    assert "Traceback" not in err, err
    return err


def _lines(text):
    return [ln for ln in text.splitlines() if ln.strip()]


# ------------------------------------------------------------------------------------------
# Without ROS: the node's in-memory Recording is read_bag's
# ------------------------------------------------------------------------------------------


def test_recording_from_messages_equals_read_bag(tmp_path):
    """Every message of a bag, fed in bag order to recording_from_messages, gives what
    read_bag gives: same signals bit for bit, stamps, description, controller state."""
    n = 300
    t = np.arange(n) * PERIOD
    rng = np.random.default_rng(3)
    samples = {"t": t, **{name: rng.standard_normal(n) for name in contract.DEFAULT_MAPPING}}
    samples["load_force"][7] = np.nan
    samples["controller_mode"] = np.array(["position"] * 150 + ["current"] * 150)
    samples["dff_enabled"] = np.array([False] * 200 + [True] * 100)
    desc = {"experiment": "spring_braced", "profile": {"kind": "hold"}, "x": 0.1}
    bag = tmp_path / "bag"
    write_bag(bag, samples, desc)
    with Reader(bag) as reader:
        msgs = [(c.topic, c.msgtype, ts, bytes(raw)) for c, ts, raw in reader.messages()]
    # a re-sent sample (duplicate) must be kept once, as read_bag does
    msgs.insert(50, next(m for m in msgs if m[0] == "/tvc/resolver"))
    direct = read_bag(bag)
    mem = recording_from_messages(msgs, path=str(bag))
    assert mem.description == direct.description == desc
    assert set(mem.signals) == set(direct.signals)
    for name, (tt, vv) in direct.signals.items():
        np.testing.assert_array_equal(mem.signals[name][0], tt)
        np.testing.assert_array_equal(mem.signals[name][1], vv)
        np.testing.assert_array_equal(mem.stamps_ns[name], direct.stamps_ns[name])
    a, b = trace_from_recording(mem), trace_from_recording(direct)
    np.testing.assert_array_equal(a.t, b.t)
    for name in b.signals:
        np.testing.assert_array_equal(a.signals[name], b.signals[name])


# ------------------------------------------------------------------------------------------
# Over ROS: replay -> estimator node == direct analysis of the bag
# ------------------------------------------------------------------------------------------


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(60)
def test_replayed_bag_gives_the_direct_analysis_numbers(ros_env, up_to_date):
    bag = _record(ros_env)
    model = _model()
    direct_trace = load_recording(bag)
    direct = analyse_run(Run(bag, direct_trace), model)
    assert direct.ok, direct.message
    out = ros_env.tmp / "estimate.json"
    _start_estimator(ros_env, "estimator", out)
    _replay(ros_env, "replay", bag, "-p", "rate:=0.0", "-p", "wait_for_subscribers:=1")
    _wait_ok(ros_env, "replay")
    _wait_ok(ros_env, "estimator")
    result = json.loads(out.read_text())
    assert result["ok"] is True and result["error"] is None
    assert result["experiment"] == "spring_braced"
    assert result["ended"].startswith("idle")
    assert result["samples"] == len(direct_trace.t) == 2001
    assert result["description"] == read_bag(bag).description
    # the same numbers, to the bit: every estimate, interval, flag, detail
    node = result["results"]["spring_braced"]
    assert node == to_jsonable(direct)
    k_node, k_direct = node["estimates"]["k"]["value"], direct.estimates["k"].value
    assert k_node == k_direct, (k_node, k_direct)
    print(f"\nk direct {k_direct!r} N/m, via replay + estimator_node {k_node!r} N/m; "
          f"std {direct.estimates['k'].std!r} / {node['estimates']['k']['std']!r}")
    # one log line with the result
    info = [ln for ln in _lines(ros_env.group.stderr("estimator")) if "spring_braced" in ln]
    assert len(info) == 1 and "k = " in info[0], info


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(60)
def test_paced_replay_and_duration_limit(ros_env, up_to_date):
    """rate 0.5 (sim s per wall s): the samples arrive over >= 0.3 / 0.5 wall s; duration
    0.3 takes the first 0.3 sim s only, and its numbers equal the direct analysis of the
    bag's first 0.3 s."""
    bag = _record(ros_env, "bag_paced")
    model = _model()
    rec = read_bag(bag)
    limit_ns = int(round(0.3e9))
    for name in list(rec.signals):
        keep = rec.stamps_ns[name] <= limit_ns
        rec.stamps_ns[name] = rec.stamps_ns[name][keep]
        rec.signals[name] = (rec.signals[name][0][keep], rec.signals[name][1][keep])
    direct = analyse_run(Run(bag, trace_from_recording(rec)), model)
    out = ros_env.tmp / "paced.json"
    _start_estimator(ros_env, "estimator", out, duration=0.3)
    _replay(ros_env, "replay", bag, "-p", "rate:=0.5")
    _wait_ok(ros_env, "replay")
    _wait_ok(ros_env, "estimator")
    result = json.loads(out.read_text())
    assert result["ended"] == "duration 0.3 s", result["ended"]
    assert result["samples"] == 1201
    assert result["t_last"] == pytest.approx(0.3, abs=1e-12)
    assert result["wall_s"] >= 0.95 * 0.3 / 0.5, result["wall_s"]
    assert result["results"]["spring_braced"] == to_jsonable(direct)


# ------------------------------------------------------------------------------------------
# Parameters changed at run time are checked as at start; the bag's and output's are fixed
# ------------------------------------------------------------------------------------------


@pytest.mark.ros
def test_parameters_set_at_run_time_are_checked(ros_env):
    cases = [  # node, parameter, refused value and why, accepted value and where it shows
        (RecorderNode, "idle_timeout", 0.0, "idle_timeout > 0", 1.5, "idle_timeout"),
        (RecorderNode, "duration", -1.0, "duration must be >= 0", 2.0, "duration"),
        (EstimatorNode, "start_timeout", -1.0, "start_timeout must be >= 0", 4.0,
         "start_timeout"),
        (EstimatorNode, "experiment", "nope", "not one of", "spring_braced", "experiment"),
        (ReplayNode, "ack_timeout", 0.0, "ack_timeout > 0", 7.0, "ack_timeout"),
    ]
    with ros_env.node_context() as ctx:
        for cls, name, bad, why, good, attribute in cases:
            node = cls(context=ctx.context)
            try:
                refused = node.set_parameters([Parameter(name, value=bad)])[0]
                assert not refused.successful and why in refused.reason, (name, refused)
                assert node.get_parameter(name).value != bad
                accepted = node.set_parameters([Parameter(name, value=good)])[0]
                assert accepted.successful, (name, accepted.reason)
                assert getattr(node, attribute) == good
                fixed = {RecorderNode: "output", EstimatorNode: "output", ReplayNode: "bag"}[cls]
                assert not node.set_parameters([Parameter(fixed, value="x")])[0].successful
            finally:
                node.destroy_node()


@pytest.mark.ros
def test_recorder_writes_under_bags_of_the_current_directory_by_default(ros_env, up_to_date):
    """No ``output``: the bag is ``bags/tvc_<wall time>`` under the recorder's current
    directory; stopped by SIGINT, it is closed (metadata written) and exits 0."""
    work = ros_env.tmp / "cwd"
    work.mkdir()
    exe = resolve_executable(PKG, "recorder", ros_env.env)
    ros_env.group.start_command("recorder", ["env", "-C", str(work), exe])
    deadline = time.monotonic() + 30
    while not list(work.glob("bags/tvc_*")) and time.monotonic() < deadline:
        assert ros_env.group.running("recorder"), ros_env.group.stderr("recorder")
        time.sleep(0.05)
    assert ros_env.group.stop("recorder") == 0, ros_env.group.stderr("recorder")
    bags = list(work.glob("bags/tvc_*"))
    assert len(bags) == 1 and (bags[0] / "metadata.yaml").exists(), bags
    counts = read_bag(bags[0]).info["counts"]
    assert set(counts) == set(contract.TOPICS) and sum(counts.values()) == 0, counts


# ------------------------------------------------------------------------------------------
# Bad input: one line, non-zero, no traceback; --help with an example
# ------------------------------------------------------------------------------------------


@pytest.mark.ros
@pytest.mark.slow
def test_help_and_bad_input_give_one_line(ros_env, up_to_date, tmp_path):
    killed = tmp_path / "killed"
    killed.mkdir()
    (killed / "killed.mcap").write_bytes(b"\x89MCAP0\r\n")
    cases = {
        "replay_help": ("replay", ["--help"], 0, "example"),
        "estimator_help": ("estimator_node", ["-h"], 0, "example"),
        "replay_no_bag": ("replay", [str(tmp_path / "nope")], 2, "no such file"),
        "replay_killed": ("replay", [str(killed)], 2, "tvc-bag-recover"),
        "replay_rate": ("replay", [str(killed), "--ros-args", "-p", "rate:=-1.0"], 2, "rate"),
        "replay_option": ("replay", ["--fast"], 2, "unknown option"),
        "estimator_duration": ("estimator_node", ["--ros-args", "-p", "duration:=-1.0"], 2,
                               "duration"),
        "estimator_params": ("estimator_node", ["--ros-args", "-p",
                                                f"params_file:={tmp_path / 'none.yaml'}"], 2,
                             "params_file"),
        "estimator_arg": ("estimator_node", ["out.json"], 2, "unexpected argument"),
        "estimator_nothing": ("estimator_node", ["--ros-args", "-p", "start_timeout:=0.5",
                                                 "-p", f"output:={tmp_path / 'x.json'}"], 1,
                              "no sample"),
    }
    for label, (exe, args, _, _) in cases.items():
        ros_env.group.start_command(label, [resolve_executable(PKG, exe, ros_env.env), *args])
    for label, (exe, args, code, needle) in cases.items():
        rc = ros_env.group.wait(label, 40)
        out, err = ros_env.group.stdout(label), ros_env.group.stderr(label)
        assert "Traceback" not in out + err, (label, err)
        assert rc == code, (label, rc, out, err)
        if code == 0:
            assert needle in out and "usage" in out, (label, out)
        else:
            # one line saying what is wrong (a node that started may have logged INFO before)
            problems = [ln for ln in _lines(err) if "[INFO]" not in ln]
            assert len(problems) == 1, (label, err)
            assert needle in problems[0], (label, err)
    assert not (tmp_path / "x.json").exists()
