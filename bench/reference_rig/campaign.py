"""The paper's experiments as one campaign of this rig, and the truth labels kept apart.

A campaign (about 70 s of recordings at 1 kHz):

==============  ==================  =========================================================
experiment      configuration       what the rig does
==============  ==================  =========================================================
triangle (x4)   attached            constant-velocity triangles, 5-45 mm/s (Fig. 6, 7)
free_swing      detached            pendulum released from 20 mm, actuator held (eq. 13, 14)
braced          braced              slow current triangle +/-10 A (spring rate)
sweep           attached            current log-chirp 3-70 Hz, weak position hold (eq. 15-20)
stepped_sine    attached            position sines 2-40 Hz, DFF off, then on (Fig. 8, 11)
ring_down       attached            five hammer blows 300-9000 N, position held (Fig. 9, 10)
step            attached            2 mm position step
==============  ==================  =========================================================

The names are the ones a foreign rig would use (``names="foreign"``); ``names="suite"`` writes
the suite's experiment names instead (:data:`SUITE_NAMES`). Each recording's description says
its experiment, configuration (``rig.attachment``), DFF state, loop and log rates and its
command in this rig's words; never a hidden parameter.

Each campaign draws its linear parameters (b1, the attached b2, the pivot's b2, k) a few
percent off nominal, and optionally hides one effect (:data:`EFFECTS`, contract vocabulary).
Every draw comes from the campaign's seed.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from tvc_common import paper
from tvc_common.batch import Failed, failures, run_batch
from tvc_common.progress import Progress

from .commands import Blow, Hold, LogChirp, Step, SteppedSine, Triangle
from .controller import ControllerBuild, Gains
from .integrate import MIN_SUBSTEPS, simulate
from .model import RigModel, RigParameters
from .sensors import LogPlan, LoopSensors, SensorSpec, SensorTruth, log_run

#: This rig's experiment names -> the suite's (``tvc_estimator.experiments.protocols``).
SUITE_NAMES = {"triangle": "friction", "free_swing": "decrement", "braced": "spring_braced",
               "sweep": "resonance", "stepped_sine": "verification", "ring_down": "hammer",
               "step": "step"}

TRIANGLE_SPEEDS = (0.005, 0.012, 0.025, 0.045)           # m/s
STEPPED_SINE_FREQUENCIES = (2.0, 3.0, 5.0, 8.0, 12.0, 17.0, 22.0, 26.0, 29.0, 33.0, 40.0)
HAMMER_PEAKS = (300.0, 800.0, 2000.0, 4500.0, 9000.0)    # N at arm d2
STEPPED_SINE_CURRENT_BUDGET = 8.0                       # A of PID output on the open error
LINEAR_SPREAD = 0.05                                    # +/- share, uniform


@dataclass(frozen=True)
class RecordingPlan:
    """One recording of the campaign."""

    name: str
    experiment: str                  # this rig's name (a key of SUITE_NAMES)
    text: str
    attachment: str
    command: Any
    blows: Tuple[Blow, ...] = ()
    dff: bool = False
    initial_x2: float = 0.0

    @property
    def duration(self) -> float:
        return float(self.command.duration)

    def describe(self, build: ControllerBuild, spec: SensorSpec, names: str) -> Dict[str, Any]:
        """The description stored in the bag: what the operator knows, in the suite's keys."""
        exp = SUITE_NAMES[self.experiment] if names == "suite" else self.experiment
        return {"experiment": exp, "description": self.text,
                "rig": {"attachment": self.attachment}, "duration": self.duration,
                "mode": self.command.mode, "dff": self.dff, "command": self.command.describe(),
                "hammer": [{"t": b.t, "peak": b.peak, "duration": b.width} for b in self.blows],
                "initial_pendulum_position": self.initial_x2,
                "loop_rate_hz": build.loop_rate, "log_rate_hz": spec.log_rate,
                "source": "bench.reference_rig"}


def pid_gain(gains: Gains, build: ControllerBuild, f: float) -> float:
    """|C(j 2 pi f)| of the PID with its derivative filter [A/m]."""
    w = 2.0 * math.pi * f
    tau = 0.0 if build.derivative_filter is None else 1.0 / (2.0 * math.pi *
                                                              build.derivative_filter)
    c = gains.k_p + gains.k_i / (1j * w) + gains.k_d * 1j * w / (1.0 + 1j * w * tau)
    return abs(c)


def stepped_sine_amplitudes(freqs: Sequence[float], gains: Gains,
                            build: ControllerBuild) -> Tuple[float, ...]:
    """0.1 in, reduced where the PID output on that error would pass the current budget
    (the paper used smaller amplitudes near the resonance "to prevent damage")."""
    top = 0.1 * paper.INCH
    return tuple(min(top, STEPPED_SINE_CURRENT_BUDGET / pid_gain(gains, build, f))
                 for f in freqs)


