"""Command lines of the suite: ``tvc-model-report``, ``tvc-estimate``, ``tvc-demo``.

Each parses its arguments, calls the library (:mod:`tvc_estimator.model.report`,
:mod:`tvc_estimator.experiments.campaign`, :mod:`tvc_estimator.apps.demo`), prints what it
returns and exits non-zero with one clear line on bad input.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import List, Optional, Sequence

from tvc_common.errors import ArgumentParser, InvalidParameter, OutputError, RecordingError, fail
from tvc_common.output import StagedOutput, json_safe, output_directory
from tvc_controller.parameters import ControllerParameters
from tvc_estimator.apps import demo
from tvc_estimator.apps.report_page import (
    command_line,
    estimate_page,
    read_figures,
    write_page,
)
from tvc_estimator.experiments.campaign import (
    Campaign,
    estimate_campaign,
    load_design_data,
    load_names,
    load_runs,
    recording_findings,
)
from tvc_estimator.experiments.campaign_report import (
    experiment_line,
    parameter_line,
    unusable_results,
    write_outputs,
)
from tvc_estimator.experiments.protocols import LIVE_SENSORS, all_protocols
from tvc_estimator.experiments.result import ExperimentError
from tvc_estimator.model.paper_params import load_models, prior_line
from tvc_estimator.model.report import model_report, summarise_report, write_report
from tvc_estimator.recording.configuration import configuration_line
from tvc_estimator.ros.live import (
    RunInterrupted,
    campaign_progress,
    interrupt_on_sigterm,
    run_protocols,
)
from tvc_plant_sim.parameters import PlantParameters


class UsageError(ValueError):
    """Input a command cannot use; the message is the one line the user sees."""


# ------------------------------------------------------------------------------------------
# tvc-model-report
# ------------------------------------------------------------------------------------------

def model_report_main(argv: Optional[Sequence[str]] = None) -> int:
    """``tvc-model-report``: the paper's model results (resonance, bandwidth, resonant peak,
    margins); see ``tvc-model-report --help``."""
    parser = ArgumentParser(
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
    try:
        plant, ctrl, _ = load_models(args.params, require_plant=bool(args.params))
        stage = StagedOutput(args.out)
    except (InvalidParameter, OutputError) as exc:
        return fail(str(exc))
    with stage:
        report = model_report(plant, ctrl, simulate_check=not args.no_sim)
        try:
            written = [stage.final(p) for p in write_report(report, stage.dir)]
            stage.commit()
        except OSError as exc:
            return fail(_not_written(args.out, exc))
    print(json.dumps(json_safe(summarise_report(report)), indent=2))
    print(f"wrote {written[-1]} and {', '.join(written[:-1])}")
    return 0


def _not_written(out: str, exc: OSError) -> str:
    """The one line of an output set that could not be written (nothing of it was)."""
    if isinstance(exc, OutputError):
        return str(exc)
    where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
    return (f"{out}: cannot write the outputs: {exc.strerror or exc}{where}; nothing was "
            "changed there (free space or choose another --out)")


# ------------------------------------------------------------------------------------------
# tvc-estimate
# ------------------------------------------------------------------------------------------

def _estimate_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="tvc-estimate",
        description="Estimate the model's parameters from recorded experiments (bags or .npz "
                    "traces), the paper's way: masses from design data, friction from the "
                    "triangle runs, its split from the decrement or the load cell, the spring "
                    "rate braced or from the resonance (eq. 16, with eq. 20 beside). Writes "
                    "params.yaml (loads into the plant sim), summary.json, plots and "
                    "report.html (the run on one self-contained page). Each "
                    "recording says which experiment and configuration it was taken as and "
                    "why: named in its description, mapped by the mapping file's "
                    "experiments: section (another rig's names), or recognised from what it "
                    "holds (command shape, loop mode, rig configuration). One line per "
                    "unusable input on stderr; the others are still used.",
        epilog="examples: tvc-estimate bags/est/*/ --design src/tvc_plant_sim/config/"
               "rig_design.yaml --out out/estimate\n"
               "          tvc-estimate --live --rig my_rig.yaml --out out/live   "
               "(runs every experiment over ROS first, one bag each in OUT/bags)\n"
               "          tvc-estimate out/refrig/*/ --mapping src/tvc_estimator/config/"
               "reference_rig_mapping.yaml --out out/refrig_est   (another rig's names)\n"
               "exit status: 0 every input used; 1 some recording or result unusable (one "
               "error: line each; the rest estimated and written); 2 bad arguments, params "
               "or output directory (nothing written). See docs/faults.md.",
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
    parser.add_argument("--mapping", help="mapping YAML for recordings of another rig: its "
                                          "topics (signals:) and experiment names "
                                          "(experiments:, e.g. braced: spring_braced)")
    parser.add_argument("--quiet", action="store_true",
                        help="with --live: no progress on stderr (shown only on a terminal: "
                             "runs done, elapsed, time left)")
    return parser


def estimate_main(argv: Optional[Sequence[str]] = None) -> int:
    """``tvc-estimate``: the model's parameters from recorded experiments, the paper's way; see
    ``tvc-estimate --help``."""
    args = _estimate_parser().parse_args(argv)
    try:
        # a prior file must hold the plant: without it every parameter not estimated would be
        # the paper's without a word (the line below says what the file leaves out)
        prior, ctrl, _ = load_models(args.params, require_plant=bool(args.params))
        prior_text = prior_line(args.params)
        rig = load_models(args.rig, require_plant=True)[0] if args.rig else None
        design = load_design_data(args.design) if args.design else None
        names = load_names(args.mapping)
        created = not os.path.lexists(args.out)
        output_directory(args.out)      # before the work: a bad --out is found at once
    except (InvalidParameter, ExperimentError, RecordingError, OutputError) as exc:
        return fail(str(exc))
    try:
        return _estimate(args, argv, prior, prior_text, ctrl, rig, design, names)
    finally:
        if created:
            _remove_if_empty(args.out)


def _remove_if_empty(out: str) -> None:
    """Remove the --out directory this run made when nothing went into it (every input
    refused): an empty directory reads as a run that wrote nothing by mistake."""
    try:
        os.rmdir(out)
    except OSError:        # not empty (outputs, bags of --live), or gone
        pass


def _estimate(args, argv, prior: PlantParameters, prior_text: str,
              ctrl: ControllerParameters, rig: Optional[PlantParameters], design,
              names) -> int:
    """:func:`estimate_main` after its arguments, models and --out are checked."""
    if not args.recordings and not args.live:
        return fail("give recordings (bags, .npz) or --live; see --help")
    recordings = list(args.recordings)
    if args.live:
        try:
            with interrupt_on_sigterm():
                recordings += _live_runs(args, ctrl, rig)
        except RunInterrupted as exc:
            return fail(str(exc), 130)
        except Exception as exc:  # a failed run: one line, not a traceback
            return fail(f"live run failed: {' '.join(str(exc).split())}", 1)
    runs, unreadable = load_runs(recordings, args.mapping, prior)
    for line in unreadable:
        print(f"error: {line}", file=sys.stderr)
    if not runs and not design:
        # each unreadable recording said why already: one line per bad input
        return 1 if unreadable else fail("no usable recording", 1)
    flagged = recording_findings(runs)
    for line in flagged.errors:
        print(f"error: {line}", file=sys.stderr)
    runs = [r for r in runs if r.source not in flagged.refused]
    if not runs and not design:
        return 1
    params_text = ""
    if args.params:
        with open(args.params, encoding="utf-8") as fh:
            params_text = fh.read()
    try:
        campaign = estimate_campaign(runs, prior, design, params_text, names)
    except ExperimentError as exc:
        return fail(f"{args.design or 'design data'}: {exc}")
    campaign.provenance["prior"] = prior_text
    campaign.provenance["recording_findings"] = flagged.json
    for line in campaign.report.errors:
        print(f"error: {line}", file=sys.stderr)
    unusable = unusable_results(campaign.report)
    for line in unusable:
        print(f"error: {line}", file=sys.stderr)
    errors = [*unreadable, *flagged.errors, *campaign.report.errors, *unusable]
    try:
        with StagedOutput(args.out) as stage:
            paths = write_outputs(campaign, stage.dir, ctrl)
            # the page shows what summary.json holds, read back from the file written
            with open(os.path.join(stage.dir, "summary.json"), encoding="utf-8") as fh:
                summary = json.load(fh)
            paths.append(write_page(stage.dir, estimate_page(
                summary, read_figures(paths), errors,
                command_line("tvc-estimate", argv))))
            written = [stage.final(p) for p in paths]
            stage.commit()
    except OSError as exc:     # OutputError too: nothing of the set was written
        return fail(_not_written(args.out, exc))
    print(prior_text)
    print("\n".join(f"{r.source}: {configuration_line(r.description)}" for r in runs))
    if flagged.warnings:
        print("\n".join(flagged.warnings))
    print("\n".join(campaign_lines(campaign)))
    print("wrote " + ", ".join(written))
    return 1 if errors else 0


def campaign_lines(campaign: Campaign) -> List[str]:
    """What tvc-estimate prints: what each run was taken as, every estimate, then every
    experiment's result."""
    rep = campaign.report
    lines = ["runs:"] + [f"  {line}" for line in rep.runs] + ["estimates:"]
    lines += [f"  {parameter_line(name, p)}" for name, p in rep.parameters.items()] or [
        "  (none)"]
    lines.append("chain:")
    lines += [f"  {line}" for line in rep.chain] or ["  (none)"]
    lines.append("experiments:")
    lines += [f"  {experiment_line(name, r)}" for name, results in rep.results.items()
              for r in results]
    return lines


