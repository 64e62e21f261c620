"""Fitting candidate effects on held-in blocks, with uncertainties.

The fit works on the subsystem relations (:mod:`.relations`, evaluated through the
fitting context :mod:`.context`), not on closed-loop
re-simulations: a relation is evaluated in milliseconds (vectorised numpy; the gear-backlash
motor model and the controller re-run are short Python loops), so a candidate with its
re-estimated linear parameters is fitted by bounded least squares in well under a second.
Each relation's residual is divided by its expected noise rms, so relations of different
units combine and a correct model leaves unit-variance residuals.

Uncertainty (ci95)
------------------
* continuous parameters: Gauss-Newton covariance ``s^2 (J^T J)^-1`` at the optimum, with
  ``s^2`` the residual variance and inflated by the residual's integrated autocorrelation
  time (coloured residuals carry fewer independent samples); log-scaled parameters get the
  interval in log space (asymmetric);
* whole-period delays and backlash widths: profile of the held-in cost over the parameter,
  the set where it rises by less than ``3.84 s^2 tau``;
* break-away friction: spread over the break-away events (Student t).

Contract parameters that are functions of fit-space ones get their interval by the delta
method.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy.optimize import least_squares, minimize_scalar
from scipy.signal import lfilter
from scipy.stats import t as student

from tvc_estimator.diagnosis.context import Context
from tvc_estimator.diagnosis.fit_space import active_params, apply_params, from_u, to_u, u_scale
from tvc_estimator.diagnosis.intervals import interval, width_systematic, with_systematic
from tvc_estimator.diagnosis.library import DELAY_FIELDS, Candidate, Param, contract_parameters
from tvc_estimator.diagnosis.relations.electrics import electrics_prediction
from tvc_estimator.diagnosis.relations.mechanics import mechanics_terms
from tvc_estimator.diagnosis.relations.pendulum import (
    PENDULUM_BAND,
    pendulum_noise_variance,
    pendulum_terms,
)
from tvc_estimator.diagnosis.relations.transmission import true_load_force
from tvc_estimator.diagnosis.resimulate import rig_plant
from tvc_estimator.diagnosis.signal_tools import integrated_time, lowpass, moving_average


@dataclass
class FitResult:
    """A joint fit: the candidates, their fit-space parameters and values with covariance
    and ci95, the fitted model, the held-in cost, and extras (break-away, subsystems)."""

    candidates: List[Candidate]
    params: List[Param]
    x: np.ndarray                       # fit-space values (integers in periods)
    cov: Optional[np.ndarray]           # covariance of x (None: not available)
    ci: List[Optional[Tuple[float, float]]]   # per fit-space param, in its field's units
    plant: Any
    ctrl: Any
    cost_in: float                      # held-in sum of squares (normalised)
    n_in: int
    tau: float
    extra: Dict[str, Any] = field(default_factory=dict)

    def value(self, field_name: str) -> Optional[float]:
        """The fitted fit-space value of the parameter on field ``field_name``; None if it was
        not fitted."""
        for p, v in zip(self.params, self.x):
            if p.field == field_name:
                return float(v)
        return None


def breakaway_force(ctx: Context, plant, min_stuck: int = 8
                    ) -> Tuple[Optional[float], Optional[Tuple[float, float]], int]:
    """Break-away (static) friction from the held-in stick-to-slide events (Student-t ci).

    At the instant a stuck actuator breaks away, the net force on it (motor force minus
    load) equals the break-away force. The measured current is no good for this instant:
    the current loop turns the sensor's noise into a real current ripple, whose peaks break
    the stick early, and the measurement noise hides them. The motor current predicted from
    the recorded voltage command (the electrics relation) carries the ripple and not the
    sensor noise; the load force is smoothed over 2 ms (it changes slowly while stuck)."""
    offset = ctx.current_offset(plant)
    values = []
    for i, pr in enumerate(ctx.preps):
        if pr.V is None:
            continue
        p = rig_plant(plant, pr.inputs.rig)
        mt = mechanics_terms(pr, p, offset)
        if mt is None:
            continue
        m_in, _ = ctx.masks(i, mt.t)
        I_true = electrics_prediction(pr, p, offset)
        Ft = true_load_force(pr, p) if (pr.Ft is not None and pr.attached) else \
            np.zeros(pr.n)
        Ft = moving_average(Ft, 9)
        net = p.k_t / p.N * I_true - Ft
        stuck = mt.stuck
        edges = np.flatnonzero(np.diff(stuck.astype(int)) == -1)   # last stuck interval
        for e in edges:
            if e < pr.skip or e + 2 >= pr.n or not m_in[e]:
                continue
            if not stuck[max(0, e - min_stuck + 1):e + 1].all():
                continue
            values.append(abs(float(net[e + 1])))
    if len(values) < 2:
        return None, None, len(values)
    v = np.asarray(values)
    m = float(np.mean(v))
    s = float(np.std(v, ddof=1)) / math.sqrt(len(v))
    q = float(student.ppf(0.975, len(v) - 1))
    return m, (m - q * s, m + q * s), len(v)


# ------------------------------------------------------------------------------------------
# the joint fit
# ------------------------------------------------------------------------------------------

def fit(ctx: Context, plant, ctrl, cands: Sequence[Candidate],
        start: Optional[Dict[str, float]] = None, subsystems: Optional[Sequence[str]] = None
        ) -> FitResult:
    """Fit ``cands`` jointly (with their linked linear parameters) on the held-in blocks of
    their relations, starting from ``plant``/``ctrl`` (and ``start`` field values).

    Steps: start values (:func:`_start_values`, the current-command clamp read from the
    recording), the break-away friction from the stick-to-slide events
    (:func:`breakaway_force`), a grid over the whole-period and width parameters
    (:func:`_grid_search`) and over the mode's and the voltage limit's, bounded least
    squares of the rest with the Jacobian's covariance (:func:`_refine`), and the ci95 of
    every parameter (:func:`_intervals`)."""
    cands = list(cands)
    params = active_params(cands, plant)
    subs = list(subsystems) if subsystems else sorted({s for c in cands for s in c.relations})
    subs = [s for s in subs if s in ctx.available]
    T = ctx.period
    names = {c.name for c in cands}
    x0 = _start_values(ctx, plant, ctrl, cands, params, start)
    if "coulomb_friction" in names:
        fs, fs_ci, n_ev = breakaway_force(ctx, plant)
        extra_info = {"static": fs, "static_ci": fs_ci, "breakaway_events": n_ev}
    else:
        extra_info = {}
    obj = _Objective(ctx, plant, ctrl, cands, params, subs, extra_info)
    x, profile, fixed_mask = _grid_search(obj, np.array(x0, dtype=float))
    if "unmodeled_mode" in names:
        x = _mode_grid(ctx, plant, ctrl, cands, params, x, subs, T, {})
    if "saturation" in names and any(c.variant == "voltage" for c in cands):
        x = _voltage_grid(ctx, plant, ctrl, cands, params, x, subs, T)
    free = [j for j in range(len(params)) if not fixed_mask[j]]
    if "saturation" in names and any(c.variant == "current" for c in cands):
        free = [j for j in free if params[j].field != "current_limit"]
    cov = _refine(obj, x, free) if free else None
    p_fit, c_fit = obj.model(x)
    vec = ctx.vector(p_fit, c_fit, subs, "in")
    cost = float(vec @ vec)
    n_in = len(vec)
    dof = max(1, n_in - len(params))
    s2 = cost / dof
    tau = integrated_time(vec) if n_in else 1.0
    ci = _intervals(ctx, params, x, cov, profile, s2 * tau, T)
    out = FitResult(cands, params, x, cov, ci, p_fit, c_fit, cost, n_in, tau,
                    extra=dict(extra_info))
    out.extra["subsystems"] = subs
    return out


def _start_values(ctx: Context, plant, ctrl, cands: Sequence[Candidate],
                  params: Sequence[Param], start: Optional[Dict[str, float]]) -> List[float]:
    """Fit-space start values: the model's (or ``start``'s) inside the bounds, else the
    bounds' geometric mean (log) or the bound nearest 0; the current-command clamp from the
    recorded command's plateaus."""
    T = ctx.period
    x0 = []
    for p in params:
        cur = getattr(plant if p.on == "plant" else ctrl, p.field)
        if start and p.field in start:
            cur = start[p.field]
        if p.kind == "integer":
            cur = cur / T if cur and cur < 1 else cur
        if not (isinstance(cur, (int, float)) and math.isfinite(cur) and p.lo <= cur <= p.hi):
            cur = {"log": math.sqrt(p.lo * p.hi)}.get(p.kind, max(p.lo, min(p.hi, 0.0)))
        x0.append(float(cur))
    if any(c.name == "saturation" for c in cands) and any(c.variant == "current" for c in cands):
        lim = current_limit_estimate(ctx, ctrl)
        if lim is not None:
            for j, p in enumerate(params):
                if p.field == "current_limit":
                    x0[j] = lim
    return x0


