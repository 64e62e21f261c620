"""``tvc-validate``: a model file simulated under other recordings' inputs, the fit per signal.

Reads the model file (any the suite writes) and each recording, calls
:mod:`tvc_estimator.diagnosis.validate`, prints the fit, writes the JSON and the figures. A
recording that cannot be used gets one ``error:`` line and the others go on (exit 1 if any
failed); a model file that cannot be used is one line and exit 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Dict, List, Optional, Sequence

from tvc_common.errors import ArgumentParser, InvalidParameter, OutputError, UnusableInput, fail
from tvc_common.output import (
    StagedOutput,
    atomic_write_bytes,
    atomic_write_text,
    json_safe,
    output_directory,
)
from tvc_common.params_file import PLANT_SECTION, RIGID_AXIS_SECTION, load_params_file
from tvc_common.trace import Trace
from tvc_estimator.apps.diagnose import _not_written, _unique_name
from tvc_estimator.apps.report_page import command_line, validate_page, write_page
from tvc_estimator.diagnosis.prepared import READ_OPTIONS
from tvc_estimator.diagnosis.rigid.model import model_from_mapping
from tvc_estimator.diagnosis.validate import RecordingFit, ValidationModel, validate
from tvc_estimator.diagnosis.validate_plots import plot_png
from tvc_estimator.model.paper_params import load_models
from tvc_estimator.model.rigid_axis import PUBLISHED_EMPS_REL_ERROR
from tvc_estimator.recording.importer import trace_from_file
from tvc_estimator.recording.quality import check_trace
from tvc_estimator.recording.reader import load_recording
from tvc_estimator.recording.sources import SOURCE_EXTENSIONS

EPILOG = """\
examples:
  tvc-validate --params out/estimate/params.yaml --out out/validate bags/friction_2/
  tvc-validate --params out/emps/diag/params_fitted.yaml --baseline out/emps/viscous.yaml \\
      --json out/validate/emps.json --out out/validate out/bags/emps/DATA_EMPS

  MODEL.yaml is any model file of the suite: tvc-estimate's params.yaml, a tvc-emps model
  file, tvc-diagnose's params_fitted.yaml. A pendulum-rig recording is re-simulated by its
  tvc_plant_sim / tvc_controller sections under the recording's inputs (profile or recorded
  setpoints, hammer blows, rig configuration of its description); a rigid-axis recording
  (EMPS: a .mat through the EMPS mapping, or a bag whose description has drive_gain_N_per_V
  and a cascaded_p_pv controller) by its tvc_rigid_axis section in closed loop with the
  recorded reference and controller. Per signal: NRMSE = rms(meas - sim) / rms(meas - mean)
  and the relative error 100 ||meas - sim|| / ||meas|| in % (the EMPS benchmark's measure of
  the force); on the rigid axis also the benchmark's inverse-model force error. --out DIR
  writes validate_<recording>.png (measured against simulated; with --baseline, both models)
  and report.html (the fit per signal and the figures on one self-contained page), all or
  nothing.
