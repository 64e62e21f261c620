"""Re-simulation under recorded inputs, subsystem relations, and where the residuals live.

Two kinds of residual
---------------------
* **Output residuals** (``resimulate``): the model runs the whole closed loop (plant +
  controller) under the recording's inputs - profile or recorded setpoints, hammer blows, rig
  configuration - and each measured signal is compared with its simulated twin. This is what
  NRMSE before/after is computed on.
* **Subsystem relations** (``relations``): each subsystem's own equation, fed with the
  *measured* signals at its boundary, so a mismatch shows up in the subsystem that causes it
  and nowhere else (the closed loop spreads it everywhere):

  ==================  =============================================================  ======
  subsystem           relation (SI, the simulator's own discretisation)             signal
  ==================  =============================================================  ======
  motor_electrics     I measured vs. L I' = V - R I - k_b v1/N driven by the          motor_current
                      recorded voltage command (voltage limit, actuation delay)
  actuator_mechanics  m1 v1' = k_t I/N - b1 v1 - F_t - friction, motor force vs.     motor_current
                      load-cell force (friction, gear backlash)
  transmission        F_t = k (x1 - x2) (+ play, k3, offset, load-cell delay)        load_force
  pendulum            m2 x2'' = F_t + F_h d2/d1 - b2 x2' - k2 x2 (- mode)            pendulum_position
  controller          recorded current command vs. the controller model re-run on    current_command
                      the recorded sensors (current-command saturation)
  ==================  =============================================================  ======

  A relation's residual is white sensor noise when the model is right; its expected noise
  level is propagated from the sensor noise estimated from the data (``NoiseLevels``).

Localisation
------------
Each relation residual is cut into windows (``WINDOW`` s); a window is located when its
residual energy exceeds the expected noise energy significantly. Its ``score`` is its share of
the recording's excess residual energy, its ``regime`` one of :data:`REGIMES` (classified from
the measured signals), its ``band_hz`` the octave band holding most of its excess energy
(``None`` when broadband).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from tvc_common.errors import UnusableInput
from tvc_common.trace import HammerBlow, Trace
from tvc_estimator.model.closed_loop import simulate

#: Subsystems a residual is attributed to (contract names).
SUBSYSTEMS = ("motor_electrics", "actuator_mechanics", "transmission", "pendulum", "sensors",
              "controller")

#: Operating regimes a window is classified into (first match wins, in this order).
REGIMES = {
    "free_ring_down": "within 0.4 s after an impulse-hammer blow (or the drive off)",
    "near_limits": "current or voltage command within 3 % of its limit, or the stroke within "
                   "10 % of its limit",
    "velocity_reversal": "the actuator velocity changes sign in the window",
    "steady_velocity": "moving one way at a near-constant speed (spread < 25 %)",
    "small_amplitude": "moving, position excursion in the window below 0.5 mm",
    "large_amplitude": "moving, position excursion in the window 0.5 mm or more",
    "rest": "actuator at rest (speed below 0.1 mm/s, or moving less than 5 um)",
}

#: Signals whose output residual (closed-loop re-simulation) is scored, in the signal table.
OUTPUT_SIGNALS = ("actuator_position", "pendulum_position", "motor_current", "load_force",
                  "current_command", "motor_voltage")

#: Relation -> the measured signal its residual is expressed in.
RELATION_SIGNAL = {"motor_electrics": "motor_current", "actuator_mechanics": "motor_current",
                   "transmission": "load_force", "pendulum": "pendulum_position",
                   "controller": "current_command"}
RELATION_UNIT = {"motor_electrics": "A", "actuator_mechanics": "N", "transmission": "N",
                 "pendulum": "N", "controller": "A"}

WINDOW = 0.1          # s, localisation window
REST_EXCURSION = 5e-6  # m: less motion than this in a window is rest (a few resolver counts)
SKIP = 0.02           # s, start-up transient left out of every relation
BLOCK = 0.5           # s, held-out block length (contiguous)

#: How the diagnosis reads a recording (:func:`tvc_estimator.recording.reader.load_recording`):
#: on the control-period grid, where the controller re-run sees the stamps the nodes saw, with
#: short gaps held.
READ_OPTIONS = {"time_base": "grid", "gaps": "hold"}


# ------------------------------------------------------------------------------------------
# recorded inputs and re-simulation
# ------------------------------------------------------------------------------------------

class SampledSetpoints:
    """A profile made of recorded setpoints (``position_command`` or ``current_command``
    samples), for recordings that carry no profile description. Duck-types
    :class:`tvc_controller.profiles.Profile` for :func:`tvc_estimator.model.closed_loop.simulate`."""

    def __init__(self, t: np.ndarray, values: np.ndarray, mode: str = "position",
                 dff: Optional[bool] = None):
        from tvc_controller.controller import Mode

        self._t0 = float(t[0])
        self._T = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
        self._v = np.asarray(values, dtype=float)
        self.mode = Mode(mode)
        self.dff = dff
        self.hold_gain = 0.0
        self.spec = {"kind": "sampled", "mode": mode, "samples": int(len(values))}

    @property
    def duration(self) -> float:
        return self._t0 + self._T * (len(self._v) - 1)

    def value(self, t: float) -> float:
        k = int(round((t - self._t0) / self._T))
        return float(self._v[min(max(k, 0), len(self._v) - 1)])

    def setpoint(self, t: float):
        from tvc_controller.controller import Mode, Setpoint

        v = self.value(t)
        if self.mode is Mode.CURRENT:
            return Setpoint(mode=self.mode, current=v, dff_enabled=self.dff)
        return Setpoint(mode=self.mode, position=v, dff_enabled=self.dff)


@dataclass
class RecordedInputs:
    profile: Any
    hammer: List[HammerBlow]
    duration: float
    rig: Dict[str, Any]
    source: str          # "profile" or "sampled"


def hammer_from_signal(t: np.ndarray, fh: np.ndarray) -> List[HammerBlow]:
    """Blows reconstructed from a recorded hammer force (half sines)."""
    on = fh > max(1e-9, 1e-3 * float(np.max(np.abs(fh))) if fh.size else 0.0)
    blows = []
    if not on.any():
        return blows
    T = float(np.median(np.diff(t)))
    edges = np.flatnonzero(np.diff(np.r_[0, on.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2]):
        seg = fh[a:b]
        peak = float(seg.max())
        # samples strictly inside (t0, t0 + D): D ~ (b - a + 1) T; refine from the area
        area = float(seg.sum() * T)
        duration = max(T, math.pi * area / (2 * peak)) if peak > 0 else (b - a + 1) * T
        t0 = float(t[a]) - 0.5 * max(0.0, (b - a + 1) * T - duration)
        blows.append(HammerBlow(t=max(0.0, t0 - 0.5 * T), peak=peak, duration=duration))
    return blows


def recorded_inputs(trace: Trace) -> RecordedInputs:
    """What the recording commanded: profile (or recorded setpoints), blows, rig, duration."""
    from tvc_controller.profiles import InvalidProfile, Profile

    desc = trace.description or {}
    t = np.asarray(trace.t, dtype=float)
    duration = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    rig = dict(desc.get("rig") or {})
    spec = desc.get("profile")
    profile, source = None, "profile"
    if isinstance(spec, Mapping) and spec.get("kind") not in (None, "sampled"):
        try:
            profile = Profile.from_spec(spec)
        except InvalidProfile:
            profile = None
    if profile is None:
        source = "sampled"
        sig = trace.signals
        xc = sig.get("position_command")
        ic = sig.get("current_command")
        mode = (spec or {}).get("mode") if isinstance(spec, Mapping) else None
        if mode is None:
            if xc is not None and np.any(np.abs(xc) > 0):
                mode = "position"
            elif ic is not None and np.any(np.abs(ic) > 0):
                mode = "current"
            else:
                mode = "position"
        values = xc if mode == "position" else ic
        if values is None:
            raise UnusableInput("recording has no profile and no recorded "
                                f"{'position' if mode == 'position' else 'current'}_command")
        profile = SampledSetpoints(t, values, mode)
    hammer = []
    for b in desc.get("hammer") or []:
        try:
            hammer.append(HammerBlow(float(b["t"]), float(b["peak"]),
                                     float(b.get("duration", 2e-3))))
        except (KeyError, TypeError, ValueError):
            hammer = []
            break
    if not hammer and "hammer_force" in trace.signals and not desc.get("hammer"):
        hammer = hammer_from_signal(t, np.asarray(trace.signals["hammer_force"]))
    return RecordedInputs(profile, hammer, duration, rig, source)


def rig_plant(plant, rig: Mapping[str, Any]):
    """The model with the recording's rig overrides (attachment, gravity_spring, ...)."""
    if not rig:
        return plant
    try:
        return plant.with_(**dict(rig))
    except (TypeError, ValueError) as exc:
        raise UnusableInput(f"recording's rig overrides cannot be applied: {exc}") from None


