"""The estimation chain on in-process recordings with the issue's sensor imperfections."""
import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from tvc_common.trace import save_trace
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.experiments.campaign import (
    Run,
    analyse_run,
    estimate_campaign,
    estimate_parameters,
    load_design_data,
    load_runs,
    updated_model,
)
from tvc_estimator.experiments.protocols import (
    decrement_protocol,
    friction_protocols,
    resonance_protocol,
    reversal_protocol,
    spring_braced_protocol,
)
from tvc_estimator.experiments.result import ExperimentError
from tvc_estimator.model.closed_loop import simulate
from tvc_plant_sim.parameters import PlantParameters

# every test here runs the estimation chain on seconds of simulated recordings
pytestmark = pytest.mark.slow

C = ControllerParameters.from_mapping(paper_controller_values())
# current noise 0.5 % of 30 A rms + 0.3 A offset, load cell 0.2 % of 20 kN, 12-bit resolver
NOISY = dict(current_noise=0.15, current_offset=0.3, load_noise=40.0, resolver_bits=12,
             position_noise=5e-6)
DESIGN = dict(J_m=4.9e-5, J_g1=3.36e-6, J_s=1.8e-4, J_g2=2.0e-5, n1=15, n2=77, lead=5.08e-3,
              J_p=PlantParameters().J_p, d1=0.5, m_p=150.0, d_cg=0.6)


def record(truth, protocols, seed=0):
    runs = []
    for i, p in enumerate(protocols):
        tr = simulate(truth.with_(**p.rig, seed=seed + i), C, Profile.from_spec(p.profile),
                      p.duration, hammer=p.hammer)
        tr.description = p.describe()
        runs.append(Run(f"{p.experiment}[{i}]", tr))
    return runs


@pytest.fixture(scope="module")
def paper_rig_report():
    truth = PlantParameters(**NOISY)
    protos = friction_protocols() + [decrement_protocol(), spring_braced_protocol(),
                                     resonance_protocol()]
    return truth, estimate_parameters(record(truth, protos), PlantParameters(), DESIGN)


def test_paper_rig_overdamped_swing_falls_back_to_the_load_cell(paper_rig_report):
    truth, rep = paper_rig_report
    dec = rep.results["decrement"][0]
    assert not dec.ok and dec.flags["overdamped"]
    assert any("load cell" in c for c in rep.chain)
    assert rep.parameters["b2"]["value"] == pytest.approx(truth.b2, rel=0.01)


@pytest.mark.parametrize("name,field,rel", [("b1_plus_b2", None, 0.005), ("b1", "b1", 0.01),
                                            ("spring_rate", "spring_rate", 0.002),
                                            ("spring_rate_eq16", "spring_rate", 0.02)],
                         ids=["b1+b2", "b1", "k-braced", "k-eq16"])
def test_paper_rig_estimates(paper_rig_report, name, field, rel):
    truth, rep = paper_rig_report
    true = truth.b1 + truth.b2 if field is None else getattr(truth, field)
    got = rep.parameters[name]["value"]
    assert got == pytest.approx(true, rel=rel)
    # negative control: a truth moved 30 % would not pass
    assert got != pytest.approx(1.3 * true, rel=rel)


def test_eq20_is_reported_beside_eq16_and_is_further_off(paper_rig_report):
    truth, rep = paper_rig_report
    e16 = abs(rep.parameters["spring_rate_eq16"]["value"] / truth.spring_rate - 1)
    e20 = abs(rep.parameters["spring_rate_eq20"]["value"] / truth.spring_rate - 1)
    assert e20 > 0.10 > e16


def test_updated_model_loads_into_the_plant(paper_rig_report):
    truth, rep = paper_rig_report
    m = updated_model(PlantParameters(), rep)
    assert m.spring_rate == pytest.approx(rep.parameters["spring_rate"]["value"])
    m.validate()


def test_underdamped_swing_gives_b2_from_the_decrement():
    truth = PlantParameters(**NOISY, b2=300.0)
    rep = estimate_parameters(record(truth, [decrement_protocol()], seed=5), PlantParameters())
    assert rep.parameters["b2"]["value"] == pytest.approx(300.0, rel=0.05)
    assert rep.parameters["b2"]["source"].startswith("log decrement")


def test_detached_swing_damping_is_not_chained_into_b1():
    """The free swing runs detached: its b2 is the pendulum's own (here 300 N s/m, no clevis),
    far below the attached 10.5 kN s/m the friction runs see. b1 must come from the attached
    (load-cell) b2; chaining the swing's would put b1 about 40 % high."""
    truth = PlantParameters(**NOISY)
    swing = decrement_protocol()
    swing = dataclasses.replace(swing, rig={**swing.rig, "b2": 300.0})
    rep = estimate_parameters(record(truth, friction_protocols() + [swing], seed=3),
                              PlantParameters())
    est = rep.parameters
    assert est["b2_decrement"]["value"] == pytest.approx(300.0, rel=0.05)
    assert est["b2"]["value"] == pytest.approx(truth.b2, rel=0.01)
    assert est["b2"]["source"].startswith("load cell")
    assert est["b1"]["value"] == pytest.approx(truth.b1, rel=0.01)
    assert est["b1"]["ci95"][0] <= truth.b1 <= est["b1"]["ci95"][1]
    assert any("beyond both 95 % intervals" in line and "detached" in line
               for line in rep.chain), rep.chain


