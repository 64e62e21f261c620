"""The diagnosis end to end, and what it hands back: the contract JSON, plots, the updated
parameters file.

:func:`diagnose` runs: prepare the recordings -> localise the baseline model's residuals
(subsystem relations, windows, regimes, bands) -> greedy forward selection of effects on
held-in blocks, judged on held-out blocks -> leftover structure (``unexplained``) ->
closed-loop re-simulation of every recording with the model before and after, NRMSE per
signal over the held-out blocks.

Contract (``Diagnosis.contract()``)::

    {"verdict": "consistent" | "mismatch",
     "located": [{"bag", "subsystem", "signal", "t_start", "t_end", "band_hz", "regime",
                  "score"}],
     "effects": [{"name", "where", "parameters": {NAME: {"value", "unit", "ci95"}},
                  "evidence"}],
     "fit": {"before": {SIGNAL: nrmse}, "after": {SIGNAL: nrmse}, "held_out": true}}

plus ``diagnostics`` (whiteness, cross-correlation with the inputs, residual spectra peaks,
ring-down frequency against amplitude, the selection's trials) - extra keys, never in place
of the contract's.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from tvc_common.trace import Trace
from tvc_estimator.diagnosis import residuals as R
from tvc_estimator.diagnosis.fit import Context, contract_with_ci
from tvc_estimator.diagnosis.library import CANDIDATES, Candidate
from tvc_estimator.diagnosis import select as S
from tvc_estimator.diagnosis.select import Selection, forward_select, leftover_structure

#: located entries reported at most (highest significance first)
MAX_LOCATED = 40
#: a relation's windows are located only when the relation as a whole is this significant
RELATION_Z = 6.0
#: The fit gate (issue: every kept effect reduces the held-out NRMSE by >= 10 % and worsens
#: none by > 2 %): an effect that passes the held-out statistical test is *kept* only if it
#: cuts by GATE_GAIN the held-out NRMSE of at least one closed-loop signal or of its own
#: subsystem relation (the one-step prediction of the load cell, motor current or force
#: balance: an effect such as a structural mode shows there and hardly in the closed loop,
#: which the controller and the sensor noise mask), and worsens no closed-loop signal and
#: no relation by more than GATE_WORSEN - marginally: the model with all kept effects
#: against the same model without it. Below the gate it is reported, with its figures, as
#: significant but immaterial (diagnostics ``below_fit_gate``), and left out of the model.
GATE_GAIN = 0.10
GATE_WORSEN = 0.02


@dataclass
class Diagnosis:
    verdict: str
    located: List[R.Located]
    effects: List[Dict[str, Any]]
    fit: Dict[str, Any]
    selection: Optional[Selection]
    plant_before: Any
    plant_after: Any
    ctrl_before: Any
    ctrl_after: Any
    diagnostics: Dict[str, Any] = field(default_factory=dict)
    sims: Dict[str, Dict[str, Trace]] = field(default_factory=dict)
    timings: Dict[str, float] = field(default_factory=dict)

    def contract(self, with_diagnostics: bool = True) -> Dict[str, Any]:
        out = {"verdict": self.verdict,
               "located": [w.contract() for w in self.located],
               "effects": self.effects,
               "fit": self.fit}
        if with_diagnostics:
            out["diagnostics"] = self.diagnostics
        return out


def _noise_tau(subsystem: str, T: float) -> float:
    """Integrated autocorrelation time of a correct model's residual (samples)."""
    if subsystem == "actuator_mechanics":
        rng = np.random.default_rng(1)
        w = R.lowpass(rng.standard_normal(40000), T)
        return R.integrated_time(w)
    if subsystem == "pendulum":
        return 2.0
    return 1.0


