"""Batches on a Dask distributed cluster give what a serial run gives (issue 13 item 5).

A ``distributed.LocalCluster`` of two worker processes (one thread each) on localhost, its
own ports, started here and closed in a ``finally``: the reference rig's command line writes
the same campaign through ``--scheduler ADDRESS`` as with ``--jobs 1`` (every array of every
bag, the descriptions, the labels, the build sheet and model file), and the diagnosis's
re-simulations of those bags on the cluster equal the serial ones. The workers are spawned
from this process and import the project from its ``sys.path`` (the repository root for
``bench``, the workspace's install/ from ``PYTHONPATH``).

Here, not in src/tvc_common/test: it needs bench/ (the repository root).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from distributed import LocalCluster
from distributed.diagnostics.plugin import SchedulerPlugin

from bench.reference_rig.asbuilt import MODEL_FILE
from tvc_common import batch
from tvc_common.batch import BatchError, Failed, check_scheduler, run_batch
from tvc_estimator.apps import diagnose as diagnose_app
from tvc_estimator.diagnosis import model_floor
from tvc_estimator.diagnosis.prepared import READ_OPTIONS
from tvc_estimator.diagnosis.report import _context
from tvc_estimator.model.paper_params import load_models
from tvc_estimator.recording.bag import read_bag
from tvc_estimator.recording.reader import load_recording

ROOT = Path(__file__).resolve().parents[1]
RIG = ["--seed", "5", "--effect", "gear_backlash", "--magnitude", "20e-6",
       "--only", "step", "--only", "braced", "--quiet"]

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Two worker processes on localhost, their scratch space the test's, closed whatever
    the tests did."""
    if str(ROOT) not in sys.path:      # the workers get this process's sys.path (spawn)
        sys.path.insert(0, str(ROOT))
    lc = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      scheduler_port=0, dashboard_address=None, worker_dashboard_address=None,
                      local_directory=str(tmp_path_factory.mktemp("dask_scratch")))
    try:
        yield lc
    finally:
        lc.close(timeout=30)


def _env():
    return dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))


def _rig(out: Path, *engine: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bench.reference_rig", "--out", str(out),
                           "--labels", str(out) + "_labels", *RIG, *engine], cwd=ROOT,
                          env=_env(), capture_output=True, text=True, timeout=150)


@pytest.fixture(scope="module")
def serial_campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("batch_cluster") / "serial"
    run = _rig(out, "--jobs", "1")
    assert run.returncode == 0, run.stderr
    return out


class TaskLog(SchedulerPlugin):
    """The keys of run_batch's tasks that finished on the scheduler, and where."""

    def __init__(self):
        self.done = []

    def transition(self, key, start, finish, *args, **kwargs):
        if finish == "memory" and str(key).startswith("tvc-batch-"):
            self.done.append((str(key), kwargs.get("worker")))


def slow_square(i):
    """Later items finish first (item i sleeps less the larger i is); a seeded draw each."""
    time.sleep(0.05 * (6 - i))
    if i == 4:
        raise ValueError("item 4 is bad")
    return i * i, np.random.default_rng(i).normal(size=3), os.getpid()


def test_run_batch_on_two_workers_is_the_serial_run_in_item_order(cluster):
    serial = run_batch(slow_square, range(6), jobs=1)
    seen = []
    remote = run_batch(slow_square, range(6), scheduler=cluster.scheduler_address,
                       on_result=lambda i, r: seen.append(i))
    assert sorted(seen) == list(range(6))
    for i, (a, b) in enumerate(zip(serial, remote)):
        if i == 4:
            assert isinstance(a, Failed) and isinstance(b, Failed)
            assert a.error == b.error == "ValueError: item 4 is bad"
            assert isinstance(b.exception, ValueError)
            continue
        assert a[0] == b[0] == i * i
        np.testing.assert_array_equal(a[1], b[1])
        assert a[2] == os.getpid() and b[2] != os.getpid()      # there: a worker process
    assert len({r[2] for r in remote if not isinstance(r, Failed)}) == 2   # both workers
    assert check_scheduler(cluster.scheduler_address) == 2


