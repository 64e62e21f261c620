"""Plant parameters in SI, the rig configurations, and the one parameters-file format.

The parameters file is a ROS 2 parameters YAML (``<node>: {ros__parameters: {...}}``), so the
same file feeds ``ros2 run ... --ros-args --params-file``, the in-process simulation and, later,
the estimator's output. Section ``tvc_plant_sim`` holds :class:`PlantParameters`, section
``tvc_controller`` the controller's parameters (read by ``tvc_controller`` itself).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Dict, Mapping

from tvc_common import paper
from tvc_common.errors import InvalidParameter
from tvc_common.params_file import PLANT_SECTION, close_match, load_params_file

#: Rig structures (issue 2): the paper's two-mass rig and a rigid single-axis rig.
RIGS = ("pendulum", "rigid")
#: How the actuator meets the pendulum: experiments need all three.
ATTACHMENTS = ("attached", "detached", "braced")
#: Each sensor's datasheet fields (channel -> noise rms, offset, resolution), all in the
#: channel's SI unit; the resolver's resolution is ``screw_lead / 2**resolver_bits``.
SENSOR_FIELDS = {
    "resolver": ("resolver_noise", "resolver_offset", "resolver_bits"),
    "current": ("current_noise", "current_offset", "current_resolution"),
    "load_cell": ("load_noise", "force_offset", "load_resolution"),
    "string_pot": ("position_noise", "position_offset", "position_resolution"),
    "voltage": ("voltage_noise", "voltage_offset", "voltage_resolution"),
    "hammer": ("hammer_noise", "hammer_offset", "hammer_resolution"),
}
#: Where the logged voltage channel is measured (``voltage_measured``): ``commanded``, the
#: controller's voltage command (so far); ``after_drive``, at the motor terminals - after the
#: drive's voltage clip, its actuation delay and its current fold-back - and then delayed by
#: ``voltage_delay``. With the current loop in the drive there is no voltage command: the
#: logged voltage is the drive's whatever this says (``voltage_delay`` still acts with
#: ``after_drive``).
VOLTAGE_MEASURED = ("commanded", "after_drive")


#: The simulated drive's hardware limits (the values a real drive has; :mod:`tvc_common.paper`
#: CHOSEN). ``PlantParameters()`` leaves them off (infinite) so that a trace computed without
#: them stays bit-identical; the shipped parameters files (``config/paper.yaml``) set them.
DRIVE_HARDWARE_LIMITS = {"voltage_limit": paper.chosen("drive_voltage_limit"),
                         "drive_current_limit": paper.chosen("drive_current_limit")}


def screw_ratio(n1: float, n2: float, lead: float) -> float:
    """Nut travel per motor radian, eq. (2): N = n1 l / (2 pi n2)  [m/rad]."""
    return n1 * lead / (2.0 * math.pi * n2)


def actuator_mass(J_m: float, J_g1: float, J_s: float, J_g2: float,
                  n1: float, n2: float, lead: float) -> float:
    """Actuator equivalent mass, eq. (1): m1 = (J_m + J_g1)/N^2 + (J_s + J_g2)(2 pi/l)^2 [kg].

    The first term is the motor side of the gears, the second the screw side; the gear-backlash
    model splits m1 at exactly this point.
    """
    N = screw_ratio(n1, n2, lead)
    return (J_m + J_g1) / N**2 + (J_s + J_g2) * (2.0 * math.pi / lead) ** 2


def pendulum_mass(J_p: float, d1: float) -> float:
    """Pendulum equivalent mass at the actuator's arm, eq. (8): m2 = J_p / d1^2 [kg]."""
    return J_p / d1**2


def gravity_spring(m_p: float, d_cg: float, d1: float, g: float = paper.STANDARD_GRAVITY) -> float:
    """Pendulum's equivalent spring rate from gravity, eq. (12): k2 = m_p g d_cg / d1^2 [N/m]."""
    return m_p * g * d_cg / d1**2


def motor_force_constant(k_t: float, N: float) -> float:
    """Force at the nut per ampere, eq. (9): F = k_t I / N, so k_t/N [N/A]."""
    return k_t / N


def hammer_force_at_actuator(F_h: float, d1: float, d2: float) -> float:
    """Equivalent disturbance force at the actuator's arm, eq. (10) corrected: F_d = F_h d2/d1."""
    return F_h * d2 / d1


#: The fields whose infinity means "disabled" (a parameters file's null or .inf); every
#: other number must be finite.
INFINITE_ALLOWED = ("voltage_limit", "drive_current_limit", "hard_stop")