def localise(ctx: Context, plant, ctrl) -> Tuple[List[R.Located], List[Dict[str, Any]]]:
    """Located windows of the model's relation residuals (all data), and per-relation
    summaries (whiteness, excess, significance)."""
    located: List[R.Located] = []
    summaries: List[Dict[str, Any]] = []
    for s, rows in ctx.relations(plant, ctrl, ctx.available).items():
        var = ctx.sigma[s] ** 2
        tau = _noise_tau(s, ctx.period)
        for i, rel in rows:
            pr = ctx.preps[i]
            # multi-scale: 0.1 s windows; if none stands out alone, 0.5 s; then the whole
            # recording (an effect spread thinly everywhere, e.g. an offset)
            summ = None
            for width in (R.WINDOW, 0.5, max(pr.t[-1] - pr.t[0], 0.5) + pr.T):
                sc = R.window_scan(pr, rel, var, ctrl, window=width,
                                   z_min=6.0 * math.sqrt(tau))
                if summ is None:
                    summ = sc
                if sc.windows:
                    summ.windows = sc.windows
                    break
            z = summ.excess_ratio * math.sqrt(summ.n / (2.0 * tau)) if summ.n else 0.0
            if s == "controller":
                big = float(np.max(np.abs(rel.r[rel.valid]))) if rel.valid.any() else 0.0
                z = math.inf if big > 1e-3 else 0.0
            summaries.append({"bag": pr.name, "subsystem": s, "samples": summ.n,
                              "rms": math.sqrt(summ.mean_square), "unit": rel.unit,
                              "noise_rms": math.sqrt(var), "excess_ratio": summ.excess_ratio,
                              "z": z if math.isfinite(z) else 1e9,
                              "whiteness": summ.whiteness})
            if z >= RELATION_Z:
                located.extend(summ.windows)
    located = R.merge_windows(located, ctx.period)
    located.sort(key=lambda w: -w.significance)
    return located[:MAX_LOCATED], summaries


def _signal_nrmse(ctx: Context, sims: Dict[str, Trace]) -> Dict[str, float]:
    out = {}
    for sig in R.OUTPUT_SIGNALS:
        pairs = []
        for i, pr in enumerate(ctx.preps):
            meas = pr.trace.signals.get(sig)
            sim = sims[pr.name].signals.get(sig) if pr.name in sims else None
            if meas is None or sim is None or not np.all(np.isfinite(meas)):
                continue
            _, m_out = ctx.masks(i, pr.t)
            m_out = m_out.copy()
            m_out[:pr.skip] = False
            pairs.append((np.asarray(meas, float), np.asarray(sim, float), m_out))
        if pairs:
            v = R.pooled_nrmse(pairs)
            if math.isfinite(v):
                out[sig] = round(float(v), 6)
    return out


def _evidence(ctx: Context, sel: Selection, cand: Candidate, located: List[R.Located]) -> str:
    tr = next((t for t in reversed(sel.trials) if t.candidate.key == cand.key and t.passed),
              None)
    parts = []
    if tr is not None:
        parts.append(f"held-out residual of {', '.join(tr.fit.extra['subsystems'])} "
                     f"reduced {100 * tr.gain:.1f}% ({100 * min(tr.share, 9.99):.0f}% of its "
                     f"excess over the noise; test statistic {tr.stat:.0f} against "
                     f"{S.STAT_PER_PARAM * tr.n_params + S.STAT_MIN:.0f} for {tr.n_params} "
                     f"parameter(s))")
    where = sorted({(w.bag, w.regime) for w in located if w.subsystem in cand.relations})
    if where:
        regimes = sorted({r for _, r in where})
        bags = sorted({b for b, _ in where})
        parts.append(f"located in {', '.join(regimes)} windows of {', '.join(bags)}")
    return "; ".join(parts) if parts else "kept by held-out selection"


