"""The main job's demonstration: step, sine sweep and hammer impulse, linear and nonlinear.

Each scenario runs on the in-process closed loop (and, when ROS is requested, over ROS 2 with
plant and controller as separate processes, see :mod:`tvc_estimator.ros.runner`); the plots
overlay the linear plant and the plant with a nonlinear effect switched on.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Dict, List, Tuple

import numpy as np

from tvc_controller.parameters import ControllerParameters
from tvc_controller.profiles import Profile
from tvc_common.trace import HammerBlow, Trace
from tvc_estimator.model.closed_loop import simulate
from tvc_common import paper
from tvc_plant_sim.parameters import PlantParameters
from tvc_controller.parameters import paper_controller_values

#: The nonlinear variant of the demonstration (Fig. 5 effects, magnitudes chosen to show).
NONLINEAR_EFFECTS = {"mount_backlash": 50e-6, "coulomb_friction": 300.0,
                     "static_friction": 400.0}


@dataclass(frozen=True)
class Scenario:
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
    return simulate(plant, ctrl, Profile.from_spec(scenario.profile), scenario.duration,
                    hammer=scenario.hammer)


def plot_scenario(scenario: Scenario, traces: Dict[str, Trace], path: str) -> None:
    import io

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tvc_common.output import atomic_write_bytes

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


def run_concealed_diagnosis(out: str, ctrl: ControllerParameters) -> List[str]:
    """On a rig with concealed effects: run the estimation experiments live over ROS and
    estimate the model from them; record the diagnosis suite live over ROS; diagnose the
    suite against the estimated model, blind (the effects above are printed only after the
    verdict)."""
    import contextlib
    import io
    import json

    from tvc_estimator.apps.cli import LIVE_SENSORS, estimate_main
    from tvc_estimator.diagnosis import generator
    from tvc_estimator.apps.diagnose import main as diagnose_main
    from tvc_estimator.ros.live import run_over_ros, run_protocols
    from tvc_estimator.experiments.protocols import all_protocols

    rig = PlantParameters(**LIVE_SENSORS, seed=11).with_(**HIDDEN_EFFECTS)
    written = []
    # 1. the paper's experiments, live (plant and controller composed in one process: 2.5x
    #    faster than three processes, the same topics and lockstep)
    t0 = time.monotonic()
    table = all_protocols()
    est_bags = run_protocols([p for n in ESTIMATION_EXPERIMENTS for p in table[n]],
                             os.path.join(out, "bags", "estimation"), rig, ctrl, composed=True)
    t_est_rec = time.monotonic() - t0
    est_dir = os.path.join(out, "estimate")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = estimate_main([*est_bags, "--out", est_dir])
    if code != 0:
        raise RuntimeError(f"tvc-estimate exited {code}: {buf.getvalue()[-500:]}")
    model = os.path.join(est_dir, "params.yaml")
    print(f"estimation on a rig with concealed effects: {len(est_bags)} experiments recorded "
          f"over ROS ({t_est_rec:.0f} s), estimated from the paper's model as prior:")
    keep = ("b1 ", "b2 ", "coulomb_friction", "spring_rate ", "spring_braced", "decrement")
    for line in buf.getvalue().splitlines():
        if line.strip().startswith(keep):
            print("  " + line.strip())
    written += [os.path.join(out, "bags", "estimation"), est_dir]
    # 2. the diagnosis suite, live (three processes, as every scenario above)
    bag_dir = os.path.join(out, "bags", "concealed")
    bags = []
    t0 = time.monotonic()
    for exp in generator.SUITE:
        bag = os.path.join(bag_dir, exp.name)
        run_over_ros(rig.with_(**dict(exp.rig)), ctrl, exp.profile, exp.duration, bag,
                     exp.hammer, exp.describe())
        bags.append(bag)
    t_rec = time.monotonic() - t0
    # 3. the diagnosis, against the estimated model
    json_path = os.path.join(out, "diagnosis.json")
    diag_dir = os.path.join(out, "diagnosis")
    code = diagnose_main(["--params", model, "--json", json_path, "--out", diag_dir,
                          "--quiet", *bags])
    if code != 0:
        raise RuntimeError(f"tvc-diagnose exited {code}")
    with open(json_path, encoding="utf-8") as fh:
        d = json.load(fh)
    with open(os.path.join(diag_dir, "diagnostics.json"), encoding="utf-8") as fh:
        extra = json.load(fh)
    print(f"diagnosis of {len(bags)} recordings made over ROS ({t_rec:.0f} s), against the "
          f"estimated model ({model}):")
    print(f"  verdict: {d['verdict']}")

    def pars(e):
        return ", ".join(f"{k} {v['value']:.4g} {v['unit']} [{v['ci95'][0]:.4g}, "
                         f"{v['ci95'][1]:.4g}]" for k, v in e["parameters"].items()
                         if v is not None and v.get("value") is not None and v.get("ci95"))

    for e in d["effects"]:
        print(f"  effect: {e['name']} at {e['where']}: {pars(e)}")
    for e in extra.get("below_fit_gate", []):
        print(f"  significant but below the fit gate: {e['name']} at {e['where']}: {pars(e)}")
    for name, sh in extra.get("linked_shifts", {}).items():
        print(f"  re-estimated with them: {name} {sh['from']:.6g} -> {sh['to']:.6g} "
              f"[{sh['ci95'][0]:.6g}, {sh['ci95'][1]:.6g}]")
    before, after = d["fit"]["before"], d["fit"]["after"]
    print("  held-out NRMSE before -> after: " + ", ".join(
        f"{k} {before[k]:.3g} -> {after.get(k, float('nan')):.3g}" for k in before))
    print(f"  plots and the fitted parameters: {diag_dir}")
    truth = {"b1": rig.b1, "b2": rig.b2, "spring_rate": rig.spring_rate}
    print(f"  (hidden in the rig: {HIDDEN_EFFECTS}; its linear part: "
          + ", ".join(f"{k} {v:.6g}" for k, v in truth.items()) + ")")
    return written + [json_path, diag_dir, bag_dir]


def run_demo(out: str, ros: bool = True, report: bool = True, diagnose: bool = True) -> int:
    """The README's first command. Returns the exit code."""
    from tvc_estimator.apps.cli import summarise_report
    from tvc_common.output import write_json

    os.makedirs(out, exist_ok=True)
    written: List[str] = []
    t_start = time.monotonic()
    if report:
        from tvc_estimator.model.report import model_report, plot_report

        rep = model_report()
        written += plot_report(rep, out)
        curves = rep.pop("_curves")
        write_json(os.path.join(out, "model_report.json"), {**rep, "curves": curves})
        written.append(os.path.join(out, "model_report.json"))
        s = summarise_report(rep)
        print("model report (linear model; simulated stepped sine agrees to "
              f"{s['simulation_check']['max_abs_db_error_vs_sampled_linear']:.1e} dB):")
        print(f"  resonance eq. 15: {s['resonance_f_n_hz']:.2f} Hz, zeta {s['resonance_zeta']:.3f}"
              f"; eq. 20 overestimates k by {s['eq20_k_error_percent']:.1f} %")
        print(f"  bandwidth x2/xc: {s['bandwidth_pendulum_hz']['no_dff']:.2f} Hz without DFF, "
              f"{s['bandwidth_pendulum_hz']['dff']:.2f} Hz with (paper: 5 Hz)")
        print(f"  resonant peak {s['resonant_peak_no_dff']['magnitude_db']:.1f} dB at "
              f"{s['resonant_peak_no_dff']['frequency_hz']:.1f} Hz; DFF cuts it by "
              f"{s['dff_peak_reduction_db']:.1f} dB (paper: 20 dB measured)")
    plant_lin = PlantParameters()
    plant_nl = plant_lin.with_(**NONLINEAR_EFFECTS)
    ctrl = ControllerParameters.from_mapping(paper_controller_values())
    summary: Dict[str, Dict[str, float]] = {}
    for sc in SCENARIOS:
        traces = {"linear": run_in_process(plant_lin, ctrl, sc),
                  "backlash+friction": run_in_process(plant_nl, ctrl, sc)}
        if ros:
            from tvc_estimator.ros.live import run_over_ros

            bag = os.path.join(out, "bags", sc.name)
            t0 = time.monotonic()
            ros_trace = run_over_ros(plant_nl, ctrl, sc.profile, sc.duration, bag,
                                     sc.hammer, {"experiment": "demo", "scenario": sc.name})
            wall = time.monotonic() - t0
            # the ROS path runs the same cores: it must reproduce the in-process run
            n = min(len(ros_trace.t), len(traces["backlash+friction"].t))
            diff = float(np.max(np.abs(ros_trace["actuator_position"][:n]
                                       - traces["backlash+friction"]["actuator_position"][:n])))
            print(f"  {sc.name}: over ROS (plant, controller, recorder as 3 processes) "
                  f"{sc.duration:.1f} sim s in {wall:.1f} s; max |x1 ROS - in-process| = "
                  f"{diff:.1e} m; bag {bag}")
            traces["backlash+friction, over ROS"] = ros_trace
            written.append(bag)
        path = os.path.join(out, f"demo_{sc.name}.png")
        plot_scenario(sc, traces, path)
        written.append(path)
        summary[sc.name] = {label: float(np.max(np.abs(tr["load_force"])))
                            for label, tr in traces.items()}
    if ros and diagnose:
        written += run_concealed_diagnosis(out, ctrl)
    print("demonstration, peak load-cell force [N]:")
    for name, peaks in summary.items():
        print(f"  {name:7s} " + ", ".join(f"{k} {v:.0f}" for k, v in peaks.items()))
    print(f"wrote ({time.monotonic() - t_start:.0f} s):")
    for p in written:
        print(f"  {p}")
    return 0
