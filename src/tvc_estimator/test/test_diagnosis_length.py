"""The verdict does not depend on the recording's length (issue 13 item 3): the same rig, the
same concealed 150 N Coulomb friction, a triangle recorded for one, two or four of its
periods, gives the same verdict, the same effects and the same fitted friction. (Before: a
150 N Coulomb friction kept at 15 s, dropped at 30 and 60 s, kept again at 120 s.)

The recordings come from our own plant, the model the diagnosis re-simulates: a regression
check of length invariance, not a proof of the diagnosis (that is the reference rig's
benchmark)."""

from __future__ import annotations

import pytest

from tvc_estimator.diagnosis import generator as G
from tvc_estimator.diagnosis.report import diagnose

COULOMB_N = 150.0


def _triangle(periods: int) -> G.Experiment:
    return G.Experiment("triangle", {"kind": "triangle", "mode": "position",
                                     "amplitude": 5e-3, "speed": 20e-3,
                                     "periods": 2 * periods, "t_start": 0.1},
                        0.2 + 2.0 * periods)


@pytest.mark.slow
def test_verdict_and_effect_are_the_same_at_every_length():
    plant, ctrl = G.model_parameters()
    seen = {}
    for periods in (1, 2, 4):
        traces, _ = G.make_case(5, ["coulomb_friction"], [COULOMB_N],
                                suite=(_triangle(periods),))
        d = diagnose(traces, plant, ctrl)
        length = float(traces[0][1].t[-1])
        effects = sorted((e["name"], e["where"]) for e in d.effects)
        coulomb = next((e["parameters"]["coulomb_N"]["value"] for e in d.effects
                        if e["name"] == "coulomb_friction"), None)
        seen[round(length, 1)] = (d.verdict, effects, coulomb)
    print(f"\nverdict, effects and fitted Coulomb friction by length [s]: {seen}")
    verdicts = {v for v, _, _ in seen.values()}
    assert verdicts == {"mismatch"}, seen
    assert len({tuple(e) for _, e, _ in seen.values()}) == 1, seen
    assert ("coulomb_friction", "actuator_mechanics") in next(iter(seen.values()))[1]
    fitted = [c for _, _, c in seen.values()]
    # each length's estimate holds the truth within 10 %, and they agree within 5 %
    assert all(c == pytest.approx(COULOMB_N, rel=0.10) for c in fitted), seen
    assert max(fitted) / min(fitted) < 1.05, seen
