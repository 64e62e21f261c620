"""The diagnosis end to end, and what it hands back: the contract JSON and the updated
parameters file (the figures: :mod:`.plots`).

:func:`diagnose` runs: prepare the recordings -> re-estimate the linear parameters that
shifted (:mod:`.linear_update`) -> localise the baseline model's residuals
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
     "fit": {"before": {SIGNAL: nrmse}, "after": {SIGNAL: nrmse}, "held_out": true,
             "updated_parameters": {FIELD: {"from", "to", "estimate", "unit", "ci95",
                                            "shifted"[, "refit_with"]}}}}

plus ``diagnostics`` (whiteness, cross-correlation with the inputs, residual spectra peaks,
ring-down frequency against amplitude, the selection's trials, the fit gate:
:mod:`.diagnostics`, :mod:`.fit_gate`) - extra keys, never in place of the contract's.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from tvc_common.errors import UnusableInput
from tvc_common.params_file import CONTROLLER_SECTION, PLANT_SECTION, write_params_file
from tvc_common.progress import Progress
from tvc_common.trace import Trace
from tvc_estimator.diagnosis.context import Context
from tvc_estimator.diagnosis.diagnostics import standard_diagnostics
from tvc_estimator.diagnosis.fit import contract_with_ci
from tvc_estimator.diagnosis.fit_gate import (
    GATE_GAIN,
    GATE_WORSEN,
    fit_and_gate,
    signal_nrmse,
)
from tvc_estimator.diagnosis.library import CANDIDATES, Candidate, observable
from tvc_estimator.diagnosis.linear_update import update_linear
from tvc_estimator.diagnosis.localise import Located, localise
from tvc_estimator.diagnosis.model_floor import closed_loop, relation_floors
from tvc_estimator.diagnosis.prepared import prepare
from tvc_estimator.diagnosis.relations.controller import command_events
from tvc_estimator.diagnosis.select import (
    STAT_MIN,
    STAT_PER_PARAM,
    Selection,
    forward_select,
    leftover_structure,
)


@dataclass
class Diagnosis:
    """What :func:`diagnose` hands back: the contract's parts, the selection, the model
    before and after, the diagnostics, the re-simulations and the timings."""

    verdict: str
    located: List[Located]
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
        """The diagnosis contract: verdict, located windows, effects and fit, with the
        diagnostics unless ``with_diagnostics`` is False."""
        out = {"verdict": self.verdict,
               "located": [w.contract() for w in self.located],
               "effects": self.effects,
               "fit": self.fit}
        if with_diagnostics:
            out["diagnostics"] = self.diagnostics
        return out


#: The diagnosis's stages in order and their wall seconds per recording, measured (three
#: reference-rig recordings, braced, ring_down and step, ``--jobs 1``, this 2-core machine;
#: the selection is most of it): the weights of the time left a progress display shows.
STAGE_SECONDS = {"prepare": 0.30, "linear update": 0.27, "model floors": 0.11,
                 "localise": 0.05, "selection": 1.48, "fit gate": 0.05}


class _Stages:
    """``stage(name)``: the stage under way is done and ``name`` begins (None: the last is
    done), on a :class:`~tvc_common.progress.Progress` (or nothing without one)."""

    def __init__(self, progress: Optional[Progress], recordings: int):
        self.progress = progress
        self.recordings = max(1, recordings)
        self.running: Optional[str] = None

    def __call__(self, name: Optional[str]) -> None:
        if self.progress is None:
            return
        if self.running is not None:
            self.progress.done(self.running)
        self.running = name
        if name is not None:
            self.progress.start(name, work=STAGE_SECONDS[name] * self.recordings)


def diagnose(recordings: Sequence[Tuple[str, Trace]], plant, ctrl, block: float = 0.3,
             holdout: str = "blocks", max_effects: int = 3,
             candidates: Sequence[Candidate] = CANDIDATES, simulate_fit: bool = True,
             log: Optional[Callable[[str], None]] = None, jobs: int = 1,
             progress: Optional[Progress] = None, scheduler: Optional[str] = None
             ) -> Diagnosis:
    """Compare ``recordings`` with the model (``plant``, ``ctrl``); see the module docstring.
    ``jobs``: worker processes for the closed-loop re-simulations, ``scheduler``: a Dask
    scheduler's address for them instead (the result is the same).
    ``progress``: told of each stage (:data:`STAGE_SECONDS`) as it starts and ends.

    Raises :class:`tvc_common.errors.UnusableInput` for recordings that cannot be used.
    """
    say = log or (lambda s: None)
    stage = _Stages(progress, len(recordings))
    t0 = time.perf_counter()
    stage("prepare")
    ctx = _context(recordings, plant, ctrl, block, holdout, jobs, scheduler)
    timings = {"prepare": time.perf_counter() - t0}
    say(f"{len(ctx.preps)} recordings, relations: {', '.join(ctx.available)}; noise: current "
        f"{ctx.noise.current:.3g} A, load {ctx.noise.load:.3g} N")

    # small shifts of the linear parameters first: re-estimated, not reported as physics
    t1 = time.perf_counter()
    stage("linear update")
    lin = update_linear(ctx, plant, ctrl)
    start = lin.plant
    timings["linear_update"] = time.perf_counter() - t1
    if lin.shifted:
        say("linear parameters re-estimated: " + ", ".join(
            f"{k} {v['from']:.5g} -> {v['to']:.5g} {v['unit']}"
            for k, v in lin.shifted.items()))

    # the model's own response under every recording's inputs: each relation's floor on
    # it joins the noise levels (and it is the fit gate's "before")
    t1 = time.perf_counter()
    stage("model floors")
    start_sims = closed_loop(ctx, start, ctrl) if simulate_fit else None
    floors = relation_floors(ctx, start, ctrl, start_sims) if start_sims else {}
    timings["floors"] = time.perf_counter() - t1

    t1 = time.perf_counter()
    stage("localise")
    located, summaries = localise(ctx, start, ctrl)
    timings["localise"] = time.perf_counter() - t1
    say(f"located {len(located)} windows")

    t1 = time.perf_counter()
    stage("selection")
    sel = forward_select(ctx, start, ctrl, observable(candidates, ctx.period), max_effects,
                         log=say,
                         linked_from=plant if lin.shifted else None)
    timings["select"] = time.perf_counter() - t1

    plant_after, ctrl_after, shifted = _revert_unshifted(sel, start, ctrl)
    effects: List[Dict[str, Any]] = [
        {"name": cand.name, "where": cand.where,
         "parameters": contract_with_ci(sel.final_fit, cand),
         "evidence": _evidence(ctx, sel, cand, located)} for cand in sel.kept]

    # closed loop before / after, NRMSE per signal on the held-out blocks; the fit gate
    # judges each effect against the model with the linear update (the update is not the
    # effect's); "before" is the model as given
    t1 = time.perf_counter()
    stage("fit gate")
    gated = fit_and_gate(ctx, sel, start, ctrl, plant_after, ctrl_after, effects, shifted,
                         simulate_fit, before=start_sims)
    # what no candidate explains, judged on the model after against its own floors
    after_sims = gated.sims.get("after")
    if simulate_fit and after_sims and after_sims is not start_sims:
        floors = relation_floors(ctx, gated.plant_after, gated.ctrl_after, after_sims)
    effects += _unexplained(ctx, sel, gated.plant_after, gated.ctrl_after, summaries)
    linked_by: Dict[str, List[str]] = {}
    for cand in sel.kept:
        for p in cand.linked:
            linked_by.setdefault(p.field, []).append(cand.name)
    gated.fit["updated_parameters"] = final_linear_parameters(
        lin.parameters, gated.plant_after, shifted, linked_by)
    if lin.shifted and simulate_fit:
        gated.fit["linear_update"] = dict(gated.fit["before"])
        gated.sims["before"] = closed_loop(ctx, plant, ctrl)
        gated.fit["before"] = signal_nrmse(ctx, gated.sims["before"])
    verdict = "mismatch" if effects else "consistent"
    if verdict == "consistent":
        located = []
    timings["closed_loop"] = time.perf_counter() - t1
    timings["total"] = time.perf_counter() - t0

    diagnostics = standard_diagnostics(ctx, plant, ctrl, gated.plant_after, gated.ctrl_after,
                                       summaries, sel, gated.sims, shifted)
    diagnostics["fit_gate"] = {"gain_min": GATE_GAIN, "worsen_max": GATE_WORSEN,
                               "effects": gated.gate}
    diagnostics["below_fit_gate"] = gated.below
    diagnostics["relation_floors"] = {k: round(v, 9) for k, v in floors.items()}
    diagnostics["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    stage(None)
    return Diagnosis(verdict, located, effects, gated.fit, sel, plant, gated.plant_after, ctrl,
                     gated.ctrl_after, diagnostics, gated.sims, timings)


#: Command-departure events listed in the contract over all recordings, largest first.
COMMAND_EVENTS_LISTED = 10

#: The slowest logging the diagnosis reads [Hz]: its relations resolve the pendulum's
#: loaded resonance (~27 Hz) and the ring-down with ~7 samples per period at the mode's
#: upper search bound, the motor electrics' L/R (0.8 ms) with a sample per time constant.
MIN_SAMPLE_RATE = 400.0


def _context(recordings: Sequence[Tuple[str, Trace]], plant, ctrl, block: float,
             holdout: str, jobs: int = 1, scheduler: Optional[str] = None) -> Context:
    """The recordings prepared (one sample period, any multiple or fraction of the model's
    control period) and their fitting context."""
    if not recordings:
        raise UnusableInput("no recordings given")
    preps = [prepare(tr, plant, name) for name, tr in recordings]
    periods = {round(pr.T, 12) for pr in preps}
    if len(periods) > 1:
        raise UnusableInput(f"recordings have different sample periods: {sorted(periods)} s; "
                            "diagnose each logging rate apart, or read them onto one grid "
                            "(load_recording(..., period=...))")
    rate = 1.0 / preps[0].T
    if rate < MIN_SAMPLE_RATE:
        raise UnusableInput(f"recordings are sampled at {rate:g} Hz; the diagnosis needs "
                            f"{MIN_SAMPLE_RATE:g} Hz or more (the pendulum's resonance and "
                            "the motor electrics are not observable below): log at 1 kHz")
    return Context(preps, plant, ctrl, block=block, holdout=holdout, jobs=jobs,
                   scheduler=scheduler)


def _unexplained(ctx: Context, sel: Selection, plant_after, ctrl_after,
                 summaries: List[Dict[str, Any]]) -> List[Dict[str, Any]]:
    """``unexplained`` effects: leftover structure no candidate explains, per subsystem
    (what a kept effect's model leaves in its own relations is not, when it is small against
    what the effect fixed); ``sel.unexplained`` gets the items."""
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
    effects = []
    for sub, items in unexplained.items():
        bags = ", ".join(sorted({it["bag"] for it in items}))
        detail = "; ".join(f"{it['bag']}: {it['detail']}" for it in items[:3])
        eff = {"name": "unexplained", "where": sub, "parameters": {},
               "evidence": f"residual structure left in {sub} ({bags}) that no candidate "
                           f"explains: {detail}"}
        if sub == "controller":
            # an input the recorded commands hold beyond the model: where it acts, by its
            # events over every recording (not only the held-out blocks the test used)
            events, said = _command_events(ctx, plant_after, ctrl_after)
            if events:
                eff["events"] = events
                eff["evidence"] += f"; over all recordings {said}"
        effects.append(eff)
    sel.unexplained = [it for items in unexplained.values() for it in items]
    return effects


def _command_events(ctx: Context, plant, ctrl) -> Tuple[List[Dict[str, Any]], str]:
    """The controller relation's events on every recording (largest first, each with its
    bag), and a phrase with their count and the largest."""
    events: List[Dict[str, Any]] = []
    for i, rel in ctx.relations(plant, ctrl, ["controller"]).get("controller", []):
        found, _ = command_events(rel, rel.valid, ctx.sigma_at(i, "controller"))
        events += [dict(e, bag=ctx.preps[i].name) for e in found]
    events.sort(key=lambda e: -abs(e["peak_A"]))
    if not events:
        return [], ""
    big = ", ".join(f"{e['peak_A']:+.3g} A in {e['bag']} at t = {e['t_peak_s']:.3f} s"
                    for e in events[:3])
    return events[:COMMAND_EVENTS_LISTED], f"{len(events)} event(s), the largest {big}"


def _evidence(ctx: Context, sel: Selection, cand: Candidate, located: List[Located]) -> str:
    """The kept effect's evidence: its held-out test, and where its relations were located."""
    tr = next((t for t in reversed(sel.trials) if t.candidate.key == cand.key and t.passed),
              None)
    parts = []
    if tr is not None:
        parts.append(f"held-out residual of {', '.join(tr.fit.extra['subsystems'])} "
                     f"reduced {100 * tr.gain:.1f}% ({100 * min(tr.share, 9.99):.0f}% of its "
                     f"excess over the noise; test statistic {tr.stat:.0f} against "
                     f"{STAT_PER_PARAM * tr.n_params + STAT_MIN:.0f} for {tr.n_params} "
                     f"parameter(s))")
    where = sorted({(w.bag, w.regime) for w in located if w.subsystem in cand.relations})
    if where:
        regimes = sorted({r for _, r in where})
        bags = sorted({b for b, _ in where})
        parts.append(f"located in {', '.join(regimes)} windows of {', '.join(bags)}")
    return "; ".join(parts) if parts else "kept by held-out selection"


