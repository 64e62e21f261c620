"""The linear closed loop of Fig. 4 as one continuous state-space model.

Plant (:func:`tvc_plant_sim.linear_model.linear_plant`) and the three compensators, written as
continuous filters with the controller's own parameters:

* PID position loop on ``e = x_c - x_fb``: ``k_p e + k_i/s e - k_d s/(tau s + 1) x_fb``
  (derivative on the measurement; ``derivative_on="error"`` puts it on ``e``),
  ``tau = 1/(2 pi f_d)``;
* DFF on the load-cell force: ``G_f(s) = k_f s/(s + p_f)`` (high-pass; ``dff_form="lowpass"``
  gives ``k_f p_f/(s + p_f)``), subtracted from the current command;
* PI current loop: ``V = (k_pi + k_ii/s)(I_c - I)``.

Inputs ``[x_c, F_d]``, outputs the plant's named signals. The digital controller differs from
this by its sample-and-hold (a lag of ``omega T / 2``); the model report shows by how much.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from tvc_controller.laws import PID, DFFFilter, PICurrent
from tvc_controller.parameters import ControllerParameters
from tvc_plant_sim.linear_model import LinearPlant, frequency_response, linear_plant
from tvc_plant_sim.parameters import PlantParameters
from tvc_plant_sim.simulator import zoh_discretise


@dataclass(frozen=True)
class ClosedLoop:
    """The closed loop of Fig. 4 in state space, ``x' = A x + B u``, ``y = C x``: inputs
    ``[x_c, F_d, w]``, outputs the plant's named signals (SI)."""

    A: np.ndarray
    B: np.ndarray          # inputs [x_c, F_d, w]: w adds to the fed-back position
    C: np.ndarray
    outputs: Tuple[str, ...]
    plant: LinearPlant

    def response(self, freqs_hz: Sequence[float], output: str, input_index: int = 0) -> np.ndarray:
        """Complex closed-loop frequency response of ``output`` to input ``input_index``."""
        i = self.outputs.index(output)
        H = frequency_response(self.A, self.B, self.C, np.zeros((self.C.shape[0], 3)),
                               np.asarray(freqs_hz))
        return H[:, i, input_index]

    def poles(self) -> np.ndarray:
        """The closed loop's poles [rad/s] (the eigenvalues of ``A``)."""
        return np.linalg.eigvals(self.A)


