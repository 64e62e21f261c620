"""The rigid single-axis rig: one mass driven by a motor through a screw, no spring, no
pendulum, no load cell (the EMPS benchmark is one). Pure numpy/scipy: no ROS, no file I/O.

Model (inverse dynamics, the drive force in terms of the motion)::

    tau = M ddq + Fv dq + Fc sign(dq) + offset

- :func:`idim_ls` estimates ``M, Fv, Fc, offset`` by IDIM-LS (inverse dynamic identification
  model, least squares), the benchmark's way: 4th-order Butterworth ``filtfilt`` of the
  position, central differences for velocity and acceleration, edge samples dropped, then
  parallel decimation of the regressors and of the force. Uncertainties twice: the
  regression covariance ``sigma^2 (W^T W)^-1`` (assumes white residuals) and a moving-block
  bootstrap over contiguous blocks (keeps the residuals' correlation, so it is the more
  honest of the two).
- :class:`CascadedPPV` is the benchmark's controller: P position loop around a P velocity
  loop, ``v = kp kv (qg - qm) - kv dq`` saturated at ``v_max``, force ``gain * v``, with the
  velocity ``dq(k) = (qf(k) - qf(k-1))/dt`` of the half-sum ``qf(k) = (qm(k) + qm(k-1))/2``.
- :func:`simulate_closed_loop` runs that controller at its sample rate on the rigid axis
  (stick-slip Coulomb friction, the force held between samples, optional encoder
  quantisation) from the recorded reference, so the result can be compared sample by sample
  with the measurement (:func:`compare_closed_loop`, NRMSE per signal).

:class:`AxisRecording` is what all of this reads: time, measured position, drive force, and
(for the closed loop) the reference and the controller. It comes from arrays, or from a
:class:`~tvc_estimator.model.closed_loop.Trace` of an imported bag (``motor_voltage`` times the
description's ``drive_gain_N_per_V``, or ``motor_current`` times ``force_constant_N_per_A``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
from scipy import signal

__all__ = [
    "RigidAxisParams", "PUBLISHED_EMPS", "PUBLISHED_EMPS_REL_STD", "PUBLISHED_EMPS_REL_ERROR",
    "AxisRecording", "AxisError", "IdimOptions", "IdimResult", "idim_ls", "idim_regressors",
    "block_bootstrap", "CascadedPPV", "SimResult", "AxisExtension", "simulate_closed_loop",
    "velocity_estimate",
    "nrmse", "compare_closed_loop", "negative_control", "sensor_coverage",
]

PARAM_NAMES = ("M", "Fv", "Fc", "offset")
PARAM_UNITS = {"M": "kg", "Fv": "N s/m", "Fc": "N", "offset": "N"}


class AxisError(ValueError):
    """Input the rigid-axis analysis cannot use; one line: what, and what to do."""


@dataclass(frozen=True)
class RigidAxisParams:
    """``tau = M ddq + Fv dq + Fc sign(dq) + offset`` (SI: kg, N s/m, N, N)."""

    M: float
    Fv: float
    Fc: float = 0.0
    offset: float = 0.0

    def force(self, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """The drive force ``tau`` [N] for velocity ``dq`` [m/s] and acceleration ``ddq``
        [m/s^2]."""
        return self.M * ddq + self.Fv * dq + self.Fc * np.sign(dq) + self.offset

    def to_dict(self) -> Dict[str, float]:
        """The parameters as a plain dict (SI)."""
        return {k: float(v) for k, v in asdict(self).items()}


#: The benchmark's published IDIM-LS model (Janot, Gautier, Brunot 2019, Eq. 1).
PUBLISHED_EMPS = RigidAxisParams(M=95.1089, Fv=203.5034, Fc=20.3935, offset=-3.1648)
#: ... its relative standard deviations, and its relative force error on DATA_EMPS.
PUBLISHED_EMPS_REL_STD = {"M": 0.0011, "Fv": 0.0056, "Fc": 0.0050, "offset": 0.014}
PUBLISHED_EMPS_REL_ERROR = 0.0408


# ------------------------------------------------------------------------------------------
# the controller
# ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CascadedPPV:
    """Cascaded P position / P velocity controller (the EMPS benchmark's "PD").

    ``v = kp kv (qg - qm) - kv dq``, clipped to ``+-v_max`` [V]; drive force ``gain v`` [N].
    ``dq(k) = (qf(k) - qf(k-1)) / dt`` with ``qf(k) = (qm(k) + qm(k-1)) / 2``.
    """

    kp: float                 # 1/s
    kv: float                 # V/(m/s)
    gain: float               # N/V (EMPS: gtau)
    v_max: float = 10.0       # V
    dt: float = 1e-3          # s

    def velocity(self, qm: np.ndarray) -> np.ndarray:
        """The controller's velocity estimate from a position record (first two samples use
        the first sample as history)."""
        qm = np.asarray(qm, dtype=float)
        qprev = np.r_[qm[0], qm[:-1]]
        qf = 0.5 * (qm + qprev)
        return np.r_[0.0, np.diff(qf)] / self.dt

    def output(self, qg: np.ndarray, qm: np.ndarray) -> np.ndarray:
        """Controller voltage for recorded reference and position (open loop, a check)."""
        v = self.kp * self.kv * (np.asarray(qg, float) - np.asarray(qm, float)) \
            - self.kv * self.velocity(qm)
        return np.clip(v, -self.v_max, self.v_max)

    def to_dict(self) -> Dict[str, float]:
        """The controller as a plain dict, ``kind`` ``"cascaded_p_pv"``."""
        return {"kind": "cascaded_p_pv", **{k: float(v) for k, v in asdict(self).items()}}

    @classmethod
    def from_description(cls, desc: Mapping[str, Any], gain: float,
                         dt: float) -> Optional["CascadedPPV"]:
        """From a bag description's ``controller`` entry, or None if it is another kind."""
        c = desc.get("controller") if isinstance(desc, Mapping) else None
        if not isinstance(c, Mapping) or c.get("kind") != "cascaded_p_pv":
            return None
        try:
            return cls(kp=float(c["kp"]), kv=float(c["kv"]), gain=float(gain),
                       v_max=float(c.get("v_saturation_V", c.get("v_max", 10.0))),
                       dt=float(c.get("period_s", dt)))
        except (KeyError, TypeError, ValueError):
            return None