def simulation_plant(plant, rig: Mapping[str, Any], current_offset: Optional[float] = None):
    """The plant as re-simulated: rig overrides, sensor noise off (the expected response),
    the current-sensor dc offset replaced by its estimate (a nuisance)."""
    p = rig_plant(plant, rig)
    changes = dict(current_noise=0.0, load_noise=0.0, position_noise=0.0)
    if current_offset is not None:
        changes["current_offset"] = float(current_offset)
    return p.with_(**changes)


def resimulate(plant, ctrl, trace: Trace, current_offset: Optional[float] = None,
               inputs: Optional[RecordedInputs] = None) -> Trace:
    """The model's closed loop under the recording's inputs, on the recording's time grid."""
    inputs = inputs or recorded_inputs(trace)
    p = simulation_plant(plant, inputs.rig, current_offset)
    T = ctrl.period
    n_rec = len(trace.t)
    sim = simulate(p, ctrl, inputs.profile, (n_rec - 1) * T, hammer=inputs.hammer)
    return sim


def nrmse(measured: np.ndarray, simulated: np.ndarray,
          mask: Optional[np.ndarray] = None) -> float:
    """rms(measured - simulated) / rms(measured - mean(measured)) over ``mask``."""
    m = np.asarray(measured, dtype=float)
    s = np.asarray(simulated, dtype=float)
    n = min(len(m), len(s))
    m, s = m[:n], s[:n]
    sel = np.isfinite(m) & np.isfinite(s)
    if mask is not None:
        sel &= np.asarray(mask[:n], dtype=bool)
    if sel.sum() < 2:
        return math.nan
    den = np.sqrt(np.mean((m[sel] - m[sel].mean()) ** 2))
    if den == 0:
        return math.nan
    return float(np.sqrt(np.mean((m[sel] - s[sel]) ** 2)) / den)


def pooled_nrmse(pairs: Sequence[Tuple[np.ndarray, np.ndarray, np.ndarray]]) -> float:
    """NRMSE over the union of samples of several recordings: (measured, simulated, mask)."""
    num = 0.0
    vals = []
    for m, s, k in pairs:
        n = min(len(m), len(s))
        sel = np.isfinite(m[:n]) & np.isfinite(s[:n]) & k[:n]
        if sel.any():
            vals.append(m[:n][sel])
            num += float(np.sum((m[:n][sel] - s[:n][sel]) ** 2))
    if not vals:
        return math.nan
    allm = np.concatenate(vals)
    den = float(np.sum((allm - allm.mean()) ** 2))
    return math.sqrt(num / den) if den > 0 else math.nan


_MASKS: Dict[Tuple, Tuple[np.ndarray, np.ndarray]] = {}


def block_masks(t: np.ndarray, t0: float, block: float = BLOCK, offset: int = 0
                ) -> Tuple[np.ndarray, np.ndarray]:
    """Contiguous held-in / held-out blocks: block i = [t0 + i block, t0 + (i+1) block);
    even blocks (shifted by ``offset``) held in, odd held out."""
    t = np.asarray(t)
    key = (len(t), float(t[0]) if len(t) else 0.0, float(t[-1]) if len(t) else 0.0,
           float(t0), float(block), int(offset))
    if key in _MASKS:
        return _MASKS[key]
    idx = np.floor((t - t0) / block).astype(int) + int(offset)
    held_out = (idx % 2) == 1
    out = (~held_out, held_out)
    if len(_MASKS) > 256:
        _MASKS.clear()
    _MASKS[key] = out
    return out


# ------------------------------------------------------------------------------------------
# prepared measurements and the subsystem relations
# ------------------------------------------------------------------------------------------

@dataclass
class Prepared:
    """One recording's measured signals, aligned, with what the relations need."""

    name: str
    trace: Trace
    T: float
    t: np.ndarray
    x1: np.ndarray
    v1: np.ndarray
    I: np.ndarray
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
    #: pendulum's dynamics (:func:`smoothed_pendulum_position`) where the pot is noisy, else
    #: the pot itself (None)
    x2_smoothed: Optional[np.ndarray] = None

    @property
    def x2_transmission(self) -> Optional[np.ndarray]:
        return self.x2_smoothed if self.x2_smoothed is not None else self.x2

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def attached(self) -> bool:
        return self.plant.attachment != "detached" and self.plant.rig == "pendulum"


def _finite(a: Optional[np.ndarray]) -> Optional[np.ndarray]:
    if a is None:
        return None
    a = np.asarray(a, dtype=float)
    return a if np.isfinite(a).all() else None


def smooth_velocity(x: np.ndarray, T: float, window: float = 0.004) -> np.ndarray:
    """Velocity from (quantised) position, Savitzky-Golay over ``window``."""
    from scipy.signal import savgol_filter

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
        if need not in sig or _finite(sig[need]) is None:
            raise UnusableInput(f"{name}: signal {need} missing or not finite")
    x1 = np.asarray(sig["actuator_position"], dtype=float)
    v1 = _finite(sig.get("actuator_velocity"))
    measured = v1 is not None
    if v1 is None:
        v1 = smooth_velocity(x1, T)
    inputs = recorded_inputs(trace)
    p = rig_plant(plant, inputs.rig)
    fh = _finite(sig.get("hammer_force"))
    if fh is None:
        fh = np.zeros(len(t))
    return Prepared(name=name, trace=trace, T=T, t=t, x1=x1, v1=v1,
                    I=np.asarray(sig["motor_current"], dtype=float),
                    V=_finite(sig.get("motor_voltage")), Ic=_finite(sig.get("current_command")),
                    x2=_finite(sig.get("pendulum_position")), Ft=_finite(sig.get("load_force")),
                    Fh=fh, inputs=inputs, plant=p, velocity_measured=measured,
                    skip=int(round(SKIP / T)))


