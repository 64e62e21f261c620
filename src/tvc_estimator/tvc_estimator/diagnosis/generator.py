"""Seeded benchmark recordings: the nonlinear plant with zero, one or two hidden effects.

A *case* is one rig (the paper's linear model plus hidden effects of random magnitude, and
the sensor imperfections of a real rig) recorded under a fixed suite of experiments
(:data:`SUITE`). Its recordings carry only what a real recording carries - the commanded
profile, hammer blows, rig configuration and the measured signals - and its labels (which
effects, which parameters) go to a separate file that the diagnosis never reads.

Magnitudes are drawn log-uniformly between a concealed and a clear level (:data:`EFFECTS`),
so that a benchmark over many cases measures the tool's detection rate against magnitude.

Command line::

    python -m tvc_estimator.diagnosis.generator --out bench_data/recs \\
        --labels bench_data/labels.json --cases 20 --seed 1
"""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from tvc_common.errors import ArgumentParser, finite_float
from tvc_common.output import atomic_write_text
from tvc_common.trace import HammerBlow, Trace, save_trace
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.model.closed_loop import simulate
from tvc_plant_sim.parameters import PlantParameters

PERIOD = 2.5e-4

#: Sensor imperfections of every benchmark rig (issue): current noise 0.5 % of 30 A full
#: scale rms plus a dc offset, load-cell noise 0.2 % of 20 kN rms, resolver 12 bits per
#: screw revolution of lead 5.08e-3 m.
SENSORS = {"current_noise": 0.005 * 30.0, "load_noise": 0.002 * 20e3, "resolver_bits": 12,
           "screw_lead": 5.08e-3}
CURRENT_OFFSET_RANGE = (-0.15, 0.15)     # A, drawn per case
#: The main job's rig also has a noisy string potentiometer (5 um rms): ``sensors=`` this
#: for benchmark cases like it (``bench_diagnosis.py --pot-noise 5e-6``).
POT_NOISE = 5e-6


@dataclass(frozen=True)
class Experiment:
    """One experiment of the suite: its name, the controller's profile (spec dict), its
    duration [s], hammer blows and rig overrides as ``(field, value)`` pairs."""

    name: str
    profile: Dict[str, Any]
    duration: float
    hammer: Tuple[HammerBlow, ...] = ()
    rig: Tuple[Tuple[str, Any], ...] = ()

    def describe(self) -> Dict[str, Any]:
        """The description the recording carries: experiment, rig overrides, profile, duration
        [s] and hammer blows."""
        return {"experiment": self.name, "rig": dict(self.rig), "profile": dict(self.profile),
                "duration": self.duration, "hammer": [b.__dict__ for b in self.hammer],
                "source": "tvc_estimator.diagnosis.generator"}


#: The experiment suite of every case (~14 s of recordings): slow reversals, steady
#: velocity, a 0.1 in position sweep, a current sweep through the resonance, hammer blows
#: at rising amplitude, a large step into the limits, and a fast sine that asks for the
#: drive's peak voltage (~56 V) every half period.
SUITE: Tuple[Experiment, ...] = (
    Experiment("reversal", {"kind": "triangle", "mode": "position", "amplitude": 0.4e-3,
                            "speed": 0.8e-3, "periods": 1, "t_start": 0.1}, 2.1),
    Experiment("triangle", {"kind": "triangle", "mode": "position", "amplitude": 5e-3,
                            "speed": 20e-3, "periods": 2, "t_start": 0.1}, 2.1),
    Experiment("sweep", {"kind": "chirp", "mode": "position", "amplitude": 2.54e-3, "f0": 0.5,
                         "f1": 12.0, "duration": 3.0, "t_start": 0.1}, 3.1),
    Experiment("resonance", {"kind": "chirp", "mode": "current", "amplitude": 1.0, "f0": 10.0,
                             "f1": 120.0, "duration": 3.0, "t_start": 0.1,
                             "hold_gain": 220.0}, 3.1),
    Experiment("hammer", {"kind": "hold", "mode": "position"}, 1.6,
               (HammerBlow(0.1, 200.0, 2e-3), HammerBlow(0.6, 1500.0, 2e-3),
                HammerBlow(1.1, 6000.0, 2e-3))),
    Experiment("step", {"kind": "step", "mode": "position", "amplitude": 6e-3,
                        "t_start": 0.1}, 1.0),
    Experiment("fast_sine", {"kind": "sine", "mode": "position", "amplitude": 5e-3,
                             "frequency": 4.0, "t_start": 0.1}, 1.2),
)

#: A short suite for the CI subset (reversal, sweep, hammer, step: ~7.8 s).
CI_SUITE = tuple(e for e in SUITE if e.name in ("reversal", "sweep", "hammer", "step"))


