"""Command lines of the suite. Each prints one clear line and exits non-zero on bad input."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import List, Optional, Sequence

from tvc_common.errors import fail
from tvc_common.output import json_safe, write_json


class UsageError(ValueError):
    """Input a command cannot use; the message is the one line the user sees."""


def _load_models(params_file: Optional[str]):
    from tvc_controller.parameters import ControllerParameters
    from tvc_common.params_file import CONTROLLER_SECTION, PLANT_SECTION, load_params_file
    from tvc_plant_sim.parameters import PlantParameters
    from tvc_controller.parameters import paper_controller_values

    if params_file is None:
        return PlantParameters(), ControllerParameters.from_mapping(paper_controller_values())
    sections = load_params_file(params_file)
    plant = PlantParameters.from_mapping(sections.get(PLANT_SECTION, {}), where=params_file)
    ctrl_values = {**paper_controller_values(), **sections.get(CONTROLLER_SECTION, {})}
    return plant, ControllerParameters.from_mapping(ctrl_values)


def model_report_main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="tvc-model-report",
        description="Reproduce the paper's model results: resonance (eq. 15), closed-loop "
                    "bandwidth, resonant peak without and with DFF, stability margins, and "
                    "the same from the in-process simulation (stepped sine). Prints JSON, "
                    "writes report.json and Bode plots.",
        epilog="example: tvc-model-report --out out/model   "
               "(or --params my_rig.yaml --no-sim for the linear figures only)")
    parser.add_argument("--out", default="out/model", help="output directory (default out/model)")
    parser.add_argument("--params", help="parameters YAML (ROS 2 params format); default: paper")
    parser.add_argument("--no-sim", action="store_true",
                        help="skip the in-process stepped-sine check (faster)")
    args = parser.parse_args(argv)
    from tvc_controller.parameters import InvalidParameter as CtrlInvalid
    from tvc_common.errors import InvalidParameter

    try:
        plant, ctrl = _load_models(args.params)
    except (InvalidParameter, CtrlInvalid) as exc:
        return fail(str(exc))
    from tvc_estimator.model.report import model_report, plot_report

    report = model_report(plant, ctrl, simulate_check=not args.no_sim)
    plots = plot_report(report, args.out)
    curves = report.pop("_curves")
    write_json(os.path.join(args.out, "report.json"), {**report, "curves": curves})
    summary = summarise_report(report)
    print(json.dumps(json_safe(summary), indent=2))
    print(f"wrote {os.path.join(args.out, 'report.json')} and {', '.join(plots)}")
    return 0


def summarise_report(r: dict) -> dict:
    """The figures a reader compares with the paper, SI with paper units beside."""
    from tvc_common.paper import UNIT_TO_SI

    res = r["resonance_eq15"]
    out = {
        "resonance_f_n_hz": res["f_n"], "resonance_zeta": res["zeta"],
        "eq20_k_error_percent": res["eq20_error_percent"],
        "bandwidth_pendulum_hz": {"no_dff": r["no_dff"]["bandwidth_pendulum_hz"],
                                  "dff": r["dff"]["bandwidth_pendulum_hz"]},
        "bandwidth_actuator_hz": {"no_dff": r["no_dff"]["bandwidth_actuator_hz"],
                                  "dff": r["dff"]["bandwidth_actuator_hz"]},
        "resonant_peak_no_dff": r["no_dff"]["resonant_peak_pendulum"],
        "dff_at_that_frequency_db": r["dff"]["pendulum_db_at_no_dff_resonance"],
        "dff_peak_reduction_db": r["dff_peak_reduction_db"],
        "phase_margin_deg": {"no_dff": r["no_dff"]["margins"]["phase_margin_deg"],
                             "dff": r["dff"]["margins"]["phase_margin_deg"]},
        "gain_margin_db": {"no_dff": r["no_dff"]["margins"]["gain_margin_db"],
                           "dff": r["dff"]["margins"]["gain_margin_db"]},
        "current_loop": {k: r["current_loop"][k] for k in
                         ("analog_pm_deg", "digital_pm_deg", "analog_crossover_hz")},
        "spring_rate": {"true_N_per_m": res["true_spring_rate_N_per_m"],
                        "true_lb_per_in": res["true_spring_rate_N_per_m"] / UNIT_TO_SI["lb/in"],
                        "eq20_N_per_m": res["eq20_spring_rate_N_per_m"],
                        "eq20_lb_per_in": res["eq20_spring_rate_N_per_m"] / UNIT_TO_SI["lb/in"]},
        "paper_claims": r["paper_claims"],
        "note": "null margin = infinite (no phase crossover)",
    }
    sc = r.get("simulation_check")
    if sc:
        out["simulation_check"] = {
            "max_abs_db_error_vs_sampled_linear": max(sc["no_dff"]["max_abs_db_error"],
                                                      sc["dff"]["max_abs_db_error"]),
            "max_abs_deg_error_vs_sampled_linear": max(sc["no_dff"]["max_abs_deg_error"],
                                                       sc["dff"]["max_abs_deg_error"]),
            "digital_vs_continuous_max_db": max(
                sc[k][n]["digital_vs_continuous_max_db"] for k in ("no_dff", "dff")
                for n in ("pendulum_position",)),
            "dff_peak_reduction_db": sc["dff_peak_reduction_db"],
        }
    return out


def demo_main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="tvc-demo",
        description="The main job: model report, then a demonstration of the closed loop "
                    "(position step, sine sweep, hammer impulse), each without and with a "
                    "nonlinear effect (mount backlash and Coulomb friction). Runs over ROS 2 "
                    "(plant and controller as separate processes, recorded to a bag) unless "
                    "--in-process is given. Writes plots and prints where they are.",
        epilog="example: tvc-demo --out out/demo    (tvc-demo --in-process for no ROS)")
    parser.add_argument("--out", default="out/demo", help="output directory (default out/demo)")
    parser.add_argument("--in-process", action="store_true",
                        help="run plant and controller cores in this process, no ROS")
    parser.add_argument("--skip-report", action="store_true", help="skip the model report")
    args = parser.parse_args(argv)
    try:
        from tvc_estimator.apps.demo import run_demo

        return run_demo(args.out, ros=not args.in_process, report=not args.skip_report)
    except UsageError as exc:
        return fail(str(exc))


def estimate_main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="tvc-estimate",
        description="Estimate the model's parameters from recorded experiments (bags or .npz "
                    "traces), the paper's way: masses from design data, friction from the "
                    "triangle runs, its split from the decrement or the load cell, the spring "
                    "rate braced or from the resonance (eq. 16, with eq. 20 beside). Writes "
                    "params.yaml (loads into the plant sim), summary.json and plots. One line "
                    "per unusable input on stderr; the others are still used.",
        epilog="examples: tvc-estimate bags/est/*/ --design src/tvc_plant_sim/config/"
               "rig_design.yaml --out out/estimate\n"
               "          tvc-estimate --live --rig my_rig.yaml --out out/live   "
               "(runs every experiment over ROS first, one bag each in OUT/bags)",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("recordings", nargs="*", help="bag directories, .mcap or .npz files")
    parser.add_argument("--live", action="store_true",
                        help="run the experiments over ROS 2 first (plant, controller and "
                             "recorder as processes), then estimate from their bags")
    parser.add_argument("--rig", help="with --live: the simulated rig's parameters YAML "
                                      "(default: the paper's rig with the issue's sensor "
                                      "imperfections)")
    parser.add_argument("--experiments", nargs="+", metavar="NAME",
                        help="with --live: only these (friction decrement spring_braced "
                             "resonance verification hammer reversal)")
    parser.add_argument("--composed", action="store_true",
                        help="with --live: plant and controller in one process (faster)")
    parser.add_argument("--out", default="out/estimate", help="output directory")
    parser.add_argument("--params", help="prior model (parameters YAML); default: the paper's")
    parser.add_argument("--design", help="design-data YAML for eq. 1, 2, 8 (masses)")
    parser.add_argument("--mapping", help="mapping YAML for recordings with other topics")
    args = parser.parse_args(argv)
    from tvc_controller.parameters import InvalidParameter as CtrlInvalid
    from tvc_estimator.experiments.campaign import (Run, estimate_parameters, provenance,
                                                    updated_model)
    from tvc_estimator.experiments.campaign_report import write_outputs
    from tvc_estimator.experiments.result import ExperimentError
    from tvc_common.errors import RecordingError
    from tvc_estimator.recording.reader import load_recording
    from tvc_common.errors import InvalidParameter

    try:
        prior, ctrl = _load_models(args.params)
        design = None
        if args.design:
            import yaml

            try:
                with open(args.design, encoding="utf-8") as fh:
                    design = yaml.safe_load(fh)
            except OSError as exc:
                return fail(f"{args.design}: cannot read design data ({exc.strerror})")
            except yaml.YAMLError:
                return fail(f"{args.design}: design data is not valid YAML")
            if not isinstance(design, dict):
                return fail(f"{args.design}: design data must be a mapping of names to values")
    except (InvalidParameter, CtrlInvalid) as exc:
        return fail(str(exc))
    if not args.recordings and not args.live:
        return fail("give recordings (bags, .npz) or --live; see --help")
    recordings = list(args.recordings)
    if args.live:
        try:
            recordings += _live_runs(args, ctrl)
        except Exception as exc:  # a failed run: one line, not a traceback
            return fail(f"live run failed: {' '.join(str(exc).split())}", 1)
    runs, bad = [], 0
    for path in recordings:
        try:
            runs.append(Run(path, load_recording(path, args.mapping)))
        except RecordingError as exc:
            print(f"error: {exc}", file=sys.stderr)
            bad += 1
    if not runs and not design:
        return fail("no usable recording", 1)
    try:
        rep = estimate_parameters(runs, prior, design)
    except ExperimentError as exc:
        return fail(f"{args.design or 'design data'}: {exc}")
    for line in rep.errors:
        print(f"error: {line}", file=sys.stderr)
    bad += len(rep.errors)
    updated = updated_model(prior, rep)
    params_text = open(args.params, encoding="utf-8").read() if args.params else ""
    prov = provenance([r.source for r in runs], params_text)
    written = write_outputs(rep, args.out, prior, updated, ctrl.to_mapping(), prov, ctrl)
    rows = []
    for name, p in rep.parameters.items():
        rows.append(f"  {name:18s} {p['value']:12.6g} {p['unit']:6s} "
                    f"95% [{p['ci95'][0]:.6g}, {p['ci95'][1]:.6g}]  ({p['source']})")
    print("estimates:")
    print("\n".join(rows) if rows else "  (none)")
    print("experiments:")
    for name, results in rep.results.items():
        for r in results:
            print(f"  {name}: {'' if r.ok else 'NOT USABLE: '}{r.message}")
    print("wrote " + ", ".join(written))
    return 1 if bad else 0


#: The issue's sensor imperfections, for a simulated rig run live.
LIVE_SENSORS = dict(current_noise=0.15, current_offset=0.3, load_noise=40.0, resolver_bits=12,
                    position_noise=5e-6)


def _live_runs(args, ctrl) -> List[str]:
    from tvc_estimator.ros.live import run_protocols, terminal_progress
    from tvc_estimator.experiments.protocols import all_protocols
    from tvc_plant_sim.parameters import PlantParameters

    if args.rig:
        rig, _ = _load_models(args.rig)
    else:
        rig = PlantParameters(**LIVE_SENSORS)
    table = all_protocols()
    names = args.experiments or list(table)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise UsageError(f"unknown experiment(s) {', '.join(unknown)}; "
                         f"choose from {', '.join(table)}")
    protos = [p for n in names for p in table[n]]
    return run_protocols(protos, os.path.join(args.out, "bags"), rig, ctrl,
                         composed=args.composed, progress=terminal_progress)
