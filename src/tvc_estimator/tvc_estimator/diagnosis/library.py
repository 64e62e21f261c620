"""The library of candidate effects: the physics a linear model leaves out.

Each :class:`Candidate` says which plant (or controller) fields it sets, its parameters in
fit space with bounds, which subsystem relations it changes (where its evidence must be),
which regimes show it, which output signals it touches, and how its fitted parameters map to
the contract's names and SI units.

=====================  ==================  ========================================  ===========
effect (variant)       relations           parameters (contract)                     shows in
=====================  ==================  ========================================  ===========
gear_backlash          actuator_mechanics  width_m                                   reversals,
                                                                                     ring-down
mount_backlash         transmission        width_m (+ spring_rate re-estimated)      small force
coulomb_friction       actuator_mechanics  coulomb_N, static_N (+ b1)                reversals,
                                                                                     slow motion
asymmetric_friction    actuator_mechanics  viscous_pos/neg_Ns_per_m,                 steady
                                           coulomb_pos/neg_N (+ b1)                  velocity
saturation (voltage)   motor_electrics     voltage_limit_V                           near limits
saturation (current)   controller          current_limit_A                           near limits
time_delay (actuation) motor_electrics     delay_s                                   transients
time_delay (load cell) transmission, mech. delay_s                                   transients
time_delay (resolver)  controller, sensors, delay_s                                   motion
                       transmission
unmodeled_mode         pendulum            frequency_hz, damping_ratio (mass_ratio)  hammer,
                                                                                     sweeps
gravity_spring         pendulum            k2_N_per_m                                large amp.
nonlinear_stiffness    transmission        k3_N_per_m3 (+ spring_rate)               large force
force_offset           transmission, mech. offset_N (+ spring_rate)                  everywhere
=====================  ==================  ========================================  ===========

Fit-space parameters are plant-field values (so the fitted model *is* a parameters file);
``linked`` parameters are linear plant parameters re-estimated with the effect (they shift
when the effect was absorbed into them, e.g. b1 soaking up Coulomb friction).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

from tvc_estimator.diagnosis.prepared import TAIL


@dataclass(frozen=True)
class Param:
    """One fit-space parameter: a plant (or controller, ``on="ctrl"``) field."""

    field: str
    unit: str
    lo: float
    hi: float
    kind: str = "linear"        # linear | log | integer (whole control periods)
    on: str = "plant"


@dataclass(frozen=True)
class Candidate:
    """One candidate effect: the contract's effect (name, variant, where), the relations,
    signals and regimes where it shows, and its fit-space parameters."""

    name: str                               # contract effect name
    variant: str                            # e.g. "voltage", "actuation"; "" if one form
    where: str                              # contract `where`
    relations: Tuple[str, ...]              # subsystem relations it changes
    touches: Tuple[str, ...]                # output signals where it shows first (reading
                                            # aid; the fit gate looks at every signal)
    regimes: Tuple[str, ...]                # regimes where it shows
    params: Tuple[Param, ...]               # the effect's own parameters
    linked: Tuple[Param, ...] = ()          # linear parameters re-estimated with it
    fixed: Tuple[Tuple[str, Any], ...] = ()  # plant fields set when the effect is on
    description: str = ""
    costly: bool = False                    # fitted only where its relations show excess

    @property
    def key(self) -> str:
        """The candidate's key: ``name:variant``, or ``name`` for an effect of one form."""
        return f"{self.name}:{self.variant}" if self.variant else self.name

    @property
    def all_params(self) -> Tuple[Param, ...]:
        """Every fit-space parameter: the effect's own, then the linked linear ones."""
        return self.params + self.linked

    def apply(self, plant, ctrl, values: Sequence[float], period: float):
        """The model with this effect's fit-space ``values`` (params then linked)."""
        pc: Dict[str, Any] = dict(self.fixed)
        cc: Dict[str, Any] = {}
        for p, v in zip(self.all_params, values):
            v = float(v)
            if p.kind == "integer":
                v = float(int(round(v))) * period
            (pc if p.on == "plant" else cc)[p.field] = v
        if self.name == "asymmetric_friction" and plant.coulomb_friction <= 0:
            pc.pop("coulomb_asymmetry", None)
        new_plant = plant.with_(**pc) if pc else plant
        new_ctrl = ctrl.replace(**cc).validate() if cc else ctrl
        return new_plant, new_ctrl

    def initial(self, plant, ctrl, period: float) -> List[float]:
        """Start values in fit space: the model's current values (integer kinds in control
        periods), or ``lo`` (log kinds: the geometric mean of the bounds) where a value is not
        finite or out of bounds."""
        out = []
        for p in self.all_params:
            cur = getattr(plant if p.on == "plant" else ctrl, p.field)
            if isinstance(cur, bool):
                cur = float(cur)
            if p.kind == "integer":
                cur = cur / period
            if not (isinstance(cur, (int, float)) and math.isfinite(cur)) or not (
                    p.lo <= cur <= p.hi):
                cur = p.lo if p.kind != "log" else math.sqrt(p.lo * p.hi)
            out.append(float(cur))
        return out


