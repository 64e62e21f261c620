"""Closed-loop re-simulation of a rigid-axis model under the recorded reference and
controller, and its NRMSE per signal on the held-out blocks.
"""

from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np

from tvc_estimator.diagnosis.resimulate import nrmse
from tvc_estimator.diagnosis.rigid.model import RigidModel
from tvc_estimator.model import rigid_axis as RA


def simulate_model(m: RigidModel, ctrl: RA.CascadedPPV, q_ref: np.ndarray, q0: float, v0: float,
                   quantum: Optional[float] = None, substeps: int = 10) -> RA.SimResult:
    """Closed loop of ``ctrl`` on the axis ``m`` from the reference ``q_ref``.

    The benchmark model (symmetric friction, no delay, no extra limit) runs through
    :func:`tvc_estimator.model.rigid_axis.simulate_closed_loop` unchanged. The augmented model
    runs through the same scheme (controller at its period, the force held over it, the mass
    integrated with trapezoidal sub-steps, stick-slip at reversals) with direction-dependent
    friction, a break-away force ``static`` at rest, the force applied ``delay_s`` late and
    the voltage clipped at ``voltage_limit``."""
    std = m.standard()
    if std is not None:
        return RA.simulate_closed_loop(std, ctrl, q_ref, q0, v0, substeps, quantum)
    q_ref = np.asarray(q_ref, float)
    n = q_ref.size
    M, off = float(m.M), float(m.offset)
    fvp, fvn, fcp, fcn = float(m.Fv), float(m.fv_neg), float(m.Fc), float(m.fc_neg)
    fs = float(m.static) if m.static is not None else None
    kp, kv, g, dt = ctrl.kp, ctrl.kv, ctrl.gain, ctrl.dt
    vmax = ctrl.v_max if m.voltage_limit is None else min(ctrl.v_max, float(m.voltage_limit))
    nd = int(round(m.delay_s / dt))
    h = dt / substeps
    qv = quantum if quantum and quantum > 0 else None

    def meas(x: float) -> float:
        return round(x / qv) * qv if qv else x

    out_q, out_v, out_u = np.empty(n), np.empty(n), np.empty(n)
    x, v = float(q0), float(v0)
    m_prev = meas(x - v * dt)
    qf_prev = 0.5 * (m_prev + meas(x - 2 * v * dt))
    sat = 0
    hist: List[float] = []
    for k in range(n):
        mm = meas(x)
        qf = 0.5 * (mm + m_prev)
        dq = (qf - qf_prev) / dt
        u = kp * kv * (q_ref[k] - mm) - kv * dq
        if u > ctrl.v_max:
            u, sat = ctrl.v_max, sat + 1
        elif u < -ctrl.v_max:
            u, sat = -ctrl.v_max, sat + 1
        out_q[k], out_v[k], out_u[k] = mm, v, u
        m_prev, qf_prev = mm, qf
        ua = min(max(u, -vmax), vmax)
        if nd:
            # the drive applies the output of nd periods ago (before the record: the first)
            hist.append(ua)
            ua = hist[k - nd] if k >= nd else hist[0]
        F = g * ua - off
        for _ in range(substeps):
            if v == 0.0:
                hold = (fcp if F > 0 else fcn) if fs is None else fs
                if abs(F) <= hold:
                    continue
                fc = fcp if F > 0 else -fcn
                a = (F - fc) / M
            else:
                fc = fcp if v > 0 else -fcn
                a = (F - (fvp if v > 0 else fvn) * v - fc) / M
            vn = v + a * h
            if v != 0.0 and (fcp or fcn) and vn * v < 0.0:
                frac = v / (v - vn)
                x += 0.5 * v * h * frac
                v = 0.0
                continue
            x += 0.5 * (v + vn) * h
            v = vn
    return RA.SimResult(t=np.arange(n) * dt, q=out_q, dq=out_v, u=out_u, force=g * out_u,
                        saturated=sat)


def closed_loop_nrmse(rec: RA.AxisRecording, sim: RA.SimResult, mask: np.ndarray,
                      options: RA.IdimOptions) -> Dict[str, float]:
    """NRMSE per signal on ``mask`` (full-rate samples): position, tracking error
    ``q_ref - q`` (normalised by its own spread), velocity (measured and simulated both the
    filtered derivative of the position), controller output and drive force."""
    _, dq_m, _ = RA.velocity_estimate(rec.q, rec.dt, options.cutoff_hz, options.order)
    _, dq_s, _ = RA.velocity_estimate(sim.q, rec.dt, options.cutoff_hz, options.order)
    out = {"actuator_position": nrmse(rec.q, sim.q, mask),
           "tracking_error": nrmse(rec.q_ref - rec.q, rec.q_ref - sim.q, mask),
           "actuator_velocity": nrmse(dq_m, dq_s, mask)}
    if rec.u is not None:
        out["motor_voltage"] = nrmse(rec.u, sim.u, mask)
    out["drive_force"] = nrmse(rec.force, sim.force, mask)
    return out
