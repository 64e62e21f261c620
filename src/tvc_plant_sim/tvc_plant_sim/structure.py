"""The rig's linear structure as lumped bodies, springs and dampers (Fig. 3, 4).

A :class:`Structure` is assembled from :class:`~tvc_plant_sim.parameters.PlantParameters`:
bodies (equivalent translational masses at the actuator's arm), connections (spring and damper
between two bodies, or to ground) and the motor's electrics. It yields the continuous
state-space model ``x' = A x + B u`` that the stepper discretises exactly.

State: ``[x_b0, v_b0, x_b1, v_b1, ..., I]`` (positions and velocities of each body, then the
motor current). Input: ``u = [V, F_d, f_b0, f_b1, ...]``: motor voltage, hammer force at the
actuator's arm (eq. 10), then one external force per body, which is where nonlinear elements act.

Which bodies exist depends on the rig:

========================  ============================================================
paper rig, attached       actuator m1 --k, c-- pendulum m2 (--k2-- ground when on)
gear backlash on          motor m1 f --k_g-- screw m1 (1-f) --k-- pendulum m2
structural mode on        pendulum m2 (1-r) --k_m-- modal mass m2 r
detached                  no connection actuator-pendulum (free swing, eq. 11); the
                          pendulum's damping is ``b2_detached`` if given, else ``b2``
braced                    pendulum also tied to ground by the brace (``brace_stiffness``,
                          ``brace_damping``)
rigid rig                 one body m1 + load_mass, no spring, no pendulum, no load cell
========================  ============================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from tvc_plant_sim.parameters import PlantParameters


@dataclass
class Body:
    """A lumped mass [kg], with viscous damping [N s/m] and a spring [N/m] to ground."""

    name: str
    mass: float
    damping: float = 0.0        # viscous damping to ground
    stiffness: float = 0.0      # spring to ground


@dataclass
class Connection:
    """A spring [N/m] and damper [N s/m] between bodies ``a`` and ``b`` (indices)."""

    name: str
    a: int                      # body index
    b: int                      # body index
    stiffness: float
    damping: float = 0.0


@dataclass
class Structure:
    """Bodies, connections and the motor, with the indices the rest of the plant needs."""

    bodies: List[Body]
    connections: List[Connection]
    motor_body: int             # where the motor force k_t I / N acts, eq. (9)
    screw_body: int             # what the resolver sees (x1)
    pendulum_body: Optional[int]
    spring: Optional[int]       # index of the load-cell connection in `connections`
    gear_mesh: Optional[int]
    params: PlantParameters
    _ss: Optional[Tuple[np.ndarray, np.ndarray]] = field(default=None, repr=False)

    @property
    def n_bodies(self) -> int:
        """Number of bodies."""
        return len(self.bodies)

    @property
    def n_states(self) -> int:
        """State size: position and velocity per body, then the motor current."""
        return 2 * self.n_bodies + 1

    @property
    def n_inputs(self) -> int:
        """Input size: voltage, disturbance force at the actuator, one force per body."""
        return 2 + self.n_bodies

    @property
    def current_index(self) -> int:
        """Index of the motor current in the state."""
        return 2 * self.n_bodies

    @staticmethod
    def pos(body: int) -> int:
        """Index of ``body``'s position in the state."""
        return 2 * body

    @staticmethod
    def vel(body: int) -> int:
        """Index of ``body``'s velocity in the state."""
        return 2 * body + 1

    def state_space(self) -> Tuple[np.ndarray, np.ndarray]:
        """Continuous ``(A, B)`` of the linear part."""
        if self._ss is not None:
            return self._ss
        p = self.params
        n = self.n_states
        A = np.zeros((n, n))
        B = np.zeros((n, self.n_inputs))
        for i, body in enumerate(self.bodies):
            A[self.pos(i), self.vel(i)] = 1.0
            A[self.vel(i), self.pos(i)] -= body.stiffness / body.mass
            A[self.vel(i), self.vel(i)] -= body.damping / body.mass
            B[self.vel(i), 2 + i] = 1.0 / body.mass
        for c in self.connections:
            for me, other in ((c.a, c.b), (c.b, c.a)):
                m = self.bodies[me].mass
                A[self.vel(me), self.pos(me)] -= c.stiffness / m
                A[self.vel(me), self.pos(other)] += c.stiffness / m
                A[self.vel(me), self.vel(me)] -= c.damping / m
                A[self.vel(me), self.vel(other)] += c.damping / m
        # motor: F = k_t I / N on the motor body, eq. (9); L dI/dt = V - R I - k_b v_m / N
        im, ic = self.motor_body, self.current_index
        A[self.vel(im), ic] += p.force_constant / self.bodies[im].mass
        A[ic, ic] = -p.R / p.L
        A[ic, self.vel(im)] = -p.k_b / (p.N * p.L)
        B[ic, 0] = 1.0 / p.L
        if self.pendulum_body is not None:
            B[self.vel(self.pendulum_body), 1] = 1.0 / self.bodies[self.pendulum_body].mass
        self._ss = (A, B)
        return A, B


