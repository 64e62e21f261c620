"""From recordings to the model's parameters: each experiment's analysis, then the chain.

A *run* is one recording (a bag, or an in-process trace). Its description names the
experiment (:mod:`tvc_estimator.experiments.protocols`), or another rig's name for it maps to
one (the mapping file's ``experiments:`` section), or it is recognised from what it holds
(:mod:`tvc_estimator.experiments.recognise`); each run says which, in one line
(``EstimationReport.runs``). :func:`analyse_runs` applies the
analysis of :mod:`tvc_estimator.experiments` to every run; :func:`estimate_parameters` chains
the results the way the paper does:

1. masses from design data (eq. 1, 2, 8), else the prior model's;
2. the lumped friction b1 + b2 and the Coulomb force from the triangles (Fig. 6, 7);
3. its split, b1 = (b1 + b2) - b2, with the b2 of the friction runs' configuration: the load
   cell's during those constant-velocity runs (attached; the paper's second alternative). The
   free swing's decrement (eq. 13, 14) measures the detached pendulum, without the clevis:
   it is compared with the attached b2 and used only where no load cell measured (it is
   also the only one where the swing is overdamped: the paper's own values give zeta = 5);
4. the spring rate: braced test when present, else the resonance via eq. 16 (eq. 20 beside);
   the two are compared like the two b2 (one chain line when they disagree);
5. the checks: lost motion at slow reversals, hammer ring-down against amplitude, the
   closed-loop frequency response against the updated model (Fig. 8, 11).
"""

from __future__ import annotations

import datetime
import hashlib
import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import yaml

from tvc_common.errors import RecordingError
from tvc_common.params_file import safe_load_unique, yaml_problem
from tvc_common.trace import Trace
from tvc_estimator import __version__
from tvc_estimator.experiments import (
    decrement,
    frequency_response,
    friction,
    hammer,
    masses,
    recognise,
    resonance,
    reversal,
    spring_braced,
)
from tvc_estimator.experiments.result import (
    ExperimentError,
    ExperimentResult,
    make_estimate,
    to_jsonable,
)
from tvc_estimator.model import rigid_axis
from tvc_estimator.recording.quality import Finding, unit_mixup
from tvc_estimator.recording.reader import load_experiment_names, load_recording_checked
from tvc_plant_sim.parameters import PlantParameters

#: Which signals each experiment's analysis needs (an imported recording may lack some).
NEEDS = {
    "friction": ("actuator_position", "motor_current"),
    "decrement": ("pendulum_position",),
    "spring_braced": ("actuator_position", "pendulum_position", "load_force"),
    "resonance": ("motor_current", "load_force"),
    "verification": ("position_command", "pendulum_position"),
    "hammer": ("load_force", "hammer_force"),
    "reversal": ("actuator_position", "load_force"),
    # rigid single-axis rig (no spring, pendulum or load cell): inverse dynamics on the drive
    # force, which is motor_voltage x drive gain or motor_current x k_t/N
    "rigid_axis": ("actuator_position",),
}


class UnusableRun(ValueError):
    """A run the analysis cannot use; one line saying what is missing and where."""


