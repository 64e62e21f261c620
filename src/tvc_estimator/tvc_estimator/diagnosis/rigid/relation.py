"""The rigid axis's relation: the force balance's equation error on decimated rows.

Computed as :func:`~tvc_estimator.model.rigid_axis.idim_ls` does: the position through a
4th-order Butterworth ``filtfilt`` (100 Hz), central differences for ``dq`` and ``ddq``, edge
samples dropped, every regressor column and the force decimated in parallel
(``scipy.signal.decimate``, factor 10: 100 Hz rows), then band-limited to RELATION_BAND_HZ
(:class:`Rows`). Rows slower than ``V_MIN_FRACTION`` of the 99th-percentile speed are left
out. A :class:`Structure` says which linear terms (and which delay, voltage limit) a model
has; its parameters are fitted by least squares on any mask of rows
(:func:`fit_structure`, :func:`fit_with_search` with the nonlinear value).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np
from scipy import signal
from scipy.optimize import minimize_scalar

from tvc_estimator.diagnosis.resimulate import block_masks
from tvc_estimator.diagnosis.rigid.model import RigidModel
from tvc_estimator.model import rigid_axis as RA

#: The subsystem and signal of the rigid axis's one relation (contract names).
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
#: Actuation-delay grid: whole control periods 1..DELAY_MAX.
DELAY_MAX = 30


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
    #: the decimated columns before the band filter (for the noise level)
    raw: Optional[Dict[str, np.ndarray]] = None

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
            self.y_cache[key] = band(decimate_column(f, self.options) * self.valid,
                                     self.row_dt)
        return self.y_cache[key]

    def y_raw(self) -> np.ndarray:
        """The decimated force, not band-limited (for the noise level)."""
        f = np.asarray(self.rec.force, float)
        return decimate_column(0.5 * (f + np.r_[f[0], f[:-1]]), self.options)


def decimate_column(a: np.ndarray, opt: RA.IdimOptions) -> np.ndarray:
    """A full-rate column with the edge samples dropped and decimated, as IDIM-LS does."""
    a = np.asarray(a, float)
    a = a[opt.edge:a.size - opt.edge] if opt.edge else a
    return signal.decimate(a, opt.decimate) if opt.decimate > 1 else a


def band(a: np.ndarray, row_dt: float) -> np.ndarray:
    """Zero-phase 4th-order Butterworth low-pass to RELATION_BAND_HZ (a linear filter, so the
    relation stays linear in the parameters)."""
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
    h = band(x, row_dt)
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
    raw = {k: decimate_column(v, options) for k, v in full.items()}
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
    cols = {k: band(v * valid, row_dt) for k, v in raw.items()}
    h_in, h_out = block_masks(t, float(t[0]), block)
    u = decimate_column(rec.u, options) if rec.u is not None else None
    rows = Rows(t=t, cols=cols, valid=valid, held_in=h_in & valid, held_out=h_out & valid,
                row_dt=row_dt, rec=rec, options=options, x=x, v=raw["dq"], u=u, raw=raw)
    return rows


# ------------------------------------------------------------------------------------------
# structure: which linear terms, which nonlinear values
# ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Structure:
    """Which terms a rigid-axis model has: its linear parameters' names (:meth:`names`), their
    regressor columns (:meth:`matrix`), and the delay and voltage limit of its drive force."""

    coulomb: bool = False
    asymmetric: bool = False         # Fv+ != Fv-
    coulomb_asym: bool = False       # Fc+ != Fc- (only from a model file; see _candidate)
    offset: bool = False
    delay: int = 0                   # control periods
    vlim: Optional[float] = None     # V

    def names(self) -> Tuple[str, ...]:
        """The linear parameters' names, in the order of the regressor columns
        (:meth:`columns`)."""
        n = ["M"]
        n += ["Fv", "Fv_neg"] if self.asymmetric else ["Fv"]
        if self.coulomb:
            n += ["Fc", "Fc_neg"] if self.coulomb_asym else ["Fc"]
        if self.offset:
            n.append("offset")
        return tuple(n)

    def matrix(self, rows: Rows) -> np.ndarray:
        """The regressor matrix of the linear parameters on ``rows`` (band-limited)."""
        return self.columns(rows.cols)

    def columns(self, c: Dict[str, np.ndarray]) -> np.ndarray:
        """The regressor matrix from the columns ``c`` (:attr:`Rows.cols` or :attr:`Rows.raw`)."""
        m = [c["ddq"]]
        m += [c["dqp"], c["dqn"]] if self.asymmetric else [c["dq"]]
        if self.coulomb:
            m += [c["pos"], c["neg"]] if self.coulomb_asym else [c["sgn"]]
        if self.offset:
            m.append(c["one"])
        return np.column_stack(m)


def structure_of(m: RigidModel, dt: float) -> Structure:
    """The structure of model ``m`` (its delay in periods of ``dt``)."""
    return Structure(coulomb=bool(m.Fc or (m.Fc_neg or 0.0)), asymmetric=m.Fv_neg is not None,
                     coulomb_asym=m.Fc_neg is not None, offset=bool(m.offset),
                     delay=int(round(m.delay_s / dt)),
                     vlim=m.voltage_limit)


def theta_of(m: RigidModel, s: Structure) -> np.ndarray:
    """``m``'s linear parameters in the order of ``s.names()``."""
    v = {"M": m.M, "Fv": m.Fv, "Fv_neg": m.fv_neg, "Fc": m.Fc, "Fc_neg": m.fc_neg,
         "offset": m.offset}
    return np.array([v[k] for k in s.names()], float)


def model_of(s: Structure, theta: Sequence[float], dt: float,
             static: Optional[float] = None) -> RigidModel:
    """The model of structure ``s`` with linear parameters ``theta``."""
    v = dict(zip(s.names(), (float(x) for x in theta)))
    return RigidModel(M=v["M"], Fv=v["Fv"], Fc=v.get("Fc", 0.0), offset=v.get("offset", 0.0),
                      Fv_neg=v.get("Fv_neg"), Fc_neg=v.get("Fc_neg"), static=static,
                      delay_s=s.delay * dt, voltage_limit=s.vlim)


# ------------------------------------------------------------------------------------------
# residual and least squares
# ------------------------------------------------------------------------------------------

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
        umax = float(np.max(np.abs(rows.rec.u)))
        res = minimize_scalar(lambda v: fit_structure(rows, replace(s, vlim=v), mask)[1],
                              bounds=(0.3 * umax, umax), method="bounded",
                              options={"xatol": 1e-3 * umax})
        sv = replace(s, vlim=float(res.x))
        th, sse = fit_structure(rows, sv, mask)
        return sv, th, sse
    raise ValueError(search)
