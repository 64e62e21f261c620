"""The rigid-axis diagnosis end to end (:func:`diagnose_axis`): locate, select effects on the
held-out blocks, fit them with ci95, report the contract and the diagnostics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from tvc_estimator.diagnosis import select as S
from tvc_estimator.diagnosis.fit_gate import GATE_GAIN
from tvc_estimator.diagnosis.localise import Located
from tvc_estimator.diagnosis.resimulate import block_masks, nrmse
from tvc_estimator.diagnosis.rigid.controller_check import LawDeparture, law_departure
from tvc_estimator.diagnosis.rigid.localise import MAX_LOCATED, localise
from tvc_estimator.diagnosis.rigid.model import RigidModel, model_to_mapping
from tvc_estimator.diagnosis.rigid.relation import (
    RELATION_BAND_HZ,
    SUBSYSTEM,
    Rows,
    Structure,
    band_noise,
    build_rows,
    fit_structure,
    fit_with_search,
    model_of,
    residual,
    structure_of,
    theta_of,
)
from tvc_estimator.diagnosis.rigid.simulate import closed_loop_nrmse, simulate_model
from tvc_estimator.diagnosis.rigid.statistics import (
    SEED,
    bootstrap_ci,
    breakaway,
    held_out_compare,
    noise_sigma,
    run_tau,
)
from tvc_estimator.diagnosis.signal_tools import cross_correlation, whiteness
from tvc_estimator.model import rigid_axis as RA

CANDIDATE_NAMES = ("coulomb_friction", "asymmetric_friction", "force_offset",
                   "time_delay", "saturation")
WHERE = {"coulomb_friction": SUBSYSTEM, "asymmetric_friction": SUBSYSTEM,
         "force_offset": SUBSYSTEM, "time_delay": "actuation", "saturation": "motor_electrics"}


@dataclass
class Trial:
    """One candidate tried in one round: its fit and held-out statistic."""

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
        """This trial as a JSON-able row of the selection's diagnostics (figures rounded)."""
        return {"candidate": self.name, "round": self.round, "n_params": self.n_params,
                "held_out_d_sse": round(self.d_sse, 3), "stat": round(self.stat, 3),
                "threshold": S.STAT_PER_PARAM * self.n_params + S.STAT_MIN,
                "gain": round(self.gain, 6), "tau": round(self.tau, 3),
                "excess_share": round(self.share, 4), "passed": self.passed,
                "note": self.note}


@dataclass
class RigidDiagnosis:
    """What :func:`diagnose_axis` hands back: the contract's parts, the model before and
    after, the diagnostics, and the re-simulations (for the plot)."""

    verdict: str
    located: List[Located]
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


@dataclass
class _Start:
    """The starting model's relation: its structure and residual, the relation's noise, and
    where its residual is located."""

    s0: Structure
    r_start: np.ndarray
    sigma: float                 # noise rms of the band-limited relation [N]
    sigma_raw: float             # ... of the decimated, not band-limited one
    tau_noise: float             # integrated autocorrelation time of band-limited noise
    located: List[Located]
    regimes: Dict[str, float]    # share of the excess energy per regime


@dataclass
class _Leftover:
    """The final model's residual and what is left in it on the held-out blocks."""

    r_end: np.ndarray
    ms: float                    # mean square of the normalised held-out residual
    tau: float
    excess: float
    z: float
    located: List[Located]
    regimes: Dict[str, float]
    unexplained: bool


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


