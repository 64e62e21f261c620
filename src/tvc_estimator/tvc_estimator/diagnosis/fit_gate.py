"""The fit gate: closed-loop NRMSE before / after on the held-out blocks, and whether each
kept effect is material.

Every recording is re-simulated (:mod:`.resimulate`) with the model before and after; NRMSE
per signal is pooled over the held-out blocks. An effect the held-out statistical test keeps
(:mod:`.select`) stays in the model only if it passes the gate (:data:`GATE_GAIN`); the
rigid axis's diagnosis applies the same gain to its force balance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from tvc_common.trace import Trace
from tvc_estimator.diagnosis.context import Context
from tvc_estimator.diagnosis.library import Candidate
from tvc_estimator.diagnosis.model_floor import closed_loop
from tvc_estimator.diagnosis.resimulate import OUTPUT_SIGNALS, pooled_nrmse
from tvc_estimator.diagnosis.select import Selection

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


def reductions(before: Dict[str, float], after: Dict[str, float]) -> Dict[str, float]:
    """Relative NRMSE reduction per key, ``(before - after) / before``."""
    return {k: (before[k] - after[k]) / before[k] for k in before
            if k in after and before[k] > 0}


def gate_passes(red: Dict[str, float], red_own_relation: Optional[float] = None,
                red_relations: Optional[Dict[str, float]] = None) -> bool:
    """The fit gate on held-out NRMSE reductions (see :data:`GATE_GAIN`)."""
    gains = list(red.values()) + ([red_own_relation] if red_own_relation is not None else [])
    worst = list(red.values()) + list((red_relations or {}).values())
    return bool(gains) and max(gains) >= GATE_GAIN and min(worst) >= -GATE_WORSEN


def signal_nrmse(ctx: Context, sims: Dict[str, Trace]) -> Dict[str, float]:
    """Closed-loop NRMSE per output signal, pooled over the recordings' held-out blocks
    (the start-up transient left out)."""
    out = {}
    for sig in OUTPUT_SIGNALS:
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
            v = pooled_nrmse(pairs)
            if math.isfinite(v):
                out[sig] = round(float(v), 6)
    return out


@dataclass
class GatedFit:
    """The closed-loop fit before/after and the gate's outcome (:func:`fit_and_gate`)."""

    plant_after: Any
    ctrl_after: Any
    sims: Dict[str, Dict[str, Trace]]      # "before" / "after": recording -> re-simulation
    fit: Dict[str, Any]                    # the contract's ``fit`` (+ ``relations``)
    gate: Dict[str, Any]                   # per kept effect: its reductions, kept or not
    below: List[Dict[str, Any]]            # effects below the gate (with their figures)


def fit_and_gate(ctx: Context, sel: Selection, plant, ctrl, plant_after, ctrl_after,
                 effects: List[Dict[str, Any]], shifted: Dict[str, Any], simulate_fit: bool,
                 before: Optional[Dict[str, Trace]] = None) -> GatedFit:
    """The closed loop before / after, NRMSE per signal on the held-out blocks, and the fit
    gate: every kept effect is judged marginally (:func:`_gate_each`); those below it are
    demoted (:func:`_demote`: out of ``effects`` - changed in place, as is ``shifted`` - and
    of the model) and the model after is re-simulated. Without ``simulate_fit`` nothing is
    re-simulated and every effect stays. The relations' one-step NRMSE before / after go
    beside the closed loop's (``fit["relations"]``). ``before``: the closed loop of
    ``plant``/``ctrl`` if already run."""
    sims: Dict[str, Dict[str, Trace]] = {"before": {}, "after": {}}
    fit_out: Dict[str, Any] = {"before": {}, "after": {}, "held_out": True}
    gate: Dict[str, Any] = {}
    below: List[Dict[str, Any]] = []
    rel_before = ctx.relation_nrmse(plant, ctrl, ctx.available)
    rel_after = ctx.relation_nrmse(plant_after, ctrl_after, ctx.available)
    if simulate_fit:
        sims["before"] = before if before is not None else closed_loop(ctx, plant, ctrl)
        fit_out["before"] = signal_nrmse(ctx, sims["before"])
        if sel.kept:
            sims["after"] = closed_loop(ctx, plant_after, ctrl_after)
            fit_out["after"] = signal_nrmse(ctx, sims["after"])
            demoted = _gate_each(ctx, sel.kept, plant, ctrl, plant_after, ctrl_after,
                                 fit_out, rel_before, rel_after, gate)
            if demoted:
                plant_after, ctrl_after = _demote(demoted, sel.kept, plant, ctrl, plant_after,
                                                  ctrl_after, effects, shifted, gate, below)
                if any(e["name"] != "unexplained" for e in effects):
                    sims["after"] = closed_loop(ctx, plant_after, ctrl_after)
                    fit_out["after"] = signal_nrmse(ctx, sims["after"])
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
    return GatedFit(plant_after, ctrl_after, sims, fit_out, gate, below)


def _gate_each(ctx: Context, kept: Sequence[Candidate], plant, ctrl, plant_after, ctrl_after,
               fit_out: Dict[str, Any], rel_before: Dict[str, float],
               rel_after: Dict[str, float], gate: Dict[str, Any]) -> List[Candidate]:
    """Each kept effect against the model with all kept effects but it (one effect: the
    model before): its reductions into ``gate``; returns those below the gate."""
    demoted = []
    for cand in kept:
        if len(kept) == 1:
            n_without, r_without = fit_out["before"], rel_before
        else:
            wo = without_effect(plant_after, ctrl_after, cand, plant, ctrl,
                                [c for c in kept if c is not cand])
            n_without = signal_nrmse(ctx, closed_loop(ctx, *wo))
            r_without = ctx.relation_nrmse(*wo, ctx.available)
        red = reductions(n_without, fit_out["after"])
        red_rel = reductions(r_without, rel_after)
        own = [red_rel[s] for s in cand.relations if s in red_rel]
        ok = gate_passes(red, max(own) if own else None, red_rel)
        gate[cand.key] = {"kept": ok, "nrmse_without": n_without,
                          "reduction": {k: round(v, 4) for k, v in red.items()},
                          "relation_reduction": {k: round(v, 4)
                                                 for k, v in red_rel.items()}}
        if not ok:
            demoted.append(cand)
    return demoted


def _demote(demoted: Sequence[Candidate], kept: Sequence[Candidate], plant, ctrl, plant_after,
            ctrl_after, effects: List[Dict[str, Any]], shifted: Dict[str, Any],
            gate: Dict[str, Any], below: List[Dict[str, Any]]):
    """The effects below the gate out of the model (their linked parameters too, unless a
    kept effect shares them) and out of ``effects`` into ``below``, their evidence saying
    why; returns the model after."""
    remaining = [c for c in kept if c not in demoted]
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
    return plant_after, ctrl_after
