"""The main job, in stages that return their results (``tvc-demo`` prints them).

1. the model report (:mod:`tvc_estimator.model.report`);
2. the demonstration: step, sine sweep and hammer impulse, each on the in-process closed loop
   with the linear plant and with a nonlinear effect switched on (and, when ROS is requested,
   that nonlinear plant over ROS 2 with plant and controller as separate processes, see
   :mod:`tvc_estimator.ros.runner`); the plots overlay them;
3. over ROS, a rig with concealed effects: the paper's estimation experiments and the model
   estimated from them (:mod:`tvc_estimator.experiments.campaign`), then the diagnosis suite
   diagnosed against that model, blind (:mod:`tvc_estimator.apps.diagnose`).
"""

from __future__ import annotations

import io
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from tvc_common import paper
from tvc_common.output import atomic_write_bytes
from tvc_common.trace import HammerBlow, Trace
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.apps.diagnose import diagnose_pendulum, write_pendulum_diagnosis
from tvc_estimator.diagnosis import generator
from tvc_estimator.experiments.campaign import Campaign, estimate_campaign, load_runs
from tvc_estimator.experiments.campaign_report import write_outputs
from tvc_estimator.experiments.protocols import LIVE_SENSORS, all_protocols
from tvc_estimator.model.closed_loop import simulate
from tvc_estimator.model.paper_params import load_models
from tvc_estimator.model.report import model_report, summarise_report, write_report
from tvc_estimator.ros.live import run_over_ros, run_protocols
from tvc_plant_sim.parameters import PlantParameters

#: The nonlinear variant of the demonstration (Fig. 5 effects, magnitudes chosen to show).
NONLINEAR_EFFECTS = {"mount_backlash": 50e-6, "coulomb_friction": 300.0,
                     "static_friction": 400.0}


@dataclass(frozen=True)
class Scenario:
    """One demonstration run: its name, plot title, the controller's profile (spec dict),
    duration [s] and hammer blows."""

    name: str
    title: str
    profile: dict
    duration: float
    hammer: Tuple[HammerBlow, ...] = ()


SCENARIOS = (
    Scenario("step", "Position step of 0.1 in", {
        "kind": "step", "mode": "position", "amplitude": 0.1 * paper.INCH, "t_start": 0.05},
        0.8),
    Scenario("sweep", "Position sine sweep 1-40 Hz, 0.02 in", {
        "kind": "chirp", "mode": "position", "amplitude": 0.02 * paper.INCH, "f0": 1.0,
        "f1": 40.0, "duration": 3.0, "t_start": 0.05}, 3.1),
    Scenario("hammer", "Hammer impulse, 2 kN peak, 2 ms, position held", {
        "kind": "hold", "mode": "position"}, 0.5, (HammerBlow(0.05, 2000.0, 2.0e-3),)),
)


def run_in_process(plant: PlantParameters, ctrl: ControllerParameters,
                   scenario: Scenario) -> Trace:
    """The closed loop of ``scenario`` simulated in process (no ROS) over its duration."""
    return simulate(plant, ctrl, Profile.from_spec(scenario.profile), scenario.duration,
                    hammer=scenario.hammer)


def plot_scenario(scenario: Scenario, traces: Dict[str, Trace], path: str) -> None:
    """Positions, load force, current and voltage of each trace over time, one PNG."""
    # matplotlib only when plotting: it is slow to import, and its backend must be chosen
    # before pyplot is imported
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(8, 8))
    for label, tr in traces.items():
        axes[0].plot(tr.t, tr["actuator_position"] * 1e3, label=f"x1 {label}")
        axes[0].plot(tr.t, tr["pendulum_position"] * 1e3, "--", label=f"x2 {label}")
        axes[1].plot(tr.t, tr["load_force"] * 1e-3, label=label)
        axes[2].plot(tr.t, tr["motor_current"], label=label)
        axes[3].plot(tr.t, tr["motor_voltage"], label=label)
    first = next(iter(traces.values()))
    axes[0].plot(first.t, first["position_command"] * 1e3, "k:", lw=1, label="command")
    axes[0].set_ylabel("position [mm]")
    axes[1].set_ylabel("load force [kN]")
    axes[2].set_ylabel("current [A]")
    axes[3].set_ylabel("voltage [V]")
    axes[3].set_xlabel("time [s]")
    axes[0].set_title(scenario.title)
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


#: What the main job hides in its rig for the diagnosis to find: concealed magnitudes (the
#: 0.1 in sweep barely shows 5 um of play or 150 N of friction beside 25 kN peak forces).
HIDDEN_EFFECTS = {"coulomb_friction": 150.0, "mount_backlash": 5e-6}

