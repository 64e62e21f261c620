"""Outputs of an estimation: parameters YAML, JSON summary, plots in the paper's style, and the
one-line forms of its estimates and results that the command lines print.

All written atomically. The JSON summary's schema is in ``docs/estimate-schema.md``.
"""

from __future__ import annotations

import io
import os
from typing import Any, Dict, List, Optional

import numpy as np

from tvc_common.output import atomic_write_bytes, write_json
from tvc_common.params_file import (
    CONTROLLER_SECTION,
    PLANT_SECTION,
    RIGID_AXIS_SECTION,
    write_params_file,
)
from tvc_estimator.experiments.campaign import Campaign, EstimationReport
from tvc_estimator.experiments.result import ExperimentResult
from tvc_estimator.model.linear_closed_loop import sampled_response
from tvc_plant_sim.parameters import PlantParameters

SCHEMA_VERSION = 1


def parameter_line(name: str, p: Dict[str, Any]) -> str:
    """One estimated parameter: value, unit, 95 % interval and where it came from."""
    return (f"{name:18s} {p['value']:12.6g} {p['unit']:6s} "
            f"95% [{p['ci95'][0]:.6g}, {p['ci95'][1]:.6g}]  ({p['source']})")


def experiment_line(name: str, result: ExperimentResult) -> str:
    """One experiment's result: its message, marked when the experiment was not usable."""
    return f"{name}: {'' if result.ok else 'NOT USABLE: '}{result.message}"


#: What parameter each experiment's analysis gives (the report's experiment names and the
#: analyses' own): a result NOT USABLE whose parameter another experiment supplied is
#: superseded (the chain says so), not a failure of the campaign.
PROVIDES = {"decrement": "b2", "log_decrement": "b2", "pendulum_damping_load_cell": "b2",
            "spring_braced": "spring_rate", "spring_rate_braced": "spring_rate",
            "resonance": "spring_rate", "resonance_from_sweep": "spring_rate",
            "friction": "b1_plus_b2", "friction_from_triangles": "b1_plus_b2",
            "rigid_axis": "m1", "masses": "m1", "masses_from_design_data": "m1"}


def unusable_results(rep: EstimationReport) -> List[str]:
    """The experiment lines of results NOT USABLE that nothing superseded: a check that
    was not done, or a parameter no other experiment gave. tvc-estimate prints each on
    stderr and exits 1."""
    out = []
    for name, results in rep.results.items():
        for r in results:
            if r.ok:
                continue
            gives = PROVIDES.get(r.experiment, PROVIDES.get(name))
            if gives is not None and gives in rep.parameters:
                continue
            out.append(experiment_line(name, r))
    return out