class _Objective:
    """The held-in cost of a joint fit: the model at fit-space values ``x``
    (:meth:`model`; with the break-away friction found, if any) and its noise-normalised
    held-in residual vector (:meth:`cost_vec`).

    A mode shapes the noise it passes: the cost is then the sum of squares less the noise
    energy the mode adds (:meth:`Context.noise_correction`), carried by one pseudo-residual
    ``sqrt(PSEUDO_TOP - correction)``.
    """

    PSEUDO_TOP = 1e8

    def __init__(self, ctx: Context, plant, ctrl, cands: Sequence[Candidate],
                 params: Sequence[Param], subs: Sequence[str], extra_info: Dict[str, Any]):
        self.ctx, self.plant, self.ctrl = ctx, plant, ctrl
        self.cands, self.params, self.subs = cands, params, subs
        self.extra_info = extra_info
        self.names = {c.name for c in cands}
        self.pseudo = "unmodeled_mode" in self.names and "pendulum" in subs

    def model(self, x):
        ex: Dict[str, Any] = {}
        if "coulomb_friction" in self.names and self.extra_info.get("static") is not None:
            ex["static_friction"] = float(self.extra_info["static"])
        return apply_params(self.plant, self.ctrl, self.cands, self.params, x,
                            self.ctx.period, ex)

    def cost_vec(self, x) -> Optional[np.ndarray]:
        """The residual vector at ``x``; None where the model is invalid."""
        try:
            p_, c_ = self.model(x)
        except ValueError:
            return None
        v = self.ctx.vector(p_, c_, self.subs, "in")
        if self.pseudo:
            corr = self.ctx.noise_correction(p_, self.subs, "in")
            v = np.r_[v, math.sqrt(max(self.PSEUDO_TOP - corr, 0.0))]
        return v

    def cost_at(self, x: np.ndarray, j: int, v: float) -> Optional[float]:
        """The held-in sum of squares with parameter ``j`` at ``v`` (the rest at ``x``)."""
        xx = x.copy()
        xx[j] = v
        vec = self.cost_vec(xx)
        return None if vec is None else float(vec @ vec)