#: The paper's estimation experiments the main job runs on that rig before diagnosing: they
#: give the linear model (friction, spring rate) the diagnosis then starts from.
ESTIMATION_EXPERIMENTS = ("friction", "spring_braced", "resonance", "decrement")

#: What the main job shows of that estimation: the linear model the diagnosis starts from,
#: and the two experiments that say why (the overdamped swing, the braced test's dead band).
SHOWN_ESTIMATES = ("b1", "b2", "coulomb_friction", "spring_rate")
SHOWN_EXPERIMENTS = ("spring_braced", "decrement")


# ------------------------------------------------------------------------------------------
# the stages
# ------------------------------------------------------------------------------------------

@dataclass
class ReportStage:
    """1. The model report: its summary (:func:`~tvc_estimator.model.report.summarise_report`)
    and the files written."""

    summary: Dict[str, Any]
    written: List[str]


def report_stage(out: str) -> ReportStage:
    """The paper's model report: Bode plots and ``model_report.json`` in ``out``."""
    rep = model_report()
    written = write_report(rep, out, "model_report.json")
    return ReportStage(summarise_report(rep), written)


@dataclass
class RosCheck:
    """A scenario run over ROS, against the same run in process."""

    bag: str
    wall_s: float
    max_abs_x1_difference_m: float


@dataclass
class ScenarioRun:
    """2. One scenario: the peak load-cell force of each variant, its plot, the ROS check."""

    scenario: Scenario
    peaks: Dict[str, float]
    plot: str
    ros: Optional[RosCheck] = None


def scenario_stage(sc: Scenario, plant_lin: PlantParameters, plant_nl: PlantParameters,
                   ctrl: ControllerParameters, out: str, ros: bool) -> ScenarioRun:
    """The scenario in process on the linear and the nonlinear plant, and (``ros``) the
    nonlinear plant over ROS; the plot ``demo_<name>.png`` of all of them."""
    traces = {"linear": run_in_process(plant_lin, ctrl, sc),
              "backlash+friction": run_in_process(plant_nl, ctrl, sc)}
    check = None
    if ros:
        bag = os.path.join(out, "bags", sc.name)
        t0 = time.monotonic()
        ros_trace = run_over_ros(plant_nl, ctrl, sc.profile, sc.duration, bag,
                                 sc.hammer, {"experiment": "demo", "scenario": sc.name})
        wall = time.monotonic() - t0
        # the ROS path runs the same cores: it must reproduce the in-process run
        n = min(len(ros_trace.t), len(traces["backlash+friction"].t))
        diff = float(np.max(np.abs(ros_trace["actuator_position"][:n]
                                   - traces["backlash+friction"]["actuator_position"][:n])))
        traces["backlash+friction, over ROS"] = ros_trace
        check = RosCheck(bag, wall, diff)
    path = os.path.join(out, f"demo_{sc.name}.png")
    plot_scenario(sc, traces, path)
    peaks = {label: float(np.max(np.abs(tr["load_force"]))) for label, tr in traces.items()}
    return ScenarioRun(sc, peaks, path, check)


def concealed_rig() -> PlantParameters:
    """The rig of stage 3: the issue's sensor imperfections and :data:`HIDDEN_EFFECTS`."""
    return PlantParameters(**LIVE_SENSORS, seed=11).with_(**HIDDEN_EFFECTS)


@dataclass
class ConcealedEstimation:
    """3a. The paper's experiments recorded over ROS on the concealed rig, and the model
    estimated from them (the paper's model as prior)."""

    bags: List[str]
    recording_s: float
    campaign: Campaign
    directory: str              # the estimation's outputs (params.yaml, summary.json, plots)
    model: str                  # its params.yaml
    bag_dir: str


def estimate_concealed(out: str, rig: PlantParameters,
                       ctrl: ControllerParameters) -> ConcealedEstimation:
    """Run :data:`ESTIMATION_EXPERIMENTS` live (plant and controller composed in one process:
    2.5x faster than three processes, the same topics and lockstep) and estimate the model
    from their bags into ``out/estimate``, as tvc-estimate would. Raises RuntimeError if a
    recording or run is unusable."""
    t0 = time.monotonic()
    table = all_protocols()
    bag_dir = os.path.join(out, "bags", "estimation")
    bags = run_protocols([p for n in ESTIMATION_EXPERIMENTS for p in table[n]], bag_dir, rig,
                         ctrl, composed=True)
    recording_s = time.monotonic() - t0
    est_dir = os.path.join(out, "estimate")
    runs, unreadable = load_runs(bags)
    if not runs:
        raise RuntimeError("estimation: no usable recording: " + "; ".join(unreadable))
    prior, paper_ctrl, _ = load_models(None)
    campaign = estimate_campaign(runs, prior)
    write_outputs(campaign, est_dir, paper_ctrl)
    errors = unreadable + campaign.report.errors
    if errors:
        raise RuntimeError("estimation: unusable recordings: " + "; ".join(errors))
    return ConcealedEstimation(bags, recording_s, campaign, est_dir,
                               os.path.join(est_dir, "params.yaml"), bag_dir)


