"""Command lines for real data: ``tvc-import`` (CSV/.mat/TDMS -> bags) and ``tvc-emps`` (the EMPS
benchmark: IDIM-LS estimate with uncertainties and the closed-loop comparison), around
:func:`~tvc_estimator.recording.importer.import_files` and :func:`emps_benchmark`."""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import sys
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from tvc_common.errors import ArgumentParser, OutputError, fail, finite_float, positive_float
from tvc_common.output import StagedOutput, atomic_write_bytes, atomic_write_text, json_safe
from tvc_common.params_file import write_params_file
from tvc_common.progress import Progress
from tvc_common.trace import Trace
from tvc_estimator.diagnosis.rigid.model import MODEL_SECTION, RigidModel, model_to_mapping
from tvc_estimator.model.rigid_axis import (
    PARAM_UNITS,
    PUBLISHED_EMPS,
    PUBLISHED_EMPS_REL_ERROR,
    PUBLISHED_EMPS_REL_STD,
    AxisError,
    AxisRecording,
    IdimOptions,
    IdimResult,
    compare_closed_loop,
    idim_ls,
    idim_regressors,
    negative_control,
    sensor_coverage,
    velocity_estimate,
)
from tvc_estimator.recording.import_mapping import ImportFailed, load_mapping
from tvc_estimator.recording.importer import file_work, import_files, trace_from_file
from tvc_estimator.recording.reader import load_recording
from tvc_estimator.recording.sources import SOURCE_EXTENSIONS

# ------------------------------------------------------------------------------------------
# tvc-import
# ------------------------------------------------------------------------------------------

