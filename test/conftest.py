"""Fixtures for the integration tests across nodes (rclpy): an isolated ROS domain per test,
cleanup of only the processes the test started, a wall-clock timeout per test.

The nodes run from the built workspace (``colcon build``): a missing or out-of-date
``install/`` fails the tests with what to do, rather than testing old code.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict

import pytest

from tvc_common.errors import RunError
from tvc_estimator.ros.domain import allocate_domain_id, isolated_env
from tvc_estimator.ros.processes import (
    ProcessGroup,
    resolve_executable,
    stale_install_files,
    workspace_env,
)
from tvc_estimator.ros.runner import NODES

ROOT = Path(__file__).resolve().parents[1]

#: wall seconds per integration test (pytest-timeout): a hang fails instead of blocking CI
TEST_TIMEOUT = 120
PARAMS_FILE = ROOT / "src" / "tvc_plant_sim" / "config" / "paper.yaml"


def pytest_collection_modifyitems(config, items):
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents and item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(TEST_TIMEOUT))
        # `-m "not ros"` must leave out every test that needs the workspace or rclpy
        if "ros_workspace" in getattr(item, "fixturenames", ()) and \
                item.get_closest_marker("ros") is None:
            raise pytest.UsageError(f"{item.nodeid} uses the ROS workspace but is not "
                                    "marked @pytest.mark.ros")


def _as_read(name, samples, desc):
    """What the reader makes of a reference-rig recording (``bench.reference_rig``'s
    samples and description): each signal at the stamps it was logged at."""
    import numpy as np

    from tvc_estimator.recording.bag import Recording
    from tvc_estimator.recording.reader import trace_from_recording
    t = np.asarray(samples["t"], dtype=float)
    signals = {}
    for k, v in samples.items():
        v = np.asarray(v)
        if k == "t" or v.dtype.kind != "f":
            continue
        ok = np.isfinite(v)
        if ok.any():
            signals[k] = (t[ok], v[ok])
    return trace_from_recording(Recording(name, dict(desc), signals))


@pytest.fixture
def as_read():
    """:func:`_as_read`: a reference-rig recording as the bag reader reads it, without the
    bag file (writing and reading it is most of such a test's time)."""
    return _as_read


@pytest.fixture(scope="session")
def ros_workspace() -> Dict[str, str]:
    """The environment with the built workspace; fails if it is not built or out of date."""
    env = workspace_env()
    try:
        for package, executable in NODES.values():
            resolve_executable(package, executable, env)
    except RunError as exc:
        pytest.fail(f"ROS workspace not built: {exc}", pytrace=False)
    stale = stale_install_files()
    if stale:
        pytest.fail(f"install/ is out of date with src/ ({len(stale)} files, e.g. "
                    f"{os.path.relpath(stale[0], ROOT)}): run colcon build", pytrace=False)
    return env


@dataclass
class RosEnv:
    """One test's ROS domain: its id, the children's environment, its process group."""

    domain_id: int
    env: Dict[str, str]
    group: ProcessGroup
    tmp: Path

    def node_context(self):
        """An rclpy context + node in this test process, in the test's domain."""
        return _TestNode(self.domain_id)


class _TestNode:
    def __init__(self, domain_id: int):
        self.domain_id = domain_id
        self.context = None
        self.node = None
        self.executor = None

    def __enter__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self.node = rclpy.create_node("tvc_integration_test", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        return self

    def spin_for(self, seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.executor.spin_once(timeout_sec=min(0.01, max(0.0, t_end - time.monotonic())))

    def __exit__(self, *exc: Any) -> None:
        try:
            if self.executor is not None:
                self.executor.shutdown()
            if self.node is not None:
                self.node.destroy_node()
        finally:
            if self.context is not None and self.context.ok():
                self.context.shutdown()


@pytest.fixture
def ros_env(tmp_path, monkeypatch, ros_workspace):
    """A leased ROS_DOMAIN_ID (1..101) with LOCALHOST discovery, for this test only.

    Processes started through ``ros_env.group`` are ended (SIGINT, then SIGTERM/SIGKILL) at
    teardown, and the Fast DDS shared memory they left behind is removed; nothing else is
    touched.
    """
    lease = allocate_domain_id()
    env = isolated_env(lease.domain_id, tmp_path / "ros_log", base=ros_workspace)
    group = ProcessGroup(env, tmp_path / "logs")
    # an rclpy node in the test process joins the same isolated domain
    monkeypatch.setenv("ROS_DOMAIN_ID", str(lease.domain_id))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", env["FASTRTPS_DEFAULT_PROFILES_FILE"])
    try:
        yield RosEnv(lease.domain_id, env, group, tmp_path)
    finally:
        group.close()
        lease.release()
