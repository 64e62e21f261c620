"""Candidate effects against the relations they change: each is at the noise level only
with the right parameter, and the fit recovers it (with an interval that holds it)."""
import math

import pytest

from tvc_controller.profiles import Profile
from tvc_estimator.diagnosis import generator as G
from tvc_estimator.diagnosis.context import Context
from tvc_estimator.diagnosis.fit import fit
from tvc_estimator.diagnosis.intervals import interval
from tvc_estimator.diagnosis.library import CANDIDATES, Param, candidate, contract_parameters
from tvc_estimator.diagnosis.prepared import prepare
from tvc_estimator.diagnosis.select import compare, passes
from tvc_estimator.model.closed_loop import simulate

PLANT, CTRL = G.model_parameters()
SUITE = {e.name: e for e in G.SUITE}


def _recordings(rig_changes, names=("sweep", "hammer")):
    rig = PLANT.with_(**G.SENSORS, **rig_changes)
    out = []
    for i, name in enumerate(names):
        exp = SUITE[name]
        tr = simulate(rig.with_(seed=40 + i), CTRL, Profile.from_spec(exp.profile),
                      exp.duration, hammer=exp.hammer)
        tr.description = exp.describe()
        out.append((name, tr))
    return out


def _ctx(recs):
    return Context([prepare(tr, PLANT, n) for n, tr in recs], PLANT, CTRL)


def test_library_names_are_the_contracts():
    names = {c.name for c in CANDIDATES}
    assert names == {"gear_backlash", "mount_backlash", "coulomb_friction",
                     "asymmetric_friction", "saturation", "time_delay", "unmodeled_mode",
                     "gravity_spring", "nonlinear_stiffness", "force_offset"}
    assert candidate("time_delay:actuation").where == "actuation"
    assert candidate("time_delay:load_force").where == "load_force"
    p = contract_parameters(candidate("coulomb_friction"), PLANT.with_(coulomb_friction=5.0),
                            CTRL)
    assert set(p) == {"coulomb_N", "static_N"} and p["static_N"][0] is None


def test_gear_backlash_relation_is_best_at_the_true_width():
    recs = _recordings({"gear_backlash": 10e-6}, names=("hammer",))
    ctx = _ctx(recs)
    cost = {}
    for w in (5e-6, 10e-6, 20e-6):
        v = ctx.vector(PLANT.with_(gear_backlash=w), CTRL,
                       ["actuator_mechanics", "motor_electrics"], "all")
        cost[w] = float(v @ v)
    assert min(cost, key=cost.get) == 10e-6
    base = ctx.vector(PLANT, CTRL, ["actuator_mechanics", "motor_electrics"], "all")
    assert cost[10e-6] < 0.2 * float(base @ base)


@pytest.mark.slow
@pytest.mark.parametrize("key,changes,field,value", [
    ("mount_backlash", {"mount_backlash": 6e-6}, "mount_backlash", 6e-6),
    ("nonlinear_stiffness", {"nonlinear_stiffness": 5e12}, "nonlinear_stiffness", 5e12),
    ("time_delay:load_force", {"sensor_delay": 5 * 2.5e-4}, "sensor_delay", 5 * 2.5e-4),
    ("force_offset", {"force_offset": -30.0}, "force_offset", -30.0),
])
def test_fit_recovers_the_parameter_and_passes_the_held_out_test(key, changes, field, value):
    ctx = _ctx(_recordings(changes))
    cand = candidate(key)
    fr = fit(ctx, PLANT, CTRL, [cand])
    got = getattr(fr.plant, field)
    assert got == pytest.approx(value, rel=0.1)
    j = [p.field for p in fr.params].index(field)
    lo, hi = fr.ci[j]
    assert lo <= value <= hi, (lo, got, hi)
    d, stat, gain, tau, share = compare(ctx, (PLANT, CTRL), (fr.plant, fr.ctrl),
                                        fr.extra["subsystems"], len(fr.params))
    assert passes(stat, gain, len(fr.params), share)


@pytest.mark.slow
def test_a_candidate_on_null_data_does_not_pass():
    ctx = _ctx(_recordings({}))
    for key in ("mount_backlash", "force_offset", "unmodeled_mode", "gravity_spring"):
        cand = candidate(key)
        fr = fit(ctx, PLANT, CTRL, [cand])
        d, stat, gain, tau, share = compare(ctx, (PLANT, CTRL), (fr.plant, fr.ctrl),
                                            fr.extra["subsystems"], len(fr.params))
        assert not passes(stat, gain, len(fr.params), share), key


def test_an_uninformed_log_parameter_has_an_open_interval_not_an_overflow():
    p = Param("b2_detached", "N s/m", 1e-2, 1e7, "log")
    lo, hi = interval(p, 125.0, 1e6, None, 1.0, 1e-3)        # log-space sd of 1000
    assert 0.0 <= lo < 1e-300 and hi == float("inf")
    lo, hi = interval(p, 125.0, 0.01, None, 1.0, 1e-3)       # sd 0.1: 125 x/÷ e^0.196
    assert (lo, hi) == pytest.approx((125.0 * math.exp(-0.196), 125.0 * math.exp(0.196)))
