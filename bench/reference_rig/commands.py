"""Command shapes of the campaign, in this rig's own words (not the suite's profiles).

Each command has a ``mode`` (``"position"``: a setpoint in m for the PID; ``"current"``: a
current command in A), ``value(t)``, a ``duration`` and ``describe()`` (what the rig's
operator would write down). Current-mode commands may carry a weak position hold
(``hold_gain`` A/m) so that the actuator does not drift during a current sweep.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Sequence, Tuple


def _triangle_unit(u: float) -> float:
    """Unit triangle of period 4 starting at 0 upward: 0 -> 1 -> -1 -> 0."""
    u = u % 4.0
    if u <= 1.0:
        return u
    if u <= 3.0:
        return 2.0 - u
    return u - 4.0


@dataclass(frozen=True)
class Hold:
    """Hold a constant setpoint (position) or current."""

    mode: str = "position"
    level: float = 0.0
    duration: float = 1.0
    hold_gain: float = 0.0

    def value(self, t: float) -> float:
        return self.level

    def describe(self) -> Dict[str, object]:
        return {"shape": "hold", "mode": self.mode, "level": self.level}


@dataclass(frozen=True)
class Triangle:
    """Triangle 0 -> +A -> -A -> 0 at constant rate, ``periods`` times, from ``t_start``."""

    mode: str
    amplitude: float
    rate: float                  # m/s (position) or A/s (current)
    t_start: float = 0.1
    periods: int = 1
    t_end_hold: float = 0.1
    hold_gain: float = 0.0

    @property
    def period(self) -> float:
        return 4.0 * self.amplitude / self.rate

    @property
    def duration(self) -> float:
        return self.t_start + self.periods * self.period + self.t_end_hold

    def value(self, t: float) -> float:
        s = t - self.t_start
        if s <= 0.0 or s >= self.periods * self.period:
            return 0.0
        return self.amplitude * _triangle_unit(s * self.rate / self.amplitude)

    def describe(self) -> Dict[str, object]:
        unit = "m/s" if self.mode == "position" else "A/s"
        return {"shape": "triangle", "mode": self.mode, "amplitude": self.amplitude,
                "rate": self.rate, "rate_unit": unit, "t_start": self.t_start,
                "periods": self.periods}


@dataclass(frozen=True)
class LogChirp:
    """Exponential sine sweep from ``f0`` to ``f1`` Hz over ``sweep_time``, cosine-tapered."""

    mode: str
    amplitude: float
    f0: float
    f1: float
    sweep_time: float
    t_start: float = 0.2
    taper: float = 0.3
    t_end_hold: float = 0.2
    hold_gain: float = 0.0

    @property
    def duration(self) -> float:
        return self.t_start + self.sweep_time + self.t_end_hold

    def value(self, t: float) -> float:
        s = t - self.t_start
        if s <= 0.0 or s >= self.sweep_time:
            return 0.0
        r = math.log(self.f1 / self.f0)
        phase = 2.0 * math.pi * self.f0 * self.sweep_time / r * (
            math.exp(r * s / self.sweep_time) - 1.0)
        w = 1.0
        edge = min(s, self.sweep_time - s)
        if edge < self.taper:
            w = 0.5 - 0.5 * math.cos(math.pi * edge / self.taper)
        return self.amplitude * w * math.sin(phase)

    def describe(self) -> Dict[str, object]:
        return {"shape": "log_chirp", "mode": self.mode, "amplitude": self.amplitude,
                "f0_hz": self.f0, "f1_hz": self.f1, "sweep_time": self.sweep_time,
                "t_start": self.t_start, "hold_gain": self.hold_gain}


@dataclass(frozen=True)
class SteppedSine:
    """Sines at each frequency in turn, each a whole number of cycles (continuous setpoint):
    ``settle`` cycles (at least ``min_settle`` s) then ``measure`` cycles (at least
    ``min_measure`` s)."""

    mode: str
    frequencies: Tuple[float, ...]
    amplitudes: Tuple[float, ...]
    settle_cycles: int = 2
    measure_cycles: int = 4
    min_settle: float = 0.3
    min_measure: float = 0.3
    t_start: float = 0.2
    t_end_hold: float = 0.2
    hold_gain: float = 0.0
    _segments: Tuple[Tuple[float, float, float, float, float], ...] = field(
        default=(), init=False, repr=False, compare=False)

    def __post_init__(self):
        if len(self.frequencies) != len(self.amplitudes):
            raise ValueError("one amplitude per frequency")
        segs: List[Tuple[float, float, float, float, float]] = []
        t0 = self.t_start
        for f, a in zip(self.frequencies, self.amplitudes):
            n_settle = max(self.settle_cycles, math.ceil(f * self.min_settle))
            n_meas = max(self.measure_cycles, math.ceil(f * self.min_measure))
            t_meas = t0 + n_settle / f
            t1 = t_meas + n_meas / f
            segs.append((t0, t_meas, t1, f, a))
            t0 = t1
        object.__setattr__(self, "_segments", tuple(segs))

    @property
    def segments(self) -> Tuple[Tuple[float, float, float, float, float], ...]:
        """``(t_start, t_measure, t_end, frequency, amplitude)`` of each segment."""
        return self._segments

    @property
    def duration(self) -> float:
        return self._segments[-1][2] + self.t_end_hold

    def value(self, t: float) -> float:
        for t0, _, t1, f, a in self._segments:
            if t0 <= t < t1:
                return a * math.sin(2.0 * math.pi * f * (t - t0))
        return 0.0

    def describe(self) -> Dict[str, object]:
        return {"shape": "stepped_sine", "mode": self.mode,
                "segments": [{"t_start": s[0], "t_measure": s[1], "t_end": s[2],
                              "frequency_hz": s[3], "amplitude": s[4]}
                             for s in self._segments]}


@dataclass(frozen=True)
class Step:
    """A step of ``amplitude`` at ``t_step``."""

    mode: str
    amplitude: float
    t_step: float
    duration: float
    hold_gain: float = 0.0

    def value(self, t: float) -> float:
        return self.amplitude if t >= self.t_step else 0.0

    def describe(self) -> Dict[str, object]:
        return {"shape": "step", "mode": self.mode, "amplitude": self.amplitude,
                "t_step": self.t_step}


@dataclass(frozen=True)
class Blow:
    """An impulse-hammer blow: half sine of ``peak`` N (at arm d2) over ``width`` s."""

    t: float
    peak: float
    width: float = 5.0e-3

    def force(self, t: float) -> float:
        s = t - self.t
        if 0.0 < s < self.width:
            return self.peak * math.sin(math.pi * s / self.width)
        return 0.0


def hammer_force(blows: Sequence[Blow], t: float) -> float:
    """Sum of the blows' forces at ``t`` [N]."""
    f = 0.0
    for b in blows:
        f += b.force(t)
    return f
