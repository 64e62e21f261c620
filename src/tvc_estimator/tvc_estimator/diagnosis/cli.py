"""``tvc-diagnose``: compare a model with recordings; where, what, and the fitted fix.

Exit code 0 whatever the verdict; 2 with one ``error:`` line when the input is unusable
(unreadable model or recording, unknown parameter, recordings that do not fit the model's
control period, ...).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import List, Optional, Sequence, Tuple

EPILOG = """\
example:
  tvc-diagnose --params src/tvc_plant_sim/config/paper.yaml --json out/diag.json \\
      --out out/diag bags/reversal.npz bags/hammer_run/

  Recordings are .npz traces (tvc_estimator.diagnosis.save_trace) or rosbag2 bags. Each is
  re-simulated under its recorded inputs (the profile, hammer blows and rig configuration
  of its description, or the recorded setpoints when it has no profile). Held-out data are
  contiguous blocks (--block seconds, alternating) or whole recordings
  (--holdout recordings). --out DIR writes fit_<bag>.png, relations.png,
  restoring_force.png, ring_down.png, params_fitted.yaml and diagnostics.json.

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




from tvc_estimator.cli import _fail, json_safe as _clean  # noqa: E402  (one policy)


def load_model(path: Optional[str]):
    """(plant, controller, controller values as in the file) from a parameters YAML."""
    from tvc_controller.parameters import ControllerParameters
    from tvc_plant_sim.parameters import (CONTROLLER_SECTION, PLANT_SECTION, PlantParameters,
                                          load_params_file, paper_controller_values)

    if path is None:
        values = paper_controller_values()
        return PlantParameters(), ControllerParameters.from_mapping(values), values
    sections = load_params_file(path)
    if PLANT_SECTION not in sections:
        from tvc_plant_sim.parameters import InvalidParameter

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
                    help="skip the closed-loop re-simulation (no NRMSE, no plots)")
    ap.add_argument("--quiet", action="store_true", help="no progress on stderr")
    ap.add_argument("--viscous-only", action="store_true",
                    help="rigid axis: start from M, Fv fitted by IDIM-LS to the recording "
                         "(viscous friction only) instead of --params")
    ap.add_argument("--mapping", help="rigid axis: importer mapping for a .mat/.csv "
                                      "(default for .mat: the EMPS mapping)")
    args = ap.parse_args(argv)

    # the rigid single-axis rig has its own diagnosis (tvc_estimator.diagnosis.rigid)
    from tvc_estimator.import_cli import diagnose_rigid, is_rigid_request

    preloaded: dict = {}
    if is_rigid_request(args, preloaded):
        return diagnose_rigid(args, preloaded)
    if args.block is None:
        args.block = 0.3

    from tvc_controller.parameters import InvalidParameter as CtrlInvalid
    from tvc_plant_sim.parameters import InvalidParameter, atomic_write_text

    from tvc_estimator.diagnosis import residuals as R

    if not (args.block > 0):
        return _fail(f"--block {args.block!r}: must be > 0 s")
    try:
        plant, ctrl, ctrl_values = load_model(args.params)
    except (InvalidParameter, CtrlInvalid) as exc:
        return _fail(str(exc))
    recs: List[Tuple[str, object]] = []
    names = set()
    try:
        for path in args.recordings:
            tr = preloaded.pop(path, None) or R.load_recording(path)
            base = os.path.basename(os.path.normpath(path))
            name = base[:-4] if base.endswith(".npz") else base
            k = 2
            while name in names:
                name = f"{base}#{k}"
                k += 1
            names.add(name)
            recs.append((name, tr))
    except R.UnusableInput as exc:
        return _fail(str(exc))
    log = None if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    from tvc_estimator.diagnosis.report import diagnose, plot, write_params

    try:
        diag = diagnose(recs, plant, ctrl, block=args.block, holdout=args.holdout,
                        max_effects=args.max_effects, simulate_fit=not args.no_sim, log=log)
    except (R.UnusableInput, InvalidParameter, CtrlInvalid) as exc:
        return _fail(str(exc))
    contract = _clean(diag.contract(with_diagnostics=False))
    try:
        atomic_write_text(args.json, json.dumps(contract, indent=2) + "\n")
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            write_params(os.path.join(args.out, "params_fitted.yaml"), diag, ctrl_values,
                         source=args.params or "the paper's model")
            atomic_write_text(os.path.join(args.out, "diagnostics.json"),
                              json.dumps(_clean(diag.diagnostics), indent=1) + "\n")
            if not args.no_sim:
                plot(diag, recs, args.out, args.block)
    except OSError as exc:
        return _fail(f"cannot write output: {exc}")
    if log:
        eff = ", ".join(f"{e['name']}@{e['where']}" for e in diag.effects) or "none"
        log(f"verdict: {diag.verdict}; effects: {eff}; "
            f"{diag.timings.get('total', 0):.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
