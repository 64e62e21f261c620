"""The controller relation: the recorded current command against the controller re-run.

The controller model (:class:`tvc_controller.controller.Controller`) is re-run on the
recorded sensors and setpoints; on the right model the relation is exact (the same law on
the same inputs), so any difference is real (a current-command clamp, say). Residual in A.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from tvc_controller.controller import Controller, ControllerInputs
from tvc_estimator.diagnosis.prepared import Prepared, Relation


def controller_prediction(pr: Prepared, ctrl) -> Optional[np.ndarray]:
    """The controller model re-run on the recorded sensors and setpoints: current command."""
    if pr.Ic is None:
        return None
    c = Controller(ctrl)
    prof = pr.inputs.profile
    Ft = pr.Ft if pr.Ft is not None else np.zeros(pr.n)
    x2 = pr.x2 if pr.x2 is not None else np.full(pr.n, np.nan)
    out = np.empty(pr.n)
    x1, current, t = pr.x1, pr.current, pr.t
    for k in range(pr.n):
        sensors = ControllerInputs(float(x1[k]), float(current[k]), float(Ft[k]), float(x2[k]))
        o = c.step(sensors, prof.setpoint(float(t[k])))
        out[k] = o.current_command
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
    return Relation("controller", "current_command", pr.t, r, valid, "A")