def without_effect(plant, ctrl, cand: Candidate, plant_before, ctrl_before,
                   others: Sequence[Candidate] = ()):
    """``plant``/``ctrl`` with ``cand``'s fields back at the model's values: its own, and
    its linked linear parameters unless one of ``others`` (the effects that stay) shares
    them - the same whether one effect is kept or several."""
    pc: Dict[str, Any] = {}
    cc: Dict[str, Any] = {}
    shared = {p.field for c in others for p in c.linked}
    fields = [(p.field, p.on) for p in cand.params] + [(f, "plant") for f, _ in cand.fixed]
    fields += [(p.field, p.on) for p in cand.linked if p.field not in shared]
    if cand.name == "coulomb_friction":
        fields += [("static_friction", "plant"), ("coulomb_asymmetry", "plant")]
    for f, on in fields:
        if on == "plant":
            pc[f] = getattr(plant_before, f)
        else:
            cc[f] = getattr(ctrl_before, f)
    new_plant = plant.with_(**pc) if pc else plant
    new_ctrl = ctrl.replace(**cc).validate() if cc else ctrl
    return new_plant, new_ctrl


def _reductions(before: Dict[str, float], after: Dict[str, float]) -> Dict[str, float]:
    return {k: (before[k] - after[k]) / before[k] for k in before
            if k in after and before[k] > 0}


def gate_passes(red: Dict[str, float], red_own_relation: Optional[float] = None,
                red_relations: Optional[Dict[str, float]] = None) -> bool:
    """The fit gate on held-out NRMSE reductions (see :data:`GATE_GAIN`)."""
    gains = list(red.values()) + ([red_own_relation] if red_own_relation is not None else [])
    worst = list(red.values()) + list((red_relations or {}).values())
    return bool(gains) and max(gains) >= GATE_GAIN and min(worst) >= -GATE_WORSEN


def _revert_unshifted(sel: Selection, plant_before, ctrl_before):
    """Linked linear parameters return to the model's values unless they shifted
    significantly (ci95 excludes the model's value)."""
    fr = sel.final_fit
    if fr is None:
        return sel.plant, sel.ctrl, {}
    changes = {}
    shifted = {}
    linked = {p.field for c in fr.candidates for p in c.linked}
    for j, p in enumerate(fr.params):
        if p.field not in linked:
            continue
        orig = getattr(plant_before, p.field)
        ci = fr.ci[j]
        if ci is not None and ci[0] <= orig <= ci[1]:
            changes[p.field] = orig
        elif ci is not None:
            shifted[p.field] = {"from": orig, "to": float(fr.x[j]), "ci95": list(ci)}
    plant = sel.plant.with_(**changes) if changes else sel.plant
    return plant, sel.ctrl, shifted


