"""The two-mass rig of the paper (Fig. 3-5), written from the paper, in SI.

The actuator's rotating parts reflected to nut translation are one mass m1 (eq. 1) driven by
the motor force F = k_t I / N (eq. 9) and damped by b1; a spring k (mounts, pendulum arm,
screw wind-up) joins it to the pendulum's equivalent mass m2 = J_p / d1^2 (eq. 8), damped by
b2 and held by gravity, k2 = m_p g d_cg / d1^2 (eq. 12). The hammer acts on the pendulum as
F_d = F_h d2 / d1 (eq. 10 as corrected in NOTES.md). The motor's electrics are
L dI/dt = V - R I - k_b v_m / N.

Sign conventions are the topic contract's: x1 and x2 positive extending toward (and pushing)
the pendulum, the load cell's force F_t positive in compression, F_t = k (x1 - x2) + c (v1 - v2).
A positive hammer force pushes the pendulum the way x2 counts.

Configurations: ``attached`` (the paper's rig), ``detached`` (actuator removed; the pendulum
swings on its pivot, whose damping ``b2_pivot`` is far below the attached ``b2``, which
includes the clevis), ``braced`` (a stiff wooden brace, spring and damper, ties the pendulum
to the stand).

Hidden effects (all off by default): LuGre friction (Coulomb, static and Stribeck, on the
nut), mount backlash (a dead zone in the spring path), gear backlash (the actuator split at
the gears, eq. 1, into a motor side and a screw side meshing through a dead zone), the
amplifier's output limit, and an extra structural mode of the pendulum. A force offset is a
sensor effect (:mod:`.sensors`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Callable, Dict, List, Tuple

import numpy as np

from tvc_common import paper

ATTACHMENTS = ("attached", "detached", "braced")


def gravity_spring(m_p: float, d_cg: float, d1: float, g: float = paper.STANDARD_GRAVITY) -> float:
    """Pendulum's gravity spring at the actuator's arm, eq. (12): k2 = m_p g d_cg / d1^2."""
    return m_p * g * d_cg / (d1 * d1)


#: Free-swing damping ratio chosen for the bare pivot: a bearing, lightly damped, so that the
#: decrement (eq. 13, 14) can be taken; the attached b2 (paper) would overdamp it (NOTES.md).
PIVOT_DAMPING_RATIO = 0.06


def _pivot_damping() -> float:
    k2 = gravity_spring(paper.chosen("m_p"), paper.chosen("d_cg"), paper.chosen("d_1"))
    return PIVOT_DAMPING_RATIO * 2.0 * math.sqrt(k2 * paper.si("m_2"))


@dataclass(frozen=True)
class RigParameters:
    """The rig's physics in SI. Defaults are the paper's table; hidden effects are off.

    ``b2`` is the attached pendulum's damping (pivot plus clevis: what the paper's b2 is);
    ``b2_pivot`` the detached pendulum's (the pivot alone).
    """

    m1: float = paper.si("m_1")
    m2: float = paper.si("m_2")
    b1: float = paper.si("b_1")
    b2: float = paper.si("b_2")
    b2_pivot: float = _pivot_damping()
    k: float = paper.si("k")
    spring_damping: float = 150.0        # structural, "quite small" (damping ratio ~0.3 %)
    d1: float = paper.chosen("d_1")
    d2: float = paper.chosen("d_2")
    m_p: float = paper.chosen("m_p")
    d_cg: float = paper.chosen("d_cg")
    brace_stiffness: float = 2.0e8       # a wooden brace: softer than steel
    brace_damping: float = 4.0e4
    R: float = paper.si("R")
    L: float = paper.si("L")
    k_t: float = paper.si("k_t")
    k_b: float = paper.si("k_b")
    N: float = paper.si("N")
    # hidden effects
    coulomb: float = 0.0                 # sliding friction level [N]
    static: float = 0.0                  # break-away friction [N]; below coulomb means = coulomb
    stribeck_velocity: float = 2.0e-3    # [m/s]
    presliding: float = 4.0e-6           # bristle deflection at break-away [m]
    mount_backlash: float = 0.0          # total play in the spring path [m]
    gear_backlash: float = 0.0           # total play at the gears, as nut travel [m]
    gear_motor_share: float = 0.85       # share of m1 on the motor side of the gears (eq. 1)
    gear_mesh_stiffness: float = 1.5e9   # [N/m] as nut travel
    gear_mesh_damping_ratio: float = 0.05
    voltage_limit: float = math.inf      # amplifier output limit [V]
    mode_frequency: float = 0.0          # extra pendulum mode [Hz]; 0: none
    mode_damping_ratio: float = 0.03
    mode_mass_ratio: float = 0.0         # modal mass as a share of m2

    @property
    def k2(self) -> float:
        """Gravity spring, eq. (12) [N/m]."""
        return gravity_spring(self.m_p, self.d_cg, self.d1)

    @property
    def force_constant(self) -> float:
        """k_t / N, eq. (9) [N/A]."""
        return self.k_t / self.N

    def hammer_equivalent(self, hammer_force: float) -> float:
        """Hammer force at the actuator's arm, eq. (10) corrected: F_d = F_h d2 / d1."""
        return hammer_force * self.d2 / self.d1

    def with_(self, **changes) -> "RigParameters":
        return replace(self, **changes)

    def to_dict(self) -> Dict[str, float]:
        return {k: (None if isinstance(v, float) and math.isinf(v) else v)
                for k, v in asdict(self).items()}