def final_linear_parameters(updated: Dict[str, Dict[str, Any]], plant_final,
                            refit: Dict[str, Dict[str, Any]],
                            linked_by: Dict[str, List[str]]) -> Dict[str, Dict[str, Any]]:
    """``fit.updated_parameters`` as the final model has them. The linear update runs before
    any effect is looked for, so an effect that acts like a linear term (Coulomb friction
    on a slow triangle looks like extra viscous damping) is first taken up by it; a kept
    effect whose candidate links that parameter re-fits it jointly (``refit``, from
    :func:`_revert_unshifted`). Such a parameter reports the joint fit's value and interval,
    ``shifted`` judged against the model as given, and ``refit_with`` the effects; the
    others are the linear update's."""
    out = {}
    for name, entry in updated.items():
        entry = dict(entry)
        final = float(getattr(plant_final, name))
        joint = refit.get(name)
        if joint is not None and final == joint["to"]:
            lo, hi = joint["ci95"]
            entry.update(to=final, estimate=final, ci95=[lo, hi],
                         shifted=not (lo <= entry["from"] <= hi),
                         refit_with=sorted(set(linked_by.get(name, []))))
        elif final != entry["to"]:
            entry["to"] = final          # what the final model holds, whatever set it
        out[name] = entry
    return out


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


# ------------------------------------------------------------------------------------------
# the updated parameters file
# ------------------------------------------------------------------------------------------

def write_params(path: str, diag: Diagnosis, controller_values: Dict[str, Any],
                 source: str = "") -> None:
    """The updated parameters YAML (plant + controller), with which the plant simulation
    reproduces the recordings: fitted effects, re-estimated linear parameters where they
    shifted, and the sensors' estimated noise and current offset."""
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
