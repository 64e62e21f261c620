"""Nonlinear elements of Fig. 5 and the diagnosis library, each small and testable alone.

An element acts on the linear structure only through the per-body external forces of the input
vector (``u = [V, F_d, f_body...]``), and, for friction, by holding a stuck body at rest after a
sub-step. The stepper (:mod:`tvc_plant_sim.simulator`) knows nothing of any particular effect:
a new effect is a new class here plus one line in :func:`build_elements`.

Interface of an element::

    stiffness(x) -> float      # rad/s it needs resolved now (chooses the sub-step), 0 if none
    forces(x, f, net_force)    # add its forces on the bodies into f (in place)
    after_substep(x0, x1)      # may correct the state after a sub-step (stick-slip)

``net_force(body, f)`` gives the force on a body from everything but the element itself, which
is what a stick-slip friction law must compare with the break-away force.
"""

from __future__ import annotations

import math
from typing import Callable, List

import numpy as np

from tvc_plant_sim.parameters import PlantParameters
from tvc_plant_sim.structure import Structure

NetForce = Callable[[int, np.ndarray], float]


def dead_zone(x: float, half_width: float) -> float:
    """Dead-zone (backlash) characteristic: 0 inside +/-half_width, x -/+ half_width outside."""
    if x > half_width:
        return x - half_width
    if x < -half_width:
        return x + half_width
    return 0.0


class Element:
    """A nonlinear element: forces added to the linear structure's, evaluated per sub-step."""

    name = "element"

    def stiffness(self, x: np.ndarray) -> float:
        """Natural frequency [rad/s] the element adds at state ``x``; it sets the sub-steps."""
        return 0.0

    def forces(self, x: np.ndarray, f: np.ndarray, net_force: NetForce) -> None:
        """Add the element's forces at state ``x`` to ``f`` (one entry per body) [N].

        ``net_force(body, f)`` is the net force on ``body`` from everything else, for
        elements (friction) that react to it.
        """

    def after_substep(self, x0: np.ndarray, x1: np.ndarray) -> None:
        """Correct the state ``x1`` reached from ``x0`` (e.g. hold a stuck body at rest)."""


class Backlash(Element):
    """Play of total width ``width`` in a linear connection (gear mesh or mount, Fig. 5).

    The linear model carries the connection's spring ``k (x_a - x_b) + c (v_a - v_b)``; this
    element adds the difference to the dead-zone law, so contact is exact (no correction) and
    only the gap is resolved explicitly.
    """

    def __init__(self, name: str, structure: Structure, connection: int, width: float):
        c = structure.connections[connection]
        self.name = name
        self.a, self.b = c.a, c.b
        self.k, self.c = c.stiffness, c.damping
        self.half = 0.5 * width
        ma, mb = structure.bodies[c.a].mass, structure.bodies[c.b].mass
        self._omega = math.sqrt(self.k * (1 / ma + 1 / mb))

    def transmitted(self, x: np.ndarray) -> float:
        """Force through the connection, positive in compression (a pushing b)."""
        d = x[2 * self.a] - x[2 * self.b]
        if abs(d) <= self.half:
            return 0.0
        dv = x[2 * self.a + 1] - x[2 * self.b + 1]
        return self.k * dead_zone(d, self.half) + self.c * dv

    def stiffness(self, x: np.ndarray) -> float:
        """The connection's two-body frequency ``sqrt(k (1/m_a + 1/m_b))``."""
        return self._omega

    def forces(self, x, f, net_force):
        """The linear spring's force minus the dead-zone law's, on both bodies."""
        d = x[2 * self.a] - x[2 * self.b]
        dv = x[2 * self.a + 1] - x[2 * self.b + 1]
        correction = (self.k * d + self.c * dv) - self.transmitted(x)
        f[self.a] += correction
        f[self.b] -= correction


class CubicStiffness(Element):
    """Hardening spring term ``k3 (x_a - x_b)^3`` in a connection (nonlinear stiffness)."""

    name = "nonlinear_stiffness"

    def __init__(self, structure: Structure, connection: int, k3: float):
        c = structure.connections[connection]
        self.a, self.b, self.k3 = c.a, c.b, k3

    def forces(self, x, f, net_force):
        """``k3 d^3``, equal and opposite on the two bodies."""
        d = x[2 * self.a] - x[2 * self.b]
        force = self.k3 * d**3
        f[self.a] -= force
        f[self.b] += force


