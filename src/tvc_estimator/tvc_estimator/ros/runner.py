"""Run the suite's nodes as separate processes, the way ``ros2 run`` would, in an isolated
ROS domain, and clean up after them. Pure Python: rclpy is never imported here.

* Executables are resolved like ``ros2 run <pkg> <exe>``: ``get_package_prefix(pkg)`` from
  ``ament_index_python`` + ``lib/<pkg>/<exe>``. If the workspace's ``install/`` is not on
  ``AMENT_PREFIX_PATH`` (``install/setup.sh`` not sourced) it is added for the children.
* Every run gets its own environment: the given ``ROS_DOMAIN_ID`` and
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (discovery and data stay on this machine), its
  own ``ROS_LOG_DIR``, unbuffered output to per-process log files.
* Each process is started in its own session (process group); only those groups are ever
  signalled: SIGINT, then SIGTERM, then SIGKILL, each after a grace period. A run that does
  not finish within its wall timeout is killed and raises :class:`RunTimeout`. Children also
  get SIGTERM if the process that started them dies (``PR_SET_PDEATHSIG``), so a killed
  runner or test session leaves no node behind.
* Fast DDS shared memory. With ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, rmw_fastrtps
  (Jazzy, Fast DDS 2.14) uses the shared-memory transport whatever
  ``FASTDDS_BUILTIN_TRANSPORTS`` or an XML transport profile says (checked here: the
  ``/dev/shm/fastrtps_*`` segments appear anyway), so shm cannot be avoided without giving
  up LOCALHOST discovery, and UDPv4 measured no faster on loopback. Processes that exit
  cleanly remove their segments themselves; for killed ones, :func:`clean_fastdds_shm`
  removes the segments that appeared during the run *and* whose lock file no living process
  holds (what ``fastdds shm clean`` calls zombies), so concurrent runs' segments are never
  touched, nor anything that existed before.
* :func:`allocate_domain_id` leases a ``ROS_DOMAIN_ID`` in 1..101 with an exclusive lock
  file, so concurrent test sessions and benchmarks never share a domain.
"""

from __future__ import annotations

import contextlib
import fcntl
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Set, Union

from tvc_common.errors import RunError, RunTimeout

__all__ = [
    "NODES", "DomainLease", "allocate_domain_id", "repo_root", "workspace_env",
    "FASTDDS_PROFILE_XML", "fastdds_profile_file",
    "isolated_env", "resolve_executable", "stale_install_files", "ProcessGroup",
    "clean_fastdds_shm", "shm_files", "RunResult", "LockstepRun", "run_lockstep",
]

#: label -> (package, executable)
NODES: Dict[str, tuple] = {
    "plant": ("tvc_plant_sim", "plant_node"),
    "controller": ("tvc_controller", "controller_node"),
    "recorder": ("tvc_estimator", "recorder"),
}
PACKAGES = ("tvc_plant_sim", "tvc_controller", "tvc_estimator")
SHM_DIR = Path("/dev/shm")

# ------------------------------------------------------------------------------------------
# Domain ids
# ------------------------------------------------------------------------------------------
_counter = itertools.count()


class DomainLease:
    """An exclusively held ``ROS_DOMAIN_ID``; release with :meth:`release` or ``with``."""

    def __init__(self, domain_id: int, fd: int, path: str):
        self.domain_id = domain_id
        self._fd: Optional[int] = fd
        self.path = path

    def release(self) -> None:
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
    counter (so concurrent processes start apart), skipping ids another process holds."""
    lock_dir = lock_dir or os.path.join(tempfile.gettempdir(), "tvc_ros_domains")
    os.makedirs(lock_dir, exist_ok=True)
    span = hi - lo + 1
    start = (os.getpid() * 7919 + next(_counter) * 13) % span
    for i in range(span):
        domain = lo + (start + i) % span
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
# Environment and executables
# ------------------------------------------------------------------------------------------


def repo_root() -> Optional[Path]:
    """The workspace root (holding ``src/tvc_plant_sim``), from the source or install tree."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        if (parent / "src" / "tvc_plant_sim").is_dir():
            return parent
    return None


def _prepend(env: Dict[str, str], name: str, paths: Sequence[str]) -> None:
    current = [p for p in env.get(name, "").split(os.pathsep) if p]
    new = [p for p in paths if p not in current]
    if new:
        env[name] = os.pathsep.join(new + current)