# ------------------------------------------------------------------------------------------
# the recording
# ------------------------------------------------------------------------------------------

@dataclass
class AxisRecording:
    """A rigid-axis recording in SI. ``force`` is the drive force the model explains."""

    t: np.ndarray                          # s
    q: np.ndarray                          # measured position, m
    force: np.ndarray                      # drive force, N
    q_ref: Optional[np.ndarray] = None     # reference position, m
    u: Optional[np.ndarray] = None         # controller output, V (force = gain * u)
    gain: Optional[float] = None           # N/V
    controller: Optional[CascadedPPV] = None
    quantum: Optional[float] = None        # position resolution, m (for the simulation)
    source: str = ""
    notes: List[str] = field(default_factory=list)

    @property
    def dt(self) -> float:
        """The mean sample period [s]."""
        return float((self.t[-1] - self.t[0]) / (len(self.t) - 1))

    @classmethod
    def from_trace(cls, trace: Any, source: str = "", drive_gain: Optional[float] = None,
                   force_constant: Optional[float] = None) -> "AxisRecording":
        """From a :class:`~tvc_estimator.model.closed_loop.Trace` (an imported bag).

        The drive force is ``motor_voltage * drive_gain_N_per_V`` (description or argument),
        else ``motor_current * force_constant_N_per_A``.
        """
        desc = dict(getattr(trace, "description", {}) or {})
        sig = trace.signals
        where = source or desc.get("source", "recording")
        t = np.asarray(trace.t, dtype=float)

        def present(name: str) -> bool:
            return name in sig and np.isfinite(np.asarray(sig[name], float)).any()

        if not present("actuator_position"):
            raise AxisError(f"{where}: no actuator_position samples; the rigid-axis analysis "
                            "needs the measured position")
        gain = drive_gain if drive_gain is not None else desc.get("drive_gain_N_per_V")
        kf = force_constant if force_constant is not None else desc.get("force_constant_N_per_A")
        u = None
        if present("motor_voltage") and gain is not None:
            u = np.asarray(sig["motor_voltage"], float)
            force = float(gain) * u
        elif present("motor_current") and kf is not None:
            force = float(kf) * np.asarray(sig["motor_current"], float)
        else:
            raise AxisError(f"{where}: no drive force: needs motor_voltage with "
                            "drive_gain_N_per_V in the description (or --drive-gain), or "
                            "motor_current with force_constant_N_per_A (or --force-constant)")
        q = np.asarray(sig["actuator_position"], float)
        good = np.isfinite(q) & np.isfinite(force)
        if not good.all():
            raise AxisError(f"{where}: {int((~good).sum())} samples without position or drive "
                            "force; the analysis needs an unbroken record")
        q_ref = np.asarray(sig["position_command"], float) if present("position_command") \
            else None
        dt = float((t[-1] - t[0]) / (len(t) - 1))
        ctrl = CascadedPPV.from_description(desc, float(gain), dt) if gain is not None else None
        quantum = desc.get("encoder_resolution_m")
        return cls(t=t, q=q, force=force, q_ref=q_ref, u=u,
                   gain=None if gain is None else float(gain), controller=ctrl,
                   quantum=None if quantum is None else float(quantum), source=str(where))


