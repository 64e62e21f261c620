"""Closed-loop re-simulation of a rigid-axis model under the recorded reference and
controller, and its NRMSE per signal on the held-out blocks.
"""

from __future__ import annotations

from typing import Dict, Optional, Tuple

import numpy as np

from tvc_estimator.diagnosis.resimulate import nrmse
from tvc_estimator.diagnosis.rigid.model import RigidModel
from tvc_estimator.model import rigid_axis as RA


def simulate_model(m: RigidModel, ctrl: RA.CascadedPPV, q_ref: np.ndarray, q0: float, v0: float,
                   quantum: Optional[float] = None, substeps: int = 10,
                   drive_input: Optional[np.ndarray] = None) -> RA.SimResult:
    """Closed loop of ``ctrl`` on the axis ``m`` from the reference ``q_ref``.

    The benchmark model (symmetric friction, no delay, no extra limit) runs through
    :func:`tvc_estimator.model.rigid_axis.simulate_closed_loop` unchanged. The augmented model
    runs through the same scheme (controller at its period, the force held over it, the mass
    integrated with trapezoidal sub-steps, stick-slip at reversals) with direction-dependent
    friction, a break-away force ``static`` at rest, the force applied ``delay_s`` late and
    the voltage clipped at ``voltage_limit``. ``drive_input`` [V] is added at the drive (an
    input the recorded output holds beyond the controller law)."""
    std = m.standard()
    if std is not None:
        return RA.simulate_closed_loop(std, ctrl, q_ref, q0, v0, substeps, quantum,
                                       drive_input=drive_input)
    params = RA.RigidAxisParams(M=m.M, Fv=m.Fv, Fc=m.Fc, offset=m.offset)
    extension = RA.AxisExtension(Fv_neg=m.fv_neg, Fc_neg=m.fc_neg, static=m.static,
                                 delay_s=m.delay_s, voltage_limit=m.voltage_limit)
    return RA.simulate_closed_loop(params, ctrl, q_ref, q0, v0, substeps, quantum,
                                   extension=extension, drive_input=drive_input)


def closed_loop_signals(rec: RA.AxisRecording, sim: RA.SimResult, options: RA.IdimOptions
                        ) -> Dict[str, Tuple[np.ndarray, np.ndarray]]:
    """Measured and simulated twin per signal (full-rate samples): position, tracking error
    ``q_ref - q``, velocity (measured and simulated both the filtered derivative of the
    position: the rig has no velocity sensor), controller output (when recorded) and drive
    force."""
    _, dq_m, _ = RA.velocity_estimate(rec.q, rec.dt, options.cutoff_hz, options.order)
    _, dq_s, _ = RA.velocity_estimate(sim.q, rec.dt, options.cutoff_hz, options.order)
    out = {"actuator_position": (rec.q, sim.q),
           "tracking_error": (rec.q_ref - rec.q, rec.q_ref - sim.q),
           "actuator_velocity": (dq_m, dq_s)}
    if rec.u is not None:
        out["motor_voltage"] = (rec.u, sim.u)
    out["drive_force"] = (rec.force, sim.force)
    return out


def closed_loop_nrmse(rec: RA.AxisRecording, sim: RA.SimResult, mask: np.ndarray,
                      options: RA.IdimOptions) -> Dict[str, float]:
    """NRMSE per signal of :func:`closed_loop_signals` on ``mask`` (full-rate samples; the
    tracking error normalised by its own spread)."""
    return {k: nrmse(m, s, mask) for k, (m, s) in closed_loop_signals(rec, sim, options).items()}