def workspace_env(base: Optional[Mapping[str, str]] = None) -> Dict[str, str]:
    """``base`` (default ``os.environ``) with the workspace's install prefixes on
    ``AMENT_PREFIX_PATH`` and ``PYTHONPATH`` if ``install/setup.sh`` was not sourced."""
    env = dict(os.environ if base is None else base)
    root = repo_root()
    if root is None:
        return env
    install = root / "install"
    prefixes, pythonpaths = [], []
    for pkg in PACKAGES:
        prefix = install / pkg
        if (prefix / "share" / "ament_index" / "resource_index" / "packages" / pkg).exists():
            prefixes.append(str(prefix))
            for sp in sorted((prefix / "lib").glob("python3*/site-packages")):
                pythonpaths.append(str(sp))
    known = env.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
    missing = [p for p in prefixes if p not in known]
    if missing:
        _prepend(env, "AMENT_PREFIX_PATH", prefixes)
        _prepend(env, "PYTHONPATH", pythonpaths)
    return env


@contextlib.contextmanager
def _environ(env: Mapping[str, str]) -> Iterator[None]:
    saved = os.environ.get("AMENT_PREFIX_PATH")
    os.environ["AMENT_PREFIX_PATH"] = env.get("AMENT_PREFIX_PATH", "")
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop("AMENT_PREFIX_PATH", None)
        else:
            os.environ["AMENT_PREFIX_PATH"] = saved


def resolve_executable(package: str, executable: str,
                       env: Optional[Mapping[str, str]] = None) -> str:
    """``<get_package_prefix(package)>/lib/<package>/<executable>``, as ``ros2 run`` finds it."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    env = workspace_env() if env is None else env
    with _environ(env):
        try:
            prefix = get_package_prefix(package)
        except (PackageNotFoundError, KeyError, LookupError, ValueError):
            raise RunError(f"package {package} not found on AMENT_PREFIX_PATH: build the "
                           "workspace (colcon build) and source install/setup.sh") from None
    path = os.path.join(prefix, "lib", package, executable)
    if not os.access(path, os.X_OK):
        raise RunError(f"executable {executable} not found in {prefix}/lib/{package}: "
                       "rebuild the workspace (colcon build)")
    return path


#: What the installed nodes run (None: every module of the package): the recorder, replay and
#: estimator node import much of the estimator, so all of it is checked.
NODE_MODULES: Dict[str, Optional[tuple]] = {
    "tvc_plant_sim": None,
    "tvc_controller": None,
    "tvc_estimator": None,
}


def stale_install_files() -> List[str]:
    """Source files the installed nodes run whose installed copy differs from ``src/``
    (or is missing): the nodes would not run what is in ``src/``, rebuild. Empty if none."""
    root = repo_root()
    if root is None:
        return []
    out = []
    for pkg, only in NODE_MODULES.items():
        src = root / "src" / pkg / pkg
        installed = sorted((root / "install" / pkg / "lib").glob(f"python3*/site-packages/{pkg}"))
        if not installed:
            out.append(str(src))
            continue
        files = sorted(src.glob("*.py")) if only is None else \
            [src / name for name in only if (src / name).exists()]
        for f in files:
            copy = installed[0] / f.relative_to(src)
            try:
                if not copy.exists() or copy.read_bytes() != f.read_bytes():
                    out.append(str(f))
            except OSError:
                out.append(str(f))
    return out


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


# ------------------------------------------------------------------------------------------
# Fast DDS shared memory
# ------------------------------------------------------------------------------------------


def shm_files() -> Set[str]:
    """Names of the Fast DDS files in /dev/shm."""
    try:
        return {n for n in os.listdir(SHM_DIR) if "fastrtps" in n}
    except OSError:
        return set()


def _lock_held(path: Path) -> bool:
    try:
        with open(path, "ab") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(fh, fcntl.LOCK_UN)
            return False
    except BlockingIOError:
        return True
    except OSError:
        return True          # cannot tell: leave it


def clean_fastdds_shm(before: Set[str]) -> List[str]:
    """Remove Fast DDS segments created since ``before`` that no living process uses.

    A segment ``fastrtps_<id>`` (or port ``fastrtps_port<n>``) is in use while its
    ``_el``/``_sl`` lock file is locked; files that existed in ``before`` are never touched.
    Returns the removed names.
    """
    removed: List[str] = []
    new = shm_files() - set(before)
    for name in sorted(new):
        if not (name.endswith("_el") or name.endswith("_sl")):
            continue
        lock = SHM_DIR / name
        if _lock_held(lock):
            continue
        base = name[:-3]
        victims = [name, base]
        if base.startswith("fastrtps_port"):
            victims.append(f"sem.{base}_mutex")
        for victim in victims:
            if victim in before:
                continue
            with contextlib.suppress(FileNotFoundError, PermissionError, IsADirectoryError):
                os.remove(SHM_DIR / victim)
                removed.append(victim)
    return removed


# ------------------------------------------------------------------------------------------
# Processes
# ------------------------------------------------------------------------------------------


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the process that started it dies (Linux
    ``PR_SET_PDEATHSIG``, kept across exec), so a killed runner or test session never
    leaves nodes behind. Best effort: ignored where prctl is unavailable."""
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)      # PR_SET_PDEATHSIG = 1
    except Exception:
        pass