# ------------------------------------------------------------------------------------------
# IDIM-LS
# ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class IdimOptions:
    """The benchmark's processing: Butterworth filtfilt of q, central differences, edge
    samples dropped, parallel decimation (``scipy.signal.decimate``, zero phase)."""

    cutoff_hz: float = 100.0
    order: int = 4
    edge: int = 50
    decimate: int = 10
    coulomb: bool = True       # False: viscous-only model (M, Fv)
    offset: bool = True


def velocity_estimate(q: np.ndarray, dt: float, cutoff_hz: float = 100.0,
                      order: int = 4) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(filtered q, dq, ddq): Butterworth filtfilt, then central differences."""
    fs = 1.0 / dt
    wn = cutoff_hz / (fs / 2.0)
    if not 0 < wn < 1:
        raise AxisError(f"cut-off {cutoff_hz} Hz must lie below the Nyquist frequency "
                        f"{fs / 2:.6g} Hz")
    b, a = signal.butter(order, wn)
    qf = signal.filtfilt(b, a, np.asarray(q, float))
    dq = np.gradient(qf, dt)
    ddq = np.gradient(dq, dt)
    return qf, dq, ddq


def idim_regressors(q: np.ndarray, force: np.ndarray, dt: float,
                    options: IdimOptions = IdimOptions()) -> Tuple[np.ndarray, np.ndarray,
                                                                   Tuple[str, ...]]:
    """Observation matrix W (rows: decimated samples), force y, and the column names."""
    q = np.asarray(q, float)
    force = np.asarray(force, float)
    need = 2 * options.edge + 20 * max(options.decimate, 1)
    if q.size < need:
        raise AxisError(f"only {q.size} samples; IDIM-LS with these options needs at least "
                        f"{need}")
    _, dq, ddq = velocity_estimate(q, dt, options.cutoff_hz, options.order)
    cols, names = [ddq, dq], ["M", "Fv"]
    if options.coulomb:
        cols.append(np.sign(dq))
        names.append("Fc")
    if options.offset:
        cols.append(np.ones_like(dq))
        names.append("offset")
    W = np.column_stack(cols)
    sl = slice(options.edge, q.size - options.edge) if options.edge else slice(None)
    W, y = W[sl], force[sl]
    if options.decimate > 1:
        W = signal.decimate(W, options.decimate, axis=0)
        y = signal.decimate(y, options.decimate)
    return W, y, tuple(names)


def _lstsq(W: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.linalg.lstsq(W, y, rcond=None)[0]


def block_bootstrap(W: np.ndarray, y: np.ndarray, block: int, draws: int = 500,
                    seed: int = 0) -> np.ndarray:
    """Moving-block bootstrap of the least-squares estimate: each draw concatenates
    ``ceil(n/block)`` randomly placed contiguous blocks of rows (W and y together), so the
    residuals' correlation within a block is kept. Returns ``draws x p`` estimates."""
    n = len(y)
    block = int(max(1, min(block, n)))
    rng = np.random.default_rng(seed)
    nb = int(math.ceil(n / block))
    out = np.empty((draws, W.shape[1]))
    offsets = np.arange(block)
    for d in range(draws):
        starts = rng.integers(0, n - block + 1, size=nb)
        idx = (starts[:, None] + offsets[None, :]).ravel()[:n]
        out[d] = _lstsq(W[idx], y[idx])
    return out


