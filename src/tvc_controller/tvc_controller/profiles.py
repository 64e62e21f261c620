"""Command profiles: what the controller is asked to follow, as a function of (sim) time.

A profile is evaluated by whoever owns the step: the controller node at each lockstep sample,
the in-process closed loop at each period. Both call :meth:`Profile.setpoint` with the sample
time, so a profile sent once over ROS gives exactly the setpoints an in-process run gives.

Profiles are plain data (JSON-able dicts), e.g.::

    {"kind": "step", "mode": "position", "amplitude": 0.00254, "t_start": 0.1}
    {"kind": "sine", "mode": "position", "amplitude": 0.00254, "frequency": 5.0}
    {"kind": "stepped_sine", "mode": "position", "amplitude": 0.00254,
     "frequencies": [1, 2, 5], "cycles": 8, "settle_cycles": 3, "min_settle": 1.5}
    {"kind": "chirp", "mode": "current", "amplitude": 0.5, "f0": 5, "f1": 60, "duration": 4}
    {"kind": "triangle", "mode": "position", "amplitude": 0.01, "speed": 0.02}
    {"kind": "ramp", "mode": "current", "rate": 2.0, "limit": 10.0}
    {"kind": "hold", "mode": "off"}

``t_start`` delays every profile (setpoint ``offset`` before it); ``offset`` adds a constant;
``dff`` (true/false) switches dynamic force feedback for the profile's duration;
``hold_gain`` (A/m, current mode) holds the starting position weakly (see ``Setpoint``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Tuple

from tvc_controller.controller import Mode, Setpoint

KINDS = ("hold", "step", "sine", "stepped_sine", "chirp", "triangle", "ramp")


class InvalidProfile(ValueError):
    """A profile that cannot be followed; one line naming the field."""


def _num(spec: Mapping[str, Any], key: str, default: Optional[float] = None,
         positive: bool = False) -> float:
    if key not in spec:
        if default is None:
            raise InvalidProfile(f"profile {spec.get('kind')!r}: missing {key!r}")
        return default
    try:
        value = float(spec[key])
    except (TypeError, ValueError):
        raise InvalidProfile(f"profile: {key}={spec[key]!r} is not a number") from None
    if not math.isfinite(value) or (positive and value <= 0):
        raise InvalidProfile(f"profile: {key}={spec[key]!r} must be finite"
                             + (" and > 0" if positive else ""))
    return value


@dataclass(frozen=True)
class Segment:
    """One constant-frequency block of a stepped sine: [t0, t1), settled from t_settled."""

    frequency: float
    t0: float
    t_settled: float
    t1: float
    amplitude: float = math.nan


@dataclass
class Profile:
    """A validated profile: its JSON spec, mode, DFF switch and hold gain.

    Build it with :meth:`from_spec` or :meth:`from_json` (which validate); ask it for the
    setpoint at a sample time with :meth:`setpoint`.
    """

    spec: Dict[str, Any]
    mode: Mode = Mode.POSITION
    dff: Optional[bool] = None
    hold_gain: float = 0.0
    segments: List[Segment] = field(default_factory=list)

    @classmethod
    def from_spec(cls, spec: Mapping[str, Any]) -> "Profile":
        """Validate ``spec`` (a profile dict, see the module) and build the profile.

        Raises :class:`InvalidProfile` naming the field at fault.
        """
        if not isinstance(spec, Mapping):
            raise InvalidProfile("profile: expected a JSON object")
        kind = spec.get("kind")
        if kind not in KINDS:
            raise InvalidProfile(f"profile: kind={kind!r} must be one of {', '.join(KINDS)}")
        try:
            mode = Mode(spec.get("mode", "position"))
        except ValueError:
            raise InvalidProfile(f"profile: mode={spec.get('mode')!r} must be position, "
                                 "current or off") from None
        dff = spec.get("dff")
        if dff is not None and not isinstance(dff, bool):
            raise InvalidProfile(f"profile: dff={dff!r} must be true or false")
        prof = cls(dict(spec), mode, dff)
        prof.hold_gain = _num(spec, "hold_gain", 0.0)
        if prof.hold_gain < 0:
            raise InvalidProfile(f"profile: hold_gain={prof.hold_gain!r} must be >= 0")
        # validate the numbers now, not at the first sample
        prof._value(_num(spec, "t_start", 0.0) + 1e-9)
        if kind == "stepped_sine":
            prof.segments = prof._stepped_segments()
        return prof

    @classmethod
    def from_json(cls, text: str) -> "Profile":
        """:meth:`from_spec` of a JSON object (what ``/tvc/profile`` carries)."""
        try:
            spec = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InvalidProfile(f"profile: not valid JSON ({exc.msg} at char {exc.pos})") \
                from None
        return cls.from_spec(spec)

    def to_json(self) -> str:
        """The spec as JSON, keys sorted: the same profile gives the same text."""
        return json.dumps(self.spec, sort_keys=True)

    @property
    def duration(self) -> float:
        """Time from t=0 to the profile's natural end (inf for endless kinds)."""
        s = self.spec
        t_start = _num(s, "t_start", 0.0)
        kind = s["kind"]
        if kind == "stepped_sine":
            return self._stepped_segments()[-1].t1
        if kind == "chirp":
            return t_start + _num(s, "duration", positive=True)
        if kind == "triangle" and "periods" in s:
            return t_start + _num(s, "periods", positive=True) * self._triangle_period()
        if "duration" in s:
            return t_start + _num(s, "duration", positive=True)
        return math.inf

    def setpoint(self, t: float) -> Setpoint:
        """The controller's setpoint at sim time ``t`` (s)."""
        value = self._value(t)
        if self.mode is Mode.CURRENT:
            return Setpoint(mode=self.mode, current=value, dff_enabled=self.dff,
                            hold_gain=self.hold_gain)
        return Setpoint(mode=self.mode, position=value, dff_enabled=self.dff)

    # ------------------------------------------------------------------ shapes
    def _triangle_period(self) -> float:
        s = self.spec
        return 4.0 * _num(s, "amplitude", positive=True) / _num(s, "speed", positive=True)

    def _stepped_segments(self) -> List[Segment]:
        s = self.spec
        freqs = s.get("frequencies")
        if not isinstance(freqs, (list, tuple)) or not freqs:
            raise InvalidProfile("profile stepped_sine: 'frequencies' must be a non-empty list")
        cycles = _num(s, "cycles", 8.0, positive=True)
        settle = _num(s, "settle_cycles", 3.0)
        min_time = _num(s, "min_segment", 0.0)
        # the slowest closed-loop pole (PID integral zero, ~0.3 s) must die out before the
        # measured cycles begin, however fast the frequency
        min_settle = _num(s, "min_settle", 0.0)
        t = _num(s, "t_start", 0.0)
        # per-frequency amplitudes: the paper reduced the amplitude near the resonance
        amps = s.get("amplitudes")
        if amps is not None and (not isinstance(amps, (list, tuple)) or len(amps) != len(freqs)):
            raise InvalidProfile("profile stepped_sine: 'amplitudes' must be a list as long as "
                                 "'frequencies'")
        out = []
        for i, f in enumerate(freqs):
            a = float(amps[i]) if amps is not None else _num(s, "amplitude")
            if not math.isfinite(a):
                raise InvalidProfile(f"profile stepped_sine: amplitude {a!r} must be finite")
            f = float(f)
            if not (math.isfinite(f) and f > 0):
                raise InvalidProfile(f"profile stepped_sine: frequency {f!r} must be > 0")
            n_settle = max(math.ceil(settle), math.ceil(min_settle * f))
            n_meas = max(math.ceil(cycles), math.ceil(min_time * f))
            t_settled = t + n_settle / f
            t_end = t_settled + n_meas / f
            out.append(Segment(f, t, t_settled, t_end, a))
            t = t_end
        return out

    def _value(self, t: float) -> float:
        s = self.spec
        kind = s["kind"]
        offset = _num(s, "offset", 0.0)
        tau = t - _num(s, "t_start", 0.0)
        if kind == "hold" or tau < 0:
            return offset
        if "duration" in s and kind != "chirp" and tau > _num(s, "duration", positive=True):
            return offset if kind != "step" else offset + _num(s, "amplitude")
        if kind == "step":
            return offset + _num(s, "amplitude")
        if kind == "sine":
            a, f = _num(s, "amplitude"), _num(s, "frequency", positive=True)
            return offset + a * math.sin(2 * math.pi * f * tau)
        if kind == "chirp":
            # linear chirp, phase integral of f0 + (f1 - f0) tau / T
            a = _num(s, "amplitude")
            f0, f1 = _num(s, "f0", positive=True), _num(s, "f1", positive=True)
            T = _num(s, "duration", positive=True)
            if tau > T:
                return offset
            phase = 2 * math.pi * (f0 * tau + 0.5 * (f1 - f0) * tau * tau / T)
            return offset + a * math.sin(phase)
        if kind == "stepped_sine":
            segs = self.segments or self._stepped_segments()
            for seg in segs:
                if seg.t0 <= t < seg.t1:
                    return offset + seg.amplitude * math.sin(
                        2 * math.pi * seg.frequency * (t - seg.t0))
            return offset
        if kind == "triangle":
            # starts at 0 going up: 0 -> +a -> 0 -> -a -> 0, constant speed
            a = _num(s, "amplitude", positive=True)
            period = self._triangle_period()
            if "periods" in s and tau > _num(s, "periods", positive=True) * period:
                return offset
            ph = (tau / period) % 1.0
            if ph < 0.25:
                y = 4 * ph
            elif ph < 0.75:
                y = 2 - 4 * ph
            else:
                y = 4 * ph - 4
            return offset + a * y
        if kind == "ramp":
            rate = _num(s, "rate")
            limit = abs(_num(s, "limit", math.inf)) if "limit" in s else math.inf
            return offset + max(-limit, min(limit, rate * tau))
        raise InvalidProfile(f"profile: kind={kind!r}")  # unreachable: checked in from_spec


def sequence_duration(profiles: List[Tuple[float, Profile]]) -> float:
    """End time of profiles started at the given times, ``[(t0, profile), ...]`` (0 if none)."""
    return max((t0 + p.duration for t0, p in profiles), default=0.0)