def build_structure(p: PlantParameters) -> Structure:
    """Assemble the rig described by ``p`` (see the module docstring's table)."""
    p.validate()
    bodies: List[Body] = []
    connections: List[Connection] = []
    if p.rig == "rigid":
        bodies.append(Body("actuator", p.m1 + p.load_mass, damping=p.b1))
        return Structure(bodies, connections, motor_body=0, screw_body=0, pendulum_body=None,
                         spring=None, gear_mesh=None, params=p)

    gear_mesh = None
    if p.gear_backlash > 0:
        m_motor = p.m1 * p.gear_motor_fraction
        m_screw = p.m1 - m_motor
        bodies.append(Body("motor", m_motor, damping=p.b1))
        bodies.append(Body("screw", m_screw))
        # contact damping: 5 % of critical for the mesh mode, so gear rattle decays
        m_eff = m_motor * m_screw / p.m1
        c_mesh = 2 * 0.05 * math.sqrt(p.gear_mesh_stiffness * m_eff)
        connections.append(Connection("gear_mesh", 0, 1, p.gear_mesh_stiffness, c_mesh))
        gear_mesh = 0
        motor_body, screw_body = 0, 1
    else:
        bodies.append(Body("actuator", p.m1, damping=p.b1))
        motor_body = screw_body = 0

    pend_mass = p.m2 * (1 - p.mode_mass_ratio) if p.mode_frequency > 0 else p.m2
    braced = p.attachment == "braced"
    pend_ground_k = p.k2 + (p.brace_stiffness if braced else 0.0)
    pend_ground_c = p.pendulum_damping + (p.brace_damping if braced else 0.0)
    bodies.append(Body("pendulum", pend_mass, damping=pend_ground_c, stiffness=pend_ground_k))
    pendulum = len(bodies) - 1
    spring = None
    if p.attachment != "detached":
        connections.append(Connection("spring", screw_body, pendulum, p.spring_rate,
                                      p.spring_damping))
        spring = len(connections) - 1
    if p.mode_frequency > 0:
        m_mode = p.m2 * p.mode_mass_ratio
        k_mode = m_mode * (2 * math.pi * p.mode_frequency) ** 2
        c_mode = 2 * p.mode_damping * math.sqrt(k_mode * m_mode)
        bodies.append(Body("mode", m_mode))
        connections.append(Connection("mode", pendulum, len(bodies) - 1, k_mode, c_mode))
    return Structure(bodies, connections, motor_body=motor_body, screw_body=screw_body,
                     pendulum_body=pendulum, spring=spring, gear_mesh=gear_mesh, params=p)


def body_index(structure: Structure) -> Dict[str, int]:
    """Body name -> index."""
    return {b.name: i for i, b in enumerate(structure.bodies)}
