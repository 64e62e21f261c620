"""Run the suite's nodes as separate processes, the way ``ros2 run`` would, and clean up
after them: only what was started here is ever signalled or removed. Pure Python: rclpy is
never imported here.

* Executables are resolved like ``ros2 run <pkg> <exe>``: ``get_package_prefix(pkg)`` from
  ``ament_index_python`` + ``lib/<pkg>/<exe>``. If the workspace's ``install/`` is not on
  ``AMENT_PREFIX_PATH`` (``install/setup.sh`` not sourced) it is added for the children
  (:func:`workspace_env`); :func:`stale_install_files` tells when ``install/`` is older than
  ``src/``.
* Each process is started in its own session (process group); only those groups are ever
  signalled: SIGINT, then SIGTERM, then SIGKILL, each after a grace period. Children also
  get SIGTERM if the process that started them dies (``PR_SET_PDEATHSIG``), so a killed
  runner or test session leaves no node behind. Output goes to per-process log files.
* Fast DDS shared memory. With ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, rmw_fastrtps
  (Jazzy, Fast DDS 2.14) uses the shared-memory transport whatever
  ``FASTDDS_BUILTIN_TRANSPORTS`` or an XML transport profile says (checked here: the
  ``/dev/shm/fastrtps_*`` segments appear anyway), so shm cannot be avoided without giving
  up LOCALHOST discovery, and UDPv4 measured no faster on loopback. Processes that exit
  cleanly remove their segments themselves; for killed ones, :func:`clean_fastdds_shm`
  removes the segments that appeared during the run *and* whose lock file no living process
  holds (what ``fastdds shm clean`` calls zombies), so concurrent runs' segments are never
  touched, nor anything that existed before.

The run's environment (its own ROS domain, LOCALHOST discovery, the Fast DDS profile) is
:mod:`tvc_estimator.ros.domain`'s; the lockstep run itself :mod:`tvc_estimator.ros.runner`'s.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Set, Union

from ament_index_python.packages import PackageNotFoundError, get_package_prefix

from tvc_common.errors import RunError, RunTimeout

__all__ = [
    "PACKAGES", "repo_root", "workspace_env", "resolve_executable", "stale_install_files",
    "ProcessGroup", "clean_fastdds_shm", "shm_files", "shm_port_holders", "flock_holders",
]

#: The workspace's packages (``tvc_common`` first: every other one imports it).
PACKAGES = ("tvc_common", "tvc_plant_sim", "tvc_controller", "tvc_estimator")
SHM_DIR = Path("/dev/shm")

# ------------------------------------------------------------------------------------------
# The workspace and its executables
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


def stale_install_files() -> List[str]:
    """Source files of the packages whose installed copy differs from ``src/`` (or is
    missing): the nodes would not run what is in ``src/``, rebuild. Empty if none.

    Every module of every package is checked, subpackages included: the nodes import much
    of the estimator and all of ``tvc_common``."""
    root = repo_root()
    if root is None:
        return []
    out = []
    for pkg in PACKAGES:
        src = root / "src" / pkg / pkg
        installed = sorted((root / "install" / pkg / "lib").glob(f"python3*/site-packages/{pkg}"))
        if not installed:
            out.append(str(src))
            continue
        for f in sorted(src.rglob("*.py")):
            copy = installed[0] / f.relative_to(src)
            try:
                if not copy.exists() or copy.read_bytes() != f.read_bytes():
                    out.append(str(f))
            except OSError:
                out.append(str(f))
    return out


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


def flock_holders(text: Optional[str] = None) -> Dict[int, List[int]]:
    """inode -> pids holding a flock on it, from ``text`` in /proc/locks' format (default:
    /proc/locks itself; empty if unreadable)."""
    holders: Dict[int, List[int]] = {}
    if text is None:
        try:
            text = Path("/proc/locks").read_text(encoding="ascii", errors="replace")
        except OSError:
            return holders
    for line in text.splitlines():
        parts = line.split()
        # "1: FLOCK  ADVISORY  WRITE 10614 00:1c:126823 0 EOF" (blocked waiters: "->")
        if len(parts) >= 6 and parts[1] == "FLOCK" and parts[4].isdigit():
            with contextlib.suppress(ValueError, IndexError):
                holders.setdefault(int(parts[5].split(":")[2]), []).append(int(parts[4]))
    return holders


def shm_port_holders(lo: int, hi: int) -> Dict[int, List[int]]:
    """Fast DDS shared-memory ports ``lo <= port < hi`` in use: port -> the pids holding its
    lock file (``fastrtps_port<n>_el``; an empty list: in use, holder not known).

    Every Fast DDS participant with the shared-memory transport (rmw_fastrtps' default, and
    the only one for user data with LOCALHOST discovery) listens on such a port of its domain.
    """
    used: Dict[int, List[int]] = {}
    holders: Optional[Dict[int, List[int]]] = None
    for name in shm_files():
        if not (name.startswith("fastrtps_port") and name.endswith("_el")):
            continue
        digits = name[len("fastrtps_port"):-3]
        if not digits.isdigit() or not lo <= int(digits) < hi:
            continue
        path = SHM_DIR / name
        if not _lock_held(path):
            continue                    # left by a process that died: nobody listens
        if holders is None:
            holders = flock_holders()
        try:
            inode = path.stat().st_ino
        except OSError:
            continue
        used[int(digits)] = sorted(set(holders.get(inode, [])))
    return used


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
        """Start ``package``'s ``executable`` as ``label``, with ``ros_args`` after
        ``--ros-args``."""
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
        """The process ID of ``label``."""
        return self.procs[label].popen.pid

    def running(self, label: str) -> bool:
        """Whether ``label`` was started and is still running."""
        return label in self.procs and self.procs[label].popen.poll() is None

    def returncode(self, label: str) -> Optional[int]:
        """The exit code of ``label``; None while it runs."""
        return self.procs[label].popen.poll()

    def stderr(self, label: str) -> str:
        """What ``label`` wrote to stderr so far ("" if unknown or unreadable)."""
        try:
            return self.procs[label].stderr.read_text(errors="replace")
        except (KeyError, OSError):
            return ""

    def stdout(self, label: str) -> str:
        """What ``label`` wrote to stdout so far ("" if unknown or unreadable)."""
        try:
            return self.procs[label].stdout.read_text(errors="replace")
        except (KeyError, OSError):
            return ""

    def wait(self, label: str, timeout: float) -> int:
        """The exit code of ``label`` once it exits; :class:`RunTimeout` after ``timeout`` s."""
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
        if label not in self.procs:
            return None
        return self.stop_together([label], grace)[label]

    def stop_together(self, labels: Sequence[str], grace: float = 10.0
                      ) -> Dict[str, Optional[int]]:
        """:meth:`stop` for several processes at once, each escalation step on one deadline
        for all (an interrupted run ends in at most grace + 8 s, not that per process);
        label -> return code (None if it was never started)."""
        procs = [self.procs[label] for label in labels if label in self.procs]
        for sig, wait in ((signal.SIGINT, grace), (signal.SIGTERM, 3.0), (signal.SIGKILL, 5.0)):
            live = [p for p in procs if p.popen.poll() is None]
            if not live:
                break
            for proc in live:
                self._signal(proc, sig)
            deadline = time.monotonic() + wait
            for proc in live:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
        # (signals go only to a group whose leader is still unreaped: its id cannot have
        # been reused by an unrelated process)
        return {label: (self.procs[label].popen.poll() if label in self.procs else None)
                for label in labels}

    def kill_all(self) -> None:
        """SIGKILL every process group of the run, then reap each (up to 5 s apiece)."""
        for proc in self.procs.values():
            self._signal(proc, signal.SIGKILL)
        for proc in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.popen.wait(timeout=5.0)

    def close(self, grace: float = 3.0) -> None:
        """End every process still running (SIGINT first), then clean shared memory."""
        self.stop_together([label for label in self.procs if self.running(label)], grace)
        self.shm_removed += clean_fastdds_shm(self._shm_before)

    def __enter__(self) -> "ProcessGroup":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
