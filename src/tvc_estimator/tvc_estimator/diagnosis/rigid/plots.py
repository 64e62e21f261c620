"""The rigid-axis diagnosis's figure (matplotlib, optional: imported inside
:func:`plot_png`)."""

from __future__ import annotations

import io

import numpy as np

from tvc_estimator.diagnosis.rigid.axis_diagnosis import RigidDiagnosis
from tvc_estimator.diagnosis.rigid.relation import build_rows, residual
from tvc_estimator.diagnosis.rigid.statistics import segments
from tvc_estimator.model import rigid_axis as RA


def plot_png(diag: RigidDiagnosis, rec: RA.AxisRecording, title: str = "") -> bytes:
    """Before/after figure (PNG bytes; the caller writes it): drive force measured and
    re-simulated, tracking error, and the force-balance residual, held-out blocks shaded."""
    # matplotlib is optional: imported only when a figure is asked for
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sims = diag.traces.get("sims", {})
    t = rec.t
    fig, ax = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    hout = diag.traces.get("held_out_full")
    if hout is not None:
        for a, b in segments(hout):
            for x in ax:
                x.axvspan(t[a], t[b - 1], color="0.92", lw=0)
    ax[0].plot(t, rec.force, "k", lw=0.6, label="measured")
    if rec.q_ref is not None:
        ax[1].plot(t, 1e6 * (rec.q_ref - rec.q), "k", lw=0.6, label="measured")
    # before and after differ in colour and line style, so they are told apart in grey too
    for key, col, ls in (("before", "tab:red", "-"), ("after", "tab:blue", "--")):
        if key in sims:
            fb = diag.fit[key]
            ax[0].plot(t, sims[key].force, color=col, ls=ls, lw=0.5,
                       label=f"{key}: NRMSE {fb.get('drive_force', float('nan')):.3g}")
            ax[1].plot(t, 1e6 * (rec.q_ref - sims[key].q), color=col, ls=ls, lw=0.5,
                       label=f"{key}: NRMSE {fb.get('tracking_error', float('nan')):.3g}")
    rows = build_rows(rec, diag.diagnostics["relation"]["block_s"])
    for key, mm, col, ls in (("before", diag.model_before, "tab:red", "-"),
                             ("after", diag.model_after, "tab:blue", "--")):
        r = np.where(rows.valid, residual(rows, mm), np.nan)
        ax[2].plot(rows.t, r, color=col, ls=ls, lw=0.7,
                   label=f"{key}: relation NRMSE "
                         f"{diag.fit[key].get('drive_force_relation', float('nan')):.3g}")
    ax[0].set_ylabel("drive force [N]")
    ax[1].set_ylabel("tracking error\nq_ref − q [µm]")
    ax[2].set_ylabel("force-balance\nresidual [N]")
    ax[2].set_xlabel("t [s] (grey: held-out blocks)")
    for x in ax:
        x.legend(loc="upper right", fontsize=8)
    names = ", ".join(e["name"] for e in diag.effects) or "none"
    fig.suptitle(title or f"rigid-axis diagnosis: {diag.verdict}; effects: {names}")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