def closed_loop(plant: PlantParameters, ctrl: ControllerParameters,
                dff: Optional[bool] = None, open_at: Optional[str] = None) -> ClosedLoop:
    """Assemble the closed loop; ``dff`` overrides ``ctrl.dff_enabled``.

    ``open_at="position"`` cuts the position feedback: the controller then sees only the extra
    input ``w`` (index 2) as its measured position, and the output ``loop_position`` is the
    plant's fed-back position, so ``L(s) = -loop_position / w`` is the loop transfer function
    for stability margins (:func:`loop_transfer`).
    """
    lp = linear_plant(plant)
    A, B, C = lp.A, lp.B, lp.C
    n = A.shape[0]
    dff_on = ctrl.dff_enabled if dff is None else dff
    fb_name = "pendulum_position" if ctrl.position_feedback == "pendulum" else "actuator_position"
    tau = 1.0 / (2 * math.pi * ctrl.derivative_filter_hz)
    # Work in "signal space": a row over [plant states (n), z_i, z_d, z_f, z_c, x_c, F_d, w],
    # where w is an extra input added to the fed-back position (the loop-breaking point).
    N = n + 4
    iz_i, iz_d, iz_f, iz_c = n, n + 1, n + 2, n + 3
    ix_c, iF_d, i_w = N, N + 1, N + 2
    W = N + 3

    def plant_row(name: str) -> np.ndarray:
        r = np.zeros(W)
        if name in lp.outputs:
            r[:n] = C[lp.output_index(name)]
        return r

    fb = np.zeros(W)
    if open_at != "position":
        fb += plant_row(fb_name)
    fb[i_w] = 1.0
    xc = np.zeros(W)
    xc[ix_c] = 1.0
    e = xc - fb
    F_t = plant_row("load_force")
    I_meas = plant_row("motor_current")
    rows = np.zeros((4, W))            # time derivatives of the controller states
    rows[iz_i - n] = e                 # PID integral: z_i' = e
    d = e if ctrl.derivative_on == "error" else fb
    sgn = 1.0 if ctrl.derivative_on == "error" else -1.0
    zd = np.zeros(W)
    zd[iz_d] = 1.0
    rows[iz_d - n] = (d - zd) / tau    # derivative filter: D = k_d (d - z_d)/tau
    zi = np.zeros(W)
    zi[iz_i] = 1.0
    I_c = ctrl.k_p * e + ctrl.k_i * zi + sgn * ctrl.k_d * (d - zd) / tau
    zf = np.zeros(W)
    zf[iz_f] = 1.0
    rows[iz_f - n] = F_t - ctrl.p_f * zf   # DFF filter state: z_f' = -p_f z_f + F_t
    if dff_on:
        if ctrl.dff_form == "lowpass":
            I_c = I_c - ctrl.k_f * ctrl.p_f * zf
        else:
            I_c = I_c - ctrl.k_f * (F_t - ctrl.p_f * zf)
    e_c = I_c - I_meas
    rows[iz_c - n] = e_c               # PI integral: z_c' = e_c
    zc = np.zeros(W)
    zc[iz_c] = 1.0
    V = ctrl.k_pi * e_c + ctrl.k_ii * zc
    plant_rows = np.zeros((n, W))
    plant_rows[:, :n] = A
    plant_rows[:, iF_d] = B[:, 1]
    plant_rows += np.outer(B[:, 0], V)
    full = np.vstack([plant_rows, rows])
    Acl, Bcl = full[:, :N], full[:, N:]
    Ccl = np.zeros((C.shape[0] + 1, N))
    Ccl[:-1, :n] = C
    Ccl[-1, :n] = C[lp.output_index(fb_name)]
    outputs = lp.outputs + ("loop_position",)
    return ClosedLoop(Acl, Bcl, Ccl, outputs, lp)


def loop_transfer(plant: PlantParameters, ctrl: ControllerParameters, freqs_hz: Sequence[float],
                  dff: Optional[bool] = None) -> np.ndarray:
    """Position-loop transfer function ``L(j w)`` (loop broken at the fed-back position)."""
    cl = closed_loop(plant, ctrl, dff=dff, open_at="position")
    return -cl.response(freqs_hz, "loop_position", input_index=2)


def bandwidth_3db(freqs_hz: np.ndarray, H: np.ndarray) -> float:
    """Lowest frequency where |H| falls 3 dB below its low-frequency value (log interpolated)."""
    mag = 20 * np.log10(np.abs(H))
    ref = mag[0]
    below = np.nonzero(mag < ref - 3.0)[0]
    if below.size == 0:
        return math.nan
    i = below[0]
    if i == 0:
        return float(freqs_hz[0])
    f0, f1 = math.log(freqs_hz[i - 1]), math.log(freqs_hz[i])
    m0, m1 = mag[i - 1] - ref + 3.0, mag[i] - ref + 3.0
    return float(math.exp(f0 + (f1 - f0) * m0 / (m0 - m1)))


def peak(freqs_hz: np.ndarray, H: np.ndarray, above_hz: float = 0.0) -> Tuple[float, float]:
    """(frequency, magnitude dB) of the largest |H| above ``above_hz``."""
    mask = freqs_hz >= above_hz
    mag = 20 * np.log10(np.abs(H[mask]))
    i = int(np.argmax(mag))
    return float(freqs_hz[mask][i]), float(mag[i])


