"""``tvc-diagnose``: compare a model with recordings; where, what, and the fitted fix.

Pendulum-rig recordings are diagnosed by :mod:`report` (relations of :mod:`residuals`),
rigid single-axis recordings (EMPS) by :mod:`rigid`; this module reads, dispatches, writes.
Exit code 0 whatever the verdict; 1 when some recordings were left out (one ``error:`` line
each: unreadable, too short, off the grid, implausible scale; the others are diagnosed); 2
with one ``error:`` line when the input is unusable (unreadable model, unknown parameter, no
usable recording, recordings that do not fit the model's control period, ...). Data faults of
the recordings used (:mod:`tvc_estimator.recording.quality`) are ``data_fault`` effects at
``where: sensors`` (:func:`with_data_faults`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from tvc_common.batch import BatchError, check_scheduler
from tvc_common.errors import (
    ArgumentParser,
    InvalidParameter,
    OutputError,
    UnusableInput,
    fail,
    positive_float,
)
from tvc_common.output import (
    StagedOutput,
    atomic_write_bytes,
    atomic_write_text,
    json_safe,
    output_directory,
)
from tvc_common.params_file import load_params_file, write_params_file
from tvc_common.progress import Progress
from tvc_common.trace import Trace
from tvc_estimator.apps.report_page import (
    FigureFile,
    command_line,
    diagnosis_page,
    read_figures,
    write_page,
)
from tvc_estimator.diagnosis.plots import plot
from tvc_estimator.diagnosis.prepared import READ_OPTIONS
from tvc_estimator.diagnosis.report import STAGE_SECONDS, Diagnosis, diagnose, write_params
from tvc_estimator.diagnosis.resimulate import recorded_inputs
from tvc_estimator.diagnosis.rigid.axis_diagnosis import RigidDiagnosis, diagnose_axis
from tvc_estimator.diagnosis.rigid.model import (
    MODEL_SECTION,
    RigidModel,
    is_rigid_description,
    model_from_mapping,
    model_to_mapping,
    subsystem_coverage,
)
from tvc_estimator.diagnosis.rigid.plots import plot_png
from tvc_estimator.model.paper_params import load_models
from tvc_estimator.model.rigid_axis import AxisRecording, IdimOptions, idim_ls
from tvc_estimator.recording.importer import trace_from_file
from tvc_estimator.recording.quality import Finding
from tvc_estimator.recording.reader import load_recording, load_recording_checked
from tvc_estimator.recording.sources import SOURCE_EXTENSIONS

EPILOG = """\
example:
  tvc-diagnose --params src/tvc_plant_sim/config/paper.yaml --json out/diag.json \\
      --out out/diag bags/reversal.npz bags/hammer_run/

  Recordings are .npz traces (tvc_common.trace.save_trace) or rosbag2 bags. Each is
  re-simulated under its recorded inputs (the profile, hammer blows and rig configuration
  of its description, or the recorded setpoints when it has no profile). Held-out data are
  contiguous blocks (--block seconds, alternating) or whole recordings
  (--holdout recordings). --out DIR writes fit_<bag>.png, relations.png,
  restoring_force.png, ring_down.png, frequency_response.png, params_fitted.yaml,
  report.html (the run on one self-contained page) and diagnostics.json (whiteness,
  cross-correlation with the inputs, spectra, ring-down frequency against amplitude,
  frequency responses, the selection's trials, the fit gate and the effects below it).

  The re-simulations run in --jobs local processes, or on a Dask cluster's workers
  (started with this workspace on their PYTHONPATH: source scripts/env.sh):
  tvc-diagnose --scheduler tcp://127.0.0.1:8786 --json out/diag.json bags/hammer_run/

rigid single-axis rig (EMPS; detected from the recording: a .mat through the EMPS mapping,
or a bag whose description has drive_gain_N_per_V and a cascaded_p_pv controller):
  tvc-emps ../shared/data/emps/DATA_EMPS.mat --out out/emps \\
      --viscous-only-model out/emps/viscous.yaml
  tvc-diagnose --params out/emps/viscous.yaml --json out/emps/diag.json \\
      --out out/emps/diag out/bags/emps/DATA_EMPS

  The model file is a ROS 2 parameters YAML with a tvc_rigid_axis section (M, Fv, Fc,
  offset; optional Fv_neg, Fc_neg, static_friction, delay_s, voltage_limit_V);
  --viscous-only fits M, Fv to the recording instead. Held-out blocks default to 1 s.
  --out DIR writes fit_<bag>.png, params_fitted.yaml (runs again with --params),
  report.html and diagnostics.json.
"""

Log = Optional[Callable[[str], None]]


def _unique_name(base: str, stem: str, names: set) -> str:
    """``stem``, or ``base#2``, ``base#3``, ... when a recording of that name came before."""
    name, k = stem, 2
    while name in names:
        name = f"{base}#{k}"
        k += 1
    names.add(name)
    return name


# ------------------------------------------------------------------------------------------
# the pendulum rig
# ------------------------------------------------------------------------------------------

@dataclass
class PendulumDiagnosis:
    """A diagnosis of pendulum-rig recordings against a model, with what its outputs need."""

    diagnosis: Diagnosis
    recordings: List[Tuple[str, Trace]]
    controller_values: Dict[str, Any]
    model_source: str             # the parameters file, or "the paper's model"
    #: the data faults of the recordings diagnosed (recording name -> findings)
    findings: Dict[str, List[Finding]] = field(default_factory=dict)

    def contract(self) -> Dict[str, Any]:
        """The contract JSON (verdict, located, effects, fit), JSON-safe, with the
        recordings' data faults as ``data_fault`` effects at ``where: sensors``
        (:func:`with_data_faults`)."""
        return json_safe(with_data_faults(self.diagnosis.contract(with_diagnostics=False),
                                          self.findings))

    def diagnostics(self) -> Dict[str, Any]:
        """The diagnostics (``diagnostics.json``), JSON-safe."""
        return json_safe(self.diagnosis.diagnostics)


#: The findings that are faults of the data diagnosed; a recording cut short is whole up to
#: its cut (a note on stderr, not a fault of what was recorded).
DATA_FAULT_KINDS = ("gap", "duplicate_stamps", "nan")


def with_data_faults(contract: Dict[str, Any], findings: Dict[str, List[Finding]]
                     ) -> Dict[str, Any]:
    """The hook that lets the diagnosis report a data fault as one: each finding of
    :mod:`~tvc_estimator.recording.quality` (a gap, dropped messages, duplicated stamps, NaN,
    a recording cut short) becomes a ``data_fault`` effect at ``where: sensors`` and a
    located window of subsystem ``sensors``; the verdict is then ``mismatch`` (the data are
    not what a sound sensor gives), and ``unexplained`` structure found in recordings with
    data faults is reported once at ``where: sensors`` (with the subsystems it was in), not
    as physics. Effects kept by the fit gate are left as they are."""
    faults = [(name, f) for name, fs in findings.items() for f in fs
              if f.kind in DATA_FAULT_KINDS]
    if not faults:
        return contract
    out = dict(contract)
    effects = []
    moved = []
    for e in contract.get("effects", []):
        if e.get("name") == "unexplained":
            bags = sorted({n for n, _ in faults if n in e.get("evidence", "")})
            if bags:
                # structure no physics explains, in a recording whose data are faulty: the
                # data's, until a clean recording shows it
                moved.append(f"{e['where']}: {e['evidence']}")
                continue
        effects.append(e)
    if moved:
        effects.append({"name": "unexplained", "where": "sensors", "parameters": {},
                        "evidence": "residual structure in recordings with data faults (see "
                                    "data_fault), not taken for physics; it was in "
                        + " | ".join(moved)})
    effects += [{"name": "data_fault", "where": "sensors", "parameters": {},
                 "evidence": f"{f.kind}: {f.message}"} for _, f in faults]
    out["effects"] = effects
    out["located"] = list(contract.get("located", [])) + [
        {"bag": name, "subsystem": "sensors", "signal": f.signal or None,
         "t_start": f.t_start, "t_end": f.t_end, "band_hz": None, "regime": f.kind,
         "score": float(f.count)} for name, f in faults]
    out["verdict"] = "mismatch"
    return out


#: Wall seconds to read one recording (measured like the diagnosis's STAGE_SECONDS): the
#: reading's weight in the time left a progress display shows.
READ_SECONDS = 0.1


def pendulum_progress(paths: Sequence[str], quiet: bool = False) -> Progress:
    """The progress of a pendulum-rig diagnosis on stderr (a terminal only): each recording
    read, then each stage of the diagnosis (:data:`STAGE_SECONDS`), with the time left."""
    n = len(paths)
    return Progress(n + len(STAGE_SECONDS), label="diagnosis", quiet=quiet,
                    work=n * (READ_SECONDS + sum(STAGE_SECONDS.values())))


def read_pendulum_recordings(paths: Sequence[str], block: float,
                             preloaded: Optional[Dict[str, Trace]] = None,
                             errors: Optional[List[str]] = None,
                             progress: Optional[Progress] = None,
                             spring_rate: Optional[float] = None
                             ) -> Tuple[List[Tuple[str, Trace]], Dict[str, List[Finding]]]:
    """The recordings as the diagnosis reads them (named uniquely), and their data faults.

    A recording that cannot be read, has an ``error`` finding (too short, implausible
    scale: ``spring_rate`` the model's, default the paper's) or is shorter than two held-out
    blocks is one line in ``errors`` and left out (the others go on); with ``errors`` None the
    first such raises :class:`~tvc_common.errors.UnusableInput`. ``progress``: told of each
    recording read."""
    preloaded = {} if preloaded is None else preloaded
    recs: List[Tuple[str, Trace]] = []
    faults: Dict[str, List[Finding]] = {}
    names: set = set()
    for path in paths:
        if progress is not None:
            progress.start(f"read {path}", work=READ_SECONDS)
        try:
            tr, found = load_recording_checked(path, **READ_OPTIONS, spring_rate=spring_rate)
            preloaded.pop(path, None)
            # an .npz's own time base with holes is off the grid the diagnosis needs (a
            # bag's stamps are read onto it, holes held, and stay data faults)
            refused = [f.message + ("; the diagnosis needs one sample per control period"
                                    if f.kind == "gap" else "")
                       for f in found if f.severity == "error"
                       or (f.kind == "gap" and f.signal == "t")]
            span = float(tr.t[-1] - tr.t[0]) if len(tr.t) else 0.0
            if not refused:
                # nothing says what it was commanded: left out here, not the batch stopped
                # in the re-simulation
                recorded_inputs(tr, path)
            if not refused and span < 2 * block:
                refused.append(f"{path}: {span:.3g} s long; the diagnosis holds out blocks of "
                               f"--block {block:g} s and needs two or more "
                               f"({2 * block:g} s): record longer or lower --block")
            if refused:
                raise UnusableInput(refused[0])
        except UnusableInput as exc:       # RecordingError too
            if errors is None:
                raise
            errors.append(str(exc))
            continue
        finally:
            if progress is not None:
                progress.done(f"read {path}")
        base = os.path.basename(os.path.normpath(path))
        name = _unique_name(base, base[:-4] if base.endswith(".npz") else base, names)
        recs.append((name, tr))
        if found:
            faults[name] = found
    return recs, faults


def diagnose_pendulum(paths: Sequence[str], params: Optional[str] = None, *,
                      block: float = 0.3, holdout: str = "blocks", max_effects: int = 3,
                      simulate_fit: bool = True, log: Log = None,
                      preloaded: Optional[Dict[str, Trace]] = None,
                      jobs: int = 1, errors: Optional[List[str]] = None,
                      progress: Optional[Progress] = None,
                      scheduler: Optional[str] = None) -> PendulumDiagnosis:
    """Read the recordings (:func:`read_pendulum_recordings`; ``errors``: collect one line
    per recording left out instead of raising), load the model (``params``: a parameters
    YAML with a plant section; None: the paper's) and diagnose; ``progress``
    (:func:`pendulum_progress`) is told of each recording read and each stage; ``jobs``
    worker processes or the Dask ``scheduler`` (an address) run the re-simulations.

    Raises :class:`~tvc_common.errors.InvalidParameter` or
    :class:`~tvc_common.errors.UnusableInput` (one line) for input that cannot be used.
    """
    plant, ctrl, ctrl_values = load_models(params, require_plant=True)
    recs, faults = read_pendulum_recordings(paths, block, preloaded, errors, progress,
                                            spring_rate=plant.spring_rate)
    if not recs:
        raise UnusableInput("no usable recording" + (" (each said why above)" if errors
                                                      else ""))
    diag = diagnose(recs, plant, ctrl, block=block, holdout=holdout, max_effects=max_effects,
                    simulate_fit=simulate_fit, log=log, jobs=jobs, progress=progress,
                    scheduler=scheduler)
    return PendulumDiagnosis(diag, recs, ctrl_values, params or "the paper's model", faults)


def write_pendulum_diagnosis(result: PendulumDiagnosis, json_path: str,
                             out: Optional[str] = None, block: float = 0.3,
                             plots: bool = True, errors: Sequence[str] = (),
                             command: str = "") -> None:
    """The contract JSON; with ``out``, params_fitted.yaml, diagnostics.json, (``plots``)
    the plots and report.html (the page; ``errors``: the recordings left out, ``command``:
    as typed) there, all or nothing (staged, then moved in; the JSON last). Raises
    OSError."""
    if out:
        with StagedOutput(out) as stage:
            write_params(os.path.join(stage.dir, "params_fitted.yaml"), result.diagnosis,
                         result.controller_values, source=result.model_source)
            diagnostics = result.diagnostics()
            atomic_write_text(os.path.join(stage.dir, "diagnostics.json"),
                              json.dumps(diagnostics, indent=1) + "\n")
            figures = (read_figures(plot(result.diagnosis, result.recordings, stage.dir,
                                         block)) if plots else [])
            spans = {name: (float(tr.t[0]), float(tr.t[-1])) for name, tr in result.recordings}
            write_page(stage.dir, diagnosis_page(result.contract(), spans, figures,
                                                 diagnostics, result.model_source, errors,
                                                 command))
            _check_json_path(json_path)
            stage.commit()
    atomic_write_text(json_path, json.dumps(result.contract(), indent=2) + "\n")


def _check_json_path(path: str) -> None:
    """Raise :class:`~tvc_common.errors.OutputError` where the contract JSON cannot go (a
    directory, a folder that cannot be made), before any output is moved in."""
    if os.path.isdir(path):
        raise OutputError(f"{path}: is a directory; give --json a file name")
    output_directory(os.path.dirname(os.path.abspath(path)))


# ------------------------------------------------------------------------------------------
# the rigid single-axis rig (EMPS)
# ------------------------------------------------------------------------------------------

def is_rigid_request(recordings: Sequence[str], params: Optional[str], viscous_only: bool,
                     preloaded: Dict[str, Any]) -> bool:
    """Whether a tvc-diagnose invocation is for the rigid axis: --viscous-only, a model file
    with a tvc_rigid_axis section, a .mat/.csv recording, or a bag whose description is a
    rigid axis's. Bags read here are kept in ``preloaded`` (path -> Trace) for the caller;
    anything unreadable is left for the caller's own error handling."""
    if viscous_only:
        return True
    if params:
        try:
            if MODEL_SECTION in load_params_file(params):
                return True
        except Exception:
            pass
    rigid = False
    for path in recordings:
        if path.lower().endswith(SOURCE_EXTENSIONS):
            rigid = True
            continue
        try:
            tr = load_recording(path, **READ_OPTIONS)
        except Exception:
            continue
        preloaded[path] = tr
        rigid = rigid or is_rigid_description(tr.description)
    return rigid


def load_rigid_model(params: Optional[str], viscous_only: bool) -> Optional[RigidModel]:
    """The rigid-axis model of a parameters file's tvc_rigid_axis section; None with
    ``viscous_only`` (each recording's own viscous fit). Raises ValueError (one line)."""
    if params and viscous_only:
        raise UnusableInput("give either --params (a tvc_rigid_axis model) or --viscous-only, "
                            "not both")
    if params:
        sections = load_params_file(params)
        if MODEL_SECTION not in sections:
            raise UnusableInput(f"{params}: no {MODEL_SECTION} section; a rigid-axis "
                                "recording needs a rigid-axis model (M, Fv, Fc, offset), e.g. "
                                "from tvc-emps --viscous-only-model, or --viscous-only")
        return model_from_mapping(sections[MODEL_SECTION], where=params)
    if not viscous_only:
        raise UnusableInput("rigid-axis recording: give its model with --params (a "
                            "tvc_rigid_axis section, e.g. from tvc-emps --viscous-only-model) "
                            "or --viscous-only")
    return None


@dataclass
class RigidResult:
    """One rigid-axis recording's diagnosis, from the model it started from."""

    name: str
    path: str
    recording: AxisRecording
    model: RigidModel
    diagnosis: RigidDiagnosis


def _read_rigid(path: str, mapping: Optional[str], preloaded: Dict[str, Any]) -> Trace:
    if path.lower().endswith(SOURCE_EXTENSIONS):
        trace = trace_from_file(path, mapping)
    else:
        trace = preloaded.get(path) or load_recording(path, **READ_OPTIONS)
    if not is_rigid_description(trace.description):
        raise UnusableInput(f"{path}: not a rigid-axis recording (its description has no "
                            "drive_gain_N_per_V and cascaded_p_pv controller); diagnose "
                            "pendulum-rig and rigid-axis recordings separately")
    return trace


def diagnose_rigid(paths: Sequence[str], model: Optional[RigidModel], *,
                   mapping: Optional[str] = None, block: float = 1.0, max_effects: int = 3,
                   simulate_fit: bool = True, log: Log = None,
                   preloaded: Optional[Dict[str, Any]] = None,
                   errors: Optional[List[str]] = None,
                   progress: Optional[Progress] = None) -> List[RigidResult]:
    """Diagnose each rigid-axis recording (:mod:`tvc_estimator.diagnosis.rigid`) from
    ``model``, or, if None, from its own viscous-only IDIM-LS fit (M, Fv). A recording that
    cannot be used is one line in ``errors`` and the others go on; with ``errors`` None the
    first raises ValueError (one line). ``progress``: told of each recording started and
    done."""
    preloaded = {} if preloaded is None else preloaded
    results = []
    names: set = set()
    for path in paths:
        if progress is not None:
            progress.start(path)
        try:
            result = _diagnose_rigid_one(path, model, mapping, block, max_effects,
                                         simulate_fit, log, preloaded, names, errors)
        finally:
            if progress is not None:
                progress.done(path)
        if result is not None:
            results.append(result)
    return results


def _diagnose_rigid_one(path: str, model: Optional[RigidModel], mapping: Optional[str],
                        block: float, max_effects: int, simulate_fit: bool, log: Log,
                        preloaded: Dict[str, Any], names: set,
                        errors: Optional[List[str]]) -> Optional[RigidResult]:
    """One recording of :func:`diagnose_rigid`; None when it is left out (its line in
    ``errors``)."""
    base = os.path.basename(os.path.normpath(path))
    stem = os.path.splitext(base)[0] if base.lower().endswith(
        SOURCE_EXTENSIONS + (".npz",)) else base
    try:
        trace = _read_rigid(path, mapping, preloaded)
        rec = AxisRecording.from_trace(trace, source=path)
    except ValueError as exc:
        if errors is None:
            raise
        errors.append(str(exc))
        return None
    name = _unique_name(base, stem, names)
    m = model if model is not None else (lambda p: RigidModel(M=p.M, Fv=p.Fv))(
        idim_ls(rec, IdimOptions(coulomb=False, offset=False), draws=0).params)
    if log:
        log(f"{name}: diagnosing from M = {m.M:.6g} kg, Fv = {m.Fv:.6g} N s/m, "
            f"Fc = {m.Fc:.6g} N, offset = {m.offset:.6g} N")
    diag = diagnose_axis(rec, m, name, block=block, max_effects=max_effects,
                         simulate_fit=simulate_fit, log=log)
    diag.diagnostics["subsystems"] = subsystem_coverage(sorted(trace.signals))
    if log:
        for row in diag.diagnostics["subsystems"]:
            if not row["assessable"]:
                log(f"{name}: {row['subsystem']} not assessable: {row['why_not']}")
    return RigidResult(name, path, rec, m, diag)


def rigid_contract(results: Sequence[RigidResult]) -> Dict[str, Any]:
    """One contract for the recordings: one's own; for several, verdict mismatch if any is,
    effects and fits per recording."""
    if len(results) == 1:
        return results[0].diagnosis.contract()
    cs = [r.diagnosis.contract() for r in results]
    return {"verdict": "mismatch" if any(c["verdict"] == "mismatch" for c in cs)
            else "consistent",
            "located": [w for c in cs for w in c["located"]],
            "effects": [{**e, "evidence": f"{r.name}: {e['evidence']}"}
                        for r, c in zip(results, cs) for e in c["effects"]],
            "fit": {"before": {f"{r.name}:{k}": v for r, c in zip(results, cs)
                               for k, v in c["fit"]["before"].items()},
                    "after": {f"{r.name}:{k}": v for r, c in zip(results, cs)
                              for k, v in c["fit"]["after"].items()},
                    "held_out": True}}


def write_rigid_diagnosis(results: Sequence[RigidResult], json_path: str,
                          out: Optional[str] = None, model_source: Optional[str] = None,
                          plots: bool = True, errors: Sequence[str] = (),
                          command: str = "") -> None:
    """The contract JSON; with ``out``, params_fitted.yaml (a tvc_rigid_axis model file, from
    the first recording), diagnostics.json, (``plots``) fit_<name>.png and report.html
    there. Raises OSError."""
    if out:
        with StagedOutput(out) as stage:
            figures = _write_rigid_set(results, stage.dir, model_source, plots)
            spans = {r.name: (float(r.recording.t[0]), float(r.recording.t[-1]))
                     for r in results}
            write_page(stage.dir, diagnosis_page(
                json_safe(rigid_contract(results)), spans, figures,
                model_source=model_source or "a viscous-only fit (M, Fv) of each recording",
                errors=errors, command=command))
            _check_json_path(json_path)
            stage.commit()
    atomic_write_text(json_path, json.dumps(json_safe(rigid_contract(results)), indent=2)
                      + "\n")


def _write_rigid_set(results: Sequence[RigidResult], out: str, model_source: Optional[str],
                     plots: bool) -> List[FigureFile]:
    first = results[0]
    diag = first.diagnosis
    effects = ", ".join(e["name"] for e in diag.effects) or "none"
    write_params_file(
        os.path.join(out, "params_fitted.yaml"),
        {MODEL_SECTION: model_to_mapping(diag.model_after)},
        header=(f"Updated by tvc-diagnose from {model_source or 'a viscous-only fit'} on "
                f"{first.path}" + (f" (the first of {len(results)} recordings)"
                                   if len(results) > 1 else "")
                + f": verdict {diag.verdict}; effects {effects}.\n"
                "Linear parameters re-fitted on the held-in blocks; run again with "
                "tvc-diagnose --params this file."))
    atomic_write_text(os.path.join(out, "diagnostics.json"),
                      json.dumps(json_safe({r.name: r.diagnosis.diagnostics for r in results}),
                                 indent=1) + "\n")
    figures = []
    if plots:
        for r in results:
            figures.append((f"fit_{r.name}.png", plot_png(r.diagnosis, r.recording)))
            atomic_write_bytes(os.path.join(out, figures[-1][0]), figures[-1][1])
    return figures


# ------------------------------------------------------------------------------------------
# tvc-diagnose
# ------------------------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(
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
    ap.add_argument("--out", help="directory for plots, params_fitted.yaml, diagnostics.json, "
                                  "report.html")
    ap.add_argument("--block", type=positive_float, default=None,
                    help="held-out block length [s] (default 0.3; rigid axis 1.0)")
    ap.add_argument("--holdout", choices=("blocks", "recordings"), default="blocks")
    ap.add_argument("--max-effects", type=int, default=3)
    ap.add_argument("--no-sim", action="store_true",
                    help="skip the closed-loop re-simulation (no NRMSE, no plots, and no "
                         "fit gate: every significant effect is kept)")
    ap.add_argument("--no-plots", action="store_true",
                    help="with --out: write no figures (the JSON, the model file, "
                         "diagnostics.json and report.html, without its figures, still)")
    ap.add_argument("--quiet", action="store_true",
                    help="no progress on stderr (the diagnosis's lines, and on a terminal "
                         "the stage under way, elapsed and time left)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="worker processes for the closed-loop re-simulations (default: the "
                         "machine's cores; the result does not depend on it)")
    ap.add_argument("--scheduler", metavar="ADDRESS",
                    help="run the re-simulations on this Dask distributed scheduler's workers "
                         "instead (tcp://host:port; they need this workspace on their "
                         "PYTHONPATH; the same result)")
    ap.add_argument("--viscous-only", action="store_true",
                    help="rigid axis: start from M, Fv fitted by IDIM-LS to the recording "
                         "(viscous friction only) instead of --params")
    ap.add_argument("--mapping", help="rigid axis: importer mapping for a .mat/.csv "
                                      "(default for .mat: the EMPS mapping)")
    return ap


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``tvc-diagnose``: locate and name the mismatch between a model and recordings; see
    ``tvc-diagnose --help``."""
    args = _parser().parse_args(argv)
    # the rigid single-axis rig has its own diagnosis (tvc_estimator.diagnosis.rigid)
    preloaded: dict = {}
    if is_rigid_request(args.recordings, args.params, args.viscous_only, preloaded):
        return _rigid_main(args, preloaded, argv)
    block = 0.3 if args.block is None else args.block
    if not (block > 0):
        return fail(f"--block {block!r}: must be > 0 s")
    errors: List[str] = []
    if args.scheduler:
        try:
            threads = check_scheduler(args.scheduler)
        except BatchError as exc:
            return fail(str(exc))
    progress = pendulum_progress(args.recordings, quiet=args.quiet)
    log = None if args.quiet else progress.log
    if log and args.scheduler:
        log(f"re-simulations on the Dask cluster at {args.scheduler} ({threads} worker "
            "threads)")
    try:
        with progress:
            result = diagnose_pendulum(args.recordings, args.params, block=block,
                                       holdout=args.holdout, max_effects=args.max_effects,
                                       simulate_fit=not args.no_sim, log=log,
                                       preloaded=preloaded, jobs=max(1, args.jobs),
                                       errors=errors, progress=progress,
                                       scheduler=args.scheduler)
    except (UnusableInput, InvalidParameter) as exc:
        for line in errors:         # the recordings left out, one line each
            print(f"error: {line}", file=sys.stderr)
        return 2 if errors and str(exc).startswith("no usable recording") else fail(str(exc))
    for line in errors:
        print(f"error: {line}", file=sys.stderr)
    try:
        write_pendulum_diagnosis(result, args.json, args.out, block,
                                 plots=not (args.no_sim or args.no_plots),
                                 errors=errors, command=command_line("tvc-diagnose", argv))
    except OSError as exc:
        return fail(_not_written(args, exc))
    if log:
        diag = result.diagnosis
        contract = result.contract()
        eff = ", ".join(f"{e['name']}@{e['where']}" for e in contract["effects"]) or "none"
        below = ", ".join(f"{e['name']}@{e['where']}"
                          for e in diag.diagnostics.get("below_fit_gate", []))
        for f in (f for fs in result.findings.values() for f in fs):
            log(f"{'data fault' if f.kind in DATA_FAULT_KINDS else 'note'}: {f.message}")
        log(f"verdict: {contract['verdict']}; effects: {eff}; "
            + (f"significant but below the fit gate: {below}; " if below else "")
            + f"{diag.timings.get('total', 0):.1f} s")
        _log_events(contract["effects"], log)
    # recordings left out: the diagnosis of the others is written, the batch is not whole
    return 1 if errors else 0


def _not_written(args, exc: OSError) -> str:
    """The one line of outputs that could not be written (the set is staged: nothing of it
    was)."""
    if isinstance(exc, OutputError):
        return str(exc)
    return (f"{args.out or args.json}: cannot write the outputs ({exc.strerror or exc}); "
            "nothing was changed there (free space or choose another --out/--json)")


def _log_events(effects: Sequence[Dict[str, Any]], log: Log) -> None:
    """One line per effect located by its events (an input the recorded commands do not
    explain): how many, and the largest three with their times."""
    for e in effects:
        events = e.get("events") or []
        if not events:
            continue
        unit = "V" if "peak_V" in events[0] else "A"
        big = sorted(events, key=lambda ev: -abs(ev[f"peak_{unit}"]))[:3]
        where = ", ".join(f"{ev[f'peak_{unit}']:+.3g} {unit}"
                          + (f" ({ev['peak_N']:+.4g} N)" if "peak_N" in ev else "")
                          + (f" in {ev['bag']}" if "bag" in ev else "")
                          + f" at t = {ev['t_peak_s']:.3f} s" for ev in big)
        log(f"{e['name']}@{e['where']}: {len(events)} event(s) listed, the largest {where}")


def _rigid_main(args, preloaded: Dict[str, Any],
                argv: Optional[Sequence[str]] = None) -> int:
    """tvc-diagnose for rigid-axis recordings: the contract JSON, and with --out the
    before/after plot, params_fitted.yaml (a tvc_rigid_axis model file) and
    diagnostics.json. One line and exit 2 on unusable input."""
    block = 1.0 if args.block is None else args.block
    if not (block > 0):
        return fail(f"--block {block!r}: must be > 0 s")
    if args.max_effects < 0:
        return fail(f"--max-effects {args.max_effects}: must be >= 0")
    if args.holdout != "blocks":
        return fail("--holdout recordings: the rigid-axis diagnosis holds out blocks of each "
                    "recording (--block seconds); drop --holdout")
    errors: List[str] = []
    progress = Progress(len(args.recordings), label="diagnosis", quiet=args.quiet)
    log = None if args.quiet else progress.log
    try:
        with progress:
            model = load_rigid_model(args.params, args.viscous_only)
            results = diagnose_rigid(args.recordings, model, mapping=args.mapping,
                                     block=block, max_effects=args.max_effects,
                                     simulate_fit=not args.no_sim, log=log,
                                     preloaded=preloaded, errors=errors, progress=progress)
    except ValueError as exc:    # unusable input of every kind: one line
        return fail(str(exc))
    for line in errors:
        print(f"error: {line}", file=sys.stderr)
    if not results:
        return 2
    try:
        write_rigid_diagnosis(results, args.json, args.out, args.params,
                              plots=not (args.no_sim or args.no_plots), errors=errors,
                              command=command_line("tvc-diagnose", argv))
    except OSError as exc:
        return fail(_not_written(args, exc))
    if log:
        for r in results:
            eff = ", ".join(f"{e['name']}@{e['where']}" for e in r.diagnosis.effects) or "none"
            log(f"{r.name}: verdict: {r.diagnosis.verdict}; effects: {eff}")
            _log_events(r.diagnosis.effects, log)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