def dead_zone(d: float, half: float) -> float:
    """Deflection that reaches the spring through a play of total width ``2 half``."""
    if d > half:
        return d - half
    if d < -half:
        return d + half
    return 0.0


class RigModel:
    """The rig in one configuration: state layout and the right-hand side of its ODEs.

    State (plant part): ``x1, v1`` (screw side: what the resolver sees), ``xm, vm`` (motor
    side, gear backlash only), ``x2, v2`` (pendulum at arm d1), ``xq, vq`` (modal mass, extra
    mode only), ``z`` (friction bristle, friction only), ``I`` (motor current).

    :attr:`derivatives` ``(t, z, V, F_d) -> list`` is built once per configuration as a
    closure over plain floats: it is called four times per RK4 step.
    """

    def __init__(self, params: RigParameters, attachment: str = "attached"):
        if attachment not in ATTACHMENTS:
            raise ValueError(f"attachment must be one of {ATTACHMENTS}, got {attachment!r}")
        self.params = p = params
        self.attachment = attachment
        self.gear = p.gear_backlash > 0.0
        self.mode = p.mode_frequency > 0.0 and p.mode_mass_ratio > 0.0
        self.friction = max(p.coulomb, p.static) > 0.0
        names = ["x1", "v1"]
        if self.gear:
            names += ["xm", "vm"]
        names += ["x2", "v2"]
        if self.mode:
            names += ["xq", "vq"]
        if self.friction:
            names += ["z"]
        names += ["I"]
        self.state_names: Tuple[str, ...] = tuple(names)
        self.index = {n: i for i, n in enumerate(names)}
        self.n = len(names)
        self.is_linear = not (self.gear or self.friction or p.mount_backlash > 0.0
                              or math.isfinite(p.voltage_limit))
        self.derivatives: Callable[[float, List[float], float, float], List[float]] = \
            self._build_rhs()

    # ------------------------------------------------------------------ outputs
    def initial_state(self, x2: float = 0.0) -> List[float]:
        z = [0.0] * self.n
        z[self.index["x2"]] = x2
        return z

    def applied_voltage(self, v: float) -> float:
        lim = self.params.voltage_limit
        return v if -lim <= v <= lim else math.copysign(lim, v)

    def load_force(self, z) -> float:
        """Force in the spring path, what the load cell measures (+ compression)."""
        if self.attachment == "detached":
            return 0.0
        p, i = self.params, self.index
        d = z[i["x1"]] - z[i["x2"]]
        half = 0.5 * p.mount_backlash
        if half > 0.0 and -half <= d <= half:
            return 0.0
        return p.k * dead_zone(d, half) + p.spring_damping * (z[i["v1"]] - z[i["v2"]])

    # ------------------------------------------------------------------ the ODEs
    def _build_rhs(self):
        """The ODEs as one closure over plain floats (see the class docstring).

        Longer than most functions on purpose: every force of Fig. 3-5 is written out in the
        one function the integrator calls four times per RK4 step, without calls between.
        """
        p, ix = self.params, self.index
        attached = self.attachment != "detached"
        braced = self.attachment == "braced"
        gear, mode, friction = self.gear, self.mode, self.friction
        kF = p.force_constant
        R, L, ke = p.R, p.L, p.k_b / p.N
        k, c = p.k, p.spring_damping
        half_mount = 0.5 * p.mount_backlash
        b2 = p.b2 if attached else p.b2_pivot
        k2 = p.k2
        kb, cb = (p.brace_stiffness, p.brace_damping) if braced else (0.0, 0.0)
        vlim = p.voltage_limit
        if gear:
            mm = p.gear_motor_share * p.m1
            ms = p.m1 - mm
            # the actuator's viscous friction is mostly in the screw and nut
            b1m, b1s = 0.3 * p.b1, 0.7 * p.b1
            kg = p.gear_mesh_stiffness
            cg = 2.0 * p.gear_mesh_damping_ratio * math.sqrt(kg * mm * ms / p.m1)
            half_gear = 0.5 * p.gear_backlash
        else:
            ms, b1s = p.m1, p.b1
        if mode:
            mq = p.mode_mass_ratio * p.m2
            m2r = p.m2 - mq
            wq = 2.0 * math.pi * p.mode_frequency
            kq = mq * wq * wq
            cq = 2.0 * p.mode_damping_ratio * mq * wq
        else:
            m2r = p.m2
        if friction:
            fc = p.coulomb
            fs = max(p.static, p.coulomb)
            vs = p.stribeck_velocity
            sigma0 = fs / p.presliding
            # bristle damping at a damping ratio of 0.25 of the presliding oscillation
            sigma1 = 0.5 * math.sqrt(sigma0 * ms)
        i1, iv1, i2, iv2, iI = ix["x1"], ix["v1"], ix["x2"], ix["v2"], ix["I"]
        im, ivm = ix.get("xm"), ix.get("vm")
        iq, ivq = ix.get("xq"), ix.get("vq")
        iz = ix.get("z")
        n = self.n
        inv_ms, inv_m2r, inv_L = 1.0 / ms, 1.0 / m2r, 1.0 / L

        def rhs(t: float, z, V: float, Fd: float) -> List[float]:
            d = [0.0] * n
            v1 = z[iv1]
            x2 = z[i2]
            v2 = z[iv2]
            cur = z[iI]
            if vlim < V:
                V = vlim
            elif V < -vlim:
                V = -vlim
            # spring path (load cell)
            if attached:
                dx = z[i1] - x2
                if half_mount > 0.0:
                    if dx > half_mount:
                        ft = k * (dx - half_mount) + c * (v1 - v2)
                    elif dx < -half_mount:
                        ft = k * (dx + half_mount) + c * (v1 - v2)
                    else:
                        ft = 0.0
                else:
                    ft = k * dx + c * (v1 - v2)
            else:
                ft = 0.0
            # friction on the nut (LuGre)
            if friction:
                zz = z[iz]
                g = fc + (fs - fc) * math.exp(-(v1 / vs) ** 2)
                dz = v1 - sigma0 * abs(v1) * zz / g
                ff = sigma0 * zz + sigma1 * dz
                d[iz] = dz
            else:
                ff = 0.0
            # actuator
            if gear:
                vm = z[ivm]
                dg = z[im] - z[i1]
                if dg > half_gear:
                    fg = kg * (dg - half_gear) + cg * (vm - v1)
                elif dg < -half_gear:
                    fg = kg * (dg + half_gear) + cg * (vm - v1)
                else:
                    fg = 0.0
                d[im] = vm
                d[ivm] = (kF * cur - b1m * vm - fg) / mm
                d[iv1] = (fg - b1s * v1 - ff - ft) * inv_ms
                v_motor = vm
            else:
                d[iv1] = (kF * cur - b1s * v1 - ff - ft) * inv_ms
                v_motor = v1
            d[i1] = v1
            # pendulum
            f2 = ft - b2 * v2 - k2 * x2 + Fd
            if braced:
                f2 -= kb * x2 + cb * v2
            if mode:
                fq = kq * (z[iq] - x2) + cq * (z[ivq] - v2)
                f2 += fq
                d[iq] = z[ivq]
                d[ivq] = -fq / mq
            d[i2] = v2
            d[iv2] = f2 * inv_m2r
            # motor electrics
            d[iI] = (V - R * cur - ke * v_motor) * inv_L
            return d

        return rhs

    def linear_matrices(self) -> Tuple[np.ndarray, np.ndarray]:
        """``A`` and ``B`` of ``z' = A z + B [V, F_d]`` for a linear configuration.

        Read off the right-hand side itself (it is linear, so each column is exact up to
        rounding): the fast path of :mod:`.integrate` then applies the same RK4.
        """
        if not self.is_linear:
            raise ValueError("the configuration has a nonlinear effect: no A, B")
        n = self.n
        A = np.zeros((n, n))
        for j in range(n):
            e = [0.0] * n
            e[j] = 1.0
            A[:, j] = self.derivatives(0.0, e, 0.0, 0.0)
        B = np.zeros((n, 2))
        B[:, 0] = self.derivatives(0.0, [0.0] * n, 1.0, 0.0)
        B[:, 1] = self.derivatives(0.0, [0.0] * n, 0.0, 1.0)
        return A, B
