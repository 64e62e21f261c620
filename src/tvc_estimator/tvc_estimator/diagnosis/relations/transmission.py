"""The transmission relation: the load cell against the spring's deflection.

``F_t = k (x1 - x2)`` (eq. 1's spring) with the model's play (mount backlash), cubic term,
load-cell offset and transport delay, on the measured actuator position and the pendulum
position (the string pot, or its fusion with the pendulum's dynamics where the pot is noisy:
:attr:`~tvc_estimator.diagnosis.prepared.Prepared.x2_transmission`). Residual in N.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from tvc_estimator.diagnosis.prepared import Prepared, Relation
from tvc_estimator.diagnosis.signal_tools import shift_back, shift_forward


def true_load_force(pr: Prepared, p) -> np.ndarray:
    """Load-cell force with the model's sensor effects removed (delay, offset)."""
    F = shift_forward(pr.Ft, int(round(p.sensor_delay / pr.T)))
    return F - p.force_offset


def transmission_prediction(pr: Prepared, p) -> np.ndarray:
    """Load-cell reading predicted from x1 - x2 (play, cubic term, offset, delay)."""
    x2 = pr.x2_transmission
    d = pr.x1 - x2
    half = 0.5 * p.mount_backlash
    if half > 0:
        dz = np.where(d > half, d - half, np.where(d < -half, d + half, 0.0))
    else:
        dz = d
    F = p.spring_rate * dz
    if p.spring_damping:
        dv = pr.v1 - np.gradient(x2, pr.T)
        F = F + p.spring_damping * dv * (dz != 0)
    if p.nonlinear_stiffness:
        F = F + p.nonlinear_stiffness * d ** 3
    F = shift_back(F, int(round(p.sensor_delay / pr.T)))
    return F + p.force_offset


def transmission(pr: Prepared, p) -> Optional[Relation]:
    """The transmission relation: measured load-cell force less its prediction from
    ``x1 - x2`` (None without pendulum position, load cell or attached pendulum)."""
    if pr.x2 is None or pr.Ft is None or not pr.attached:
        return None
    r = pr.Ft - transmission_prediction(pr, p)
    valid = np.ones(pr.n, dtype=bool)
    valid[:pr.skip + int(round(p.sensor_delay / pr.T))] = False
    return Relation("transmission", "load_force", pr.t, r, valid, "N")
