"""The standard diagnostics beside the contract: whiteness, cross-correlation with the
inputs, residual spectra, ring-down frequency against amplitude, frequency responses of the
swept-sine runs, and the restoring-force data of the plots.
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Optional

import numpy as np
from scipy.signal import butter, sosfiltfilt

from tvc_common.trace import Trace
from tvc_estimator.diagnosis.context import Context
from tvc_estimator.diagnosis.localise import REGIMES
from tvc_estimator.diagnosis.prepared import Prepared
from tvc_estimator.diagnosis.select import Selection
from tvc_estimator.diagnosis.signal_tools import (
    cross_correlation,
    frequency_response,
    spectrum,
    whiteness,
)


def standard_diagnostics(ctx: Context, plant, ctrl, plant_after, ctrl_after,
                         summaries: List[Dict[str, Any]], sel: Selection,
                         sims: Dict[str, Dict[str, Trace]], shifted: Dict[str, Any]
                         ) -> Dict[str, Any]:
    """The diagnosis's ``diagnostics`` (extra keys beside the contract): noise levels and
    pot fusion, the hold-out, the relations before (``summaries``) and after with their
    whiteness, the selection's trials, the linked parameters' shifts, the regimes, the
    baseline residuals' cross-correlation with the inputs and spectral peaks, ring-down
    frequency against amplitude and the swept-sine frequency responses (measured, before,
    after)."""
    out: Dict[str, Any] = {
        "noise": {"current_A": ctx.noise.current, "load_N": ctx.noise.load,
                  "current_offset_A": ctx.current_offset(plant),
                  "pot_m": ctx.noise.pendulum_position,
                  # recordings whose transmission relation reads the smoothed pendulum
                  # position, with the smoother's standard error [m]
                  "pot_fusion": [{"bag": b, "sigma_m": sd} for b, sd in ctx.pot_fusion]},
        "holdout": {"kind": ctx.holdout, "block_s": ctx.block},
        "relations_before": summaries,
        "trials": [t.summary() for t in sel.trials],
        "linked_shifts": shifted,
        "regimes": REGIMES,
    }
    after = []
    for s, rows in ctx.relations(plant_after, ctrl_after, ctx.available).items():
        for i, rel in rows:
            var = ctx.sigma_at(i, s) ** 2
            r = rel.r[rel.valid]
            after.append({"bag": ctx.preps[i].name, "subsystem": s,
                          "rms": float(np.sqrt(np.mean(r * r))) if r.size else None,
                          "noise_rms": math.sqrt(var),
                          "whiteness": whiteness(r) if r.size > 60 else None})
    out["relations_after"] = after
    # cross-correlation of the baseline residuals with the inputs, spectra peaks
    xc, spec = [], []
    for s, rows in ctx.relations(plant, ctrl, ctx.available).items():
        for i, rel in rows:
            pr = ctx.preps[i]
            r = np.where(rel.valid, rel.r, 0.0)
            if not np.any(r):
                continue
            inputs = {"motor_voltage": pr.V, "current_command": pr.Ic,
                      "position_command": pr.trace.signals.get("position_command"),
                      "hammer_force": pr.Fh if np.any(pr.Fh) else None}
            row = {"bag": pr.name, "subsystem": s}
            for name, u in inputs.items():
                if u is None:
                    continue
                row[name] = cross_correlation(r, np.asarray(u, float)[:len(r)], pr.T)
            xc.append(row)
            f, P = spectrum(r, pr.T)
            if P.size:
                k = int(np.argmax(P[1:])) + 1 if P.size > 1 else 0
                spec.append({"bag": pr.name, "subsystem": s, "peak_hz": float(f[k]),
                             "peak_psd": float(P[k]), "median_psd": float(np.median(P))})
    out["cross_correlation"] = xc
    out["spectra"] = spec
    # ring-down frequency against amplitude: measured, before, after
    rd = []
    for pr in ctx.preps:
        if not pr.inputs.hammer or pr.Ft is None:
            continue
        row = {"bag": pr.name, "measured": ring_down_frequency(pr)}
        for k in ("before", "after"):
            sim = sims.get(k, {}).get(pr.name)
            if sim is not None:
                row[k] = ring_down_frequency(pr, np.asarray(sim.signals["load_force"]))
        row["amplitude_dependence"] = amplitude_slope(row["measured"])
        rd.append(row)
    out["ring_down"] = rd
    out["frequency_response"] = frequency_responses(ctx, sims)
    return out


def frequency_responses(ctx: Context, sims: Dict[str, Dict[str, Trace]]
                         ) -> List[Dict[str, Any]]:
    """Swept-sine recordings: measured frequency response from the command to the load
    force and the pendulum position, beside the model's before and after (same command), and
    the worst magnitude error (dB) of each model where the measurement is coherent."""
    rows = []
    for pr in ctx.preps:
        spec = (pr.trace.description or {}).get("profile") or {}
        if spec.get("kind") != "chirp":
            continue
        u_name = "current_command" if spec.get("mode") == "current" else "position_command"
        f_lo = max(float(spec.get("f0", 1.0)), 1.0)
        f_hi = float(spec.get("f1", 50.0))
        for y_name in ("load_force", "pendulum_position"):
            u = pr.trace.signals.get(u_name)
            y = pr.trace.signals.get(y_name)
            if u is None or y is None or not np.any(u):
                continue
            row: Dict[str, Any] = {"bag": pr.name, "input": u_name, "output": y_name,
                                   "measured": frequency_response(pr.t, u, y, f_lo, f_hi)}
            coherent = np.asarray(row["measured"]["coherence"]) >= 0.9
            for k in ("before", "after"):
                sim = sims.get(k, {}).get(pr.name)
                if sim is None or u_name not in sim.signals:
                    continue
                n = min(len(sim.t), len(pr.t))
                fr = frequency_response(pr.t[:n], np.asarray(sim.signals[u_name])[:n],
                                        np.asarray(sim.signals[y_name])[:n], f_lo, f_hi)
                row[k] = fr
                if len(fr["magnitude_db"]) == len(row["measured"]["magnitude_db"]) \
                        and coherent.any():
                    err = np.abs(np.asarray(fr["magnitude_db"])
                                 - np.asarray(row["measured"]["magnitude_db"]))[coherent]
                    row[f"max_db_error_{k}"] = float(np.max(err))
            rows.append(row)
    return rows


def amplitude_slope(rows: List[Dict[str, float]]) -> Optional[Dict[str, float]]:
    """Slope of ring-down frequency against log10 amplitude (Hz per decade)."""
    pts = [(math.log10(r["amplitude_N"]), r["frequency_hz"]) for r in rows
           if r["amplitude_N"] > 0 and 1.0 < r["frequency_hz"] < 500.0]
    if len(pts) < 4:
        return None
    a = np.array(pts)
    A = np.c_[a[:, 0], np.ones(len(a))]
    coef, *_ = np.linalg.lstsq(A, a[:, 1], rcond=None)
    return {"hz_per_decade": float(coef[0]), "points": len(pts)}


# ------------------------------------------------------------------------------------------
# physical diagnostics: ring-down frequency vs amplitude, restoring-force data
# ------------------------------------------------------------------------------------------

def ring_down_frequency(pr: Prepared, signal: Optional[np.ndarray] = None,
                        after: float = 0.005, span: float = 0.35) -> List[Dict[str, float]]:
    """Frequency of the load-force oscillation after each hammer blow, by half cycles, with
    the half cycle's amplitude: backlash lowers the frequency at small amplitude (Fig. 9)."""
    F = pr.Ft if signal is None else signal
    if F is None or not pr.inputs.hammer:
        return []
    T = pr.T
    sos = butter(2, [5.0, 300.0], btype="band", fs=1.0 / T, output="sos")
    Fb = sosfiltfilt(sos, F)
    out = []
    for b in pr.inputs.hammer:
        i0 = int(round((b.t + b.duration + after) / T))
        i1 = min(pr.n, i0 + int(round(span / T)))
        if i1 - i0 < 20:
            continue
        seg = Fb[i0:i1]
        zc = np.flatnonzero(np.diff(np.sign(seg)) != 0)
        for a, c in zip(zc[:-1], zc[1:]):
            amp = float(np.max(np.abs(seg[a:c + 1])))
            out.append({"t": float(pr.t[i0 + a]), "amplitude_N": amp,
                        "frequency_hz": float(1.0 / (2 * (c - a) * T)), "blow_peak_N": b.peak})
    return out


def restoring_force_data(pr: Prepared, max_points: int = 2000) -> Dict[str, List[float]]:
    """Decimated (x1 - x2, F_t) and (v1, motor force - F_t) pairs: restoring-force plots."""
    out: Dict[str, List[float]] = {}
    step = max(1, pr.n // max_points)
    if pr.x2 is not None and pr.Ft is not None:
        out["deflection_m"] = (pr.x1 - pr.x2)[::step].tolist()
        out["load_force_N"] = pr.Ft[::step].tolist()
    p = pr.plant
    if pr.Ft is not None:
        out["velocity_m_per_s"] = pr.v1[::step].tolist()
        out["drive_minus_load_N"] = (p.k_t / p.N * pr.current - pr.Ft)[::step].tolist()
    return out
