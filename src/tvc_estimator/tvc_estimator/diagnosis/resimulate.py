"""Re-simulation under the recorded inputs, NRMSE, and the held-out blocks.

**Output residuals**: the model runs the whole closed loop (plant + controller) under the
recording's inputs - its profile (or, when it has none, its recorded setpoints as
:class:`SampledSetpoints`), hammer blows and rig configuration (:func:`recorded_inputs`) -
and each measured signal is compared with its simulated twin (:func:`resimulate`). NRMSE
before/after is computed on these, over the held-out blocks (:func:`block_masks`:
contiguous, alternating, never interleaved samples).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
from scipy.interpolate import CubicSpline

from tvc_common.errors import UnusableInput
from tvc_common.trace import HammerBlow, Trace
from tvc_controller.controller import Mode, Setpoint
from tvc_controller.profiles import InvalidProfile, Profile
from tvc_estimator.model.closed_loop import simulate

#: Signals whose output residual (closed-loop re-simulation) is scored, in the signal table.
OUTPUT_SIGNALS = ("actuator_position", "pendulum_position", "motor_current", "load_force",
                  "current_command", "motor_voltage")
BLOCK = 0.5           # s, held-out block length (contiguous)


# ------------------------------------------------------------------------------------------
# recorded inputs and re-simulation
# ------------------------------------------------------------------------------------------


#: A change between two recorded setpoints this many times larger than both its neighbours'
#: (and than the command's resolution) is a step, not a sampled smooth command.
JUMP_RATIO = 8.0


def command_jumps(v: np.ndarray) -> np.ndarray:
    """Indices ``k`` where a recorded command steps between samples ``k-1`` and ``k``:
    the change is ``JUMP_RATIO`` times its neighbours' (a smooth command sampled changes
    little from one interval to the next; a step does all its change in one)."""
    v = np.asarray(v, dtype=float)
    if v.size < 3:
        return np.zeros(0, dtype=int)
    d = np.abs(np.diff(v))
    nb = np.maximum(np.r_[0.0, d[:-1]], np.r_[d[1:], 0.0])
    floor = 1e-9 * max(float(np.max(np.abs(v))), 1e-30)
    moving = d[d > floor]
    if moving.size >= 10:
        # a quantised slow command moves one resolution step between still samples
        floor = max(floor, JUMP_RATIO * float(np.min(moving)))
    return np.flatnonzero((d > JUMP_RATIO * nb) & (d > floor)) + 1


def command_kinks(v: np.ndarray) -> np.ndarray:
    """Indices ``k`` where a recorded command turns a corner (a triangle's reversal): its
    second difference ``JUMP_RATIO`` times its neighbours' (a sampled smooth command's
    curvature changes little from one sample to the next)."""
    v = np.asarray(v, dtype=float)
    if v.size < 5:
        return np.zeros(0, dtype=int)
    d2 = np.abs(np.diff(v, 2))
    nb = np.maximum(np.r_[0.0, d2[:-1]], np.r_[d2[1:], 0.0])
    floor = 1e-9 * max(float(np.max(np.abs(np.diff(v)))), 1e-30)
    return np.flatnonzero((d2 > JUMP_RATIO * nb) & (d2 > floor)) + 1


def _piecewise_cubic(v: np.ndarray, jumps: np.ndarray) -> np.ndarray:
    """Per interval k -> k+1 of unit length, the cubic ``((c0 a + c1) a + c2) a + c3``: a
    (not-a-knot) spline through each run of samples between steps and corners
    (:func:`command_kinks`: a spline through a triangle's corner would ring), a hold across
    each step, linear on runs too short for a spline."""
    n = len(v)
    coef = np.zeros((4, max(n - 1, 0)))
    if n < 2:
        return coef
    coef[3] = v[:-1]
    pieces = []                        # (first, last) sample of each smooth run
    start = 0
    for j in sorted({int(k) for k in jumps} | {n}):
        kinks = [int(k) for k in command_kinks(v[start:j])]
        bounds = [start] + [start + k for k in kinks] + [j - 1]
        pieces += [(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
        start = j
    for a, b in pieces:
        seg = v[a:b + 1]
        if len(seg) >= 4:
            coef[:, a:b] = CubicSpline(np.arange(len(seg), dtype=float), seg).c
        else:
            coef[2, a:b] = np.diff(seg)
    return coef      # intervals across a step keep c0..c2 = 0: held


class SampledSetpoints:
    """A profile made of recorded setpoints (``position_command`` or ``current_command``
    samples), for recordings that carry no profile description. Duck-types
    :class:`tvc_controller.profiles.Profile` for
    :func:`tvc_estimator.model.closed_loop.simulate`."""

    def __init__(self, t: np.ndarray, values: np.ndarray, mode: str = "position",
                 dff: Optional[bool] = None):
        self._t0 = float(t[0])
        self._T = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
        self._v = np.asarray(values, dtype=float)
        self.mode = Mode(mode)
        self.dff = dff
        self.hold_gain = 0.0
        self.spec = {"kind": "sampled", "mode": mode, "samples": int(len(values))}
        #: sample indices k where the command jumps between samples k-1 and k (a step):
        #: held, not interpolated, there
        self.jumps = command_jumps(self._v)
        self._coef = _piecewise_cubic(self._v, self.jumps)

    @property
    def duration(self) -> float:
        """The time of the last recorded setpoint [s]."""
        return self._t0 + self._T * (len(self._v) - 1)

    def value(self, t: float) -> float:
        """The recorded setpoint at time ``t`` [s]: between recorded samples a cubic spline
        through them (a loop faster than the logger saw the command between them; a linear
        one would give the derivative on the error a staircase), held across a step
        (:func:`command_jumps`); at a sample time it is that sample; held beyond the ends
        (m or A, by mode)."""
        u = (t - self._t0) / self._T
        k = int(math.floor(u + 1e-9))
        if k < 0:
            return float(self._v[0])
        if k >= len(self._v) - 1:
            return float(self._v[-1])
        a = u - k
        if a < 1e-9:
            return float(self._v[k])
        c = self._coef[:, k]
        return float(((c[0] * a + c[1]) * a + c[2]) * a + c[3])

    def values(self, t: np.ndarray) -> np.ndarray:
        """:meth:`value` at every time of ``t`` [s], the same arithmetic vectorised (what the
        compiled closed loop evaluates ahead, :mod:`~tvc_estimator.model.closed_loop_compiled`)."""
        t = np.asarray(t, dtype=float)
        n = len(self._v)
        u = (t - self._t0) / self._T
        k = np.floor(u + 1e-9).astype(np.int64)
        out = np.empty(t.shape)
        low = k < 0
        high = ~low & (k >= n - 1)
        out[low] = self._v[0]
        out[high] = self._v[-1]
        inner = ~(low | high)
        ki = k[inner]
        a = u[inner] - ki
        c = self._coef[:, ki] if n > 1 else np.zeros((4, 0))
        v = ((c[0] * a + c[1]) * a + c[2]) * a + c[3]
        at_sample = a < 1e-9
        v[at_sample] = self._v[ki[at_sample]]
        out[inner] = v
        return out

    def setpoint(self, t: float):
        """The controller's setpoint at time ``t`` [s]: the recorded value as a position or
        current command."""
        v = self.value(t)
        if self.mode is Mode.CURRENT:
            return Setpoint(mode=self.mode, current=v, dff_enabled=self.dff)
        return Setpoint(mode=self.mode, position=v, dff_enabled=self.dff)


@dataclass
class RecordedInputs:
    """What a recording commanded: its profile (or recorded setpoints), hammer blows,
    duration and rig overrides."""

    profile: Any
    hammer: List[HammerBlow]
    duration: float
    rig: Dict[str, Any]
    source: str          # "profile" or "sampled"
    #: where the pendulum was let go from [m] (a release: the description's
    #: ``initial_pendulum_position``), 0 at rest
    initial_pendulum_position: float = 0.0


#: A blow stands this many times the hammer channel's noise above it.
BLOW_NOISE_FACTOR = 10.0


def hammer_from_signal(t: np.ndarray, fh: np.ndarray) -> List[HammerBlow]:
    """Blows reconstructed from a recorded hammer force (half sines): where the force
    stands ``BLOW_NOISE_FACTOR`` times the channel's noise (robust spread of its samples,
    mostly at rest) above zero - the channel's noise alone is not a blow."""
    fh = np.nan_to_num(np.asarray(fh, dtype=float))
    if not fh.size:
        return []
    noise = 1.4826 * float(np.median(np.abs(fh - np.median(fh))))
    on = fh > max(1e-9, 1e-3 * float(np.max(np.abs(fh))), BLOW_NOISE_FACTOR * noise)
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


