"""Which effects to keep: held-out comparison, greedy forward selection, verdict.

Held-out data are contiguous blocks (:func:`.resimulate.block_masks`, default 0.3 s,
alternating per recording; or whole recordings with ``holdout="recordings"``), never
interleaved samples. Every candidate is fitted on the held-in blocks; it is judged on the
held-out blocks only.

The test
--------
With ``e0``/``e1`` the noise-normalised held-out residuals of the candidate's relations
before/after, ``dSSE = |e0|^2 - |e1|^2``. Under "the effect is absent" the fitted extra
parameters only fit noise, and the held-out ``dSSE`` is about ``-p`` (p extra parameters)
with a spread of a few ``sqrt(p)``, in units of the residual variance ``s1^2`` times the
integrated autocorrelation time ``tau`` of ``e1`` (coloured residuals carry fewer independent
samples). A candidate is kept when

* ``dSSE / (s1^2 tau) >= STAT_PER_PARAM * p + STAT_MIN`` (it explains more than its extra
  parameters can), and
* ``dSSE / |e0|^2 >= GAIN_MIN`` (a material share of the held-out residual energy), and
* ``dSSE / (|e0|^2 - n) >= EXCESS_SHARE_MIN``: it explains a good share of the residual
  energy *above the noise* (a candidate nibbling at what another effect's imperfect model
  leaves is not kept).

Costly candidates (the gear-backlash motor model) are fitted only where their relations'
held-in residual exceeds the noise level (``EXCESS_Z_MIN``); the vectorised ones always
are (a fitted signature is more sensitive than an energy test).

Greedy forward selection: each round fits every remaining candidate on top of the model so
far (after the first round only those that passed before or whose relations the last kept
effect changed), keeps the best (largest penalised held-out gain) if it passes, then re-fits
all kept effects jointly; it stops when no candidate passes or after ``MAX_EFFECTS``. The
ranking charges ``STAT_PER_PARAM`` per parameter, so a richer candidate (asymmetric vs.
plain Coulomb friction) that explains no more than a simpler one loses to it.

Calibration: on the benchmark's null cases (bench/bench_diagnosis.py) the largest statistic
of any candidate was ~7 (thresholds: 22, 32, 42 for 1, 2, 3 parameters).

Verdict: ``consistent`` when nothing is kept and no relation keeps significant structure;
otherwise ``mismatch`` - with the effect ``unexplained`` (``where`` = the subsystem) when a
relation still shows significant residual structure that no candidate explains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from tvc_estimator.diagnosis.context import Context
from tvc_estimator.diagnosis.fit import FitResult, fit
from tvc_estimator.diagnosis.library import CANDIDATES, Candidate, applicable
from tvc_estimator.diagnosis.relations.controller import how_it_differs
from tvc_estimator.diagnosis.signal_tools import integrated_time

STAT_PER_PARAM = 10.0
STAT_MIN = 12.0
GAIN_MIN = 0.001
#: a kept effect must explain this share of its relations' held-out excess over the noise
EXCESS_SHARE_MIN = 0.25
#: candidates are fitted only where the held-in residual exceeds the noise (z)
EXCESS_Z_MIN = 3.0
MAX_EFFECTS = 3
#: a relation whose residual is still this far above its noise after selection is flagged
UNEXPLAINED_Z = 12.0
UNEXPLAINED_EXCESS = 0.15


@dataclass
class Trial:
    """One candidate tried in one round: its fit and held-out figures."""

    candidate: Candidate
    fit: Optional[FitResult]
    d_sse: float
    stat: float
    gain: float
    tau: float
    n_params: int
    passed: bool
    round: int
    note: str = ""
    share: float = 0.0

    def summary(self) -> Dict[str, Any]:
        """This trial as a JSON-able row of the selection's diagnostics (figures rounded)."""
        return {"candidate": self.candidate.key, "round": self.round,
                "held_out_d_sse": round(self.d_sse, 3), "stat": round(self.stat, 3),
                "gain": round(self.gain, 6), "tau": round(self.tau, 3),
                "excess_share": round(self.share, 4), "n_params": self.n_params,
                "passed": self.passed, "note": self.note}


@dataclass
class Selection:
    """The selection's outcome: the model with the kept effects, their joint fit, every
    trial, and the leftover structure no candidate explains."""

    plant: Any
    ctrl: Any
    kept: List[Candidate]
    final_fit: Optional[FitResult]
    trials: List[Trial]
    unexplained: List[Dict[str, Any]] = field(default_factory=list)
    fits: Dict[str, FitResult] = field(default_factory=dict)

    @property
    def verdict(self) -> str:
        """``"mismatch"`` when an effect was kept or structure is left unexplained, else
        ``"consistent"``."""
        return "mismatch" if (self.kept or self.unexplained) else "consistent"