def margins(freqs_hz: np.ndarray, L: np.ndarray) -> Dict[str, float]:
    """Gain and phase margins of a loop transfer function sampled on a dense grid."""
    mag = np.abs(L)
    phase = np.unwrap(np.angle(L))
    out = {"phase_margin_deg": math.nan, "crossover_hz": math.nan,
           "gain_margin_db": math.inf, "phase_crossover_hz": math.nan}
    cross = np.nonzero((mag[:-1] >= 1) & (mag[1:] < 1))[0]
    if cross.size:
        i = cross[-1]
        out["crossover_hz"] = float(freqs_hz[i])
        out["phase_margin_deg"] = float(180.0 + math.degrees(phase[i]))
        # wrap into (-180, 180]
        out["phase_margin_deg"] = (out["phase_margin_deg"] + 180.0) % 360.0 - 180.0
    ph_deg = np.degrees(phase)
    pc = np.nonzero(np.diff(np.floor((ph_deg + 180.0) / 360.0)) != 0)[0]
    for i in pc:
        if mag[i] > 0:
            gm = -20 * math.log10(mag[i])
            if gm < out["gain_margin_db"]:
                out["gain_margin_db"] = float(gm)
                out["phase_crossover_hz"] = float(freqs_hz[i])
    return out


def sampled_response(plant: PlantParameters, ctrl: ControllerParameters,
                     freqs_hz: Sequence[float], output: str,
                     dff: Optional[bool] = None) -> np.ndarray:
    """Exact sampled-data closed-loop response ``y/x_c`` of the *digital* controller.

    The plant is discretised with the zero-order hold the lockstep imposes (voltage computed
    at ``t_k`` held over ``[t_k, t_k+1)``), the controller laws contribute their own discrete
    transfer functions (:mod:`tvc_controller.laws`). At the sample instants this is what the
    in-process simulation with every nonlinear effect off must reproduce, to rounding; the
    continuous :func:`closed_loop` differs from it by the sample-and-hold lag.
    """
    dff_on = ctrl.dff_enabled if dff is None else dff
    lp = linear_plant(plant)
    Ad, Bd = zoh_discretise(lp.A, lp.B, ctrl.period)
    f = np.asarray(freqs_hz, dtype=float)
    z = np.exp(2j * np.pi * f * ctrl.period)
    eye = np.eye(lp.A.shape[0])

    def plant_frf(name: str) -> np.ndarray:
        if name not in lp.outputs:
            return np.zeros_like(z)
        c = lp.C[lp.output_index(name)]
        return np.array([c @ np.linalg.solve(zi * eye - Ad, Bd[:, 0]) for zi in z])

    def law(num_den) -> np.ndarray:
        num, den = num_den
        zi = 1.0 / z
        return np.polyval(num[::-1], zi) / np.polyval(den[::-1], zi)

    fb_name = "pendulum_position" if ctrl.position_feedback == "pendulum" else "actuator_position"
    pid = PID(ctrl.k_p, ctrl.k_i, ctrl.k_d, ctrl.period, ctrl.derivative_filter_hz, "error")
    pi_part = PID(ctrl.k_p, ctrl.k_i, 0.0, ctrl.period, ctrl.derivative_filter_hz, "error")
    C_fb = law(pid.transfer_function())
    C_ref = C_fb if ctrl.derivative_on == "error" else law(pi_part.transfer_function())
    C_cur = law(PICurrent(ctrl.k_pi, ctrl.k_ii, ctrl.period,
                          ctrl.voltage_limit).transfer_function())
    G_f = law(DFFFilter(ctrl.k_f, ctrl.p_f, ctrl.period, ctrl.dff_form,
                        ctrl.dff_prewarp_hz).transfer_function()) if dff_on else 0.0
    P_fb, P_F, P_I = plant_frf(fb_name), plant_frf("load_force"), plant_frf("motor_current")
    V_over_xc = C_cur * C_ref / (1.0 + C_cur * (C_fb * P_fb + G_f * P_F + P_I))
    return plant_frf(output) * V_over_xc
