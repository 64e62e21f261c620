"""The closed loop re-run under every recording's inputs, and each relation's floor: what
the relation itself leaves on the model's own noise-free response.

A subsystem relation is the subsystem's equation discretised on the recording's samples;
the plant is integrated exactly at its own control period. On data the model made without
noise the two still differ a little (a current's mean over a sample, a velocity from a
quantised position, commands reconstructed between samples logged slower than the loop), and
a relation compared against sensor noise alone would call that structure. So, once per
diagnosis, the model is re-simulated under each recording's inputs, that response is
prepared like the recording (same sample times, the same velocity source), and each
relation's rms on it, times ``FLOOR_MARGIN``, is the recording's floor: its noise level
becomes ``sqrt(sensor noise^2 + floor^2)`` (:meth:`~.context.Context.sigma_at`). The same runs are
the fit gate's "before" (:func:`~.fit_gate.fit_and_gate`): nothing is simulated twice.
"""

from __future__ import annotations

import math
from typing import Dict

import numpy as np

from tvc_common.batch import failures, run_batch
from tvc_common.errors import UnusableInput
from tvc_common.trace import Trace
from tvc_estimator.diagnosis.context import Context
from tvc_estimator.diagnosis.prepared import prepare, smooth_velocity
from tvc_estimator.diagnosis.resimulate import resimulate
from tvc_estimator.model.closed_loop import warm_up

#: Below this many control steps in all, the re-simulations run in this process (a worker
#: pool's start, or a cluster's round trip, costs more than it saves).
PARALLEL_MIN_STEPS = 50_000


def _resimulate(args) -> Trace:
    return resimulate(*args)


def closed_loop(ctx: Context, plant, ctrl) -> Dict[str, Trace]:
    """Every recording re-simulated by ``plant``/``ctrl`` under its recorded inputs (the
    current-sensor offset estimated for that model); in ``ctx.jobs`` worker processes or on
    the Dask cluster of ``ctx.scheduler`` (:func:`tvc_common.batch.run_batch`), one
    recording each, when there is enough to do (the same deterministic runs). A run that
    fails raises its error, once the others have finished."""
    off = ctx.current_offset(plant)
    work = [(plant, ctrl, pr.trace, off, pr.inputs) for pr in ctx.preps]
    steps = sum(float(pr.t[-1]) / ctrl.period for pr in ctx.preps)
    jobs = min(int(ctx.jobs), len(work))
    if (jobs > 1 or ctx.scheduler) and steps >= PARALLEL_MIN_STEPS:
        if not ctx.scheduler:
            warm_up()     # the forked workers inherit the compiled kernels
        sims = run_batch(_resimulate, work, jobs=jobs, scheduler=ctx.scheduler, start="fork")
        for failed in failures(sims)[:1]:
            failed.reraise()
    else:
        sims = [_resimulate(w) for w in work]
    return {pr.name: sim for pr, sim in zip(ctx.preps, sims)}



#: The floor on the model's response stands for the recording's, whose details (an offset
#: estimated, a response a little off) differ: measured 1.4-1.6x on noise-free recordings
#: of the model itself.
FLOOR_MARGIN = 2.0


def relation_floors(ctx: Context, plant, ctrl, sims: Dict[str, Trace]) -> Dict[str, float]:
    """Each relation's floor per recording on the model's own response ``sims``
    (:func:`closed_loop` of ``plant``/``ctrl``), folded into the recordings' noise levels
    (``ctx.sigma_recording``, replacing an earlier model's floors); returns
    ``{"recording/relation": floor}`` for the diagnostics."""
    out: Dict[str, float] = {}
    # floors replace the previous model's: the noise levels start from the sensors' again
    ctx.sigma_recording = dict(ctx.sensor_sigma_recording)
    offset = ctx.current_offset(plant)        # the recordings' (the runs carry it too)
    for i, pr in enumerate(ctx.preps):
        sim = sims.get(pr.name)
        if sim is None:
            continue
        signals = {k: v for k, v in sim.signals.items() if k in pr.trace.signals}
        try:
            twin = prepare(Trace(t=pr.t, signals=signals, description=pr.trace.description),
                           plant, pr.name)
        except UnusableInput:
            continue
        twin.at_control_rate, twin.control_period = pr.at_control_rate, pr.control_period
        twin.mech_noise, twin.gap_hysteresis = 0.0, pr.gap_hysteresis
        twin.x2_smoothed = None
        if not pr.velocity_measured:
            twin.v1 = smooth_velocity(twin.x1, twin.T)
            twin.velocity_measured = False
        saved = ctx.preps[i]
        ctx.forget(i)
        ctx.preps[i] = twin
        try:
            for s in ctx.available:
                rel = ctx.relation(i, s, plant, ctrl, offset)
                if rel is None or not rel.valid.any():
                    continue
                r = rel.r[rel.valid]
                floor = FLOOR_MARGIN * float(np.sqrt(np.mean(r * r)))
                if not math.isfinite(floor) or floor <= 0:
                    continue
                out[f"{pr.name}/{s}"] = floor
                ctx.sigma_recording[(i, s)] = math.hypot(ctx.sigma_at(i, s), floor)
        finally:
            ctx.preps[i] = saved
            ctx.forget(i)
    return out
