"""A model validated on a recording it was not fitted to: simulated under the recording's
inputs, compared signal by signal.

Whatever wrote the model file (``tvc-estimate``'s params.yaml, ``tvc-emps``'s model file,
``tvc-diagnose``'s params_fitted.yaml), the comparison is the same:

- a **pendulum-rig** recording is re-simulated by the plant and controller of the file's
  ``tvc_plant_sim`` / ``tvc_controller`` sections under its recorded inputs (its profile or
  recorded setpoints, hammer blows and rig configuration:
  :func:`~tvc_estimator.diagnosis.resimulate.resimulate`), sensor noise off, the file's
  current-sensor offset kept (a validation re-estimates nothing);
- a **rigid-axis** recording (EMPS) is simulated in closed loop by the file's
  ``tvc_rigid_axis`` model (:func:`~tvc_estimator.diagnosis.rigid.simulate.simulate_model`)
  with the recorded reference and the recorded cascaded P/PV controller, from the measured
  initial state.

Per signal: NRMSE ``rms(m - s) / rms(m - mean(m))``
(:func:`~tvc_estimator.diagnosis.resimulate.nrmse`) and the relative error
``100 ||m - s|| / ||m||`` in % (:func:`relative_error`), the EMPS benchmark's measure of a
model's force (Janot, Gautier, Brunot 2019: 4.08 % for its IDIM-LS model on DATA_EMPS). On
the rigid axis the benchmark's own figure is the *inverse-model* force error: the recorded
drive force against the model's ``M ddq + F(dq) + offset`` with the benchmark's processing
(100 Hz filtfilt, central differences, 50 edge samples dropped, decimation by 10;
:func:`inverse_model_force`), so it is given beside the closed loop's.

Every sample of the recording is compared (it was not used to fit the model), but the
pendulum rig's first ``SKIP`` seconds, the start-up transient the diagnosis leaves out too.
Pure numpy/scipy: no ROS, no file I/O (``tvc-validate`` reads and writes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

import numpy as np

from tvc_common.errors import UnusableInput
from tvc_common.trace import Trace
from tvc_controller.controller import Mode
from tvc_estimator.diagnosis.prepared import SKIP
from tvc_estimator.diagnosis.resimulate import (
    OUTPUT_SIGNALS,
    nrmse,
    paired_samples,
    recorded_inputs,
    resimulate,
)
from tvc_estimator.diagnosis.rigid.model import MODEL_SECTION, RigidModel, is_rigid_description
from tvc_estimator.diagnosis.rigid.relation import decimate_column
from tvc_estimator.diagnosis.rigid.simulate import closed_loop_signals, simulate_model
from tvc_estimator.model import rigid_axis as RA

#: The force signal of each rig: the one whose relative error the EMPS benchmark publishes.
FORCE_SIGNAL = {"pendulum": "load_force", "rigid": "drive_force"}
#: Units of the compared signals.
UNITS = {"actuator_position": "m", "pendulum_position": "m", "motor_current": "A",
         "load_force": "N", "current_command": "A", "motor_voltage": "V",
         "tracking_error": "m", "actuator_velocity": "m/s", "drive_force": "N"}


def relative_error(measured: np.ndarray, simulated: np.ndarray,
                   mask: Optional[np.ndarray] = None) -> float:
    """The relative error in %: ``100 ||measured - simulated||_2 / ||measured||_2`` over the
    finite samples in ``mask`` (the EMPS benchmark's relative force error); nan when the
    measurement is all zero or fewer than two samples remain."""
    pair = paired_samples(measured, simulated, mask)
    if pair is None:
        return math.nan
    m, s = pair
    den = float(np.linalg.norm(m))
    if den == 0:
        return math.nan
    return 100.0 * float(np.linalg.norm(m - s)) / den


@dataclass
class ValidationModel:
    """A model file's models: the pendulum rig's plant and controller (its ``tvc_plant_sim``
    section; None without one) and the rigid axis's (its ``tvc_rigid_axis`` section)."""

    source: str
    plant: Any = None
    ctrl: Any = None
    rigid: Optional[RigidModel] = None


@dataclass
class SignalFit:
    """One signal's fit: NRMSE, relative error [%], samples compared."""

    nrmse: float
    relative_error_percent: float
    samples: int

    def to_json(self) -> Dict[str, Any]:
        """The fit as JSON-able data."""
        return {"nrmse": self.nrmse, "relative_error_percent": self.relative_error_percent,
                "samples": self.samples}


@dataclass
class RecordingFit:
    """A model on one recording: the fit per signal, the benchmark's inverse-model force
    error (rigid axis), and the measured and simulated signals (for the figure)."""

    name: str
    rig: str                                   # "pendulum" or "rigid"
    model: str                                 # the model file
    signals: Dict[str, SignalFit]
    t: np.ndarray
    measured: Dict[str, np.ndarray] = field(repr=False)
    simulated: Dict[str, np.ndarray] = field(repr=False)
    inverse_force_error_percent: Optional[float] = None
    notes: Dict[str, Any] = field(default_factory=dict)

    @property
    def force_signal(self) -> str:
        """The force signal of this rig (:data:`FORCE_SIGNAL`)."""
        return FORCE_SIGNAL[self.rig]

    def to_json(self) -> Dict[str, Any]:
        """The fit as JSON-able data (no samples)."""
        out = {"rig": self.rig, "model": self.model, "samples": int(len(self.t)),
               "duration_s": float(self.t[-1] - self.t[0]) if len(self.t) > 1 else 0.0,
               "force_signal": self.force_signal,
               "signals": {k: {**v.to_json(), "unit": UNITS.get(k, "")}
                           for k, v in self.signals.items()}}
        if self.inverse_force_error_percent is not None:
            out["inverse_model_force_error_percent"] = self.inverse_force_error_percent
        out.update(self.notes)
        return out


def _fits(pairs: Dict[str, Tuple[np.ndarray, np.ndarray]], mask: np.ndarray
          ) -> Dict[str, SignalFit]:
    out = {}
    for name, (m, s) in pairs.items():
        n = min(len(m), len(s))
        sel = mask[:n] & np.isfinite(m[:n]) & np.isfinite(s[:n])
        out[name] = SignalFit(nrmse(m, s, mask), relative_error(m, s, mask), int(sel.sum()))
    return out


# ------------------------------------------------------------------------------------------
# the pendulum rig
# ------------------------------------------------------------------------------------------

def validate_pendulum(model: ValidationModel, trace: Trace, name: str) -> RecordingFit:
    """The pendulum rig's closed loop (``model.plant``, ``model.ctrl``) re-simulated under the
    recording's inputs, every measured output signal (not the current command of a
    current-mode run: it is the input) against its simulated twin after the first ``SKIP``
    s. The trace must be on the control-period grid (the diagnosis's
    ``READ_OPTIONS``). Raises :class:`UnusableInput` (one line)."""
    if model.plant is None:
        raise UnusableInput(f"{name}: a pendulum-rig recording, but {model.source} has no "
                            "tvc_plant_sim section (a rigid-axis model cannot simulate it)")
    t = np.asarray(trace.t, dtype=float)
    if len(t) < 3:
        raise UnusableInput(f"{name}: only {len(t)} samples; too short to validate on")
    T = float(np.median(np.diff(t)))
    if abs(T - model.ctrl.period) > 1e-3 * model.ctrl.period:
        raise UnusableInput(f"{name}: sampled at {T:g} s but the model's control period is "
                            f"{model.ctrl.period:g} s; record at the control rate")
    inputs = recorded_inputs(trace, name)
    # in current mode the current command is the recording's input, reproduced by any model
    outputs = [k for k in OUTPUT_SIGNALS
               if not (k == "current_command" and inputs.profile.mode is Mode.CURRENT)]
    measured = {k: np.asarray(trace.signals[k], dtype=float) for k in outputs
                if k in trace.signals and np.isfinite(trace.signals[k]).any()}
    if not measured:
        raise UnusableInput(f"{name}: none of the output signals ({', '.join(outputs)}) "
                            "is recorded")
    sim = resimulate(model.plant, model.ctrl, trace, inputs=inputs)
    simulated = {k: np.asarray(sim.signals[k], dtype=float) for k in measured
                 if k in sim.signals}
    mask = t >= t[0] + SKIP
    pairs = {k: (measured[k], simulated[k]) for k in simulated}
    return RecordingFit(name, "pendulum", model.source, _fits(pairs, mask), t, measured,
                        simulated, notes={"skipped_s": SKIP})


# ------------------------------------------------------------------------------------------
# the rigid axis
# ------------------------------------------------------------------------------------------

def inverse_model_force(rec: RA.AxisRecording, m: RigidModel,
                        options: RA.IdimOptions = RA.IdimOptions()
                        ) -> Tuple[np.ndarray, np.ndarray]:
    """(recorded, model) drive force on the benchmark's decimated rows: the model's
    ``M ddq + Fv+ dq+ + Fv- dq- + Fc+ [dq > 0] - Fc- [dq < 0] + offset`` from the filtered
    position (IDIM-LS's processing, so for the benchmark model this is ``W theta`` of
    :func:`~tvc_estimator.model.rigid_axis.idim_ls`), against the recorded force through the
    model's actuation (its delay and voltage limit, if it has them). A break-away force acts
    at rest only and does not enter."""
    _, dq, ddq = RA.velocity_estimate(rec.q, rec.dt, options.cutoff_hz, options.order)
    model = (m.M * ddq + m.Fv * np.maximum(dq, 0.0) + m.fv_neg * np.minimum(dq, 0.0)
             + m.Fc * (dq > 0) - m.fc_neg * (dq < 0) + m.offset)
    force = np.asarray(rec.force, dtype=float)
    if m.voltage_limit is not None and rec.u is not None and rec.gain is not None:
        force = rec.gain * np.clip(rec.u, -m.voltage_limit, m.voltage_limit)
    d = int(round(m.delay_s / rec.dt))
    if d:
        force = np.r_[np.full(d, force[0]), force[:-d]]
    return decimate_column(force, options), decimate_column(model, options)


def validate_rigid(model: ValidationModel, trace: Trace, name: str) -> RecordingFit:
    """The rigid axis (``model.rigid``) in closed loop with the recorded reference and
    controller, from the measured initial state: position, tracking error, velocity,
    controller output and drive force against the measurement, and the inverse-model force
    error. Raises :class:`UnusableInput` or
    :class:`~tvc_estimator.model.rigid_axis.AxisError` (one line)."""
    if model.rigid is None:
        raise UnusableInput(f"{name}: a rigid-axis recording, but {model.source} has no "
                            f"{MODEL_SECTION} section (M, Fv, Fc, offset): use a params.yaml "
                            "of tvc-estimate on rigid-axis recordings, a tvc-emps or "
                            "tvc-diagnose model file")
    rec = RA.AxisRecording.from_trace(trace, source=name)
    if rec.controller is None or rec.q_ref is None:
        raise UnusableInput(f"{name}: cannot simulate the closed loop: "
                            + ("no cascaded_p_pv controller in the description"
                               if rec.controller is None else "no position_command (reference)"))
    options = RA.IdimOptions()
    q0, v0 = RA.initial_state(rec, options)
    sim = simulate_model(model.rigid, rec.controller, rec.q_ref, q0, v0, quantum=rec.quantum)
    pairs = closed_loop_signals(rec, sim, options)
    mask = np.ones(len(rec.t), dtype=bool)
    y, y_model = inverse_model_force(rec, model.rigid, options)
    return RecordingFit(name, "rigid", model.source, _fits(pairs, mask), rec.t,
                        {k: m for k, (m, _) in pairs.items()},
                        {k: s for k, (_, s) in pairs.items()},
                        inverse_force_error_percent=relative_error(y, y_model),
                        notes={"saturated_samples": int(sim.saturated)})


def validate(model: ValidationModel, trace: Trace, name: str) -> RecordingFit:
    """:func:`validate_rigid` for a rigid-axis recording (its description:
    :func:`~tvc_estimator.diagnosis.rigid.model.is_rigid_description`), else
    :func:`validate_pendulum`."""
    if is_rigid_description(trace.description or {}):
        return validate_rigid(model, trace, name)
    return validate_pendulum(model, trace, name)
