"""A model of the suite as named linear state-space systems, for MATLAB and python-control.

The systems are the suite's own, not rebuilt: the open-loop plant is
:func:`tvc_plant_sim.linear_model.linear_plant` (the two-mass mechanics and motor electrics
of eq. 15, Fig. 3), the closed loop is :func:`~tvc_estimator.model.linear_closed_loop.closed_loop`
(Fig. 4: PID position loop, DFF, PI current loop, as continuous filters), and the rigid axis
is the benchmark's force balance ``M q'' + Fv q' = F`` (its Coulomb friction and offset are
not linear and stay in the parameters only). This module names their states, inputs and
outputs with their SI units and writes them as a MATLAB ``.mat`` (v5, ``scipy.io.savemat``)
and as a Python file that builds python-control ``StateSpace`` objects.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import control
import numpy as np
import scipy.io

from tvc_common.contract import SIGNAL_UNITS
from tvc_controller.parameters import ControllerParameters
from tvc_estimator.model.linear_closed_loop import closed_loop
from tvc_plant_sim.linear_model import linear_plant
from tvc_plant_sim.parameters import PlantParameters

__all__ = ["LinearSystem", "plant_system", "closed_loop_system", "rigid_axis_system",
           "to_statespace", "mat_bytes", "python_control_source"]

#: the plant's inputs, ``u = [V, F_d]`` (eq. 10: the hammer force at the actuator's arm)
PLANT_INPUTS = (("motor_voltage", "V"), ("disturbance_force", "N"))
#: the closed loop's inputs: the command, the disturbance, and ``w`` added to the fed-back
#: position (where the loop is broken for margins)
CLOSED_LOOP_INPUTS = (("position_command", "m"), ("disturbance_force", "N"),
                      ("feedback_offset", "m"))
#: the controller's states in :func:`closed_loop`, in its order, with their units
CONTROLLER_STATES = (("pid_integral", "m s"), ("pid_derivative_filter", "m"),
                     ("dff_filter", "N s"), ("current_integral", "A s"))
#: outputs beyond the signal table's: the fed-back position
EXTRA_OUTPUT_UNITS = {"loop_position": "m"}


@dataclass(frozen=True)
class LinearSystem:
    """Continuous ``x' = A x + B u``, ``y = C x + D u`` (SI) with named, unit-labelled states,
    inputs and outputs, and what it leaves out."""

    name: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    states: Tuple[str, ...]
    state_units: Tuple[str, ...]
    inputs: Tuple[str, ...]
    input_units: Tuple[str, ...]
    outputs: Tuple[str, ...]
    output_units: Tuple[str, ...]
    description: str

    def response(self, freqs_hz: Sequence[float]) -> np.ndarray:
        """Complex ``C (j w I - A)^-1 B + D``, shape (n_freq, n_out, n_in)."""
        eye = np.eye(self.A.shape[0])
        return np.array([self.C @ np.linalg.solve(2j * math.pi * f * eye - self.A, self.B)
                         + self.D for f in np.asarray(freqs_hz, dtype=float)])


def _output_units(outputs: Sequence[str]) -> Tuple[str, ...]:
    return tuple(SIGNAL_UNITS.get(n) or EXTRA_OUTPUT_UNITS[n] for n in outputs)


def _plant_states(plant: PlantParameters) -> Tuple[Tuple[str, ...], Tuple[str, ...]]:
    s = linear_plant(plant).structure
    names: List[str] = []
    units: List[str] = []
    for body in s.bodies:       # the structure's state order: [x_b, v_b] per body, then I
        names += [f"{body.name}_position", f"{body.name}_velocity"]
        units += ["m", "m/s"]
    return tuple(names) + ("motor_current",), tuple(units) + ("A",)


def plant_system(plant: PlantParameters) -> LinearSystem:
    """The open-loop plant, :func:`~tvc_plant_sim.linear_model.linear_plant`: inputs motor
    voltage and disturbance force, outputs the plant's named signals."""
    lp = linear_plant(plant)
    states, units = _plant_states(plant)
    return LinearSystem(
        name="plant", A=lp.A.copy(), B=lp.B.copy(), C=lp.C.copy(),
        D=np.zeros((lp.C.shape[0], lp.B.shape[1])), states=states, state_units=units,
        inputs=tuple(n for n, _ in PLANT_INPUTS), input_units=tuple(u for _, u in PLANT_INPUTS),
        outputs=lp.outputs, output_units=_output_units(lp.outputs),
        description=f"open-loop plant ({plant.rig} rig, {plant.attachment}), linear part "
                    "(eq. 15 with the motor electrics; friction, backlash, limits left out)")