def diagnose_axis(rec: RA.AxisRecording, model: RigidModel, bag: str = "recording",
                  block: float = 1.0, max_effects: int = S.MAX_EFFECTS,
                  simulate_fit: bool = True, seed: int = SEED,
                  options: RA.IdimOptions = RA.IdimOptions(),
                  log: Optional[Callable[[str], None]] = None) -> RigidDiagnosis:
    """Diagnose ``model`` against the rigid-axis recording ``rec``.

    Returns the contract (verdict, located windows of the starting model's force-balance
    residual, effects kept with their parameters and ci95, NRMSE before/after on the
    held-out blocks), the augmented model and the diagnostics (every trial, whiteness,
    cross-correlations, regimes, break-away, the linear parameters' re-estimate).

    Steps: the starting model's relation, noise and located windows (:func:`_start`); the
    greedy forward selection against the model's own linear parameters re-fitted on the
    held-in blocks (:func:`_select`); the break-away friction; what is left
    (:func:`_leftover`); the effects with their bootstrap ci95 (:func:`_effects`); the fit
    before / after (:func:`_fit_before_after`); the diagnostics (:func:`_diagnostics`).
    """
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
    st = _start(rows, model, bag, v_max)
    say(f"relation noise {st.sigma:.4g} N; {len(st.located)} window(s) located")

    # the model's own linear parameters re-fitted on the held-in blocks (the base every
    # candidate is compared with: a candidate gets no credit for what re-fitting M, Fv does)
    th_base, _ = fit_structure(rows, st.s0, rows.held_in)
    m_base = model_of(st.s0, th_base, dt, model.static)
    refit = held_out_compare(st.r_start, residual(rows, m_base), rows.held_out, st.sigma)
    trials, kept, cur_s, cur_m = _select(rows, st.s0, m_base, st.sigma, max_effects, say)

    if not kept:
        # nothing passed: the model stands as given (the held-in re-fit of its own linear
        # parameters is reported in the diagnostics, not adopted)
        cur_s, cur_m = st.s0, model
    # break-away, with the final offset and Coulomb friction
    brk = breakaway(rec, cur_m.offset, 0.5 * (cur_m.Fc + cur_m.fc_neg), seed) \
        if cur_s.coulomb else None
    if kept and brk is not None and brk.get("value") is not None:
        cur_m = replace(cur_m, static=brk["value"])

    left = _leftover(rows, cur_m, st, bag, v_max)
    effects, ci = _effects(rows, kept, st, cur_s, cur_m, left, brk, block, seed)
    law = law_departure(rec)
    if law is not None and law.departs:
        say(f"controller: {law.sentence()}")
        effects.append({"name": "unexplained", "where": "controller", "parameters": {},
                        "evidence": f"{bag}: {law.sentence()}",
                        "events": law.summary()["largest"]})
    verdict = "mismatch" if (kept or left.unexplained or (law is not None and law.departs)) \
        else "consistent"
    fit_out, traces = _fit_before_after(rec, rows, model, cur_m, st, cur_s, left, block,
                                        options, simulate_fit, law)
    diagnostics = _diagnostics(rec, rows, model, cur_m, st, cur_s, th_base, refit, trials, ci,
                               left, brk, block, law)
    return RigidDiagnosis(verdict, st.located, effects, fit_out, model, cur_m, diagnostics,
                          traces)


def _start(rows: Rows, model: RigidModel, bag: str, v_max: Optional[float]) -> _Start:
    """The starting model's residual, the relation's noise level - from the decimated, not
    band-limited residual (near white at the row rate), then through the band filter - and
    the located windows of the starting residual (largest share first)."""
    dt = rows.rec.dt
    s0 = structure_of(model, dt)
    r_start = residual(rows, model)
    # noise level: from the decimated, not band-limited residual (near white at the row
    # rate), then through the band filter
    s_raw = structure_of(model, dt)
    r_raw = rows.y_raw() - s_raw.columns(rows.raw) @ theta_of(model, s_raw)
    k_var, tau_noise = band_noise(rows.row_dt)
    sigma_raw = noise_sigma(r_raw[rows.valid])
    sigma = sigma_raw * math.sqrt(k_var)
    located, regimes0 = localise(rows, np.where(rows.valid, r_start, 0.0), sigma, bag, v_max,
                                 tau_noise)
    located = sorted(located, key=lambda w: -w.score)[:MAX_LOCATED]
    return _Start(s0, r_start, sigma, sigma_raw, tau_noise, located, regimes0)