def campaign_plan(gains: Gains = Gains(), build: ControllerBuild = ControllerBuild()
                  ) -> List[RecordingPlan]:
    """The campaign's recordings, in the order the rig runs them."""
    out: List[RecordingPlan] = []
    for v in TRIANGLE_SPEEDS:
        amp = min(0.045, max(0.004, 1.2 * v))
        out.append(RecordingPlan(
            f"triangle_{v * 1e3:.0f}mms", "triangle",
            f"constant-velocity triangle, {v * 1e3:.0f} mm/s, +/-{amp * 1e3:.1f} mm",
            "attached", Triangle("position", amp, v)))
    out.append(RecordingPlan(
        "free_swing", "free_swing", "actuator detached, pendulum released from 20 mm",
        "detached", Hold("position", 0.0, 12.0), initial_x2=0.020))
    out.append(RecordingPlan(
        "braced", "braced", "pendulum braced, current triangle +/-10 A at 10 A/s",
        "braced", Triangle("current", 10.0, 10.0)))
    out.append(RecordingPlan(
        "sweep", "sweep", "current log-chirp 3-70 Hz, 2 A, weak position hold", "attached",
        LogChirp("current", 2.0, 3.0, 70.0, 8.0, hold_gain=150.0)))
    freqs = STEPPED_SINE_FREQUENCIES
    amps = stepped_sine_amplitudes(freqs, gains, build)
    for dff in (False, True):
        out.append(RecordingPlan(
            f"stepped_sine_dff_{'on' if dff else 'off'}", "stepped_sine",
            f"stepped sine 2-40 Hz, up to 0.1 in, DFF {'on' if dff else 'off'}", "attached",
            SteppedSine("position", freqs, amps), dff=dff))
    blows = tuple(Blow(0.2 + 0.6 * i, pk) for i, pk in enumerate(HAMMER_PEAKS))
    out.append(RecordingPlan(
        "ring_down", "ring_down", "hammer blows 300-9000 N, position held", "attached",
        Hold("position", 0.0, 0.2 + 0.6 * len(HAMMER_PEAKS)), blows=blows))
    out.append(RecordingPlan("step", "step", "2 mm position step", "attached",
                             Step("position", 2.0e-3, 0.2, 1.5)))
    return out


# ------------------------------------------------------------------------------- effects
@dataclass(frozen=True)
class Effect:
    """A hidden effect: its magnitude (range concealed .. clear) and what it sets."""

    name: str                   # the contract's effect name
    where: str                  # the contract's subsystem
    magnitude_name: str
    unit: str
    low: float
    high: float
    apply: Callable[[float, np.random.Generator], Tuple[Dict[str, float], Dict[str, float],
                                                        Dict[str, float]]]


def _coulomb(m, rng):
    static = m * float(rng.uniform(1.2, 1.5))
    return ({"coulomb": m, "static": static}, {}, {"coulomb_N": m, "static_N": static,
                                                    "stribeck_velocity_m_per_s": 2.0e-3})


def _mount(m, rng):
    return {"mount_backlash": m}, {}, {"width_m": m}


def _gear(m, rng):
    return {"gear_backlash": m}, {}, {"width_m": m}


def _offset(m, rng):
    o = m if rng.uniform() < 0.5 else -m
    return {}, {"force_offset": o}, {"offset_N": o}


#: Peak drive voltage of a campaign without a limit (measured: 29 V, the back emf of the
#: 45 mm/s triangle): the reference of the saturation's share cut off.
PEAK_VOLTAGE = 30.0


def _saturation(m, rng):
    lim = PEAK_VOLTAGE * (1.0 - m)
    return {"voltage_limit": lim}, {}, {"voltage_limit_V": lim}


def _mode(m, rng):
    f = float(rng.uniform(40.0, 120.0))
    z = float(rng.uniform(0.01, 0.05))
    return ({"mode_frequency": f, "mode_damping_ratio": z, "mode_mass_ratio": m}, {},
            {"frequency_hz": f, "damping_ratio": z, "mass_ratio": m})


EFFECTS: Dict[str, Effect] = {e.name: e for e in (
    Effect("coulomb_friction", "actuator_mechanics", "coulomb_N", "N", 20.0, 1500.0, _coulomb),
    Effect("mount_backlash", "transmission", "width_m", "m", 2.0e-6, 100e-6, _mount),
    Effect("gear_backlash", "actuator_mechanics", "width_m", "m", 2.0e-6, 100e-6, _gear),
    Effect("force_offset", "sensors", "offset_N", "N", 5.0, 400.0, _offset),
    Effect("saturation", "motor_electrics", "share_cut", "1", 0.05, 0.6, _saturation),
    Effect("unmodeled_mode", "pendulum", "mass_ratio", "1", 0.005, 0.3, _mode),
)}