def _contract_value(name: str, unit: str, value: Optional[float],
                    ci: Optional[Tuple[float, float]]) -> Dict[str, Any]:
    return {"value": None if value is None else float(value), "unit": unit,
            "ci95": None if ci is None else [float(ci[0]), float(ci[1])]}


def contract_parameters(cand: Candidate, plant, ctrl, breakaway_seen: bool = False
                        ) -> Dict[str, Tuple[Optional[float], str]]:
    """The contract's parameters of ``cand`` read from a fitted model (value, unit)."""
    p = plant
    n = cand.name
    if n in ("gear_backlash",):
        return {"width_m": (p.gear_backlash, "m")}
    if n == "mount_backlash":
        return {"width_m": (p.mount_backlash, "m")}
    if n == "coulomb_friction":
        # static 0 means "= coulomb" in the plant; None where no break-away was seen
        static = p.static_friction if p.static_friction > 0 else (
            p.coulomb_friction if breakaway_seen else None)
        return {"coulomb_N": (p.coulomb_friction, "N"), "static_N": (static, "N")}
    if n == "asymmetric_friction":
        a, ac = p.friction_asymmetry, p.coulomb_asymmetry
        return {"viscous_pos_Ns_per_m": (p.b1 * (1 + a), "N s/m"),
                "viscous_neg_Ns_per_m": (p.b1 * (1 - a), "N s/m"),
                "coulomb_pos_N": (p.coulomb_friction * (1 + ac), "N"),
                "coulomb_neg_N": (p.coulomb_friction * (1 - ac), "N")}
    if n == "saturation":
        if cand.variant == "voltage":
            return {"voltage_limit_V": (p.voltage_limit, "V")}
        return {"current_limit_A": (ctrl.current_limit, "A")}
    if n == "time_delay":
        return {"delay_s": (getattr(p, DELAY_FIELDS[cand.variant]), "s")}
    if n == "unmodeled_mode":
        return {"frequency_hz": (p.mode_frequency, "Hz"),
                "damping_ratio": (p.mode_damping, "1"),
                "mass_ratio": (p.mode_mass_ratio, "1")}
    if n == "gravity_spring":
        return {"k2_N_per_m": (p.k2, "N/m")}
    if n == "nonlinear_stiffness":
        return {"k3_N_per_m3": (p.nonlinear_stiffness, "N/m^3")}
    if n == "force_offset":
        return {"offset_N": (p.force_offset, "N")}
    return {}


INF = float("inf")

#: The plant field of each ``time_delay`` variant: the drive's (on the applied voltage), the
#: load cell's (in the loop) and the logged resolver channel's (the logged channel only).
DELAY_FIELDS = {"actuation": "actuation_delay", "load_force": "sensor_delay",
                "actuator_position": "resolver_log_delay"}
#: Delays of a logged channel that the relations undo by advancing it: at most ``TAIL``
LOGGED_DELAYS = ("resolver_log_delay",)

