"""``tvc-diagnose``: compare a model with recordings; where, what, and the fitted fix.

Pendulum-rig recordings are diagnosed by :mod:`report` (relations of :mod:`relations`),
rigid single-axis recordings (EMPS) by :mod:`rigid`; this module reads, dispatches, writes.
Exit code 0 whatever the verdict; 2 with one ``error:`` line when the input is unusable
(unreadable model or recording, unknown parameter, recordings that do not fit the model's
control period, ...).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Dict, List, Optional, Sequence, Tuple

EPILOG = """\
example:
  tvc-diagnose --params src/tvc_plant_sim/config/paper.yaml --json out/diag.json \\
      --out out/diag bags/reversal.npz bags/hammer_run/

  Recordings are .npz traces (tvc_common.trace.save_trace) or rosbag2 bags. Each is
  re-simulated under its recorded inputs (the profile, hammer blows and rig configuration
  of its description, or the recorded setpoints when it has no profile). Held-out data are
  contiguous blocks (--block seconds, alternating) or whole recordings
  (--holdout recordings). --out DIR writes fit_<bag>.png, relations.png,
  restoring_force.png, ring_down.png, frequency_response.png, params_fitted.yaml and
  diagnostics.json (whiteness, cross-correlation with the inputs, spectra, ring-down
  frequency against amplitude, frequency responses, the selection's trials, the fit gate
  and the effects below it).

rigid single-axis rig (EMPS; detected from the recording: a .mat through the EMPS mapping,
or a bag whose description has drive_gain_N_per_V and a cascaded_p_pv controller):
  tvc-emps ../shared/data/emps/DATA_EMPS.mat --out out/emps \\
      --viscous-only-model out/emps/viscous.yaml
  tvc-diagnose --params out/emps/viscous.yaml --json out/emps/diag.json \\
      --out out/emps/diag out/bags/emps/DATA_EMPS

  The model file is a ROS 2 parameters YAML with a tvc_rigid_axis section (M, Fv, Fc,
  offset; optional Fv_neg, Fc_neg, static_friction, delay_s, voltage_limit_V);
  --viscous-only fits M, Fv to the recording instead. Held-out blocks default to 1 s.
  --out DIR writes fit_<bag>.png, params_fitted.yaml (runs again with --params) and
  diagnostics.json.