def draw_linear(rng: np.random.Generator, spread: float = LINEAR_SPREAD,
                base: RigParameters = RigParameters()) -> Tuple[RigParameters, Dict[str, float]]:
    """b1, the attached b2, the pivot's b2 and k, each uniform within +/- ``spread``."""
    rel = {name: float(rng.uniform(-spread, spread)) if spread > 0 else 0.0
           for name in ("b1", "b2", "b2_pivot", "k")}
    changes = {name: getattr(base, name) * (1.0 + r) for name, r in rel.items()}
    return base.with_(**changes), rel


# ------------------------------------------------------------------------------- running
@dataclass
class CampaignResult:
    """The recordings (write_bag samples and descriptions) and the truth labels."""

    recordings: List[Tuple[str, Dict[str, np.ndarray], Dict[str, Any]]]
    labels: Dict[str, Any]
    runs: Dict[str, Any]          # name -> LoopRun (loop-rate truth; not written; jobs=1 only)
    failed: Dict[str, str] = field(default_factory=dict)   # name -> one line (keep_going)


def run_recording(plan: RecordingPlan, rig: RigParameters, gains: Gains, build: ControllerBuild,
                  spec: SensorSpec, truth: SensorTruth, seed_seq: np.random.SeedSequence,
                  substeps: int = MIN_SUBSTEPS, fast: bool = True):
    """Simulate one recording: (LoopRun, logged samples)."""
    loop_seed, log_seed = seed_seq.spawn(2)
    model = RigModel(rig, plan.attachment)
    duration = plan.duration
    n_loop = int(round(duration / build.period)) + 1
    h_ns = int(round(build.period * 1e9)) // substeps
    if h_ns * substeps != int(round(build.period * 1e9)):
        raise ValueError("the loop period must be a whole number of ns per sub-step")
    log_rng = np.random.default_rng(log_seed)
    lplan = LogPlan(spec, duration, h_ns, substeps, log_rng)
    sensors = LoopSensors(spec, truth, n_loop, build.period, build.current_divisions,
                          np.random.default_rng(loop_seed))
    run = simulate(model, gains, build, plan.command, duration, sensors, blows=plan.blows,
                   dff_on=plan.dff, initial_x2=plan.initial_x2, substeps=substeps,
                   snapshot_substeps=lplan.snapshot_substeps, fast=fast)
    samples = log_run(run, lplan, spec, truth, plan.blows, plan.command.mode, plan.dff,
                      log_rng)
    return run, samples


def _record(item):
    """:func:`run_recording` as one item of the campaign's batch (here, in a worker process
    or on a cluster): (samples, peak voltage, wall s, the LoopRun when asked for)."""
    plan, rig, gains, build, spec, truth, seed_seq, substeps, keep_run = item
    t0 = time.perf_counter()
    run, samples = run_recording(plan, rig, gains, build, spec, truth, seed_seq, substeps)
    return (samples, float(np.max(np.abs(run.voltage))), time.perf_counter() - t0,
            run if keep_run else None)