@dataclass
class Run:
    """One run: a recording (``source``, its path or name), its trace, and what it was taken
    as (``taken_as``, set by :func:`check_run`)."""

    source: str
    trace: Trace
    taken_as: Optional[recognise.Recognition] = None
    #: the recording's data faults (:mod:`tvc_estimator.recording.quality`)
    findings: List[Finding] = field(default_factory=list)

    @property
    def description(self) -> Dict[str, Any]:
        """The run's description (the experiment and its settings)."""
        return self.trace.description

    @property
    def experiment(self) -> str:
        """The suite's experiment the run was taken as, else the one its description names
        ("" if none)."""
        if self.taken_as is not None:
            return self.taken_as.experiment
        return str(self.description.get("experiment", ""))

    @property
    def configuration(self) -> str:
        """The rig configuration it was taken in (attached, detached, braced)."""
        if self.taken_as is not None:
            return self.taken_as.configuration
        rig = self.description.get("rig")
        return str(rig.get("attachment", "attached")) if isinstance(rig, dict) else "attached"

    def profile(self, key: str, default: Any = None) -> Any:
        """A setting of the command: the description's profile (given by hand) first, then
        what recognition measured of the command."""
        prof = self.description.get("profile")
        if isinstance(prof, dict) and key in prof:
            return prof[key]
        return (self.taken_as.profile if self.taken_as else {}).get(key, default)

    def signal(self, name: str) -> np.ndarray:
        """The samples of signal ``name``; :class:`UnusableRun` if the recording lacks it or it
        holds NaN or inf."""
        x = self.trace.signals.get(name)
        if x is None or not np.any(np.isfinite(x)):
            raise UnusableRun(f"{self.source}: experiment {self.experiment!r} needs signal "
                              f"{name!r}, which the recording lacks (map it in the mapping file)")
        if not np.all(np.isfinite(x)):
            raise UnusableRun(f"{self.source}: signal {name!r} contains NaN or inf samples")
        return x


def load_names(path: Optional[str]) -> List[Tuple[str, str, Optional[str]]]:
    """The mapping file's ``experiments:`` section, checked (another rig's names -> the
    suite's; :mod:`~tvc_estimator.experiments.recognise`). Raises :class:`RecordingError`
    (one line naming the file) for a bad entry."""
    try:
        return recognise.parse_names(load_experiment_names(path), NEEDS, path or "")
    except ValueError as exc:
        raise RecordingError(str(exc)) from None


def check_run(run: Run, names: Sequence[Tuple[str, str, Optional[str]]] = ()) -> None:
    """Take the run as one of the suite's experiments (``run.taken_as``: named, mapped by
    ``names`` (:func:`load_names`) or recognised), and raise :class:`UnusableRun` unless it
    is one and has its signals. A run mapped to ``skip`` passes unchecked."""
    if run.taken_as is None:
        try:
            run.taken_as = recognise.recognise(run.source, run.description, run.trace.t,
                                               run.trace.signals, NEEDS, names)
        except recognise.Unrecognised as exc:
            raise UnusableRun(str(exc)) from None
    if run.experiment == recognise.SKIP:
        return
    if len(run.trace.t) < 50:
        raise UnusableRun(f"{run.source}: only {len(run.trace.t)} samples; too short to analyse")
    for name in NEEDS[run.experiment]:
        run.signal(name)


def _k2(model: PlantParameters) -> float:
    return masses.gravity_spring(model.m_p, model.d_cg, model.d1)


def analyse_run(run: Run, model: PlantParameters,
                estimates: Optional[Mapping[str, float]] = None) -> ExperimentResult:
    """The analysis of one run (friction runs are analysed together: see analyse_runs)."""
    est = dict(estimates or {})
    t = run.trace.t
    e = run.experiment
    if e == "decrement":
        # a hammer-excited swing is free only once the last blow is over
        t_free = _free_from(run)
        return decrement.log_decrement(t, run.signal("pendulum_position"),
                                       est.get("m2", model.m2), _k2(model), t_start=t_free)
    if e == "spring_braced":
        return spring_braced.spring_rate_braced(t, run.signal("actuator_position"),
                                                run.signal("pendulum_position"),
                                                run.signal("load_force"))
    if e == "resonance":
        b1 = est.get("b1", model.b1)
        b2 = est.get("b2", model.b2)
        # The measured current, not the command: back emf at the resonance disturbs the
        # current loop, and I/I_c dips there; with the command as input omega_n came out 1.4 %
        # low (k by eq. 16 2.7 % low), with the measured current +0.2 %.
        # search the peak where the sweep is well inside its band: the chirp's ends carry
        # the start-up and stop transients, and the weak position hold acts at its low end
        f_range = None
        if run.profile("kind") == "chirp":
            f_range = (2.0 * float(run.profile("f0")), 0.9 * float(run.profile("f1")))
        return resonance.resonance_from_sweep(
            t, run.signal("motor_current"), run.signal("load_force"),
            m1=est.get("m1", model.m1), m2=est.get("m2", model.m2), b1=b1, b2=b2,
            f_range=f_range)
    if e == "verification":
        # frequencies given by hand win; else the steps found in the command (recognition
        # found them already when it recognised the run; the analysis finds them otherwise)
        freqs = run.profile("frequencies")
        return frequency_response.stepped_sine_response(
            t, run.signal("position_command"), run.signal("pendulum_position"),
            frequencies_hz=freqs, segments=None if freqs else run.profile("segments"),
            settle_time=float(run.profile("min_settle", 0.0)))
    if e == "hammer":
        return hammer.frequency_vs_amplitude(hammer.ring_down(
            t, run.signal("load_force"), run.signal("hammer_force"), d1=model.d1, d2=model.d2))
    if e == "reversal":
        return reversal.lost_motion(t, run.signal("actuator_position"), run.signal("load_force"),
                                    k=est.get("spring_rate", model.spring_rate))
    if e == "rigid_axis":
        return analyse_rigid_axis(run, model)
    raise UnusableRun(f"{run.source}: no single-run analysis for {e!r}")