"""


def _parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(
        prog="tvc-validate",
        description="Validate a model on recordings it was not fitted to: simulate it under "
                    "each recording's inputs and print the fit per signal (NRMSE and the "
                    "relative error in %, the EMPS benchmark's force measure). One error line "
                    "per unusable recording, the others go on; exit 1 if any failed.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recordings", nargs="+", metavar="REC",
                    help="recordings: rosbag2 bags, .npz traces, .mat/.csv files")
    ap.add_argument("--params", required=True, metavar="MODEL.yaml",
                    help="the model file (ROS 2 parameters YAML)")
    ap.add_argument("--baseline", metavar="OTHER.yaml",
                    help="a second model file, shown beside the first (before / after)")
    ap.add_argument("--mapping", help="importer mapping for .mat/.csv files (default for .mat: "
                                      "the EMPS mapping); for bags, a topic mapping")
    ap.add_argument("--out", help="directory for validate_<recording>.png and report.html")
    ap.add_argument("--json", help="write the fits here (JSON)")
    ap.add_argument("--no-plots", action="store_true", help="no figures, even with --out")
    ap.add_argument("--no-report", action="store_true",
                    help="no report.html, even with --out")
    return ap


def load_validation_model(path: str) -> ValidationModel:
    """The models of a parameters file: its plant and controller (with a ``tvc_plant_sim``
    section) and its rigid axis (with a ``tvc_rigid_axis`` section). Raises ValueError (one
    line) for a file without either or with values that cannot be used."""
    sections = load_params_file(path)
    model = ValidationModel(source=path)
    if PLANT_SECTION in sections:
        model.plant, model.ctrl, _ = load_models(path, require_plant=True)
    if RIGID_AXIS_SECTION in sections:
        model.rigid = model_from_mapping(sections[RIGID_AXIS_SECTION], where=path)
    if model.plant is None and model.rigid is None:
        raise UnusableInput(f"{path}: no {PLANT_SECTION} or {RIGID_AXIS_SECTION} section; give "
                            "a model file of the suite (tvc-estimate's params.yaml, tvc-emps "
                            "--viscous-only-model, tvc-diagnose's params_fitted.yaml)")
    return model


def read_recording(path: str, mapping: Optional[str]) -> Trace:
    """A recording as a trace: .mat/.csv through the importer (the EMPS mapping by default
    for .mat), a bag or .npz on the control-period grid (as the diagnosis reads it)."""
    if path.lower().endswith(SOURCE_EXTENSIONS):
        return trace_from_file(path, mapping)
    return load_recording(path, mapping, **READ_OPTIONS)


def _fmt(x: float, percent: bool = False) -> str:
    if x is None or x != x:
        return "-"
    if percent:
        return f"{x:.2f} %" if abs(x) >= 0.1 else f"{x:.3g} %"
    return f"{x:.4g}"


def fit_lines(fit: RecordingFit, baseline: Optional[RecordingFit] = None,
              published: bool = False) -> List[str]:
    """What tvc-validate prints for one recording: a header, then one line per signal
    (``baseline -> model`` with a baseline)."""
    dur = float(fit.t[-1] - fit.t[0]) if len(fit.t) > 1 else 0.0
    rig = "rigid axis" if fit.rig == "rigid" else "pendulum rig"
    lines = [f"{fit.name}: {rig}, {len(fit.t)} samples, {dur:.4g} s; model {fit.model}"
             + (f", baseline {baseline.model}" if baseline else "")]
    head = "NRMSE" if baseline is None else "NRMSE baseline -> model"
    rel = "rel. error" if baseline is None else "rel. error baseline -> model"
    w1, w2 = (10, 12) if baseline is None else (24, 28)
    lines.append(f"  {'signal':18s} {head:>{w1}s}   {rel:>{w2}s}")
    for sig, f in fit.signals.items():
        if baseline is not None and sig in baseline.signals:
            b = baseline.signals[sig]
            n = f"{_fmt(b.nrmse)} -> {_fmt(f.nrmse)}"
            r = (f"{_fmt(b.relative_error_percent, True)} -> "
                 f"{_fmt(f.relative_error_percent, True)}")
        else:
            n, r = _fmt(f.nrmse), _fmt(f.relative_error_percent, True)
        lines.append(f"  {sig:18s} {n:>{w1}s}   {r:>{w2}s}")
    if fit.inverse_force_error_percent is not None:
        v = _fmt(fit.inverse_force_error_percent, True)
        if baseline is not None and baseline.inverse_force_error_percent is not None:
            v = f"{_fmt(baseline.inverse_force_error_percent, True)} -> {v}"
        lines.append(f"  inverse-model force error (IDIM processing): {v}"
                     + (f" (EMPS published {100 * PUBLISHED_EMPS_REL_ERROR:.2f} % on its "
                        "estimation data)" if published else ""))
    return lines


def _plot(fit: RecordingFit, baseline: Optional[RecordingFit]) -> Optional[bytes]:
    try:
        return plot_png(fit, baseline)
    except ImportError:
        print("note: matplotlib is not installed; no figures", file=sys.stderr)
        return None


def _figure_path(out: str, name: str) -> str:
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
    return os.path.join(out, f"validate_{safe}.png")


def write_validation(out: str, doc: Dict[str, Any], figures: Dict[str, bytes],
                     report: bool = True, command: str = "") -> List[str]:
    """validate_<recording>.png of each of ``figures`` (recording name -> PNG) and (with
    ``report``) report.html of ``doc`` (the JSON's content) in ``out``, all or nothing
    (staged, then moved in); returns the paths. Raises OSError."""
    with StagedOutput(out) as stage:
        for name, png in figures.items():
            atomic_write_bytes(_figure_path(stage.dir, name), png)
        if report:
            write_page(stage.dir, validate_page(doc, figures, command))
        return stage.commit()


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``tvc-validate``: a model simulated under recordings' inputs, the fit per signal; see
    ``tvc-validate --help``."""
    args = _parser().parse_args(argv)
    try:
        model = load_validation_model(args.params)
        base = load_validation_model(args.baseline) if args.baseline else None
    except (ValueError, InvalidParameter) as exc:   # unusable model file: one line
        return fail(str(exc))
    results: Dict[str, Any] = {}
    failed: List[str] = []
    written: List[str] = []
    figures: Dict[str, bytes] = {}
    names: set = set()
    plots = bool(args.out) and not args.no_plots
    try:
        if args.out:
            output_directory(args.out)
        if args.json and os.path.isdir(args.json):
            raise OutputError(f"{args.json}: is a directory; give --json a file name")
    except OutputError as exc:
        return fail(str(exc))
    for path in args.recordings:
        base_name = os.path.basename(os.path.normpath(path))
        stem = os.path.splitext(base_name)[0] if base_name.lower().endswith(
            SOURCE_EXTENSIONS + (".npz",)) else base_name
        name = _unique_name(base_name, stem, names)
        try:
            trace = read_recording(path, args.mapping)
            if not path.lower().endswith(SOURCE_EXTENSIONS):
                scale = ({"spring_rate": model.plant.spring_rate} if model.plant is not None
                         else {})
                refused = [f for f in check_trace(path, trace, time_checks=False, **scale)
                           if f.severity == "error"]
                if refused:
                    raise UnusableInput(refused[0].message)
            fit = validate(model, trace, name)
            bfit = validate(base, trace, name) if base is not None else None
        except (ValueError, OSError) as exc:        # one line, and the batch goes on
            line = " ".join(str(exc).split())
            failed.append(line if line.startswith(path) else f"{path}: {line}")
            print(f"error: {failed[-1]}", file=sys.stderr)
            continue
        emps = (trace.description or {}).get("source") == "EMPS"
        print("\n".join(fit_lines(fit, bfit, published=emps)))
        results[name] = {"path": path, **fit.to_json()}
        if bfit is not None:
            results[name]["baseline"] = bfit.to_json()
        if plots:
            png = _plot(fit, bfit)
            if png:
                figures[name] = png
    doc = {"model": args.params, "baseline": args.baseline, "recordings": results,
           "failed": failed}
    if args.out and (figures or not args.no_report):
        try:
            written += write_validation(args.out, json_safe(doc), figures,
                                        report=not args.no_report,
                                        command=command_line("tvc-validate", argv))
        except OSError as exc:      # OutputError too: nothing of the set was written
            return fail(_not_written(args, exc))
    if args.json:
        try:
            atomic_write_text(args.json, json.dumps(json_safe(doc), indent=2) + "\n")
        except OSError as exc:
            return fail(f"{args.json}: cannot write ({exc.strerror or exc}); choose another "
                        "--json")
        written.append(args.json)
    if written:
        print("wrote " + ", ".join(written))
    if failed:
        print(f"{len(failed)} of {len(args.recordings)} recording(s) failed", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
