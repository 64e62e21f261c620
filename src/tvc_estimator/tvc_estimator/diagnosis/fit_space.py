"""Fit space: the parameters a joint fit varies, and the model at given values.

A candidate's fit-space parameters are plant (or controller) field values (whole control
periods for delays), so the fitted model *is* a parameters file; the optimiser works in
``u`` (log of log-scaled parameters, :func:`to_u`), scaled by the parameters' magnitude
(:func:`u_scale`).
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Optional, Sequence

from tvc_estimator.diagnosis.library import Candidate, Param


def active_params(cands: Sequence[Candidate], plant) -> List[Param]:
    """The joint fit-space parameters (unique fields; Coulomb asymmetry only with Coulomb)."""
    seen = set()
    out = []
    coulomb_on = plant.coulomb_friction > 0 or any(c.name == "coulomb_friction" for c in cands)
    for c in cands:
        for p in c.all_params:
            if p.field == "coulomb_asymmetry" and not coulomb_on:
                continue
            key = (p.on, p.field)
            if key in seen:
                continue
            seen.add(key)
            out.append(p)
    return out


def apply_params(plant, ctrl, cands: Sequence[Candidate], params: Sequence[Param],
                 x: Sequence[float], period: float, extra: Optional[Dict[str, Any]] = None):
    """The model with the candidates' fixed fields and the fit-space values ``x`` (whole
    periods converted to seconds), and ``extra`` plant fields; a static friction at or below
    the Coulomb friction is dropped (0: equal to it)."""
    pc: Dict[str, Any] = {}
    cc: Dict[str, Any] = {}
    for c in cands:
        pc.update(dict(c.fixed))
    for p, v in zip(params, x):
        v = float(v)
        if p.kind == "integer":
            v = float(int(round(v))) * period
        (pc if p.on == "plant" else cc)[p.field] = v
    if extra:
        pc.update(extra)
    if "static_friction" in pc and "coulomb_friction" in pc:
        if pc["static_friction"] <= pc["coulomb_friction"]:
            pc["static_friction"] = 0.0
    elif "coulomb_friction" in pc and plant.static_friction and \
            plant.static_friction < pc["coulomb_friction"]:
        pc["static_friction"] = 0.0
    new_plant = plant.with_(**pc) if pc else plant
    new_ctrl = ctrl.replace(**cc).validate() if cc else ctrl
    return new_plant, new_ctrl


def to_u(p: Param, v: float) -> float:
    """A field value in the optimiser's space (log for log-scaled parameters)."""
    return math.log(max(v, p.lo)) if p.kind == "log" else float(v)


def from_u(p: Param, u: float) -> float:
    """The field value of optimiser value ``u`` (inverse of :func:`to_u`)."""
    return math.exp(u) if p.kind == "log" else float(u)


def u_scale(p: Param, v: float) -> float:
    """The optimiser's scale of a linear parameter near ``v`` (1 for log parameters)."""
    if p.kind == "log":
        return 1.0
    return max(abs(v), 1e-3 * max(abs(p.lo), abs(p.hi), 1e-12), 1e-12)