def _free_from(run: Run) -> Optional[float]:
    """When the last hammer blow is over: the description's blows, else those the recording
    shows (the hammer force), else None (a release: free from the start)."""
    blows = run.description.get("hammer") or []
    try:
        t_free = max((float(b["t"]) + float(b["duration"]) for b in blows), default=None)
    except (KeyError, TypeError, ValueError):
        t_free = None
    if t_free is None:
        seen = recognise.hammer_blows(run.trace.t, run.trace.signals.get("hammer_force"))
        t_free = seen[-1] + 0.02 if seen else None     # 20 ms: the blow and its edges
    return t_free


def analyse_rigid_axis(run: Run, model: PlantParameters) -> ExperimentResult:
    """Mass, viscous and Coulomb friction, force offset of a rigid axis (IDIM-LS).

    The block-bootstrap spread is the stated uncertainty: the residuals of a real axis are
    correlated, and the regression covariance then understates it (EMPS: 2-6x).
    """
    try:
        rec = rigid_axis.AxisRecording.from_trace(
            run.trace, run.source, force_constant=run.description.get(
                "force_constant_N_per_A", model.force_constant))
    except rigid_axis.AxisError as exc:
        raise UnusableRun(str(exc)) from None
    fit = rigid_axis.idim_ls(rec)
    names = {"M": ("m1", "kg"), "Fv": ("b1", "N s/m"), "Fc": ("coulomb_friction", "N"),
             "offset": ("force_offset", "N")}
    est = {}
    for i, n in enumerate(fit.names):
        key, unit = names[n]
        std = float(fit.bootstrap[i]) if np.isfinite(fit.bootstrap[i]) else float(fit.std[i])
        est[key] = make_estimate(key, float(fit.theta[i]), unit, std, "IDIM-LS, block bootstrap")
    cover = rigid_axis.sensor_coverage([k for k, v in run.trace.signals.items()
                                        if np.isfinite(v).any()])
    missing = [f"{c['experiment']} ({c['why_not']})" for c in cover if not c["assessable"]]
    return ExperimentResult("rigid_axis", est, {"relative_force_error": fit.relative_error},
                            True, f"IDIM-LS on {fit.rows} rows, force error "
                            f"{100 * fit.relative_error:.2f} %; cannot assess: "
                            + "; ".join(missing), {"sensor_coverage": cover})