@dataclass
class Relation:
    """A subsystem relation's residual on its own time base (s), physical unit."""

    subsystem: str
    signal: str
    t: np.ndarray
    r: np.ndarray
    valid: np.ndarray
    unit: str


def _shift_back(a: np.ndarray, n: int) -> np.ndarray:
    """a delayed by n samples (zeros first), as the simulator's queues do."""
    if n <= 0:
        return a
    out = np.zeros_like(a)
    out[n:] = a[:-n]
    return out


def _shift_forward(a: np.ndarray, n: int) -> np.ndarray:
    """a advanced by n samples (last value held at the end)."""
    if n <= 0:
        return a
    out = np.empty_like(a)
    out[:-n] = a[n:]
    out[-n:] = a[-1]
    return out


def electrics_prediction(pr: Prepared, p, current_offset: float = 0.0) -> np.ndarray:
    """Motor current predicted from the recorded voltage command: clip at the amplifier's
    limit, delay by the actuation delay, first-order electrics with back emf of v1."""
    from scipy.signal import lfilter

    V = np.clip(pr.V, -p.voltage_limit, p.voltage_limit)
    V = _shift_back(V, int(round(p.actuation_delay / pr.T)))
    a = math.exp(-p.R * pr.T / p.L)
    vbar = 0.5 * (pr.v1[:-1] + pr.v1[1:])
    u = (1.0 - a) / p.R * (V[:-1] - p.k_b / p.N * vbar)
    i0 = pr.I[0] - current_offset
    # I[k+1] = a I[k] + u[k]
    y, _ = lfilter([1.0], [1.0, -a], u, zi=[a * i0])
    return np.r_[i0, y]


def electrics(pr: Prepared, p, current_offset: float = 0.0) -> Optional[Relation]:
    if pr.V is None:
        return None
    if p.gear_backlash > 0 and pr.attached:
        from tvc_estimator.diagnosis.fit import gear_motor_model

        pred, _ = gear_motor_model(pr, p, p.gear_backlash, current_offset)
    else:
        pred = electrics_prediction(pr, p, current_offset)
    r = pr.I - current_offset - pred
    valid = np.ones(pr.n, dtype=bool)
    valid[:pr.skip] = False
    return Relation("motor_electrics", "motor_current", pr.t, r, valid, "A")


def true_load_force(pr: Prepared, p) -> np.ndarray:
    """Load-cell force with the model's sensor effects removed (delay, offset)."""
    F = _shift_forward(pr.Ft, int(round(p.sensor_delay / pr.T)))
    return F - p.force_offset


def transmission_prediction(pr: Prepared, p) -> np.ndarray:
    """Load-cell reading predicted from x1 - x2 (play, cubic term, offset, delay)."""
    x2 = pr.x2_transmission
    d = pr.x1 - x2
    half = 0.5 * p.mount_backlash
    if half > 0:
        dz = np.where(d > half, d - half, np.where(d < -half, d + half, 0.0))
    else:
        dz = d
    F = p.spring_rate * dz
    if p.spring_damping:
        dv = pr.v1 - np.gradient(x2, pr.T)
        F = F + p.spring_damping * dv * (dz != 0)
    if p.nonlinear_stiffness:
        F = F + p.nonlinear_stiffness * d ** 3
    F = _shift_back(F, int(round(p.sensor_delay / pr.T)))
    return F + p.force_offset


def transmission(pr: Prepared, p) -> Optional[Relation]:
    if pr.x2 is None or pr.Ft is None or not pr.attached:
        return None
    r = pr.Ft - transmission_prediction(pr, p)
    valid = np.ones(pr.n, dtype=bool)
    valid[:pr.skip + int(round(p.sensor_delay / pr.T))] = False
    return Relation("transmission", "load_force", pr.t, r, valid, "N")


#: The string pot is fused with the pendulum's dynamics only where its noise, seen through
#: the spring, is a material part of the transmission relation's noise (k sigma_pot against
#: the load cell's sigma).
POT_FUSION_MIN = 0.3


def smoothed_pendulum_position(pr: Prepared, p, pot_sigma: float, force_sigma: float
                               ) -> Tuple[np.ndarray, float]:
    """The pendulum position from the string pot fused with the pendulum's own dynamics.

    Why: the transmission relation ``F_t = k (x1 - x2)`` (eq. 1's spring) puts the pot's
    noise, times k, beside the load cell's. A play or a cubic term applied to a noisy
    ``x1 - x2`` then *removes* pot noise where it zeroes the prediction (at rest, inside the
    play) - an errors-in-variables bias that fits micrometres of play to pure noise. The
    pendulum is a large mass driven by the measured load-cell and hammer forces, so its
    position is known far better than the pot says above a few tens of hertz.

    A fixed-interval (Rauch-Tung-Striebel) smoother, steady-state gains, on the pendulum's
    balance ``m2 x2'' = F_t + F_h d2/d1 - b2 x2' - k2 x2`` (the model's own m2, b2, k2 and
    brace; eq. 2's mass), the measured forces as input (their noise, ``force_sigma`` per
    sample, is the process noise) and the pot as the measurement (``pot_sigma``).

    Returns
    -------
    x2 : ndarray
        Smoothed pendulum position at the recording's samples [m].
    sigma : float
        Its steady-state standard deviation [m] (from the smoother's covariance).
    """
    from scipy.linalg import expm, solve_discrete_are, solve_discrete_lyapunov

    T = pr.T
    k_ground = p.k2 + (p.brace_stiffness if p.attachment == "braced" else 0.0)
    Ac = np.array([[0.0, 1.0], [-k_ground / p.m2, -p.b2 / p.m2]])
    Bc = np.array([[0.0], [1.0 / p.m2]])
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = Ac * T, Bc * T
    E = expm(M)
    A, B = E[:2, :2], E[:2, 2]
    # the force enters as the mean of its two end samples (second-order hold accuracy);
    # that mean carries half the white noise's variance
    q = max(0.5 * force_sigma ** 2, 1.0)
    Q = np.outer(B, B) * q + np.diag([1e-30, 1e-24])
    Rm = np.array([[max(pot_sigma, 1e-9) ** 2]])
    C = np.array([[1.0, 0.0]])
    P_prior = solve_discrete_are(A.T, C.T, Q, Rm)
    K = (P_prior @ C.T / (C @ P_prior @ C.T + Rm))[:, 0]
    P_post = P_prior - np.outer(K, C @ P_prior)
    J = P_post @ A.T @ np.linalg.inv(P_prior)
    P_s = solve_discrete_lyapunov(J, P_post - J @ P_prior @ J.T)
    u = pr.Fh * p.d2 / p.d1
    if pr.Ft is not None:
        u = u + pr.Ft - p.force_offset
    u_mid = np.r_[0.5 * (u[:-1] + u[1:]), u[-1]].tolist()
    y = np.asarray(pr.x2, dtype=float).tolist()
    n = len(y)
    a11, a12, a21, a22 = (float(v) for v in A.ravel())
    b1, b2 = float(B[0]), float(B[1])
    k1, k2 = float(K[0]), float(K[1])
    j11, j12, j21, j22 = (float(v) for v in J.ravel())
    f0s, f1s, p0s, p1s = [0.0] * n, [0.0] * n, [0.0] * n, [0.0] * n
    p0, p1 = y[0], 0.0
    for k in range(n):
        p0s[k], p1s[k] = p0, p1
        e = y[k] - p0
        f0, f1 = p0 + k1 * e, p1 + k2 * e
        f0s[k], f1s[k] = f0, f1
        p0 = a11 * f0 + a12 * f1 + b1 * u_mid[k]
        p1 = a21 * f0 + a22 * f1 + b2 * u_mid[k]
    xs = [0.0] * n
    s0, s1 = f0s[-1], f1s[-1]
    xs[-1] = s0
    for k in range(n - 2, -1, -1):
        d0, d1 = s0 - p0s[k + 1], s1 - p1s[k + 1]
        s0, s1 = f0s[k] + j11 * d0 + j12 * d1, f1s[k] + j21 * d0 + j22 * d1
        xs[k] = s0
    xs = np.asarray(xs)
    return xs, float(math.sqrt(max(P_s[0, 0], 0.0)))


