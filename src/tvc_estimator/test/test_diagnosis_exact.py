"""Exact data is consistent (issue 11, item 8): a recording diagnosed against the very model
that made it, without any sensor noise, comes out ``consistent`` - the relations' own
discretisation error (their floor on the model's response) is not called structure - and an
effect in such a recording is still found."""

from __future__ import annotations

import pytest

from tvc_estimator.diagnosis import generator as G
from tvc_estimator.diagnosis.report import diagnose


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3, 4], ids=["seed3", "seed4"])
def test_noise_free_recordings_of_the_model_itself_are_consistent(seed):
    plant, ctrl = G.model_parameters()
    traces, _ = G.make_case(seed, [], [], suite=G.CI_SUITE, sensors={})
    d = diagnose(traces, plant, ctrl)
    assert d.verdict == "consistent", [(e["name"], e["where"], e["evidence"]) for e in d.effects]
    floors = d.diagnostics["relation_floors"]
    # the floors are the relations' discretisation error: small against what they compare
    assert floors and max(v for k, v in floors.items() if k.endswith("motor_electrics")) < 0.5


@pytest.mark.slow
def test_an_effect_in_noise_free_recordings_is_still_found():
    plant, ctrl = G.model_parameters()
    traces, labels = G.make_case(5, ["mount_backlash"], [20e-6], suite=G.CI_SUITE, sensors={})
    d = diagnose(traces, plant, ctrl)
    assert [e["name"] for e in d.effects] == ["mount_backlash"], d.effects
    width = d.effects[0]["parameters"]["width_m"]["value"]
    assert width == pytest.approx(20e-6, rel=0.2)