def _tau(ctx: Context, plant, ctrl, subs: Sequence[str]) -> float:
    """Sample-weighted integrated autocorrelation time of held-out residual segments."""
    num = den = 0.0
    for s, i, e in ctx.segments(plant, ctrl, subs, "out"):
        if len(e) < 20:
            continue
        num += integrated_time(e) * len(e)
        den += len(e)
    return num / den if den else 1.0


def compare(ctx: Context, base: Tuple[Any, Any], new: Tuple[Any, Any],
            subs: Sequence[str], n_params: int) -> Tuple[float, float, float, float, float]:
    """(dSSE, stat, gain, tau, share) of ``new`` against ``base`` on the held-out blocks."""
    e0 = ctx.vector(base[0], base[1], subs, "out")
    e1 = ctx.vector(new[0], new[1], subs, "out")
    if e0.size == 0 or e1.size != e0.size:
        return 0.0, -math.inf, 0.0, 1.0, 0.0
    # less the noise energy a mode adds by shaping the noise (see Context.noise_correction)
    raw0, raw1 = float(e0 @ e0), float(e1 @ e1)
    sse0 = raw0 - ctx.noise_correction(base[0], subs, "out")
    sse1 = raw1 - ctx.noise_correction(new[0], subs, "out")
    # ... but no credit beyond what the residual itself lost: a mode that makes the
    # relation's residual larger would otherwise pass on the noise it is predicted to add
    # (the reference rig's nulls fitted a 70 Hz mode of mass ratio 0.9 that way: the braced
    # pendulum's residual 186 -> 1301 N, "reduced" 21 % after the correction)
    d = min(sse0 - sse1, raw0 - raw1)
    tau = _tau(ctx, new[0], new[1], subs)
    s1 = max(sse1 / e1.size, 1e-12)
    stat = d / (s1 * tau)
    # share of the excess over the noise (each normalised sample's noise variance is 1);
    # where the excess itself is not significant the share is not a criterion
    excess = sse0 - e0.size
    if excess <= 3.0 * math.sqrt(2.0 * e0.size * tau):
        share = 1.0
    else:
        share = d / excess
    return d, stat, d / sse0 if sse0 > 0 else 0.0, tau, share


def passes(stat: float, gain: float, n_params: int, share: float = 1.0) -> bool:
    """The held-out test (see the module docstring)."""
    return (stat >= STAT_PER_PARAM * n_params + STAT_MIN and gain >= GAIN_MIN
            and share >= EXCESS_SHARE_MIN)


def excess_z(ctx: Context, plant, ctrl, subs: Sequence[str], part: str = "in") -> float:
    """How far the residuals of ``subs`` exceed their noise level (z, tau-corrected)."""
    segs = ctx.segments(plant, ctrl, subs, part)
    n = sum(len(e) for _, _, e in segs)
    if n == 0:
        return 0.0
    sse = sum(float(e @ e) for _, _, e in segs)
    tau = max(1.0, sum(integrated_time(e) * len(e) for _, _, e in segs if len(e) > 20) / n)
    return (sse - n) / math.sqrt(2.0 * n * tau)


def _rank(t: Trial) -> float:
    return t.stat - STAT_PER_PARAM * t.n_params