@dataclass
class IdimResult:
    """An IDIM-LS estimate (:func:`idim_ls`): the parameters' names and values (SI), their
    regression covariance and block-bootstrap standard deviations, and the fit's residual
    figures."""

    names: Tuple[str, ...]
    theta: np.ndarray              # estimates, in the order of names
    cov: np.ndarray                # regression covariance
    bootstrap: np.ndarray          # bootstrap standard deviations (nan if not run)
    bootstrap_block_s: float
    bootstrap_draws: int
    rows: int
    residual_rms: float            # N
    relative_error: float          # ||y - W theta|| / ||y||
    options: IdimOptions

    @property
    def std(self) -> np.ndarray:
        """The regression standard deviations (square roots of the diagonal of ``cov``)."""
        return np.sqrt(np.diag(self.cov))

    @property
    def params(self) -> RigidAxisParams:
        """The estimate as :class:`RigidAxisParams` (0 for terms not estimated)."""
        v = dict(zip(self.names, (float(x) for x in self.theta)))
        return RigidAxisParams(M=v["M"], Fv=v["Fv"], Fc=v.get("Fc", 0.0),
                               offset=v.get("offset", 0.0))

    def value(self, name: str) -> float:
        """The estimate of parameter ``name`` (SI)."""
        return float(self.theta[self.names.index(name)])

    def to_dict(self) -> Dict[str, Any]:
        """The result as JSON-able data: each estimate with its unit and both standard
        deviations, the fit's figures and the options."""
        est = {}
        for i, n in enumerate(self.names):
            est[n] = {"value": float(self.theta[i]), "unit": PARAM_UNITS[n],
                      "std_regression": float(self.std[i]),
                      "std_block_bootstrap": float(self.bootstrap[i])}
        return {"estimates": est, "rows": self.rows, "residual_rms_N": self.residual_rms,
                "relative_force_error": self.relative_error,
                "bootstrap": {"block_s": self.bootstrap_block_s, "draws": self.bootstrap_draws},
                "options": asdict(self.options)}


#: The fewest bootstrap blocks a record must hold for the block bootstrap's spread to mean
#: anything (with fewer, most draws repeat the same blocks).
MIN_BOOTSTRAP_BLOCKS = 10


