"""The diagnosis's figures (PNG): each recording measured and re-simulated before / after,
the relations' residual rms before / after, restoring-force plots, ring-down frequency
against amplitude, the swept-sine frequency responses.

matplotlib is an optional dependency: it is imported inside :func:`plot` (the rest of the
diagnosis runs without it), and the figure helpers get its ``pyplot`` from there.
"""

from __future__ import annotations

import io
import os
from typing import List, Sequence, Tuple

import numpy as np

from tvc_common.output import atomic_write_bytes
from tvc_common.trace import Trace
from tvc_estimator.diagnosis.diagnostics import restoring_force_data
from tvc_estimator.diagnosis.prepared import prepare
from tvc_estimator.diagnosis.report import Diagnosis
from tvc_estimator.diagnosis.resimulate import block_masks

#: signals of the per-recording figure
FIT_SIGNALS = ("actuator_position", "motor_current", "load_force")


def plot(diag: Diagnosis, recordings: Sequence[Tuple[str, Trace]], out_dir: str,
         block: float = 0.3) -> List[str]:
    """PNG figures: measured vs. simulated before/after per recording (held-out blocks
    shaded), relation residual rms before/after, restoring-force plots, ring-down,
    frequency responses. Returns the paths written."""
    # matplotlib is optional: imported only when figures are asked for
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for name, tr in recordings:
        path = _fit_figure(plt, diag, name, tr, out_dir, block)
        if path:
            paths.append(path)
    for figure in (_relations_figure, _restoring_force_figure, _ring_down_figure,
                   _frequency_response_figure):
        path = figure(plt, diag, recordings, out_dir)
        if path:
            paths.append(path)
    return paths


def _fit_figure(plt, diag: Diagnosis, name: str, tr: Trace, out_dir: str, block: float):
    """fit_<bag>.png: measured against re-simulated before / after, held-out blocks green,
    located windows orange (None without a re-simulation)."""
    before = diag.sims.get("before", {}).get(name)
    after = diag.sims.get("after", {}).get(name)
    if before is None:
        return None
    fig, axes = plt.subplots(len(FIT_SIGNALS), 1, figsize=(10, 7), sharex=True)
    t = tr.t
    _, held = block_masks(t, t[0], block)
    for ax, sig in zip(axes, FIT_SIGNALS):
        if sig not in tr.signals:
            continue
        ax.plot(t, tr.signals[sig], color="0.6", lw=0.6, label="measured")
        ax.plot(before.t, before.signals[sig], color="tab:red", lw=0.9, label="before")
        if after is not None and after is not before:
            ax.plot(after.t, after.signals[sig], color="tab:blue", lw=0.9, ls="--",
                    label="after")
        ymin, ymax = ax.get_ylim()
        ax.fill_between(t, ymin, ymax, where=held, color="tab:green", alpha=0.06, lw=0)
        ax.set_ylim(ymin, ymax)
        ax.set_ylabel(sig)
    for w in diag.located:
        if w.bag == name:
            for ax in axes:
                ax.axvspan(w.t_start, w.t_end, color="tab:orange", alpha=0.15, lw=0)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t [s] (green: held-out blocks, orange: located windows)")
    fig.suptitle(f"{name}: measured and re-simulated, before / after")
    fig.tight_layout()
    path = os.path.join(out_dir, f"fit_{_safe(name)}.png")
    _save_png(plt, fig, path)
    return path


def _relations_figure(plt, diag: Diagnosis, recordings, out_dir: str):
    """relations.png: each relation's residual rms over its noise rms, before / after."""
    rb = diag.diagnostics.get("relations_before", [])
    ra = {(d["bag"], d["subsystem"]): d for d in diag.diagnostics.get("relations_after", [])}
    if not rb:
        return None
    fig, ax = plt.subplots(figsize=(10, 4))
    labels, b_, a_ = [], [], []
    for d in rb:
        a = ra.get((d["bag"], d["subsystem"]))
        if not d["noise_rms"] or a is None or a["rms"] is None:
            continue
        labels.append(f"{d['bag']}\n{d['subsystem'][:10]}")
        b_.append(d["rms"] / d["noise_rms"])
        a_.append(a["rms"] / d["noise_rms"])
    x = np.arange(len(labels))
    ax.bar(x - 0.2, b_, 0.4, label="before", color="tab:red")
    ax.bar(x + 0.2, a_, 0.4, label="after", color="tab:blue")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels(labels, fontsize=6, rotation=90)
    ax.set_ylabel("relation residual rms / noise rms")
    ax.legend()
    fig.tight_layout()
    path = os.path.join(out_dir, "relations.png")
    _save_png(plt, fig, path)
    return path