def diagnose(recordings: Sequence[Tuple[str, Trace]], plant, ctrl, block: float = 0.3,
             holdout: str = "blocks", max_effects: int = 3,
             candidates: Sequence[Candidate] = CANDIDATES, simulate_fit: bool = True,
             log: Optional[Callable[[str], None]] = None) -> Diagnosis:
    """Compare ``recordings`` with the model (``plant``, ``ctrl``); see the module docstring.

    Raises :class:`residuals.UnusableInput` for recordings that cannot be used.
    """
    say = log or (lambda s: None)
    t0 = time.perf_counter()
    if not recordings:
        raise R.UnusableInput("no recordings given")
    preps = [R.prepare(tr, plant, name) for name, tr in recordings]
    periods = {round(pr.T, 12) for pr in preps}
    if len(periods) > 1:
        raise R.UnusableInput(f"recordings have different sample periods: {sorted(periods)}")
    if abs(preps[0].T - ctrl.period) > 1e-3 * ctrl.period:
        raise R.UnusableInput(f"recordings are sampled at {preps[0].T:g} s but the model's "
                              f"control period is {ctrl.period:g} s")
    ctx = Context(preps, plant, ctrl, block=block, holdout=holdout)
    timings = {"prepare": time.perf_counter() - t0}
    say(f"{len(preps)} recordings, relations: {', '.join(ctx.available)}; noise: current "
        f"{ctx.noise.current:.3g} A, load {ctx.noise.load:.3g} N")

    t1 = time.perf_counter()
    located, summaries = localise(ctx, plant, ctrl)
    timings["localise"] = time.perf_counter() - t1
    say(f"located {len(located)} windows")

    t1 = time.perf_counter()
    sel = forward_select(ctx, plant, ctrl, candidates, max_effects, log=say)
    timings["select"] = time.perf_counter() - t1

    plant_after, ctrl_after, shifted = _revert_unshifted(sel, plant, ctrl)
    effects: List[Dict[str, Any]] = []
    for cand in sel.kept:
        params = contract_with_ci(sel.final_fit, cand)
        if cand.name == "unmodeled_mode":
            params = {k: v for k, v in params.items()}
        effects.append({"name": cand.name, "where": cand.where, "parameters": params,
                        "evidence": _evidence(ctx, sel, cand, located)})
    # leftover structure no candidate explains
    left = leftover_structure(ctx, plant_after, ctrl_after)
    base_z = {(d["bag"], d["subsystem"]): d for d in summaries}
    unexplained: Dict[str, List[Dict[str, Any]]] = {}
    kept_rel = {s for c in sel.kept for s in c.relations}
    for item in left:
        b = base_z.get((item["bag"], item["subsystem"]))
        base_excess = b["excess_ratio"] if b else math.inf
        if item["subsystem"] in kept_rel and item["excess"] < 0.5 * base_excess:
            continue        # what a kept effect's model leaves: small against what it fixed
        unexplained.setdefault(item["subsystem"], []).append(item)
    for sub, items in unexplained.items():
        bags = ", ".join(sorted({it["bag"] for it in items}))
        detail = "; ".join(f"{it['bag']}: {it['detail']}" for it in items[:3])
        effects.append({"name": "unexplained", "where": sub, "parameters": {},
                        "evidence": f"residual structure left in {sub} ({bags}) that no "
                                    f"candidate explains: {detail}"})
    sel.unexplained = [it for items in unexplained.values() for it in items]

    # closed loop before / after, NRMSE per signal on the held-out blocks; the fit gate
    t1 = time.perf_counter()

    def closed_loop(pl, ct) -> Dict[str, Trace]:
        off = ctx.current_offset(pl)
        return {pr.name: R.resimulate(pl, ct, pr.trace, off, pr.inputs) for pr in preps}

    sims: Dict[str, Dict[str, Trace]] = {"before": {}, "after": {}}
    fit_out: Dict[str, Any] = {"before": {}, "after": {}, "held_out": True}
    gate: Dict[str, Any] = {}
    below: List[Dict[str, Any]] = []
    rel_before = ctx.relation_nrmse(plant, ctrl, ctx.available)
    rel_after = ctx.relation_nrmse(plant_after, ctrl_after, ctx.available)
    if simulate_fit:
        sims["before"] = closed_loop(plant, ctrl)
        fit_out["before"] = _signal_nrmse(ctx, sims["before"])
        if sel.kept:
            sims["after"] = closed_loop(plant_after, ctrl_after)
            fit_out["after"] = _signal_nrmse(ctx, sims["after"])
            demoted = []
            for cand in sel.kept:
                if len(sel.kept) == 1:
                    n_without, r_without = fit_out["before"], rel_before
                else:
                    wo = without_effect(plant_after, ctrl_after, cand, plant, ctrl,
                                        [c for c in sel.kept if c is not cand])
                    n_without = _signal_nrmse(ctx, closed_loop(*wo))
                    r_without = ctx.relation_nrmse(*wo, ctx.available)
                red = _reductions(n_without, fit_out["after"])
                red_rel = _reductions(r_without, rel_after)
                own = [red_rel[s] for s in cand.relations if s in red_rel]
                ok = gate_passes(red, max(own) if own else None, red_rel)
                gate[cand.key] = {"kept": ok, "nrmse_without": n_without,
                                  "reduction": {k: round(v, 4) for k, v in red.items()},
                                  "relation_reduction": {k: round(v, 4)
                                                         for k, v in red_rel.items()}}
                if not ok:
                    demoted.append(cand)
            if demoted:
                remaining = [c for c in sel.kept if c not in demoted]
                shared = {p.field for c in remaining for p in c.linked}
                for cand in demoted:
                    # its linked parameters go back too, unless a kept effect shares them
                    plant_after, ctrl_after = without_effect(plant_after, ctrl_after, cand,
                                                             plant, ctrl, remaining)
                    for p in cand.linked:
                        if p.field not in shared:
                            shifted.pop(p.field, None)
                    i = next(k for k, e in enumerate(effects) if e["name"] == cand.name
                             and e["where"] == cand.where)
                    eff = effects.pop(i)
                    red = {**gate[cand.key]["reduction"],
                           **{f"{k} relation": v
                              for k, v in gate[cand.key]["relation_reduction"].items()}}
                    best = max(red, key=red.get)
                    worst = min(red, key=red.get)
                    eff["evidence"] += (f"; below the fit gate: it changes the "
                                        f"held-out NRMSE by at best {0.0 - 100 * red[best]:+.1f} "
                                        f"% ({best}) and at worst {0.0 - 100 * red[worst]:+.1f} % "
                                        f"({worst}); needs <= -{100 * GATE_GAIN:.0f} % on a "
                                        f"signal or its own relation and <= "
                                        f"+{100 * GATE_WORSEN:.0f} % on all")
                    below.append(eff)
                if any(e["name"] != "unexplained" for e in effects):
                    sims["after"] = closed_loop(plant_after, ctrl_after)
                    fit_out["after"] = _signal_nrmse(ctx, sims["after"])
                else:
                    sims["after"] = sims["before"]
                    fit_out["after"] = dict(fit_out["before"])
                rel_after = ctx.relation_nrmse(plant_after, ctrl_after, ctx.available)
        else:
            sims["after"] = sims["before"]
            fit_out["after"] = dict(fit_out["before"])
    # the subsystem relations' one-step NRMSE beside the closed loop's (an extra key)
    fit_out["relations"] = {"before": {k: round(v, 6) for k, v in rel_before.items()},
                            "after": {k: round(v, 6) for k, v in rel_after.items()}}
    verdict = "mismatch" if effects else "consistent"
    if verdict == "consistent":
        located = []
    timings["closed_loop"] = time.perf_counter() - t1
    timings["total"] = time.perf_counter() - t0

    diagnostics = _diagnostics(ctx, plant, ctrl, plant_after, ctrl_after, summaries, sel,
                               sims, shifted)
    diagnostics["fit_gate"] = {"gain_min": GATE_GAIN, "worsen_max": GATE_WORSEN,
                               "effects": gate}
    diagnostics["below_fit_gate"] = below
    diagnostics["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    return Diagnosis(verdict, located, effects, fit_out, sel, plant, plant_after, ctrl,
                     ctrl_after, diagnostics, sims, timings)


