"""The rig's sensors and its data logger.

The control loop reads its sensors at every loop instant (:class:`LoopSensors`); the logger
samples at its own rates (1 kHz by default, per topic if asked), optionally with stamp
jitter, and writes what a real stand logs:

- the resolver on the screw: x1 quantised to ``resolver_bits`` per screw revolution, and the
  velocity its converter reports (backward difference of the quantised angle at the loop
  rate through a first-order filter, ``velocity_cutoff``): the logger takes the latest;
- the current sensor (the drive's monitor, a 12-bit converter) with noise; the logged channel
  carries an offset of its own (the logging amplifier's), which the loop does not see;
- the load cell with noise (and a force offset when that effect is hidden: it is in the cell,
  so the loop sees it too), the string potentiometer, the impulse hammer's piezo cell, the
  motor voltage measured at the terminals (after the amplifier's limit);
- the controller's outputs as the digital words they are (setpoint used, current command,
  DFF term), the latest at or before each log stamp.

At a log stamp that is a loop instant the logged sensor value is the loop's own reading (the
same sample); elsewhere it is a fresh reading of the state at that instant. Stamps fall on the
integrator's sub-step grid and are whole nanoseconds.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np

from .commands import Blow

#: The contract's per-sample topics a logger writes, and the signals on each.
LOGGED_TOPICS: Dict[str, tuple] = {
    "/tvc/resolver": ("actuator_position", "actuator_velocity"),
    "/tvc/string_pot": ("pendulum_position",),
    "/tvc/load_cell": ("load_force",),
    "/tvc/motor_current": ("motor_current",),
    "/tvc/hammer": ("hammer_force",),
    "/tvc/motor_voltage": ("motor_voltage",),
    "/tvc/position_command": ("position_command",),
    "/tvc/current_command": ("current_command", "dff_term"),
}


def quantise(x: float, lsb: float) -> float:
    return lsb * math.floor(x / lsb + 0.5) if lsb > 0.0 else x


@dataclass(frozen=True)
class Channel:
    """An analog channel: white noise (rms), converter step (0: none)."""

    noise: float
    lsb: float

    def read(self, value: float, draw: float) -> float:
        return quantise(value + self.noise * draw, self.lsb)


@dataclass(frozen=True)
class SensorSpec:
    """The rig's sensor datasheet and its logger's set-up."""

    resolver_bits: int = 14
    screw_lead: float = 5.08e-3          # [m per screw revolution]
    resolver_noise_lsb: float = 0.3      # converter jitter, rms, in steps
    velocity_cutoff: float = 400.0       # [Hz]
    current: Channel = Channel(noise=0.04, lsb=80.0 / 4096)        # 12 bit, +/-40 A
    load: Channel = Channel(noise=12.0, lsb=100e3 / 65536)         # 16 bit, +/-50 kN
    pot: Channel = Channel(noise=2.0e-6, lsb=0.1 / 65536)          # 16 bit, +/-50 mm
    hammer: Channel = Channel(noise=3.0, lsb=40e3 / 65536)         # 16 bit, +/-20 kN
    voltage: Channel = Channel(noise=0.05, lsb=400.0 / 4096)       # 12 bit, +/-200 V
    current_log_offset_max: float = 0.1  # |offset| of the logged current channel [A]
    log_rate: float = 1000.0             # [Hz], every topic unless ``topic_rates`` says
    topic_rates: Mapping[str, float] = field(default_factory=dict)
    jitter: float = 0.0                  # logger stamp jitter, rms [s]

    @property
    def resolver_lsb(self) -> float:
        """Resolver step as nut travel [m]; 0 (ideal) when ``resolver_bits`` is 0."""
        if not self.resolver_bits:
            return 0.0
        return self.screw_lead / (1 << int(self.resolver_bits))

    @classmethod
    def ideal(cls, **changes) -> "SensorSpec":
        """No noise, no quantisation, no logged offset (tests)."""
        exact = Channel(noise=0.0, lsb=0.0)
        base = dict(resolver_bits=0, resolver_noise_lsb=0.0, current=exact, load=exact,
                    pot=exact, hammer=exact, voltage=exact, current_log_offset_max=0.0)
        base.update(changes)
        return cls(**base)

    def rate(self, topic: str) -> float:
        return float(self.topic_rates.get(topic, self.log_rate))

    def to_dict(self) -> Dict[str, object]:
        out = asdict(self)
        out["topic_rates"] = dict(self.topic_rates)
        return out


@dataclass(frozen=True)
class SensorTruth:
    """What a campaign's sensors actually do beyond the datasheet (drawn; the labels')."""

    current_log_offset: float = 0.0      # on the logged current channel only [A]
    force_offset: float = 0.0            # in the load cell (loop and log) [N]


class LoopSensors:
    """The loop's readings of one run, noise drawn up front from a seeded generator."""

    def __init__(self, spec: SensorSpec, truth: SensorTruth, n_loop: int, period: float,
                 divisions: int, rng: np.random.Generator):
        self.spec, self.truth = spec, truth
        self.T = period
        self.div = divisions
        self._cur = rng.standard_normal(n_loop * divisions)
        self._load = rng.standard_normal(n_loop)
        self._pot = rng.standard_normal(n_loop)
        self._res = rng.standard_normal(n_loop)
        wc = 2.0 * math.pi * spec.velocity_cutoff * period
        self._alpha = wc / (1.0 + wc)
        self._x_prev: Optional[float] = None
        self._v = 0.0

    def read(self, k: int, x1: float, x2: float, current: float, force: float):
        """Readings at loop instant k: (x1, v1, I, F_t, x2) as the loop sees them."""
        s = self.spec
        lsb = s.resolver_lsb
        x1m = quantise(x1 + s.resolver_noise_lsb * lsb * self._res[k], lsb)
        if self._x_prev is None:
            self._x_prev = x1m
        self._v += self._alpha * ((x1m - self._x_prev) / self.T - self._v)
        self._x_prev = x1m
        im = s.current.read(current, self._cur[k * self.div])
        ftm = s.load.read(force + self.truth.force_offset, self._load[k])
        x2m = s.pot.read(x2, self._pot[k])
        return x1m, self._v, im, ftm, x2m

    def current_between(self, k: int, j: int, current: float) -> float:
        """The current reading of a digital current loop's j-th update in period k."""
        return self.spec.current.read(current, self._cur[k * self.div + j])


