"""tvc-bag-recover: a bag whose writer was killed becomes readable up to its last complete
message and is marked incomplete (read_bag: ``info["incomplete"]``); the original is kept
as ``BAG.broken``.

Deterministic cases cut a complete bag's ``.mcap`` at chosen bytes (inside a chunk, right
after one, inside the summary; zstd chunks too). The live case SIGKILLs the recorder of a
lockstep run after ~1 s of sim time, and the recovered samples must equal the in-process
closed loop's, sample for sample, from t = 0 to the last one recovered.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosgraph_msgs.msg import Clock

from tvc_common.contract import DEFAULT_MAPPING
from tvc_common.errors import BagReadError
from tvc_common.params_file import CONTROLLER_SECTION, PLANT_SECTION, load_params_file
from tvc_controller.parameters import ControllerParameters
from tvc_controller.profiles import Profile
from tvc_estimator.model.closed_loop import simulate
from tvc_estimator.recording.bag import read_bag, typestore, write_bag
from tvc_estimator.recording.recover import scan_mcap
from tvc_estimator.ros.processes import repo_root, workspace_env
from tvc_estimator.ros.runner import LockstepRun
from tvc_plant_sim.parameters import PlantParameters

from conftest import PARAMS_FILE

# every test runs the installed tvc-bag-recover (the built workspace), the live one the nodes
pytestmark = pytest.mark.ros

PERIOD = 2.5e-4
N = 4000            # ~3.5 MB: three full 1 MB chunks and a partial one
SCRIPT = Path(__file__).resolve().parents[1] / "src" / "tvc_estimator" / "bin" / \
    "tvc-bag-recover"
PROFILE = {"kind": "sine", "mode": "position", "offset": 0.00254, "amplitude": 0.00127,
           "frequency": 5.0, "t_start": 0.1}


@pytest.fixture
def up_to_date(ros_workspace):
    """The executables must run what is in src/: conftest's ros_workspace fails otherwise
    (processes.stale_install_files checks every installed module of the packages)."""


def _cli(*args, timeout=60):
    """The installed command (falls back to the source script), as a user runs it."""
    root = repo_root()
    installed = root / "install" / "tvc_estimator" / "bin" / "tvc-bag-recover"
    script = installed if installed.exists() else SCRIPT
    p = subprocess.run([sys.executable, str(script), *map(str, args)], env=workspace_env(),
                       capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def _lines(text):
    return [ln for ln in text.splitlines() if ln.strip()]


def _samples(n=N):
    t = np.arange(n) * PERIOD
    rng = np.random.default_rng(7)
    return {"t": t, **{name: rng.standard_normal(n) for name in DEFAULT_MAPPING}}


def _cut_copy(src_mcap: Path, dst: Path, nbytes: int) -> Path:
    """A bag directory ``dst`` holding the first ``nbytes`` of ``src_mcap``, no metadata:
    what a killed writer leaves."""
    dst.mkdir()
    (dst / src_mcap.name).write_bytes(src_mcap.read_bytes()[:nbytes])
    return dst


def _chunk_ends(data: bytes):
    """Byte offsets just after each Chunk record (top-level scan of a complete file)."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        op = data[pos]
        length = int.from_bytes(data[pos + 1:pos + 9], "little")
        pos += 9 + length
        if op == 0x06:
            out.append(pos)
        if op == 0x0F:
            break
    return out


def _check_prefix(bag: Path, full, expect_n=None):
    rec = read_bag(bag)
    assert rec.info["incomplete"] is True, rec.info
    assert rec.info["incomplete_reason"]
    t, x = rec.signals["actuator_position"]
    n = len(t)
    assert n > 0
    if expect_n is not None:
        assert n == expect_n
    # a prefix of the original, no gap
    np.testing.assert_array_equal(rec.stamps_ns["actuator_position"],
                                  np.rint(full["t"][:n] * 1e9).astype(np.int64))
    np.testing.assert_array_equal(x, full["actuator_position"][:n])
    last = max(int(s[-1]) for s in rec.stamps_ns.values())
    assert rec.info["last_stamp_ns"] == last
    return rec


