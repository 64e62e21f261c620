"""Small shifts of the linear parameters, re-estimated before any effect is looked for.

A model whose viscous damping or spring rate is a few percent off leaves structure in the
relations that read them (b1: the actuator's force balance; k: the transmission; b2: the
pendulum's balance), and a candidate effect with a linked linear parameter would soak it up
and be reported as missing physics. So the diagnosis first fits the linear parameters the
recordings inform (b1, k, b2 attached, b2 detached when a detached run is there, the
brace's stiffness when a braced one is) jointly on
the held-in blocks of their relations (:func:`tvc_estimator.diagnosis.fit.fit`, the same
fit and intervals as the candidates'), takes each value whose 95 % interval excludes the
model's, and looks for effects from that model. What changed is reported as
``fit.updated_parameters`` in the contract JSON, each with its ci95 (the effect vocabulary is
unchanged).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from tvc_estimator.diagnosis.context import Context
from tvc_estimator.diagnosis.fit import FitResult, fit
from tvc_estimator.diagnosis.library import Candidate, Param

#: The linear parameters re-estimated, with the relation each is read from (fit-space
#: bounds wide: a shift beyond a factor of a few is not a small shift, but the fit must not
#: be stopped by a bound before the interval shows it).
LINEAR_PARAMETERS = (
    (Param("b1", "N s/m", 0.0, 1e7), "actuator_mechanics"),
    (Param("spring_rate", "N/m", 1e5, 1e9), "transmission"),
    (Param("b2", "N s/m", 0.0, 1e7), "pendulum"),
    # log-scaled and above 0: 0 means "= b2" in the plant, a jump the fit must not cross
    (Param("b2_detached", "N s/m", 1e-2, 1e7, "log"), "pendulum"),
    # how the brace holds the pendulum: a wooden brace's stiffness is known to tens of %
    (Param("brace_stiffness", "N/m", 1e5, 1e11, "log"), "pendulum"),
)


@dataclass
class LinearUpdate:
    """The model with its shifted linear parameters re-estimated, and what changed."""

    plant: Any
    #: field -> {"from", "to", "unit", "ci95", "shifted"} for every parameter fitted
    parameters: Dict[str, Dict[str, Any]] = field(default_factory=dict)
    fit: Optional[FitResult] = None

    @property
    def shifted(self) -> Dict[str, Dict[str, Any]]:
        """The parameters whose 95 % interval excludes the model's value."""
        return {k: v for k, v in self.parameters.items() if v["shifted"]}


def informed_parameters(ctx: Context) -> List[Param]:
    """The linear parameters the recordings inform: their relation available, b2 on an
    attached recording with a pendulum position, b2_detached on a detached one."""
    attached = any(pr.attached and pr.x2 is not None for pr in ctx.preps)
    detached = any(pr.plant.attachment == "detached" and pr.x2 is not None
                   for pr in ctx.preps)
    braced = any(pr.plant.attachment == "braced" and pr.x2 is not None and pr.Ft is not None
                 for pr in ctx.preps)
    out = []
    for p, relation in LINEAR_PARAMETERS:
        if relation not in ctx.available:
            continue
        if p.field == "b2" and not attached:
            continue
        if p.field == "b2_detached" and not detached:
            continue
        if p.field == "brace_stiffness" and not braced:
            continue
        out.append(p)
    return out


def update_linear(ctx: Context, plant, ctrl) -> LinearUpdate:
    """Re-estimate the linear parameters the recordings inform (module docstring)."""
    params = informed_parameters(ctx)
    if not params:
        return LinearUpdate(plant)
    relations = tuple(sorted({rel for p, rel in LINEAR_PARAMETERS if p in params}))
    pseudo = Candidate("linear_parameters", "", "model", relations, (), (), tuple(params),
                       description="the model's linear parameters")
    start = {}
    if any(p.field == "b2_detached" for p in params) and not plant.b2_detached > 0:
        start["b2_detached"] = plant.b2          # 0 means "= b2": start from what it means
    fr = fit(ctx, plant, ctrl, [pseudo], start=start)
    changes: Dict[str, float] = {}
    report: Dict[str, Dict[str, Any]] = {}
    for j, p in enumerate(fr.params):
        before = float(getattr(plant, p.field))
        if p.field == "b2_detached" and not before > 0:
            before = float(plant.b2)
        value = float(fr.x[j])
        ci = fr.ci[j]
        # an estimate on a fit-space bound has no interval worth the name: the data do not
        # inform the parameter (a damping buried in the pot's noise), it is not a shift
        at_bound = min(abs(value - p.lo), abs(value - p.hi)) <= 1e-6 * max(abs(value), 1e-12)
        if at_bound or (ci is not None and not ci[1] > ci[0]):
            ci = None
        shifted = ci is not None and not (ci[0] <= before <= ci[1])
        if shifted:
            changes[p.field] = value
        report[p.field] = {"from": before, "to": value if shifted else before,
                           "estimate": value, "unit": p.unit,
                           "ci95": None if ci is None else [float(ci[0]), float(ci[1])],
                           "shifted": bool(shifted)}
    return LinearUpdate(plant.with_(**changes) if changes else plant, report, fr)