def analyse_friction(runs: Sequence[Run], model: PlantParameters) -> Dict[str, ExperimentResult]:
    """Fig. 6, 7 over all triangle runs together; and b2 from the load cell (alternative).

    The gravity spring, when the model has one, is known from design data (eq. 12) and
    removed as a known load rather than fitted (see ``known_stiffness``).
    """
    t = [r.trace.t for r in runs]
    x1 = [r.signal("actuator_position") for r in runs]
    cur = [r.signal("motor_current") for r in runs]
    k2 = model.k2
    # trim half of each leg: the loop's slowest pole (~0.3 s) must have died out
    out = {"friction": friction.friction_from_triangles(
        t, x1, cur, model.force_constant, position_correction=False,
        known_stiffness=k2 / model.force_constant, trim_start=0.5)}
    if all(np.any(np.isfinite(r.trace.signals.get("load_force", np.array([np.nan]))))
           for r in runs):
        v = [friction.velocity_from_position(tt, xx) for tt, xx in zip(t, x1)]
        try:
            out["pendulum_damping_load_cell"] = friction.pendulum_damping_from_load_cell(
                t, v, [r.signal("load_force") for r in runs], x1=x1,
                position_correction=False, known_stiffness=k2, trim_start=0.5)
        except ExperimentError as exc:
            out["pendulum_damping_load_cell"] = ExperimentResult(
                "pendulum_damping_load_cell", {}, {}, False, str(exc))
    return out


@dataclass
class EstimationReport:
    """What a campaign found: each experiment's results, the chained parameters, the steps of
    the chain as taken (``chain``) and the errors of unusable runs."""

    results: Dict[str, List[ExperimentResult]] = field(default_factory=dict)
    parameters: Dict[str, Dict[str, Any]] = field(default_factory=dict)
    errors: List[str] = field(default_factory=list)
    chain: List[str] = field(default_factory=list)
    runs: List[str] = field(default_factory=list)
    #: estimates not used (off the prior by a unit factor: :data:`UNIT_CHECKED`), each as in
    #: ``parameters`` with the ``reason``, which is also in ``errors``
    refused: Dict[str, Dict[str, Any]] = field(default_factory=dict)

    def to_json(self) -> Dict[str, Any]:
        """The report as JSON-able data."""
        return {"parameters": self.parameters, "chain": self.chain, "errors": self.errors,
                "refused_parameters": self.refused, "runs": self.runs,
                "experiments": {k: [to_jsonable(r) for r in v] for k, v in self.results.items()}}


#: Estimates compared with the prior for a unit mix-up (parameter -> the prior's field; None:
#: b1 + b2).
UNIT_CHECKED = {"spring_rate": "spring_rate", "spring_rate_eq16": "spring_rate",
                "b1_plus_b2": None, "m1": "m1", "m2": "m2"}


def unit_suspect(name: str, estimate: Dict[str, Any], prior: PlantParameters
                 ) -> Optional[str]:
    """The one line refusing an estimate off the prior by a unit factor (39.37, 0.0254, 1000,
    0.001; :func:`~tvc_estimator.recording.quality.unit_mixup`), else None: a recording in
    inches or millimetres read as metres gives such an estimate with every check passing."""
    if name not in UNIT_CHECKED:
        return None
    fld = UNIT_CHECKED[name]
    ref = prior.b1 + prior.b2 if fld is None else getattr(prior, fld)
    value = estimate["value"]
    unit = unit_mixup(value / ref) if ref else None
    if unit is None:
        return None
    return (f"{name} = {value:.6g} {estimate['unit']} ({estimate['source']}) is "
            f"{value / ref:.4g}x the prior's {ref:.6g}: a unit factor, so the recordings' "
            f"positions look like {unit}, not metres; not used (the model keeps the prior's "
            "value); give their scale to SI in the mapping file (signals: ... scale:)")


def _pick(result: Optional[ExperimentResult], name: str) -> Optional[Any]:
    if result is None or not result.ok or name not in result.estimates:
        return None
    return result.estimates[name]


def estimate_parameters(runs: Sequence[Run], model: PlantParameters,
                        design: Optional[Mapping[str, Any]] = None,
                        names: Sequence[Tuple[str, str, Optional[str]]] = ()
                        ) -> EstimationReport:
    """Analyse every run and chain the results into parameters (see the module docstring).

    ``names`` maps another rig's experiment names to the suite's (:func:`load_names`). Each
    run's line in ``runs`` says what it was taken as and why. A run that cannot be used is
    reported in ``errors`` (one line each) and skipped; the others go on.
    """
    chain = _Chain(model)
    for run in runs:
        try:
            check_run(run, names)
        except (UnusableRun, ExperimentError) as exc:
            chain.rep.errors.append(str(exc))
            continue
        chain.rep.runs.append(run.taken_as.line(recognise.recording_name(run.source)))
        if run.experiment != recognise.SKIP:
            chain.usable.setdefault(run.experiment, []).append(run)
    if design:
        chain.masses(design)
    chain.friction()
    chain.analyse("decrement", "spring_braced")
    chain.friction_split()
    chain.spring_rate()
    chain.rigid_axis()
    chain.analyse("reversal", "hammer", "verification")
    chain.rep.parameters = chain.params
    return chain.rep


