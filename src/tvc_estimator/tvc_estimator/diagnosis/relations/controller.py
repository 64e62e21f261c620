"""The controller relations: the recorded controller outputs against the controller re-run.

The controller model (:class:`tvc_controller.controller.Controller`) is re-run on the
recorded sensors and setpoints (:func:`controller_rerun`). Two relations read it:

* **controller**: the recorded current command against the re-run's (:func:`controller_
  relation`). On the right model the relation is exact (the same law on the same inputs),
  so any difference is real (a current-command clamp, say). Residual in A.
* **sensors** (the voltage channel): the logged motor voltage against what the model file's
  voltage channel gives for the re-run's voltage command (:func:`voltage_channel`) - the
  command itself (``voltage_measured: commanded``), or (``after_drive``) the drive's output
  for it, clipped and delayed by the plant core's own :func:`~tvc_plant_sim.simulator.
  drive_input`, folded back by its :func:`~tvc_plant_sim.simulator.current_fold_back`, and
  delayed by ``voltage_delay``. Exact up to the channel's own noise and resolution, so a
  voltage logged elsewhere in the chain than the file says shows where the two differ: at
  the clip. Only with the current loop in the controller (a drive's loop has no voltage
  command to start from). Residual in V.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from tvc_controller.compiled import run_on_inputs
from tvc_controller.controller import Controller, ControllerInputs
from tvc_estimator.diagnosis.prepared import Prepared, Relation
from tvc_estimator.diagnosis.signal_tools import between_noise, control_grid, departure_events
from tvc_estimator.model.closed_loop import log_delayed, pure_python
from tvc_estimator.model.closed_loop_compiled import setpoint_arrays
from tvc_plant_sim.simulator import drive_input


@dataclass
class Rerun:
    """The controller re-run on a recording: its current command [A] and voltage [V] at
    each control instant ``t`` [s], and the index ``k`` of each sample's control instant
    (the last at or before it)."""

    t: np.ndarray
    current_command: np.ndarray
    voltage: np.ndarray
    k: np.ndarray


def controller_rerun(pr: Prepared, ctrl, between: Optional[Sequence[float]] = None,
                     seed: int = 0, loop_current_offset: float = 0.0) -> Rerun:
    """The controller model re-run on the recorded sensors and setpoints.

    On a recording logged at the control period the re-run sees exactly the samples the
    controller saw. Logged at another rate, the controller runs at its own period on the
    sensors interpolated between logged samples; its outputs are read where the recording
    has its samples (``Rerun.k``).

    ``between`` = (actuator position, motor current, load force, pendulum position) noise
    rms adds seeded white noise less its interpolation from the logged instants
    (:func:`~tvc_estimator.diagnosis.signal_tools.between_noise`): what the real controller
    saw between logged samples and the log did not (the relation's expected noise,
    :meth:`~tvc_estimator.diagnosis.context.Context.inter_sample_noise`).
    ``loop_current_offset`` [A] is taken off the logged current: the part of its offset the
    controller's loop did not see (the model file's ``current_offset_in_loop: false``)."""
    Ft = pr.Ft if pr.Ft is not None else np.zeros(pr.n)
    x2 = pr.x2 if pr.x2 is not None else np.full(pr.n, np.nan)
    current = pr.current - loop_current_offset
    T = float(ctrl.period)
    if abs(pr.T - T) <= 1e-6 * T:
        ic, v = _rerun(ctrl, pr.inputs.profile, pr.t, pr.x1, current, Ft, x2)
        return Rerun(pr.t, ic, v, np.arange(pr.n))
    tc, k = control_grid(pr.t, T)
    on = [np.interp(tc, pr.t, a) for a in (pr.x1, current, Ft, x2)]
    if between is not None:
        rng = np.random.default_rng(seed)
        on = [a + s * between_noise(pr.t, tc, k, rng) for a, s in zip(on, between)]
    ic, v = _rerun(ctrl, pr.inputs.profile, tc, *on)
    return Rerun(tc, ic, v, k)


def controller_prediction(pr: Prepared, ctrl, between: Optional[Sequence[float]] = None,
                          seed: int = 0) -> Optional[np.ndarray]:
    """The current command of the controller re-run (:func:`controller_rerun`) at the
    recording's samples; None without a recorded current command."""
    if pr.Ic is None:
        return None
    run = controller_rerun(pr, ctrl, between, seed)
    return run.current_command[run.k]