def make_campaign(seed: int, effect: Optional[str] = None, magnitude: Optional[float] = None,
                  *, spread: float = LINEAR_SPREAD, names: str = "foreign",
                  build: ControllerBuild = ControllerBuild(), spec: SensorSpec = SensorSpec(),
                  gains: Gains = Gains(), substeps: int = MIN_SUBSTEPS,
                  only: Optional[Sequence[str]] = None, progress: Optional[Callable] = None,
                  jobs: int = 1, scheduler: Optional[str] = None,
                  status: Optional[Progress] = None, keep_going: bool = False
                  ) -> CampaignResult:
    """Simulate a campaign; ``effect=None`` is a null rig (no hidden effect).

    ``magnitude`` None draws it log-uniformly in the effect's range. ``only`` keeps the
    recordings it names (by recording name or experiment name). The draws do not depend on
    ``only``, ``jobs`` or ``scheduler``: a recording is the same whether simulated alone or
    in its campaign, in this process, in one of ``jobs`` worker processes or on a Dask
    cluster (:func:`tvc_common.batch.run_batch`; every recording has its own seed).
    ``progress(plan, samples, wall)`` is called as each recording finishes, ``status`` (a
    :class:`~tvc_common.progress.Progress` of the recordings) told of each. A recording
    that fails raises its error once the others have run, or with ``keep_going`` is left
    out and named in ``failed``.
    """
    if names not in ("foreign", "suite"):
        raise ValueError("names must be 'foreign' or 'suite'")
    ss = np.random.SeedSequence(int(seed))
    draw_seed, *rec_seeds = ss.spawn(1 + len(campaign_plan(gains, build)))
    rng = np.random.default_rng(draw_seed)
    rig, rel = draw_linear(rng, spread)
    current_offset = float(rng.uniform(-1.0, 1.0)) * spec.current_log_offset_max
    truth = SensorTruth(current_log_offset=current_offset)
    effects = []
    if effect is not None:
        eff = EFFECTS[effect]
        if magnitude is None:
            u = float(rng.uniform())
            magnitude = math.exp(math.log(eff.low) + u * (math.log(eff.high) - math.log(eff.low)))
        rig_changes, sensor_changes, params = eff.apply(float(magnitude), rng)
        rig = rig.with_(**rig_changes)
        truth = SensorTruth(**{**asdict(truth), **sensor_changes})
        effects.append({"name": eff.name, "where": eff.where, "magnitude": float(magnitude),
                        "magnitude_name": eff.magnitude_name, "unit": eff.unit,
                        "parameters": params})
    plans = [(plan, rs) for plan, rs in zip(campaign_plan(gains, build), rec_seeds)
             if not only or plan.name in only or plan.experiment in only]
    recordings, runs, rec_labels = [], {}, {}

    def keep(plan, samples, peak, wall):
        recordings.append((plan.name, samples, plan.describe(build, spec, names)))
        rec_labels[plan.name] = {"experiment": plan.experiment,
                                 "suite_experiment": SUITE_NAMES[plan.experiment],
                                 "attachment": plan.attachment, "dff": plan.dff,
                                 "duration": plan.duration, "peak_voltage": peak}

    # one batch item per recording; its LoopRun (loop-rate truth, large) comes back only
    # when the batch runs here
    serial = int(jobs) <= 1 and not scheduler
    items = [(plan, rig, gains, build, spec, truth, rs, substeps, serial) for plan, rs in plans]

    def finished(i, res):
        if progress and not isinstance(res, Failed):
            progress(plans[i][0], res[0], res[2])

    # fork: the workers inherit the imported rig (the campaign's draws are in the items)
    results = run_batch(_record, items, jobs=jobs, scheduler=scheduler, progress=status,
                        names=[p.name for p, _ in plans], work=[p.duration for p, _ in plans],
                        on_result=finished, start="fork")
    failed = failures(results)
    if failed and not keep_going:
        failed[0].reraise()
    for (plan, _), res in zip(plans, results):
        if isinstance(res, Failed):
            continue
        samples, peak, wall, run = res
        if run is not None:
            runs[plan.name] = run
        keep(plan, samples, peak, wall)
    nominal = RigParameters()
    labels = {
        "seed": int(seed), "source": "bench.reference_rig", "names": names,
        "verdict": "mismatch" if effects else "consistent", "effects": effects,
        "parameters": rig.to_dict(), "nominal": nominal.to_dict(),
        "relative_deviation": rel,
        "expected_estimates": {"b1_plus_b2": rig.b1 + rig.b2, "b1": rig.b1,
                               "b2_attached": rig.b2, "b2_free_swing": rig.b2_pivot,
                               "spring_rate": rig.k, "m1": rig.m1, "m2": rig.m2,
                               "k2": rig.k2},
        "sensors": {"datasheet": spec.to_dict(), "truth": asdict(truth)},
        "controller": {"build": build.to_dict(), "gains": asdict(gains)},
        "integration": {"method": "RK4, fixed step", "substeps": substeps,
                        "step_s": build.period / substeps},
        "recordings": rec_labels,
    }
    return CampaignResult(recordings, labels, runs,
                          {r.name: r.error for r in failed})


def rig_sheet(build: ControllerBuild, spec: SensorSpec, gains: Gains) -> Dict[str, Any]:
    """What the rig's owner hands over with the data (public): build, datasheets, nominal
    design values, the limits not built (``None``). Not the campaign's drawn parameters or
    hidden effect. :mod:`.asbuilt` transcribes it into the suite's model file."""
    nominal = RigParameters()
    # the filtered derivative is backward Euler whatever the integrator (controller.py)
    built = dict(build.to_dict(), derivative_discretisation="backward_euler")
    return {"rig": "bench.reference_rig (independent simulator of the paper's rig)",
            "controller": {"build": built, "gains": asdict(gains)},
            "sensors": spec.to_dict(),
            "nominal": {k: v for k, v in nominal.to_dict().items()
                        if k in ("m1", "m2", "b1", "b2", "b2_pivot", "k", "spring_damping",
                                 "d1", "d2", "m_p", "d_cg", "brace_stiffness", "brace_damping",
                                 "R", "L", "k_t", "k_b", "N")},
            "limits": {"motor_voltage_V": None, "controller_voltage_V": None,
                       "command_rate_m_per_s": None, "command_stroke_m": None,
                       "hard_stop_m": None},
            "topics": "docs/topics.md (the suite's topic contract)"}
