"""``tvc-export``: a model file of the suite to MATLAB (``.mat``) and python-control, around
:mod:`tvc_estimator.model.export`.

A model file is any ROS 2 parameters YAML of the suite: ``tvc-estimate``'s ``params.yaml``,
``tvc-diagnose``'s ``params_fitted.yaml``, the shipped ``src/tvc_plant_sim/config/paper.yaml``,
a rigid-axis model (``tvc-emps --viscous-only-model``, a rigid ``params_fitted.yaml``). With
a ``tvc_plant_sim`` section it exports the open-loop plant and the closed loop (the file's
controller laid over the paper's, as every tool reads it); with a ``tvc_rigid_axis`` section
the rigid axis.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from tvc_common.errors import ArgumentParser, InvalidParameter, UnusableInput, fail
from tvc_common.params_file import (
    CONTROLLER_SECTION,
    PLANT_SECTION,
    RIGID_AXIS_SECTION,
    load_params_file,
)
from tvc_controller.parameters import PARAMETER_RANGES
from tvc_estimator.diagnosis.rigid.model import MODEL_KEYS, model_from_mapping, model_to_mapping
from tvc_estimator.model.export import (
    LinearSystem,
    closed_loop_system,
    mat_bytes,
    plant_system,
    python_control_source,
    rigid_axis_system,
)
from tvc_estimator.model.paper_params import load_models
from tvc_plant_sim.node_parameters import PLANT_RANGES

__all__ = ["ExportedModel", "export_model", "main"]


@dataclass(frozen=True)
class ExportedModel:
    """What a model file exports: its linear systems, its parameters (SI) per section with
    their units, and notes on where values came from and what the systems leave out."""

    source: str
    systems: Tuple[LinearSystem, ...]
    parameters: Dict[str, Dict[str, Any]]
    units: Dict[str, Dict[str, str]]
    notes: Dict[str, str]

    def system(self, name: str) -> LinearSystem:
        """The system called ``name`` (plant, closed_loop, rigid_axis)."""
        return next(s for s in self.systems if s.name == name)


def export_model(path: str) -> ExportedModel:
    """The linear systems and parameters of the model file at ``path``.

    Raises ValueError (:class:`~tvc_common.errors.InvalidParameter`,
    :class:`~tvc_common.errors.UnusableInput`; one line) for a file that is not a model of
    the suite or holds values that cannot be used.
    """
    sections = load_params_file(path)
    systems: List[LinearSystem] = []
    params: Dict[str, Dict[str, Any]] = {}
    units: Dict[str, Dict[str, str]] = {}
    notes: Dict[str, str] = {}
    if PLANT_SECTION in sections:
        plant, ctrl, _ = load_models(path, require_plant=True)
        systems += [plant_system(plant), closed_loop_system(plant, ctrl)]
        params[PLANT_SECTION] = dataclasses.asdict(plant)
        params[CONTROLLER_SECTION] = ctrl.to_mapping()
        units[PLANT_SECTION] = {k: PLANT_RANGES[k][2] for k in params[PLANT_SECTION]
                                if k in PLANT_RANGES}
        units[CONTROLLER_SECTION] = {k: PARAMETER_RANGES[k][2]
                                     for k in params[CONTROLLER_SECTION]
                                     if k in PARAMETER_RANGES}
        notes["controller"] = ("the file's tvc_controller section over the paper's values"
                               if CONTROLLER_SECTION in sections else
                               "the paper's controller (the file has no tvc_controller "
                               "section)")
    if RIGID_AXIS_SECTION in sections:
        model = model_from_mapping(sections[RIGID_AXIS_SECTION], where=path)
        systems.append(rigid_axis_system(model.M, model.Fv))
        params[RIGID_AXIS_SECTION] = model_to_mapping(model)
        units[RIGID_AXIS_SECTION] = {k: MODEL_KEYS[k] for k in params[RIGID_AXIS_SECTION]}
        if model.asymmetric:
            notes["rigid_axis"] = ("friction differs by direction: the linear model uses "
                                   "Fv for dq > 0; Fv_neg is in the parameters")
    if not systems:
        raise UnusableInput(f"{path}: no {PLANT_SECTION} or {RIGID_AXIS_SECTION} section; give "
                            "a model file of the suite (tvc-estimate's params.yaml, "
                            "tvc-diagnose's params_fitted.yaml, "
                            "src/tvc_plant_sim/config/paper.yaml, tvc-emps "
                            "--viscous-only-model)")
    return ExportedModel(path, tuple(systems), params, units, notes)


def _summary(s: LinearSystem) -> List[str]:
    """What a system is, in four lines: states, inputs, outputs (with units), its poles."""
    poles = np.linalg.eigvals(s.A)
    tol = 1e-9 * float(max(abs(poles)))    # an exact zero pole, up to rounding
    moving = poles[abs(poles.real) > tol]
    slowest = float(max(moving.real)) if moving.size else 0.0
    at_zero = int(poles.size - moving.size)
    stable = ("unstable" if slowest > 0 else
              f"stable but for {at_zero} pole(s) at s = 0 (position integrates velocity)"
              if at_zero else "stable")
    return [f"  {s.name}: {len(s.states)} states: {', '.join(s.states)}",
            "    inputs: " + ", ".join(f"{n} [{u}]" for n, u in zip(s.inputs, s.input_units)),
            "    outputs: " + ", ".join(f"{n} [{u}]" for n, u in zip(s.outputs,
                                                                  s.output_units)),
            f"    poles: {stable}; slowest {'other ' if at_zero else ''}{slowest:.4g} 1/s"]


def _parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(
        prog="tvc-export",
        description="Export a model file of the suite (tvc-estimate's params.yaml, "
                    "tvc-diagnose's params_fitted.yaml, the shipped config YAMLs, rigid-axis "
                    "models) as linear state-space systems with named states, inputs and "
                    "outputs in SI: the open-loop plant and the closed loop of Fig. 4 (or the "
                    "rigid axis), to MATLAB (.mat v5: parameters with units, A B C D and the "
                    "names, ready for ss()) and to a Python file that builds python-control "
                    "StateSpace objects. Without --mat or --python-control it prints the "
                    "systems only.",
        epilog="example: tvc-export src/tvc_plant_sim/config/paper.yaml --mat out/paper.mat "
               "--python-control out/paper_model.py\n"
               "then in MATLAB: m = load('out/paper.mat'); G = ss(m.plant.A, m.plant.B, "
               "m.plant.C, m.plant.D, 'StateName', m.plant.StateName, 'InputName', "
               "m.plant.InputName, 'OutputName', m.plant.OutputName)\n"
               "or in Python: import runpy; G = runpy.run_path('out/paper_model.py')['plant']",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", metavar="MODEL.yaml", help="the model file (ROS 2 parameters YAML)")
    ap.add_argument("--mat", metavar="OUT.mat", help="write a MATLAB .mat (v5) here")
    ap.add_argument("--python-control", metavar="OUT.py",
                    help="write a Python file building python-control StateSpace objects")
    return ap


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``tvc-export``: a model file to MATLAB and python-control; see ``tvc-export --help``."""
    args = _parser().parse_args(argv)
    for out in (args.mat, args.python_control):
        if out and os.path.isdir(out):
            return fail(f"{out}: is a directory; give a file name")
    try:
        model = export_model(args.model)
    except (ValueError, InvalidParameter) as exc:
        return fail(str(exc))
    # both rendered, then written all or nothing
    outputs = []
    if args.mat:
        outputs.append((args.mat, mat_bytes(model.source, model.systems, model.parameters,
                                            model.units, model.notes)))
    if args.python_control:
        outputs.append((args.python_control, python_control_source(
            model.source, model.systems, model.parameters, model.units,
            model.notes).encode("utf-8")))
    print(f"{model.source}: " + ", ".join(s.name for s in model.systems))
    for s in model.systems:
        print("\n".join(_summary(s)))
    for key, note in model.notes.items():
        print(f"  note ({key}): {note}")
    try:
        _write_all(outputs)
    except _WriteFailed as exc:
        return fail(str(exc))
    if outputs:
        print("wrote " + ", ".join(p for p, _ in outputs))
    return 0


class _WriteFailed(OSError):
    """An output that could not be written; nothing was replaced."""


def _write_all(outputs: Sequence[Tuple[str, bytes]]) -> None:
    """Write every output beside its target first, then rename each into place: a failure
    (an unwritable directory, a full disk) leaves every target as it was."""
    staged: List[Tuple[str, str]] = []
    try:
        for path, data in outputs:
            directory = os.path.dirname(os.path.abspath(path))
            try:
                os.makedirs(directory, exist_ok=True)
                fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-",
                                           suffix=os.path.basename(path))
                staged.append((tmp, path))
                with os.fdopen(fd, "wb") as fh:
                    fh.write(data)
                    fh.flush()
                    os.fsync(fh.fileno())
            except OSError as exc:
                raise _WriteFailed(f"{path}: cannot write ({exc.strerror or exc}); nothing was "
                                   "written; choose another path") from None
        for tmp, path in staged:
            os.replace(tmp, path)
    finally:
        for tmp, _ in staged:
            if os.path.exists(tmp):
                os.unlink(tmp)