#: Every candidate the diagnosis tries, in the order ties are broken.
CANDIDATES: Tuple[Candidate, ...] = (
    Candidate("force_offset", "", "sensors",
              ("transmission", "actuator_mechanics", "pendulum"), ("load_force",),
              ("rest", "steady_velocity", "large_amplitude", "small_amplitude"),
              (Param("force_offset", "N", -2e4, 2e4),),
              # the linear update ran without the offset: where the spring's deflection has
              # a mean (braced, a step), k absorbed part of it; re-estimated with it, or the
              # leftover k error passes for a hardening spring (the reference rig's force
              # offsets of 22 and 65 N each came with a false k3)
              (Param("spring_rate", "N/m", 1e5, 1e9),),
              description="constant load-cell offset"),
    Candidate("mount_backlash", "", "transmission", ("transmission",), ("load_force",),
              ("small_amplitude", "velocity_reversal", "free_ring_down"),
              (Param("mount_backlash", "m", 5e-8, 2e-3, "log"),),
              (Param("spring_rate", "N/m", 1e5, 1e9),),
              description="play in the spring path: no force inside the gap"),
    Candidate("nonlinear_stiffness", "", "transmission", ("transmission",), ("load_force",),
              ("large_amplitude", "free_ring_down", "near_limits"),
              (Param("nonlinear_stiffness", "N/m^3", 0.0, 1e17),),
              (Param("spring_rate", "N/m", 1e5, 1e9),),
              description="hardening spring, k3 (x1 - x2)^3"),
    Candidate("time_delay", "load_force", "load_force",
              ("transmission", "actuator_mechanics", "pendulum"), ("load_force",),
              ("free_ring_down", "large_amplitude"),
              (Param("sensor_delay", "s", 1, 60, "integer"),),
              description="load-cell transport delay, whole control periods"),
    # the resolver's logged channel late, the loop's reading not: every relation that reads
    # the position sees it (the controller re-run, the voltage channel, the spring's
    # deflection; the mechanics and electrics through a velocity derived from it), up to a
    # few periods of a logger's transport lag
    Candidate("time_delay", "actuator_position", "actuator_position",
              ("controller", "sensors", "transmission", "actuator_mechanics",
               "motor_electrics"), ("actuator_position", "current_command"),
              ("large_amplitude", "steady_velocity", "velocity_reversal"),
              (Param("resolver_log_delay", "s", 1, 20, "integer"),),
              description="transport delay of the logged resolver channel, whole periods"),
    Candidate("time_delay", "actuation", "actuation", ("motor_electrics",),
              ("actuator_position", "load_force"),
              ("large_amplitude", "near_limits", "free_ring_down"),
              (Param("actuation_delay", "s", 1, 60, "integer"),),
              description="drive transport delay on the applied voltage"),
    Candidate("saturation", "voltage", "motor_electrics", ("motor_electrics",),
              ("motor_current",), ("near_limits",),
              (Param("voltage_limit", "V", 0.5, 1e3),),
              description="amplifier output voltage limit"),
    Candidate("saturation", "current", "controller", ("controller",),
              ("current_command", "motor_current"), ("near_limits",),
              (Param("current_limit", "A", 1e-3, 1e3, on="ctrl"),),
              description="current-command clamp of the drive"),
    Candidate("coulomb_friction", "", "actuator_mechanics", ("actuator_mechanics",),
              ("motor_current", "current_command"),
              ("velocity_reversal", "rest", "steady_velocity"),
              (Param("coulomb_friction", "N", 0.0, 5e4),),
              (Param("b1", "N s/m", 0.0, 1e7),),
              description="Coulomb (sliding) friction with break-away (static) friction"),
    Candidate("asymmetric_friction", "", "actuator_mechanics", ("actuator_mechanics",),
              ("motor_current", "current_command"), ("steady_velocity", "large_amplitude"),
              (Param("friction_asymmetry", "1", -0.95, 0.95),
               Param("coulomb_asymmetry", "1", -0.95, 0.95)),
              (Param("b1", "N s/m", 0.0, 1e7),),
              description="direction-dependent friction (viscous, and Coulomb if present)"),
    Candidate("gear_backlash", "", "actuator_mechanics",
              ("actuator_mechanics", "motor_electrics"),
              ("motor_current", "load_force"),
              ("velocity_reversal", "free_ring_down", "small_amplitude"),
              (Param("gear_backlash", "m", 5e-8, 2e-3, "log"),),
              description="play between motor and screw (resolver after the gears)",
              costly=True),
    Candidate("unmodeled_mode", "", "pendulum", ("pendulum",), ("load_force",),
              ("free_ring_down", "large_amplitude"),
              (Param("mode_frequency", "Hz", 3.0, 300.0, "log"),
               Param("mode_damping", "1", 1e-3, 0.7, "log"),
               Param("mode_mass_ratio", "1", 1e-4, 0.9, "log")),
              description="structural mode of the pendulum (engine)"),
    Candidate("gravity_spring", "", "pendulum", ("pendulum",),
              ("pendulum_position",), ("large_amplitude", "steady_velocity"),
              (Param("gravity_spring_rate", "N/m", 1.0, 1e8),),
              fixed=(("gravity_spring", True),),
              description="pendulum's gravity spring k2, eq. (12)"),
)


#: A band is observed up to this share of the sampling rate (0.4 fs: below Nyquist, with
#: room for the relations' low-pass and the anti-alias filter of a real logger).
OBSERVED_SHARE = 0.4


def observable(cands: Sequence[Candidate], period: float) -> List[Candidate]:
    """The candidates with their frequency parameters limited to what a recording sampled at
    ``period`` [s] observes (a mode above ``OBSERVED_SHARE`` of the sampling rate cannot be
    seen in it, so it is not searched there), and a logged channel's delay to the end every
    relation leaves out (:data:`~tvc_estimator.diagnosis.prepared.TAIL`)."""
    top = OBSERVED_SHARE / period
    longest = max(1, int(round(TAIL / period)))
    out = []
    for c in cands:
        params = tuple(Param(p.field, p.unit, p.lo, min(p.hi, top), p.kind, p.on)
                       if p.unit == "Hz" and p.hi > top else
                       Param(p.field, p.unit, p.lo, longest, p.kind, p.on)
                       if p.field in LOGGED_DELAYS and p.hi > longest else p
                       for p in c.params)
        if any(p.unit == "Hz" and p.hi <= p.lo for p in params):
            continue
        out.append(dataclasses.replace(c, params=params) if params != c.params else c)
    return out


def candidate(key: str) -> Candidate:
    """The candidate of ``key`` (``name:variant``, or the name of an effect of one form);
    KeyError if there is none."""
    for c in CANDIDATES:
        if c.key == key or (c.name == key and not c.variant):
            return c
    raise KeyError(key)


def applicable(cand: Candidate, plant, ctrl, available: Sequence[str]) -> bool:
    """Can ``cand`` be tried: its relations available, not already fully in the model?"""
    if not any(r in available for r in cand.relations):
        return False
    return True