class _Chain:
    """The steps of :func:`estimate_parameters`, in the paper's order: each adds its results
    to the report and its estimates to the parameters the next steps use."""

    def __init__(self, model: PlantParameters):
        self.model = model
        self.rep = EstimationReport()
        self.usable: Dict[str, List[Run]] = {}
        self.params: Dict[str, Dict[str, Any]] = {}

    def keep(self, name: str, estimate: Any, source: str) -> None:
        """Keep an estimate for the model and the steps after, unless it is off the prior by
        a unit factor (:func:`unit_suspect`): then it is refused, as a NOT USABLE result is
        (the prior's value stays; the line is in ``errors``, the estimate in ``refused``)."""
        entry = {"value": estimate.value, "unit": estimate.unit, "std": estimate.std,
                 "ci95": list(estimate.ci95), "source": source}
        why = unit_suspect(name, entry, self.model)
        if why is not None:
            self.rep.refused[name] = {**entry, "reason": why}
            self.rep.errors.append(why)
            return
        self.params[name] = entry

    def values(self) -> Dict[str, float]:
        return {k: v["value"] for k, v in self.params.items()}

    def analyse(self, *names: str) -> None:
        """Each usable run of these experiments on its own, with the estimates so far."""
        for name in names:
            for run in self.usable.get(name, []):
                self.rep.results.setdefault(name, []).append(
                    _safe(run, self.model, self.values()))

    def masses(self, design: Mapping[str, Any]) -> None:
        """1. masses from design data (eq. 1, 2, 8)."""
        mres = masses.masses_from_design_data(design)
        self.rep.results["masses"] = [mres]
        for name in ("m1", "m2"):
            if _pick(mres, name) is not None:
                self.keep(name, mres.estimates[name], "design data, eq. 1/8")
        self.rep.chain.append("masses from design data (eq. 1, 2, 8)")

    def friction(self) -> None:
        """2. b1 + b2 and the Coulomb force from the triangles; b2 from the load cell."""
        if "friction" not in self.usable:
            return
        fr = analyse_friction(self.usable["friction"], self.model)
        self.rep.results["friction"] = list(fr.values())
        # the fit the experiment prefers: with a significant Coulomb offset the slope of the
        # fit through the origin is biased (150 N of Coulomb friction put b1 + b2 10 % high)
        with_offset = bool(fr["friction"] and fr["friction"].flags.get("preferred_fit")
                           == "offset")
        total = _pick(fr["friction"], "b1_plus_b2_offset_fit" if with_offset
                      else "b1_plus_b2")
        if total is not None:
            self.keep("b1_plus_b2", total, "friction triangles (Fig. 7), " + (
                "fit with the Coulomb offset" if with_offset else "fit through the origin"))
        coul = _pick(fr["friction"], "F_coulomb")
        if coul is not None and with_offset:
            self.keep("coulomb_friction", coul, "friction triangles, static offset (Fig. 7)")
        b2_lc = _pick(fr.get("pendulum_damping_load_cell"), "b2")
        if b2_lc is not None:
            self.keep("b2_load_cell", b2_lc, "load cell during constant velocity")

    def friction_split(self) -> None:
        """3. b2, and b1 = (b1 + b2) - b2 with the b2 of the friction runs' configuration.

        The friction triangles run attached, so the split needs the attached b2: the load
        cell's, measured during those very runs. The free swing runs detached (eq. 13, 14):
        its b2 is the pendulum's own damping, without the clevis and the actuator's mount, and
        may be far below the attached value; it is kept as ``b2_decrement``, compared with the
        load cell's, and used for the split only when no attached b2 exists (said in the
        chain, since it then may not be the attached damping).
        """
        params = self.params
        b2_dec, attachment = self._decrement_b2()
        if b2_dec is not None:
            self.keep("b2_decrement", b2_dec, f"log decrement, all peaks (eq. 13, 14), "
                                              f"{attachment}")
        if "b2_load_cell" in params:
            params["b2"] = dict(params["b2_load_cell"])
            if b2_dec is None:
                why = next((r.message for r in self.rep.results.get("decrement", [])),
                           "no free swing")
                self.rep.chain.append(f"b2 from the load cell (decrement unusable: {why})")
            else:
                self.rep.chain.append("b2 from the load cell (attached, as the friction "
                                      "runs); " + _compare(params["b2_load_cell"],
                                                           params["b2_decrement"], attachment))
        elif b2_dec is not None:
            params["b2"] = dict(params["b2_decrement"])
            self.rep.chain.append("b2 from the free swing's decrement" + (
                "" if attachment == "attached" else
                f" ({attachment}: no load-cell b2 measured attached, so b1 = (b1 + b2) - b2 "
                "assumes the detached damping equals the attached one)"))
        if "b1_plus_b2" in params and "b2" in params:
            tot, b2v = params["b1_plus_b2"], params["b2"]
            std = math.hypot(tot["std"], b2v["std"])
            val = tot["value"] - b2v["value"]
            params["b1"] = {"value": val, "unit": "N s/m", "std": std,
                            "ci95": [val - 1.96 * std, val + 1.96 * std],
                            "source": "b1 = (b1 + b2) - b2"}

    def _decrement_b2(self) -> Tuple[Optional[Any], str]:
        """The first usable decrement's b2 and the configuration its run was recorded in."""
        runs = self.usable.get("decrement", [])
        for run, res in zip(runs, self.rep.results.get("decrement", [])):
            b2 = _pick(res, "b2") if res.ok else None
            if b2 is not None:
                return b2, run.configuration
        return None, ""

    def spring_rate(self) -> None:
        """4. the spring rate braced, else from the resonance by eq. 16 (eq. 20 beside)."""
        braced = next((r for r in self.rep.results.get("spring_braced", []) if r.ok), None)
        k_b = _pick(braced, "k")
        if k_b is not None:
            self.keep("spring_rate", k_b, "braced pendulum, F vs x1 - x2")
        for run in self.usable.get("resonance", []):
            res = _safe(run, self.model, self.values())
            self.rep.results.setdefault("resonance", []).append(res)
            k_r = _pick(res, "k_eq16")
            if k_r is not None:
                self.keep("spring_rate_eq16", k_r, "resonance, eq. 16")
                if "spring_rate" not in self.params and "spring_rate_eq16" in self.params:
                    self.params["spring_rate"] = dict(self.params["spring_rate_eq16"])
            k_20 = _pick(res, "k_eq20")
            if k_20 is not None:
                self.keep("spring_rate_eq20", k_20, "resonance, eq. 20")
        if k_b is not None and "spring_rate_eq16" in self.params:
            self.rep.chain.append(
                "spring rate from the braced pendulum; " + _compare_spring_rate(
                    self.params["spring_rate"], self.params["spring_rate_eq16"]))
        elif "spring_rate_eq16" in self.params:
            self.rep.chain.append("spring rate from the resonance, eq. 16 (no usable braced "
                                  "run)")

    def rigid_axis(self) -> None:
        """The rigid single-axis rig: every parameter from IDIM-LS."""
        for run in self.usable.get("rigid_axis", []):
            res = _safe(run, self.model, self.values())
            self.rep.results.setdefault("rigid_axis", []).append(res)
            for key, e in res.estimates.items():
                self.keep(key, e, RIGID_AXIS_SOURCE)