def _grid_search(obj: _Objective, x: np.ndarray
                 ) -> Tuple[np.ndarray, Dict[int, List[Tuple[float, float]]], np.ndarray]:
    """Integer parameters and non-smooth ones (the widths) on a grid, one after the other:
    ``(x, profile per parameter, mask of the parameters fixed by their grid)``."""
    params = obj.params
    grid_idx = [j for j, p in enumerate(params) if p.kind == "integer" or (
        p.kind == "log" and p.field in ("gear_backlash", "mount_backlash"))]
    profile: Dict[int, List[Tuple[float, float]]] = {}
    fixed_mask = np.zeros(len(params), dtype=bool)
    for j in grid_idx:
        rows, best = _grid_param(obj, x, j)
        if not rows:
            continue
        x[j] = best
        profile[j] = sorted(rows)
        fixed_mask[j] = True
    return x, profile, fixed_mask


def _grid_param(obj: _Objective, x: np.ndarray, j: int
                ) -> Tuple[List[Tuple[float, float]], float]:
    """The cost profile ``[(value, cost)]`` of parameter ``j`` (the rest at ``x``) and its
    best value: integers coarse (roughly log-spaced), then every integer around the best;
    widths on a log grid, a golden-section refinement between the best point's neighbours,
    and a fine profile around the optimum (for the interval, not for the best value)."""
    p = obj.params[j]
    if p.kind == "integer":
        # coarse (roughly log-spaced) first, then every integer around the best
        coarse = sorted({int(round(v)) for v in np.exp(np.linspace(
            math.log(max(p.lo, 1)), math.log(p.hi), 12))} | {int(p.lo)})
        values = np.array(coarse, dtype=float)
    else:
        values = np.exp(np.linspace(math.log(p.lo), math.log(p.hi), 25))
    rows = []
    for v in values:
        c = obj.cost_at(x, j, float(v))
        if c is not None:
            rows.append((float(v), c))
    if not rows:
        return rows, math.nan
    best = min(rows, key=lambda r: r[1])
    if p.kind == "integer":
        done = {v for v, _ in rows}
        k0 = int(best[0])
        for v in range(max(int(p.lo), k0 - 4), min(int(p.hi), k0 + 4) + 1):
            if float(v) not in done:
                c = obj.cost_at(x, j, float(v))
                if c is not None:
                    rows.append((float(v), c))
        best = min(rows, key=lambda r: r[1])
        return rows, best[0]
    # golden-section refinement in log width between the best point's neighbours
    k = [v for v, _ in rows].index(best[0])
    lo_v = rows[max(0, k - 1)][0]
    hi_v = rows[min(len(rows) - 1, k + 1)][0]
    if hi_v > lo_v:
        res = minimize_scalar(lambda u: obj.cost_at(x, j, math.exp(u)) or 1e300,
                              bounds=(math.log(lo_v), math.log(hi_v)),
                              method="bounded", options={"xatol": 2e-3, "maxiter": 16})
        v = math.exp(float(res.x))
        c = obj.cost_at(x, j, v)
        if c is not None:
            rows.append((v, c))
            if c < best[1]:
                best = (v, c)
    # a fine profile around the optimum for the interval
    for f_ in (0.9, 0.95, 0.98, 1.02, 1.05, 1.1):
        c = obj.cost_at(x, j, best[0] * f_)
        if c is not None:
            rows.append((best[0] * f_, c))
    return rows, best[0]