def _png(plt, fig, path: str) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _pyplot():
    """pyplot on the non-interactive backend. matplotlib only when plotting: it is slow to
    import, and the backend must be chosen before pyplot is imported."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_results(rep: EstimationReport, out: str, model: Optional[PlantParameters] = None,
                 ctrl=None, prior: Optional[PlantParameters] = None) -> List[str]:
    """One PNG per experiment that has plottable details; the closed-loop responses with the
    estimated ``model`` and (if given) the ``prior`` it started from."""
    plt = _pyplot()
    paths: List[str] = []
    fr = next((r for r in rep.results.get("friction", []) if r.experiment.startswith("friction")),
              None)
    if fr is not None and "speed" in fr.details:
        paths.append(_plot_friction(plt, fr, out, model))
    for res in rep.results.get("resonance", []):
        if "f_hz" not in res.details:
            continue
        paths.append(_plot_resonance(plt, res, out))
    for i, res in enumerate(rep.results.get("verification", [])):
        d = res.details
        if "frequency_hz" not in d or "gain_re" not in d:
            continue
        paths.append(_plot_verification(plt, res, i, out, model, ctrl, prior))
    for res in rep.results.get("hammer", []):
        d = res.details
        # frequency_vs_amplitude gives the points as lists, ring_down one dict per impulse
        rows = d.get("ringdowns") or [{"amplitude": a, "frequency_hz": f} for a, f in
                                      zip(d.get("amplitude_N", []), d.get("frequency_hz", []))]
        if not rows:
            continue
        paths.append(_plot_hammer(plt, rows, out))
    return paths


def _plot_friction(plt, fr: ExperimentResult, out: str,
                   model: Optional[PlantParameters] = None) -> str:
    fig, ax = plt.subplots(figsize=(6, 4))
    v = np.asarray(fr.details["speed"])
    lvl = np.asarray(fr.details["friction_level"])
    ax.plot(v * 1e3, lvl, "o", label="steady-state friction current")
    vv = np.linspace(0, v.max() * 1.1, 50)
    for key, style in (("origin_fit", "-"), ("offset_fit", "--")):
        f = fr.details.get(key)
        if isinstance(f, dict) and "slope" in f:
            ax.plot(vv * 1e3, f.get("intercept", 0.0) + f["slope"] * vv, style,
                    label=key.replace("_", " "))
    ax.set_xlabel("velocity [mm/s]")
    ax.set_ylabel("friction current [A]")
    if model is not None and fr.details.get("level_unit", "A") == "A" and model.N:
        # the friction force the current overcomes (eq. 9: force = k_t I / N)
        g = model.k_t / model.N
        sec = ax.secondary_yaxis("right", functions=(lambda i: i * g, lambda f: f / g))
        sec.set_ylabel("friction force k_t I / N [N]")
    ax.set_title("Current vs velocity (cf. paper Fig. 7)")
    ax.grid(alpha=0.3)
    ax.legend()
    return _png(plt, fig, os.path.join(out, "friction.png"))


def _plot_resonance(plt, res: ExperimentResult, out: str) -> str:
    fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(6, 5))
    f = np.asarray(res.details["f_hz"])
    a1.plot(f, res.details["magnitude_db"])
    a1.axvline(res.details["f_peak_hz"], color="k", ls=":")
    a1.set_ylabel("|F_t / I| [dB N/A]")
    a1.set_title(res.message[:80])
    a2.plot(f, res.details["coherence"])
    a2.set_ylabel("coherence")
    a2.set_xlabel("frequency [Hz]")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    return _png(plt, fig, os.path.join(out, "resonance.png"))


def _plot_verification(plt, res: ExperimentResult, i: int, out: str,
                       model: Optional[PlantParameters], ctrl,
                       prior: Optional[PlantParameters] = None) -> str:
    d = res.details
    f = np.asarray(d["frequency_hz"])
    H = np.asarray(d["gain_re"]) + 1j * np.asarray(d["gain_im"])
    fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(6, 5))
    a1.semilogx(f, 20 * np.log10(np.abs(H)), "ko", mfc="none", label="measured x2/xc")
    a2.semilogx(f, np.degrees(np.unwrap(np.angle(H))), "ko", mfc="none")
    dff = bool((res.details.get("profile") or {}).get("dff", i == 1))
    if ctrl is not None:
        ff = np.logspace(np.log10(f.min()), np.log10(f.max()), 300)
        # before (the prior) and after (the estimate): colour and line style both differ
        for m, style, label in ((prior, "r--", "prior model (before)"),
                                (model, "b-", "estimated model (after)")):
            if m is None:
                continue
            Hm = sampled_response(m, ctrl, ff, "pendulum_position", dff=dff)
            a1.semilogx(ff, 20 * np.log10(np.abs(Hm)), style, label=label)
            a2.semilogx(ff, np.degrees(np.unwrap(np.angle(Hm))), style)
    a1.set_ylabel("magnitude [dB]")
    a2.set_ylabel("phase [deg]")
    a2.set_xlabel("frequency [Hz]")
    a1.set_title(f"Closed-loop response {'with' if dff else 'without'} DFF, run {i} "
                 f"(cf. paper Fig. {11 if dff else 8})")
    a1.legend()
    for a in (a1, a2):
        a.grid(alpha=0.3, which="both")
    return _png(plt, fig, os.path.join(out, f"verification_{i}.png"))


def _plot_hammer(plt, rows: List[Dict[str, Any]], out: str) -> str:
    fig, ax = plt.subplots(figsize=(6, 4))
    amp = [r.get("amplitude", np.nan) for r in rows]
    freq = [r.get("frequency_hz", np.nan) for r in rows]
    ax.semilogx(amp, freq, "o")       # points: the blows come in no order of amplitude
    ax.set_xlabel("ring-down amplitude [N]")
    ax.set_ylabel("ring frequency [Hz]")
    ax.set_title("Ring-down frequency vs amplitude (cf. paper Fig. 9)")
    ax.grid(alpha=0.3, which="both")
    return _png(plt, fig, os.path.join(out, "hammer.png"))


def write_outputs(campaign: Campaign, out: str, ctrl) -> List[str]:
    """params.yaml (loads straight into the plant sim, with ``ctrl``'s section; for a
    rigid-axis campaign also the ``tvc_rigid_axis`` section with every IDIM-LS estimate, the
    force offset too, which tvc-diagnose and tvc-validate read), summary.json, plots.
    Returns the paths written."""
    rep, prior, updated, prov = (campaign.report, campaign.prior, campaign.updated,
                                 campaign.provenance)
    os.makedirs(out, exist_ok=True)
    params_path = os.path.join(out, "params.yaml")
    header = ("Estimated by tvc-estimate " + prov.get("project_version", "") + " on "
              + prov.get("created", "") + "\nsources: "
              + ", ".join(prov.get("sources", [])))
    sections = {PLANT_SECTION: updated.to_mapping(), CONTROLLER_SECTION: dict(ctrl.to_mapping())}
    if campaign.rigid is not None:
        sections[RIGID_AXIS_SECTION] = campaign.rigid.to_dict()
    write_params_file(params_path, sections, header=header)
    summary = {"schema_version": SCHEMA_VERSION, "provenance": prov, **rep.to_json(),
               "model_before": {k: getattr(prior, k) for k in
                                ("m1", "m2", "b1", "b2", "spring_rate")},
               "model_after": {k: getattr(updated, k) for k in
                               ("m1", "m2", "b1", "b2", "spring_rate")}}
    summary_path = os.path.join(out, "summary.json")
    write_json(summary_path, summary)
    return [params_path, summary_path] + plot_results(rep, out, updated, ctrl, prior)