def _rerun(ctrl, prof, t, x1, current, Ft, x2):
    """(current command, voltage) of a fresh controller stepped on the inputs at times
    ``t``: compiled (:func:`tvc_controller.compiled.run_on_inputs`) unless
    ``TVC_PURE_PYTHON`` is set or it declines, else :meth:`Controller.step` by step."""
    if not pure_python():
        sp = setpoint_arrays(prof, np.asarray(t, dtype=float))
        if sp is not None:
            out = run_on_inputs(Controller(ctrl), x1, current, Ft, x2, sp)
            if out is not None:
                return out[0], out[1]
    c = Controller(ctrl)
    ic, v = np.empty(len(t)), np.empty(len(t))
    for k in range(len(t)):
        sensors = ControllerInputs(float(x1[k]), float(current[k]), float(Ft[k]), float(x2[k]))
        o = c.step(sensors, prof.setpoint(float(t[k])))
        ic[k], v[k] = o.current_command, o.voltage
    return ic, v


def drive_output(run: Rerun, p) -> np.ndarray:
    """The voltage the model's drive applies for the re-run's commands, per control period
    [V]: the plant core's clip (:func:`~tvc_plant_sim.simulator.drive_input`) and its
    actuation delay (whole control periods, 0 V first as its queue)."""
    Tc = float(run.t[1] - run.t[0]) if len(run.t) > 1 else 1.0
    v = np.array([drive_input(float(c), p.voltage_limit)[0] for c in run.voltage])
    return log_delayed(v, int(round(p.actuation_delay / Tc)), 0.0)


#: Where the measured current is this near the drive's current limit, the drive may fold
#: its voltage back (:func:`~tvc_plant_sim.simulator.current_fold_back`): on its own state,
#: sub-step by sub-step, which the log does not show (the current sensor's noise alone puts
#: a prediction volts off), so the voltage channel is not compared there.
FOLD_BACK_MARGIN = 0.95


def fold_back_possible(pr: Prepared, p) -> np.ndarray:
    """Samples whose period may end at the drive's current limit: the measured current
    (as logged: the same samples whatever the model's other values) within
    ``FOLD_BACK_MARGIN`` of ``drive_current_limit`` at the sample or the next."""
    out = np.zeros(pr.n, dtype=bool)
    if math.isfinite(p.drive_current_limit):
        near = np.abs(pr.current) >= FOLD_BACK_MARGIN * p.drive_current_limit
        out = near | np.r_[near[1:], False]
    return out


def voltage_channel_prediction(pr: Prepared, p, run: Rerun) -> np.ndarray:
    """The logged voltage as the model file's voltage channel gives it for the re-run, at
    the samples [V]: the command (``commanded``) or the drive's output for it
    (:func:`drive_output`) delayed by ``voltage_delay`` (``after_drive``), plus the
    channel's offset."""
    if p.voltage_measured == "after_drive":
        Tc = float(run.t[1] - run.t[0]) if len(run.t) > 1 else pr.T
        v = log_delayed(drive_output(run, p), int(round(p.voltage_delay / Tc)))
    else:
        v = run.voltage
    return v[run.k] + p.voltage_offset


def voltage_channel(pr: Prepared, p, ctrl, run: Optional[Rerun]) -> Optional[Relation]:
    """The voltage channel's relation (subsystem ``sensors``): logged motor voltage less the
    model's (:func:`voltage_channel_prediction`), not compared where the drive may fold back
    (``after_drive``: :func:`fold_back_possible`); None without a logged voltage or a
    re-run, or with the current loop in the drive."""
    if pr.V is None or run is None or ctrl.current_loop_in_drive:
        return None
    r = pr.V - voltage_channel_prediction(pr, p, run)
    valid = np.ones(pr.n, dtype=bool)
    valid[:pr.skip] = False
    if p.voltage_measured == "after_drive":
        valid[:int(round(p.voltage_delay / pr.T))] = False
        valid &= ~fold_back_possible(pr, p)
    valid &= ~unobserved_steps(pr)
    return Relation("sensors", "motor_voltage", pr.t, r, valid, "V")