"""




from tvc_common.errors import fail  # noqa: E402  (one policy)
from tvc_estimator.recording.reader import load_recording  # noqa: E402
from tvc_common.output import json_safe


def load_model(path: Optional[str]):
    """(plant, controller, controller values as in the file) from a parameters YAML."""
    from tvc_controller.parameters import ControllerParameters
    from tvc_common.params_file import CONTROLLER_SECTION, PLANT_SECTION, load_params_file
    from tvc_plant_sim.parameters import PlantParameters
    from tvc_controller.parameters import paper_controller_values

    if path is None:
        values = paper_controller_values()
        return PlantParameters(), ControllerParameters.from_mapping(values), values
    sections = load_params_file(path)
    if PLANT_SECTION not in sections:
        from tvc_common.errors import InvalidParameter

        raise InvalidParameter(f"{path}: no {PLANT_SECTION} section")
    plant = PlantParameters.from_mapping(sections.get(PLANT_SECTION, {}), where=path)
    values = {**paper_controller_values(), **sections.get(CONTROLLER_SECTION, {})}
    return plant, ControllerParameters.from_mapping(values), values


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(
        prog="tvc-diagnose",
        description="Compare a simulation model (parameters YAML) with recordings: locate "
                    "the mismatch by subsystem, window, regime and band; name the physics "
                    "left out (backlash, friction, saturation, delay, mode, gravity spring, "
                    "stiffness, offset); fit it with ci95, keep it only if it improves "
                    "held-out data; report NRMSE before/after and an updated parameters "
                    "file.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recordings", nargs="+", metavar="REC",
                    help="recordings: .npz traces or rosbag2 bags")
    ap.add_argument("--params", help="model parameters YAML (ROS 2 params format); "
                                     "default: the paper's linear model")
    ap.add_argument("--json", required=True, help="write the contract JSON here")
    ap.add_argument("--out", help="directory for plots, params_fitted.yaml, diagnostics.json")
    ap.add_argument("--block", type=float, default=None,
                    help="held-out block length [s] (default 0.3; rigid axis 1.0)")
    ap.add_argument("--holdout", choices=("blocks", "recordings"), default="blocks")
    ap.add_argument("--max-effects", type=int, default=3)
    ap.add_argument("--no-sim", action="store_true",
                    help="skip the closed-loop re-simulation (no NRMSE, no plots, and no "
                         "fit gate: every significant effect is kept)")
    ap.add_argument("--quiet", action="store_true", help="no progress on stderr")
    ap.add_argument("--viscous-only", action="store_true",
                    help="rigid axis: start from M, Fv fitted by IDIM-LS to the recording "
                         "(viscous friction only) instead of --params")
    ap.add_argument("--mapping", help="rigid axis: importer mapping for a .mat/.csv "
                                      "(default for .mat: the EMPS mapping)")
    args = ap.parse_args(argv)

    # the rigid single-axis rig has its own diagnosis (tvc_estimator.diagnosis.rigid)
    preloaded: dict = {}
    if is_rigid_request(args, preloaded):
        return diagnose_rigid(args, preloaded)
    if args.block is None:
        args.block = 0.3

    from tvc_controller.parameters import InvalidParameter as CtrlInvalid
    from tvc_common.errors import InvalidParameter
    from tvc_common.output import atomic_write_text

    from tvc_common.errors import UnusableInput
    from tvc_estimator.diagnosis.prepared import READ_OPTIONS

    if not (args.block > 0):
        return fail(f"--block {args.block!r}: must be > 0 s")
    try:
        plant, ctrl, ctrl_values = load_model(args.params)
    except (InvalidParameter, CtrlInvalid) as exc:
        return fail(str(exc))
    recs: List[Tuple[str, object]] = []
    names = set()
    try:
        for path in args.recordings:
            tr = preloaded.pop(path, None) or load_recording(path, **READ_OPTIONS)
            base = os.path.basename(os.path.normpath(path))
            name = base[:-4] if base.endswith(".npz") else base
            k = 2
            while name in names:
                name = f"{base}#{k}"
                k += 1
            names.add(name)
            recs.append((name, tr))
    except UnusableInput as exc:
        return fail(str(exc))
    log = None if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    from tvc_estimator.diagnosis.plots import plot
    from tvc_estimator.diagnosis.report import diagnose, write_params

    try:
        diag = diagnose(recs, plant, ctrl, block=args.block, holdout=args.holdout,
                        max_effects=args.max_effects, simulate_fit=not args.no_sim, log=log)
    except (UnusableInput, InvalidParameter, CtrlInvalid) as exc:
        return fail(str(exc))
    contract = json_safe(diag.contract(with_diagnostics=False))
    try:
        atomic_write_text(args.json, json.dumps(contract, indent=2) + "\n")
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            write_params(os.path.join(args.out, "params_fitted.yaml"), diag, ctrl_values,
                         source=args.params or "the paper's model")
            atomic_write_text(os.path.join(args.out, "diagnostics.json"),
                              json.dumps(json_safe(diag.diagnostics), indent=1) + "\n")
            if not args.no_sim:
                plot(diag, recs, args.out, args.block)
    except OSError as exc:
        return fail(f"cannot write output: {exc}")
    if log:
        eff = ", ".join(f"{e['name']}@{e['where']}" for e in diag.effects) or "none"
        below = ", ".join(f"{e['name']}@{e['where']}"
                          for e in diag.diagnostics.get("below_fit_gate", []))
        log(f"verdict: {diag.verdict}; effects: {eff}; "
            + (f"significant but below the fit gate: {below}; " if below else "")
            + f"{diag.timings.get('total', 0):.1f} s")
    return 0


# ------------------------------------------------------------------------------------------
# tvc-diagnose on a rigid single-axis recording (dispatched from diagnosis/cli.py)
# ------------------------------------------------------------------------------------------

_RIGID_SUFFIXES = (".mat", ".csv", ".tsv", ".txt", ".dat")


def is_rigid_request(args, preloaded: Dict[str, Any]) -> bool:
    """Whether a tvc-diagnose invocation is for the rigid axis: --viscous-only, a model file
    with a tvc_rigid_axis section, a .mat/.csv recording, or a bag whose description is a
    rigid axis's. Bags read here are kept in ``preloaded`` (path -> Trace) for the caller;
    anything unreadable is left for the caller's own error handling."""
    from tvc_estimator.diagnosis.prepared import READ_OPTIONS
    from tvc_estimator.diagnosis.rigid.model import MODEL_SECTION, is_rigid_description

    if getattr(args, "viscous_only", False):
        return True
    if args.params:
        try:
            from tvc_common.params_file import load_params_file

            if MODEL_SECTION in load_params_file(args.params):
                return True
        except Exception:
            pass
    rigid = False
    for path in args.recordings:
        if path.lower().endswith(_RIGID_SUFFIXES):
            rigid = True
            continue
        try:
            tr = load_recording(path, **READ_OPTIONS)
        except Exception:
            continue
        preloaded[path] = tr
        rigid = rigid or is_rigid_description(tr.description)
    return rigid