class HardStop(Element):
    """End-of-stroke stops at +/-limit on a body: a stiff spring-damper beyond the limit."""

    name = "hard_stop"

    def __init__(self, structure: Structure, body: int, limit: float, k: float, c: float):
        self.body, self.limit, self.k, self.c = body, limit, k, c
        self._omega = math.sqrt(k / structure.bodies[body].mass)

    def stiffness(self, x):
        """The stop's frequency near the stop (beyond 90 % of the limit), else 0."""
        # Only near the stop does the contact need resolving; far from it the element is idle.
        return self._omega if abs(x[2 * self.body]) > 0.9 * self.limit else 0.0

    def forces(self, x, f, net_force):
        """Spring-damper force beyond the limit, pushing back only."""
        pos, vel = x[2 * self.body], x[2 * self.body + 1]
        over = dead_zone(pos, self.limit)
        if over != 0.0:
            force = self.k * over + self.c * vel
            # a contact can push, never pull
            if over > 0:
                force = max(force, 0.0)
            else:
                force = min(force, 0.0)
            f[self.body] -= force


class StickSlipFriction(Element):
    """Coulomb friction with break-away (static) friction and true sticking (Karnopp).

    Sliding: ``-F_c sign(v)``. At rest (``|v| < v_stick``) the body stays stuck while the
    net force of everything else stays within ``F_s``; the friction then cancels that force and
    the body's velocity is held at exactly zero. A sliding body whose velocity changes sign
    within a sub-step is stopped there, so every reversal passes through the stick test.
    """

    name = "coulomb_friction"

    def __init__(self, body: int, coulomb: float, static: float, v_stick: float,
                 asymmetry: float = 0.0):
        self.body, self.coulomb = body, coulomb
        self.static = static if static > 0 else coulomb
        self.v_stick = v_stick
        self.asymmetry = asymmetry      # F (1 + a) moving/pushed +, F (1 - a) moving/pushed -
        self.stuck = False

    def _level(self, force: float, direction: float) -> float:
        return force * (1.0 + math.copysign(self.asymmetry, direction)) if self.asymmetry \
            else force

    def stiffness(self, x):
        """0: friction adds no stiffness (sticking is handled in :meth:`after_substep`)."""
        return 0.0

    def forces(self, x, f, net_force):
        """Sliding friction against the velocity, or, at rest, the force that holds the body."""
        v = x[2 * self.body + 1]
        if abs(v) >= self.v_stick:
            self.stuck = False
            f[self.body] -= math.copysign(self._level(self.coulomb, v), v)
            return
        other = net_force(self.body, f)
        if abs(other) <= self._level(self.static, other):
            self.stuck = True
            f[self.body] -= other
        else:
            self.stuck = False
            f[self.body] -= math.copysign(self._level(self.coulomb, other), other)

    def after_substep(self, x0, x1):
        """Zero the velocity of a stuck body, and of one whose velocity changed sign."""
        i = 2 * self.body + 1
        if self.stuck or (x0[i] * x1[i] < 0.0 and abs(x0[i]) >= self.v_stick):
            x1[i] = 0.0


class AsymmetricViscous(Element):
    """Direction-dependent viscous friction: ``b1 (1 + a)`` extending, ``b1 (1 - a)`` retracting.

    The linear model carries ``b1 v``; this adds ``-a b1 |v|``.
    """

    name = "asymmetric_friction"

    def __init__(self, body: int, b1: float, asymmetry: float):
        self.body, self.extra = body, asymmetry * b1

    def forces(self, x, f, net_force):
        """The extra damping ``-a b1 |v|``."""
        # b1 (1 + a) v for v > 0 and b1 (1 - a) v for v < 0: the extra is a b1 |v|
        f[self.body] -= self.extra * abs(x[2 * self.body + 1])


def build_elements(p: PlantParameters, s: Structure) -> List[Element]:
    """The nonlinear elements that ``p`` switches on, in the order they must be evaluated.

    Friction comes last: its stick test needs every other force.
    """
    out: List[Element] = []
    if s.gear_mesh is not None:
        out.append(Backlash("gear_backlash", s, s.gear_mesh, p.gear_backlash))
    if s.spring is not None and p.mount_backlash > 0:
        out.append(Backlash("mount_backlash", s, s.spring, p.mount_backlash))
    if s.spring is not None and p.nonlinear_stiffness > 0:
        out.append(CubicStiffness(s, s.spring, p.nonlinear_stiffness))
    if math.isfinite(p.hard_stop):
        out.append(HardStop(s, s.screw_body, p.hard_stop, p.hard_stop_stiffness,
                            p.hard_stop_damping))
    if p.friction_asymmetry != 0:
        out.append(AsymmetricViscous(s.motor_body, p.b1, p.friction_asymmetry))
    if p.coulomb_friction > 0 or p.static_friction > 0:
        out.append(StickSlipFriction(s.motor_body, p.coulomb_friction, p.static_friction,
                                     p.stick_velocity, p.coulomb_asymmetry))
    return out