def closed_loop_system(plant: PlantParameters, ctrl: ControllerParameters) -> LinearSystem:
    """The closed loop of Fig. 4, :func:`~tvc_estimator.model.linear_closed_loop.closed_loop`:
    inputs position command, disturbance force and feedback offset."""
    cl = closed_loop(plant, ctrl)
    states, units = _plant_states(plant)
    return LinearSystem(
        name="closed_loop", A=cl.A.copy(), B=cl.B.copy(), C=cl.C.copy(),
        D=np.zeros((cl.C.shape[0], cl.B.shape[1])),
        states=states + tuple(n for n, _ in CONTROLLER_STATES),
        state_units=units + tuple(u for _, u in CONTROLLER_STATES),
        inputs=tuple(n for n, _ in CLOSED_LOOP_INPUTS),
        input_units=tuple(u for _, u in CLOSED_LOOP_INPUTS),
        outputs=cl.outputs, output_units=_output_units(cl.outputs),
        description="closed loop of Fig. 4 (continuous PID on the "
                    f"{ctrl.position_feedback} position, DFF "
                    f"{'on' if ctrl.dff_enabled else 'off'}, PI current loop; the digital "
                    f"controller's sample-and-hold at {ctrl.period:g} s is left out)")


def rigid_axis_system(M: float, Fv: float) -> LinearSystem:
    """The rigid axis's linear part, ``M q'' + Fv q' = F``: input the drive force, outputs
    position and velocity."""
    return LinearSystem(
        name="rigid_axis", A=np.array([[0.0, 1.0], [0.0, -Fv / M]]),
        B=np.array([[0.0], [1.0 / M]]), C=np.eye(2), D=np.zeros((2, 1)),
        states=("actuator_position", "actuator_velocity"), state_units=("m", "m/s"),
        inputs=("drive_force",), input_units=("N",),
        outputs=("actuator_position", "actuator_velocity"), output_units=("m", "m/s"),
        description="rigid axis M q'' + Fv q' = F (Coulomb friction, offset, delay and "
                    "asymmetry are not linear: in the parameters only)")


def to_statespace(system: LinearSystem) -> control.StateSpace:
    """The system as a continuous python-control ``StateSpace`` with its names."""
    return control.ss(system.A, system.B, system.C, system.D, states=list(system.states),
                      inputs=list(system.inputs), outputs=list(system.outputs),
                      name=system.name)


# ------------------------------------------------------------------------------------------
# writers
# ------------------------------------------------------------------------------------------

def _cell(names: Sequence[str]) -> np.ndarray:
    """A MATLAB cell array of char (a column, as MATLAB's ss() takes StateName)."""
    out = np.empty((len(names), 1), dtype=object)
    for i, n in enumerate(names):
        out[i, 0] = str(n)
    return out


def _mat_value(v: Any) -> Any:
    if v is None:
        return np.array([])             # MATLAB's []: not given
    if isinstance(v, bool):
        return bool(v)
    return v