def diagnose_rigid(args, preloaded: Dict[str, Any]) -> int:
    """tvc-diagnose for rigid-axis recordings: read, diagnose (diagnosis.rigid), write the
    contract JSON, and with --out the before/after plot, params_fitted.yaml (a tvc_rigid_axis
    model file) and diagnostics.json. One line and exit 2 on unusable input."""
    from tvc_common.trace import Trace
    from tvc_estimator.diagnosis.rigid import model as G
    from tvc_estimator.diagnosis.rigid.axis_diagnosis import diagnose_axis
    from tvc_estimator.diagnosis.rigid.plots import plot_png
    from tvc_estimator.recording.importer import EMPS_MAPPING, ImportFailed, convert
    from tvc_common.errors import RecordingError
    from tvc_estimator.model.rigid_axis import AxisError, AxisRecording, IdimOptions, idim_ls
    from tvc_common.errors import InvalidParameter
    from tvc_common.output import atomic_write_bytes, atomic_write_text
    from tvc_common.params_file import load_params_file, write_params_file

    block = 1.0 if args.block is None else args.block
    if not (block > 0):
        return fail(f"--block {block!r}: must be > 0 s")
    if args.max_effects < 0:
        return fail(f"--max-effects {args.max_effects}: must be >= 0")
    if args.holdout != "blocks":
        return fail("--holdout recordings: the rigid-axis diagnosis holds out blocks of each "
                     "recording (--block seconds); drop --holdout")
    if args.params and args.viscous_only:
        return fail("give either --params (a tvc_rigid_axis model) or --viscous-only, not both")
    model = None
    if args.params:
        try:
            sections = load_params_file(args.params)
            if G.MODEL_SECTION not in sections:
                return fail(f"{args.params}: no {G.MODEL_SECTION} section; a rigid-axis "
                             "recording needs a rigid-axis model (M, Fv, Fc, offset), e.g. from "
                             "tvc-emps --viscous-only-model, or --viscous-only")
            model = G.model_from_mapping(sections[G.MODEL_SECTION], where=args.params)
        except (InvalidParameter, ValueError) as exc:
            return fail(str(exc))
    elif not args.viscous_only:
        return fail("rigid-axis recording: give its model with --params (a tvc_rigid_axis "
                     "section, e.g. from tvc-emps --viscous-only-model) or --viscous-only")
    from tvc_common.errors import UnusableInput
    from tvc_estimator.diagnosis.prepared import READ_OPTIONS

    log = None if args.quiet else (lambda s_: print(s_, file=sys.stderr, flush=True))
    results = []
    names = set()
    for path in args.recordings:
        base = os.path.basename(os.path.normpath(path))
        name = os.path.splitext(base)[0] if base.lower().endswith(
            _RIGID_SUFFIXES + (".npz",)) else base
        k = 2
        while name in names:
            name = f"{base}#{k}"
            k += 1
        names.add(name)
        try:
            if path.lower().endswith(_RIGID_SUFFIXES):
                if not os.path.exists(path):
                    return fail(f"{path}: no such file; check the path")
                if args.mapping is None and not path.lower().endswith(".mat"):
                    return fail(f"{path}: a CSV file needs --mapping")
                samples, desc = convert(path, args.mapping or EMPS_MAPPING)
                t = samples.pop("t")
                trace = Trace(t=t, signals=samples, description=desc)
            else:
                trace = preloaded.get(path) or load_recording(path, **READ_OPTIONS)
            if not G.is_rigid_description(trace.description):
                return fail(f"{path}: not a rigid-axis recording (its description has no "
                             "drive_gain_N_per_V and cascaded_p_pv controller); diagnose "
                             "pendulum-rig and rigid-axis recordings separately")
            rec = AxisRecording.from_trace(trace, source=path)
            m = model if model is not None else (lambda p: G.RigidModel(M=p.M, Fv=p.Fv))(
                idim_ls(rec, IdimOptions(coulomb=False, offset=False), draws=0).params)
            if log:
                log(f"{name}: diagnosing from M = {m.M:.6g} kg, Fv = {m.Fv:.6g} N s/m, "
                    f"Fc = {m.Fc:.6g} N, offset = {m.offset:.6g} N")
            diag = diagnose_axis(rec, m, name, block=block, max_effects=args.max_effects,
                                 simulate_fit=not args.no_sim, log=log)
            diag.diagnostics["subsystems"] = G.subsystem_coverage(sorted(trace.signals))
            if log:
                for row in diag.diagnostics["subsystems"]:
                    if not row["assessable"]:
                        log(f"{name}: {row['subsystem']} not assessable: {row['why_not']}")
        except (ImportFailed, RecordingError, UnusableInput, AxisError, ValueError) as exc:
            return fail(str(exc))
        results.append((name, path, rec, m, diag))
    if len(results) == 1:
        contract = results[0][4].contract()
    else:
        # several recordings: one contract; verdict mismatch if any is, fits per bag
        cs = [r[4].contract() for r in results]
        contract = {"verdict": "mismatch" if any(c["verdict"] == "mismatch" for c in cs)
                    else "consistent",
                    "located": [w for c in cs for w in c["located"]],
                    "effects": [{**e, "evidence": f"{r[0]}: {e['evidence']}"}
                                for r, c in zip(results, cs) for e in c["effects"]],
                    "fit": {"before": {f"{r[0]}:{k}": v for r, c in zip(results, cs)
                                       for k, v in c["fit"]["before"].items()},
                            "after": {f"{r[0]}:{k}": v for r, c in zip(results, cs)
                                      for k, v in c["fit"]["after"].items()},
                            "held_out": True}}
    try:
        atomic_write_text(args.json, json.dumps(json_safe(contract), indent=2) + "\n")
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            name, path, rec, m, diag = results[0]
            effects = ", ".join(e["name"] for e in diag.effects) or "none"
            write_params_file(
                os.path.join(args.out, "params_fitted.yaml"),
                {G.MODEL_SECTION: G.model_to_mapping(diag.model_after)},
                header=(f"Updated by tvc-diagnose from {args.params or 'a viscous-only fit'} on "
                        f"{path}" + (f" (the first of {len(results)} recordings)"
                                     if len(results) > 1 else "")
                        + f": verdict {diag.verdict}; effects {effects}.\n"
                        "Linear parameters re-fitted on the held-in blocks; run again with "
                        "tvc-diagnose --params this file."))
            atomic_write_text(os.path.join(args.out, "diagnostics.json"),
                              json.dumps(json_safe({r[0]: r[4].diagnostics for r in results}),
                                         indent=1) + "\n")
            if not args.no_sim:
                for name, path, rec, m, diag in results:
                    atomic_write_bytes(os.path.join(args.out, f"fit_{name}.png"),
                                       plot_png(diag, rec))
    except OSError as exc:
        return fail(f"cannot write output: {exc}")
    if log:
        for name, path, rec, m, diag in results:
            eff = ", ".join(f"{e['name']}@{e['where']}" for e in diag.effects) or "none"
            log(f"{name}: verdict: {diag.verdict}; effects: {eff}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
