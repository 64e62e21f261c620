"""Lockstep runs: plant, controller (and recorder) as separate processes in a ROS domain of
their own, the way ``ros2 run`` would start them; :func:`run_lockstep` is one run, start to
cleanup. Pure Python: rclpy is never imported here.

A run is given its parameters as files (the model's parameters file and an overrides file
written here), so the nodes' command lines are ``<exe> --ros-args --params-file ...``; the
plant writes its statistics to ``stats_file``; exit codes and those statistics come back in a
:class:`RunResult`. A run that does not finish within its wall timeout is killed and raises
:class:`~tvc_common.errors.RunTimeout`. Processes: :mod:`tvc_estimator.ros.processes`;
the domain and environment: :mod:`tvc_estimator.ros.domain`.
"""

from __future__ import annotations

import json
import math
import secrets
import signal
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

from tvc_common.errors import RunError, RunTimeout
from tvc_common.params_file import write_params_file
from tvc_estimator.ros.domain import allocate_domain_id, domain_users, isolated_env
from tvc_estimator.ros.processes import ProcessGroup

__all__ = ["NODES", "DOMAIN_TRIES", "RunResult", "LockstepRun", "run_lockstep"]

#: label -> (package, executable)
NODES: Dict[str, tuple] = {
    "plant": ("tvc_plant_sim", "plant_node"),
    "controller": ("tvc_controller", "controller_node"),
    "recorder": ("tvc_estimator", "recorder"),
}
#: leased domains tried before a run gives up because each had foreign participants
DOMAIN_TRIES = 5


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
        """The plant's lockstep rate, steps per wall second (0 if unknown)."""
        return float(self.plant_stats.get("steps_per_s", 0.0))


def _yaml_value(v: Any) -> Any:
    if isinstance(v, float) and math.isinf(v):
        return None if v > 0 else v        # null = +inf in the plant's fields
    return v