@dataclass(frozen=True)
class PlantParameters:
    """Everything the plant simulation needs, in SI. Defaults are the paper's rig.

    Nonlinear effects (Fig. 5 and the diagnosis library) are all off by default: a zero width,
    a zero force, an infinite limit. Each is one field, so a parameters file turns it on.
    """

    # rig structure
    rig: str = "pendulum"
    attachment: str = "attached"
    # mechanics (paper table), eq. (1), (8)
    m1: float = paper.si("m_1")
    m2: float = paper.si("m_2")
    b1: float = paper.si("b_1")
    b2: float = paper.si("b_2")
    spring_rate: float = paper.si("k")
    spring_damping: float = 0.0          # structural damping of the spring, "quite small"
    # pendulum geometry (chosen, see paper.CHOSEN); k2 is used only when gravity_spring is on
    d1: float = paper.chosen("d_1")
    d2: float = paper.chosen("d_2")
    m_p: float = paper.chosen("m_p")
    d_cg: float = paper.chosen("d_cg")
    gravity_spring: bool = False
    gravity_spring_rate: float = 0.0     # k2 when gravity_spring is on [N/m]; 0: eq. (12)
    # a rigid rig's load mass (rig="rigid"): moves with the nut, no spring between
    load_mass: float = 0.0
    # motor (paper table)
    R: float = paper.si("R")
    L: float = paper.si("L")
    k_t: float = paper.si("k_t")
    k_b: float = paper.si("k_b")
    N: float = paper.si("N")
    # configuration-dependent values (attachment): the brace holding the pendulum (braced),
    # and the pendulum's own damping when the actuator is detached (no clevis, no mount)
    brace_stiffness: float = 5.0e8
    brace_damping: float = 0.0           # brace's damping to ground when braced [N s/m]
    b2_detached: float = 0.0             # pendulum damping, detached [N s/m]; 0: = b2
    # --- nonlinear effects, off by default ---
    gear_backlash: float = 0.0           # total play between motor and screw, as nut travel [m]
    gear_motor_fraction: float = 0.87    # share of m1 on the motor side of the gears, eq. (1)
    gear_mesh_stiffness: float = 2.0e9   # gear-mesh contact stiffness, as nut translation [N/m]
    mount_backlash: float = 0.0          # total play in the spring path [m]
    coulomb_friction: float = 0.0        # actuator Coulomb (sliding) friction [N]
    static_friction: float = 0.0         # actuator break-away friction [N]; 0 means = coulomb
    stick_velocity: float = 1.0e-5       # below this the actuator may stick [m/s]
    friction_asymmetry: float = 0.0      # viscous b1 is b1 (1 +/- a) for +/- velocity
    coulomb_asymmetry: float = 0.0       # Coulomb/static friction is F (1 +/- a) for +/- motion
    nonlinear_stiffness: float = 0.0     # cubic spring term k3 (x1 - x2)^3 [N/m^3]
    voltage_limit: float = math.inf      # the drive's output voltage limit [V]; inf: none
    drive_current_limit: float = math.inf  # the drive's own current limit [A]; inf: none
    actuation_delay: float = 0.0         # transport delay on the applied voltage [s]
    mode_frequency: float = 0.0          # unmodelled structural mode of the pendulum [Hz]; 0 off
    mode_damping: float = 0.02
    mode_mass_ratio: float = 0.1         # modal mass as a share of m2
    hard_stop: float = paper.chosen("hard_stop")   # end of stroke [m]; inf disables
    hard_stop_stiffness: float = 1.0e9
    hard_stop_damping: float = 2.0e5
    # --- sensors: each channel's datasheet (see SENSOR_FIELDS); published value =
    # quantise(true + offset + noise), a resolution of 0 = ideal ---
    seed: int = 0
    resolver_bits: int = 0               # bits per screw revolution; 0 = ideal
    screw_lead: float = 5.08e-3          # [m per screw revolution], for the resolver
    resolver_noise: float = 0.0          # rms [m]
    resolver_offset: float = 0.0         # [m]
    current_noise: float = 0.0           # rms [A]
    current_offset: float = 0.0          # dc offset [A]
    current_resolution: float = 0.0      # quantisation step [A]
    current_offset_in_loop: bool = True  # the controller sees the offset too (False: the
    #                                      logged channel only, as on hardware)
    load_noise: float = 0.0              # rms [N]
    force_offset: float = 0.0            # load-cell offset [N]
    load_resolution: float = 0.0         # [N]
    position_noise: float = 0.0          # string potentiometer rms [m]
    position_offset: float = 0.0         # [m]
    position_resolution: float = 0.0     # [m]
    voltage_noise: float = 0.0           # logged motor voltage, rms [V]
    voltage_offset: float = 0.0          # [V]
    voltage_resolution: float = 0.0      # [V]
    voltage_measured: str = "commanded"  # where the logged voltage is (VOLTAGE_MEASURED)
    voltage_delay: float = 0.0           # transport delay of the logged voltage, after_drive
    #                                      only [s]
    hammer_noise: float = 0.0            # hammer's force transducer, rms [N]
    hammer_offset: float = 0.0           # [N]
    hammer_resolution: float = 0.0       # [N]
    sensor_delay: float = 0.0            # transport delay on the load cell [s]
    resolver_log_delay: float = 0.0      # transport delay of the logged resolver channel [s]
    #                                      (the logged channel only: the controller reads
    #                                      the resolver undelayed)
    # --- integration ---
    substeps: int = 0                    # 0: chosen from the stiffest active element

    # ---------------------------------------------------------------- derived values
    @property
    def k2(self) -> float:
        """Gravity spring when enabled (``gravity_spring_rate``, or eq. (12) if that is 0), else
        0."""
        if not self.gravity_spring:
            return 0.0
        if self.gravity_spring_rate > 0:
            return self.gravity_spring_rate
        return gravity_spring(self.m_p, self.d_cg, self.d1)

    @property
    def pendulum_damping(self) -> float:
        """The pendulum's viscous damping in this configuration [N s/m]: ``b2_detached`` when
        detached (if given), else ``b2`` (which, attached or braced, includes the clevis)."""
        if self.attachment == "detached" and self.b2_detached > 0:
            return self.b2_detached
        return self.b2

    @property
    def force_constant(self) -> float:
        """k_t / N, eq. (9) [N/A]."""
        return motor_force_constant(self.k_t, self.N)

    @property
    def J_p(self) -> float:
        """Pendulum inertia about its pivot, from eq. (8): J_p = m2 d1^2 [kg m^2]."""
        return self.m2 * self.d1**2

    def with_(self, **changes: Any) -> "PlantParameters":
        """A copy with some fields changed, validated."""
        out = replace(self, **changes)
        out.validate()
        return out

    def validate(self) -> None:
        """Raise :class:`InvalidParameter` (one line) for values that cannot be simulated."""
        if self.rig not in RIGS:
            raise InvalidParameter(f"rig={self.rig!r}: must be one of {', '.join(RIGS)}")
        if self.attachment not in ATTACHMENTS:
            raise InvalidParameter(
                f"attachment={self.attachment!r}: must be one of {', '.join(ATTACHMENTS)}")
        positive = ("m1", "m2", "R", "L", "k_t", "N", "d1", "d2", "screw_lead",
                    "gear_mesh_stiffness", "brace_stiffness", "hard_stop_stiffness")
        nonneg = ("b1", "b2", "spring_rate", "spring_damping", "m_p", "d_cg", "load_mass",
                  "k_b", "gear_backlash", "mount_backlash", "coulomb_friction",
                  "static_friction", "stick_velocity", "gravity_spring_rate",
                  "nonlinear_stiffness", "actuation_delay", "mode_frequency", "mode_damping",
                  "current_noise", "load_noise", "position_noise", "sensor_delay",
                  "hard_stop_damping", "brace_damping", "b2_detached", "resolver_noise",
                  "current_resolution", "load_resolution", "position_resolution",
                  "voltage_noise", "voltage_resolution", "hammer_noise", "hammer_resolution",
                  "voltage_delay", "resolver_log_delay")
        for name in positive + nonneg:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                # an infinite mass or resistance gives NaN in the simulator
                raise InvalidParameter(f"{name}={value!r}: must be a finite number")
            if name in positive and not value > 0:
                raise InvalidParameter(f"{name}={value!r}: must be > 0 (SI units)")
            if name in nonneg and value < 0:
                raise InvalidParameter(f"{name}={value!r}: must be >= 0 (SI units)")
        if not 0.0 < self.gear_motor_fraction < 1.0:
            raise InvalidParameter(
                f"gear_motor_fraction={self.gear_motor_fraction!r}: must lie in (0, 1)")
        for name in ("friction_asymmetry", "coulomb_asymmetry"):
            value = getattr(self, name)
            # negative: stronger friction retracting than extending
            if not isinstance(value, (int, float)) or not -1.0 < value < 1.0:
                raise InvalidParameter(f"{name}={value!r}: must lie in (-1, 1)")
        if not 0.0 < self.mode_mass_ratio < 1.0:
            raise InvalidParameter(f"mode_mass_ratio={self.mode_mass_ratio!r}: must lie in (0, 1)")
        if self.static_friction and self.static_friction < self.coulomb_friction:
            raise InvalidParameter(
                f"static_friction={self.static_friction!r}: must be >= coulomb_friction "
                f"({self.coulomb_friction!r}) or 0")
        for name in ("voltage_limit", "drive_current_limit"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                    not value > 0:
                raise InvalidParameter(f"{name}={value!r}: must be > 0 (inf: no limit)")
        if not self.hard_stop > 0:
            raise InvalidParameter(f"hard_stop={self.hard_stop!r}: must be > 0 (inf disables)")
        for name in ("resolver_offset", "current_offset", "force_offset", "position_offset",
                     "voltage_offset", "hammer_offset"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                raise InvalidParameter(f"{name}={value!r}: must be a finite number (SI units)")
        if self.voltage_measured not in VOLTAGE_MEASURED:
            raise InvalidParameter(f"voltage_measured={self.voltage_measured!r}: must be one "
                                   f"of {', '.join(VOLTAGE_MEASURED)}"
                                   f"{close_match(self.voltage_measured, VOLTAGE_MEASURED)}")
        if self.voltage_delay > 0 and self.voltage_measured != "after_drive":
            raise InvalidParameter(f"voltage_delay={self.voltage_delay!r}: a delay of the "
                                   "voltage measured after the drive; set voltage_measured: "
                                   "after_drive, or the delay to 0")
        if not isinstance(self.current_offset_in_loop, bool):
            raise InvalidParameter(
                f"current_offset_in_loop={self.current_offset_in_loop!r}: must be true or false")
        if not 0 <= int(self.resolver_bits) <= 32:
            raise InvalidParameter(f"resolver_bits={self.resolver_bits!r}: must be 0..32")
        if self.substeps < 0:
            raise InvalidParameter(f"substeps={self.substeps!r}: must be >= 0")

    # ---------------------------------------------------------------- mapping I/O
    def to_mapping(self) -> Dict[str, Any]:
        """Every field by name, infinity as ``None``: the parameters file's section."""
        out = asdict(self)
        # YAML and ROS parameters have no infinity literal that every reader accepts.
        return {k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in out.items()}

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any],
                     where: str = "parameters") -> "PlantParameters":
        """Build from a mapping; unknown names and wrong types are one-line errors."""
        known = {f.name: f for f in fields(cls)}
        kwargs: Dict[str, Any] = {}
        for name, value in values.items():
            if name not in known:
                raise InvalidParameter(f"{where}: unknown plant parameter {name!r}"
                                       f"{close_match(name, known)}")
            default = getattr(cls(), name)
            if value is None and name in INFINITE_ALLOWED:
                value = math.inf
            try:
                if isinstance(default, bool):
                    if not isinstance(value, bool):
                        raise TypeError
                elif isinstance(value, bool) or value is None or (
                        isinstance(value, str) and not isinstance(default, str)):
                    # YAML true is not 1 kg, nor null 0, nor "2400" (quoted: a string) a number
                    raise TypeError
                elif isinstance(default, int):
                    if float(value) != int(float(value)):
                        raise ValueError   # 12.7 bits is not 12 bits
                    value = int(float(value))
                elif isinstance(default, float):
                    value = float(value)
                elif isinstance(default, str):
                    value = str(value)
            except (TypeError, ValueError, OverflowError):
                raise InvalidParameter(
                    f"{where}: {name}={value!r} has the wrong type "
                    f"(expected {type(default).__name__})") from None
            if isinstance(value, float) and not math.isfinite(value) and not (
                    value == math.inf and name in INFINITE_ALLOWED):
                allowed = ", ".join(INFINITE_ALLOWED)
                raise InvalidParameter(f"{where}: {name}={value!r} must be a finite number "
                                       f"(only {allowed} may be .inf or null: disabled)")
            kwargs[name] = value
        out = cls(**kwargs)
        try:
            out.validate()
        except InvalidParameter as exc:
            raise InvalidParameter(f"{where}: {exc}") from None
        return out


def plant_parameters_from_file(path: str) -> PlantParameters:
    """The plant section of a parameters file (defaults for what it leaves out), validated."""
    sections = load_params_file(path)
    return PlantParameters.from_mapping(sections.get(PLANT_SECTION, {}), where=path)