def _compare(attached: Dict[str, Any], other: Dict[str, Any], attachment: str) -> str:
    """One line comparing the attached b2 with the free swing's (the same parameter in two
    configurations): within their 95 % intervals, or how far apart."""
    a, b = attached["value"], other["value"]
    if _overlap(attached, other):
        return f"the {attachment} free swing's b2 ({b:.6g} N s/m) agrees within the intervals"
    return (f"the {attachment} free swing's b2 is {b:.6g} N s/m, {b / a:.3g}x the attached "
            f"{a:.6g} N s/m, beyond both 95 % intervals: the attached damping includes what "
            "the free swing leaves out (clevis, mount); b1 uses the attached one")


def _overlap(a: Dict[str, Any], b: Dict[str, Any]) -> bool:
    return a["ci95"][0] <= b["ci95"][1] and b["ci95"][0] <= a["ci95"][1]


def _compare_spring_rate(braced: Dict[str, Any], eq16: Dict[str, Any]) -> str:
    """One line comparing the braced spring rate with the resonance's (eq. 16): the same
    parameter from two configurations, braced (static) and attached (dynamic, through the
    masses and dampings of the chain)."""
    a, b = braced["value"], eq16["value"]
    if _overlap(braced, eq16):
        return f"the resonance's eq. 16 ({b:.6g} N/m) agrees within the intervals"
    return (f"the resonance's eq. 16 gives {b:.6g} N/m, {b / a:.3g}x the braced {a:.6g} N/m, "
            "beyond both 95 % intervals: eq. 16 takes the masses and dampings of the chain "
            "with it (the braced test measures the spring alone); the spring rate is the "
            "braced one")


