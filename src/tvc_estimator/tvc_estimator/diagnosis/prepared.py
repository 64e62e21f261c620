"""A recording as the subsystem relations read it, and what a relation returns.

:func:`prepare` checks a recording (long enough, on a uniform grid, actuator position and
motor current present and finite) and aligns what the relations need into a
:class:`Prepared`: the measured signals (a velocity from the quantised position when none is
recorded), the recorded inputs, and the model with the recording's rig overrides. Every
relation (:mod:`tvc_estimator.diagnosis.relations`) returns a :class:`Relation`: its residual
on its own time base, in its physical unit.

Each sensor's chain is the model file's (its plant section's datasheet): the voltage the drive
applied is read from the logged voltage channel where the file says it is measured
(:func:`applied_voltage`), and a resolver channel the file says is logged late is advanced
by its delay before any relation reads it (:func:`undelayed`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
from scipy.signal import savgol_filter

from tvc_common.errors import UnusableInput
from tvc_common.trace import Trace
from tvc_estimator.diagnosis.resimulate import RecordedInputs, recorded_inputs, rig_plant
from tvc_estimator.diagnosis.signal_tools import shift_back, shift_forward

#: How the diagnosis reads a recording (:func:`tvc_estimator.recording.reader.load_recording`):
#: on the control-period grid, where the controller re-run sees the stamps the nodes saw, with
#: short gaps held.
READ_OPTIONS = {"time_base": "grid", "gaps": "hold"}

#: Subsystems a residual is attributed to (contract names).
SUBSYSTEMS = ("motor_electrics", "actuator_mechanics", "transmission", "pendulum", "sensors",
              "controller")

SKIP = 0.02           # s, start-up transient left out of every relation
#: s at the end left out of every relation, whatever the model: room for a logged channel
#: advanced by its delay (:func:`undelayed`; the candidate's bound), so that models with
#: and without the delay compare the same samples
TAIL = 0.005


@dataclass
class Prepared:
    """One recording's measured signals, aligned, with what the relations need."""

    name: str
    trace: Trace
    T: float
    t: np.ndarray
    x1: np.ndarray
    v1: np.ndarray
    current: np.ndarray              # the measured motor current I [A]
    V: Optional[np.ndarray]
    Ic: Optional[np.ndarray]
    x2: Optional[np.ndarray]
    Ft: Optional[np.ndarray]
    Fh: np.ndarray
    inputs: RecordedInputs
    plant: Any                       # the model with this recording's rig overrides
    velocity_measured: bool = True
    skip: int = 0                    # samples left out at the start
    #: the pendulum position the transmission relation reads: the string pot fused with the
    #: pendulum's dynamics
    #: (:func:`~tvc_estimator.diagnosis.relations.smoother.smoothed_pendulum_position`) where
    #: the pot is noisy, else the pot itself (None)
    x2_smoothed: Optional[np.ndarray] = None
    #: the actuator mechanics relation's noise rms [N] (set by the fitting context): the
    #: level of the stand-in noise of stuck intervals
    #: (:func:`~tvc_estimator.diagnosis.relations.mechanics.stand_in_noise`)
    mech_noise: float = 0.0
    #: contact-force hysteresis [N] of the gear-backlash motor model (set by the fitting
    #: context; :func:`~tvc_estimator.diagnosis.relations.gear_play.gear_motor_model`)
    gap_hysteresis: float = 0.0
    #: whether the recording is logged at the model's control period (set by the fitting
    #: context): its voltage is then held over each sample, and the controller re-run sees
    #: exactly the controller's inputs. Logged at another rate, inputs between samples are
    #: interpolated (first-order hold) and the controller relation is no longer exact.
    at_control_rate: bool = True
    #: the model's control period [s] (set by the fitting context; None: the sample period)
    control_period: Optional[float] = None

    #: samples at the end no relation compares (``TAIL``, or the model file's resolver
    #: delay if longer): a logged channel advanced by its delay (:func:`undelayed`) holds
    #: its last value there
    tail: int = 0

    @property
    def x2_transmission(self) -> Optional[np.ndarray]:
        """The pendulum position the transmission relation reads [m]: ``x2_smoothed`` if set,
        else the string pot ``x2``."""
        return self.x2_smoothed if self.x2_smoothed is not None else self.x2

    @property
    def n(self) -> int:
        """The number of samples."""
        return len(self.t)

    @property
    def attached(self) -> bool:
        """Whether the pendulum loads the actuator: the pendulum rig, not detached."""
        return self.plant.attachment != "detached" and self.plant.rig == "pendulum"


@dataclass
class Relation:
    """A subsystem relation's residual on its own time base (s), physical unit."""

    subsystem: str
    signal: str
    t: np.ndarray
    r: np.ndarray
    valid: np.ndarray
    unit: str