def _select(rows: Rows, s0: Structure, m_base: RigidModel, sigma: float, max_effects: int,
            say: Callable[[str], None]
            ) -> Tuple[List[Trial], List[Trial], Structure, RigidModel]:
    """Greedy forward selection from ``m_base``: each round fits every remaining candidate
    on the held-in blocks and keeps the best that passes the held-out test and the fit gate;
    returns (every trial, the kept ones, the final structure and model)."""
    dt = rows.rec.dt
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
            tr = _trial(rows, name, rnd, c, cur_s, cur_m, r_cur, sigma)
            rt.append(tr)
            if c[1] != "n/a":
                say(f"  round {rnd} {name:22s} stat {tr.stat:10.1f} gain {tr.gain:8.4f} "
                    f"share {tr.share:6.3f} tau {tr.tau:5.2f} p {tr.n_params} "
                    f"{'PASS' if tr.passed else ''}")
        trials += rt
        ok = [t for t in rt if t.passed]
        if not ok:
            break
        best = max(ok, key=lambda t: t.stat - S.STAT_PER_PARAM * t.n_params)
        kept.append(best)
        cur_s = best.structure
        cur_m = model_of(cur_s, best.theta, dt, cur_m.static)
        say(f"  kept {best.name}")
    return trials, kept, cur_s, cur_m


def _trial(rows: Rows, name: str, rnd: int, c: Tuple[Structure, Optional[str], int, str],
           cur_s: Structure, cur_m: RigidModel, r_cur: np.ndarray, sigma: float) -> Trial:
    """One candidate fitted on the held-in blocks and judged on the held-out ones: the
    held-out statistic of :mod:`~tvc_estimator.diagnosis.select`, and the fit gate of the
    pendulum rig's diagnosis on the force balance's held-out one-step NRMSE."""
    rec, dt = rows.rec, rows.rec.dt
    s_new, search, p, why = c
    if search == "n/a":
        return Trial(name, rnd, cur_s, np.array([]), p, 0.0, -math.inf, 0.0, 1.0, 0.0, False,
                     why)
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
    # the fit gate of the pendulum rig's diagnosis (fit_gate.GATE_GAIN), here on the
    # force balance's held-out one-step NRMSE: 1 - sqrt(1 - gain)
    material = 1.0 - math.sqrt(max(0.0, 1.0 - gain)) >= GATE_GAIN
    if significant and not material:
        note = (note + "; " if note else "") + (
            f"significant but below the fit gate: force-balance NRMSE "
            f"-{100 * (1.0 - math.sqrt(max(0.0, 1.0 - gain))):.1f} % "
            f"(needs -{100 * GATE_GAIN:.0f} %)")
    return Trial(name, rnd, s_fit, th, p, d, stat, gain, tau, share, significant and material,
                 note)


def _leftover(rows: Rows, cur_m: RigidModel, st: _Start, bag: str, v_max: Optional[float]
              ) -> _Leftover:
    """Leftover structure of the final model on the held-out blocks: its excess over the
    noise (z, tau-corrected), located windows and regimes; ``unexplained`` when it exceeds
    the selection's UNEXPLAINED_Z and UNEXPLAINED_EXCESS."""
    sigma = st.sigma
    r_end = residual(rows, cur_m)
    e = r_end[rows.held_out] / sigma
    n_out = e.size
    ms = float(e @ e) / max(n_out, 1)
    tau_end = run_tau(r_end / sigma, rows.held_out)
    excess = ms - 1.0
    z_end = excess * math.sqrt(n_out / (2.0 * max(tau_end, 1.0)))
    left_located, regimes_end = localise(rows, np.where(rows.valid, r_end, 0.0), sigma, bag,
                                         v_max, st.tau_noise)
    unexplained = z_end >= S.UNEXPLAINED_Z and excess >= S.UNEXPLAINED_EXCESS
    return _Leftover(r_end, ms, tau_end, excess, z_end, left_located, regimes_end, unexplained)


