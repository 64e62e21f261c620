"""Design-data masses, eqs. (1), (2), (8), (12), with propagated uncertainty.

The design data below reproduce the paper's N = 1.5748e-4 m/rad (0.0062 in/rad),
m1 = 2416.75 kg, m2 = 315.228 kg and the project's pendulum (d1 = 0.5 m, m_p = 150 kg,
d_cg = 0.6 m -> k2 = 3530.4 N/m). Propagated stds are checked against a seeded Monte Carlo
of 20000 draws: with that many draws the Monte-Carlo std is itself within ~1 % (1/sqrt(2n)),
so 5 % is a 5-sigma tolerance for first-order propagation of these near-linear maps.
"""

import math

import numpy as np
import pytest

from tvc_estimator.experiments.masses import (
    actuator_mass,
    gravity_spring,
    masses_from_design_data,
    pendulum_mass,
    screw_ratio,
)
from tvc_estimator.experiments.result import ExperimentError, to_jsonable

LEAD = 5.08e-3
N1, N2 = 15, 77
N_PAPER = 0.0062 * 0.0254
J_SCREW = 1.0e-4                                  # J_s + J_g2
N_TRUE = N1 * LEAD / (2 * math.pi * N2)
SCREW_SIDE = J_SCREW * (2 * math.pi / LEAD) ** 2
J_MOTOR = (2416.75 - SCREW_SIDE) * N_TRUE ** 2     # J_m + J_g1

DESIGN = {
    "J_m": J_MOTOR * 0.9, "J_g1": J_MOTOR * 0.1, "J_s": J_SCREW * 0.8, "J_g2": J_SCREW * 0.2,
    "n1": N1, "n2": N2, "lead": LEAD, "J_p": 315.228 * 0.25, "d1": 0.5,
    "m_p": 150.0, "d_cg": 0.6, "k_t": 0.080504,
    "J_m_std": J_MOTOR * 0.9 * 0.03, "J_p_std": 315.228 * 0.25 * 0.05, "d1_std": 0.005,
    "lead_std": 2e-6, "m_p_std": 3.0, "d_cg_std": 0.01,
}


def test_formulas():
    assert screw_ratio(N1, N2, LEAD) == pytest.approx(N_PAPER, rel=2e-4)
    assert actuator_mass(**{k: DESIGN[k] for k in ("J_m", "J_g1", "J_s", "J_g2", "n1", "n2",
                                                   "lead")}) == pytest.approx(2416.75, rel=1e-9)
    assert pendulum_mass(78.807, 0.5) == pytest.approx(315.228)
    assert gravity_spring(150.0, 0.6, 0.5) == pytest.approx(3530.394, rel=1e-6)
    # eq. 1 by hand: motor side dominates, as the paper says
    assert J_MOTOR / N_TRUE ** 2 > 10 * SCREW_SIDE


def test_from_design_data_values():
    res = masses_from_design_data(DESIGN)
    assert res.ok
    assert res["N"].value == pytest.approx(N_TRUE, rel=1e-12)
    assert res["m1"].value == pytest.approx(2416.75, rel=1e-9)
    assert res["m2"].value == pytest.approx(315.228, rel=1e-9)
    assert res["k2"].value == pytest.approx(3530.394, rel=1e-6)
    assert res["k_t_over_N"].value == pytest.approx(0.080504 / N_TRUE, rel=1e-9)
    assert res.flags["motor_side_fraction"] > 0.9
    assert res.flags["inertia_consistent"]
    assert to_jsonable(res)["estimates"]["m1"]["unit"] == "kg"


def _mc_std(func, keys, n=20000, seed=41):
    rng = np.random.default_rng(seed)
    draws = {}
    for k in keys:
        s = DESIGN.get(k + "_std", 0.0)
        draws[k] = (DESIGN[k] + s * rng.standard_normal(n) if s > 0
                    else np.full(n, float(DESIGN[k])))
    out = func(**draws)
    return float(np.std(out))


@pytest.mark.parametrize("name", ["m1", "m2", "k2", "N"])
def test_propagated_std_matches_monte_carlo(name):
    res = masses_from_design_data(DESIGN)
    g = 9.80665
    funcs = {
        "m1": (lambda J_m, J_g1, J_s, J_g2, n1, n2, lead:
               (J_m + J_g1) / (n1 * lead / (2 * np.pi * n2)) ** 2
               + (J_s + J_g2) * (2 * np.pi / lead) ** 2,
               ("J_m", "J_g1", "J_s", "J_g2", "n1", "n2", "lead")),
        "m2": (lambda J_p, d1: J_p / d1 ** 2, ("J_p", "d1")),
        "k2": (lambda m_p, d_cg, d1: m_p * g * d_cg / d1 ** 2, ("m_p", "d_cg", "d1")),
        "N": (lambda n1, n2, lead: n1 * lead / (2 * np.pi * n2), ("n1", "n2", "lead")),
    }
    f, keys = funcs[name]
    mc = _mc_std(f, keys)
    std = res[name].std
    assert std == pytest.approx(mc, rel=0.05)
    assert abs(std / (1.3 * mc) - 1) > 0.05            # negative control
    lo, hi = res[name].ci95
    assert lo < res[name].value < hi


@pytest.mark.parametrize("key", ["J_m", "n2", "lead", "J_p", "d1"])
def test_missing_key_named(key):
    data = dict(DESIGN)
    del data[key]
    with pytest.raises(ExperimentError, match=key):
        masses_from_design_data(data)


@pytest.mark.parametrize("key,value", [("d1", 0.0), ("lead", -1.0), ("J_p", float("nan")),
                                       ("n1", "fifteen"), ("J_m_std", -1.0)],
                         ids=["zero_arm", "negative_lead", "nan_inertia", "text", "negative_std"])
def test_invalid_values(key, value):
    data = dict(DESIGN)
    data[key] = value
    with pytest.raises(ExperimentError, match=key):
        masses_from_design_data(data)


def test_optional_parts_and_consistency():
    data = {k: v for k, v in DESIGN.items() if k not in ("m_p", "d_cg", "k_t")}
    res = masses_from_design_data(data)
    assert "k2" not in res.estimates and "k_t_over_N" not in res.estimates
    bad = dict(DESIGN, J_p=10.0)           # J_p < m_p d_cg^2 = 54 kg m^2
    res = masses_from_design_data(bad)
    assert not res.ok and "impossible" in res.message