def _live_runs(args, ctrl: ControllerParameters, rig: Optional[PlantParameters]) -> List[str]:
    if rig is None:
        rig = PlantParameters(**LIVE_SENSORS)
    table = all_protocols()
    names = args.experiments or list(table)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise UsageError(f"unknown experiment(s) {', '.join(unknown)}; "
                         f"choose from {', '.join(table)}")
    protos = [p for n in names for p in table[n]]
    with campaign_progress(protos, quiet=args.quiet) as progress:
        return run_protocols(protos, os.path.join(args.out, "bags"), rig, ctrl,
                             composed=args.composed, progress=progress)


# ------------------------------------------------------------------------------------------
# tvc-demo
# ------------------------------------------------------------------------------------------

def demo_main(argv: Optional[Sequence[str]] = None) -> int:
    """``tvc-demo``: the model report, then the closed-loop demonstration; see
    ``tvc-demo --help``."""
    parser = ArgumentParser(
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
    result = demo.run_demo(args.out, ros=not args.in_process, report=not args.skip_report,
                           progress=_print_stage)
    print("demonstration, peak load-cell force [N]:")
    for name, peaks in result.peaks.items():
        print(f"  {name:7s} " + ", ".join(f"{k} {v:.0f}" for k, v in peaks.items()))
    print(f"wrote ({result.elapsed_s:.0f} s):")
    for p in result.written:
        print(f"  {p}")
    return 0


def _print_stage(stage: object) -> None:
    for line in stage_lines(stage):
        print(line)


def stage_lines(stage: object) -> List[str]:
    """What tvc-demo prints for one finished stage of the main job."""
    if isinstance(stage, demo.ReportStage):
        return _report_lines(stage)
    if isinstance(stage, demo.ScenarioRun):
        return _scenario_lines(stage)
    if isinstance(stage, demo.ConcealedEstimation):
        return _concealed_estimation_lines(stage)
    if isinstance(stage, demo.ConcealedDiagnosis):
        return _concealed_diagnosis_lines(stage)
    raise TypeError(f"no lines for a {type(stage).__name__}")


def _report_lines(stage: "demo.ReportStage") -> List[str]:
    s = stage.summary
    return [
        "model report (linear model; simulated stepped sine agrees to "
        f"{s['simulation_check']['max_abs_db_error_vs_sampled_linear']:.1e} dB):",
        f"  resonance eq. 15: {s['resonance_f_n_hz']:.2f} Hz, zeta {s['resonance_zeta']:.3f}"
        f"; eq. 20 overestimates k by {s['eq20_k_error_percent']:.1f} %",
        f"  bandwidth x2/xc: {s['bandwidth_pendulum_hz']['no_dff']:.2f} Hz without DFF, "
        f"{s['bandwidth_pendulum_hz']['dff']:.2f} Hz with (paper: 5 Hz)",
        f"  resonant peak {s['resonant_peak_no_dff']['magnitude_db']:.1f} dB at "
        f"{s['resonant_peak_no_dff']['frequency_hz']:.1f} Hz; DFF cuts it by "
        f"{s['dff_peak_reduction_db']:.1f} dB (paper: 20 dB measured)"]


def _scenario_lines(stage: "demo.ScenarioRun") -> List[str]:
    r = stage.ros
    if r is None:
        return []
    return [f"  {stage.scenario.name}: over ROS (plant, controller, recorder as 3 processes) "
            f"{stage.scenario.duration:.1f} sim s in {r.wall_s:.1f} s; max |x1 ROS - "
            f"in-process| = {r.max_abs_x1_difference_m:.1e} m; bag {r.bag}"]


def _concealed_estimation_lines(stage: "demo.ConcealedEstimation") -> List[str]:
    rep = stage.campaign.report
    lines = [f"estimation on a rig with concealed effects: {len(stage.bags)} experiments "
             f"recorded over ROS ({stage.recording_s:.0f} s), estimated from the paper's "
             "model as prior:"]
    lines += [f"  {parameter_line(name, rep.parameters[name]).strip()}"
              for name in rep.parameters if name in demo.SHOWN_ESTIMATES]
    lines += [f"  {experiment_line(name, r).strip()}" for name, results in rep.results.items()
              if name in demo.SHOWN_EXPERIMENTS for r in results]
    return lines


def _effect_parameters(e: dict) -> str:
    return ", ".join(f"{k} {v['value']:.4g} {v['unit']} [{v['ci95'][0]:.4g}, "
                     f"{v['ci95'][1]:.4g}]" for k, v in e["parameters"].items()
                     if v is not None and v.get("value") is not None and v.get("ci95"))


def _concealed_diagnosis_lines(stage: "demo.ConcealedDiagnosis") -> List[str]:
    d, extra = stage.contract, stage.diagnostics
    lines = [f"diagnosis of {len(stage.bags)} recordings made over ROS "
             f"({stage.recording_s:.0f} s), against the estimated model ({stage.model}):",
             f"  verdict: {d['verdict']}"]
    lines += [f"  effect: {e['name']} at {e['where']}: {_effect_parameters(e)}"
              for e in d["effects"]]
    lines += [f"  significant but below the fit gate: {e['name']} at {e['where']}: "
              f"{_effect_parameters(e)}" for e in extra.get("below_fit_gate", [])]
    lines += [f"  re-estimated with them: {name} {sh['from']:.6g} -> {sh['to']:.6g} "
              f"[{sh['ci95'][0]:.6g}, {sh['ci95'][1]:.6g}]"
              for name, sh in extra.get("linked_shifts", {}).items()]
    before, after = d["fit"]["before"], d["fit"]["after"]
    lines.append("  held-out NRMSE before -> after: " + ", ".join(
        f"{k} {before[k]:.3g} -> {after.get(k, float('nan')):.3g}" for k in before))
    lines.append(f"  plots and the fitted parameters: {stage.directory}")
    lines.append(f"  (hidden in the rig: {stage.hidden}; its linear part: "
                 + ", ".join(f"{k} {v:.6g}" for k, v in stage.truth.items()) + ")")
    return lines
