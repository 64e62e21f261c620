"""The diagnosis's figures (PNG): each recording measured and re-simulated before / after,
the relations' residual rms before / after, restoring-force plots, ring-down frequency
against amplitude, the swept-sine frequency responses.

matplotlib is an optional dependency: it is imported inside :func:`plot` (the rest of the
diagnosis runs without it), and the figure helpers get its ``pyplot`` from there.
"""

from __future__ import annotations

import io
import math
import os
from typing import List, Optional, Sequence, Tuple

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
    """relations.png: each relation's residual rms over its noise rms, before / after, on a
    linear axis (1 = the noise level: what a right model leaves)."""
    rows = relation_ratios(diag.diagnostics)
    if not rows:
        return None
    fig = grouped_bars(plt, [f"{sub}  {bag}" for bag, sub, _, _ in rows],
                       [b for _, _, b, _ in rows], [a for _, _, _, a in rows],
                       xlabel="relation residual rms / its noise rms (1 = noise level)",
                       reference=1.0, title="Relations before and after the diagnosis")
    path = os.path.join(out_dir, "relations.png")
    _save_png(plt, fig, path)
    return path


def relation_ratios(diagnostics) -> List[Tuple[str, str, float, float]]:
    """(bag, subsystem, before, after) of each relation with a noise level: its residual
    rms over its noise rms with the model before and after (after NaN where the relation
    was not evaluated after), ordered by subsystem, then recording."""
    ra = {(d["bag"], d["subsystem"]): d for d in diagnostics.get("relations_after", [])}
    rows = []
    for d in diagnostics.get("relations_before", []):
        if not d.get("noise_rms") or d.get("rms") is None:
            continue
        a = ra.get((d["bag"], d["subsystem"]))
        after = a["rms"] / d["noise_rms"] if a and a.get("rms") is not None else math.nan
        rows.append((d["bag"], d["subsystem"], d["rms"] / d["noise_rms"], after))
    order = {s: i for i, s in enumerate(dict.fromkeys(r[1] for r in rows))}
    return sorted(rows, key=lambda r: order[r[1]])


#: How before and after look in the bar charts and point plots: colour and fill (solid or
#: hatched) or marker both differ, so the two are told apart in grey too.
BEFORE = {"color": "tab:red", "marker": "x", "hatch": ""}
AFTER = {"color": "tab:blue", "marker": "+", "hatch": "///"}
#: A bar chart's axis ends a little above this multiple of its reference value when some
#: bars are far above it (each such bar is cut there, its value written at its end), so
#: the ratios near 1 stay readable on a linear axis.
BAR_CAP = 4.0


def grouped_bars(plt, labels: Sequence[str], before: Sequence[float],
                 after: Sequence[float], *, xlabel: str, names=("before", "after"),
                 reference: Optional[float] = None, title: str = ""):
    """A horizontal grouped bar chart, one row per label: ``before`` (solid) and ``after``
    (hatched) side by side, each value written at its bar's end, linear axis from 0, the
    ``reference`` value (if any) as a vertical line. Bars far above ``BAR_CAP`` times the
    reference are cut at the axis's end (their values written). Returns the figure."""
    b = np.asarray(before, float)
    a = np.asarray(after, float)
    vals = np.concatenate([b[np.isfinite(b)], a[np.isfinite(a)]])
    top = float(vals.max()) if vals.size else 1.0
    cap = BAR_CAP * (reference or 1.0)
    x_max = (min(top, cap) if top > 0 else 1.0) * 1.18
    fig, ax = plt.subplots(figsize=(9, 1.2 + 0.36 * len(labels)))
    y = np.arange(len(labels))[::-1].astype(float)
    for vals_, dy, name, style in ((b, 0.2, names[0], BEFORE), (a, -0.2, names[1], AFTER)):
        shown = np.where(np.isfinite(vals_), np.minimum(vals_, x_max), 0.0)
        ax.barh(y + dy, shown, 0.4, color=style["color"] if not style["hatch"] else "white",
                edgecolor=style["color"], hatch=style["hatch"], lw=1.0, label=name)
        for yy, v, s in zip(y + dy, vals_, shown):
            text = "-" if not np.isfinite(v) else f"{v:.3g}" + (" (cut)" if v > x_max else "")
            ax.text(s + 0.01 * x_max, yy, text, va="center", fontsize=7)
    if reference is not None:
        ax.axvline(reference, color="k", lw=0.8, ls=":")
    ax.set_xlim(0.0, x_max * 1.15)
    ax.set_yticks(y)
    ax.set_yticklabels(labels, fontsize=8)
    ax.set_xlabel(xlabel)
    ax.grid(axis="x", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


def grouped_bars_png(labels: Sequence[str], before: Sequence[float], after: Sequence[float],
                     **kw) -> bytes:
    """:func:`grouped_bars` as PNG bytes (the caller writes or embeds them)."""
    # matplotlib is optional: imported only when a figure is asked for
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = grouped_bars(plt, labels, before, after, **kw)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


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
        for key, style in (("measured", {"color": "k", "marker": "o"}), ("before", BEFORE),
                           ("after", AFTER)):
            pts = row.get(key) or []
            if pts:
                ax.semilogx([p["amplitude_N"] for p in pts],
                            [p["frequency_hz"] for p in pts], ls="none", ms=5,
                            marker=style["marker"], color=style["color"],
                            mfc="none" if key == "measured" else style["color"],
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