def _safe(run: Run, model: PlantParameters, est: Mapping[str, float]) -> ExperimentResult:
    try:
        return analyse_run(run, model, est)
    except (ExperimentError, UnusableRun) as exc:
        return ExperimentResult(run.experiment, {}, {"error": True}, False,
                                f"{run.source}: {exc}")


def updated_model(model: PlantParameters, rep: EstimationReport) -> PlantParameters:
    """The prior model with every estimated parameter replaced: what the plant sim loads."""
    mapping = {"m1": "m1", "m2": "m2", "b1": "b1", "b2": "b2", "spring_rate": "spring_rate",
               "coulomb_friction": "coulomb_friction"}
    changes = {field: rep.parameters[name]["value"] for name, field in mapping.items()
               if name in rep.parameters and rep.parameters[name]["value"] > 0}
    dec = rep.parameters.get("b2_decrement")
    if dec and "b2_load_cell" in rep.parameters and dec["value"] > 0:
        # the attached b2 is the load cell's; the free swing's is the detached pendulum's own
        # damping, which the plant uses when a run is detached
        changes["b2_detached"] = dec["value"]
    if rep.results.get("rigid_axis"):
        # the rigid rig: m1 is the whole moving mass (eq. 1 plus the load)
        changes.update(rig="rigid", load_mass=0.0)
    return model.with_(**changes)


#: The rigid-axis estimates (:func:`analyse_rigid_axis`) -> the rigid-axis model's names.
RIGID_AXIS_NAMES = {"m1": "M", "b1": "Fv", "coulomb_friction": "Fc", "force_offset": "offset"}
RIGID_AXIS_SOURCE = "rigid axis, IDIM-LS"


def rigid_axis_model(rep: EstimationReport) -> Optional[rigid_axis.RigidAxisParams]:
    """The rigid-axis model ``tau = M ddq + Fv dq + Fc sign(dq) + offset`` of a campaign's
    IDIM-LS estimates (all four, the force offset too), or None without a usable rigid-axis
    run. The plant section cannot hold it: the plant sim has no drive-force offset, so
    :func:`updated_model` alone would drop it."""
    got = {field: rep.parameters[name]["value"] for name, field in RIGID_AXIS_NAMES.items()
           if rep.parameters.get(name, {}).get("source") == RIGID_AXIS_SOURCE}
    if "M" not in got or "Fv" not in got:
        return None
    return rigid_axis.RigidAxisParams(M=float(got["M"]), Fv=float(got["Fv"]),
                                      Fc=float(got.get("Fc", 0.0)),
                                      offset=float(got.get("offset", 0.0)))


