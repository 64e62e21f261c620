"""A run's own ROS 2 world: a leased ``ROS_DOMAIN_ID`` and the environment its processes get.

* :func:`allocate_domain_id` leases a ``ROS_DOMAIN_ID`` in 1..101 with an exclusive lock
  file, so concurrent test sessions and benchmarks never share a domain. It never leases
  :data:`INTERACTIVE_DOMAIN_ID` (42), the domain ``scripts/env.sh`` and the documented commands
  use for nodes started by hand, so a hand-started rig and a runner's run never meet.
* :func:`domain_users`: the processes on this machine that are in a domain (Fast DDS
  participants, from their shared-memory ports), so a run can refuse a domain that
  participants without a lease took (a rig started by hand, another user's nodes).
* :func:`isolated_env`: the workspace on the paths, the domain,
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (discovery and data stay on this machine), the
  Fast DDS profile of :data:`FASTDDS_PROFILE_XML`, its own ``ROS_LOG_DIR``, unbuffered
  output.

Pure Python: rclpy is never imported here.
"""

from __future__ import annotations

import fcntl
import itertools
import os
import tempfile
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Set, Union

from tvc_common.errors import RunError
from tvc_estimator.ros.processes import shm_port_holders, workspace_env

__all__ = ["INTERACTIVE_DOMAIN_ID", "DomainLease", "allocate_domain_id", "FASTDDS_PROFILE_XML",
           "fastdds_profile_file", "isolated_env", "domain_ports", "domain_users"]

# ------------------------------------------------------------------------------------------
# Domain ids
# ------------------------------------------------------------------------------------------
_counter = itertools.count()

#: The ``ROS_DOMAIN_ID`` of nodes started by hand (``scripts/env.sh``, the README's and
#: docs/topics.md's commands): not ROS's default 0, which any other ROS user on the machine
#: shares, and never leased by :func:`allocate_domain_id`.
INTERACTIVE_DOMAIN_ID = 42


class DomainLease:
    """An exclusively held ``ROS_DOMAIN_ID``; release with :meth:`release` or ``with``."""

    def __init__(self, domain_id: int, fd: int, path: str):
        self.domain_id = domain_id
        self._fd: Optional[int] = fd
        self.path = path

    def release(self) -> None:
        """Give the domain ID back (unlock and close its lock file); a second call does nothing."""
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> "DomainLease":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()

    def __int__(self) -> int:
        return self.domain_id


def allocate_domain_id(lo: int = 1, hi: int = 101,
                       lock_dir: Optional[str] = None) -> DomainLease:
    """Lease a free domain id in ``lo..hi``, starting from one derived from the pid and a
    counter (so concurrent processes start apart), skipping ids another process holds and
    :data:`INTERACTIVE_DOMAIN_ID`."""
    lock_dir = lock_dir or os.path.join(tempfile.gettempdir(), "tvc_ros_domains")
    os.makedirs(lock_dir, exist_ok=True)
    span = hi - lo + 1
    start = (os.getpid() * 7919 + next(_counter) * 13) % span
    for i in range(span):
        domain = lo + (start + i) % span
        if domain == INTERACTIVE_DOMAIN_ID:
            continue
        path = os.path.join(lock_dir, f"domain_{domain}.lock")
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        return DomainLease(domain, fd, path)
    raise RunError(f"no free ROS_DOMAIN_ID in {lo}..{hi} (all leased in {lock_dir})")


# ------------------------------------------------------------------------------------------
# Who is in a domain
# ------------------------------------------------------------------------------------------


def domain_ports(domain_id: int) -> range:
    """The RTPS ports of ``domain_id`` (port base 7400, domain gain 250: the spec's defaults,
    which Fast DDS uses): every participant of the domain listens on ports in this range."""
    return range(7400 + 250 * int(domain_id), 7400 + 250 * (int(domain_id) + 1))


def _command(pid: int) -> str:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return "?"
    words = [w.decode("utf-8", "replace") for w in raw.split(b"\0") if w]
    # "python3 /x/lib/tvc_plant_sim/plant_node --ros-args ...": the program, not its options
    names = [os.path.basename(w) for w in words[:2] if not w.startswith("-")]
    return " ".join(names) or "?"


def domain_users(domain_id: int, exclude: Optional[Set[int]] = None) -> List[str]:
    """Processes on this machine with a Fast DDS participant in ``domain_id``, as
    ``"pid 123 (python3 plant_node)"`` (or ``"a process"`` when the holder cannot be told).

    Read from the participants' shared-memory port files (:func:`shm_port_holders`): instant,
    unlike a graph check, which sees an idle participant only at its next announcement (up
    to 3 s here). Participants of another DDS vendor, or without shared memory, are not seen.
    ``exclude``: pids to leave out (default: this process).
    """
    exclude = {os.getpid()} if exclude is None else set(exclude)
    ports = domain_ports(domain_id)
    pids = set()
    unknown = False
    for holders in shm_port_holders(ports.start, ports.stop).values():
        if not holders:
            unknown = True
        pids.update(holders)
    users = [f"pid {pid} ({_command(pid)})" for pid in sorted(pids - exclude)]
    if unknown and not users:
        users.append("a process")
    return users


# ------------------------------------------------------------------------------------------
# The environment of a run
# ------------------------------------------------------------------------------------------


#: Fast DDS XML profile given to every process of a run: reliable writers send a heartbeat
#: every 50 ms instead of Fast DDS's default 3 s, so ``wait_for_all_acked`` at the end of a
#: run (and a reader that lost a sample in transport) gets its acknowledgement (re-send)
#: within tens of ms: a 0.6 s lockstep run took 5.3 s wall with the default, 3.7 s with it.
#: Only the heartbeat period is set; QoS stays what the nodes ask for.
FASTDDS_PROFILE_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="tvc_default_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
"""


def fastdds_profile_file() -> str:
    """Path of :data:`FASTDDS_PROFILE_XML` (written once per machine, atomically)."""
    path = os.path.join(tempfile.gettempdir(), "tvc_fastdds_profile.xml")
    try:
        with open(path, encoding="utf-8") as fh:
            if fh.read() == FASTDDS_PROFILE_XML:
                return path
    except OSError:
        pass
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".tvc_fastdds_")
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(FASTDDS_PROFILE_XML)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    return path


def isolated_env(domain_id: int, log_dir: Optional[Union[str, Path]] = None,
                 base: Optional[Mapping[str, str]] = None) -> Dict[str, str]:
    """Environment of a run: workspace on the paths, the domain, LOCALHOST discovery, the
    fast-heartbeat Fast DDS profile (unless one is set already)."""
    env = workspace_env(base)
    env["ROS_DOMAIN_ID"] = str(int(domain_id))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    for name in ("ROS_LOCALHOST_ONLY", "ROS_STATIC_PEERS", "ROS_DISCOVERY_SERVER"):
        env.pop(name, None)
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", fastdds_profile_file())
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    if log_dir is not None:
        env["ROS_LOG_DIR"] = str(log_dir)
    return env