def _write_overrides(path: Path, sections: Mapping[str, Mapping[str, Any]]) -> None:
    write_params_file(str(path), {name: {k: _yaml_value(v) for k, v in values.items()}
                                  for name, values in sections.items() if values})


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
    ros_args : extra ``--ros-args`` per node label (``"plant"``, ``"controller"``,
        ``"recorder"``), after the parameters files: remappings, e.g. a relay in between.
    check_domain : before anything starts, look for participants already in the domain
        (:func:`~tvc_estimator.ros.domain.domain_users`): a leased domain that has some is
        given back for another (up to :data:`DOMAIN_TRIES`), a ``domain_id`` given here
        stops the run with one line (:class:`RunError`). Default: on, except with a
        ``group`` (its owner put there what is in it).
    """

    def __init__(self, params_file: Union[str, Path], duration: float, *,
                 profile: Union[None, str, Mapping[str, Any]] = None,
                 bag: Union[None, str, Path] = None,
                 plant_parameters: Optional[Mapping[str, Any]] = None,
                 controller_parameters: Optional[Mapping[str, Any]] = None,
                 description: Optional[Mapping[str, Any]] = None,
                 domain_id: Optional[int] = None, group: Optional[ProcessGroup] = None,
                 work_dir: Union[None, str, Path] = None, timeout: float = 120.0,
                 real_time: bool = False, composed: bool = False,
                 check_domain: Optional[bool] = None,
                 ros_args: Optional[Mapping[str, Sequence[str]]] = None):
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
        self.ros_args = {label: list(args) for label, args in (ros_args or {}).items()}
        unknown = sorted(set(self.ros_args) - set(NODES))
        if unknown:
            raise RunError(f"ros_args for {', '.join(unknown)}: the nodes are "
                           f"{', '.join(NODES)}")
        self._own_tmp = None
        if work_dir is None:
            self._own_tmp = tempfile.TemporaryDirectory(prefix="tvc_run_")
            work_dir = self._own_tmp.name
        self.work_dir = Path(work_dir)
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self._lease = None
        #: leased domains given back because others were in them: id -> who
        self.skipped_domains: Dict[int, List[str]] = {}
        check = group is None if check_domain is None else bool(check_domain)
        if group is not None:
            self.domain_id = int(group.env["ROS_DOMAIN_ID"])
            self.group = group
            self._own_group = False
        else:
            self.domain_id = self._domain(domain_id, check)
            self.group = ProcessGroup(isolated_env(self.domain_id, self.work_dir / "ros_log"),
                                      self.work_dir)
            self._own_group = True
        if check and group is not None:
            self._refuse_if_used(self.domain_id)
        self.stats_file = self.work_dir / "plant_stats.json"
        self._t0 = 0.0

    # ------------------------------------------------------------------ the domain
    @staticmethod
    def _refuse_if_used(domain_id: int) -> None:
        users = domain_users(domain_id)
        if users:
            raise RunError(f"ROS domain {domain_id} already has participants that are not "
                           f"this run's: {', '.join(users[:3])}"
                           f"{f' and {len(users) - 3} more' if len(users) > 3 else ''}; "
                           "stop them or give another domain (none: a leased one)")

    def _domain(self, domain_id: Optional[int], check: bool) -> int:
        """The run's domain: ``domain_id`` (refused if checked and in use), else a leased one
        without foreign participants (a used one is given back and another leased)."""
        if domain_id is not None:
            if check:
                self._refuse_if_used(int(domain_id))
            return int(domain_id)
        refused: Dict[int, Any] = {}
        try:
            for _ in range(DOMAIN_TRIES):
                lease = allocate_domain_id()
                users = domain_users(lease.domain_id) if check else []
                if not users:
                    self._lease = lease
                    self.skipped_domains = {d: u for d, (_, u) in refused.items()}
                    return lease.domain_id
                # held while the next is leased, so the allocator cannot hand it out again
                refused[lease.domain_id] = (lease, users)
        finally:
            for lease, _ in refused.values():
                lease.release()
        first = next(iter(refused.items()))
        raise RunError(f"ROS domains {', '.join(str(d) for d in refused)} (leased) all have "
                       f"participants that took no lease, e.g. {first[1][1][0]} in domain "
                       f"{first[0]}: stop them, or give them a domain the runner does not lease "
                       "(42, scripts/env.sh's, or 0)")

    # ------------------------------------------------------------------ control
    def start(self) -> "LockstepRun":
        """Write the run's parameter overrides, then start the recorder (if a bag is wanted),
        the controller and the plant (or both composed in one process); returns self."""
        overrides = self.work_dir / "run_params.yaml"
        # the run's identity, given to all three: only messages carrying it are the run's
        self.run_id = f"tvc-{secrets.token_hex(6)}"
        plant = {"duration": self.duration, "stats_file": str(self.stats_file),
                 "run_id": self.run_id,
                 "wait_for_recorder": self.bag is not None, "real_time": self.real_time,
                 "start_timeout": min(60.0, self.timeout)}
        plant.update(self.plant_parameters)
        controller = {"real_time": self.real_time, "run_id": self.run_id,
                      "wait_for_recorder": self.bag is not None}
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
            sections["tvc_recorder"] = {"output": str(self.bag), "run_id": self.run_id,
                                        "description": json.dumps(desc, sort_keys=True,
                                                                  default=str)}
        _write_overrides(overrides, sections)
        args = ["--params-file", str(self.params_file), "--params-file", str(overrides)]
        self._t0 = time.monotonic()
        extra = self.ros_args.get
        if self.bag is not None:
            self.group.start("recorder", *NODES["recorder"],
                             ["--params-file", str(overrides), *extra("recorder", [])])
        if self.composed:
            self.group.start_command("plant", [sys.executable, "-m", "tvc_estimator.ros.composed",
                                               "--ros-args", *args, *extra("plant", [])])
        else:
            self.group.start("controller", *NODES["controller"],
                             [*args, *extra("controller", [])])
            self.group.start("plant", *NODES["plant"], [*args, *extra("plant", [])])
        self.node_args = {"plant": [*args, *extra("plant", [])],
                          "controller": [*args, *extra("controller", [])]}
        return self

    #: after :meth:`start`: each node's ``--ros-args`` (label -> list), e.g. to start a
    #: killed controller again with the same parameters
    node_args: Dict[str, List[str]]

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
            how = f"was killed by {signal.Signals(-rc).name}" if rc < 0 else f"exited {rc}"
            raise RunError(f"plant_node {how}: {self._tail('plant')}")
        if self.bag is not None and codes.get("recorder") not in (0, None):
            raise RunError(f"recorder exited {codes['recorder']}: {self._tail('recorder')}")
        return RunResult(bag=self.bag, plant_stats=stats, returncodes=codes, logs=logs,
                         wall_s=wall, domain_id=self.domain_id, work_dir=self.work_dir)

    def close(self) -> None:
        """End the run's processes (if it owns the group) and release its domain ID."""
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