def _effects(rows: Rows, kept: Sequence[Trial], st: _Start, cur_s: Structure,
             cur_m: RigidModel, left: _Leftover, brk: Optional[Dict[str, Any]], block: float,
             seed: int) -> Tuple[List[Dict[str, Any]], Dict[str, Tuple[float, float]]]:
    """The contract's effects - the kept ones with their parameters and bootstrap ci95, and
    ``unexplained`` when structure is left - and the final linear parameters' ci95."""
    dt = rows.rec.dt
    sigma = st.sigma
    block_rows = max(1, int(round(block / rows.row_dt)))
    effects: List[Dict[str, Any]] = []
    names_final = cur_s.names()
    search_final = None
    if cur_s.delay and not st.s0.delay:
        search_final = "delay"
    elif cur_s.vlim is not None and st.s0.vlim is None:
        search_final = "vlim"
    ci_lin, ci_nl = bootstrap_ci(rows, cur_s, rows.held_in, search_final, block_rows, seed)
    ci = {n: (float(ci_lin[0, i]), float(ci_lin[1, i])) for i, n in enumerate(names_final)}
    for k in kept:
        effects.append({"name": k.name, "where": WHERE[k.name],
                        "parameters": _contract_params(k.name, cur_m, cur_s, ci, ci_nl, brk,
                                                       dt),
                        "evidence": _evidence(k, st.regimes, st.located)})
    if left.unexplained:
        top = sorted(left.regimes.items(), key=lambda kv: -kv[1])[:3]
        effects.append({"name": "unexplained", "where": SUBSYSTEM, "parameters": {},
                        "evidence": (f"force-balance residual after the kept effects "
                                     f"{math.sqrt(left.ms) * sigma:.3g} N rms on the held-out "
                                     f"blocks against noise {sigma:.3g} N (excess "
                                     f"{left.excess:.2f}, z {left.z:.0f}, tau {left.tau:.1f} "
                                     "rows); excess energy by regime: " + ", ".join(
                                         f"{r_} {v_:.0%}" for r_, v_ in top)
                                     + "; no candidate explains it")})
    return effects, ci


def _fit_before_after(rec: RA.AxisRecording, rows: Rows, model: RigidModel, cur_m: RigidModel,
                      st: _Start, cur_s: Structure, left: _Leftover, block: float,
                      options: RA.IdimOptions, simulate_fit: bool,
                      law: Optional[LawDeparture] = None
                      ) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """The contract's ``fit`` on the held-out blocks: the closed loop re-simulated with the
    model before and after (NRMSE per signal; with a controller and a reference; with the
    recorded input's departure from the law added at the drive, so the plant is judged
    under the recorded actuation), and the force relation's one-step NRMSE; and the
    re-simulations for the plot."""
    s0, r_start, r_end = st.s0, st.r_start, left.r_end
    ctrl = rec.controller
    fit_out: Dict[str, Any] = {"before": {}, "after": {}, "held_out": True}
    rel_before = nrmse(rows.y(s0.delay, s0.vlim), rows.y(s0.delay, s0.vlim) - r_start,
                       rows.held_out)
    ye = rows.y(cur_s.delay, cur_s.vlim)
    rel_after = nrmse(ye, ye - r_end, rows.held_out)
    traces: Dict[str, Any] = {}
    if simulate_fit and ctrl is not None and rec.q_ref is not None:
        q0, v0 = RA.initial_state(rec, options)
        h_in_full, h_out_full = block_masks(rec.t, float(rows.t[0]), block)
        added = law.drive_input() if law is not None and law.departs else None
        if added is not None:
            fit_out["note"] = "closed loop under the recorded input (law departure added)"
        sims = {}
        for key, mm in (("before", model), ("after", cur_m)):
            sims[key] = simulate_model(mm, ctrl, rec.q_ref, q0, v0, rec.quantum,
                                       drive_input=added)
            fit_out[key] = closed_loop_nrmse(rec, sims[key], h_out_full, options)
        traces = {"sims": sims, "held_out_full": h_out_full}
    elif simulate_fit:
        fit_out["note"] = ("no closed-loop re-simulation: " + (
            "no cascaded_p_pv controller in the description" if ctrl is None
            else "no position_command"))
    fit_out["before"]["drive_force_relation"] = rel_before
    fit_out["after"]["drive_force_relation"] = rel_after
    return fit_out, traces