def mat_bytes(source: str, systems: Sequence[LinearSystem],
              parameters: Mapping[str, Mapping[str, Any]],
              units: Mapping[str, Mapping[str, str]], notes: Mapping[str, str]) -> bytes:
    """A MATLAB v5 ``.mat`` holding ``source``, ``parameters.<section>.<name>`` (SI) with
    ``units.<section>.<name>``, and one struct per system with ``A, B, C, D``,
    ``StateName/StateUnit, InputName/InputUnit, OutputName/OutputUnit`` (cell arrays, as
    MATLAB's ``ss`` takes them) and its ``description``."""
    doc: Dict[str, Any] = {
        "source": source,
        "parameters": {sec: {k: _mat_value(v) for k, v in vals.items()}
                       for sec, vals in parameters.items()},
        "units": {sec: {k: units.get(sec, {}).get(k, "") for k in vals}
                  for sec, vals in parameters.items()},
        "notes": dict(notes),
        "systems": _cell([s.name for s in systems]),
    }
    for s in systems:
        doc[s.name] = {
            "A": s.A, "B": s.B, "C": s.C, "D": s.D,
            "StateName": _cell(s.states), "StateUnit": _cell(s.state_units),
            "InputName": _cell(s.inputs), "InputUnit": _cell(s.input_units),
            "OutputName": _cell(s.outputs), "OutputUnit": _cell(s.output_units),
            "description": s.description,
        }
    buf = io.BytesIO()
    scipy.io.savemat(buf, doc, format="5", long_field_names=True, do_compression=True,
                     oned_as="column")
    return buf.getvalue()


def _py(v: Any) -> str:
    """A Python literal that reads back to exactly ``v`` (floats by repr, infinities and
    NaN spelled out)."""
    if isinstance(v, float) and not math.isfinite(v):
        return "math.nan" if math.isnan(v) else ("math.inf" if v > 0 else "-math.inf")
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{k!r}: {_py(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_py(x) for x in v) + "]"
    if isinstance(v, (np.floating, np.integer)):
        return repr(v.item())
    return repr(v)


def _matrix(a: np.ndarray, indent: str) -> str:
    rows = [f"{indent}    [{', '.join(repr(float(x)) for x in row)}]," for row in a]
    return "np.array([\n" + "\n".join(rows) + f"\n{indent}], dtype=float).reshape" \
        f"({a.shape[0]}, {a.shape[1]})"


def python_control_source(source: str, systems: Sequence[LinearSystem],
                          parameters: Mapping[str, Mapping[str, Any]],
                          units: Mapping[str, Mapping[str, str]],
                          notes: Optional[Mapping[str, str]] = None) -> str:
    """A Python file that builds each system as a python-control ``StateSpace`` (named as
    in ``systems``) with the exact matrices, and holds ``PARAMETERS`` (SI) and ``UNITS``.
    Read it with ``runpy.run_path(path)["plant"]`` or import it as a module."""
    names = ", ".join(s.name for s in systems)
    unit_table = {sec: {n: units.get(sec, {}).get(n, "") for n in vals}
                  for sec, vals in parameters.items()}
    lines = [
        f'"""python-control model of {source}, written by tvc-export (SI units).',
        "",
        f"Systems: {names} (continuous StateSpace, named states/inputs/outputs). Use:",
        f"    import runpy; m = runpy.run_path(THIS_FILE); sys = m[{systems[0].name!r}]",
        '"""',
        "",
        "import math  # noqa: F401  (infinite parameters are math.inf)",
        "",
        "import control",
        "import numpy as np",
        "",
        f"SOURCE = {source!r}",
        f"PARAMETERS = {_py({k: dict(v) for k, v in parameters.items()})}",
        f"UNITS = {_py(unit_table)}",
        f"NOTES = {_py(dict(notes or {}))}",
        "",
    ]
    for s in systems:
        labels = {"states": list(s.state_units), "inputs": list(s.input_units),
                  "outputs": list(s.output_units)}
        lines += [
            f"# {s.description}",
            f"{s.name} = control.ss(",
            f"    {_matrix(s.A, '    ')},",
            f"    {_matrix(s.B, '    ')},",
            f"    {_matrix(s.C, '    ')},",
            f"    {_matrix(s.D, '    ')},",
            f"    states={list(s.states)!r},",
            f"    inputs={list(s.inputs)!r},",
            f"    outputs={list(s.outputs)!r},",
            f"    name={s.name!r})",
            f"{s.name.upper()}_UNITS = {_py(labels)}",
            "",
        ]
    lines.append(f"SYSTEMS = {{{', '.join(f'{s.name!r}: {s.name}' for s in systems)}}}")
    return "\n".join(lines) + "\n"
