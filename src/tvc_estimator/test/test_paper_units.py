"""The one table of the paper's values: conversions, misprint corrections, derived checks."""
import math
import re
from pathlib import Path

import pytest

from tvc_common import paper
from tvc_common.params_file import load_params_file
from tvc_estimator.model.paper_params import paper_params_sections
from tvc_plant_sim.parameters import (
    PlantParameters,
    actuator_mass,
    gravity_spring,
    hammer_force_at_actuator,
    motor_force_constant,
    pendulum_mass,
    screw_ratio,
)

# NOTES.md's conversion factors, printed there to 4-7 digits
NOTES_FACTORS = [("in", 0.0254), ("lb", 4.4482216), ("lb s^2/in", 175.1268),
                 ("lb s/in", 175.1268), ("lb/in", 175.1268), ("in-lb/A", 0.1129848)]


@pytest.mark.parametrize("unit,factor", NOTES_FACTORS, ids=[u for u, _ in NOTES_FACTORS])
def test_unit_factor_matches_notes(unit, factor):
    assert paper.UNIT_TO_SI[unit] == pytest.approx(factor, rel=5e-7)


SI_VALUES = [("m_1", 2416.75), ("m_2", 315.228), ("b_1", 25218.26), ("b_2", 10507.61),
             ("k", 8.40609e6), ("k_t", 0.0805017), ("N", 1.57480e-4), ("k_p", 2695.669),
             ("k_i", 6827.95), ("k_d", 166.1417), ("k_f", 0.219369), ("k_ii", 358.14),
             ("L", 3.1e-4), ("p_f", 1633.0)]


@pytest.mark.parametrize("symbol,expected", SI_VALUES, ids=[s for s, _ in SI_VALUES])
def test_si_values(symbol, expected):
    assert paper.si(symbol) == pytest.approx(expected, rel=1e-5)


def test_misprint_corrections_are_consistent():
    # k_ii/k_pi cancels the electrical pole R/L (NOTES.md): 1225.7 vs 1225.8 1/s
    assert paper.si("k_ii") / paper.si("k_pi") == pytest.approx(paper.si("R") / paper.si("L"),
                                                                rel=1e-3)
    # analog current loop crossover k_pi/(2 pi L) = 150 Hz, the paper's stated bandwidth
    assert paper.si("k_pi") / (2 * math.pi * paper.si("L")) == pytest.approx(150.0, rel=0.01)
    # back-emf and torque constants agree in SI, as they must for a brushless motor
    assert paper.si("k_t") == pytest.approx(paper.si("k_b"), rel=0.01)


def _printed_number(text):
    """The number at the start of a table entry's ``printed`` text, as printed; None if it
    does not read as one (``3.58.14``)."""
    m = re.match(r"^(\d+(?:\.\d+)?)(?: x 10\^(-?\d+))?(?=\s)", text)
    if m is None:
        return None
    return float(m.group(1)) * 10.0 ** int(m.group(2) or 0)


def test_the_table_changes_no_printed_value_but_the_misprints():
    for p in paper.PAPER_TABLE.values():
        printed = _printed_number(p.printed)
        if "(misprint)" not in p.printed:
            assert printed == p.paper_value, (p.symbol, p.printed, p.paper_value)
    assert _printed_number(paper.PAPER_TABLE["k_ii"].printed) is None
    assert _printed_number(paper.PAPER_TABLE["L"].printed) == 3.1e4


def test_negative_control_the_printed_inductance_fails_both_checks():
    """L as the table records it printed (3.1e4 H) fails the checks its correction passes."""
    L_printed = _printed_number(paper.PAPER_TABLE["L"].printed)
    assert not math.isclose(paper.si("k_ii") / paper.si("k_pi"), paper.si("R") / L_printed,
                            rel_tol=1e-3)
    assert not math.isclose(paper.si("k_pi") / (2 * math.pi * L_printed), 150.0, rel_tol=0.01)


def test_design_data_equations():
    # eq. (2) with the project's design data: 15/77 gears, 0.2 in lead -> N = 0.0062 in/rad
    N = screw_ratio(15, 77, 0.2 * paper.INCH)
    assert N / paper.INCH == pytest.approx(0.0062, rel=1e-3)
    # eq. (1): the motor-side and screw-side inertias of design/rig_design.yaml give m1
    m1 = actuator_mass(J_m=4.9e-5, J_g1=3.36e-6, J_s=1.8e-4, J_g2=2.0e-5, n1=15, n2=77,
                       lead=0.2 * paper.INCH)
    assert m1 == pytest.approx(paper.si("m_1"), rel=0.01)
    # eq. (8) with the chosen geometry
    assert pendulum_mass(PlantParameters().J_p, 0.5) == pytest.approx(paper.si("m_2"))
    # eq. (12): 150 kg, 0.6 m, d1 0.5 m -> 3530 N/m
    assert gravity_spring(150.0, 0.6, 0.5) == pytest.approx(3530.39, rel=1e-5)
    # eq. (9), (10) corrected
    assert motor_force_constant(paper.si("k_t"), paper.si("N")) == pytest.approx(511.19, rel=1e-4)
    assert hammer_force_at_actuator(100.0, d1=0.5, d2=1.0) == pytest.approx(200.0)


def test_chosen_geometry_is_physical():
    p = PlantParameters()
    # J_p about the pivot must exceed m_p d_cg^2 (parallel axis theorem)
    assert p.J_p > p.m_p * p.d_cg**2
    # ...and with the paper's b2 the free swing is overdamped (NOTES.md): zeta > 1
    zeta = p.b2 / (2 * math.sqrt(gravity_spring(p.m_p, p.d_cg, p.d1) * p.m2))
    assert zeta > 1


def test_shipped_params_file_equals_the_table():
    paper_yaml = Path(__file__).resolve().parents[2] / "tvc_plant_sim" / "config" / "paper.yaml"
    shipped = load_params_file(str(paper_yaml))
    expected = paper_params_sections()
    assert shipped == expected, "regenerate: python -m tvc_estimator.model.paper_params <file>"


def test_table_renders_paper_and_si_side_by_side():
    text = paper.paper_units_table()
    assert "13.8 lb s^2/in" in text and "2416.75 kg" in text