def _refine(obj: _Objective, x: np.ndarray, free: Sequence[int]) -> Optional[np.ndarray]:
    """Bounded least squares of the ``free`` parameters from ``x`` (updated in place; log
    parameters in log space, the others scaled by their magnitude); returns the covariance
    of all fit-space parameters (NaN outside ``free``; None when not available)."""
    params = obj.params
    u0 = np.array([to_u(params[j], x[j]) for j in free])
    scale = np.array([u_scale(params[j], x[j]) for j in free])
    lo = np.array([to_u(params[j], params[j].lo) for j in free])
    hi = np.array([to_u(params[j], params[j].hi) for j in free])
    u0 = np.clip(u0, lo, hi)
    n0 = len(obj.cost_vec(x))

    def fun(z):
        xx = x.copy()
        for k, j in enumerate(free):
            xx[j] = from_u(params[j], z[k] * scale[k] if params[j].kind != "log"
                           else z[k])
        v = obj.cost_vec(xx)
        if v is None or len(v) != n0:
            return np.full(n0, 1e6)
        return v

    z0 = np.array([u0[k] / scale[k] if params[free[k]].kind != "log" else u0[k]
                   for k in range(len(free))])
    zlo = np.array([lo[k] / scale[k] if params[free[k]].kind != "log" else lo[k]
                    for k in range(len(free))])
    zhi = np.array([hi[k] / scale[k] if params[free[k]].kind != "log" else hi[k]
                    for k in range(len(free))])
    diff_step = [1e-3 if params[j].kind == "log" else 1e-4 for j in free]
    try:
        # the pseudo-residual's constant inflates the cost ~1e8: a relative ftol must be
        # that much smaller to stop on the same change of the sum of squares
        res = least_squares(fun, z0, bounds=(zlo, zhi), x_scale="jac", diff_step=diff_step,
                            max_nfev=60 * (len(free) + 1), method="trf",
                            ftol=1e-8 * (1e-4 if obj.pseudo else 1.0))
        z = res.x
        J = res.jac
    except (ValueError, np.linalg.LinAlgError):
        z, J = z0, None
    for k, j in enumerate(free):
        x[j] = from_u(params[j], z[k] * scale[k] if params[j].kind != "log" else z[k])
    if J is None:
        return None
    return _covariance(obj, fun, z, zlo, zhi, free, scale)