def recorded_inputs(trace: Trace, name: str = "recording") -> RecordedInputs:
    """What the recording commanded: profile (or recorded setpoints), blows, rig, duration.
    Raises :class:`UnusableInput` (one line naming ``name``) when nothing says what."""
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
            cmd = f"{'position' if mode == 'position' else 'current'}_command"
            raise UnusableInput(f"{name}: no profile in its description and no recorded {cmd}"
                                ", so nothing says what it was commanded; give the profile "
                                "(the import mapping's description: profile:) or record "
                                f"{cmd}")
        dff = desc.get("dff")
        profile = SampledSetpoints(t, values, mode,
                                   dff=dff if isinstance(dff, bool) else None)
    hammer = []
    for b in desc.get("hammer") or []:
        try:
            hammer.append(HammerBlow(float(b["t"]), float(b["peak"]),
                                     float(b.get("duration", 2e-3))))
        except (KeyError, TypeError, ValueError):
            hammer = []
            break
    # a description that lists the blows (even none) is the record; else the channel's
    if "hammer" not in desc and "hammer_force" in trace.signals:
        hammer = hammer_from_signal(t, np.asarray(trace.signals["hammer_force"]))
    try:
        x2_0 = float(desc.get("initial_pendulum_position") or 0.0)
    except (TypeError, ValueError):
        raise UnusableInput("recording's initial_pendulum_position is not a number") from None
    if not math.isfinite(x2_0):
        raise UnusableInput("recording's initial_pendulum_position is not finite")
    return RecordedInputs(profile, hammer, duration, rig, source, x2_0)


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
    """The model's closed loop under the recording's inputs, simulated at the model's own
    control period and sampled where the recording's samples are (:func:`at_samples`)."""
    inputs = inputs or recorded_inputs(trace)
    p = simulation_plant(plant, inputs.rig, current_offset)
    t_rec = np.asarray(trace.t, dtype=float)
    T = ctrl.period
    duration = float(t_rec[-1]) if len(t_rec) else 0.0
    sim = simulate(p, ctrl, inputs.profile, T * math.ceil(duration / T - 1e-9),
                   hammer=inputs.hammer,
                   initial_pendulum_position=inputs.initial_pendulum_position)
    return at_samples(sim, t_rec)