def _diagnostics(ctx, plant, ctrl, plant_after, ctrl_after, summaries, sel, sims, shifted
                 ) -> Dict[str, Any]:
    out: Dict[str, Any] = {
        "noise": {"current_A": ctx.noise.current, "load_N": ctx.noise.load,
                  "current_offset_A": ctx.current_offset(plant),
                  "pot_m": ctx.noise.pendulum_position,
                  # recordings whose transmission relation reads the smoothed pendulum
                  # position, with the smoother's standard error [m]
                  "pot_fusion": [{"bag": b, "sigma_m": sd} for b, sd in ctx.pot_fusion]},
        "holdout": {"kind": ctx.holdout, "block_s": ctx.block},
        "relations_before": summaries,
        "trials": [t.summary() for t in sel.trials],
        "linked_shifts": shifted,
        "regimes": R.REGIMES,
    }
    after = []
    for s, rows in ctx.relations(plant_after, ctrl_after, ctx.available).items():
        var = ctx.sigma[s] ** 2
        for i, rel in rows:
            r = rel.r[rel.valid]
            after.append({"bag": ctx.preps[i].name, "subsystem": s,
                          "rms": float(np.sqrt(np.mean(r * r))) if r.size else None,
                          "noise_rms": math.sqrt(var),
                          "whiteness": R.whiteness(r) if r.size > 60 else None})
    out["relations_after"] = after
    # cross-correlation of the baseline residuals with the inputs, spectra peaks
    xc, spec = [], []
    for s, rows in ctx.relations(plant, ctrl, ctx.available).items():
        for i, rel in rows:
            pr = ctx.preps[i]
            r = np.where(rel.valid, rel.r, 0.0)
            if not np.any(r):
                continue
            inputs = {"motor_voltage": pr.V, "current_command": pr.Ic,
                      "position_command": pr.trace.signals.get("position_command"),
                      "hammer_force": pr.Fh if np.any(pr.Fh) else None}
            row = {"bag": pr.name, "subsystem": s}
            for name, u in inputs.items():
                if u is None:
                    continue
                row[name] = R.cross_correlation(r, np.asarray(u, float)[:len(r)], pr.T)
            xc.append(row)
            f, P = R.spectrum(r, pr.T)
            if P.size:
                k = int(np.argmax(P[1:])) + 1 if P.size > 1 else 0
                spec.append({"bag": pr.name, "subsystem": s, "peak_hz": float(f[k]),
                             "peak_psd": float(P[k]), "median_psd": float(np.median(P))})
    out["cross_correlation"] = xc
    out["spectra"] = spec
    # ring-down frequency against amplitude: measured, before, after
    rd = []
    for pr in ctx.preps:
        if not pr.inputs.hammer or pr.Ft is None:
            continue
        row = {"bag": pr.name, "measured": R.ring_down_frequency(pr)}
        for k in ("before", "after"):
            sim = sims.get(k, {}).get(pr.name)
            if sim is not None:
                row[k] = R.ring_down_frequency(pr, np.asarray(sim.signals["load_force"]))
        row["amplitude_dependence"] = _amplitude_slope(row["measured"])
        rd.append(row)
    out["ring_down"] = rd
    out["frequency_response"] = _frequency_responses(ctx, sims)
    return out