def main(argv: Optional[Sequence[str]] = None) -> int:
    """``tvc-import``: data-acquisition files (CSV, .mat, TDMS) to bags in the topic contract;
    see ``tvc-import --help``."""
    parser = ArgumentParser(
        prog="tvc-import",
        description="Turn data-acquisition files (CSV, MATLAB .mat v5/v7/v7.3, LabVIEW TDMS) "
                    "into rosbag2 bags in the suite's topic contract, so tvc-estimate, "
                    "tvc-diagnose, replay and plots read them like recorded runs. A mapping "
                    "YAML says which column/variable/channel (a TDMS channel: group/channel) "
                    "is which signal, its scale or unit (in, mm, lbf, kN ...) to SI and the "
                    "time base; units: file takes the units from a CSV's units row or TDMS "
                    "unit_string properties. Each FILE becomes OUT/<file stem> (written "
                    "atomically). A bad file gets one error line and the others go on; exit 1 "
                    "if any failed.",
        epilog="examples:\n  tvc-import ../shared/data/emps/DATA_EMPS.mat --mapping "
               "src/tvc_estimator/config/emps_mapping.yaml --out out/bags/emps\n"
               "  tvc-import rack/run_012.tdms --mapping rack_mapping.yaml --out out/bags/rack",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+", metavar="FILE", help="CSV, .mat or .tdms files")
    parser.add_argument("--mapping", required=True,
                        help="mapping YAML (signals, scales, time base); see "
                             "tvc_estimator/recording/importer.py")
    parser.add_argument("--out", default="out/bags/import",
                        help="output directory for the bags (default out/bags/import)")
    parser.add_argument("--force", action="store_true", help="replace existing bags")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress on stderr (shown only on a terminal: files done, "
                             "elapsed, time left by their sizes)")
    args = parser.parse_args(argv)
    try:
        mapping = load_mapping(args.mapping)
    except ImportFailed as exc:
        return fail(str(exc))
    with Progress(len(args.files), label="import", quiet=args.quiet,
                  work=sum(file_work(f) for f in args.files)) as progress:
        results = import_files(args.files, mapping, args.out, overwrite=args.force,
                               progress=progress)
    bad = 0
    for r in results:
        if r.ok:
            print(f"wrote {r.bag} ({r.samples} samples, {r.duration_s:.6g} s: "
                  f"{', '.join(r.signals)})")
        else:
            bad += 1
            print(f"error: {r.error}", file=sys.stderr)
    if bad:
        print(f"{bad} of {len(results)} file(s) failed", file=sys.stderr)
    return 1 if bad else 0


# ------------------------------------------------------------------------------------------
# tvc-emps: the library
# ------------------------------------------------------------------------------------------

def load_axis(path: str, mapping: Optional[str], drive_gain: Optional[float],
              force_constant: Optional[float] = None) -> Tuple[AxisRecording, Trace]:
    """A recording -> (AxisRecording, its trace): .mat/.csv through the importer (EMPS
    mapping by default for .mat), a bag or .npz through the recording reader."""
    if path.lower().endswith(SOURCE_EXTENSIONS):
        trace = trace_from_file(path, mapping)
    else:
        trace = load_recording(path, mapping)
    return AxisRecording.from_trace(trace, source=path, drive_gain=drive_gain,
                                    force_constant=force_constant), trace


@dataclass
class EmpsRun:
    """What tvc-emps found: the summary (``emps.json``) and what its plots need."""

    summary: Dict[str, Any]
    recording: AxisRecording
    estimate: IdimResult
    viscous: IdimResult
    traces: Dict[str, Any]        # closed-loop simulations (with keep_traces), for plots


def emps_benchmark(path: str, *, mapping: Optional[str] = None,
                   drive_gain: Optional[float] = None, force_constant: Optional[float] = None,
                   draws: int = 500, block_s: float = 1.0, seed: int = 0,
                   published: bool = True, closed_loop: bool = True,
                   keep_traces: bool = True, command: str = "") -> EmpsRun:
    """IDIM-LS of a rigid-axis recording (with block bootstrap), the viscous-only fit, the
    negative control, the published EMPS values (when the recording is EMPS and
    ``published``), the sensors' coverage and the closed-loop comparison.

    Raises ValueError (one line): ImportFailed, RecordingError, AxisError.
    """
    rec, trace = load_axis(path, mapping, drive_gain, force_constant)
    is_emps = published and (trace.description.get("source") == "EMPS")
    try:
        est = idim_ls(rec, IdimOptions(), draws=draws, block_s=block_s, seed=seed)
        visc = idim_ls(rec, IdimOptions(coulomb=False, offset=False), draws=0)
        neg = negative_control(rec)
    except AxisError as exc:
        raise AxisError(f"{path}: {exc}") from None
    summary: Dict[str, Any] = {
        "recording": path,
        "command": command,
        "estimate": est.to_dict(),
        "viscous_only": {**{k: v for k, v in visc.params.to_dict().items()
                            if k in ("M", "Fv")},
                         "relative_force_error": visc.relative_error},
        "negative_control": {"shift_s": (len(rec.t) // 10) * rec.dt,
                             "estimates": neg.params.to_dict(),
                             "relative_force_error": neg.relative_error},
    }
    if is_emps:
        summary["published"] = {"params": PUBLISHED_EMPS.to_dict(),
                                "rel_std": PUBLISHED_EMPS_REL_STD,
                                "relative_force_error": PUBLISHED_EMPS_REL_ERROR}
    present = [n for n, v in trace.signals.items()
               if getattr(v, "dtype", None) is not None and v.dtype.kind == "f"
               and bool((v == v).any())]
    summary["coverage"] = sensor_coverage(present, rigid=True, drive_force=True)
    traces: Dict[str, Any] = {}
    if closed_loop:
        traces = _closed_loop(summary, rec, est, visc, is_emps, keep_traces)
    return EmpsRun(summary, rec, est, visc, traces)


def _closed_loop(summary: Dict[str, Any], rec: AxisRecording, est: IdimResult,
                 visc: IdimResult, is_emps: bool, keep_traces: bool) -> Dict[str, Any]:
    """The closed-loop comparison into ``summary`` (or why it was skipped); the traces."""
    if rec.controller is None or rec.q_ref is None:
        summary["closed_loop_skipped"] = (
            "no cascaded_p_pv controller in the description" if rec.controller is None
            else "no position_command (reference)")
        return {}
    models = {}
    if is_emps:
        models["published"] = PUBLISHED_EMPS
    models["this estimate"] = est.params
    models["viscous only (M, Fv fitted)"] = visc.params
    cl = compare_closed_loop(rec, models, keep_traces=keep_traces)
    traces = cl.pop("_traces", {})
    summary["closed_loop"] = {"controller": rec.controller.to_dict(),
                              "quantum_m": rec.quantum, "models": cl,
                              "velocity_note": "measured and simulated velocity both "
                              "from position: Butterworth filtfilt 100 Hz + central "
                              "differences"}
    return traces


def write_viscous_model(path: str, run: EmpsRun, recording: str) -> None:
    """The viscous-only model (M, Fv) as a tvc_rigid_axis parameters file. Raises OSError."""
    m = RigidModel(M=run.viscous.params.M, Fv=run.viscous.params.Fv)
    write_params_file(path, {MODEL_SECTION: model_to_mapping(m)},
                      header=f"Viscous-only rigid-axis model (M, Fv by IDIM-LS) of "
                             f"{recording}, written by tvc-emps; start model for "
                             "tvc-diagnose --params.")


# ------------------------------------------------------------------------------------------
# tvc-emps: what it prints and plots
# ------------------------------------------------------------------------------------------

def _fmt(x: float, digits: int = 4) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:.5g}"


def emps_tables(summary: Dict[str, Any]) -> str:
    """The Markdown tables tvc-emps prints (estimates, negative control, closed loop)."""
    est = summary["estimate"]["estimates"]
    pub = summary.get("published") or {}
    lines = [
        f"IDIM-LS: {summary['estimate']['rows']} rows after decimation; relative force error "
        f"{100 * summary['estimate']['relative_force_error']:.2f} %"
        + (f" (published {100 * pub['relative_force_error']:.2f} %)" if pub else ""),
        "",
        "| parameter | this estimate | std, regression | std, block bootstrap "
        f"({summary['estimate']['bootstrap']['block_s']:g} s blocks) | published | "
        "published rel. std | this − published |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, e in est.items():
        v, sr, sb = e["value"], e["std_regression"], e["std_block_bootstrap"]
        p = pub.get("params", {}).get(name)
        prs = pub.get("rel_std", {}).get(name)
        diff = "-" if p is None else f"{100 * (v - p) / abs(p):+.2f} %"
        lines.append(
            f"| {name} [{PARAM_UNITS[name]}] | {v:.4f} | {sr:.3g} ({100 * sr / abs(v):.2f} %) | "
            f"{sb:.3g} ({100 * sb / abs(v):.2f} %) | "
            f"{'-' if p is None else f'{p:.4f}'} | "
            f"{'-' if prs is None else f'{100 * prs:.2f} %'} | {diff} |")
    nc = summary.get("negative_control")
    if nc:
        lines += ["", f"Negative control (drive force shifted {nc['shift_s']:g} s against the "
                      f"motion): M = {nc['estimates']['M']:.4g} kg, Fv = "
                      f"{nc['estimates']['Fv']:.4g} N s/m, Fc = {nc['estimates']['Fc']:.4g} N,"
                      f" relative force error {100 * nc['relative_force_error']:.1f} %"]
    vo = summary.get("viscous_only")
    if vo:
        lines += ["", f"Viscous-only model (M, Fv): M = {vo['M']:.4f} kg, Fv = {vo['Fv']:.4f} "
                      f"N s/m, relative force error {100 * vo['relative_force_error']:.2f} %"]
    cl = summary.get("closed_loop")
    if cl:
        lines += ["", f"Closed loop ({cl['controller']['kind']}, kp = "
                      f"{cl['controller']['kp']:g}, kv = {cl['controller']['kv']:g}, "
                      f"{1 / cl['controller']['dt']:g} Hz, ±{cl['controller']['v_max']:g} V), "
                      "NRMSE = rms(meas − sim) / rms(meas − mean):", "",
                  "| model | position | tracking error q_ref − q | velocity | drive force | "
                  "max abs position error |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for name, r in cl["models"].items():
            n = r["nrmse"]
            lines.append(f"| {name} | {n['position']:.4g} | {n['tracking_error']:.4g} | "
                         f"{n['velocity']:.4g} | {n['drive_force']:.4g} | "
                         f"{1e6 * r['max_abs_position_error_m']:.3g} µm |")
    elif summary.get("closed_loop_skipped"):
        lines += ["", f"Closed loop: skipped ({summary['closed_loop_skipped']})"]
    cov = summary.get("coverage")
    if cov:
        no = [c for c in cov if not c["assessable"]]
        if no:
            lines += ["", "Not assessable from this recording:"]
            lines += [f"- {c['experiment']}: {c['why_not']}" for c in no]
    return "\n".join(lines)


def emps_plots(out: str, rec: AxisRecording, est: IdimResult, traces: Dict[str, Any]
               ) -> List[str]:
    """force_fit.png (the IDIM-LS fit of the drive force) and, with closed-loop ``traces``,
    closed_loop.png; returns the paths written."""
    # matplotlib only when plotting: it is slow to import, and its backend must be chosen
    # before pyplot is imported
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []

    def save(fig, name):
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
        plt.close(fig)
        path = os.path.join(out, name)
        atomic_write_bytes(path, buf.getvalue())
        written.append(path)

    W, y, _ = idim_regressors(rec.q, rec.force, rec.dt, est.options)
    tt = np.arange(len(y)) * rec.dt * est.options.decimate + rec.t[0] + \
        est.options.edge * rec.dt
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax[0].plot(tt, y, label="drive force gtau·vir (decimated)", lw=0.8)
    ax[0].plot(tt, W @ est.theta, label="IDIM-LS model", lw=0.8)
    ax[0].set_ylabel("force [N]")
    ax[0].legend()
    ax[1].plot(tt, y - W @ est.theta, lw=0.6)
    ax[1].set_ylabel("residual [N]")
    ax[1].set_xlabel("t [s]")
    save(fig, "force_fit.png")
    if traces:
        fig, ax = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
        t = rec.t
        ax[0].plot(t, rec.q, "k", lw=1.0, label="measured")
        ax[1].axhline(0.0, color="k", lw=0.8)
        ax[2].plot(t, traces["measured_velocity"], "k", lw=1.0, label="measured")
        ax[3].plot(t, rec.force, "k", lw=0.6, label="measured")
        for name, sim in traces.items():
            if name == "measured_velocity":
                continue
            _, dq, _ = velocity_estimate(sim.q, rec.dt)
            ax[0].plot(t, sim.q, lw=0.7, label=name)
            ax[1].plot(t, 1e6 * (sim.q - rec.q), lw=0.6, label=name)
            ax[2].plot(t, dq, lw=0.7, label=name)
            ax[3].plot(t, sim.force, lw=0.5, label=name)
        labels = ("position [m]", "simulated − measured\nposition [µm]", "velocity [m/s]",
                  "drive force [N]")
        for a, lab in zip(ax, labels):
            a.set_ylabel(lab)
            a.legend(loc="upper right", fontsize=8)
        ax[-1].set_xlabel("t [s]")
        save(fig, "closed_loop.png")
    return written


# ------------------------------------------------------------------------------------------
# tvc-emps: the command line
# ------------------------------------------------------------------------------------------

def _emps_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="tvc-emps",
        description="The EMPS benchmark (or any rigid single-axis recording): estimate mass, "
                    "viscous and Coulomb friction and force offset by IDIM-LS (the benchmark's "
                    "processing), with regression and block-bootstrap uncertainties, against "
                    "the published values; then simulate the axis in closed loop with the "
                    "recorded reference and the recorded (cascaded P/PV) controller, with the "
                    "published parameters, these estimates and a viscous-only model, and "
                    "compare position, velocity and drive force with the measurement (NRMSE). "
                    "Prints Markdown tables; writes emps.json and plots to --out.",
        epilog="example: tvc-emps ../shared/data/emps/DATA_EMPS.mat --out out/emps   "
               "(or an imported bag: tvc-emps out/bags/emps/DATA_EMPS)")
    parser.add_argument("recording", help="DATA_EMPS.mat (or .csv with --mapping), or a bag "
                                          "directory / .mcap / .npz made by tvc-import")
    parser.add_argument("--mapping", help="importer mapping for a .mat/.csv (default for .mat: "
                                          "the EMPS mapping); for a bag, a recordings mapping")
    parser.add_argument("--out", default="out/emps", help="output directory (default out/emps)")
    parser.add_argument("--drive-gain", type=finite_float,
                        help="N/V, if the recording's description has no drive_gain_N_per_V")
    parser.add_argument("--force-constant", type=finite_float,
                        help="N/A: drive force = motor_current x this, for a recording without "
                             "motor_voltage and drive gain (the suite's own rigid rig: k_t/N)")
    parser.add_argument("--draws", type=int, default=500,
                        help="bootstrap draws (default 500; 0: no bootstrap)")
    parser.add_argument("--block-s", type=positive_float, default=1.0,
                        help="bootstrap block length in seconds of record (default 1.0)")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    parser.add_argument("--no-published", action="store_true",
                        help="not EMPS: do not compare with the published EMPS values")
    parser.add_argument("--no-sim", action="store_true", help="skip the closed-loop comparison")
    parser.add_argument("--no-plots", action="store_true", help="write no plots")
    parser.add_argument("--viscous-only-model", metavar="YAML",
                        help="also write the viscous-only model (M, Fv) as a tvc_rigid_axis "
                             "parameters file, the starting model for tvc-diagnose")
    return parser


def emps_main(argv: Optional[Sequence[str]] = None) -> int:
    """``tvc-emps``: IDIM-LS of the EMPS benchmark (or any rigid single-axis recording); see
    ``tvc-emps --help``."""
    args = _emps_parser().parse_args(argv)
    if args.draws < 0 or args.draws == 1:
        # one draw has no spread: its std is nan (with numpy's warnings), not an uncertainty
        return fail(f"--draws {args.draws}: give 0 (no bootstrap) or 2 or more (default 500)")
    if not os.path.exists(args.recording):
        return fail(f"{args.recording}: no such file or directory; check the path", 1)
    try:
        run = emps_benchmark(
            args.recording, mapping=args.mapping, drive_gain=args.drive_gain,
            force_constant=args.force_constant, draws=args.draws, block_s=args.block_s,
            seed=args.seed, published=not args.no_published, closed_loop=not args.no_sim,
            keep_traces=not args.no_plots,
            command="tvc-emps " + " ".join(sys.argv[1:] if argv is None else argv))
    except ValueError as exc:     # ImportFailed, RecordingError, AxisError: one line
        return fail(str(exc), 1)
    try:
        # all or nothing: the set is staged, then moved in (the model file last)
        with StagedOutput(args.out) as stage:
            json_path = os.path.join(stage.dir, "emps.json")
            atomic_write_text(json_path, json.dumps(json_safe(run.summary), indent=2) + "\n")
            written = [json_path]
            if not args.no_plots:
                written += emps_plots(stage.dir, run.recording, run.estimate, run.traces)
            written = [stage.final(p) for p in written]
            stage.commit()
    except OSError as exc:     # OutputError too
        return fail(exc if isinstance(exc, OutputError) else
                    f"{args.out}: cannot write the outputs ({exc.strerror or exc}); nothing "
                    "was changed there (free space or choose another --out)", 1)
    if args.viscous_only_model:
        try:
            write_viscous_model(args.viscous_only_model, run, args.recording)
        except OSError as exc:
            return fail(f"{args.viscous_only_model}: cannot write the model "
                        f"({exc.strerror or exc}); choose another path", 1)
        written.append(args.viscous_only_model)
    print(emps_tables(run.summary))
    print("wrote " + ", ".join(written))
    return 0
