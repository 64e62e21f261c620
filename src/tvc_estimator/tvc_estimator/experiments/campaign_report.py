"""Outputs of an estimation: parameters YAML, JSON summary, plots in the paper's style.

All written atomically. The JSON summary's schema is in ``docs/estimate-schema.md``.
"""

from __future__ import annotations

import io
import json
import os
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from tvc_estimator.experiments.campaign import EstimationReport
from tvc_common.params_file import CONTROLLER_SECTION, PLANT_SECTION, write_params_file
from tvc_plant_sim.parameters import PlantParameters
from tvc_common.output import atomic_write_bytes

SCHEMA_VERSION = 1


def _png(fig, path: str) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def plot_results(rep: EstimationReport, out: str, model: Optional[PlantParameters] = None,
                 ctrl=None) -> List[str]:
    """One PNG per experiment that has plottable details."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: List[str] = []
    fr = next((r for r in rep.results.get("friction", []) if r.experiment.startswith("friction")),
              None)
    if fr is not None and "speed" in fr.details:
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
        ax.set_title("Current vs velocity (cf. paper Fig. 7)")
        ax.grid(alpha=0.3)
        ax.legend()
        paths.append(_png(fig, os.path.join(out, "friction.png")))
    for res in rep.results.get("resonance", []):
        if "f_hz" not in res.details:
            continue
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
        paths.append(_png(fig, os.path.join(out, "resonance.png")))
    for i, res in enumerate(rep.results.get("verification", [])):
        d = res.details
        if "frequency_hz" not in d or "gain_re" not in d:
            continue
        f = np.asarray(d["frequency_hz"])
        H = np.asarray(d["gain_re"]) + 1j * np.asarray(d["gain_im"])
        fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(6, 5))
        a1.semilogx(f, 20 * np.log10(np.abs(H)), "o", label="measured x2/xc")
        a2.semilogx(f, np.degrees(np.unwrap(np.angle(H))), "o")
        if model is not None and ctrl is not None:
            from tvc_estimator.model.linear_closed_loop import sampled_response

            ff = np.logspace(np.log10(f.min()), np.log10(f.max()), 300)
            dff = bool((res.details.get("profile") or {}).get("dff", i == 1))
            Hm = sampled_response(model, ctrl, ff, "pendulum_position", dff=dff)
            a1.semilogx(ff, 20 * np.log10(np.abs(Hm)), label="estimated model")
            a2.semilogx(ff, np.degrees(np.unwrap(np.angle(Hm))))
        a1.set_ylabel("magnitude [dB]")
        a2.set_ylabel("phase [deg]")
        a2.set_xlabel("frequency [Hz]")
        a1.set_title(f"Closed-loop response, run {i} (cf. paper Fig. 8, 11)")
        a1.legend()
        for a in (a1, a2):
            a.grid(alpha=0.3, which="both")
        paths.append(_png(fig, os.path.join(out, f"verification_{i}.png")))
    for res in rep.results.get("hammer", []):
        rows = res.details.get("ringdowns") or []
        if not rows:
            continue
        fig, ax = plt.subplots(figsize=(6, 4))
        amp = [r.get("amplitude", np.nan) for r in rows]
        freq = [r.get("frequency_hz", np.nan) for r in rows]
        ax.semilogx(amp, freq, "o-")
        ax.set_xlabel("ring-down amplitude [N]")
        ax.set_ylabel("ring frequency [Hz]")
        ax.set_title("Ring-down frequency vs amplitude (cf. paper Fig. 9)")
        ax.grid(alpha=0.3, which="both")
        paths.append(_png(fig, os.path.join(out, "hammer.png")))
    return paths


def write_outputs(rep: EstimationReport, out: str, prior: PlantParameters,
                  updated: PlantParameters, ctrl_values: Dict[str, Any],
                  provenance: Dict[str, Any], ctrl=None) -> List[str]:
    """params.yaml (loads straight into the plant sim), summary.json, plots."""
    from tvc_common.output import write_json

    os.makedirs(out, exist_ok=True)
    params_path = os.path.join(out, "params.yaml")
    header = ("Estimated by tvc-estimate " + provenance.get("project_version", "") + " on "
              + provenance.get("created", "") + "\nsources: "
              + ", ".join(provenance.get("sources", [])))
    write_params_file(params_path, {PLANT_SECTION: updated.to_mapping(),
                                    CONTROLLER_SECTION: dict(ctrl_values)}, header=header)
    summary = {"schema_version": SCHEMA_VERSION, "provenance": provenance, **rep.to_json(),
               "model_before": {k: getattr(prior, k) for k in
                                ("m1", "m2", "b1", "b2", "spring_rate")},
               "model_after": {k: getattr(updated, k) for k in
                               ("m1", "m2", "b1", "b2", "spring_rate")}}
    summary_path = os.path.join(out, "summary.json")
    write_json(summary_path, summary)
    return [params_path, summary_path] + plot_results(rep, out, updated, ctrl)
