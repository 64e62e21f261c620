"""The motor electrics relation: the motor current against the recorded voltage.

``L I' = V - R I - k_b v1 / N`` (the simulator's own discretisation: exact for a first-order
response with the voltage held over a period; on a recording logged at another rate than
the control period, simulated at the control period on the commands reconstructed between
samples), ``V`` the voltage the drive applied as the model file's voltage channel gives it
(:func:`~tvc_estimator.diagnosis.prepared.applied_voltage`: a command clipped at the
amplifier's limit and delayed by the actuation delay, or the drive's output measured after
it, advanced by the channel's delay). With gear play the motor's velocity is not the screw's:
the back emf then comes from the gear-backlash motor model
(:func:`~tvc_estimator.diagnosis.relations.gear_play.gear_motor_model`). Residual in A.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import lfilter

from tvc_estimator.diagnosis.prepared import Prepared, Relation, applied_voltage
from tvc_estimator.diagnosis.relations.gear_play import gear_motor_model
from tvc_estimator.diagnosis.signal_tools import between_noise, control_grid


def electrics_prediction(pr: Prepared, p, current_offset: float = 0.0,
                         between: float = 0.0, seed: int = 0) -> np.ndarray:
    """Motor current predicted from the recorded voltage: the voltage the drive applied
    (:func:`~tvc_estimator.diagnosis.prepared.applied_voltage`), first-order electrics with
    back emf of v1.

    Logged at the control period, the voltage is held over each sample (the drive's own
    zero-order hold, exact). Logged at another rate, the drive's commands between samples
    are not in the recording: they are reconstructed on the control grid by a cubic
    spline through the logged ones (a command is a smooth signal sampled, far below the
    logging's Nyquist frequency for everything the current loop passes), the current is
    simulated at the control period and read where the samples are. ``between`` [V rms]
    adds seeded white noise, less its spline through the logged instants, to the
    reconstructed commands (:func:`~tvc_estimator.diagnosis.signal_tools.between_noise`):
    what the drive applied there and the log did not show (the relation's expected noise,
    :meth:`~tvc_estimator.diagnosis.context.Context.inter_sample_noise`)."""
    if not pr.at_control_rate and pr.control_period:
        return _at_control_rate(pr, p, current_offset, float(pr.control_period), between,
                                seed)
    V = applied_voltage(pr.V, p, pr.T)
    a = math.exp(-p.R * pr.T / p.L)
    vbar = 0.5 * (pr.v1[:-1] + pr.v1[1:])
    u = (1.0 - a) / p.R * (V[:-1] - p.k_b / p.N * vbar)
    i0 = pr.current[0] - current_offset
    # I[k+1] = a I[k] + u[k]
    y, _ = lfilter([1.0], [1.0, -a], u, zi=[a * i0])
    return np.r_[i0, y]


def _at_control_rate(pr: Prepared, p, current_offset: float, Tc: float, between: float,
                     seed: int) -> np.ndarray:
    t = pr.t - pr.t[0]
    tc, k = control_grid(t, Tc)
    V = CubicSpline(t, pr.V)(tc)
    if between > 0:
        V = V + between * between_noise(t, tc, k, np.random.default_rng(seed), cubic=True)
    V = applied_voltage(V, p, Tc)
    v1 = CubicSpline(t, pr.v1)(tc)
    a = math.exp(-p.R * Tc / p.L)
    u = (1.0 - a) / p.R * (V[:-1] - p.k_b / p.N * 0.5 * (v1[:-1] + v1[1:]))
    i0 = pr.current[0] - current_offset
    y, _ = lfilter([1.0], [1.0, -a], u, zi=[a * i0])
    return np.r_[i0, y][k]


def electrics(pr: Prepared, p, current_offset: float = 0.0) -> Optional[Relation]:
    """The motor electrics relation: measured motor current (less the current-sensor
    offset) against its prediction from the recorded voltage command - through the
    gear-backlash motor model when the model has gear play on an attached pendulum
    (None without a recorded voltage)."""
    if pr.V is None:
        return None
    if p.gear_backlash > 0 and pr.attached:
        pred, _ = gear_motor_model(pr, p, p.gear_backlash, current_offset)
    else:
        pred = electrics_prediction(pr, p, current_offset)
    r = pr.current - current_offset - pred
    valid = np.ones(pr.n, dtype=bool)
    valid[:pr.skip] = False
    return Relation("motor_electrics", "motor_current", pr.t, r, valid, "A")