@dataclass
class _Proc:
    label: str
    popen: subprocess.Popen
    stdout: Path
    stderr: Path


class ProcessGroup:
    """Processes started for one run; each in its own session. :meth:`close` ends only
    these (by process group) and cleans the shared memory they left."""

    def __init__(self, env: Mapping[str, str], log_dir: Union[str, Path]):
        self.env = dict(env)
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: Dict[str, _Proc] = {}
        self._shm_before = shm_files()
        self.shm_removed: List[str] = []

    def start(self, label: str, package: str, executable: str,
              ros_args: Sequence[str] = ()) -> subprocess.Popen:
        if label in self.procs and self.procs[label].popen.poll() is None:
            raise RunError(f"{label} is already running")
        exe = resolve_executable(package, executable, self.env)
        cmd = [exe]
        if ros_args:
            cmd += ["--ros-args", *ros_args]
        return self.start_command(label, cmd)

    def start_command(self, label: str, cmd: Sequence[str]) -> subprocess.Popen:
        """Start any command in the group's environment (own session, logs to files)."""
        if label in self.procs and self.procs[label].popen.poll() is None:
            raise RunError(f"{label} is already running")
        out = self.log_dir / f"{label}.out"
        err = self.log_dir / f"{label}.err"
        with open(out, "wb") as fo, open(err, "wb") as fe:
            popen = subprocess.Popen(cmd, env=self.env, stdout=fo, stderr=fe,
                                     stdin=subprocess.DEVNULL, start_new_session=True,
                                     preexec_fn=_die_with_parent)
        self.procs[label] = _Proc(label, popen, out, err)
        return popen

    def pid(self, label: str) -> int:
        return self.procs[label].popen.pid

    def running(self, label: str) -> bool:
        return label in self.procs and self.procs[label].popen.poll() is None

    def returncode(self, label: str) -> Optional[int]:
        return self.procs[label].popen.poll()

    def stderr(self, label: str) -> str:
        try:
            return self.procs[label].stderr.read_text(errors="replace")
        except (KeyError, OSError):
            return ""

    def stdout(self, label: str) -> str:
        try:
            return self.procs[label].stdout.read_text(errors="replace")
        except (KeyError, OSError):
            return ""

    def wait(self, label: str, timeout: float) -> int:
        try:
            return self.procs[label].popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise RunTimeout(f"{label} did not finish within {timeout:g} s") from None

    def _signal(self, proc: _Proc, sig: int) -> None:
        if proc.popen.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.popen.pid, sig)      # its own session: pgid == pid

    def stop(self, label: str, grace: float = 10.0) -> Optional[int]:
        """SIGINT, then SIGTERM, then SIGKILL (each after ``grace`` s); the return code."""
        proc = self.procs.get(label)
        if proc is None:
            return None
        for sig, wait in ((signal.SIGINT, grace), (signal.SIGTERM, 3.0), (signal.SIGKILL, 5.0)):
            if proc.popen.poll() is not None:
                break
            self._signal(proc, sig)
            try:
                proc.popen.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                continue
        # (signals go only to a group whose leader is still unreaped: its id cannot have
        # been reused by an unrelated process)
        return proc.popen.poll()

    def kill_all(self) -> None:
        for proc in self.procs.values():
            self._signal(proc, signal.SIGKILL)
        for proc in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.popen.wait(timeout=5.0)

    def close(self, grace: float = 3.0) -> None:
        """End every process still running (SIGINT first), then clean shared memory."""
        for label in list(self.procs):
            if self.running(label):
                self.stop(label, grace)
        self.shm_removed += clean_fastdds_shm(self._shm_before)

    def __enter__(self) -> "ProcessGroup":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ------------------------------------------------------------------------------------------