@dataclass
class MechanicsTerms:
    """Interval quantities of the actuator force balance (k -> k+1)."""

    t: np.ndarray            # interval midpoints
    v: np.ndarray            # mean velocity
    applied: np.ndarray      # mean(k_t I / N) - b1 v - mean(F_t): every force but friction
    inertia: np.ndarray      # m1 (v[k+1] - v[k]) / T
    stuck: np.ndarray        # both ends below the stick velocity (runs of STICK_RUN+)
    transition: np.ndarray   # one end stuck, the other sliding
    net_smooth: np.ndarray   # applied - inertia, smoothed: what a stuck friction holds


def mechanics_terms(pr: Prepared, p, current_offset: float = 0.0) -> Optional[MechanicsTerms]:
    if pr.Ft is None and pr.attached:
        return None
    kf = p.k_t / p.N
    Fm = kf * (pr.I - current_offset)
    Ft = true_load_force(pr, p) if pr.Ft is not None else np.zeros(pr.n)
    if not pr.attached:
        Ft = np.zeros(pr.n)
    avg = lambda a: 0.5 * (a[:-1] + a[1:])  # noqa: E731
    v = avg(pr.v1)
    # the current relaxes exponentially within a period (L/R ~ 3 periods): its mean over
    # the period weights the end samples (1 - w0, w0) instead of (1/2, 1/2)
    w0 = current_mean_weight(p, pr.T)
    applied = (1.0 - w0) * Fm[:-1] + w0 * Fm[1:] - p.b1 * v - avg(Ft)
    if p.rig == "rigid":
        m = p.m1 + p.load_mass
    else:
        m = p.m1
    inertia = m * np.diff(pr.v1) / pr.T
    # stuck = held at rest (the simulator holds a stuck body at exactly zero speed; a
    # resolver-derived speed is exactly zero while the reading does not change); a body
    # creeping below the stick velocity is sliding
    still = np.abs(pr.v1) <= STILL_SPEED
    stuck = still[:-1] & still[1:]
    transition = still[:-1] ^ still[1:]
    # a stick needs a run of intervals; shorter ones are reversals passing through zero
    stuck = _long_runs(stuck, STICK_RUN)
    smooth = lowpass(applied - inertia, pr.T)
    return MechanicsTerms(avg(pr.t), v, applied, inertia, stuck, transition, smooth)


STICK_RUN = 8          # intervals: shortest stick that counts
STILL_SPEED = 1e-9     # m/s: at rest


def _long_runs(mask: np.ndarray, n: int) -> np.ndarray:
    """Keep only runs of True of length >= n."""
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return m
    edges = np.flatnonzero(np.diff(np.r_[0, m.astype(int), 0]))
    out = np.zeros_like(m)
    for a, b in zip(edges[::2], edges[1::2]):
        if b - a >= n:
            out[a:b] = True
    return out


