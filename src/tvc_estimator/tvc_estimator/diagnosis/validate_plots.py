"""The validation's figure: measured against simulated per signal, one model or a baseline
and a model (before / after). matplotlib is optional: imported inside :func:`plot_png`, as
in :mod:`tvc_estimator.diagnosis.plots`.
"""

from __future__ import annotations

import io
from typing import Optional

from tvc_estimator.diagnosis.validate import UNITS, RecordingFit

#: Signals drawn, per rig (those the recording has).
PLOT_SIGNALS = {"pendulum": ("actuator_position", "pendulum_position", "motor_current",
                             "load_force"),
                "rigid": ("tracking_error", "actuator_velocity", "drive_force")}
#: Display scale and unit of a signal whose SI value is tiny on the plot.
_SCALE = {"tracking_error": (1e6, "µm")}


def _label(prefix: str, fit: RecordingFit, sig: str) -> str:
    f = fit.signals[sig]
    return f"{prefix}: NRMSE {f.nrmse:.4g}, rel. error {f.relative_error_percent:.3g} %"


def plot_png(fit: RecordingFit, baseline: Optional[RecordingFit] = None,
             title: str = "") -> bytes:
    """PNG bytes (the caller writes them): each signal measured (black) and simulated by the
    model (blue) and, with ``baseline``, by the baseline (red dashed), NRMSE and relative
    error in the legend."""
    # matplotlib is optional: imported only when a figure is asked for
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sigs = [s for s in PLOT_SIGNALS[fit.rig] if s in fit.signals]
    force = fit.force_signal if fit.force_signal in fit.signals else None
    rows = len(sigs) + (force is not None)
    fig, ax = plt.subplots(rows, 1, figsize=(11, 2.6 * rows + 0.8), sharex=True,
                           squeeze=False)
    t = fit.t
    for a, sig in zip(ax[:, 0], sigs):
        k, unit = _SCALE.get(sig, (1.0, UNITS.get(sig, "")))
        a.plot(t, k * fit.measured[sig], "k", lw=0.7, label="measured")
        if baseline is not None and sig in baseline.signals:
            a.plot(baseline.t, k * baseline.simulated[sig], color="tab:red", ls="--", lw=0.6,
                   label=_label(f"baseline ({baseline.model})", baseline, sig))
        a.plot(t, k * fit.simulated[sig], color="tab:blue", lw=0.6,
               label=_label(f"model ({fit.model})", fit, sig))
        a.set_ylabel(f"{sig}\n[{unit}]")
        a.legend(loc="upper right", fontsize=8)
    if force is not None:
        # the curves above overlap for any fair model: the force error shows the difference
        a = ax[-1, 0]
        a.axhline(0.0, color="k", lw=0.6)
        if baseline is not None and force in baseline.signals:
            a.plot(baseline.t, baseline.measured[force] - baseline.simulated[force],
                   color="tab:red", ls="--", lw=0.5, label="baseline")
        a.plot(t, fit.measured[force] - fit.simulated[force], color="tab:blue", lw=0.5,
               label="model")
        a.set_ylabel(f"{force}\nmeasured − simulated\n[{UNITS.get(force, '')}]")
        a.legend(loc="upper right", fontsize=8)
    ax[-1, 0].set_xlabel("t [s]")
    fig.suptitle(title or f"{fit.name}: measured and simulated")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