# Lockstep runs
# ------------------------------------------------------------------------------------------


@dataclass
class RunResult:
    """What a run left: the bag (if recorded), the plant's statistics, exit codes, logs."""

    bag: Optional[Path]
    plant_stats: Dict[str, Any]
    returncodes: Dict[str, Optional[int]]
    logs: Dict[str, str]
    wall_s: float
    domain_id: int
    work_dir: Path

    @property
    def steps_per_s(self) -> float:
        return float(self.plant_stats.get("steps_per_s", 0.0))


def _yaml_value(v: Any) -> Any:
    if isinstance(v, float) and math.isinf(v):
        return None if v > 0 else v        # null = +inf in the plant's fields
    return v


def _write_overrides(path: Path, sections: Mapping[str, Mapping[str, Any]]) -> None:
    import yaml
    doc = {name: {"ros__parameters": {k: _yaml_value(v) for k, v in values.items()}}
           for name, values in sections.items() if values}
    path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")


class LockstepRun:
    """Plant + controller (+ recorder) as three processes; ``start()``, then ``wait()``.

    Parameters
    ----------
    params_file : ROS 2 parameters YAML with ``tvc_plant_sim`` and ``tvc_controller``
        sections (e.g. ``src/tvc_plant_sim/config/paper.yaml``), given to both nodes.
    duration : sim seconds (the plant stops after sample ``round(duration / period)``).
    profile : the controller's profile (dict or JSON text), given as its ``profile``
        parameter, so it is in place before the first sample; ``None``: hold 0.
    bag : bag directory for the recorder; ``None``: no recorder.
    plant_parameters, controller_parameters : extra parameters per node (override the file).
    description : stored in the bag (``/tvc/description``).
    domain_id : ROS domain; default: leased with :func:`allocate_domain_id` for the run.
    group : a :class:`ProcessGroup` to start the processes in (its owner closes it);
        default: one of the run's own, closed by :meth:`close`.
    timeout : wall seconds for the whole run; on expiry every process is killed and
        :class:`RunTimeout` raised.
    real_time : both nodes in real-time mode instead of lockstep.
    composed : plant and controller in one process (:mod:`tvc_estimator.ros.composed`), one
        executor; same topics, about 2.5x the lockstep rate.
    """

    def __init__(self, params_file: Union[str, Path], duration: float, *,
                 profile: Union[None, str, Mapping[str, Any]] = None,
                 bag: Union[None, str, Path] = None,
                 plant_parameters: Optional[Mapping[str, Any]] = None,
                 controller_parameters: Optional[Mapping[str, Any]] = None,
                 description: Optional[Mapping[str, Any]] = None,
                 domain_id: Optional[int] = None, group: Optional[ProcessGroup] = None,
                 work_dir: Union[None, str, Path] = None, timeout: float = 120.0,
                 real_time: bool = False, composed: bool = False):
        self.params_file = Path(params_file)
        if not self.params_file.exists():
            raise RunError(f"{self.params_file}: no such parameters file")
        self.duration = float(duration)
        if not self.duration > 0:
            raise RunError(f"duration={duration!r}: a lockstep run needs a duration > 0 s")
        self.profile = profile if profile is None or isinstance(profile, str) else \
            json.dumps(profile, sort_keys=True)
        self.bag = None if bag is None else Path(bag)
        self.plant_parameters = dict(plant_parameters or {})
        self.controller_parameters = dict(controller_parameters or {})
        self.description = dict(description or {})
        self.timeout = float(timeout)
        self.real_time = real_time
        self.composed = composed
        self._own_tmp = None
        if work_dir is None:
            self._own_tmp = tempfile.TemporaryDirectory(prefix="tvc_run_")
            work_dir = self._own_tmp.name
        self.work_dir = Path(work_dir)
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self._lease = None
        if group is not None:
            self.domain_id = int(group.env["ROS_DOMAIN_ID"])
            self.group = group
            self._own_group = False
        else:
            if domain_id is None:
                self._lease = allocate_domain_id()
                domain_id = self._lease.domain_id
            self.domain_id = int(domain_id)
            self.group = ProcessGroup(isolated_env(self.domain_id, self.work_dir / "ros_log"),
                                      self.work_dir)
            self._own_group = True
        self.stats_file = self.work_dir / "plant_stats.json"
        self._t0 = 0.0

    # ------------------------------------------------------------------ control
    def start(self) -> "LockstepRun":
        overrides = self.work_dir / "run_params.yaml"
        plant = {"duration": self.duration, "stats_file": str(self.stats_file),
                 "wait_for_recorder": self.bag is not None, "real_time": self.real_time,
                 "start_timeout": min(60.0, self.timeout)}
        plant.update(self.plant_parameters)
        controller = {"real_time": self.real_time}
        if self.profile is not None:
            controller["profile"] = self.profile
        controller.update(self.controller_parameters)
        sections: Dict[str, Dict[str, Any]] = {"tvc_plant_sim": plant,
                                              "tvc_controller": controller}
        if self.bag is not None:
            desc = {"params_file": str(self.params_file), "duration": self.duration,
                    "profile": json.loads(self.profile) if self.profile else None,
                    "plant_overrides": self.plant_parameters,
                    "controller_overrides": self.controller_parameters,
                    "source": "ros lockstep" if not self.real_time else "ros real time"}
            desc.update(self.description)
            sections["tvc_recorder"] = {"output": str(self.bag),
                                        "description": json.dumps(desc, sort_keys=True,
                                                                  default=str)}
        _write_overrides(overrides, sections)
        args = ["--params-file", str(self.params_file), "--params-file", str(overrides)]
        self._t0 = time.monotonic()
        if self.bag is not None:
            self.group.start("recorder", *NODES["recorder"], ["--params-file", str(overrides)])
        if self.composed:
            self.group.start_command("plant", [sys.executable, "-m", "tvc_estimator.ros.composed",
                                               "--ros-args", *args])
        else:
            self.group.start("controller", *NODES["controller"], args)
            self.group.start("plant", *NODES["plant"], args)
        return self

    def _tail(self, label: str, n: int = 3) -> str:
        lines = [ln for ln in self.group.stderr(label).splitlines() if ln.strip()]
        return " | ".join(lines[-n:]) or "(no output)"

    def wait(self) -> RunResult:
        """Wait for the plant to finish, then stop the controller and the recorder."""
        left = self.timeout - (time.monotonic() - self._t0)
        try:
            rc = self.group.wait("plant", max(left, 0.1))
        except RunTimeout:
            tail = self._tail("plant")
            self.group.kill_all()
            raise RunTimeout(f"lockstep run did not finish within {self.timeout:g} s "
                             f"(domain {self.domain_id}); plant: {tail}") from None
        codes: Dict[str, Optional[int]] = {"plant": rc}
        if not self.composed:
            codes["controller"] = self.group.stop("controller", grace=10.0)
        if self.bag is not None:
            codes["recorder"] = self.group.stop("recorder", grace=30.0)
        wall = time.monotonic() - self._t0
        logs = {label: self.group.stderr(label) for label in self.group.procs}
        stats: Dict[str, Any] = {}
        if self.stats_file.exists():
            stats = json.loads(self.stats_file.read_text(encoding="utf-8"))
        if rc != 0:
            raise RunError(f"plant_node exited {rc}: {self._tail('plant')}")
        if self.bag is not None and codes.get("recorder") not in (0, None):
            raise RunError(f"recorder exited {codes['recorder']}: {self._tail('recorder')}")
        return RunResult(bag=self.bag, plant_stats=stats, returncodes=codes, logs=logs,
                         wall_s=wall, domain_id=self.domain_id, work_dir=self.work_dir)

    def close(self) -> None:
        if self._own_group:
            self.group.close()
        if self._lease is not None:
            self._lease.release()
            self._lease = None

    def __enter__(self) -> "LockstepRun":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()


def run_lockstep(params_file: Union[str, Path], duration: float, **kwargs: Any) -> RunResult:
    """Start a :class:`LockstepRun`, wait for it, clean up; returns its :class:`RunResult`."""
    run = LockstepRun(params_file, duration, **kwargs)
    try:
        run.start()
        return run.wait()
    finally:
        run.close()