def idim_ls(rec: AxisRecording, options: IdimOptions = IdimOptions(), draws: int = 500,
            block_s: float = 1.0, seed: int = 0) -> IdimResult:
    """IDIM-LS of ``tau = M ddq + Fv dq [+ Fc sign(dq)] [+ offset]`` on a recording.

    ``draws = 0`` skips the bootstrap. ``block_s`` is the bootstrap block length in seconds
    of record (converted to decimated rows).
    """
    if draws < 0 or draws == 1:
        raise AxisError(f"bootstrap draws {draws}: give 0 (no bootstrap) or 2 or more (one "
                        "draw has no spread)")
    if draws > 0 and not (math.isfinite(block_s) and block_s > 0):
        raise AxisError(f"bootstrap blocks of {block_s!r} s: give a finite length > 0 s "
                        "(--block-s)")
    dt = rec.dt
    W, y, names = idim_regressors(rec.q, rec.force, dt, options)
    theta = _lstsq(W, y)
    r = y - W @ theta
    # the benchmark's regression covariance, as the benchmark writes it (sigma^2 (W^T W)^-1;
    # experiments.result.linear_fit, above this layer, uses the pseudo-inverse, which differs
    # from this in the 12th digit)
    dof = max(len(y) - W.shape[1], 1)
    sigma2 = float(r @ r) / dof
    cov = sigma2 * np.linalg.inv(W.T @ W)
    row_dt = dt * max(options.decimate, 1)
    # (without draws the length is only reported, and may be anything)
    block = max(1, int(round(block_s / row_dt))) if math.isfinite(block_s) else 1
    if draws > 0 and len(y) < MIN_BOOTSTRAP_BLOCKS * block:
        # a record of a few blocks resamples the same rows every draw: a spread of ~0
        # that looks like certainty
        raise AxisError(f"bootstrap blocks of {block_s:g} s: the record ({len(y) * row_dt:.4g}"
                        f" s) holds {len(y) / block:.3g} of them, the spread needs "
                        f"{MIN_BOOTSTRAP_BLOCKS}; use --block-s "
                        f"{len(y) * row_dt / MIN_BOOTSTRAP_BLOCKS:.3g} or less")
    if draws > 0:
        boot = block_bootstrap(W, y, block, draws, seed).std(axis=0, ddof=1)
    else:
        boot = np.full(len(names), np.nan)
    return IdimResult(names=names, theta=theta, cov=cov, bootstrap=boot,
                      bootstrap_block_s=block * row_dt, bootstrap_draws=int(draws),
                      rows=int(len(y)), residual_rms=float(np.sqrt(np.mean(r ** 2))),
                      relative_error=float(np.linalg.norm(r) / np.linalg.norm(y)),
                      options=options)


def negative_control(rec: AxisRecording, shift_s: Optional[float] = None,
                     options: IdimOptions = IdimOptions()) -> IdimResult:
    """IDIM-LS with the drive force circularly shifted against the motion (by a tenth of the
    record unless ``shift_s``): the same data with the cause-effect link broken. A sound
    estimator must fit it badly (large relative error, parameters far from the real ones).
    (Not by half: a repetitive trajectory, as EMPS's is, realigns at half the record.)"""
    n = len(rec.t)
    k = n // 10 if shift_s is None else int(round(shift_s / rec.dt))
    shifted = AxisRecording(t=rec.t, q=rec.q, force=np.roll(rec.force, k), source=rec.source)
    return idim_ls(shifted, options, draws=0)


# ------------------------------------------------------------------------------------------
# closed-loop simulation
# ------------------------------------------------------------------------------------------

@dataclass
class SimResult:
    """A closed-loop simulation (:func:`simulate_closed_loop`) at the controller's samples: time
    [s], measured and true motion, controller output, drive force, and the count of saturated
    samples."""

    t: np.ndarray
    q: np.ndarray          # measured position (quantised if a quantum is given), m
    dq: np.ndarray         # true velocity at the samples, m/s
    u: np.ndarray          # controller output, V
    force: np.ndarray      # drive force, N
    saturated: int         # samples with |u| at v_max


@dataclass(frozen=True)
class AxisExtension:
    """What the benchmark model leaves out (the mismatch diagnosis fits it): viscous and
    Coulomb friction for ``dq < 0`` (``Fv``, ``Fc`` of the params hold for ``dq > 0``), a
    break-away force at rest (None: the Coulomb friction), the force applied ``delay_s``
    late (whole periods), and a voltage limit below the controller's (None: none)."""

    Fv_neg: float
    Fc_neg: float
    static: Optional[float] = None
    delay_s: float = 0.0
    voltage_limit: Optional[float] = None