def test_reference_rig_on_the_cluster_writes_the_serial_campaign(cluster, serial_campaign,
                                                                 tmp_path):
    log = TaskLog()
    cluster.scheduler.add_plugin(log, name="tvc-test-task-log")
    out = tmp_path / "cluster"
    run = _rig(out, "--scheduler", cluster.scheduler_address)
    assert run.returncode == 0, run.stderr
    assert run.stderr == ""
    a, b = serial_campaign, out
    bags = sorted(p.name for p in a.iterdir() if p.is_dir())
    assert bags == ["braced", "step"]
    assert sorted(p.name for p in b.iterdir() if p.is_dir()) == bags
    for name in bags:
        ra, rb = read_bag(str(a / name)), read_bag(str(b / name))
        assert ra.description == rb.description and ra.events == rb.events
        assert sorted(ra.signals) == sorted(rb.signals) and len(ra.signals) >= 6
        for k, (t, v) in ra.signals.items():
            np.testing.assert_array_equal(t, rb.signals[k][0], err_msg=f"{name}/{k} t")
            np.testing.assert_array_equal(v, rb.signals[k][1], err_msg=f"{name}/{k}")
            np.testing.assert_array_equal(ra.stamps_ns[k], rb.stamps_ns[k])
    for f in ("rig.json", MODEL_FILE):
        assert (a / f).read_bytes() == (b / f).read_bytes()
    la = json.loads((Path(str(a) + "_labels") / "labels.json").read_text())
    lb = json.loads((Path(str(b) + "_labels") / "labels.json").read_text())
    assert la.pop("out") != lb.pop("out")       # where it was written: the one difference
    assert la == lb
    # the recordings ran there: one task each, on the cluster's workers
    cluster.scheduler.remove_plugin(name="tvc-test-task-log")
    assert len(log.done) == len(bags)
    assert {w for _, w in log.done} <= set(cluster.scheduler.workers)


def test_the_diagnosis_resimulations_on_the_cluster_equal_the_serial_ones(
        cluster, serial_campaign, monkeypatch):
    out = serial_campaign
    plant, ctrl, _ = load_models(str(out / MODEL_FILE), require_plant=True)
    recs = [(name, load_recording(str(out / name), **READ_OPTIONS)) for name in
            ("braced", "step")]
    # two short recordings: below the size that goes parallel on its own
    monkeypatch.setattr(model_floor, "PARALLEL_MIN_STEPS", 0)
    serial = model_floor.closed_loop(_context(recs, plant, ctrl, 0.3, "blocks", jobs=1),
                                     plant, ctrl)
    ctx = _context(recs, plant, ctrl, 0.3, "blocks", jobs=1,
                   scheduler=cluster.scheduler_address)
    remote = model_floor.closed_loop(ctx, plant, ctrl)
    assert sorted(serial) == sorted(remote) == ["braced", "step"]
    for name in serial:
        np.testing.assert_array_equal(serial[name].t, remote[name].t)
        assert sorted(serial[name].signals) == sorted(remote[name].signals)
        for k, v in serial[name].signals.items():
            np.testing.assert_array_equal(v, remote[name].signals[k], err_msg=f"{name}/{k}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_no_scheduler_at_the_address_is_one_line_and_exit_2(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(batch, "CONNECT_TIMEOUT", 2.0)
    address = f"tcp://127.0.0.1:{_free_port()}"
    with pytest.raises(BatchError, match="cannot connect"):
        run_batch(slow_square, [1], scheduler=address)
    rc = diagnose_app.main(["--scheduler", address, "--json", str(tmp_path / "d.json"),
                            str(tmp_path / "none")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith(f"error: --scheduler {address}: cannot connect")
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "d.json").exists()
