"""The estimator on another rig's campaign: bench/reference_rig's recordings, with its own
experiment names, read as the bag reader reads them (its signals at their stamps, through
``trace_from_recording``; the bag file itself is left out: writing and reading it is 20 of
the 27 s), are each taken as the suite's experiment the rig's labels say they are, from what
they hold alone (no mapping file); the step is refused in one line; the stepped sine's
frequencies come out of its command.

Here, not in src/tvc_estimator/test: it needs bench/ (the repository root), which `colcon
test` does not put on the package's path.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.reference_rig.campaign import STEPPED_SINE_FREQUENCIES, SUITE_NAMES, make_campaign
from tvc_estimator.experiments.campaign import NEEDS, Run, UnusableRun, check_run, load_names
from tvc_estimator.experiments.recognise import SKIP, match_name

ROOT = Path(__file__).resolve().parents[1]
ONLY = ("triangle_5mms", "free_swing", "braced", "sweep", "stepped_sine_dff_off",
        "ring_down", "step")


@pytest.mark.slow
def test_reference_rig_recordings_recognised_from_what_they_hold(as_read):
    camp = make_campaign(3, None, only=ONLY, names="foreign")
    truth = camp.labels["recordings"]
    assert sorted(truth) == sorted(ONLY)
    seen = {}
    for name, samples, desc in camp.recordings:
        run = Run(name, as_read(name, samples, desc))
        assert run.experiment == truth[name]["experiment"]        # the rig's own name
        try:
            check_run(run)
        except UnusableRun as exc:
            seen[name] = str(exc)
            continue
        assert run.taken_as.why.startswith("recognised: ")
        seen[name] = run.taken_as
        assert run.experiment == truth[name]["suite_experiment"], run.taken_as.line(name)
        assert run.configuration == truth[name]["attachment"], run.taken_as.line(name)
    # the step is none of the suite's experiments: one line naming it and the way out
    assert isinstance(seen["step"], str) and "\n" not in seen["step"]
    assert seen["step"].startswith("step: experiment 'step' not recognised: position command")
    segs = seen["stepped_sine_dff_off"].profile["segments"]
    assert [f for f, _, _ in segs] == pytest.approx(STEPPED_SINE_FREQUENCIES, rel=1e-4)


def test_shipped_mapping_names_every_reference_rig_experiment():
    """The mapping file maps each of the rig's names to what the rig says it is (its step
    to skip: the suite has no step experiment)."""
    names = load_names(str(ROOT / "src/tvc_estimator/config/reference_rig_mapping.yaml"))
    for foreign, suite in SUITE_NAMES.items():
        expected = suite if suite in NEEDS else SKIP
        assert match_name(names, foreign, foreign)[1] == expected, foreign