#: After a recorded command steps between two samples logged slower than the control
#: period, the controller's response depends on the control instant of the step, which the
#: log does not show: this long is not compared [s] (the derivative filter and the current
#: loop settle well within it).
STEP_MARGIN = 0.005


def unobserved_steps(pr: Prepared) -> np.ndarray:
    """Samples just after a command step whose instant the log cannot resolve (logged at
    another rate than the control period; a profile from the description knows it)."""
    out = np.zeros(pr.n, dtype=bool)
    jumps = getattr(pr.inputs.profile, "jumps", None)
    if pr.at_control_rate or jumps is None:
        return out
    for k in jumps:
        t0 = pr.t[max(int(k) - 1, 0)]
        out |= (pr.t >= t0) & (pr.t <= t0 + STEP_MARGIN)
    return out


def controller_relation(pr: Prepared, ctrl, pred: Optional[np.ndarray] = None
                        ) -> Optional[Relation]:
    """The controller relation: recorded current command less the controller model's
    (``pred``, or re-run here: :func:`controller_prediction`); None without a recorded
    current command."""
    if pr.Ic is None:
        return None
    if pred is None:
        pred = controller_prediction(pr, ctrl)
    r = pr.Ic - pred
    valid = np.ones(pr.n, dtype=bool)
    valid[:pr.skip] = False
    valid &= ~unobserved_steps(pr)
    return Relation("controller", "current_command", pr.t, r, valid, "A")


#: Largest lag tried between the recorded command and the model's [samples].
LAG_MAX = 20


def how_it_differs(pr: Prepared, pred: np.ndarray, mask: np.ndarray) -> str:
    """How the recorded current command departs from the controller model's, in words: a
    gain (the recorded one a multiple of the model's), a lag (whole samples), and a term in
    the load force's fast part (a DFF the model does not have, or has in another form),
    each said where it explains a material part of the difference."""
    sel = mask & np.isfinite(pr.Ic) & np.isfinite(pred)
    rec, mod = pr.Ic[sel], pred[sel]
    if rec.size < 50 or not np.any(mod):
        return "no gain, lag or load-force term explains it"
    r0 = float(np.sum((rec - mod) ** 2))
    parts = []
    a, c = np.linalg.lstsq(np.c_[mod, np.ones_like(mod)], rec, rcond=None)[0]
    if abs(a - 1.0) > 0.02 and np.sum((rec - a * mod - c) ** 2) < 0.7 * r0:
        parts.append(f"{a:.3g}x the model's command")
    best, lag = r0, 0
    full = pred
    for k in range(1, LAG_MAX + 1):
        shifted = np.r_[np.full(k, full[0]), full[:-k]][sel]
        e = float(np.sum((rec - shifted) ** 2))
        if e < best:
            best, lag = e, k
    if lag and best < 0.7 * r0:
        parts.append(f"lagging it by {lag * pr.T * 1e3:.3g} ms")
    if pr.Ft is not None:
        fast = pr.Ft - np.convolve(pr.Ft, np.ones(25) / 25.0, mode="same")
        f = fast[sel]
        d = rec - mod
        if np.any(f):
            g = float(f @ d) / float(f @ f)
            if float(np.sum((d - g * f) ** 2)) < 0.7 * r0:
                parts.append(f"with {g:.3g} A/N of the load force's fast part (a DFF the model "
                             "does not have, or has in another form)")
    return ", ".join(parts) if parts else "no gain, lag or load-force term explains it"


def command_events(rel: Relation, sel: np.ndarray, floor: float):
    """Where the recorded current command departs from the controller model's beyond its
    noise ``floor`` [A] on the samples ``sel``: every event (start, end, peak time, signed
    peak [A], area [A s]), largest first, and one phrase saying how many and the largest."""
    r = np.where(sel, rel.r, 0.0)
    events = sorted(departure_events(rel.t, r, floor), key=lambda e: -abs(e["peak"]))
    if not events:
        return [], ""
    big = ", ".join(f"{e['peak']:+.3g} A at t = {e['t_peak']:.3f} s" for e in events[:3])
    listed = [{"t_start_s": e["t_start"], "t_end_s": e["t_end"], "t_peak_s": e["t_peak"],
               "peak_A": e["peak"], "area_A_s": e["area"]} for e in events]
    return listed, f"{len(events)} event(s), the largest {big}"