@dataclass
class ConcealedDiagnosis:
    """3b. The diagnosis suite recorded over ROS on the concealed rig, diagnosed against the
    estimated model; and, for after the verdict, what the rig hid."""

    bags: List[str]
    recording_s: float
    model: str
    contract: Dict[str, Any]          # as in diagnosis.json
    diagnostics: Dict[str, Any]       # as in diagnosis/diagnostics.json
    json_path: str
    directory: str
    bag_dir: str
    hidden: Dict[str, float] = field(default_factory=dict)
    truth: Dict[str, float] = field(default_factory=dict)   # the rig's linear part


def diagnose_concealed(out: str, rig: PlantParameters, ctrl: ControllerParameters,
                       model: str) -> ConcealedDiagnosis:
    """Record :data:`~tvc_estimator.diagnosis.generator.SUITE` over ROS (three processes, as
    every scenario) and diagnose it against ``model`` (a parameters file), writing
    ``out/diagnosis.json`` and ``out/diagnosis/`` as tvc-diagnose would."""
    bag_dir = os.path.join(out, "bags", "concealed")
    bags = []
    t0 = time.monotonic()
    for exp in generator.SUITE:
        bag = os.path.join(bag_dir, exp.name)
        run_over_ros(rig.with_(**dict(exp.rig)), ctrl, exp.profile, exp.duration, bag,
                     exp.hammer, exp.describe())
        bags.append(bag)
    recording_s = time.monotonic() - t0
    json_path = os.path.join(out, "diagnosis.json")
    diag_dir = os.path.join(out, "diagnosis")
    result = diagnose_pendulum(bags, model)
    write_pendulum_diagnosis(result, json_path, diag_dir)
    return ConcealedDiagnosis(
        bags, recording_s, model, result.contract(), result.diagnostics(), json_path,
        diag_dir, bag_dir, dict(HIDDEN_EFFECTS),
        {"b1": rig.b1, "b2": rig.b2, "spring_rate": rig.spring_rate})


# ------------------------------------------------------------------------------------------
# the main job
# ------------------------------------------------------------------------------------------

@dataclass
class DemoResult:
    """The demonstration's peak load-cell force per scenario and variant [N], every path
    written, and how long it all took."""

    peaks: Dict[str, Dict[str, float]]
    written: List[str]
    elapsed_s: float


def run_demo(out: str, ros: bool = True, report: bool = True, diagnose: bool = True,
             progress: Optional[Callable[[object], None]] = None) -> DemoResult:
    """The README's first command: the stages in turn, each handed to ``progress`` as it
    finishes (:class:`ReportStage`, :class:`ScenarioRun`, :class:`ConcealedEstimation`,
    :class:`ConcealedDiagnosis`). Stage 3 needs ``ros``."""
    emit = progress or (lambda stage: None)
    os.makedirs(out, exist_ok=True)
    written: List[str] = []
    t_start = time.monotonic()
    if report:
        stage = report_stage(out)
        emit(stage)
        written += stage.written
    plant_lin = PlantParameters()
    plant_nl = plant_lin.with_(**NONLINEAR_EFFECTS)
    ctrl = ControllerParameters.from_mapping(paper_controller_values())
    peaks: Dict[str, Dict[str, float]] = {}
    for sc in SCENARIOS:
        run = scenario_stage(sc, plant_lin, plant_nl, ctrl, out, ros)
        emit(run)
        if run.ros is not None:
            written.append(run.ros.bag)
        written.append(run.plot)
        peaks[sc.name] = run.peaks
    if ros and diagnose:
        rig = concealed_rig()
        est = estimate_concealed(out, rig, ctrl)
        emit(est)
        dia = diagnose_concealed(out, rig, ctrl, est.model)
        emit(dia)
        written += [est.bag_dir, est.directory, dia.json_path, dia.directory, dia.bag_dir]
    return DemoResult(peaks, written, time.monotonic() - t_start)