def simulate_closed_loop(params: RigidAxisParams, controller: CascadedPPV, q_ref: np.ndarray,
                         q0: float = 0.0, v0: float = 0.0, substeps: int = 10,
                         quantum: Optional[float] = None,
                         extension: Optional[AxisExtension] = None,
                         drive_input: Optional[np.ndarray] = None) -> SimResult:
    """Run ``controller`` at its period on the rigid axis ``params`` from reference ``q_ref``.

    At sample k the controller reads the position (quantised to ``quantum`` if given),
    computes ``u(k)`` and holds the force ``gain u(k)`` until sample k+1 (the benchmark's
    record shows no extra delay: the documented law reproduces the recorded voltage at lag 0).
    The mass is integrated with ``substeps`` trapezoidal steps per period; Coulomb friction
    is stick-slip: at rest the axis stays put while the net drive ``|F - offset|`` is within
    ``Fc``, and a velocity crossing zero stops there for the step.

    With an ``extension`` the friction is direction-dependent with its own break-away force,
    the force is applied ``delay_s`` late and the voltage clipped at ``voltage_limit``
    (:class:`AxisExtension`; the mismatch diagnosis's augmented model).

    ``drive_input`` [V per sample] is added to the controller's output before the drive
    (the EMPS benchmark's validation set adds force pulses there); ``u`` is then what the
    drive received, as such a rig records it.
    """
    q_ref = np.asarray(q_ref, dtype=float)
    n = q_ref.size
    added = np.zeros(n) if drive_input is None else np.asarray(drive_input, dtype=float)
    if added.shape != (n,):
        raise AxisError(f"drive_input has {added.size} samples, the reference {n}")
    M, off = float(params.M), float(params.offset)
    if extension is None and M <= 0:
        raise AxisError(f"mass M = {M} must be positive")
    kp, kv, g, dt = controller.kp, controller.kv, controller.gain, controller.dt
    vmax = controller.v_max
    v_drive, nd = vmax, 0
    if extension is not None:
        if extension.voltage_limit is not None:
            v_drive = min(vmax, float(extension.voltage_limit))
        nd = int(round(extension.delay_s / dt))
    mass = _MassStep(params, extension, dt / substeps, substeps)
    qv = quantum if quantum and quantum > 0 else None

    def meas(x: float) -> float:
        return round(x / qv) * qv if qv else x

    out_q = np.empty(n)
    out_v = np.empty(n)
    out_u = np.empty(n)
    x, v = float(q0), float(v0)
    # history consistent with the initial velocity
    m_prev = meas(x - v * dt)
    qf_prev = 0.5 * (m_prev + meas(x - 2 * v * dt))
    sat = 0
    kpkv = kp * kv
    hist: List[float] = []
    for k in range(n):
        m = meas(x)
        qf = 0.5 * (m + m_prev)
        dq = (qf - qf_prev) / dt
        u = kpkv * (q_ref[k] - m) - kv * dq + added[k]
        if u > vmax:
            u, sat = vmax, sat + 1
        elif u < -vmax:
            u, sat = -vmax, sat + 1
        out_q[k], out_v[k], out_u[k] = m, v, u
        m_prev, qf_prev = m, qf
        ua = u if extension is None else min(max(u, -v_drive), v_drive)
        if nd:
            # the drive applies the output of nd periods ago (before the record: the first)
            hist.append(ua)
            ua = hist[k - nd] if k >= nd else hist[0]
        x, v = mass.step(x, v, g * ua - off)
    t = np.arange(n) * dt
    return SimResult(t=t, q=out_q, dq=out_v, u=out_u, force=g * out_u, saturated=sat)