def _restoring_force_figure(plt, diag: Diagnosis, recordings, out_dir: str):
    """restoring_force.png: (x1 - x2, F_t) and (v1, motor force - F_t), measured."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, tr in recordings:
        pr = prepare(tr, diag.plant_before, name)
        d = restoring_force_data(pr, 3000)
        if "deflection_m" in d:
            axes[0].plot(np.asarray(d["deflection_m"]) * 1e6, d["load_force_N"], ".", ms=1,
                         label=name)
        if "velocity_m_per_s" in d:
            axes[1].plot(np.asarray(d["velocity_m_per_s"]) * 1e3, d["drive_minus_load_N"],
                         ".", ms=1, label=name)
    axes[0].set_xlabel("x1 - x2 [um]")
    axes[0].set_ylabel("load force [N]")
    axes[1].set_xlabel("v1 [mm/s]")
    axes[1].set_ylabel("k_t I / N - F_t [N]")
    axes[0].legend(fontsize=6, markerscale=5)
    fig.suptitle("restoring-force plots (measured)")
    fig.tight_layout()
    path = os.path.join(out_dir, "restoring_force.png")
    _save_png(plt, fig, path)
    return path


def _ring_down_figure(plt, diag: Diagnosis, recordings, out_dir: str):
    """ring_down.png: ring-down frequency against half-cycle amplitude, measured / before /
    after (None without hammer blows)."""
    rd = diag.diagnostics.get("ring_down", [])
    if not rd:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    for row in rd:
        for key, style in (("measured", "o"), ("before", "x"), ("after", "+")):
            pts = row.get(key) or []
            if pts:
                ax.semilogx([p["amplitude_N"] for p in pts],
                            [p["frequency_hz"] for p in pts], style, ms=4,
                            label=f"{row['bag']} {key}")
    ax.set_xlabel("half-cycle amplitude of load force [N]")
    ax.set_ylabel("ring-down frequency [Hz]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = os.path.join(out_dir, "ring_down.png")
    _save_png(plt, fig, path)
    return path


def _frequency_response_figure(plt, diag: Diagnosis, recordings, out_dir: str):
    """frequency_response.png: the swept-sine recordings' magnitude, measured / before /
    after, where the measurement is coherent (None without swept sines)."""
    frs = diag.diagnostics.get("frequency_response", [])
    if not frs:
        return None
    fig, axes = plt.subplots(len(frs), 1, figsize=(7, 2.4 * len(frs)), squeeze=False)
    for ax, row in zip(axes[:, 0], frs):
        coh = np.asarray(row["measured"]["coherence"])
        for key, style in (("measured", "k-"), ("before", "r--"), ("after", "b:")):
            fr = row.get(key)
            if fr and len(fr["magnitude_db"]) == len(coh):
                # where the measurement is noise (coherence < 0.5) nothing is compared
                mag = np.where(coh >= 0.5, fr["magnitude_db"], np.nan)
                ax.semilogx(fr["frequency_hz"], mag, style, label=key)
        ax.set_ylabel("dB")
        ax.set_title(f"{row['bag']}: {row['output']} / {row['input']}", fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("frequency [Hz]")
    fig.tight_layout()
    path = os.path.join(out_dir, "frequency_response.png")
    _save_png(plt, fig, path)
    return path


def _save_png(plt, fig, path: str) -> None:
    """Render, then write atomically (no half-written plot is ever left behind)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