@pytest.mark.slow
def test_cut_bags_recover_up_to_the_last_complete_chunk(tmp_path, up_to_date):
    full = _samples()
    desc = {"experiment": "spring_braced", "note": "cut"}
    write_bag(tmp_path / "full", full, desc)
    mcap = tmp_path / "full" / "full.mcap"
    data = mcap.read_bytes()
    ends = _chunk_ends(data)
    assert len(ends) >= 3, ends
    counted = []

    def count(ch, schema, log_ns, raw):
        if ch.topic == "/tvc/resolver":
            counted.append(log_ns)

    res = scan_mcap(data[:ends[1]], count)
    per_chunk2 = len(counted)
    cases = {
        "mid_chunk": (ends[1] + 5000, per_chunk2),      # third chunk cut: two whole chunks
        "after_chunk": (ends[1], per_chunk2),           # exactly at a record boundary
        "mid_header": (ends[1] + 4, per_chunk2),        # inside the next record's header
        "in_summary": (len(data) - 50, N),              # all data, summary cut
    }
    for name, (nbytes, n_expect) in cases.items():
        bag = _cut_copy(mcap, tmp_path / name, nbytes)
        with pytest.raises(BagReadError):
            read_bag(bag)
        rc, out, err = _cli(bag)
        assert rc == 0, (name, out, err)
        assert "recovered" in out and err == "", (name, out, err)
        rec = _check_prefix(bag, full, n_expect)
        assert rec.description == desc                   # from the /tvc/description message
        broken = tmp_path / f"{name}.broken"
        assert (broken / "full.mcap").read_bytes() == data[:nbytes]   # original kept as is
        assert not (tmp_path / f"{name}.recovered").exists()
        assert (bag / "full.mcap").exists()              # same file name as before
        assert res.messages > 0
    # recovering again: nothing to do, says so
    rc, out, err = _cli(tmp_path / "mid_chunk")
    assert rc == 0 and "already recovered" in out, (out, err)


def test_zstd_chunks_and_a_damaged_tail(tmp_path, up_to_date):
    """Compressed chunks (rosbags' 'storage' compression) are decompressed; garbage after the
    last complete chunk (zeros, as a crashed filesystem may leave) stops the scan there."""
    full = _samples()
    write_bag(tmp_path / "plain", full, {"experiment": "x"})
    with Reader(tmp_path / "plain") as reader:
        msgs = [(c, ts, bytes(raw)) for c, ts, raw in reader.messages()]
        conns = list(reader.connections)
    writer = Writer(tmp_path / "z", version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    writer.open()
    store = typestore()
    out = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store,
                                       offered_qos_profiles=c.ext.offered_qos_profiles)
           for c in conns}
    for c, ts, raw in msgs:
        writer.write(out[c.id], ts, raw)
    writer.close()
    zdata = (tmp_path / "z" / "z.mcap").read_bytes()
    ends = _chunk_ends(zdata)
    assert len(ends) >= 3
    bag = tmp_path / "zcut"
    bag.mkdir()
    (bag / "z.mcap").write_bytes(zdata[:ends[1]] + b"\x00" * 4096)
    rc, out_text, err = _cli(bag)
    assert rc == 0, err
    rec = _check_prefix(bag, full)
    assert "opcode 0x00" in rec.info["incomplete_reason"]
    assert 0 < len(rec.signals["actuator_position"][0]) < N


def test_cli_help_and_bad_input(tmp_path, up_to_date):
    rc, out, err = _cli("--help")
    assert rc == 0 and "example:" in out and "tvc-bag-recover bags/run1" in out
    cases = []
    cases.append(("missing", tmp_path / "nope", 2, "no such bag directory"))
    empty = tmp_path / "empty"
    empty.mkdir()
    cases.append(("no mcap", empty, 2, "no .mcap file"))
    header_only = tmp_path / "header_only"
    header_only.mkdir()
    write_bag(tmp_path / "small", _samples(100), {})
    head = (tmp_path / "small" / "small.mcap").read_bytes()[:40]
    (header_only / "header_only.mcap").write_bytes(head)
    cases.append(("nothing recoverable", header_only, 1, "no complete message"))
    notmcap = tmp_path / "notmcap"
    notmcap.mkdir()
    (notmcap / "notmcap.mcap").write_bytes(b"hello, world" * 10)
    cases.append(("not mcap", notmcap, 2, "not an MCAP file"))
    taken = tmp_path / "taken"
    _cut_copy(tmp_path / "small" / "small.mcap", taken, 2000)
    (tmp_path / "taken.broken").mkdir()
    cases.append(("broken exists", taken, 2, "exists already"))
    for name, path, code, needle in cases:
        rc, out, err = _cli(path)
        assert rc == code, (name, rc, out, err)
        assert len(_lines(err)) == 1 and needle in err, (name, err)
        assert "Traceback" not in err and out == "", (name, out, err)
    # a failed recovery leaves the bag as it was, and no by-products
    assert (header_only / "header_only.mcap").read_bytes() == head
    assert not (tmp_path / "header_only.broken").exists()
    assert not (tmp_path / "header_only.recovered").exists()
    rc, out, err = _cli(tmp_path / "small")
    assert rc == 0 and "nothing to recover" in out, (out, err)