class _MassStep:
    """One control period of the mass under a held drive force ``F`` (offset removed):
    ``substeps`` trapezoidal steps with stick-slip Coulomb friction.

    The benchmark model's friction is ``Fv dq + |Fc| sign(dq)`` and the axis sticks while
    ``|F| <= Fc``; the extended model's is ``Fv dq + Fc`` for ``dq > 0`` and
    ``Fv_neg dq - Fc_neg`` for ``dq < 0``, and it sticks while ``|F|`` is within the
    break-away force. (The two differ only for negative friction values, which the
    benchmark's copysign turns into positive ones; both are kept as they were fitted.)
    """

    def __init__(self, params: RigidAxisParams, extension: Optional[AxisExtension],
                 h: float, substeps: int):
        self.M, self.h, self.substeps = float(params.M), h, substeps
        self.Fv, self.Fc = float(params.Fv), float(params.Fc)
        self.extension = extension
        if extension is not None:
            self.fvn, self.fcn = float(extension.Fv_neg), float(extension.Fc_neg)
            self.fs = float(extension.static) if extension.static is not None else None
            self.step = self._step_extended
        else:
            self.step = self._step_benchmark

    def _step_benchmark(self, x: float, v: float, F: float) -> Tuple[float, float]:
        M, Fv, Fc, h = self.M, self.Fv, self.Fc, self.h
        for _ in range(self.substeps):
            Fa = F - Fv * v
            if v == 0.0:
                if abs(Fa) <= Fc:
                    continue                          # stuck
                a = (Fa - math.copysign(Fc, Fa)) / M
            else:
                a = (Fa - math.copysign(Fc, v)) / M if Fc else Fa / M
            vn = v + a * h
            if v != 0.0 and Fc and vn * v < 0.0:
                # stop at the reversal; breakaway is decided on the next step
                frac = v / (v - vn)
                x += 0.5 * v * h * frac
                v = 0.0
                continue
            x += 0.5 * (v + vn) * h
            v = vn
        return x, v

    def _step_extended(self, x: float, v: float, F: float) -> Tuple[float, float]:
        M, h = self.M, self.h
        fvp, fvn, fcp, fcn, fs = self.Fv, self.fvn, self.Fc, self.fcn, self.fs
        for _ in range(self.substeps):
            if v == 0.0:
                hold = (fcp if F > 0 else fcn) if fs is None else fs
                if abs(F) <= hold:
                    continue                          # stuck
                fc = fcp if F > 0 else -fcn
                a = (F - fc) / M
            else:
                fc = fcp if v > 0 else -fcn
                a = (F - (fvp if v > 0 else fvn) * v - fc) / M
            vn = v + a * h
            if v != 0.0 and (fcp or fcn) and vn * v < 0.0:
                # stop at the reversal; breakaway is decided on the next step
                frac = v / (v - vn)
                x += 0.5 * v * h * frac
                v = 0.0
                continue
            x += 0.5 * (v + vn) * h
            v = vn
        return x, v


def nrmse(measured: np.ndarray, simulated: np.ndarray) -> float:
    """rms(measured - simulated) / rms(measured - mean(measured)) (same as the diagnosis)."""
    m = np.asarray(measured, float)
    s = np.asarray(simulated, float)
    sel = np.isfinite(m) & np.isfinite(s)
    den = float(np.sqrt(np.mean((m[sel] - m[sel].mean()) ** 2)))
    if sel.sum() < 2 or den == 0:
        return math.nan
    return float(np.sqrt(np.mean((m[sel] - s[sel]) ** 2)) / den)


def initial_state(rec: AxisRecording, options: IdimOptions = IdimOptions()) -> Tuple[float,
                                                                                     float]:
    """(q0, v0) of a recording: first measured position, filtered velocity at the start."""
    _, dq, _ = velocity_estimate(rec.q, rec.dt, options.cutoff_hz, options.order)
    return float(rec.q[0]), float(dq[0])