def _covariance(obj: _Objective, fun, z: np.ndarray, zlo: np.ndarray, zhi: np.ndarray,
                free: Sequence[int], scale: np.ndarray) -> Optional[np.ndarray]:
    """Gauss-Newton covariance ``s^2 tau (J^T J)^-1`` at the optimum ``z`` of :func:`_refine`
    (``fun`` its residual in scaled space), mapped back to fit space."""
    params = obj.params
    r_final = fun(z)
    if obj.pseudo:
        r_final = r_final[:-1]
    # the held-in cost is piecewise smooth (stick masks, clip limits switch samples):
    # a Jacobian over finite, not infinitesimal, steps
    Jc = np.empty((len(r_final), len(free)))
    for kk, j in enumerate(free):
        hstep = 0.01 if params[j].kind == "log" else 0.01 * max(abs(z[kk]), 1e-3)
        zp, zm = z.copy(), z.copy()
        zp[kk] += hstep
        zm[kk] -= hstep
        zp = np.minimum(zp, zhi)
        zm = np.maximum(zm, zlo)
        span = zp[kk] - zm[kk]
        Jc[:, kk] = ((fun(zp) - fun(zm))[:len(r_final)] / span if span > 0
                     else 0.0)
    J = Jc
    dof = max(1, len(r_final) - len(free))
    s2 = float(r_final @ r_final) / dof
    tau = integrated_time(r_final)
    try:
        cz = np.linalg.pinv(J.T @ J) * s2 * tau
        D = np.diag([scale[k] if params[free[k]].kind != "log" else 1.0
                     for k in range(len(free))])
        cov_u = D @ cz @ D
        cov = np.full((len(params), len(params)), np.nan)
        for a, ja in enumerate(free):
            for b, jb in enumerate(free):
                cov[ja, jb] = cov_u[a, b]
    except np.linalg.LinAlgError:
        cov = None
    return cov


def _intervals(ctx: Context, params: Sequence[Param], x: np.ndarray,
               cov: Optional[np.ndarray], profile: Dict[int, List[Tuple[float, float]]],
               s2tau: float, T: float) -> List[Optional[Tuple[float, float]]]:
    """ci95 of every fit-space parameter (:func:`_interval`), with the widths' systematic
    allowance (:func:`width_systematic`)."""
    ci: List[Optional[Tuple[float, float]]] = []
    for j, p in enumerate(params):
        iv = interval(p, x[j], cov[j, j] if cov is not None and np.isfinite(
            cov[j, j]) else None, profile.get(j), s2tau, T)
        ci.append(with_systematic(iv, x[j], width_systematic(p.field, x[j],
                                                             ctx.resolver_step)))
    return ci


# ------------------------------------------------------------------------------------------
# start values of the mode and the limits
# ------------------------------------------------------------------------------------------