def _frequency_responses(ctx: Context, sims: Dict[str, Dict[str, Trace]]
                         ) -> List[Dict[str, Any]]:
    """Swept-sine recordings: measured frequency response from the command to the load
    force and the pendulum position, beside the model's before and after (same command), and
    the worst magnitude error (dB) of each model where the measurement is coherent."""
    rows = []
    for pr in ctx.preps:
        spec = (pr.trace.description or {}).get("profile") or {}
        if spec.get("kind") != "chirp":
            continue
        u_name = "current_command" if spec.get("mode") == "current" else "position_command"
        f_lo = max(float(spec.get("f0", 1.0)), 1.0)
        f_hi = float(spec.get("f1", 50.0))
        for y_name in ("load_force", "pendulum_position"):
            u = pr.trace.signals.get(u_name)
            y = pr.trace.signals.get(y_name)
            if u is None or y is None or not np.any(u):
                continue
            row: Dict[str, Any] = {"bag": pr.name, "input": u_name, "output": y_name,
                                   "measured": R.frequency_response(pr.t, u, y, f_lo, f_hi)}
            coherent = np.asarray(row["measured"]["coherence"]) >= 0.9
            for k in ("before", "after"):
                sim = sims.get(k, {}).get(pr.name)
                if sim is None or u_name not in sim.signals:
                    continue
                n = min(len(sim.t), len(pr.t))
                fr = R.frequency_response(pr.t[:n], np.asarray(sim.signals[u_name])[:n],
                                          np.asarray(sim.signals[y_name])[:n], f_lo, f_hi)
                row[k] = fr
                if len(fr["magnitude_db"]) == len(row["measured"]["magnitude_db"]) \
                        and coherent.any():
                    err = np.abs(np.asarray(fr["magnitude_db"])
                                 - np.asarray(row["measured"]["magnitude_db"]))[coherent]
                    row[f"max_db_error_{k}"] = float(np.max(err))
            rows.append(row)
    return rows


def _amplitude_slope(rows: List[Dict[str, float]]) -> Optional[Dict[str, float]]:
    """Slope of ring-down frequency against log10 amplitude (Hz per decade)."""
    pts = [(math.log10(r["amplitude_N"]), r["frequency_hz"]) for r in rows
           if r["amplitude_N"] > 0 and 1.0 < r["frequency_hz"] < 500.0]
    if len(pts) < 4:
        return None
    a = np.array(pts)
    A = np.c_[a[:, 0], np.ones(len(a))]
    coef, *_ = np.linalg.lstsq(A, a[:, 1], rcond=None)
    return {"hz_per_decade": float(coef[0]), "points": len(pts)}


