"""The paper's linear model (Fig. 3, 4): state space, characteristic equation, resonance.

The two-mass-spring mechanics driven by motor force, eq. (15)::

    m1 x1'' = F - b1 x1' - k (x1 - x2)
    m2 x2'' = k (x1 - x2) - b2 x2' (- k2 x2) + F_d

with the brushless motor's electrics ``L I' = V - R I - k_b x1' / N`` and ``F = k_t I / N``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Tuple

import numpy as np

from tvc_plant_sim.parameters import PlantParameters
from tvc_plant_sim.structure import Structure, build_structure

#: Signals a linear output matrix can be formed for.
LINEAR_OUTPUTS = ("actuator_position", "actuator_velocity", "pendulum_position",
                  "motor_current", "load_force")


@dataclass(frozen=True)
class LinearPlant:
    """Continuous ``x' = A x + B u, y = C x`` with ``u = [V, F_d]`` and named outputs."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    outputs: Tuple[str, ...]
    structure: Structure

    def output_index(self, name: str) -> int:
        """Row of ``C`` (and of a frequency response) for the output named ``name``."""
        return self.outputs.index(name)


def linear_plant(p: PlantParameters) -> LinearPlant:
    """The linear part of the plant described by ``p`` (nonlinear elements ignored)."""
    s = build_structure(p)
    A, B_full = s.state_space()
    B = B_full[:, :2]
    rows = []
    names = []
    for name in LINEAR_OUTPUTS:
        c = np.zeros(s.n_states)
        if name == "actuator_position":
            c[2 * s.screw_body] = 1.0
        elif name == "actuator_velocity":
            c[2 * s.screw_body + 1] = 1.0
        elif name == "pendulum_position":
            if s.pendulum_body is None:
                continue
            c[2 * s.pendulum_body] = 1.0
        elif name == "motor_current":
            c[s.current_index] = 1.0
        elif name == "load_force":
            if s.spring is None:
                continue
            con = s.connections[s.spring]
            c[2 * con.a] += con.stiffness
            c[2 * con.b] -= con.stiffness
            c[2 * con.a + 1] += con.damping
            c[2 * con.b + 1] -= con.damping
        rows.append(c)
        names.append(name)
    return LinearPlant(A, B, np.array(rows), tuple(names), s)


def characteristic_polynomial(m1: float, m2: float, b1: float, b2: float,
                              k: float) -> np.ndarray:
    """Left-hand side of eq. (15), monic, highest power first:

    ``s^3 + (m1 b2 + m2 b1)/(m1 m2) s^2 + (m1 k + m2 k + b1 b2)/(m1 m2) s + k (b1 + b2)/(m1 m2)``
    """
    mm = m1 * m2
    return np.array([1.0, (m1 * b2 + m2 * b1) / mm, (m1 * k + m2 * k + b1 * b2) / mm,
                     k * (b1 + b2) / mm])


def resonance(m1: float, m2: float, b1: float, b2: float, k: float) -> Dict[str, float]:
    """Factor eq. (15) as ``(s + a)(s^2 + 2 zeta omega_n s + omega_n^2)``.

    Returns ``omega_n`` [rad/s], ``f_n`` [Hz], ``zeta`` and ``a`` [1/s]. Raises ``ValueError``
    when the cubic has no complex pair (no resonance to speak of).
    """
    roots = np.roots(characteristic_polynomial(m1, m2, b1, b2, k))
    complex_roots = roots[np.abs(roots.imag) > 1e-9 * np.abs(roots).max()]
    if complex_roots.size != 2:
        raise ValueError("eq. (15) has three real roots: the system is not lightly damped")
    r = complex_roots[0]
    omega_n = float(abs(r))
    real = roots[np.abs(roots.imag) <= 1e-9 * np.abs(roots).max()]
    return {"omega_n": omega_n, "f_n": omega_n / (2 * np.pi), "zeta": float(-r.real / omega_n),
            "a": float(-real[0].real)}


def resonance_of(p: PlantParameters) -> Dict[str, float]:
    """:func:`resonance` for a parameter set (the paper's mechanics, eq. 15)."""
    return resonance(p.m1, p.m2, p.b1, p.b2, p.spring_rate)


def frequency_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray,
                       freqs_hz: np.ndarray) -> np.ndarray:
    """Complex ``C (j w I - A)^-1 B + D`` for each frequency: shape (n_freq, n_out, n_in)."""
    n = A.shape[0]
    out = np.empty((len(freqs_hz), C.shape[0], B.shape[1]), dtype=complex)
    eye = np.eye(n)
    for i, f in enumerate(np.asarray(freqs_hz, dtype=float)):
        out[i] = C @ np.linalg.solve(2j * np.pi * f * eye - A, B) + D
    return out
