"""Experiments run live over ROS 2: plant, controller and recorder as separate processes.

Each protocol (:mod:`tvc_estimator.experiments.protocols`) becomes one lockstep run and one
bag: the rig configuration and the controller's parameters go into the run's parameters file,
the profile into the controller (evaluated at every sample's stamp), the hammer blows into the
plant's ``hammer_schedule``, and the protocol's description into the bag
(``/tvc/description``).
The bag is then read back like any recording, so a live run and a replayed bag are analysed
by exactly the same code.

Interrupted (SIGINT, or SIGTERM turned into it by :func:`interrupt_on_sigterm`), the run's
processes are stopped (the plant ends its run, the recorder closes the bag), the partial bag
is renamed ``<bag>.interrupted`` so no later step takes it for a whole run, and
:class:`RunInterrupted` says so in one line.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import tempfile
import time
from typing import Dict, Iterator, List, Mapping, Optional, Sequence

from tvc_common.errors import RunError
from tvc_common.params_file import CONTROLLER_SECTION, PLANT_SECTION, write_params_file
from tvc_common.progress import Progress
from tvc_common.trace import HammerBlow, Trace
from tvc_controller.parameters import ControllerParameters
from tvc_estimator.experiments.protocols import Protocol
from tvc_estimator.recording.reader import load_recording
from tvc_estimator.recording.recover import RecoverError, recover
from tvc_estimator.ros.runner import run_lockstep
from tvc_plant_sim.parameters import PlantParameters

#: the suffix given to the bag of a run that was interrupted
INTERRUPTED_SUFFIX = ".interrupted"


class RunInterrupted(RunError):
    """A live run was interrupted (SIGINT/SIGTERM); the message says where its bag went."""


@contextlib.contextmanager
def interrupt_on_sigterm() -> Iterator[None]:
    """Within the block SIGTERM raises KeyboardInterrupt in the main thread, as SIGINT does,
    so a terminated live run stops its processes and marks its bag instead of dying
    silently; the previous handler is back afterwards."""
    def _raise(signum, frame):
        raise KeyboardInterrupt
    previous = signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _mark_interrupted(bag: str) -> Optional[str]:
    """Rename a partial bag to ``bag + INTERRUPTED_SUFFIX`` (replacing an older one)."""
    if not os.path.exists(bag):
        return None
    marked = bag.rstrip(os.sep) + INTERRUPTED_SUFFIX
    if os.path.exists(marked):
        shutil.rmtree(marked)
    os.replace(bag, marked)
    try:
        # a recorder stopped before it closed the file leaves a bag without its summary:
        # made readable in place (tvc-bag-recover's recovery), the original kept beside it
        recover(marked)
    except RecoverError:
        pass                # said when the bag is read
    return marked


def _params_file(directory: str, plant: PlantParameters, ctrl: ControllerParameters) -> str:
    path = os.path.join(directory, "run_model.yaml")
    write_params_file(path, {PLANT_SECTION: plant.to_mapping(),
                             CONTROLLER_SECTION: ctrl.to_mapping()})
    return path


def run_over_ros(plant: PlantParameters, ctrl: ControllerParameters, profile: Optional[dict],
                 duration: float, bag: str, hammer: Sequence[HammerBlow] = (),
                 description: Optional[Mapping] = None, composed: bool = False,
                 timeout: Optional[float] = None) -> Trace:
    """One lockstep run recorded to ``bag``; returns the recording as a :class:`Trace`."""
    os.makedirs(os.path.dirname(os.path.abspath(bag)) or ".", exist_ok=True)
    if os.path.exists(bag):
        shutil.rmtree(bag)
    with tempfile.TemporaryDirectory(prefix="tvc_live_") as tmp:
        params = _params_file(tmp, plant, ctrl)
        schedule = json.dumps([{"t": b.t, "peak": b.peak, "duration": b.duration}
                               for b in hammer])
        # generous: the slowest measured lockstep rate with a recorder was ~1000 steps/s
        wall = timeout if timeout is not None else 60.0 + 2.0 * duration / ctrl.period / 1000.0
        run_lockstep(params, duration, profile=profile, bag=bag,
                     plant_parameters={"hammer_schedule": schedule} if hammer else None,
                     description=dict(description or {}), composed=composed, timeout=wall,
                     work_dir=os.path.join(tmp, "run"))
    return load_recording(bag)


def run_protocol(protocol: Protocol, bag: str, plant: PlantParameters,
                 ctrl: ControllerParameters, composed: bool = False) -> Trace:
    """A protocol live: its rig overrides on ``plant``, recorded to ``bag``."""
    return run_over_ros(plant.with_(**protocol.rig), ctrl, protocol.profile, protocol.duration,
                        bag, protocol.hammer, protocol.describe(), composed=composed)


def run_protocols(protocols: Sequence[Protocol], bag_dir: str, plant: PlantParameters,
                  ctrl: ControllerParameters, composed: bool = False,
                  progress: Optional[Progress] = None) -> List[str]:
    """Every protocol in turn, one bag each under ``bag_dir``; returns the bag paths.

    ``progress`` (:func:`campaign_progress`) shows the run under way, the runs done and the
    time left on a terminal, and one line per finished run above it."""
    bags = []
    counts: Dict[str, int] = {}
    for p in protocols:
        i = counts.get(p.experiment, 0)
        counts[p.experiment] = i + 1
        bag = os.path.join(bag_dir, f"{p.experiment}_{i}")
        t0 = time.monotonic()
        if progress is not None:
            progress.start(f"{p.experiment} [{p.description}]", work=run_work(p))
        try:
            run_protocol(p, bag, plant, ctrl, composed=composed)
        except KeyboardInterrupt:
            # run_lockstep's cleanup has stopped the processes: the recorder closed the bag
            marked = _mark_interrupted(bag)
            where = f"its partial bag is {marked}" if marked else "no bag was written"
            raise RunInterrupted(
                f"interrupted during {p.experiment} ({p.description}): {where}; "
                f"{len(bags)} complete bag(s) before it in {bag_dir}") from None
        if progress is not None:
            progress.log(f"{p.experiment} [{p.description}]: {p.duration:.1f} sim s in "
                         f"{time.monotonic() - t0:.1f} s -> {bag}", tty_only=True)
            progress.done()
        bags.append(bag)
    return bags


#: A run's start and stop (processes, discovery, bag close) in simulated seconds of the
#: lockstep's wall time: fitted to three composed runs here (4.0, 2.6, 4.1 sim s in 22.7,
#: 19.0, 29.6 s: about 5.4 s + 5.2 s per sim s), the weight every run has beyond its duration.
RUN_OVERHEAD_SIM_S = 1.0


def run_work(protocol: Protocol) -> float:
    """A run's weight in the time left of :func:`campaign_progress`: its simulated seconds
    and :data:`RUN_OVERHEAD_SIM_S`."""
    return protocol.duration + RUN_OVERHEAD_SIM_S


def campaign_progress(protocols: Sequence[Protocol], quiet: bool = False) -> Progress:
    """The progress of a live campaign on stderr (a terminal only): runs done of all, time
    elapsed and left, each run weighed by :func:`run_work` (the lockstep's wall time grows
    with the simulated duration)."""
    return Progress(len(protocols), label="live runs", quiet=quiet,
                    work=sum(run_work(p) for p in protocols))