def forward_select(ctx: Context, plant, ctrl, candidates: Sequence[Candidate] = CANDIDATES,
                   max_effects: int = MAX_EFFECTS,
                   log: Optional[Callable[[str], None]] = None,
                   linked_from=None) -> Selection:
    """Greedy forward selection with joint re-fit (see the module docstring).

    ``linked_from``: the model whose values a candidate's linked linear parameters start
    from (the model as given, when ``plant`` has its linear parameters re-estimated: an
    effect's signature soaked up by a linear parameter is re-fitted jointly from there, so
    the grid over the effect's own parameter is not searched around the soaked-up value)."""
    say = log or (lambda s: None)
    cur_plant, cur_ctrl = plant, ctrl
    kept: List[Candidate] = []
    trials: List[Trial] = []
    fits: Dict[str, FitResult] = {}
    final: Optional[FitResult] = None
    prev_passed: set = set()
    for rnd in range(max_effects):
        round_trials: List[Trial] = []
        excess: Dict[Tuple[str, ...], float] = {}
        for cand in candidates:
            if any(k.key == cand.key for k in kept):
                continue
            if rnd > 0 and cand.key not in prev_passed and not (
                    set(cand.relations) & set(kept[-1].relations)):
                # its relations did not change since it failed: it would fail again
                continue
            if any(k.name == cand.name for k in kept) and cand.name != "time_delay":
                continue
            if not applicable(cand, cur_plant, cur_ctrl, ctx.available):
                continue
            subs_c = [s for s in cand.relations if s in ctx.available]
            key = tuple(subs_c)
            if cand.costly:
                if key not in excess:
                    excess[key] = excess_z(ctx, cur_plant, cur_ctrl, subs_c, "in")
                if excess[key] < EXCESS_Z_MIN:
                    # nothing left above the noise in the relations it would change
                    continue
            start = ({p.field: getattr(linked_from, p.field) for p in cand.linked
                      if p.on == "plant"} if linked_from is not None else None)
            try:
                fr = fit(ctx, cur_plant, cur_ctrl, [cand], start=start)
            except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
                round_trials.append(Trial(cand, None, 0.0, -math.inf, 0.0, 1.0, 0, False, rnd,
                                          f"fit failed: {exc}"))
                continue
            subs = fr.extra["subsystems"]
            n_p = len([p for p in fr.params])
            d, stat, gain, tau, share = compare(ctx, (cur_plant, cur_ctrl), (fr.plant, fr.ctrl),
                                                subs, n_p)
            tr = Trial(cand, fr, d, stat, gain, tau, n_p, passes(stat, gain, n_p, share), rnd,
                       share=share)
            round_trials.append(tr)
            say(f"  round {rnd} {cand.key:28s} stat {stat:10.1f} gain {gain:8.4f} "
                f"share {share:6.3f} tau {tau:5.2f} p {n_p} {'PASS' if tr.passed else ''}")
        trials.extend(round_trials)
        ok = [t for t in round_trials if t.passed]
        prev_passed = {t.candidate.key for t in ok}
        if not ok:
            break
        best = max(ok, key=_rank)
        kept.append(best.candidate)
        if len(kept) > 1:
            # joint re-fit of everything kept, from the values found so far
            try:
                joint = fit(ctx, best.fit.plant, best.fit.ctrl, kept)
                final = joint
            except (ValueError, np.linalg.LinAlgError):
                final = best.fit
        else:
            final = best.fit
        cur_plant, cur_ctrl = final.plant, final.ctrl
        fits[best.candidate.key] = best.fit
        say(f"  kept {best.candidate.key}")
    return Selection(cur_plant, cur_ctrl, kept, final, trials, fits=fits)


def leftover_structure(ctx: Context, plant, ctrl, subsystems: Optional[Sequence[str]] = None
                       ) -> List[Dict[str, Any]]:
    """Relations whose held-out residual still exceeds its noise level significantly."""
    out = []
    subs = subsystems or ctx.available
    for s, rows in ctx.relations(plant, ctrl, subs).items():
        if s == "controller" and ctx.controller_exact:
            for i, rel in rows:
                _, m_out = ctx.masks(i, rel.t)
                sel = rel.valid & m_out
                big = float(np.max(np.abs(rel.r[sel]))) if sel.any() else 0.0
                if big > 1e-3:
                    how = how_it_differs(ctx.preps[i],
                                         ctx.controller_prediction(i, ctrl, plant), sel)
                    out.append({"subsystem": s, "bag": ctx.preps[i].name, "z": math.inf,
                                "excess": big, "detail": f"current command differs by up to "
                                                         f"{big:.3g} A; the recorded command "
                                                         f"is {how}"})
            continue
        for i, rel in rows:
            sig2 = ctx.sigma_at(i, s) ** 2
            _, m_out = ctx.masks(i, rel.t)
            sel = rel.valid & m_out
            n = int(sel.sum())
            if n < 50:
                continue
            r = rel.r[sel]
            ms = float(r @ r) / n
            tau = integrated_time(r / math.sqrt(sig2))
            excess = ms / sig2 - 1.0
            z = excess * math.sqrt(n / (2.0 * max(tau, 1.0)))
            if z >= UNEXPLAINED_Z and excess >= UNEXPLAINED_EXCESS:
                detail = (f"residual {math.sqrt(ms):.3g} {rel.unit} rms against noise "
                          f"{math.sqrt(sig2):.3g}")
                if s == "controller":
                    detail += "; the recorded command is " + how_it_differs(
                        ctx.preps[i], ctx.controller_prediction(i, ctrl, plant), sel)
                out.append({"subsystem": s, "bag": ctx.preps[i].name, "z": z,
                            "excess": excess, "detail": detail})
    return out