class LogPlan:
    """The logger's stamps per topic, on the integrator's sub-step grid (whole ns)."""

    def __init__(self, spec: SensorSpec, duration: float, h_ns: int, substeps: int,
                 rng: np.random.Generator):
        self.spec = spec
        self.h_ns = int(h_ns)
        self.substeps = int(substeps)
        n_max = int(round(duration * 1e9)) // self.h_ns     # last sub-step inside the run
        self.substep_of: Dict[str, np.ndarray] = {}
        for topic in LOGGED_TOPICS:
            rate = spec.rate(topic)
            if rate <= 0:
                continue
            nominal = np.arange(int(math.floor(duration * rate + 1e-9)) + 1) / rate
            if spec.jitter > 0:
                jit = np.clip(rng.standard_normal(nominal.size) * spec.jitter,
                              -0.4 / rate, 0.4 / rate)
                nominal = nominal + jit
            sub = np.rint(nominal * 1e9 / self.h_ns).astype(np.int64)
            sub = np.unique(np.clip(sub, 0, n_max))
            self.substep_of[topic] = sub

    @property
    def snapshot_substeps(self) -> List[int]:
        """Sub-steps off the loop grid whose state the logger needs."""
        allsub = np.unique(np.concatenate(list(self.substep_of.values())))
        return [int(s) for s in allsub if s % self.substeps]

    def union(self) -> np.ndarray:
        return np.unique(np.concatenate(list(self.substep_of.values())))


def _quantise_array(x: np.ndarray, lsb: float) -> np.ndarray:
    return lsb * np.floor(x / lsb + 0.5) if lsb > 0.0 else x


def _read_array(ch: Channel, values: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return _quantise_array(values + ch.noise * rng.standard_normal(values.size), ch.lsb)


def hammer_force_array(blows: Sequence[Blow], t: np.ndarray) -> np.ndarray:
    """:func:`.commands.hammer_force` at every time of ``t``."""
    f = np.zeros_like(t)
    for b in blows:
        s = t - b.t
        on = (s > 0.0) & (s < b.width)
        f[on] += b.peak * np.sin(np.pi * s[on] / b.width)
    return f


def log_run(run, plan: LogPlan, spec: SensorSpec, truth: SensorTruth, blows: Sequence[Blow],
            mode: str, dff_on: bool, rng: np.random.Generator) -> Dict[str, np.ndarray]:
    """What the logger wrote: ``write_bag``'s samples (``t`` and signals, NaN = not sampled).

    ``run`` is the :class:`.integrate.LoopRun`.
    """
    m = plan.substeps
    union = plan.union()
    t = union * plan.h_ns * 1e-9
    out = {name: np.full(union.size, np.nan)
           for names in LOGGED_TOPICS.values() for name in names}
    model = run.model
    ix = model.index
    lsb = spec.resolver_lsb
    rd = run.readings

    def fresh(name: str, state) -> float:
        """A reading off the loop's grid, from the state at that sub-step."""
        if name == "actuator_position":
            x1 = state[ix["x1"]] + spec.resolver_noise_lsb * lsb * rng.standard_normal()
            return quantise(x1, lsb)
        if name == "pendulum_position":
            return spec.pot.read(state[ix["x2"]], rng.standard_normal())
        if name == "load_force":
            return spec.load.read(model.load_force(state) + truth.force_offset,
                                  rng.standard_normal())
        return spec.current.read(state[ix["I"]], rng.standard_normal())

    for topic, subs in plan.substep_of.items():
        i = np.searchsorted(union, subs)
        k = subs // m
        grid = subs % m == 0
        off = [(int(ii), int(ss)) for ii, ss, g in zip(i, subs, grid) if not g]
        for name in LOGGED_TOPICS[topic]:
            if name in ("actuator_position", "pendulum_position", "load_force",
                        "motor_current"):
                out[name][i[grid]] = rd[name][k[grid]]
                for ii, ss in off:
                    out[name][ii] = fresh(name, run.snapshots[ss])
                if name == "motor_current":
                    out[name][i] += truth.current_log_offset
            elif name == "actuator_velocity":
                out[name][i] = rd[name][k]          # the converter's latest word
            elif name == "hammer_force":
                out[name][i] = _read_array(spec.hammer, hammer_force_array(blows, t[i]), rng)
            elif name == "motor_voltage":
                v = run.voltage[k].astype(float)
                for j, (ii, ss) in enumerate(zip(i, subs)):
                    if not grid[j]:
                        v[j] = run.voltage_at(int(ss), run.snapshots[int(ss)])
                out[name][i] = _read_array(spec.voltage, v, rng)
            else:
                out[name][i] = {"position_command": run.setpoint, "current_command":
                                run.current_command, "dff_term": run.dff_term}[name][k]
    out["t"] = t
    out["controller_mode"] = np.array([mode] * union.size)
    out["dff_enabled"] = np.full(union.size, bool(dff_on))
    return out