# ------------------------------------------------------------------------------------------
# outputs: parameters file, plots
# ------------------------------------------------------------------------------------------

def write_params(path: str, diag: Diagnosis, controller_values: Dict[str, Any],
                 source: str = "") -> None:
    """The updated parameters YAML (plant + controller), with which the plant simulation
    reproduces the recordings: fitted effects, re-estimated linear parameters where they
    shifted, and the sensors' estimated noise and current offset."""
    from tvc_common.params_file import CONTROLLER_SECTION, PLANT_SECTION, write_params_file

    p = diag.plant_after
    noise = diag.diagnostics.get("noise", {})
    changes = {"current_offset": float(noise.get("current_offset_A", p.current_offset)),
               "current_noise": float(noise.get("current_A", p.current_noise)),
               "load_noise": float(noise.get("load_N", p.load_noise))}
    p = p.with_(**changes)
    ctrl = dict(controller_values)
    before = diag.ctrl_before.to_mapping()
    after = diag.ctrl_after.to_mapping()
    for k, v in after.items():
        if before.get(k) != v:
            ctrl[k] = v
    names = ", ".join(e["name"] for e in diag.effects) or "none"
    header = (f"Updated by tvc-diagnose from {source or 'the model'}: effects {names}.\n"
              "Sensor noise and current offset are the values estimated from the recordings.")
    write_params_file(path, {PLANT_SECTION: p.to_mapping(), CONTROLLER_SECTION: ctrl},
                      header=header)