def _mode_grid(ctx, plant, ctrl, cands, params, x, subs, T, extra):
    """Start values of the mode: a coarse (f, zeta, ratio) grid on the exact relation.

    The relation ``m2 a2 = H f_net`` (:func:`.relations.pendulum.mode_force_filter`) is evaluated
    exactly at every grid point: any form linear in the ratio needs a regressor built from
    the pot's second difference or from the net force, and both share their noise with the
    residual they would explain (errors in variables: a mode fitted to noise). The low-pass
    commutes with ``H``, so the forces and accelerations are low-passed once.
    """
    jf = next(j for j, p in enumerate(params) if p.field == "mode_frequency")
    jz = next(j for j, p in enumerate(params) if p.field == "mode_damping")
    jr = next(j for j, p in enumerate(params) if p.field == "mode_mass_ratio")
    base_plant, _ = apply_params(plant, ctrl, [c for c in cands if c.name != "unmodeled_mode"],
                                 [p for p in params if not p.field.startswith("mode_")],
                                 [v for p, v in zip(params, x) if not p.field.startswith("mode_")],
                                 T, extra)
    terms = []
    for i, pr in enumerate(ctx.preps):
        p = rig_plant(base_plant, pr.inputs.rig)
        tt = pendulum_terms(pr, p)
        if tt is None:
            continue
        t, _, a2, _, f_net = tt
        m_in, _ = ctx.masks(i, t)
        sel = m_in.copy()
        sel[:pr.skip] = False
        if pr.skip:
            sel[-pr.skip:] = False
        terms.append((lowpass(f_net, pr.T, PENDULUM_BAND),
                      lowpass(p.m2 * a2, pr.T, PENDULUM_BAND), sel, p))
    if not terms:
        return x
    sF, sx = ctx.noise.load, ctx.noise.pendulum_position
    v0: Dict[Any, float] = {}

    def noise_added(p, f, z, ratio):
        key = (p.m2, p.b2, p.b2_detached, p.brace_damping, p.k2, p.attachment, p.brace_stiffness)
        if key not in v0:
            v0[key] = pendulum_noise_variance(p, T, sF, sx, (0.0, 0.0, 0.0))
        return pendulum_noise_variance(p, T, sF, sx, (f, z, ratio)) - v0[key]

    best = (math.inf, x[jf], x[jz], x[jr])
    fs = 1.0 / T
    K = 2.0 * fs
    for f in np.exp(np.linspace(math.log(5.0), math.log(250.0), 40)):
        w = 2 * math.pi * f
        wp = 2 * fs * math.tan(w / (2 * fs)) if w / (2 * fs) < 1.5 else w
        for z in (0.006, 0.015, 0.035, 0.08, 0.2):
            num = [K * K + 2 * z * wp * K + wp * wp, 2 * wp * wp - 2 * K * K,
                   K * K - 2 * z * wp * K + wp * wp]
            for ratio in (0.002, 0.006, 0.02, 0.06, 0.15, 0.35, 0.7):
                m = 1.0 - ratio
                den = [m * K * K + 2 * z * wp * K + wp * wp, 2 * wp * wp - 2 * m * K * K,
                       m * K * K - 2 * z * wp * K + wp * wp]
                sse = 0.0
                for lf, la, sel, p in terms:
                    e = (lfilter(num, den, lf) - la)[sel]
                    sse += float(e @ e) - float(sel.sum()) * noise_added(p, f, z, ratio)
                if sse < best[0]:
                    best = (sse, f, z, ratio)
    x = x.copy()
    x[jf], x[jz], x[jr] = best[1], best[2], best[3]
    return x


def _voltage_grid(ctx, plant, ctrl, cands, params, x, subs, T):
    j = next(j for j, p in enumerate(params) if p.field == "voltage_limit")
    vmax = max((float(np.max(np.abs(pr.V))) for pr in ctx.preps if pr.V is not None),
               default=0.0)
    if vmax <= 0:
        return x
    rows = []
    for frac in np.linspace(0.3, 1.02, 37):
        xx = x.copy()
        xx[j] = frac * vmax
        try:
            p_, c_ = apply_params(plant, ctrl, cands, params, xx, T)
        except ValueError:
            continue
        v = ctx.vector(p_, c_, subs, "in")
        rows.append((float(v @ v), xx[j]))
    x = x.copy()
    x[j] = min(rows)[1]
    return x