def _moving_average(a: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average of odd length n (shorter at the ends)."""
    n = max(1, int(n) | 1)
    if len(a) < n:
        return np.full_like(a, np.mean(a))
    c = np.cumsum(np.r_[0.0, a])
    h = n // 2
    idx = np.arange(len(a))
    lo = np.clip(idx - h, 0, len(a))
    hi = np.clip(idx + h + 1, 0, len(a))
    return (c[hi] - c[lo]) / (hi - lo)


def current_mean_weight(p, T: float) -> float:
    """Weight of I[k+1] in the mean current over [t_k, t_k+1] for a first-order response
    ``I(t) = I_inf + (I_k - I_inf) exp(-t R/L)`` through both samples."""
    a = math.exp(-p.R * T / p.L)
    if a <= 0 or a >= 1:
        return 0.5
    beta = (p.L / (p.R * T)) * (1.0 - a)
    return (1.0 - beta) / (1.0 - a)


def friction_prediction(mt: MechanicsTerms, p) -> np.ndarray:
    """Friction force on each interval, positive when it pushes in -x (resists + motion).

    Sliding: viscous asymmetry ``a b1 |v|`` and Coulomb ``F_c (1 + a_c sign v) sign v``.
    Stuck (both ends below the stick velocity): friction holds whatever else is applied, up
    to the break-away force ``F_s (1 + a_c sign)``, exactly as the simulator's element.
    """
    out = np.zeros_like(mt.v)
    if p.friction_asymmetry:
        out += p.friction_asymmetry * p.b1 * np.abs(mt.v)
    fc = p.coulomb_friction
    if fc > 0 or p.static_friction > 0:
        a = p.coulomb_asymmetry
        sgn = np.sign(mt.v)
        slide = fc * (1.0 + a * sgn) * sgn
        fs = p.static_friction if p.static_friction > 0 else fc
        # the friction holds the true net force, estimated by the smoothed measured one
        # (holding the measured one would "explain" its noise)
        net = mt.net_smooth
        lim = fs * (1.0 + a * np.sign(net))
        held = np.clip(net, -lim, lim)
        out = np.where(mt.stuck, held, out + slide)
    return out


def held_mask(mt: MechanicsTerms, p) -> np.ndarray:
    """Stuck intervals on which the friction holds the net force (below break-away)."""
    if not (p.coulomb_friction > 0 or p.static_friction > 0):
        return np.zeros(len(mt.v), dtype=bool)
    fs = p.static_friction if p.static_friction > 0 else p.coulomb_friction
    lim = fs * (1.0 + p.coulomb_asymmetry * np.sign(mt.net_smooth))
    return mt.stuck & (np.abs(mt.net_smooth) <= lim)


def stand_in_noise(pr: "Prepared", n: int) -> np.ndarray:
    """Seeded white noise whose low-passed level is the mechanics relation's noise.

    While the actuator sticks, the friction holds the (unknown) true net force, so a model
    with friction predicts the measured net force up to its noise; the residual there is
    replaced by this stand-in, so that the comparison with a model without friction is not
    biased by "explaining" the noise of the stuck samples."""
    sig = getattr(pr, "mech_noise", 0.0)
    nu = getattr(pr, "_nu", None)
    if nu is None or len(nu) != n:
        import zlib

        rng = np.random.default_rng(zlib.crc32(pr.name.encode()) + 7)
        nu = rng.standard_normal(n)
        pr._nu = nu
    f = lowpass_noise_factor(pr.T, 1.0)
    return nu * (sig / math.sqrt(f))


def mechanics(pr: Prepared, p, current_offset: float = 0.0,
              gear_width: Optional[float] = None) -> Optional[Relation]:
    mt = mechanics_terms(pr, p, current_offset)
    if mt is None:
        return None
    r = mt.applied - mt.inertia - friction_prediction(mt, p)
    held = held_mask(mt, p)
    if held.any():
        r = np.where(held, stand_in_noise(pr, len(r)), r)
    valid = ~mt.transition
    # the zero-phase low-pass rings at both ends of a record: neither end is compared
    valid[:pr.skip] = False
    if pr.skip:
        valid[-pr.skip:] = False
    width = p.gear_backlash if gear_width is None else gear_width
    if width > 0:
        from tvc_estimator.diagnosis.fit import gear_backlash_residual

        r = gear_backlash_residual(pr, p, mt, r, width, current_offset)
    r = lowpass(np.where(valid, r, 0.0), pr.T)
    return Relation("actuator_mechanics", "motor_current", mt.t, r, valid, "N")


#: The actuator force balance is compared below this frequency: above it lie the current
#: sensor's noise and gear-mesh rattle, which no candidate models.
MECHANICS_BAND = 150.0


_SOS: Dict[Tuple[float, float], np.ndarray] = {}


def _lowpass_sos(T: float, band: float):
    from scipy.signal import butter

    key = (T, band)
    if key not in _SOS:
        _SOS[key] = butter(4, band, fs=1.0 / T, output="sos")
    return _SOS[key]


def lowpass(a: np.ndarray, T: float, band: Optional[float] = None) -> np.ndarray:
    """Zero-phase low-pass (Butterworth, 4th order, forward-backward), default at
    MECHANICS_BAND."""
    from scipy.signal import sosfiltfilt

    if len(a) < 64:
        return a
    return sosfiltfilt(_lowpass_sos(T, MECHANICS_BAND if band is None else band), a)


_LP_FACTOR: Dict[Tuple[float, float], float] = {}


def lowpass_noise_factor(T: float, w0: float = 0.5) -> float:
    """Variance of white noise after the two-sample mean (weights 1 - w0, w0) and the
    low-pass, relative to the white noise's."""
    key = (T, round(w0, 6))
    if key not in _LP_FACTOR:
        rng = np.random.default_rng(0)
        w = rng.standard_normal(200001)
        m = (1.0 - w0) * w[:-1] + w0 * w[1:]
        _LP_FACTOR[key] = float(np.var(lowpass(m, T)[1000:-1000]))
    return _LP_FACTOR[key]


def pendulum_terms(pr: Prepared, p) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray,
                                                      np.ndarray, np.ndarray]]:
    """(t, r0, a2, x2, f_net) of the pendulum balance at samples 1..n-2: ``r0 = f_net -
    m2 a2`` without the mode, ``f_net`` the forces on the pendulum (eq. 2's balance)."""
    if pr.x2 is None:
        return None
    T = pr.T
    x2 = pr.x2
    a2 = (x2[2:] - 2 * x2[1:-1] + x2[:-2]) / T**2
    v2 = (x2[2:] - x2[:-2]) / (2 * T)
    # Numerov: x[k+1] - 2 x[k] + x[k-1] = T^2/12 (a[k-1] + 10 a[k] + a[k+1]), exact to
    # fourth order (the 1/6, 2/3, 1/6 kernel of piecewise-linear forces errs by (wT)^2/12)
    K = lambda a: (a[:-2] + 10.0 * a[1:-1] + a[2:]) / 12.0  # noqa: E731
    Fd = pr.Fh * p.d2 / p.d1
    Ft = true_load_force(pr, p) if (pr.Ft is not None and pr.attached) else np.zeros(pr.n)
    k_ground = p.k2 + (p.brace_stiffness if p.attachment == "braced" else 0.0)
    rhs = K(Ft + Fd) - p.b2 * v2 - k_ground * K(x2)
    r0 = rhs - p.m2 * a2
    return pr.t[1:-1], r0, a2, x2[1:-1], rhs


def mode_force_filter(f_net: np.ndarray, T: float, f_hz: float, zeta: float, ratio: float
                      ) -> np.ndarray:
    """``m2 x2''`` of a pendulum with a structural mode, from the net force on it.

    The mode (modal mass ``ratio m2`` on a spring-damper tuned to ``f_hz``, ``zeta``, as the
    plant's :mod:`~tvc_plant_sim.structure` builds it) makes ``f_net = m2 a2 (1 + ratio
    (G - 1))``, ``G = (2 z w s + w^2) / (s^2 + 2 z w s + w^2)``; so ``m2 a2 = H f_net`` with
    ``H = (s^2 + 2 z w s + w^2) / ((1 - ratio) s^2 + 2 z w s + w^2)`` (Tustin, prewarped).

    The mode acts on the force side on purpose: a filter applied to the pot's second
    difference could cancel the pot's own noise (errors in variables) and fit a mode to it.
    """
    from scipy.signal import lfilter

    num, den = _mode_force_coefficients(T, f_hz, zeta, ratio)
    return lfilter(num, den, f_net)


def pendulum(pr: Prepared, p) -> Optional[Relation]:
    terms = pendulum_terms(pr, p)
    if terms is None:
        return None
    t, r0, a2, _, f_net = terms
    r = r0
    if p.mode_frequency > 0:
        r = mode_force_filter(f_net, pr.T, p.mode_frequency, p.mode_damping,
                              p.mode_mass_ratio) - p.m2 * a2
    valid = np.ones(len(t), dtype=bool)
    # the zero-phase low-pass rings at both ends of a record: neither end is compared
    valid[:pr.skip] = False
    if pr.skip:
        valid[-pr.skip:] = False
    r = lowpass(r, pr.T, PENDULUM_BAND)
    return Relation("pendulum", "pendulum_position", t, r, valid, "N")


#: The pendulum balance (second differences of x2) is compared below this frequency, where
#: its discretisation is exact to better than 1 %.
PENDULUM_BAND = 200.0


def _mode_force_coefficients(T: float, f_hz: float, zeta: float, ratio: float
                             ) -> Tuple[List[float], List[float]]:
    w = 2 * math.pi * f_hz
    fs = 1.0 / T
    wp = 2 * fs * math.tan(w / (2 * fs)) if w / (2 * fs) < 1.5 else w
    K = 2.0 * fs
    num = [K * K + 2 * zeta * wp * K + wp * wp, 2 * wp * wp - 2 * K * K,
           K * K - 2 * zeta * wp * K + wp * wp]
    m = 1.0 - ratio
    den = [m * K * K + 2 * zeta * wp * K + wp * wp, 2 * wp * wp - 2 * m * K * K,
           m * K * K - 2 * zeta * wp * K + wp * wp]
    return num, den