def _diagnostics(rec: RA.AxisRecording, rows: Rows, model: RigidModel, cur_m: RigidModel,
                 st: _Start, cur_s: Structure, th_base: np.ndarray, refit: Tuple,
                 trials: Sequence[Trial], ci: Mapping[str, Tuple[float, float]],
                 left: _Leftover, brk: Optional[Dict[str, Any]], block: float,
                 law: Optional[LawDeparture] = None) -> Dict[str, Any]:
    """The diagnostics beside the contract: the relation, the models, the linear re-fit, every
    trial, the thresholds, regimes, what is left, whiteness, cross-correlations with the
    regressors, position dependence, break-away, and the controller check."""
    ctrl = rec.controller
    s0, r_start, r_end, sigma = st.s0, st.r_start, left.r_end, st.sigma
    th_final = dict(zip(cur_s.names(), theta_of(cur_m, cur_s)))
    diagnostics = {
        "relation": {"subsystem": SUBSYSTEM, "rows": int(rows.t.size),
                     "rows_in_relation": int(rows.valid.sum()), "row_dt_s": rows.row_dt,
                     "v_min_m_per_s": float(np.min(np.abs(rows.v[rows.valid]))),
                     "noise_sigma_N": sigma, "noise_sigma_unbanded_N": st.sigma_raw,
                     "band_hz": RELATION_BAND_HZ, "noise_tau_rows": st.tau_noise,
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
        "regimes_before": st.regimes, "regimes_after": left.regimes,
        "leftover": {"z": left.z, "excess": left.excess, "tau_rows": left.tau,
                     "rms_N": math.sqrt(left.ms) * sigma,
                     "located": [w.contract() for w in sorted(
                         left.located, key=lambda w: -w.score)[:MAX_LOCATED]]},
        "whiteness": {"before": whiteness(r_start[rows.valid], 1, 50),
                      "after": whiteness(r_end[rows.valid], 1, 50)},
        "cross_correlation": {
            k: {"before": cross_correlation(r_start[rows.valid], rows.cols[c][rows.valid],
                                            rows.row_dt, 0.1),
                "after": cross_correlation(r_end[rows.valid], rows.cols[c][rows.valid],
                                           rows.row_dt, 0.1)}
            for k, c in (("velocity", "dq"), ("sign_velocity", "sgn"),
                         ("acceleration", "ddq"))},
        "position_dependence": _position_dependence(rows, r_end),
        "breakaway": brk,
    }
    if law is not None:
        diagnostics["controller_check"] = dict(
            law.summary(), std_u_V=float(np.std(rec.u)),
            max_abs_u_V=float(np.max(np.abs(rec.u))), v_max_V=ctrl.v_max,
            departs=law.departs,
            note="documented controller law on the recorded q_ref, q against the recorded u")
    return diagnostics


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


def _evidence(t: Trial, regimes: Mapping[str, float], located: Sequence[Located]) -> str:
    top = sorted(regimes.items(), key=lambda kv: -kv[1])[:3]
    return (f"held-out dSSE statistic {t.stat:.1f} (threshold "
            f"{S.STAT_PER_PARAM * t.n_params + S.STAT_MIN:.0f} for {t.n_params} parameter(s)), "
            f"explains {t.gain:.1%} of the held-out residual energy ({t.share:.0%} of the "
            f"excess over noise), round {t.round}; starting model's excess residual by "
            "regime: " + ", ".join(f"{r_} {v_:.0%}" for r_, v_ in top)
            + (f"; {t.note}" if t.note else ""))