def finite(a: Optional[np.ndarray]) -> Optional[np.ndarray]:
    """``a`` as a float array, or None when it is missing or not finite everywhere."""
    if a is None:
        return None
    a = np.asarray(a, dtype=float)
    return a if np.isfinite(a).all() else None


def smooth_velocity(x: np.ndarray, T: float, window: float = 0.004) -> np.ndarray:
    """Velocity from (quantised) position, Savitzky-Golay over ``window``."""
    n = max(5, int(round(window / T)) | 1)
    if len(x) <= n:
        return np.gradient(x, T)
    return savgol_filter(x, n, 2, deriv=1, delta=T)


def prepare(trace: Trace, plant, name: str = "recording") -> Prepared:
    """Check a recording and align what the relations need (raises :class:`UnusableInput`)."""
    sig = trace.signals
    t = np.asarray(trace.t, dtype=float)
    if len(t) < 200:
        raise UnusableInput(f"{name}: too short ({len(t)} samples; need 200 or more)")
    dt = np.diff(t)
    T = float(np.median(dt))
    if not (T > 0) or np.max(np.abs(dt - T)) > 0.01 * T:
        raise UnusableInput(f"{name}: samples are not on a uniform grid")
    for need in ("actuator_position", "motor_current"):
        if need not in sig or finite(sig[need]) is None:
            raise UnusableInput(f"{name}: signal {need} missing or not finite")
    x1 = np.asarray(sig["actuator_position"], dtype=float)
    v1 = finite(sig.get("actuator_velocity"))
    measured = v1 is not None
    if v1 is None:
        v1 = smooth_velocity(x1, T)
    inputs = recorded_inputs(trace, name)
    p = rig_plant(plant, inputs.rig)
    fh = finite(sig.get("hammer_force"))
    if fh is None:
        fh = np.zeros(len(t))
    return Prepared(name=name, trace=trace, T=T, t=t, x1=x1, v1=v1,
                    current=np.asarray(sig["motor_current"], dtype=float),
                    V=finite(sig.get("motor_voltage")), Ic=finite(sig.get("current_command")),
                    x2=finite(sig.get("pendulum_position")), Ft=finite(sig.get("load_force")),
                    Fh=fh, inputs=inputs, plant=p, velocity_measured=measured,
                    skip=int(round(SKIP / T)),
                    tail=max(int(round(TAIL / T)), int(round(p.resolver_log_delay / T))))



def applied_voltage(V: np.ndarray, p, T: float) -> np.ndarray:
    """The voltage the drive applied over each sample period [V], from the logged voltage
    channel ``V`` (sampled every ``T`` s) where the model file ``p`` says it is measured
    (``voltage_measured``): the controller's command (``commanded``) clipped at the drive's
    ``voltage_limit`` and delayed by its ``actuation_delay``; or the drive's own output
    (``after_drive``) advanced by the channel's ``voltage_delay`` (its last samples held).
    Either way less the channel's ``voltage_offset``."""
    V = np.asarray(V, dtype=float) - p.voltage_offset
    if p.voltage_measured == "after_drive":
        return shift_forward(V, int(round(p.voltage_delay / T)))
    V = np.clip(V, -p.voltage_limit, p.voltage_limit)
    return shift_back(V, int(round(p.actuation_delay / T)))


def undelayed(pr: Prepared, p) -> Prepared:
    """``pr`` as the loop saw it under the model ``p``: its resolver channel (and a velocity
    derived from it) advanced by ``resolver_log_delay`` (the logged channel's transport
    delay), the last samples held (``pr.tail`` leaves them out of every relation); ``pr``
    itself without a delay. The view is kept on ``pr`` (a relation may cache by its identity) and
    follows the fields set on ``pr`` after it was made."""
    n = int(round(p.resolver_log_delay / pr.T))
    if n <= 0:
        return pr
    views = pr.__dict__.setdefault("_undelayed", {})
    source = (pr.x1, pr.v1, pr.velocity_measured)
    got = views.get(n)
    if got is None or any(a is not b for a, b in zip(got[0], source)):
        v1 = pr.v1 if pr.velocity_measured else shift_forward(pr.v1, n)
        view = dataclasses.replace(pr, x1=shift_forward(pr.x1, n), v1=v1)
        views[n] = got = (source, view)
    view = got[1]
    for f in ("x2_smoothed", "mech_noise", "gap_hysteresis", "at_control_rate",
              "control_period", "skip", "tail"):
        setattr(view, f, getattr(pr, f))
    return view


def end_mask(n: int, pr: Prepared) -> np.ndarray:
    """The last samples of a relation ``n`` long that no relation compares (``pr.tail``, one
    more for a relation on intervals)."""
    out = np.zeros(n, dtype=bool)
    if pr.tail > 0:
        out[max(0, n - pr.tail - 1):] = True
    return out
