"""The controller relation: the recorded current command against the controller re-run.

The controller model (:class:`tvc_controller.controller.Controller`) is re-run on the
recorded sensors and setpoints; on the right model the relation is exact (the same law on
the same inputs), so any difference is real (a current-command clamp, say). Residual in A.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from tvc_controller.compiled import run_on_inputs
from tvc_controller.controller import Controller, ControllerInputs
from tvc_estimator.diagnosis.prepared import Prepared, Relation
from tvc_estimator.diagnosis.signal_tools import between_noise, control_grid, departure_events
from tvc_estimator.model.closed_loop import pure_python
from tvc_estimator.model.closed_loop_compiled import setpoint_arrays


def controller_prediction(pr: Prepared, ctrl, between: Optional[Sequence[float]] = None,
                          seed: int = 0) -> Optional[np.ndarray]:
    """The controller model re-run on the recorded sensors and setpoints: current command.

    On a recording logged at the control period the re-run sees exactly the samples the
    controller saw. Logged at another rate, the controller runs at its own period on the
    sensors interpolated between logged samples, and its command is read where the
    recording has its samples (the last control instant at or before each).

    ``between`` = (actuator position, motor current, load force, pendulum position) noise
    rms adds seeded white noise less its interpolation from the logged instants
    (:func:`~tvc_estimator.diagnosis.signal_tools.between_noise`): what the real controller
    saw between logged samples and the log did not (the relation's expected noise,
    :meth:`~tvc_estimator.diagnosis.context.Context.inter_sample_noise`)."""
    if pr.Ic is None:
        return None
    Ft = pr.Ft if pr.Ft is not None else np.zeros(pr.n)
    x2 = pr.x2 if pr.x2 is not None else np.full(pr.n, np.nan)
    T = float(ctrl.period)
    if abs(pr.T - T) <= 1e-6 * T:
        return _rerun(ctrl, pr.inputs.profile, pr.t, pr.x1, pr.current, Ft, x2)
    tc, k = control_grid(pr.t, T)
    on = [np.interp(tc, pr.t, a) for a in (pr.x1, pr.current, Ft, x2)]
    if between is not None:
        rng = np.random.default_rng(seed)
        on = [a + s * between_noise(pr.t, tc, k, rng) for a, s in zip(on, between)]
    out = _rerun(ctrl, pr.inputs.profile, tc, *on)
    return out[k]


def _rerun(ctrl, prof, t, x1, current, Ft, x2) -> np.ndarray:
    """The current command of a fresh controller stepped on the inputs at times ``t``:
    compiled (:func:`tvc_controller.compiled.run_on_inputs`) unless ``TVC_PURE_PYTHON`` is
    set or it declines, else :meth:`Controller.step` by step."""
    if not pure_python():
        sp = setpoint_arrays(prof, np.asarray(t, dtype=float))
        if sp is not None:
            out = run_on_inputs(Controller(ctrl), x1, current, Ft, x2, sp)
            if out is not None:
                return out[0]
    c = Controller(ctrl)
    out = np.empty(len(t))
    for k in range(len(t)):
        sensors = ControllerInputs(float(x1[k]), float(current[k]), float(Ft[k]), float(x2[k]))
        out[k] = c.step(sensors, prof.setpoint(float(t[k]))).current_command
    return out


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
    (``pred``, or re-run here); None without a recorded current command."""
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