def current_limit_estimate(ctx: Context, ctrl) -> Optional[float]:
    """The drive's current-command clamp, from plateaus of the recorded command."""
    peaks = []
    for pr in ctx.preps:
        if pr.Ic is None:
            continue
        a = np.abs(pr.Ic)
        m = float(a.max())
        if m <= 0:
            continue
        if int(np.sum(a >= m * (1 - 1e-9))) >= 4:
            peaks.append(m)
    if not peaks:
        return None
    return float(max(peaks))


# ------------------------------------------------------------------------------------------
# contract parameters
# ------------------------------------------------------------------------------------------

def contract_with_ci(fr: FitResult, cand: Candidate) -> Dict[str, Dict[str, Any]]:
    """The contract parameters of ``cand`` with ci95 (delta method on the fit covariance)."""
    base = contract_parameters(cand, fr.plant, fr.ctrl,
                               breakaway_seen=fr.extra.get("static") is not None)
    out: Dict[str, Dict[str, Any]] = {}
    idx = {p.field: j for j, p in enumerate(fr.params)}
    for name, (value, unit) in base.items():
        ci = None
        if value is None:
            out[name] = {"value": None, "unit": unit, "ci95": None}
            continue
        direct = {"width_m": ("gear_backlash" if cand.name == "gear_backlash"
                              else "mount_backlash"),
                  "coulomb_N": "coulomb_friction", "voltage_limit_V": "voltage_limit",
                  "current_limit_A": "current_limit", "frequency_hz": "mode_frequency",
                  "damping_ratio": "mode_damping", "mass_ratio": "mode_mass_ratio",
                  "k2_N_per_m": "gravity_spring_rate", "k3_N_per_m3": "nonlinear_stiffness",
                  "offset_N": "force_offset",
                  "delay_s": DELAY_FIELDS.get(cand.variant)}.get(name)
        if name == "static_N":
            ci = fr.extra.get("static_ci")
            if ci is not None and not ci[0] <= value <= ci[1]:
                # break-away read below the sliding friction: static = coulomb (the plant's
                # static_friction 0); the interval spans both, the sliding value's own
                # interval included
                ci = (min(ci[0], value), max(ci[1], value))
                if "coulomb_friction" in idx and fr.ci[idx["coulomb_friction"]] is not None:
                    c_lo, c_hi = fr.ci[idx["coulomb_friction"]]
                    ci = (min(ci[0], c_lo), max(ci[1], c_hi))
        elif direct is not None and direct in idx:
            ci = fr.ci[idx[direct]]
        elif cand.name == "asymmetric_friction" and fr.cov is not None:
            ci = _delta_ci(fr, cand, name)
        if name == "current_limit_A" and ci is None:
            ci = (value, value)
        out[name] = {"value": float(value), "unit": unit,
                     "ci95": None if ci is None else [float(ci[0]), float(ci[1])]}
    return out


def _delta_ci(fr: FitResult, cand: Candidate, name: str) -> Optional[Tuple[float, float]]:
    """Delta-method ci95 of a derived contract parameter."""
    cov = np.nan_to_num(fr.cov, nan=0.0)
    x = fr.x.astype(float)
    period = 1.0

    def value(xx):
        p, c = apply_params(fr.plant, fr.ctrl, fr.candidates, fr.params, xx, period)
        return contract_parameters(cand, p, c)[name][0]

    try:
        v0 = value(x)
        g = np.zeros(len(x))
        for j in range(len(x)):
            h = 1e-6 * max(abs(x[j]), 1e-6)
            xx = x.copy()
            xx[j] += h
            g[j] = (value(xx) - v0) / h
        sd = math.sqrt(max(float(g @ cov @ g), 0.0))
        return (v0 - 1.96 * sd, v0 + 1.96 * sd)
    except (ValueError, TypeError):
        return None
