"""Mismatch diagnosis on a rigid single-axis rig (the EMPS benchmark is one): motor, screw and
load as one mass, driven by a known force, no spring, no pendulum, no load cell.

Pure numpy/scipy: no ROS, no file I/O (the command line, ``tvc-diagnose``, reads the recording
and the model file and writes what :func:`diagnose_axis` returns).

The model
---------
The rigid-axis force balance (subsystem ``actuator_mechanics``)::

    tau(t) = M ddq + Fv+ dq+ + Fv- dq- + Fc+ [dq > 0] - Fc- [dq < 0] + offset

with ``dq+ = max(dq, 0)``, ``dq- = min(dq, 0)``; the symmetric model has ``Fv+ = Fv- = Fv``
and ``Fc+ = Fc- = Fc`` (``tau = M ddq + Fv dq + Fc sign(dq) + offset``, the benchmark's
Eq. 1). The drive force the balance sees is the recorded one through the actuation::

    tau(t) = gain * clip(u(t - d), -V_lim, V_lim)

(EMPS: ``gain = gtau``, ``u = vir``; a delay ``d`` and a voltage limit ``V_lim`` are absent
unless the model has them). At rest the axis sticks while ``|tau - offset|`` stays within the
break-away (static) friction.

The relation
------------
Equation error of the force balance, computed as :func:`~tvc_estimator.model.rigid_axis.idim_ls`
does: the position through a 4th-order Butterworth ``filtfilt`` (100 Hz), central
differences for ``dq`` and ``ddq``, edge samples dropped, every regressor column and the
force decimated in parallel (``scipy.signal.decimate``, factor 10: 100 Hz rows). Rows where
the filtered speed is below ``V_MIN_FRACTION`` of its 99th percentile are left out of the
relation: there the Coulomb term switches and the axis may stick, so the equation error is
dominated by the filter's smearing of ``sign(dq)``, not by the model.

Localisation, candidates, selection
-----------------------------------
The residual of the starting model is split into windows (``WINDOW_S``); a window is
*located* where its excess energy over the noise is significant, with its regime
(:data:`~tvc_estimator.diagnosis.residuals.REGIMES` names), its dominant band, and its share
of the excess energy (``score``). Candidates (all linear in their parameters except the delay,
a grid of whole control periods, and the voltage limit, a bounded 1-D search): Coulomb
friction, asymmetric friction, force offset, actuation delay, voltage saturation. Each is
fitted on the held-in blocks together with the model's linear parameters (M, Fv and the
terms already in the model), and judged on the held-out blocks with
:mod:`~tvc_estimator.diagnosis.select`'s statistic: the noise-normalised held-out
``dSSE / (s1^2 tau)`` against ``STAT_PER_PARAM * p + STAT_MIN`` (``tau``: integrated
autocorrelation time of the held-out residual), with its minimum gain and excess share.
Greedy forward selection, up to ``max_effects``. Uncertainty: a moving-block bootstrap over
contiguous blocks of held-in rows (the residuals are coloured), percentile ci95.

Held-out data are contiguous blocks (:func:`~tvc_estimator.diagnosis.residuals.block_masks`,
alternating, ``block`` seconds), never interleaved samples. The fit is shown on them: the
closed-loop re-simulation (the recorded reference, the recorded controller
:class:`~tvc_estimator.model.rigid_axis.CascadedPPV`) of the model before and after, NRMSE per
signal, and the one-step force relation's NRMSE.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from tvc_estimator.model import rigid_axis as RA
from tvc_estimator.diagnosis import residuals as R
from tvc_estimator.diagnosis import select as S
from tvc_estimator.diagnosis.report import GATE_GAIN

__all__ = ["MODEL_SECTION", "RigidModel", "is_rigid_description", "model_from_mapping",
           "model_to_mapping", "Rows", "build_rows", "diagnose_axis", "RigidDiagnosis",
           "simulate_model", "plot_png", "CANDIDATE_NAMES"]

#: Section of the model file (ROS 2 parameters YAML) holding the rigid-axis model.
MODEL_SECTION = "tvc_rigid_axis"
SUBSYSTEM = "actuator_mechanics"
SIGNAL = "drive_force"
#: Rows slower than this share of the 99th-percentile speed are not in the relation.
V_MIN_FRACTION = 0.05
#: The relation's band [Hz]: rows and force are low-passed (zero phase) to it. Above it the
#: balance of two large terms (the controller's force ripple against M ddq from central
#: differences, which lose ~2 % at 40 Hz) leaves an equation error no physics explains;
#: friction, offset, saturation and delay all show below it.
RELATION_BAND_HZ = 10.0
#: Rows next to a slow row that are left out of the relation as well.
STICK_MARGIN = 2
#: Localisation window [s] (20 rows of 10 ms).
WINDOW_S = 0.2
#: A window is located when its excess energy has this z and excess ratio.
WINDOW_Z = 6.0
WINDOW_EXCESS = 0.5
MAX_LOCATED = 20
#: Actuation-delay grid: whole control periods 1..DELAY_MAX.
DELAY_MAX = 30
BOOT_DRAWS = 300
BOOT_DRAWS_NONLINEAR = 60
SEED = 0
#: Break-away: a stick counts when the encoder reading holds still this long.
STICK_MIN_S = 0.02
CANDIDATE_NAMES = ("coulomb_friction", "asymmetric_friction", "force_offset",
                   "time_delay", "saturation")
WHERE = {"coulomb_friction": SUBSYSTEM, "asymmetric_friction": SUBSYSTEM,
         "force_offset": SUBSYSTEM, "time_delay": "actuation", "saturation": "motor_electrics"}


# ------------------------------------------------------------------------------------------
# the model
# ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RigidModel:
    """The rigid axis, SI: ``M`` kg, ``Fv`` N s/m (for ``dq > 0``, and both ways unless
    ``Fv_neg``), ``Fc`` N (likewise, ``Fc_neg``), ``offset`` N, ``static`` break-away N
    (None: equal to the Coulomb friction), ``delay_s`` s (actuation transport delay, whole
    control periods), ``voltage_limit`` V (None: none beyond the controller's own clamp)."""

    M: float
    Fv: float
    Fc: float = 0.0
    offset: float = 0.0
    Fv_neg: Optional[float] = None
    Fc_neg: Optional[float] = None
    static: Optional[float] = None
    delay_s: float = 0.0
    voltage_limit: Optional[float] = None

    @property
    def asymmetric(self) -> bool:
        return self.Fv_neg is not None or self.Fc_neg is not None

    @property
    def fv_neg(self) -> float:
        return self.Fv if self.Fv_neg is None else self.Fv_neg

    @property
    def fc_neg(self) -> float:
        return self.Fc if self.Fc_neg is None else self.Fc_neg

    def standard(self) -> Optional[RA.RigidAxisParams]:
        """The benchmark model (:class:`~tvc_estimator.model.rigid_axis.RigidAxisParams`) when
        this is one, else None."""
        if self.asymmetric or self.delay_s or self.voltage_limit is not None or (
                self.static is not None and self.static != self.Fc):
            return None
        return RA.RigidAxisParams(M=self.M, Fv=self.Fv, Fc=self.Fc, offset=self.offset)


MODEL_KEYS = {"M": "kg", "Fv": "N s/m", "Fc": "N", "offset": "N", "Fv_neg": "N s/m",
              "Fc_neg": "N", "static_friction": "N", "delay_s": "s", "voltage_limit_V": "V"}


def model_from_mapping(values: Mapping[str, Any], where: str = "model") -> RigidModel:
    """A :class:`RigidModel` from the ``tvc_rigid_axis`` section's ``ros__parameters``.

    Raises ValueError (one line) for unknown names, missing M/Fv, or bad values."""
    unknown = sorted(set(values) - set(MODEL_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown {MODEL_SECTION} parameter(s) {', '.join(unknown)}; "
                         f"known: {', '.join(MODEL_KEYS)}")
    for k in ("M", "Fv"):
        if values.get(k) is None:
            raise ValueError(f"{where}: {MODEL_SECTION} needs {k} ({MODEL_KEYS[k]})")
    out: Dict[str, Any] = {}
    for k, v in values.items():
        if v is None:
            out[k] = None
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{where}: {MODEL_SECTION}.{k} = {v!r} must be a finite number "
                             f"({MODEL_KEYS[k]})")
        out[k] = float(v)
    if out["M"] <= 0:
        raise ValueError(f"{where}: {MODEL_SECTION}.M = {out['M']} must be > 0 kg")
    for k in ("Fc", "Fc_neg", "static_friction", "delay_s"):
        if out.get(k) is not None and out[k] < 0:
            raise ValueError(f"{where}: {MODEL_SECTION}.{k} = {out[k]} must be >= 0")
    if out.get("voltage_limit_V") is not None and out["voltage_limit_V"] <= 0:
        raise ValueError(f"{where}: {MODEL_SECTION}.voltage_limit_V must be > 0 V")
    return RigidModel(M=out["M"], Fv=out["Fv"], Fc=out.get("Fc") or 0.0,
                      offset=out.get("offset") or 0.0, Fv_neg=out.get("Fv_neg"),
                      Fc_neg=out.get("Fc_neg"), static=out.get("static_friction"),
                      delay_s=out.get("delay_s") or 0.0,
                      voltage_limit=out.get("voltage_limit_V"))


def model_to_mapping(m: RigidModel) -> Dict[str, float]:
    """The ``ros__parameters`` of the ``tvc_rigid_axis`` section (optional terms only when
    the model has them, so a file reads as the model it is)."""
    d: Dict[str, float] = {"M": float(m.M), "Fv": float(m.Fv), "Fc": float(m.Fc),
                           "offset": float(m.offset)}
    if m.Fv_neg is not None:
        d["Fv_neg"] = float(m.Fv_neg)
    if m.Fc_neg is not None:
        d["Fc_neg"] = float(m.Fc_neg)
    if m.static is not None:
        d["static_friction"] = float(m.static)
    if m.delay_s:
        d["delay_s"] = float(m.delay_s)
    if m.voltage_limit is not None:
        d["voltage_limit_V"] = float(m.voltage_limit)
    return d


#: subsystem -> (signals it needs, why the rigid axis cannot have it regardless)
SUBSYSTEM_NEEDS = {
    "actuator_mechanics": (("actuator_position",), None),
    "motor_electrics": (("motor_current", "motor_voltage"), None),
    "transmission": (("load_force",), "the rigid rig has no spring"),
    "pendulum": (("pendulum_position",), "the rigid rig has no pendulum"),
    "sensors": (("load_force",), "one position sensor only: a delay on it cannot be told "
                                 "from one on the actuation"),
}


def subsystem_coverage(present: Sequence[str]) -> List[Dict[str, Any]]:
    """Which of the diagnosis's subsystems a rigid-axis recording can assess, and why not.

    The force balance (actuator mechanics) needs the position and a drive force; the motor
    electrics need the motor current beside the voltage; the transmission, pendulum and
    load-cell effects need a spring, a pendulum and a load cell the rigid rig lacks. The
    controller is checked apart (``controller_check``: the documented law on the recorded
    reference and position against the recorded output)."""
    have = set(present)
    out = []
    for sub, (needs, structural) in SUBSYSTEM_NEEDS.items():
        missing = [n for n in needs if n not in have]
        reasons = ([structural] if structural else []) + (
            ["missing " + ", ".join(missing)] if missing else [])
        out.append({"subsystem": sub, "assessable": not reasons,
                    "why_not": "; ".join(reasons)})
    return out


def is_rigid_description(desc: Mapping[str, Any]) -> bool:
    """A recording of the rigid axis: its description carries the drive gain and a cascaded
    P/PV controller (what the EMPS mapping writes), or says ``rig: rigid``."""
    if not isinstance(desc, Mapping):
        return False
    c = desc.get("controller")
    ppv = isinstance(c, Mapping) and c.get("kind") == "cascaded_p_pv"
    return bool((ppv and "drive_gain_N_per_V" in desc) or desc.get("rig") == "rigid")


# ------------------------------------------------------------------------------------------
# the relation's rows
# ------------------------------------------------------------------------------------------

@dataclass
class Rows:
    """Decimated regressor columns of one recording (the benchmark's IDIM processing)."""

    t: np.ndarray                    # row times, s
    cols: Dict[str, np.ndarray]      # ddq, dq, dqp, dqn, sgn, pos, neg, one
    valid: np.ndarray                # rows in the relation (moving)
    held_in: np.ndarray
    held_out: np.ndarray
    row_dt: float
    y_cache: Dict[Tuple[int, Optional[float]], np.ndarray] = field(default_factory=dict)
    rec: Any = None
    options: Any = None
    x: np.ndarray = None             # filtered position at the rows, m
    v: np.ndarray = None             # filtered velocity at the rows, m/s
    u: Optional[np.ndarray] = None   # controller output at the rows, V

    def y(self, delay: int = 0, vlim: Optional[float] = None) -> np.ndarray:
        """The drive force the balance sees: ``gain clip(u(t - d), +-V_lim)``, decimated."""
        key = (int(delay), None if vlim is None else round(float(vlim), 9))
        if key not in self.y_cache:
            rec = self.rec
            if vlim is not None and rec.u is not None and rec.gain is not None:
                f = rec.gain * np.clip(rec.u, -vlim, vlim)
            else:
                f = np.asarray(rec.force, float)
            # the drive holds u(k) over [k, k+1): around sample k the axis feels u(k-1) for
            # half a period and u(k) for the other half (a half-period lag the simulation
            # has too); a delay d shifts that by whole periods
            f = 0.5 * (f + np.r_[f[0], f[:-1]])
            if delay:
                f = np.r_[np.full(delay, f[0]), f[:-delay]]
            self.y_cache[key] = _band(_decimate_column(f, self.options) * self.valid,
                                      self.row_dt)
        return self.y_cache[key]

    def y_raw(self) -> np.ndarray:
        """The decimated force, not band-limited (for the noise level)."""
        f = np.asarray(self.rec.force, float)
        return _decimate_column(0.5 * (f + np.r_[f[0], f[:-1]]), self.options)


def _decimate_column(a: np.ndarray, opt: RA.IdimOptions) -> np.ndarray:
    from scipy import signal

    a = np.asarray(a, float)
    a = a[opt.edge:a.size - opt.edge] if opt.edge else a
    return signal.decimate(a, opt.decimate) if opt.decimate > 1 else a


def _band(a: np.ndarray, row_dt: float) -> np.ndarray:
    """Zero-phase 4th-order Butterworth low-pass to RELATION_BAND_HZ (a linear filter, so the
    relation stays linear in the parameters)."""
    from scipy import signal

    wn = RELATION_BAND_HZ * 2.0 * row_dt
    if not 0 < wn < 1:
        return a
    sos = signal.butter(4, wn, output="sos")
    return signal.sosfiltfilt(sos, a)


def band_noise(row_dt: float, n: int = 4001) -> Tuple[float, float]:
    """(variance factor, integrated autocorrelation time in rows) of white noise through the
    relation's band filter, from its impulse response (deterministic)."""
    x = np.zeros(n)
    x[n // 2] = 1.0
    h = _band(x, row_dt)
    ac = np.correlate(h, h, "full")[n - 1:]
    rho = ac / ac[0]
    tau = 1.0
    for k in range(1, rho.size):
        if rho[k] <= 0:
            break
        tau += 2.0 * rho[k]
    return float(np.sum(h * h)), float(tau)


def build_rows(rec: RA.AxisRecording, block: float, options: RA.IdimOptions = RA.IdimOptions()
               ) -> Rows:
    """The relation's rows of ``rec`` and the held-in / held-out blocks (on row times)."""
    dt = rec.dt
    need = 2 * options.edge + 20 * max(options.decimate, 1)
    if rec.q.size < need:
        raise RA.AxisError(f"{rec.source}: only {rec.q.size} samples; the diagnosis needs at "
                           f"least {need}")
    qf, dq, ddq = RA.velocity_estimate(rec.q, dt, options.cutoff_hz, options.order)
    full = {"ddq": ddq, "dq": dq, "dqp": np.maximum(dq, 0.0), "dqn": np.minimum(dq, 0.0),
            "sgn": np.sign(dq), "pos": (dq > 0).astype(float), "neg": -(dq < 0).astype(float),
            "one": np.ones_like(dq), "x": qf}
    raw = {k: _decimate_column(v, options) for k, v in full.items()}
    x = raw.pop("x")
    row_dt = dt * max(options.decimate, 1)
    n = raw["dq"].size
    t = rec.t[0] + (options.edge + np.arange(n) * max(options.decimate, 1)) * dt
    speed = np.abs(raw["dq"])
    vmin = V_MIN_FRACTION * float(np.percentile(speed, 99)) if n else 0.0
    # slow rows and STICK_MARGIN rows either side of them are out (the filtered velocity
    # smears the stick's start and end)
    slow = speed < vmin
    grow = np.convolve(slow.astype(float), np.ones(2 * STICK_MARGIN + 1), "same") > 0
    valid = ~grow
    # rows out of the relation are zeroed before the band filter, so the (large) equation
    # error of a stick does not leak into the rows around it; still linear in the parameters
    cols = {k: _band(v * valid, row_dt) for k, v in raw.items()}
    h_in, h_out = R.block_masks(t, float(t[0]), block)
    u = _decimate_column(rec.u, options) if rec.u is not None else None
    rows = Rows(t=t, cols=cols, valid=valid, held_in=h_in & valid, held_out=h_out & valid,
                row_dt=row_dt, rec=rec, options=options, x=x, v=raw["dq"], u=u)
    rows.raw = raw
    return rows


# ------------------------------------------------------------------------------------------
# structure: which linear terms, which nonlinear values
# ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Structure:
    coulomb: bool = False
    asymmetric: bool = False         # Fv+ != Fv-
    coulomb_asym: bool = False       # Fc+ != Fc- (only from a model file; see _candidate)
    offset: bool = False
    delay: int = 0                   # control periods
    vlim: Optional[float] = None     # V

    def names(self) -> Tuple[str, ...]:
        n = ["M"]
        n += ["Fv", "Fv_neg"] if self.asymmetric else ["Fv"]
        if self.coulomb:
            n += ["Fc", "Fc_neg"] if self.coulomb_asym else ["Fc"]
        if self.offset:
            n.append("offset")
        return tuple(n)

    def matrix(self, rows: Rows) -> np.ndarray:
        c = rows.cols
        m = [c["ddq"]]
        m += [c["dqp"], c["dqn"]] if self.asymmetric else [c["dq"]]
        if self.coulomb:
            m += [c["pos"], c["neg"]] if self.coulomb_asym else [c["sgn"]]
        if self.offset:
            m.append(c["one"])
        return np.column_stack(m)


def structure_of(m: RigidModel, dt: float) -> Structure:
    return Structure(coulomb=bool(m.Fc or (m.Fc_neg or 0.0)), asymmetric=m.Fv_neg is not None,
                     coulomb_asym=m.Fc_neg is not None, offset=bool(m.offset), delay=int(round(m.delay_s / dt)),
                     vlim=m.voltage_limit)


def theta_of(m: RigidModel, s: Structure) -> np.ndarray:
    v = {"M": m.M, "Fv": m.Fv, "Fv_neg": m.fv_neg, "Fc": m.Fc, "Fc_neg": m.fc_neg,
         "offset": m.offset}
    return np.array([v[k] for k in s.names()], float)


def model_of(s: Structure, theta: Sequence[float], dt: float,
             static: Optional[float] = None) -> RigidModel:
    v = dict(zip(s.names(), (float(x) for x in theta)))
    return RigidModel(M=v["M"], Fv=v["Fv"], Fc=v.get("Fc", 0.0), offset=v.get("offset", 0.0),
                      Fv_neg=v.get("Fv_neg"), Fc_neg=v.get("Fc_neg"), static=static,
                      delay_s=s.delay * dt, voltage_limit=s.vlim)


def residual(rows: Rows, m: RigidModel) -> np.ndarray:
    """Equation error of the force balance at every row: measured minus model force [N]."""
    s = structure_of(m, rows.rec.dt)
    return rows.y(s.delay, s.vlim) - s.matrix(rows) @ theta_of(m, s)


def _lstsq(W: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.linalg.lstsq(W, y, rcond=None)[0]


def fit_structure(rows: Rows, s: Structure, mask: np.ndarray) -> Tuple[np.ndarray, float]:
    """Least squares of the structure's linear parameters on ``mask``; (theta, SSE)."""
    W, y = s.matrix(rows)[mask], rows.y(s.delay, s.vlim)[mask]
    th = _lstsq(W, y)
    r = y - W @ th
    return th, float(r @ r)


def fit_with_search(rows: Rows, s: Structure, mask: np.ndarray, search: Optional[str]
                    ) -> Tuple[Structure, np.ndarray, float]:
    """Fit; with ``search`` = "delay" (grid 1..DELAY_MAX periods) or "vlim" (bounded 1-D
    search) the nonlinear value too, by least held-in SSE (linear parameters re-fitted at
    every trial value)."""
    if search is None:
        th, sse = fit_structure(rows, s, mask)
        return s, th, sse
    if search == "delay":
        best = None
        for d in range(1, DELAY_MAX + 1):
            sd = replace(s, delay=d)
            th, sse = fit_structure(rows, sd, mask)
            if best is None or sse < best[2]:
                best = (sd, th, sse)
        return best
    if search == "vlim":
        from scipy.optimize import minimize_scalar

        umax = float(np.max(np.abs(rows.rec.u)))
        res = minimize_scalar(lambda v: fit_structure(rows, replace(s, vlim=v), mask)[1],
                              bounds=(0.3 * umax, umax), method="bounded",
                              options={"xatol": 1e-3 * umax})
        sv = replace(s, vlim=float(res.x))
        th, sse = fit_structure(rows, sv, mask)
        return sv, th, sse
    raise ValueError(search)


# ------------------------------------------------------------------------------------------
# noise, statistic, localisation
# ------------------------------------------------------------------------------------------

def noise_sigma(r: np.ndarray) -> float:
    """Noise level of the relation's rows: robust (MAD) spread of first differences / sqrt 2.

    Missing friction shows as steps at reversals and levels on the speed plateaus, which the
    differences (and the MAD) ignore; the decimated noise is near white at the row rate."""
    d = np.diff(np.asarray(r, float))
    if d.size < 10:
        return float(np.std(r)) or 1e-12
    mad = float(np.median(np.abs(d - np.median(d))))
    return max(1.4826 * mad / math.sqrt(2.0), 1e-12)


def _segments(mask: np.ndarray) -> List[Tuple[int, int]]:
    """Contiguous runs of True: [(start, end), ...]."""
    m = np.r_[False, np.asarray(mask, bool), False]
    d = np.diff(m.astype(int))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _tau(e: np.ndarray, mask: np.ndarray) -> float:
    """Sample-weighted integrated autocorrelation time of ``e`` over the runs of ``mask``
    (as select._tau does for the pendulum relations)."""
    num = den = 0.0
    for a, b in _segments(mask):
        if b - a < 20:
            continue
        num += R.integrated_time(e[a:b]) * (b - a)
        den += b - a
    return num / den if den else 1.0


def held_out_compare(r0: np.ndarray, r1: np.ndarray, mask: np.ndarray, sigma: float
                     ) -> Tuple[float, float, float, float, float]:
    """(dSSE, stat, gain, tau, share) of residual ``r1`` against ``r0`` on ``mask`` - the
    statistic of :func:`tvc_estimator.diagnosis.select.compare`, on the rigid relation."""
    e0, e1 = r0[mask] / sigma, r1[mask] / sigma
    if e0.size == 0:
        return 0.0, -math.inf, 0.0, 1.0, 0.0
    sse0, sse1 = float(e0 @ e0), float(e1 @ e1)
    d = sse0 - sse1
    tau = _tau(r1 / sigma, mask)
    s1 = max(sse1 / e1.size, 1e-12)
    stat = d / (s1 * tau)
    excess = sse0 - e0.size
    share = 1.0 if excess <= 3.0 * math.sqrt(2.0 * e0.size * tau) else d / excess
    return d, stat, (d / sse0 if sse0 > 0 else 0.0), tau, share


def classify_regime(rows: Rows, a: int, b: int, v_max: Optional[float]) -> str:
    """Regime of rows [a, b) with :data:`residuals.REGIMES`' definitions (no hammer, no
    current command on this rig; the stroke limits are not known, so near_limits is the
    drive voltage within 3 % of the controller's clamp)."""
    if v_max is not None and rows.u is not None and np.max(np.abs(rows.u[a:b])) >= 0.97 * v_max:
        return "near_limits"
    v, x = rows.v[a:b], rows.x[a:b]
    vmax = float(np.max(np.abs(v)))
    if vmax < 1e-4 or np.ptp(x) < R.REST_EXCURSION:
        return "rest"
    s = np.sign(v[np.abs(v) > 0.05 * vmax])
    if s.size and np.any(s != s[0]):
        return "velocity_reversal"
    if np.std(v) < 0.25 * float(np.mean(np.abs(v))):
        return "steady_velocity"
    return "small_amplitude" if np.ptp(x) < 0.5e-3 else "large_amplitude"


def localise(rows: Rows, r: np.ndarray, sigma: float, bag: str, v_max: Optional[float],
             tau_noise: float = 1.0) -> Tuple[List[R.Located], Dict[str, float]]:
    """Located windows of residual ``r`` (merged when adjacent with one regime), and the
    share of the excess energy per regime."""
    nw = max(2, int(round(WINDOW_S / rows.row_dt)))
    ok = rows.valid
    floor = sigma ** 2
    stats = []
    total = 0.0
    for a in range(0, r.size, nw):
        b = min(r.size, a + nw)
        m = ok[a:b]
        k = int(m.sum())
        if k < nw // 4:
            continue
        e = float(np.sum(r[a:b][m] ** 2))
        ex = e - k * floor
        stats.append((a, b, k, ex, ex / (floor * math.sqrt(2.0 * k * tau_noise))))
        total += max(ex, 0.0)
    wins: List[R.Located] = []
    by_regime: Dict[str, float] = {}
    for a, b, k, ex, z in stats:
        if ex <= 0 or total <= 0:
            continue
        reg = classify_regime(rows, a, b, v_max)
        by_regime[reg] = by_regime.get(reg, 0.0) + ex / total
        if z >= WINDOW_Z and ex >= WINDOW_EXCESS * k * floor:
            seg = np.where(ok[a:b], r[a:b], 0.0)
            band = R.dominant_band(seg, rows.row_dt, floor)
            wins.append(R.Located(bag, SUBSYSTEM, SIGNAL, float(rows.t[a]),
                                  float(rows.t[b - 1] + rows.row_dt), band, reg, ex / total,
                                  z, ex / (k * floor)))
    return R.merge_windows(wins, rows.row_dt), by_regime


# ------------------------------------------------------------------------------------------
# break-away (static) friction
# ------------------------------------------------------------------------------------------

def breakaway(rec: RA.AxisRecording, offset: float, coulomb: float, seed: int = SEED
              ) -> Dict[str, Any]:
    """Break-away force from sticks: runs where the encoder reading holds still for at least
    ``STICK_MIN_S`` and the axis then moves; the largest ``|tau - offset|`` in the stick is a
    lower bound of the static friction, the peak just before motion its estimate.

    Identified (a value and a bootstrap ci95 over the events) only with three events or more
    whose peaks exceed the Coulomb friction by more than their scatter; otherwise null: the
    record shows no break-away distinct from sliding friction."""
    q = np.asarray(rec.q, float)
    f = np.asarray(rec.force, float) - offset
    still = np.r_[False, np.diff(q) == 0.0]
    nmin = max(3, int(round(STICK_MIN_S / rec.dt)))
    peaks = []
    for a, b in _segments(still):
        if b - a >= nmin and b < q.size - 1:
            peaks.append(float(np.max(np.abs(f[a:b + 1]))))
    out: Dict[str, Any] = {"events": len(peaks), "value": None, "ci95": None}
    if len(peaks) < 3:
        out["why_null"] = f"{len(peaks)} stick/break-away event(s) (needs 3)"
        return out
    p = np.asarray(peaks)
    rng = np.random.default_rng(seed)
    boot = np.median(rng.choice(p, size=(500, p.size), replace=True), axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    out["median_peak_N"] = float(np.median(p))
    if lo <= coulomb * 1.02:
        out["why_null"] = (f"break-away peaks (median {np.median(p):.3g} N, ci95 "
                           f"[{lo:.3g}, {hi:.3g}]) not distinct from the Coulomb friction "
                           f"{coulomb:.3g} N")
        return out
    out.update(value=float(np.median(p)), ci95=[float(lo), float(hi)])
    return out


# ------------------------------------------------------------------------------------------
# closed-loop re-simulation
# ------------------------------------------------------------------------------------------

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
    out = {"actuator_position": R.nrmse(rec.q, sim.q, mask),
           "tracking_error": R.nrmse(rec.q_ref - rec.q, rec.q_ref - sim.q, mask),
           "actuator_velocity": R.nrmse(dq_m, dq_s, mask)}
    if rec.u is not None:
        out["motor_voltage"] = R.nrmse(rec.u, sim.u, mask)
    out["drive_force"] = R.nrmse(rec.force, sim.force, mask)
    return out


# ------------------------------------------------------------------------------------------
# the diagnosis
# ------------------------------------------------------------------------------------------

@dataclass
class Trial:
    name: str
    round: int
    structure: Structure
    theta: np.ndarray
    n_params: int
    d_sse: float
    stat: float
    gain: float
    tau: float
    share: float
    passed: bool
    note: str = ""

    def summary(self) -> Dict[str, Any]:
        return {"candidate": self.name, "round": self.round, "n_params": self.n_params,
                "held_out_d_sse": round(self.d_sse, 3), "stat": round(self.stat, 3),
                "threshold": S.STAT_PER_PARAM * self.n_params + S.STAT_MIN,
                "gain": round(self.gain, 6), "tau": round(self.tau, 3),
                "excess_share": round(self.share, 4), "passed": self.passed,
                "note": self.note}


@dataclass
class RigidDiagnosis:
    verdict: str
    located: List[R.Located]
    effects: List[Dict[str, Any]]
    fit: Dict[str, Any]
    model_before: RigidModel
    model_after: RigidModel
    diagnostics: Dict[str, Any]
    traces: Dict[str, Any] = field(default_factory=dict)

    def contract(self) -> Dict[str, Any]:
        """Issue #5's contract JSON (names kept)."""
        return {"verdict": self.verdict, "located": [w.contract() for w in self.located],
                "effects": self.effects, "fit": self.fit}


def _candidate(name: str, s: Structure, rows: Rows) -> Optional[Tuple[Structure, Optional[str],
                                                                     int, str]]:
    """(structure with the effect, nonlinear search, extra parameters, why not) or None when
    the effect is already in the model or cannot be tried on this recording."""
    rec = rows.rec
    if name == "coulomb_friction":
        return None if s.coulomb else (replace(s, coulomb=True), None, 1, "")
    if name == "asymmetric_friction":
        # direction-dependent viscous friction, Fv+ != Fv-. A Coulomb asymmetry is not a
        # separate candidate: on a moving axis Fc+ [dq > 0] - Fc- [dq < 0] equals
        # (Fc+ + Fc-)/2 sign(dq) + (Fc+ - Fc-)/2, i.e. symmetric Coulomb friction plus a
        # constant force, which force_offset (one parameter) already is; the two can only
        # be told apart at rest, which the relation leaves out.
        return None if s.asymmetric else (replace(s, asymmetric=True), None, 1, "")
    if name == "force_offset":
        return None if s.offset else (replace(s, offset=True), None, 1, "")
    if name == "time_delay":
        return None if s.delay else (s, "delay", 1, "")
    if name == "saturation":
        if s.vlim is not None:
            return None
        if rec.u is None or rec.gain is None:
            return s, "n/a", 1, "no controller output (motor_voltage with a drive gain)"
        return s, "vlim", 1, ""
    raise KeyError(name)


def _bootstrap_ci(rows: Rows, s: Structure, mask: np.ndarray, search: Optional[str],
                  block_rows: int, seed: int) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Moving-block bootstrap over contiguous held-in rows: ci95 of the linear parameters
    (``2 x p``) and, with a search, of the nonlinear value (delay periods or V_lim)."""
    idx_all = np.flatnonzero(mask)
    n = idx_all.size
    block = int(max(1, min(block_rows, n)))
    if search is None:
        W, y = s.matrix(rows)[idx_all], rows.y(s.delay, s.vlim)[idx_all]
        boot = RA.block_bootstrap(W, y, block, BOOT_DRAWS, seed)
        return np.percentile(boot, [2.5, 97.5], axis=0), None
    rng = np.random.default_rng(seed)
    nb = int(math.ceil(n / block))
    lin, nl = [], []
    base = replace(s, delay=0) if search == "delay" else replace(s, vlim=None)
    for _ in range(BOOT_DRAWS_NONLINEAR):
        starts = rng.integers(0, n - block + 1, size=nb)
        pick = idx_all[(starts[:, None] + np.arange(block)[None, :]).ravel()[:n]]
        m = np.zeros(rows.t.size, int)
        np.add.at(m, pick, 1)
        # a weighted fit: rows drawn k times count k times (sqrt weights in least squares)
        sw = np.sqrt(m.astype(float))
        sub = Rows(t=rows.t, cols={k: v * sw for k, v in rows.cols.items()},
                   valid=rows.valid, held_in=m > 0, held_out=rows.held_out,
                   row_dt=rows.row_dt, rec=rows.rec, options=rows.options, x=rows.x,
                   v=rows.v, u=rows.u)
        sub.y_cache = {k: v * sw for k, v in rows.y_cache.items()}
        _orig_y = sub.y

        def yw(delay=0, vlim=None, _o=_orig_y, _sw=sw, _r=rows):
            key = (int(delay), None if vlim is None else round(float(vlim), 9))
            if key not in sub.y_cache:
                sub.y_cache[key] = _r.y(delay, vlim) * _sw
            return sub.y_cache[key]

        sub.y = yw  # type: ignore[assignment]
        ss, th, _ = fit_with_search(sub, base, m > 0, search)
        lin.append(th)
        nl.append(ss.delay if search == "delay" else ss.vlim)
    return (np.percentile(np.asarray(lin), [2.5, 97.5], axis=0),
            np.percentile(np.asarray(nl, float), [2.5, 97.5]))


def diagnose_axis(rec: RA.AxisRecording, model: RigidModel, bag: str = "recording",
                  block: float = 1.0, max_effects: int = S.MAX_EFFECTS,
                  simulate_fit: bool = True, seed: int = SEED,
                  options: RA.IdimOptions = RA.IdimOptions(),
                  log: Optional[Callable[[str], None]] = None) -> RigidDiagnosis:
    """Diagnose ``model`` against the rigid-axis recording ``rec``.

    Returns the contract (verdict, located windows of the starting model's force-balance
    residual, effects kept with their parameters and ci95, NRMSE before/after on the
    held-out blocks), the augmented model and the diagnostics (every trial, whiteness,
    cross-correlations, regimes, break-away, the linear parameters' re-estimate)."""
    say = log or (lambda s_: None)
    if not (block > 0):
        raise ValueError(f"block {block!r} must be > 0 s")
    dt = rec.dt
    ctrl = rec.controller
    v_max = ctrl.v_max if ctrl is not None else None
    rows = build_rows(rec, block, options)
    if rows.held_in.sum() < 20 or rows.held_out.sum() < 20:
        raise RA.AxisError(f"{bag}: too few moving rows in the held-in/held-out blocks "
                           f"({int(rows.held_in.sum())}/{int(rows.held_out.sum())}); use a "
                           "shorter --block or a longer recording")
    s0 = structure_of(model, dt)
    r_start = residual(rows, model)
    # noise level: from the decimated, not band-limited residual (near white at the row
    # rate), then through the band filter
    import types

    s_raw = structure_of(model, dt)
    r_raw = rows.y_raw() - s_raw.matrix(types.SimpleNamespace(cols=rows.raw)) @ theta_of(
        model, s_raw)
    k_var, tau_noise = band_noise(rows.row_dt)
    sigma_raw = noise_sigma(r_raw[rows.valid])
    sigma = sigma_raw * math.sqrt(k_var)
    located, regimes0 = localise(rows, np.where(rows.valid, r_start, 0.0), sigma, bag, v_max,
                                 tau_noise)
    located = sorted(located, key=lambda w: -w.score)[:MAX_LOCATED]
    say(f"relation noise {sigma:.4g} N; {len(located)} window(s) located")

    # the model's own linear parameters re-fitted on the held-in blocks (the base every
    # candidate is compared with: a candidate gets no credit for what re-fitting M, Fv does)
    th_base, _ = fit_structure(rows, s0, rows.held_in)
    m_base = model_of(s0, th_base, dt, model.static)
    refit = held_out_compare(r_start, residual(rows, m_base), rows.held_out, sigma)
    cur_s, cur_m = s0, m_base
    trials: List[Trial] = []
    kept: List[Trial] = []
    for rnd in range(max_effects):
        r_cur = residual(rows, cur_m)
        rt: List[Trial] = []
        for name in CANDIDATE_NAMES:
            if any(k.name == name for k in kept):
                continue
            c = _candidate(name, cur_s, rows)
            if c is None:
                continue
            s_new, search, p, why = c
            if search == "n/a":
                rt.append(Trial(name, rnd, cur_s, np.array([]), p, 0.0, -math.inf, 0.0, 1.0,
                                0.0, False, why))
                continue
            s_fit, th, _ = fit_with_search(rows, s_new, rows.held_in, search)
            m_new = model_of(s_fit, th, dt, cur_m.static)
            d, stat, gain, tau, share = held_out_compare(r_cur, residual(rows, m_new),
                                                         rows.held_out, sigma)
            note = ""
            if name == "saturation":
                umax = float(np.max(np.abs(rec.u)))
                note = f"recorded |u| <= {umax:.3g} V; fitted limit {s_fit.vlim:.4g} V"
            if name == "time_delay":
                note = f"best delay {s_fit.delay} period(s) of {dt:.3g} s"
            significant = S.passes(stat, gain, p, share)
            # the fit gate of the pendulum rig's diagnosis (report.GATE_GAIN), here on the
            # force balance's held-out one-step NRMSE: 1 - sqrt(1 - gain)
            material = 1.0 - math.sqrt(max(0.0, 1.0 - gain)) >= GATE_GAIN
            if significant and not material:
                note = (note + "; " if note else "") + (
                    f"significant but below the fit gate: force-balance NRMSE "
                    f"-{100 * (1.0 - math.sqrt(max(0.0, 1.0 - gain))):.1f} % "
                    f"(needs -{100 * GATE_GAIN:.0f} %)")
            tr = Trial(name, rnd, s_fit, th, p, d, stat, gain, tau, share,
                       significant and material, note)
            rt.append(tr)
            say(f"  round {rnd} {name:22s} stat {stat:10.1f} gain {gain:8.4f} "
                f"share {share:6.3f} tau {tau:5.2f} p {p} {'PASS' if tr.passed else ''}")
        trials += rt
        ok = [t for t in rt if t.passed]
        if not ok:
            break
        best = max(ok, key=lambda t: t.stat - S.STAT_PER_PARAM * t.n_params)
        kept.append(best)
        cur_s = best.structure
        cur_m = model_of(cur_s, best.theta, dt, cur_m.static)
        say(f"  kept {best.name}")

    if not kept:
        # nothing passed: the model stands as given (the held-in re-fit of its own linear
        # parameters is reported in the diagnostics, not adopted)
        cur_s, cur_m = s0, model
    # break-away, with the final offset and Coulomb friction
    brk = breakaway(rec, cur_m.offset, 0.5 * (cur_m.Fc + cur_m.fc_neg), seed) \
        if cur_s.coulomb else None
    if kept and brk is not None and brk.get("value") is not None:
        cur_m = replace(cur_m, static=brk["value"])

    # leftover structure of the final model on the held-out blocks
    r_end = residual(rows, cur_m)
    e = r_end[rows.held_out] / sigma
    n_out = e.size
    ms = float(e @ e) / max(n_out, 1)
    tau_end = _tau(r_end / sigma, rows.held_out)
    excess = ms - 1.0
    z_end = excess * math.sqrt(n_out / (2.0 * max(tau_end, 1.0)))
    left_located, regimes_end = localise(rows, np.where(rows.valid, r_end, 0.0), sigma, bag,
                                         v_max, tau_noise)
    unexplained = z_end >= S.UNEXPLAINED_Z and excess >= S.UNEXPLAINED_EXCESS

    # effects with ci95
    block_rows = max(1, int(round(block / rows.row_dt)))
    effects: List[Dict[str, Any]] = []
    names_final = cur_s.names()
    search_final = None
    if cur_s.delay and not s0.delay:
        search_final = "delay"
    elif cur_s.vlim is not None and s0.vlim is None:
        search_final = "vlim"
    ci_lin, ci_nl = _bootstrap_ci(rows, cur_s, rows.held_in, search_final, block_rows, seed)
    ci = {n: (float(ci_lin[0, i]), float(ci_lin[1, i])) for i, n in enumerate(names_final)}
    th_final = dict(zip(names_final, theta_of(cur_m, cur_s)))
    for k in kept:
        effects.append({"name": k.name, "where": WHERE[k.name],
                        "parameters": _contract_params(k.name, cur_m, cur_s, ci, ci_nl, brk,
                                                       dt),
                        "evidence": _evidence(k, regimes0, located)})
    if unexplained:
        top = sorted(regimes_end.items(), key=lambda kv: -kv[1])[:3]
        effects.append({"name": "unexplained", "where": SUBSYSTEM, "parameters": {},
                        "evidence": (f"force-balance residual after the kept effects "
                                     f"{math.sqrt(ms) * sigma:.3g} N rms on the held-out "
                                     f"blocks against noise {sigma:.3g} N (excess "
                                     f"{excess:.2f}, z {z_end:.0f}, tau {tau_end:.1f} rows); "
                                     "excess energy by regime: " + ", ".join(
                                         f"{r_} {v_:.0%}" for r_, v_ in top)
                                     + "; no candidate explains it")})
    verdict = "mismatch" if (kept or unexplained) else "consistent"

    # fit before/after on the held-out blocks
    fit_out: Dict[str, Any] = {"before": {}, "after": {}, "held_out": True}
    rel_before = R.nrmse(rows.y(s0.delay, s0.vlim), rows.y(s0.delay, s0.vlim) - r_start,
                         rows.held_out)
    ye = rows.y(cur_s.delay, cur_s.vlim)
    rel_after = R.nrmse(ye, ye - r_end, rows.held_out)
    traces: Dict[str, Any] = {}
    if simulate_fit and ctrl is not None and rec.q_ref is not None:
        q0, v0 = RA.initial_state(rec, options)
        h_in_full, h_out_full = R.block_masks(rec.t, float(rows.t[0]), block)
        sims = {}
        for key, mm in (("before", model), ("after", cur_m)):
            sims[key] = simulate_model(mm, ctrl, rec.q_ref, q0, v0, rec.quantum)
            fit_out[key] = closed_loop_nrmse(rec, sims[key], h_out_full, options)
        traces = {"sims": sims, "held_out_full": h_out_full}
    elif simulate_fit:
        fit_out["note"] = ("no closed-loop re-simulation: " + (
            "no cascaded_p_pv controller in the description" if ctrl is None
            else "no position_command"))
    fit_out["before"]["drive_force_relation"] = rel_before
    fit_out["after"]["drive_force_relation"] = rel_after

    diagnostics = {
        "relation": {"subsystem": SUBSYSTEM, "rows": int(rows.t.size),
                     "rows_in_relation": int(rows.valid.sum()), "row_dt_s": rows.row_dt,
                     "v_min_m_per_s": float(np.min(np.abs(rows.v[rows.valid]))),
                     "noise_sigma_N": sigma, "noise_sigma_unbanded_N": sigma_raw,
                     "band_hz": RELATION_BAND_HZ, "noise_tau_rows": tau_noise,
                     "block_s": block,
                     "held_in_rows": int(rows.held_in.sum()),
                     "held_out_rows": int(rows.held_out.sum())},
        "model_before": model_to_mapping(model),
        "model_after": model_to_mapping(cur_m),
        "linear_refit": {"params": dict(zip(s0.names(), (float(x) for x in th_base))),
                         "held_out_stat": refit[1], "held_out_gain": refit[2],
                         "note": "the starting model's own linear parameters re-fitted on "
                                 "the held-in blocks; candidates are compared with this"},
        "final_linear_params": {k: {"value": float(v), "ci95": list(ci[k])}
                                for k, v in th_final.items()},
        "trials": [t.summary() for t in trials],
        "thresholds": {"STAT_PER_PARAM": S.STAT_PER_PARAM, "STAT_MIN": S.STAT_MIN,
                       "GAIN_MIN": S.GAIN_MIN, "EXCESS_SHARE_MIN": S.EXCESS_SHARE_MIN,
                       "UNEXPLAINED_Z": S.UNEXPLAINED_Z,
                       "UNEXPLAINED_EXCESS": S.UNEXPLAINED_EXCESS},
        "regimes_before": regimes0, "regimes_after": regimes_end,
        "leftover": {"z": z_end, "excess": excess, "tau_rows": tau_end,
                     "rms_N": math.sqrt(ms) * sigma,
                     "located": [w.contract() for w in sorted(
                         left_located, key=lambda w: -w.score)[:MAX_LOCATED]]},
        "whiteness": {"before": R.whiteness(r_start[rows.valid], 1, 50),
                      "after": R.whiteness(r_end[rows.valid], 1, 50)},
        "cross_correlation": {
            k: {"before": R.cross_correlation(r_start[rows.valid], rows.cols[c][rows.valid],
                                              rows.row_dt, 0.1),
                "after": R.cross_correlation(r_end[rows.valid], rows.cols[c][rows.valid],
                                             rows.row_dt, 0.1)}
            for k, c in (("velocity", "dq"), ("sign_velocity", "sgn"),
                         ("acceleration", "ddq"))},
        "position_dependence": _position_dependence(rows, r_end),
        "breakaway": brk,
    }
    if ctrl is not None and rec.u is not None and rec.q_ref is not None:
        u_law = ctrl.output(rec.q_ref, rec.q)
        diagnostics["controller_check"] = {
            "rms_V": float(np.sqrt(np.mean((u_law - rec.u) ** 2))),
            "std_u_V": float(np.std(rec.u)),
            "max_abs_u_V": float(np.max(np.abs(rec.u))), "v_max_V": ctrl.v_max,
            "note": "documented controller law on the recorded q_ref, q against the recorded u"}
    return RigidDiagnosis(verdict, located, effects, fit_out, model, cur_m, diagnostics,
                          traces)


def _position_dependence(rows: Rows, r: np.ndarray, bins: int = 25) -> Dict[str, Any]:
    """Mean residual per position bin and direction: a force that depends on where the load
    is (screw or guide defects, cable drag) shows as the same pattern in both directions."""
    ok = rows.valid
    x = rows.x[ok]
    if x.size < 10 * bins or np.ptp(x) <= 0:
        return {}
    edges = np.linspace(x.min(), x.max(), bins + 1)
    out = {}
    for lab, sel in (("positive", rows.v[ok] > 0), ("negative", rows.v[ok] < 0)):
        k = np.clip(np.digitize(x[sel], edges) - 1, 0, bins - 1)
        rr = r[ok][sel]
        out[lab] = [float(rr[k == i].mean()) if np.any(k == i) else None
                    for i in range(bins)]
    pos = np.array([np.nan if v is None else v for v in out["positive"]])
    neg = np.array([np.nan if v is None else v for v in out["negative"]])
    g = np.isfinite(pos) & np.isfinite(neg)
    corr = float(np.corrcoef(pos[g], neg[g])[0, 1]) if g.sum() > 3 else math.nan
    return {"bin_edges_m": edges.tolist(), "mean_residual_N": out,
            "spread_N": float(np.nanstd(np.r_[pos, neg])),
            "pos_neg_correlation": corr}


def _ci(ci: Mapping[str, Tuple[float, float]], key: str) -> Optional[List[float]]:
    return list(ci[key]) if key in ci else None


def _contract_params(name: str, m: RigidModel, s: Structure,
                     ci: Mapping[str, Tuple[float, float]], ci_nl: Optional[np.ndarray],
                     brk: Optional[Dict[str, Any]], dt: float) -> Dict[str, Dict[str, Any]]:
    def p(value, unit, c):
        return {"value": None if value is None else float(value), "unit": unit,
                "ci95": None if c is None else [float(c[0]), float(c[1])]}

    if name == "coulomb_friction":
        if s.coulomb_asym:
            val = 0.5 * (m.Fc + m.fc_neg)
            c = None
            if "Fc" in ci and "Fc_neg" in ci:
                c = [0.5 * (ci["Fc"][0] + ci["Fc_neg"][0]), 0.5 * (ci["Fc"][1] + ci["Fc_neg"][1])]
        else:
            val, c = m.Fc, _ci(ci, "Fc")
        st = brk.get("value") if brk else None
        return {"coulomb_N": p(val, "N", c),
                "static_N": p(st, "N", brk.get("ci95") if brk and st is not None else None)}
    if name == "asymmetric_friction":
        out = {"viscous_pos_Ns_per_m": p(m.Fv, "N s/m", _ci(ci, "Fv")),
               "viscous_neg_Ns_per_m": p(m.fv_neg, "N s/m", _ci(ci, "Fv_neg"))}
        # Coulomb part: symmetric unless the model file had Fc_neg (see _candidate: its
        # asymmetry is the force offset on a moving axis)
        out["coulomb_pos_N"] = p(m.Fc, "N", _ci(ci, "Fc"))
        out["coulomb_neg_N"] = p(m.fc_neg, "N", _ci(ci, "Fc_neg" if s.coulomb_asym else "Fc"))
        return out
    if name == "force_offset":
        return {"offset_N": p(m.offset, "N", _ci(ci, "offset"))}
    if name == "time_delay":
        c = None if ci_nl is None else [ci_nl[0] * dt, ci_nl[1] * dt]
        return {"delay_s": p(m.delay_s, "s", c)}
    if name == "saturation":
        return {"voltage_limit_V": p(m.voltage_limit, "V", ci_nl)}
    return {}


def _evidence(t: Trial, regimes: Mapping[str, float], located: Sequence[R.Located]) -> str:
    top = sorted(regimes.items(), key=lambda kv: -kv[1])[:3]
    return (f"held-out dSSE statistic {t.stat:.1f} (threshold "
            f"{S.STAT_PER_PARAM * t.n_params + S.STAT_MIN:.0f} for {t.n_params} parameter(s)), "
            f"explains {t.gain:.1%} of the held-out residual energy ({t.share:.0%} of the "
            f"excess over noise), round {t.round}; starting model's excess residual by "
            "regime: " + ", ".join(f"{r_} {v_:.0%}" for r_, v_ in top)
            + (f"; {t.note}" if t.note else ""))


# ------------------------------------------------------------------------------------------
# plot
# ------------------------------------------------------------------------------------------

def plot_png(diag: RigidDiagnosis, rec: RA.AxisRecording, title: str = "") -> bytes:
    """Before/after figure (PNG bytes; the caller writes it): drive force measured and
    re-simulated, tracking error, and the force-balance residual, held-out blocks shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sims = diag.traces.get("sims", {})
    t = rec.t
    fig, ax = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    hout = diag.traces.get("held_out_full")
    if hout is not None:
        for a, b in _segments(hout):
            for x in ax:
                x.axvspan(t[a], t[b - 1], color="0.92", lw=0)
    ax[0].plot(t, rec.force, "k", lw=0.6, label="measured")
    if rec.q_ref is not None:
        ax[1].plot(t, 1e6 * (rec.q_ref - rec.q), "k", lw=0.6, label="measured")
    for key, col in (("before", "tab:red"), ("after", "tab:blue")):
        if key in sims:
            fb = diag.fit[key]
            ax[0].plot(t, sims[key].force, color=col, lw=0.5,
                       label=f"{key}: NRMSE {fb.get('drive_force', float('nan')):.3g}")
            ax[1].plot(t, 1e6 * (rec.q_ref - sims[key].q), color=col, lw=0.5,
                       label=f"{key}: NRMSE {fb.get('tracking_error', float('nan')):.3g}")
    rows = build_rows(rec, diag.diagnostics["relation"]["block_s"])
    for key, mm, col in (("before", diag.model_before, "tab:red"),
                         ("after", diag.model_after, "tab:blue")):
        r = np.where(rows.valid, residual(rows, mm), np.nan)
        ax[2].plot(rows.t, r, color=col, lw=0.7,
                   label=f"{key}: relation NRMSE "
                         f"{diag.fit[key].get('drive_force_relation', float('nan')):.3g}")
    ax[0].set_ylabel("drive force [N]")
    ax[1].set_ylabel("tracking error\nq_ref − q [µm]")
    ax[2].set_ylabel("force-balance\nresidual [N]")
    ax[2].set_xlabel("t [s] (grey: held-out blocks)")
    for x in ax:
        x.legend(loc="upper right", fontsize=8)
    names = ", ".join(e["name"] for e in diag.effects) or "none"
    fig.suptitle(title or f"rigid-axis diagnosis: {diag.verdict}; effects: {names}")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