_NOISE_GRID: Dict[float, Tuple[np.ndarray, np.ndarray]] = {}


def pendulum_noise_variance(p, T: float, load_sigma: float, pot_sigma: float,
                            mode: Optional[Tuple[float, float, float]] = None) -> float:
    """Expected variance per sample of the low-passed pendulum relation when the model is
    right, for white load-cell and pot noise, with the model's mode (if any) in place.

    Each noise reaches the residual through a linear filter (Numerov kernel, second and
    central differences, the mode's ``H`` of :func:`mode_force_filter`, the zero-phase
    low-pass), so its variance is ``sigma^2`` times the mean of ``|filter|^2`` over
    frequency. A mode changes the filter, hence the noise the residual carries: the fit and
    the held-out test subtract this expected noise energy, so that a mode is never fitted
    to how it shapes the noise (:meth:`fit.Context.noise_correction`). ``mode`` = (f_hz,
    zeta, ratio) replaces the model's mode (f_hz 0: none).
    """
    from scipy.signal import sosfreqz

    if T not in _NOISE_GRID:
        w, hl = sosfreqz(_lowpass_sos(T, PENDULUM_BAND), worN=4096)
        keep = np.abs(hl) ** 4 > 1e-12          # forward-backward: |L|^2 twice
        w = w[keep]
        _NOISE_GRID[T] = {"l2": np.abs(hl[keep]) ** 4, "e1": np.exp(-1j * w),
                          "e2": np.exp(-2j * w), "kn": (10.0 + 2.0 * np.cos(w)) / 12.0,
                          "d2": (2.0 * np.cos(w) - 2.0) / T ** 2, "d1": 1j * np.sin(w) / T,
                          "n": len(keep)}
    g = _NOISE_GRID[T]
    if mode is None:
        mode = (p.mode_frequency, p.mode_damping, p.mode_mass_ratio)
    if mode[0] > 0:
        num, den = _mode_force_coefficients(T, *mode)
        H = ((num[0] + num[1] * g["e1"] + num[2] * g["e2"])
             / (den[0] + den[1] * g["e1"] + den[2] * g["e2"]))
    else:
        H = 1.0
    k_ground = p.k2 + (p.brace_stiffness if p.attachment == "braced" else 0.0)
    load = np.abs(H * g["kn"]) ** 2
    pot = np.abs(H * (p.b2 * g["d1"] + k_ground * g["kn"]) + p.m2 * g["d2"]) ** 2
    l2 = g["l2"]
    # the mean over the full grid (the band the low-pass removes contributes nothing)
    return float(np.sum(l2 * (load_sigma ** 2 * load + pot_sigma ** 2 * pot)) / g["n"])


def controller_prediction(pr: Prepared, ctrl) -> Optional[np.ndarray]:
    """The controller model re-run on the recorded sensors and setpoints: current command."""
    from tvc_controller.controller import Controller, ControllerInputs

    if pr.Ic is None:
        return None
    c = Controller(ctrl)
    prof = pr.inputs.profile
    Ft = pr.Ft if pr.Ft is not None else np.zeros(pr.n)
    x2 = pr.x2 if pr.x2 is not None else np.full(pr.n, np.nan)
    out = np.empty(pr.n)
    x1, I, t = pr.x1, pr.I, pr.t
    for k in range(pr.n):
        o = c.step(ControllerInputs(float(x1[k]), float(I[k]), float(Ft[k]), float(x2[k])),
                   prof.setpoint(float(t[k])))
        out[k] = o.current_command
    return out


def controller_relation(pr: Prepared, ctrl, pred: Optional[np.ndarray] = None
                        ) -> Optional[Relation]:
    if pr.Ic is None:
        return None
    if pred is None:
        pred = controller_prediction(pr, ctrl)
    r = pr.Ic - pred
    valid = np.ones(pr.n, dtype=bool)
    valid[:pr.skip] = False
    return Relation("controller", "current_command", pr.t, r, valid, "A")


# ------------------------------------------------------------------------------------------
# noise levels: what a relation's residual is when the model is right
# ------------------------------------------------------------------------------------------

@dataclass
class NoiseLevels:
    """White sensor noise (rms) estimated from the data, and each relation's expected
    residual variance when the model is right."""

    current: float
    load: float
    pendulum_position: float
    variance: Dict[str, float] = field(default_factory=dict)


def _diff_sigma(a: np.ndarray) -> float:
    """rms of white noise on a smooth signal, from first differences (robust: MAD)."""
    d = np.diff(np.asarray(a, dtype=float))
    if d.size < 10:
        return 0.0
    mad = np.median(np.abs(d - np.median(d))) * 1.4826
    return float(mad / math.sqrt(2.0))


def _diff4_sigma(a: np.ndarray) -> float:
    """rms of white noise from fourth differences (var 70 sigma^2): blind to smooth motion
    and to all but the highest-frequency oscillation."""
    d = np.diff(np.asarray(a, dtype=float), 4)
    if d.size < 10:
        return 0.0
    mad = np.median(np.abs(d - np.median(d))) * 1.4826
    return float(mad / math.sqrt(70.0))


def _diff2_sigma(a: np.ndarray) -> float:
    """rms of white noise from second differences (less sensitive to slopes): var/6."""
    d = np.diff(np.asarray(a, dtype=float), 2)
    if d.size < 10:
        return 0.0
    mad = np.median(np.abs(d - np.median(d))) * 1.4826
    return float(mad / math.sqrt(6.0))


def noise_levels(preps: Sequence[Prepared], plant) -> NoiseLevels:
    """Sensor noise from second differences of the raw signals (median over recordings)."""
    cur = [_diff2_sigma(pr.I) for pr in preps]
    load = [_diff2_sigma(pr.Ft) for pr in preps if pr.Ft is not None]
    pot = [_diff4_sigma(pr.x2) for pr in preps if pr.x2 is not None]
    sI = float(np.median(cur)) if cur else 0.0
    sF = float(np.median(load)) if load else 0.0
    sx = float(np.median(pot)) if pot else 0.0
    p = plant
    kf = p.k_t / p.N
    q = p.screw_lead / (1 << int(p.resolver_bits)) if p.resolver_bits else 0.0
    # quantisation of x1 (resolver) reaches the transmission relation through k
    sq2 = (p.spring_rate * q) ** 2 / 12.0
    var = {
        "motor_electrics": sI ** 2,
        "actuator_mechanics": 0.5 * (kf ** 2 * sI ** 2 + sF ** 2),
        "transmission": sF ** 2 + sq2 + (p.spring_rate * sx) ** 2,
        "pendulum": pendulum_noise_variance(p, preps[0].T, sF, sx, (0.0, 0.0, 0.0))
        if preps else 0.0,
        "controller": 0.0,
    }
    return NoiseLevels(sI, sF, sx, var)


# ------------------------------------------------------------------------------------------
# diagnostics: whiteness, cross-correlation, spectra, bands, regimes
# ------------------------------------------------------------------------------------------