@dataclass(frozen=True)
class EffectSpec:
    """How the generator hides an effect: magnitude range (log-uniform, concealed..clear),
    and the plant / controller fields it sets for a magnitude."""

    name: str
    magnitude_name: str
    unit: str
    low: float
    high: float
    apply: Callable[[float, np.random.Generator], Tuple[Dict[str, Any], Dict[str, Any],
                                                       Dict[str, Any], str]]


def _gear(m, rng):
    return {"gear_backlash": m}, {}, {"width_m": m}, "actuator_mechanics"


def _mount(m, rng):
    return {"mount_backlash": m}, {}, {"width_m": m}, "transmission"


def _coulomb(m, rng):
    static = m * float(rng.uniform(1.2, 1.6)) if rng.uniform() < 0.5 else 0.0
    return ({"coulomb_friction": m, "static_friction": static}, {},
            {"coulomb_N": m, "static_N": static if static else m}, "actuator_mechanics")


def _asym(m, rng):
    a = m * (1 if rng.uniform() < 0.5 else -1)
    b1 = PlantParameters().b1
    return ({"friction_asymmetry": a}, {},
            {"viscous_pos_Ns_per_m": b1 * (1 + a), "viscous_neg_Ns_per_m": b1 * (1 - a),
             "coulomb_pos_N": 0.0, "coulomb_neg_N": 0.0}, "actuator_mechanics")


def _saturation(m, rng):
    # m in (0, 1): share of the suite's peak demand cut off (56 V, 30 A)
    if rng.uniform() < 0.5:
        lim = 56.0 * (1.0 - m)
        return {"voltage_limit": lim}, {}, {"voltage_limit_V": lim}, "motor_electrics"
    lim = 30.0 * (1.0 - m)
    return {}, {"current_limit": lim}, {"current_limit_A": lim}, "controller"


def _delay(m, rng):
    n = max(1, int(round(m)))
    d = n * PERIOD
    if rng.uniform() < 0.5:
        return {"actuation_delay": d}, {}, {"delay_s": d}, "actuation"
    return {"sensor_delay": d}, {}, {"delay_s": d}, "load_force"


def _mode(m, rng):
    f = float(rng.uniform(35.0, 150.0))
    z = float(rng.uniform(0.01, 0.06))
    return ({"mode_frequency": f, "mode_damping": z, "mode_mass_ratio": m}, {},
            {"frequency_hz": f, "damping_ratio": z}, "pendulum")


def _gravity(m, rng):
    return ({"gravity_spring": True, "gravity_spring_rate": m}, {}, {"k2_N_per_m": m},
            "pendulum")


def _cubic(m, rng):
    return {"nonlinear_stiffness": m}, {}, {"k3_N_per_m3": m}, "transmission"


def _offset(m, rng):
    o = m * (1 if rng.uniform() < 0.5 else -1)
    return {"force_offset": o}, {}, {"offset_N": o}, "sensors"


#: Hidden effects and their magnitude ranges (concealed .. clear).
EFFECTS: Dict[str, EffectSpec] = {e.name: e for e in (
    EffectSpec("gear_backlash", "width_m", "m", 0.5e-6, 100e-6, _gear),
    EffectSpec("mount_backlash", "width_m", "m", 0.3e-6, 100e-6, _mount),
    EffectSpec("coulomb_friction", "coulomb_N", "N", 5.0, 1500.0, _coulomb),
    EffectSpec("asymmetric_friction", "asymmetry", "1", 0.005, 0.5, _asym),
    EffectSpec("saturation", "share_cut", "1", 0.02, 0.6, _saturation),
    EffectSpec("time_delay", "periods", "1", 1.0, 12.0, _delay),
    EffectSpec("unmodeled_mode", "mass_ratio", "1", 0.003, 0.3, _mode),
    EffectSpec("gravity_spring", "k2_N_per_m", "N/m", 100.0, 60000.0, _gravity),
    EffectSpec("nonlinear_stiffness", "k3_N_per_m3", "N/m^3", 3e9, 3e13, _cubic),
    EffectSpec("force_offset", "offset_N", "N", 1.0, 400.0, _offset),
)}


def draw_magnitude(spec: EffectSpec, rng: np.random.Generator,
                   quantile: Optional[float] = None) -> float:
    """A magnitude of ``spec`` drawn log-uniformly between ``spec.low`` and ``spec.high`` (at
    that ``quantile`` of the log range when given)."""
    u = float(rng.uniform()) if quantile is None else float(quantile)
    return float(math.exp(math.log(spec.low) + u * (math.log(spec.high) - math.log(spec.low))))


def model_parameters():
    """The model every case is diagnosed against: the paper's linear rig and controller."""
    return PlantParameters(), ControllerParameters.from_mapping(paper_controller_values())