def compare_closed_loop(rec: AxisRecording, models: Mapping[str, RigidAxisParams],
                        controller: Optional[CascadedPPV] = None, substeps: int = 10,
                        options: IdimOptions = IdimOptions(),
                        keep_traces: bool = False) -> Dict[str, Any]:
    """Simulate each model in closed loop with the recorded reference; NRMSE against the
    measurement of position, velocity and drive force.

    Velocity has no sensor on the rigid rig: measured and simulated velocity are both the
    derivative of the position through the same Butterworth filtfilt (``options``), so the
    comparison treats them alike. Position follows the reference closely whatever the model
    (the loop is stiff), so ``tracking_error`` (``q_ref - q``, normalised by its own spread)
    is the position figure that tells models apart. Returns
    ``{model: {"nrmse": {...}, ...}}`` plus, with ``keep_traces``, ``"_traces"`` for plots.
    """
    ctrl = controller or rec.controller
    if ctrl is None:
        raise AxisError(f"{rec.source}: no controller to simulate (the description has no "
                        "controller of kind cascaded_p_pv); use the IDIM-LS estimate only")
    if rec.q_ref is None:
        raise AxisError(f"{rec.source}: no position_command (reference) to drive the closed "
                        "loop")
    q0, v0 = initial_state(rec, options)
    _, dq_meas, _ = velocity_estimate(rec.q, rec.dt, options.cutoff_hz, options.order)
    out: Dict[str, Any] = {}
    traces: Dict[str, SimResult] = {}
    for name, p in models.items():
        sim = simulate_closed_loop(p, ctrl, rec.q_ref, q0, v0, substeps, rec.quantum)
        _, dq_sim, _ = velocity_estimate(sim.q, ctrl.dt, options.cutoff_hz, options.order)
        out[name] = {
            "params": p.to_dict(),
            "nrmse": {"position": nrmse(rec.q, sim.q), "velocity": nrmse(dq_meas, dq_sim),
                      "drive_force": nrmse(rec.force, sim.force),
                      "tracking_error": nrmse(rec.q_ref - rec.q, rec.q_ref - sim.q)},
            "max_abs_position_error_m": float(np.max(np.abs(rec.q - sim.q))),
            "saturated_samples": sim.saturated,
        }
        traces[name] = sim
    if keep_traces:
        out["_traces"] = {"measured_velocity": dq_meas, **traces}
    return out


# ------------------------------------------------------------------------------------------
# which of the suite's experiments a recording can support
# ------------------------------------------------------------------------------------------

#: experiment -> (signals it needs, needs the spring/pendulum structure)
EXPERIMENT_NEEDS: Dict[str, Tuple[Tuple[str, ...], bool]] = {
    "masses (design data, eqs. 1, 2, 8)": ((), False),
    "friction (triangle runs, Figs. 6-7)": (("actuator_position", "motor_current"), False),
    "decrement (free swing, eqs. 11-14)": (("pendulum_position",), True),
    "spring rate, braced": (("load_force", "actuator_position", "pendulum_position"), True),
    "spring rate, resonance (eqs. 15-20)": (("load_force", "motor_current"), True),
    "frequency response x1/xc": (("position_command", "actuator_position"), False),
    "frequency response x2/xc (Fig. 8, 11)": (("position_command", "pendulum_position"), True),
    "hammer ring-down (Figs. 9-10)": (("load_force", "hammer_force"), True),
    "lost motion at reversals": (("load_force", "actuator_position"), True),
    "rigid-axis IDIM-LS (M, Fv, Fc, offset)": (("actuator_position",), False),
}


def sensor_coverage(present: Sequence[str], rigid: bool = True,
                    drive_force: bool = True) -> List[Dict[str, Any]]:
    """For each of the suite's experiments: can this recording assess it, and if not, which
    sensors (or which structure) it lacks. ``drive_force``: a drive force is known (for
    IDIM-LS)."""
    have = set(present)
    rows = []
    for exp, (needs, structural) in EXPERIMENT_NEEDS.items():
        missing = [s for s in needs if s not in have]
        reasons = []
        if structural and rigid:
            reasons.append("the rigid rig has no spring or pendulum")
        if missing:
            reasons.append("missing " + ", ".join(missing))
        if exp.startswith("rigid-axis") and not drive_force:
            reasons.append("no drive force (motor_voltage x gain or motor_current x force "
                           "constant)")
        rows.append({"experiment": exp, "assessable": not reasons,
                     "why_not": "; ".join(reasons)})
    return rows