def test_braced_and_resonance_spring_rates_compared_in_one_chain_line(paper_rig_report):
    """The same parameter from two configurations, as the two b2: braced (static) and the
    resonance's eq. 16 (attached). On one rig they agree; a resonance run on a rig 15 % softer
    disagrees beyond both intervals, said in one chain line, and the braced value is kept."""
    _, rep = paper_rig_report
    line = next(c for c in rep.chain if c.startswith("spring rate"))
    assert "agrees within the intervals" in line
    truth = PlantParameters(**NOISY)
    soft = dataclasses.replace(resonance_protocol(),
                               rig={"spring_rate": 0.85 * truth.spring_rate})
    rep = estimate_parameters(record(truth, [spring_braced_protocol(), soft], seed=7),
                              PlantParameters())
    assert rep.parameters["spring_rate"]["value"] == pytest.approx(truth.spring_rate, rel=0.01)
    assert rep.parameters["spring_rate_eq16"]["value"] == pytest.approx(
        0.85 * truth.spring_rate, rel=0.03)
    line = [c for c in rep.chain if c.startswith("spring rate")]
    assert len(line) == 1 and "beyond both 95 % intervals" in line[0], rep.chain
    assert "the spring rate is the braced one" in line[0]


def test_a_bad_run_is_reported_and_the_others_go_on():
    truth = PlantParameters(**NOISY)
    runs = record(truth, [spring_braced_protocol()])
    broken = record(truth, [spring_braced_protocol()])[0]
    broken.trace.signals["load_force"] = np.full_like(broken.trace.t, np.nan)
    broken.source = "broken.mcap"
    rep = estimate_parameters(runs + [broken], PlantParameters())
    assert len(rep.errors) == 1 and "broken.mcap" in rep.errors[0] and "\n" not in rep.errors[0]
    assert "spring_rate" in rep.parameters


def test_coulomb_friction_does_not_bias_the_viscous_estimate():
    """With 150 N of Coulomb friction the fit through the origin puts b1 + b2 ~10 % high;
    the chain takes the fit the experiment prefers (with the offset)."""
    truth = PlantParameters(**NOISY).with_(coulomb_friction=150.0)
    rep = estimate_parameters(record(truth, friction_protocols(), seed=20), PlantParameters())
    total = rep.parameters["b1_plus_b2"]
    assert total["value"] == pytest.approx(truth.b1 + truth.b2, rel=0.01)
    assert total["ci95"][0] <= truth.b1 + truth.b2 <= total["ci95"][1]
    assert "Coulomb offset" in total["source"]
    assert rep.parameters["coulomb_friction"]["value"] == pytest.approx(150.0, rel=0.05)


def test_campaign_from_files_reports_unreadable_recordings_and_goes_on(tmp_path):
    truth = PlantParameters(**NOISY)
    good = str(tmp_path / "braced.npz")
    save_trace(good, record(truth, [spring_braced_protocol()])[0].trace)
    missing = str(tmp_path / "missing.npz")
    runs, unreadable = load_runs([missing, good])
    assert [r.source for r in runs] == [good]
    assert len(unreadable) == 1 and unreadable[0].startswith(missing)
    c = estimate_campaign(runs, PlantParameters(), params_text="prior")
    assert c.updated.spring_rate == c.report.parameters["spring_rate"]["value"]
    assert c.updated.spring_rate != c.prior.spring_rate
    assert c.provenance["sources"] == [good] and len(c.provenance["params_sha256"]) == 16


def test_design_data_that_is_not_a_mapping_is_one_line(tmp_path):
    path = tmp_path / "design.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ExperimentError) as exc:
        load_design_data(str(path))
    assert str(exc.value) == f"{path}: design data must be a mapping of names to values"
    path.write_text("J_m: [1, 2\n")
    with pytest.raises(ExperimentError, match="not valid YAML"):
        load_design_data(str(path))


def test_the_free_swings_b2_reaches_the_model_file_as_the_detached_damping():
    prior = PlantParameters()
    rep = SimpleNamespace(results={}, parameters={
        "b2": {"value": 10168.2}, "b2_load_cell": {"value": 10168.2},
        "b2_decrement": {"value": 128.4}})
    m = updated_model(prior, rep)
    assert m.b2 == 10168.2 and m.b2_detached == 128.4
    assert m.with_(attachment="detached").pendulum_damping == 128.4
    # without an attached b2 the decrement's is the only b2: no separate detached value
    rep.parameters = {"b2": {"value": 128.4}, "b2_decrement": {"value": 128.4}}
    assert updated_model(prior, rep).b2_detached == prior.b2_detached


def test_the_reversal_analysis_uses_the_estimated_spring_rate():
    # the chain keeps the spring rate as "spring_rate": the lost motion x1 - x2 - F/k must
    # be computed with it, not with the prior's
    p = reversal_protocol()
    truth = PlantParameters(mount_backlash=20e-6)
    tr = simulate(truth.with_(**p.rig), C, Profile.from_spec(p.profile), p.duration)
    tr.description = p.describe()
    run = Run("reversal", tr)
    prior = truth.with_(spring_rate=truth.spring_rate * 0.7)
    with_estimate = analyse_run(run, prior, {"spring_rate": truth.spring_rate})
    with_truth = analyse_run(run, truth, {})
    assert with_estimate.estimates.keys() == with_truth.estimates.keys()
    for name, est in with_truth.estimates.items():
        assert with_estimate.estimates[name].value == pytest.approx(est.value), name