#: stamps at the end of a killed recording whose answers may be cut
TAIL = 3


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_killed_recorder_bag_is_recovered(ros_env, up_to_date):
    """Plant + controller + recorder in the test's domain; after ~1 s of sim time SIGKILL
    the recorder (its process group only), stop the others; recover; the recovered samples
    are the in-process closed loop's from t = 0 on, and read_bag reports incomplete."""
    bag = ros_env.tmp / "bag"
    run = LockstepRun(PARAMS_FILE, 4.0, profile=PROFILE, bag=bag, group=ros_env.group,
                      work_dir=ros_env.tmp / "run", timeout=50)
    clock = {"ns": 0}
    with ros_env.node_context() as ctx:
        ctx.node.create_subscription(
            Clock, "/clock",
            lambda m: clock.__setitem__("ns", m.clock.sec * 10**9 + m.clock.nanosec),
            QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        run.start()
        t_end = time.monotonic() + 40
        while clock["ns"] < 1_000_000_000 and time.monotonic() < t_end:
            assert ros_env.group.running("plant"), ros_env.group.stderr("plant")[-2000:]
            ctx.spin_for(0.05)
    assert clock["ns"] >= 1_000_000_000, "the run did not reach 1 s of sim time"
    pid = ros_env.group.pid("recorder")
    assert ros_env.group.running("recorder")
    os.killpg(pid, signal.SIGKILL)                   # the recorder's own session only
    assert ros_env.group.wait("recorder", 10) == -signal.SIGKILL
    killed_at = clock["ns"]
    ros_env.group.stop("plant", grace=5.0)
    ros_env.group.stop("controller", grace=5.0)
    assert not (bag / "metadata.yaml").exists()
    original = (bag / "bag.mcap").read_bytes()
    with pytest.raises(BagReadError):
        read_bag(bag)

    rc, out, err = _cli(bag)
    assert rc == 0, (out, err)
    rec = read_bag(bag)
    assert rec.info["incomplete"] is True, rec.info
    assert (ros_env.tmp / "bag.broken" / "bag.mcap").read_bytes() == original
    t, x1 = rec.signals["actuator_position"]
    n = len(t)
    assert n > 100, out
    assert rec.info["last_stamp_ns"] <= killed_at + 10**9
    assert rec.description["profile"] == PROFILE
    # every sample from 0 to the last recovered, equal to the in-process loop's
    sections = load_params_file(str(PARAMS_FILE))
    plant = PlantParameters.from_mapping(sections[PLANT_SECTION])
    ctrl = ControllerParameters.from_mapping(sections[CONTROLLER_SECTION])
    ref = simulate(plant, ctrl, Profile.from_spec(PROFILE), (n - 1) * ctrl.period)
    assert len(ref.t) == n
    for name, tol in (("actuator_position", 1e-9), ("motor_current", 1e-6),
                      ("motor_voltage", 1e-6)):
        grid = rec.on_grid(name, ctrl.period, n)
        # the kill may cut the answers of the last stamps (the recorder's subscriptions are
        # served in arrival order, so a sensor sample can be written before the previous
        # stamp's voltage): only a short tail may be missing, never a sample inside
        holes = np.flatnonzero(np.isnan(grid))
        assert holes.size == 0 or holes[0] >= n - TAIL, f"{name}: samples missing at {holes}"
        diff = float(np.nanmax(np.abs(grid - ref.signals[name])))
        assert diff < tol, (name, diff)
    print(f"\nkilled at sim {killed_at * 1e-9:.3f} s; recovered {n} samples "
          f"({(n - 1) * ctrl.period:.4f} s) of {len(original)} bytes: {out.strip()}")