def plot(diag: Diagnosis, recordings: Sequence[Tuple[str, Trace]], out_dir: str,
         block: float = 0.3) -> List[str]:
    """PNG figures: measured vs. simulated before/after per recording (held-out blocks
    shaded), relation residual rms before/after, restoring-force plots, ring-down."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    paths = []
    sigs = ("actuator_position", "motor_current", "load_force")
    for name, tr in recordings:
        before = diag.sims.get("before", {}).get(name)
        after = diag.sims.get("after", {}).get(name)
        if before is None:
            continue
        fig, axes = plt.subplots(len(sigs), 1, figsize=(10, 7), sharex=True)
        t = tr.t
        _, held = R.block_masks(t, t[0], block)
        for ax, sig in zip(axes, sigs):
            if sig not in tr.signals:
                continue
            ax.plot(t, tr.signals[sig], color="0.6", lw=0.6, label="measured")
            ax.plot(before.t, before.signals[sig], color="tab:red", lw=0.9, label="before")
            if after is not None and after is not before:
                ax.plot(after.t, after.signals[sig], color="tab:blue", lw=0.9, ls="--",
                        label="after")
            ymin, ymax = ax.get_ylim()
            ax.fill_between(t, ymin, ymax, where=held, color="tab:green", alpha=0.06, lw=0)
            ax.set_ylim(ymin, ymax)
            ax.set_ylabel(sig)
        for w in diag.located:
            if w.bag == name:
                for ax in axes:
                    ax.axvspan(w.t_start, w.t_end, color="tab:orange", alpha=0.15, lw=0)
        axes[0].legend(loc="upper right", fontsize=8)
        axes[-1].set_xlabel("t [s] (green: held-out blocks, orange: located windows)")
        fig.suptitle(f"{name}: measured and re-simulated, before / after")
        fig.tight_layout()
        path = os.path.join(out_dir, f"fit_{_safe(name)}.png")
        _save_png(fig, path)
        paths.append(path)
    # relation residuals before/after
    rb = diag.diagnostics.get("relations_before", [])
    ra = {(d["bag"], d["subsystem"]): d for d in diag.diagnostics.get("relations_after", [])}
    if rb:
        fig, ax = plt.subplots(figsize=(10, 4))
        labels, b_, a_ = [], [], []
        for d in rb:
            a = ra.get((d["bag"], d["subsystem"]))
            if not d["noise_rms"] or a is None or a["rms"] is None:
                continue
            labels.append(f"{d['bag']}\n{d['subsystem'][:10]}")
            b_.append(d["rms"] / d["noise_rms"])
            a_.append(a["rms"] / d["noise_rms"])
        x = np.arange(len(labels))
        ax.bar(x - 0.2, b_, 0.4, label="before", color="tab:red")
        ax.bar(x + 0.2, a_, 0.4, label="after", color="tab:blue")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_yscale("log")
        ax.set_xticks(x)
        ax.set_xticklabels(labels, fontsize=6, rotation=90)
        ax.set_ylabel("relation residual rms / noise rms")
        ax.legend()
        fig.tight_layout()
        path = os.path.join(out_dir, "relations.png")
        _save_png(fig, path)
        paths.append(path)
    # restoring force
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, tr in recordings:
        pr = R.prepare(tr, diag.plant_before, name)
        d = R.restoring_force_data(pr, 3000)
        if "deflection_m" in d:
            axes[0].plot(np.asarray(d["deflection_m"]) * 1e6, d["load_force_N"], ".", ms=1,
                         label=name)
        if "velocity_m_per_s" in d:
            axes[1].plot(np.asarray(d["velocity_m_per_s"]) * 1e3, d["drive_minus_load_N"],
                         ".", ms=1, label=name)
    axes[0].set_xlabel("x1 - x2 [um]")
    axes[0].set_ylabel("load force [N]")
    axes[1].set_xlabel("v1 [mm/s]")
    axes[1].set_ylabel("k_t I / N - F_t [N]")
    axes[0].legend(fontsize=6, markerscale=5)
    fig.suptitle("restoring-force plots (measured)")
    fig.tight_layout()
    path = os.path.join(out_dir, "restoring_force.png")
    _save_png(fig, path)
    paths.append(path)
    # ring-down
    rd = diag.diagnostics.get("ring_down", [])
    if rd:
        fig, ax = plt.subplots(figsize=(6, 4))
        for row in rd:
            for key, style in (("measured", "o"), ("before", "x"), ("after", "+")):
                pts = row.get(key) or []
                if pts:
                    ax.semilogx([p["amplitude_N"] for p in pts],
                                [p["frequency_hz"] for p in pts], style, ms=4,
                                label=f"{row['bag']} {key}")
        ax.set_xlabel("half-cycle amplitude of load force [N]")
        ax.set_ylabel("ring-down frequency [Hz]")
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = os.path.join(out_dir, "ring_down.png")
        _save_png(fig, path)
        paths.append(path)
    # frequency responses of the swept-sine recordings
    frs = diag.diagnostics.get("frequency_response", [])
    if frs:
        fig, axes = plt.subplots(len(frs), 1, figsize=(7, 2.4 * len(frs)), squeeze=False)
        for ax, row in zip(axes[:, 0], frs):
            coh = np.asarray(row["measured"]["coherence"])
            for key, style in (("measured", "k-"), ("before", "r--"), ("after", "b:")):
                fr = row.get(key)
                if fr and len(fr["magnitude_db"]) == len(coh):
                    # where the measurement is noise (coherence < 0.5) nothing is compared
                    mag = np.where(coh >= 0.5, fr["magnitude_db"], np.nan)
                    ax.semilogx(fr["frequency_hz"], mag, style, label=key)
            ax.set_ylabel("dB")
            ax.set_title(f"{row['bag']}: {row['output']} / {row['input']}", fontsize=8)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
        axes[-1, 0].set_xlabel("frequency [Hz]")
        fig.tight_layout()
        path = os.path.join(out_dir, "frequency_response.png")
        _save_png(fig, path)
        paths.append(path)
    return paths


def _save_png(fig, path: str) -> None:
    """Render, then write atomically (no half-written plot is ever left behind)."""
    import io

    import matplotlib.pyplot as plt

    from tvc_common.output import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
