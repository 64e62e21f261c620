"""Eq. (15)-(20) structure, the state-space model, and the closed loop's figures."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tvc_plant_sim.linear_model import (
    characteristic_polynomial,
    frequency_response,
    linear_plant,
    resonance,
    resonance_of,
)
from tvc_plant_sim.parameters import PlantParameters
from tvc_plant_sim.simulator import zoh_discretise

P = PlantParameters()


def mechanical_eigenvalues(m1, m2, b1, b2, k):
    """Independent truth: eigenvalues of the force-driven two-mass system, built by hand."""
    A = np.array([[0, 1, 0, 0],
                  [-k / m1, -b1 / m1, k / m1, 0],
                  [0, 0, 0, 1],
                  [k / m2, 0, -k / m2, -b2 / m2]])
    ev = np.linalg.eigvals(A)
    return np.sort_complex(ev[np.abs(ev) > 1e-9])   # drop the free integrator (type 1)


CASES = {"paper": (P.m1, P.m2, P.b1, P.b2, P.spring_rate),
         "light-motor": (P.m2, P.m2, 0.1 * P.b1, P.b2, P.spring_rate),
         "soft-spring": (P.m1, P.m2, P.b1, P.b2, 0.1 * P.spring_rate)}


@pytest.mark.parametrize("case", CASES.values(), ids=CASES.keys())
def test_eq15_roots_are_the_eigenvalues(case):
    roots = np.sort_complex(np.roots(characteristic_polynomial(*case)))
    np.testing.assert_allclose(roots, mechanical_eigenvalues(*case), rtol=1e-9)


#: plausible slips in writing eq. (15)'s coefficients out: each must fail the comparison above
WRONG_CUBICS = {
    "no-b1b2-term": lambda m1, m2, b1, b2, k: [
        1.0, (m1 * b2 + m2 * b1) / (m1 * m2), (m1 + m2) * k / (m1 * m2),
        k * (b1 + b2) / (m1 * m2)],
    "dampers-swapped": lambda m1, m2, b1, b2, k: [
        1.0, (m1 * b1 + m2 * b2) / (m1 * m2), ((m1 + m2) * k + b1 * b2) / (m1 * m2),
        k * (b1 + b2) / (m1 * m2)],
    "spring-on-m1-only": lambda m1, m2, b1, b2, k: [
        1.0, (m1 * b2 + m2 * b1) / (m1 * m2), (m1 * k + b1 * b2) / (m1 * m2),
        k * (b1 + b2) / (m1 * m2)],
}


@pytest.mark.parametrize("wrong", WRONG_CUBICS.values(), ids=WRONG_CUBICS.keys())
def test_eq15_negative_control_a_miswritten_cubic_fails_the_same_comparison(wrong):
    """The eigenvalue oracle at the same tolerance tells eq. (15) from its near misses."""
    case = CASES["paper"]
    roots = np.sort_complex(np.roots(wrong(*case)))
    assert not np.allclose(roots, mechanical_eigenvalues(*case), rtol=1e-9, atol=0)


def test_resonance_factorisation_reproduces_the_cubic():
    r = resonance_of(P)
    lhs = characteristic_polynomial(P.m1, P.m2, P.b1, P.b2, P.spring_rate)
    rhs = np.polymul([1, r["a"]], [1, 2 * r["zeta"] * r["omega_n"], r["omega_n"] ** 2])
    np.testing.assert_allclose(lhs, rhs, rtol=1e-9)
    # paper's rig: ~27.6 Hz, and eq. (20) k = m2 w^2 lies above k because m1 is finite
    assert r["f_n"] == pytest.approx(27.61, abs=0.01)
    assert P.m2 * r["omega_n"] ** 2 > P.spring_rate


def test_resonance_refuses_an_overdamped_system():
    with pytest.raises(ValueError, match="not lightly damped"):
        resonance(P.m1, P.m2, 100 * P.b1, 100 * P.b2, P.spring_rate)


def test_state_space_matches_transfer_function_by_hand():
    """F -> x1 of the two-mass system: (m2 s^2 + b2 s + k) / (s * den(s) * m1 m2)."""
    lp = linear_plant(P)
    f = np.array([1.0, 10.0, 27.0, 100.0])
    s = 2j * np.pi * f
    # electrics: V -> I with back emf; compare the mechanical part by driving with F directly
    A, B = lp.A[:4, :4], np.zeros((4, 1))
    B[1, 0] = 1.0 / P.m1
    C = np.array([[1.0, 0, 0, 0]])
    H = frequency_response(A, B, C, np.zeros((1, 1)), f)[:, 0, 0]
    num = P.m2 * s**2 + P.b2 * s + P.spring_rate
    den = s * np.polyval(characteristic_polynomial(P.m1, P.m2, P.b1, P.b2, P.spring_rate), s) \
        * P.m1 * P.m2
    np.testing.assert_allclose(H, num / den, rtol=1e-9)


X0 = np.array([1e-3, 0.0, 0.5e-3, 0.0, 1.0])
U = np.array([10.0, 50.0])
ZOH_TOL = dict(rtol=1e-7, atol=1e-12)


def _continuous_step(lp, h):
    """The state after ``h`` s of constant input, integrated to 1e-12 (independent truth)."""
    sol = solve_ivp(lambda t, x: lp.A @ x + lp.B @ U, (0, h), X0, rtol=1e-12, atol=1e-15,
                    method="DOP853")
    return sol.y[:, -1]


@pytest.mark.parametrize("h", [2.5e-4, 1e-3], ids=["4kHz", "1kHz"])
def test_zoh_discretisation_matches_the_continuous_solution(h):
    """Exact ZOH: one step of (Ad, Bd) is the continuous solution over the period."""
    lp = linear_plant(P)
    Ad, Bd = zoh_discretise(lp.A, lp.B, h)
    np.testing.assert_allclose(Ad @ X0 + Bd @ U, _continuous_step(lp, h), **ZOH_TOL)


@pytest.mark.parametrize("wrong", ["forward-euler", "step-4%-long"])
def test_negative_control_an_inexact_discretisation_fails_the_same_comparison(wrong):
    """The comparison above at its tolerance rejects a first-order (Euler) map and an exact
    map of a step 4 % too long."""
    lp = linear_plant(P)
    h = 2.5e-4
    if wrong == "forward-euler":
        Ad, Bd = np.eye(len(X0)) + lp.A * h, lp.B * h
    else:
        Ad, Bd = zoh_discretise(lp.A, lp.B, 1.04 * h)
    assert not np.allclose(Ad @ X0 + Bd @ U, _continuous_step(lp, h), **ZOH_TOL)