def provenance(sources: Sequence[str], params_text: str) -> Dict[str, Any]:
    """Where an estimate came from: version, time, the prior's hash, the recordings."""
    return {"project_version": __version__,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "params_sha256": hashlib.sha256(params_text.encode()).hexdigest()[:16],
            "sources": list(sources)}


# ------------------------------------------------------------------------------------------
# a campaign: recordings in, the estimated model out (what tvc-estimate and the demo run)
# ------------------------------------------------------------------------------------------

def load_runs(paths: Sequence[str], mapping_file: Optional[str] = None,
              prior: Optional[PlantParameters] = None) -> Tuple[List[Run], List[str]]:
    """Read each recording (:func:`~tvc_estimator.recording.reader.load_recording`): the runs,
    and one line per recording that cannot be read (the others are still used). The mapping
    file's experiment names are :func:`load_names`' (pass them to
    :func:`estimate_parameters`). ``prior``: the model whose spring rate the positions' scale
    is checked against (default the paper's)."""
    runs: List[Run] = []
    errors: List[str] = []
    for path in paths:
        try:
            trace, findings = load_recording_checked(
                path, mapping_file, spring_rate=None if prior is None else prior.spring_rate)
        except RecordingError as exc:
            errors.append(str(exc))
            continue
        runs.append(Run(path, trace, findings=findings))
    return runs, errors


@dataclass
class Findings:
    """The runs' data faults as a campaign takes them: ``errors`` (one line each; those
    runs, ``refused``, are not used), ``warnings`` (used, flagged), all as JSON."""

    errors: List[str]
    warnings: List[str]
    refused: List[str]
    json: List[Dict[str, Any]]


def recording_findings(runs: Sequence[Run]) -> Findings:
    """What :func:`load_runs` found in each run's data (:mod:`~tvc_estimator.recording.
    quality`): a run with an ``error`` finding (too short, implausible scale, ...) is
    refused, the others are used with their warnings."""
    errors, warnings, refused, js = [], [], [], []
    for run in runs:
        for f in run.findings:
            js.append(f.to_json())
            (errors if f.severity == "error" else warnings).append(f.message)
            if f.severity == "error" and run.source not in refused:
                refused.append(run.source)
    return Findings(errors, [f"warning: {w}" for w in warnings], refused, js)


def load_design_data(path: str) -> Dict[str, Any]:
    """The design-data YAML of eq. 1, 2, 8 as a mapping. Raises :class:`ExperimentError`
    (one line naming the file) when it cannot be read or is not a mapping."""
    try:
        with open(path, encoding="utf-8") as fh:
            design = safe_load_unique(fh)
    except OSError as exc:
        raise ExperimentError(f"{path}: cannot read design data ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ExperimentError(f"{path}: design data is not valid YAML{yaml_problem(exc)}"
                              ) from None
    if not isinstance(design, dict):
        raise ExperimentError(f"{path}: design data must be a mapping of names to values")
    return design


@dataclass
class Campaign:
    """An estimation from recordings: the chained report, the prior model and the model with
    every estimate in it (what the plant sim loads), where it all came from, and for a
    rigid-axis campaign the rigid-axis model with every IDIM-LS estimate, offset included
    (:func:`rigid_axis_model`)."""

    report: EstimationReport
    prior: PlantParameters
    updated: PlantParameters
    provenance: Dict[str, Any]
    rigid: Optional[rigid_axis.RigidAxisParams] = None


def estimate_campaign(runs: Sequence[Run], prior: PlantParameters,
                      design: Optional[Mapping[str, Any]] = None,
                      params_text: str = "",
                      names: Sequence[Tuple[str, str, Optional[str]]] = ()) -> Campaign:
    """:func:`estimate_parameters`, the updated model and the provenance (``params_text``:
    the prior's parameters file, hashed; ``names``: :func:`load_names`). Raises
    :class:`ExperimentError` for unusable design data; unusable runs are in
    ``report.errors``."""
    rep = estimate_parameters(runs, prior, design, names)
    return Campaign(rep, prior, updated_model(prior, rep),
                    provenance([r.source for r in runs], params_text), rigid_axis_model(rep))