def autocorrelation(r: np.ndarray, max_lag: int) -> np.ndarray:
    r = np.asarray(r, dtype=float) - np.mean(r)
    n = len(r)
    if n < 2 or not np.any(r):
        return np.zeros(max_lag + 1)
    f = np.fft.rfft(r, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:max_lag + 1]
    return ac / ac[0]


def whiteness(r: np.ndarray, first_lag: int = 3, max_lag: int = 50) -> Dict[str, float]:
    """Ljung-Box test on lags ``first_lag..max_lag`` (lags below are the relation's own
    averaging kernel), and the integrated autocorrelation time (samples)."""
    from scipy.stats import chi2

    r = np.asarray(r, dtype=float)
    n = len(r)
    ac = autocorrelation(r, max_lag)
    lags = np.arange(first_lag, max_lag + 1)
    q = float(n * (n + 2) * np.sum(ac[lags] ** 2 / (n - lags))) if n > max_lag else 0.0
    dof = len(lags)
    tau = integrated_time(r)
    return {"ljung_box_q": q, "dof": dof, "p_value": float(chi2.sf(q, dof)),
            "integrated_time": tau, "white": bool(chi2.sf(q, dof) > 1e-3)}


def integrated_time(r: np.ndarray, max_lag: int = 2000) -> float:
    """1 + 2 sum of autocorrelations up to the first negative one (Geyer-style cut)."""
    n = len(r)
    if n < 10:
        return 1.0
    ac = autocorrelation(r, min(max_lag, n // 4))
    s = 0.0
    for k in range(1, len(ac)):
        if ac[k] <= 0:
            break
        s += ac[k]
    return float(1.0 + 2.0 * s)


def cross_correlation(r: np.ndarray, u: np.ndarray, T: float, max_lag_s: float = 0.05
                      ) -> Dict[str, float]:
    """Largest normalised cross-correlation of the residual with an input, and its lag (s);
    a residual a model explains should not correlate with the inputs."""
    r = np.asarray(r, dtype=float) - np.mean(r)
    u = np.asarray(u, dtype=float) - np.mean(u)
    n = min(len(r), len(u))
    r, u = r[:n], u[:n]
    den = math.sqrt(float(np.sum(r * r)) * float(np.sum(u * u)))
    if den == 0:
        return {"max_abs": 0.0, "lag_s": 0.0, "bound_95": 1.96 / math.sqrt(max(n, 1))}
    L = int(round(max_lag_s / T))
    f = np.fft.rfft(r, 2 * n) * np.conj(np.fft.rfft(u, 2 * n))
    cc = np.fft.irfft(f)
    cc = np.r_[cc[-L:], cc[:L + 1]] / den
    k = int(np.argmax(np.abs(cc)))
    return {"max_abs": float(abs(cc[k])), "lag_s": float((k - L) * T),
            "bound_95": 1.96 / math.sqrt(n)}


def spectrum(r: np.ndarray, T: float, nperseg: int = 1024) -> Tuple[np.ndarray, np.ndarray]:
    """Welch power spectral density of a residual (one-sided, unit^2/Hz)."""
    from scipy.signal import welch

    nperseg = min(nperseg, len(r))
    return welch(np.asarray(r, dtype=float), fs=1.0 / T, nperseg=nperseg)


def octave_bands(fs: float) -> List[Tuple[float, float]]:
    bands = [(0.0, 1.0)]
    lo = 1.0
    while lo < fs / 2:
        bands.append((lo, min(2 * lo, fs / 2)))
        lo *= 2
    return bands


def dominant_band(r: np.ndarray, T: float, noise_var: float) -> Optional[List[float]]:
    """The octave band with most of the window's excess energy (None when broadband)."""
    n = len(r)
    if n < 8:
        return None
    x = np.asarray(r, dtype=float)
    X = np.fft.rfft(x * np.hanning(n))
    f = np.fft.rfftfreq(n, T)
    P = np.abs(X) ** 2
    P = P / max(np.sum(np.hanning(n) ** 2), 1e-30)      # periodogram ~ energy per bin
    white = noise_var          # expected per-bin level for white noise of variance noise_var
    excess = np.clip(P - white, 0.0, None)
    tot = excess.sum()
    if tot <= 0:
        return None
    bands = octave_bands(1.0 / T)
    res = 1.0 / (n * T)
    best, share = None, 0.0
    for lo, hi in bands:
        sel = (f >= lo - 0.5 * res) & (f < hi + 0.5 * res) if hi - lo < res else (f >= lo) & (f < hi)
        s = excess[sel].sum() / tot
        if s > share:
            best, share = [float(lo), float(hi)], s
    # a window resolves frequencies only down to 1/(n T): merge the bands below that
    if best is not None and best[1] <= res:
        best = [0.0, float(res)]
    return best if share >= 0.4 else None


def classify_regime(pr: Prepared, ctrl, i0: int, i1: int) -> str:
    """Regime of samples [i0, i1) of a recording, from the measured signals."""
    t = pr.t
    for b in pr.inputs.hammer:
        if b.t - 0.01 <= t[i1 - 1] and t[i0] <= b.t + b.duration + 0.4:
            return "free_ring_down"
    if getattr(pr.inputs.profile, "mode", None) is not None and \
            str(getattr(pr.inputs.profile.mode, "value", pr.inputs.profile.mode)) == "off":
        return "free_ring_down"
    if pr.Ic is not None and np.max(np.abs(pr.Ic[i0:i1])) >= 0.97 * ctrl.current_limit:
        return "near_limits"
    if pr.V is not None and np.max(np.abs(pr.V[i0:i1])) >= 0.97 * min(
            ctrl.voltage_limit, pr.plant.voltage_limit):
        return "near_limits"
    if np.max(np.abs(pr.x1[i0:i1])) >= 0.9 * ctrl.stroke_limit:
        return "near_limits"
    v = pr.v1[i0:i1]
    vmax = float(np.max(np.abs(v)))
    if vmax < 1e-4 or np.ptp(pr.x1[i0:i1]) < REST_EXCURSION:
        return "rest"
    thr = 0.05 * vmax
    s = np.sign(v[np.abs(v) > thr])
    if s.size and np.any(s != s[0]):
        return "velocity_reversal"
    mean = float(np.mean(np.abs(v)))
    if np.std(v) < 0.25 * mean:
        return "steady_velocity"
    if np.ptp(pr.x1[i0:i1]) < 0.5e-3:
        return "small_amplitude"
    return "large_amplitude"


@dataclass
class Located:
    bag: str
    subsystem: str
    signal: str
    t_start: float
    t_end: float
    band_hz: Optional[List[float]]
    regime: str
    score: float
    significance: float = 0.0
    excess_ratio: float = 0.0

    def contract(self) -> Dict[str, Any]:
        return {"bag": self.bag, "subsystem": self.subsystem, "signal": self.signal,
                "t_start": round(self.t_start, 6), "t_end": round(self.t_end, 6),
                "band_hz": None if self.band_hz is None else [round(float(b), 6)
                                                              for b in self.band_hz],
                "regime": self.regime,
                "score": round(float(self.score), 4)}


@dataclass
class RelationSummary:
    bag: str
    subsystem: str
    n: int
    noise_var: float
    mean_square: float
    excess_ratio: float          # mean_square / noise_var - 1
    significance: float          # z of the excess energy
    whiteness: Dict[str, float]
    windows: List[Located]


def window_scan(pr: Prepared, rel: Relation, noise_var: float, ctrl,
                window: float = WINDOW, z_min: float = 6.0, excess_min: float = 0.05
                ) -> RelationSummary:
    """Excess residual energy of a relation per window; located windows and the summary."""
    r = np.where(rel.valid, rel.r, 0.0)
    ok = rel.valid
    n_ok = int(ok.sum())
    ms = float(np.sum(r * r) / max(n_ok, 1))
    # small floor: a relation that is exact (controller) must not divide by zero
    floor = max(noise_var, 1e-12 * max(ms, 1e-30), 1e-24)
    # residual noise of the averaged relations is correlated over ~2 samples
    c = 2.0
    z_all = (ms / floor - 1.0) * math.sqrt(n_ok / (2.0 * c)) if n_ok else 0.0
    nw = max(1, int(round(window / pr.T)))
    edges = list(range(0, len(r), nw))
    wins = []
    excess_total = 0.0
    rows = []
    for a in edges:
        b = min(len(r), a + nw)
        m = ok[a:b]
        k = int(m.sum())
        if k < nw // 4:
            continue
        e = float(np.sum(r[a:b][m] ** 2))
        ex = e - k * floor
        z = ex / (floor * math.sqrt(2.0 * c * k))
        rows.append((a, b, k, e, ex, z))
        if ex > 0:
            excess_total += ex
    for a, b, k, e, ex, z in rows:
        if z >= z_min and ex >= excess_min * k * floor and excess_total > 0:
            regime = _window_regime(pr, rel, r, ok, floor, ctrl, a, b)
            band = dominant_band(r[a:b], pr.T, floor)
            wins.append(Located(pr.name, rel.subsystem, rel.signal, float(rel.t[a]),
                                float(rel.t[b - 1] + pr.T), band, regime, ex / excess_total,
                                z, ex / (k * floor)))
    wh = whiteness(r[ok]) if n_ok > 60 else {"white": True}
    return RelationSummary(pr.name, rel.subsystem, n_ok, floor, ms, ms / floor - 1.0, z_all,
                           wh, wins)


def _window_regime(pr: Prepared, rel: Relation, r: np.ndarray, ok: np.ndarray, floor: float,
                   ctrl, a: int, b: int) -> str:
    """A window's regime; a long window takes the regime of the sub-windows holding most
    of its excess energy."""
    n0 = max(1, int(round(WINDOW / pr.T)))
    if b - a <= 2 * n0:
        i0 = int(np.searchsorted(pr.t, rel.t[a]))
        i1 = max(i0 + 1, int(np.searchsorted(pr.t, rel.t[b - 1])) + 1)
        return classify_regime(pr, ctrl, i0, min(i1, pr.n))
    weight: Dict[str, float] = {}
    for c in range(a, b, n0):
        d = min(b, c + n0)
        m = ok[c:d]
        ex = float(np.sum(r[c:d][m] ** 2)) - int(m.sum()) * floor
        if ex <= 0:
            continue
        i0 = int(np.searchsorted(pr.t, rel.t[c]))
        i1 = max(i0 + 1, int(np.searchsorted(pr.t, rel.t[d - 1])) + 1)
        reg = classify_regime(pr, ctrl, i0, min(i1, pr.n))
        weight[reg] = weight.get(reg, 0.0) + ex
    if not weight:
        return classify_regime(pr, ctrl, 0, pr.n)
    return max(weight, key=weight.get)


def merge_windows(wins: List[Located], T: float) -> List[Located]:
    """Adjacent located windows of one relation with the same regime become one entry."""
    out: List[Located] = []
    for w in sorted(wins, key=lambda w: (w.bag, w.subsystem, w.t_start)):
        last = out[-1] if out else None
        if (last is not None and last.bag == w.bag and last.subsystem == w.subsystem
                and last.regime == w.regime and w.t_start - last.t_end <= 2 * T):
            last.t_end = w.t_end
            last.score += w.score
            last.significance = max(last.significance, w.significance)
            if last.band_hz != w.band_hz:
                if last.band_hz is None or w.band_hz is None:
                    last.band_hz = last.band_hz or w.band_hz
                else:
                    last.band_hz = [min(last.band_hz[0], w.band_hz[0]),
                                    max(last.band_hz[1], w.band_hz[1])]
        else:
            out.append(Located(**w.__dict__))
    return out


# ------------------------------------------------------------------------------------------
# physical diagnostics: ring-down frequency vs amplitude, restoring-force data
# ------------------------------------------------------------------------------------------

def frequency_response(t: np.ndarray, u: np.ndarray, y: np.ndarray, f_lo: float, f_hi: float,
                       points: int = 16, segment_s: float = 0.5) -> Dict[str, List[float]]:
    """Empirical frequency response ``y / u`` of a swept-sine run (H1 = P_uy / P_uu, Welch
    segments of ``segment_s``), magnitude in dB and phase in degrees at ``points``
    log-spaced frequencies inside the sweep's band, with the coherence."""
    from scipy.signal import csd, welch

    T = float(np.median(np.diff(t)))
    n = max(64, int(round(segment_s / T)))
    u = np.asarray(u, float) - np.mean(u)
    y = np.asarray(y, float) - np.mean(y)
    f, Puu = welch(u, fs=1.0 / T, nperseg=n)
    _, Pyy = welch(y, fs=1.0 / T, nperseg=n)
    _, Puy = csd(u, y, fs=1.0 / T, nperseg=n)
    out = {"frequency_hz": [], "magnitude_db": [], "phase_deg": [], "coherence": []}
    for fq in np.exp(np.linspace(math.log(f_lo), math.log(f_hi), points)):
        k = int(np.argmin(np.abs(f - fq)))
        if Puu[k] <= 0:
            continue
        H = Puy[k] / Puu[k]
        out["frequency_hz"].append(float(f[k]))
        out["magnitude_db"].append(float(20 * math.log10(max(abs(H), 1e-300))))
        out["phase_deg"].append(float(math.degrees(math.atan2(H.imag, H.real))))
        out["coherence"].append(float(abs(Puy[k]) ** 2 / (Puu[k] * Pyy[k]))
                                if Pyy[k] > 0 else 0.0)
    return out


def ring_down_frequency(pr: Prepared, signal: Optional[np.ndarray] = None,
                        after: float = 0.005, span: float = 0.35) -> List[Dict[str, float]]:
    """Frequency of the load-force oscillation after each hammer blow, by half cycles, with
    the half cycle's amplitude: backlash lowers the frequency at small amplitude (Fig. 9)."""
    F = pr.Ft if signal is None else signal
    if F is None or not pr.inputs.hammer:
        return []
    from scipy.signal import butter, sosfiltfilt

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
        out["drive_minus_load_N"] = (p.k_t / p.N * pr.I - pr.Ft)[::step].tolist()
    return out
