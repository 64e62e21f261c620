"""Reproduce the paper's model results: resonance, bandwidth, DFF peak reduction, margins.

Two independent routes give the same figures:

1. the linear closed loop (:mod:`tvc_estimator.model.linear_closed_loop`), continuous, as designed;
2. the in-process simulation (:mod:`tvc_estimator.model.closed_loop`) of the digital controller and
   the plant with every nonlinear effect off, excited by a stepped sine and analysed by a
   least-squares fit of each settled segment.

Route 2 must match route 1; the report states the largest difference.
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import replace
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from tvc_common import paper
from tvc_common.output import atomic_write_bytes, write_json
from tvc_common.paper import UNIT_TO_SI
from tvc_controller.laws import current_loop_phase_margin
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.model import linear_closed_loop as lcl
from tvc_estimator.model.closed_loop import simulate
from tvc_plant_sim.linear_model import resonance_of
from tvc_plant_sim.parameters import PlantParameters

#: 0.1 in, the paper's command amplitude for Fig. 8 and 11.
PAPER_AMPLITUDE = 0.1 * paper.INCH
#: Where the paper's resonance lies; the peak search looks here.
RESONANCE_BAND_HZ = (10.0, 60.0)
REPORT_FREQUENCIES_HZ = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 15.0, 20.0, 24.0, 27.0,
                         30.0, 35.0, 40.0, 50.0, 70.0, 100.0)


def fit_sinusoid(t: np.ndarray, y: np.ndarray, frequency: float) -> complex:
    """Complex amplitude ``c`` of ``y ~ Re(c exp(j w t)) + offset`` by least squares."""
    w = 2 * math.pi * frequency
    X = np.column_stack([np.cos(w * t), -np.sin(w * t), np.ones_like(t)])
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    return complex(coef[0], coef[1])


def safe_amplitude(plant: PlantParameters, ctrl: ControllerParameters, f: float,
                   dff: bool, amplitude: float, share: float = 0.5) -> float:
    """The command amplitude at ``f``, reduced where the linear model predicts that the
    current command or the command rate would pass ``share`` of their limits (the paper too
    used smaller amplitudes near the resonance)."""
    cl = lcl.closed_loop(plant, ctrl, dff=dff)
    # current command gain: I follows I_c within the current loop's 150 Hz bandwidth
    gain_I = abs(cl.response([f], "motor_current")[0])
    a = amplitude
    if gain_I > 0:
        a = min(a, share * ctrl.current_limit / gain_I)
    a = min(a, share * ctrl.rate_limit / (2 * math.pi * f))
    return a


def stepped_sine(plant: PlantParameters, ctrl: ControllerParameters, freqs: Sequence[float],
                 dff: bool, amplitude: float = PAPER_AMPLITUDE,
                 outputs: Sequence[str] = ("actuator_position", "pendulum_position",
                                           "load_force")) -> Dict[str, object]:
    """Simulated closed-loop stepped-sine response, one in-process run per frequency."""
    result: Dict[str, object] = {"frequency_hz": [], "amplitude_m": []}
    for name in outputs:
        result[name] = []
    for f in freqs:
        a = safe_amplitude(plant, ctrl, f, dff, amplitude)
        spec = {"kind": "stepped_sine", "mode": "position", "amplitude": a,
                "frequencies": [f], "cycles": 6, "settle_cycles": 4, "min_segment": 0.3,
                "min_settle": 1.5,
                "dff": dff}
        prof = Profile.from_spec(spec)
        seg = prof.segments[0]
        tr = simulate(plant, ctrl, prof, seg.t1)
        mask = (tr.t >= seg.t_settled) & (tr.t < seg.t1)
        t = tr.t[mask]
        ref = fit_sinusoid(t, tr["position_command"][mask], f)
        result["frequency_hz"].append(f)
        result["amplitude_m"].append(a)
        for name in outputs:
            result[name].append(fit_sinusoid(t, tr[name][mask], f) / ref)
    return result


def _db(x) -> np.ndarray:
    return 20 * np.log10(np.abs(np.asarray(x)))


def resonant_peak(freqs: np.ndarray, H: np.ndarray,
                  band: Tuple[float, float] = RESONANCE_BAND_HZ) -> Dict[str, float]:
    """Largest |H| in the resonance band, and its height over the response at 10 Hz below it
    (a peak that does not rise above its shoulder is reported with a negative height)."""
    mask = (freqs >= band[0]) & (freqs <= band[1])
    mag = _db(H[mask])
    i = int(np.argmax(mag))
    return {"frequency_hz": float(freqs[mask][i]), "magnitude_db": float(mag[i])}


def _has_local_peak(freqs: np.ndarray, H: np.ndarray,
                    band: Tuple[float, float] = RESONANCE_BAND_HZ) -> bool:
    mask = (freqs >= band[0]) & (freqs <= band[1])
    mag = _db(H[mask])
    i = int(np.argmax(mag))
    return 0 < i < mag.size - 1


def design_evidence(plant: PlantParameters, ctrl: ControllerParameters,
                    freqs: np.ndarray) -> List[Dict[str, object]]:
    """The open choices of NOTES.md, each evaluated on the linear model."""
    rows = []
    for der in ("error", "measurement"):
        for fb in ("actuator", "pendulum"):
            for form in ("highpass", "lowpass"):
                c = replace(ctrl, derivative_on=der, position_feedback=fb, dff_form=form)
                row: Dict[str, object] = {"derivative_on": der, "position_feedback": fb,
                                          "dff_form": form}
                for dff in (False, True):
                    if not dff and form == "lowpass":
                        continue
                    cl = lcl.closed_loop(plant, c, dff=dff)
                    stable = bool(np.max(cl.poles().real) < 0)
                    H2 = cl.response(freqs, "pendulum_position")
                    key = "dff" if dff else "no_dff"
                    row[key] = {"stable": stable,
                                "bandwidth_x2_hz": (lcl.bandwidth_3db(freqs, H2)
                                                    if stable else None),
                                "resonance_x2_db": resonant_peak(freqs, H2)["magnitude_db"]
                                if stable else None}
                rows.append(row)
    return rows


def model_report(plant: Optional[PlantParameters] = None,
                 ctrl: Optional[ControllerParameters] = None,
                 simulate_check: bool = True,
                 sim_freqs: Sequence[float] = REPORT_FREQUENCIES_HZ) -> Dict[str, object]:
    """All figures of the report as a JSON-able dict (SI, with paper units beside).

    The Bode curves are under ``"_curves"`` (for :func:`plot_report`; :func:`write_report`
    stores them as ``"curves"``).
    """
    plant = plant or PlantParameters()
    ctrl = ctrl or ControllerParameters.from_mapping(paper_controller_values())
    freqs = np.logspace(-1, math.log10(200.0), 1200)
    out: Dict[str, object] = {
        "resonance_eq15": resonance_figures(plant),
        "controller": {"derivative_on": ctrl.derivative_on,
                       "position_feedback": ctrl.position_feedback,
                       "dff_form": ctrl.dff_form, "period_s": ctrl.period},
    }
    curves = {"frequency_hz": freqs.tolist()}
    for dff in (False, True):
        key = "dff" if dff else "no_dff"
        out[key], curves[key] = linear_loop_figures(plant, ctrl, freqs, dff)
    # The paper's "peak reduced by 20 dB": the response at the resonant frequency without DFF,
    # compared with the response at that same frequency with DFF (with DFF there may be no
    # peak left at all, and the band maximum then sits at the band's edge).
    f_r = out["no_dff"]["resonant_peak_pendulum"]["frequency_hz"]
    with_dff_at_fr = float(_db(lcl.closed_loop(plant, ctrl, dff=True).response(
        [f_r], "pendulum_position"))[0])
    out["dff"]["pendulum_db_at_no_dff_resonance"] = with_dff_at_fr
    out["dff"]["resonance_peak_remains"] = _has_local_peak(
        freqs, lcl.closed_loop(plant, ctrl, dff=True).response(freqs, "pendulum_position"))
    out["dff_peak_reduction_db"] = (out["no_dff"]["resonant_peak_pendulum"]["magnitude_db"]
                                   - with_dff_at_fr)
    out["current_loop"] = current_loop_phase_margin(ctrl.k_pi, ctrl.k_ii, plant.R, plant.L,
                                                    ctrl.period)
    out["paper_claims"] = {"position_bandwidth_hz": 5.0, "dff_peak_reduction_db": 20.0,
                           "current_loop_bandwidth_hz": 150.0}
    out["design_evidence"] = design_evidence(plant, ctrl, freqs)
    if simulate_check:
        out["simulation_check"] = simulation_check(plant, ctrl, sim_freqs)
    out["_curves"] = curves
    return out


def resonance_figures(plant: PlantParameters) -> Dict[str, float]:
    """Eq. 15's resonance and eq. 20's spring rate from it, against the true spring rate."""
    res = resonance_of(plant)
    return {**res, "eq20_spring_rate_N_per_m": plant.m2 * res["omega_n"] ** 2,
            "true_spring_rate_N_per_m": plant.spring_rate,
            "eq20_error_percent": 100 * (plant.m2 * res["omega_n"] ** 2
                                         / plant.spring_rate - 1)}


def linear_loop_figures(plant: PlantParameters, ctrl: ControllerParameters, freqs: np.ndarray,
                        dff: bool) -> Tuple[Dict[str, object], Dict[str, List[float]]]:
    """(figures, Bode curves) of the linear closed loop without or with DFF: stability,
    bandwidths, resonant peaks, margins."""
    cl = lcl.closed_loop(plant, ctrl, dff=dff)
    H1 = cl.response(freqs, "actuator_position")
    H2 = cl.response(freqs, "pendulum_position")
    HF = cl.response(freqs, "load_force")
    L = lcl.loop_transfer(plant, ctrl, freqs, dff=dff)
    figures = {
        "stable": bool(np.max(cl.poles().real) < 0),
        "bandwidth_actuator_hz": lcl.bandwidth_3db(freqs, H1),
        "bandwidth_pendulum_hz": lcl.bandwidth_3db(freqs, H2),
        "resonant_peak_pendulum": resonant_peak(freqs, H2),
        "resonant_peak_load_force_N_per_m": resonant_peak(freqs, HF),
        "margins": lcl.margins(freqs, L),
    }
    curves = {"x1_db": _db(H1).tolist(), "x2_db": _db(H2).tolist(),
              "x2_deg": np.degrees(np.unwrap(np.angle(H2))).tolist(),
              "x1_deg": np.degrees(np.unwrap(np.angle(H1))).tolist(),
              "F_db": _db(HF).tolist()}
    return figures, curves


def simulation_check(plant: PlantParameters, ctrl: ControllerParameters,
                     sim_freqs: Sequence[float]) -> Dict[str, object]:
    """Route 2: the simulated stepped sine without and with DFF against the sampled-data
    linear model, and the DFF peak reduction it shows."""
    check: Dict[str, object] = {}
    for dff in (False, True):
        check["dff" if dff else "no_dff"] = _simulated_response(plant, ctrl, sim_freqs, dff)
    fs = np.asarray(check["no_dff"]["frequency_hz"])
    mag_off = np.asarray(check["no_dff"]["pendulum_position"]["sim_db"])
    mag_on = np.asarray(check["dff"]["pendulum_position"]["sim_db"])
    band = (fs >= RESONANCE_BAND_HZ[0]) & (fs <= RESONANCE_BAND_HZ[1])
    i_r = int(np.flatnonzero(band)[np.argmax(mag_off[band])])
    check["resonance_frequency_hz"] = float(fs[i_r])
    check["dff_peak_reduction_db"] = float(mag_off[i_r] - mag_on[i_r])
    return check


def _simulated_response(plant: PlantParameters, ctrl: ControllerParameters,
                        sim_freqs: Sequence[float], dff: bool) -> Dict[str, object]:
    sim = stepped_sine(plant, ctrl, sim_freqs, dff)
    f = np.asarray(sim["frequency_hz"])
    entry: Dict[str, object] = {"frequency_hz": f.tolist(), "amplitude_m": sim["amplitude_m"]}
    worst_db, worst_deg = 0.0, 0.0
    for name in ("actuator_position", "pendulum_position", "load_force"):
        Hs = np.asarray(sim[name])
        Hm = lcl.sampled_response(plant, ctrl, f, name, dff=dff)
        Hc = lcl.closed_loop(plant, ctrl, dff=dff).response(f, name)
        ddb = _db(Hs) - _db(Hm)
        ddeg = np.degrees(np.angle(Hs / Hm))
        entry[name] = {
            "sim_db": _db(Hs).tolist(), "sim_deg": np.degrees(np.angle(Hs)).tolist(),
            "model_db": _db(Hm).tolist(),
            "max_abs_db_error": float(np.max(np.abs(ddb))),
            "max_abs_deg_error": float(np.max(np.abs(ddeg))),
            # how far the digital loop is from the continuous design
            "digital_vs_continuous_max_db": float(np.max(np.abs(_db(Hm) - _db(Hc)))),
            "digital_vs_continuous_max_deg": float(np.max(np.abs(
                np.degrees(np.angle(Hm / Hc)))))}
        worst_db = max(worst_db, entry[name]["max_abs_db_error"])
        worst_deg = max(worst_deg, entry[name]["max_abs_deg_error"])
    entry["max_abs_db_error"] = worst_db
    entry["max_abs_deg_error"] = worst_deg
    H2s = np.asarray(sim["pendulum_position"])
    band = (f >= RESONANCE_BAND_HZ[0]) & (f <= RESONANCE_BAND_HZ[1])
    entry["resonant_peak_pendulum_db"] = float(np.max(_db(H2s[band])))
    return entry


def summarise_report(r: Dict[str, Any]) -> Dict[str, Any]:
    """The figures a reader compares with the paper, SI with paper units beside."""
    res = r["resonance_eq15"]
    out = {
        "resonance_f_n_hz": res["f_n"], "resonance_zeta": res["zeta"],
        "eq20_k_error_percent": res["eq20_error_percent"],
        "bandwidth_pendulum_hz": {"no_dff": r["no_dff"]["bandwidth_pendulum_hz"],
                                  "dff": r["dff"]["bandwidth_pendulum_hz"]},
        "bandwidth_actuator_hz": {"no_dff": r["no_dff"]["bandwidth_actuator_hz"],
                                  "dff": r["dff"]["bandwidth_actuator_hz"]},
        "resonant_peak_no_dff": r["no_dff"]["resonant_peak_pendulum"],
        "dff_at_that_frequency_db": r["dff"]["pendulum_db_at_no_dff_resonance"],
        "dff_peak_reduction_db": r["dff_peak_reduction_db"],
        "phase_margin_deg": {"no_dff": r["no_dff"]["margins"]["phase_margin_deg"],
                             "dff": r["dff"]["margins"]["phase_margin_deg"]},
        "gain_margin_db": {"no_dff": r["no_dff"]["margins"]["gain_margin_db"],
                           "dff": r["dff"]["margins"]["gain_margin_db"]},
        "current_loop": {k: r["current_loop"][k] for k in
                         ("analog_pm_deg", "digital_pm_deg", "analog_crossover_hz")},
        "spring_rate": {"true_N_per_m": res["true_spring_rate_N_per_m"],
                        "true_lb_per_in": res["true_spring_rate_N_per_m"] / UNIT_TO_SI["lb/in"],
                        "eq20_N_per_m": res["eq20_spring_rate_N_per_m"],
                        "eq20_lb_per_in": res["eq20_spring_rate_N_per_m"] / UNIT_TO_SI["lb/in"]},
        "paper_claims": r["paper_claims"],
        "note": "null margin = infinite (no phase crossover)",
    }
    sc = r.get("simulation_check")
    if sc:
        out["simulation_check"] = {
            "max_abs_db_error_vs_sampled_linear": max(sc["no_dff"]["max_abs_db_error"],
                                                      sc["dff"]["max_abs_db_error"]),
            "max_abs_deg_error_vs_sampled_linear": max(sc["no_dff"]["max_abs_deg_error"],
                                                       sc["dff"]["max_abs_deg_error"]),
            "digital_vs_continuous_max_db": max(
                sc[k][n]["digital_vs_continuous_max_db"] for k in ("no_dff", "dff")
                for n in ("pendulum_position",)),
            "dff_peak_reduction_db": sc["dff_peak_reduction_db"],
        }
    return out


def write_report(report: Dict[str, object], directory: str,
                 json_name: str = "report.json") -> List[str]:
    """The Bode plots and the report as JSON (curves included) in ``directory``; returns the
    paths written, plots first."""
    written = plot_report(report, directory)
    path = os.path.join(directory, json_name)
    body = {k: v for k, v in report.items() if k != "_curves"}
    write_json(path, {**body, "curves": report["_curves"]})
    return written + [path]


def plot_report(report: Dict[str, object], directory: str) -> List[str]:
    """Bode plots in the paper's style (Fig. 8, 11); returns the PNG paths written."""
    # matplotlib only when plotting: it is slow to import, and its backend must be chosen
    # before pyplot is imported
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(directory, exist_ok=True)
    curves = report["_curves"]
    f = np.asarray(curves["frequency_hz"])
    paths = []
    for key, title, fig_no in (("no_dff", "without DFF", 8), ("dff", "with DFF", 11)):
        fig, (ax_m, ax_p) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
        ax_m.semilogx(f, curves[key]["x2_db"], label="linear model, pendulum x2/xc")
        ax_m.semilogx(f, curves[key]["x1_db"], "--", label="linear model, actuator x1/xc")
        ax_p.semilogx(f, curves[key]["x2_deg"], label="x2/xc")
        ax_p.semilogx(f, curves[key]["x1_deg"], "--", label="x1/xc")
        check = report.get("simulation_check", {}).get(key)
        if check:
            fs = np.asarray(check["frequency_hz"])
            ax_m.semilogx(fs, check["pendulum_position"]["sim_db"], "o", ms=4,
                          label="simulated stepped sine, x2")
            ax_m.semilogx(fs, check["actuator_position"]["sim_db"], "x", ms=4,
                          label="simulated stepped sine, x1")
            ph = np.degrees(np.unwrap(np.radians(check["pendulum_position"]["sim_deg"])))
            ax_p.semilogx(fs, ph, "o", ms=4)
        ax_m.set_ylabel("magnitude [dB]")
        ax_m.set_ylim(-60, 15)
        ax_p.set_ylabel("phase [deg]")
        ax_p.set_xlabel("frequency [Hz]")
        ax_m.set_title(f"Closed-loop frequency response {title} (cf. paper Fig. {fig_no})")
        ax_m.grid(True, which="both", alpha=0.3)
        ax_p.grid(True, which="both", alpha=0.3)
        ax_m.legend(fontsize=8, loc="lower left")
        path = os.path.join(directory, f"bode_{key}.png")
        _save(fig, path)
        plt.close(fig)
        paths.append(path)
    return paths


def _save(fig, path: str) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())