def make_case(seed: int, effects: Optional[Sequence[str]] = None,
              magnitudes: Optional[Sequence[Optional[float]]] = None,
              n_effects: Optional[int] = None, suite: Sequence[Experiment] = SUITE,
              sensors: Optional[Dict[str, Any]] = None
              ) -> Tuple[List[Tuple[str, Trace]], Dict[str, Any]]:
    """One benchmark case: ``[(name, trace)]`` and its labels (kept apart by the caller).

    ``effects`` names the hidden effects (default: ``n_effects`` drawn, 0-2 by default);
    ``magnitudes`` fixes their magnitudes (None entries are drawn); ``sensors`` replaces
    the sensor imperfections (default :data:`SENSORS`).
    """
    rng = np.random.default_rng(seed)
    if effects is None:
        k = int(rng.integers(0, 3)) if n_effects is None else int(n_effects)
        effects = list(rng.choice(sorted(EFFECTS), size=k, replace=False)) if k else []
    effects = list(effects)
    magnitudes = list(magnitudes) if magnitudes is not None else [None] * len(effects)
    plant, ctrl = model_parameters()
    sensors = dict(SENSORS if sensors is None else sensors)
    plant_changes: Dict[str, Any] = dict(sensors)
    plant_changes["current_offset"] = float(rng.uniform(*CURRENT_OFFSET_RANGE))
    ctrl_changes: Dict[str, Any] = {}
    labels_effects = []
    for name, mag in zip(effects, magnitudes):
        spec = EFFECTS[name]
        m = draw_magnitude(spec, rng) if mag is None else float(mag)
        pc, cc, params, where = spec.apply(m, rng)
        plant_changes.update(pc)
        ctrl_changes.update(cc)
        labels_effects.append({"name": name, "where": where, "magnitude": m,
                               "magnitude_name": spec.magnitude_name, "parameters": params,
                               "plant": pc, "controller": cc})
    rig = plant.with_(**plant_changes)
    rig_ctrl = ctrl.replace(**ctrl_changes).validate() if ctrl_changes else ctrl
    traces = []
    for i, exp in enumerate(suite):
        p = rig.with_(seed=int(seed) * 100 + i, **dict(exp.rig))
        tr = simulate(p, rig_ctrl, Profile.from_spec(exp.profile), exp.duration,
                      hammer=exp.hammer)
        # a recording carries what a real one carries: never the rig's hidden parameters
        tr.description = exp.describe()
        traces.append((exp.name, tr))
    labels = {"seed": int(seed), "effects": labels_effects,
              "sensors": {**sensors, "current_offset": plant_changes["current_offset"]},
              "verdict": "mismatch" if labels_effects else "consistent"}
    return traces, labels


def write_case(directory: str, traces: Sequence[Tuple[str, Trace]]) -> List[str]:
    """Save a case's recordings as ``<directory>/<name>.npz``; returns the paths."""
    os.makedirs(directory, exist_ok=True)
    paths = []
    for name, tr in traces:
        path = os.path.join(directory, f"{name}.npz")
        save_trace(path, tr)
        paths.append(path)
    return paths


def benchmark_plan(n_cases: int, seed: int) -> List[Dict[str, Any]]:
    """A balanced plan: nulls, each effect alone over its magnitude range, pairs."""
    rng = np.random.default_rng(seed)
    names = sorted(EFFECTS)
    plan: List[Dict[str, Any]] = []
    k = 0
    while len(plan) < n_cases:
        kind = k % 6
        if kind == 0:
            plan.append({"effects": []})
        elif kind in (1, 2, 3, 4):
            plan.append({"effects": [names[(k // 6 * 4 + kind - 1) % len(names)]]})
        else:
            pair = list(rng.choice(names, size=2, replace=False))
            plan.append({"effects": pair})
        k += 1
    for i, item in enumerate(plan):
        item["seed"] = int(seed) * 1000 + i
    return plan


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m tvc_estimator.diagnosis.generator``: write seeded benchmark cases and their
    labels; see its ``--help``."""
    ap = ArgumentParser(prog="python -m tvc_estimator.diagnosis.generator",
                                 description="Write seeded benchmark cases (recordings as .npz) "
                                             "and their labels in a separate JSON file.")
    ap.add_argument("--out", required=True, help="directory for case_XXX/ recordings")
    ap.add_argument("--labels", required=True, help="labels JSON (keep away from the tool)")
    ap.add_argument("--cases", type=int, default=12)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--effect", action="append", help="force this effect (repeatable)")
    ap.add_argument("--magnitude", type=finite_float, action="append")
    args = ap.parse_args(argv)
    labels = {}
    plan = benchmark_plan(args.cases, args.seed)
    for i, item in enumerate(plan):
        effects = args.effect if args.effect else item["effects"]
        traces, lab = make_case(item["seed"], effects, args.magnitude)
        case = f"case_{i:03d}"
        write_case(os.path.join(args.out, case), traces)
        labels[case] = lab
        print(case, [e["name"] for e in lab["effects"]], flush=True)
    atomic_write_text(args.labels, json.dumps(labels, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
