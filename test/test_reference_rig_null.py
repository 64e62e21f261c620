"""A null campaign from the independent reference rig (bench/reference_rig: RK4 at 10x the
5 kHz loop, an analog current loop, 1 kHz logging, linear parameters a few percent off its
build sheet, its own sensors), read through the bag reader, estimated and diagnosed blind
against the rig's as-built model file (issue 11, "done when"): the diagnosis says
``consistent`` with no effect, and the estimator's 95 % intervals hold the rig's drawn
parameters. The labels are read only after both have answered.

Here, not in src/tvc_estimator/test: it needs bench/ (the repository root).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bench.reference_rig.asbuilt import MODEL_FILE, write_model_file
from bench.reference_rig.campaign import make_campaign, rig_sheet
from bench.reference_rig.controller import ControllerBuild, Gains
from bench.reference_rig.sensors import SensorSpec
from tvc_estimator.diagnosis.relations.controller import controller_prediction
from tvc_estimator.diagnosis.report import _context
from tvc_estimator.model.paper_params import load_models

ROOT = Path(__file__).resolve().parents[1]
SEED = 1


@pytest.fixture(scope="module")
def null_campaign(tmp_path_factory):
    """The rig's command line, as a user runs it: bags, rig.yaml, labels apart."""
    base = tmp_path_factory.mktemp("reference_null")
    out, labels = base / "campaign", base / "labels"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    subprocess.run([sys.executable, "-m", "bench.reference_rig", "--out", str(out),
                    "--labels", str(labels), "--seed", str(SEED), "--null", "--jobs", "2",
                    "--quiet"], cwd=ROOT, env=env, check=True, timeout=300)
    return out, labels / "labels.json"


def _recordings(out: Path):
    return sorted(str(p) for p in out.iterdir() if p.is_dir())


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_null_from_the_reference_rig_is_consistent_and_estimated_within_intervals(
        null_campaign):
    from bench.bench_reference_estimator import COMPARED, estimate_blind
    from tvc_estimator.apps.diagnose import diagnose_pendulum

    out, labels_file = null_campaign
    params, run_errors = estimate_blind(str(out))
    result = diagnose_pendulum(_recordings(out), str(out / MODEL_FILE), jobs=2)
    contract = result.contract()
    # the truth, read only now
    truth = json.loads(labels_file.read_text())["expected_estimates"]

    assert contract["verdict"] == "consistent", contract["effects"]
    assert contract["effects"] == []
    # not even a significant effect held back by the fit gate
    assert result.diagnosis.diagnostics.get("below_fit_gate", []) == []
    # the one run the suite has no experiment for is refused in one line, naming the way
    # out; nothing else is
    assert [e for e in run_errors if "experiment 'step' not recognised" not in e] == [], \
        run_errors
    for estimate, label in COMPARED.items():
        lo, hi = params[estimate]["ci95"]
        assert lo <= truth[label] <= hi, (estimate, params[estimate], truth[label])
    # the linear parameters the rig drew off its sheet are re-estimated, not called effects
    moved = contract["fit"]["updated_parameters"]
    assert moved["b1"]["to"] == pytest.approx(truth["b1"], rel=0.03)
    assert moved["spring_rate"]["to"] == pytest.approx(truth["spring_rate"], rel=0.03)


@pytest.mark.slow
def test_the_noise_between_1khz_samples_of_a_5khz_loop_is_predicted(tmp_path, as_read):
    """The controller re-run on a 1 kHz log of the 5 kHz loop misses the sensor noise the
    controller saw between logged samples; the DFF washout passes it. The noise the
    diagnosis expects there (drawn with its correlation) matches what the recording
    leaves, on the rig's DFF-on stepped sine. Drawn independently per instant with the same
    rms, the prediction was 0.70x the residual."""
    camp = make_campaign(SEED, None, only=("stepped_sine_dff_on",))
    name, samples, desc = camp.recordings[0]
    model = tmp_path / MODEL_FILE
    write_model_file(str(model), rig_sheet(ControllerBuild(), SensorSpec(), Gains()))
    plant, ctrl, _ = load_models(str(model), require_plant=True)
    ctx = _context([(name, as_read(name, samples, desc))], plant, ctrl, 0.3, "blocks")
    pr = ctx.preps[0]
    assert not pr.at_control_rate
    r = (pr.Ic - controller_prediction(pr, ctrl))[pr.skip:]
    ratio = ctx.sigma_at(0, "controller") / math.sqrt(float(np.mean(r ** 2)))
    assert 0.85 < ratio < 1.15, ratio