def at_samples(sim: Trace, t: np.ndarray) -> Trace:
    """A trace simulated at the control period, at the sample times ``t`` [s]: each
    sample is the last control instant at or before it, what a logger that reads the
    latest published value records (the trace itself when ``t`` is its own grid)."""
    ts = np.asarray(sim.t, dtype=float)
    t = np.asarray(t, dtype=float)
    if len(ts) == len(t) and np.allclose(ts, t, rtol=0.0, atol=1e-9):
        return sim
    T = float(ts[1] - ts[0]) if len(ts) > 1 else 1.0
    k = np.clip(np.floor((t - ts[0]) / T + 1e-6).astype(int), 0, len(ts) - 1)
    signals = {name: np.asarray(v)[k] for name, v in sim.signals.items()}
    return Trace(t=t.copy(), signals=signals, description=dict(sim.description or {}))


# ------------------------------------------------------------------------------------------
# NRMSE and held-out blocks
# ------------------------------------------------------------------------------------------

def paired_samples(measured: np.ndarray, simulated: np.ndarray,
                   mask: Optional[np.ndarray] = None
                   ) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """The measured and simulated samples compared: the common length, both finite, in
    ``mask``; None when fewer than two remain."""
    m = np.asarray(measured, dtype=float)
    s = np.asarray(simulated, dtype=float)
    n = min(len(m), len(s))
    m, s = m[:n], s[:n]
    sel = np.isfinite(m) & np.isfinite(s)
    if mask is not None:
        sel &= np.asarray(mask[:n], dtype=bool)
    if sel.sum() < 2:
        return None
    return m[sel], s[sel]


def nrmse(measured: np.ndarray, simulated: np.ndarray,
          mask: Optional[np.ndarray] = None) -> float:
    """rms(measured - simulated) / rms(measured - mean(measured)) over ``mask``."""
    pair = paired_samples(measured, simulated, mask)
    if pair is None:
        return math.nan
    m, s = pair
    den = np.sqrt(np.mean((m - m.mean()) ** 2))
    if den == 0:
        return math.nan
    return float(np.sqrt(np.mean((m - s) ** 2)) / den)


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

