"""The fitting context: the prepared recordings, the held-in / held-out split, the noise
levels, and every relation of every recording under a model, normalised by its noise.

The fit (:mod:`.fit`), the selection (:mod:`.select`) and the localisation
(:mod:`.localise`) read relations only through a :class:`Context`: it evaluates the
relations of a model on each recording (with the model's rig overrides and the
current-sensor offset re-estimated as a nuisance, and each recording as the model file's
sensor chain says the loop saw it: :func:`~tvc_estimator.diagnosis.prepared.undelayed`),
caches what is costly (the controller re-run, the offset, the noise a mode shapes), and cuts
them into held-in and held-out parts.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from tvc_estimator.diagnosis.noise import diff2_sigma, diff4_sigma, estimate_noise
from tvc_estimator.diagnosis.prepared import (
    SUBSYSTEMS,
    Prepared,
    Relation,
    end_mask,
    smooth_velocity,
    undelayed,
)
from tvc_estimator.diagnosis.relations.controller import (
    Rerun,
    controller_relation,
    controller_rerun,
    voltage_channel,
    voltage_channel_prediction,
)
from tvc_estimator.diagnosis.relations.electrics import electrics, electrics_prediction
from tvc_estimator.diagnosis.relations.mechanics import derived_velocity_noise_variance, mechanics
from tvc_estimator.diagnosis.relations.pendulum import (
    pendulum,
    pendulum_noise_variance,
    unresolved_blows,
)
from tvc_estimator.diagnosis.relations.transmission import transmission
from tvc_estimator.diagnosis.resimulate import block_masks, rig_plant
from tvc_estimator.diagnosis.signal_tools import shift_forward

#: The controller relation's noise on recordings at the control period: an exact relation,
#: so 1 mA is a real difference.
CONTROLLER_EXACT_NOISE = 1e-3
#: The voltage channel's relation (``sensors``) is exact too, up to the channel's own noise
#: and resolution: at least this [V].
VOLTAGE_EXACT_NOISE = 1e-3


class Context:
    """Recordings prepared for the relations, the held-in / held-out split and noise levels.

    Parameters
    ----------
    preps : the prepared recordings (:func:`~tvc_estimator.diagnosis.prepared.prepare`).
    plant, ctrl : the model being diagnosed (its linear part is the starting point).
    block : held-out block length [s]; blocks alternate held-in / held-out per recording.
    holdout : ``"blocks"`` (default) or ``"recordings"`` (every second recording held out).
    jobs : worker processes for the closed-loop re-simulations (1: this process).
    scheduler : a Dask distributed scheduler's address for them instead (None: local).
    """

    def __init__(self, preps: Sequence[Prepared], plant, ctrl, block: float = 0.3,
                 holdout: str = "blocks", jobs: int = 1, scheduler: Optional[str] = None):
        self.preps = list(preps)
        #: worker processes for the closed-loop re-simulations, or the Dask scheduler's
        #: address (:func:`~tvc_estimator.diagnosis.model_floor.closed_loop`)
        self.jobs = max(1, int(jobs))
        self.scheduler = scheduler
        self.plant, self.ctrl = plant, ctrl
        self.block = block
        self.holdout = holdout
        self.period = self.preps[0].T
        self._ctrl_cache: Dict[Tuple, Rerun] = {}
        self._offset_cache: Dict[Tuple, float] = {}
        self._noise_cache: Dict[Tuple, float] = {}
        for pr in self.preps:
            pr.at_control_rate = abs(pr.T - ctrl.period) <= 1e-6 * ctrl.period
            pr.control_period = float(ctrl.period)
        self.available = self._available()
        self.resolver_step = resolver_step(self.preps)
        # the resolver's noise: its quantisation, or what the data show beyond it (a
        # resolver's own noise of a fraction of a count; fourth differences, blind to motion)
        self.position_noise = position_noise(plant, self.preps, self.resolver_step)
        #: per recording, which velocity the relations read, in one line
        self.velocity_notes = choose_velocity(self.preps, self.position_noise)
        self.noise, self.pot_fusion = estimate_noise(self.preps, self.plant, self.period)
        self.sigma = {k: math.sqrt(max(v, 1e-30)) for k, v in self.noise.variance.items()}
        #: the controller relation is exact (the same law on the same samples) only on
        #: recordings logged at the control period
        self.controller_exact = all(pr.at_control_rate for pr in self.preps)
        self.sigma["controller"] = CONTROLLER_EXACT_NOISE
        #: the voltage channel's own noise rms [V] (model file and recorded resolution)
        self.voltage_noise = voltage_channel_noise(plant, self.preps)
        self.sigma["sensors"] = self.voltage_noise
        #: (recording, relation) -> noise rms where it depends on the recording
        self.sigma_recording: Dict[Tuple[int, str], float] = {}
        self.inter_sample_noise(ctrl)
        if not self.controller_exact:
            rec = [v for (i, s), v in self.sigma_recording.items() if s == "controller"]
            if rec:
                self.sigma["controller"] = float(np.sqrt(np.mean(np.square(rec))))
        for i, pr in enumerate(self.preps):
            if pr.x2 is not None:
                # the pendulum's balance in this recording's configuration: no load cell
                # term when detached, the brace's stiffness on the pot's noise when braced
                p = rig_plant(self.plant, pr.inputs.rig)
                self.sigma_recording[(i, "pendulum")] = math.sqrt(max(pendulum_noise_variance(
                    p, pr.T, self.noise.load if pr.attached else 0.0,
                    self.noise.pendulum_position, (0.0, 0.0, 0.0)), 1e-6))
            if not pr.velocity_measured:
                # a velocity derived from the position carries the resolver's noise into the
                # force balance through m1 v' and b1 v
                p = rig_plant(self.plant, pr.inputs.rig)
                self.sigma_recording[(i, "actuator_mechanics")] = math.sqrt(
                    self.sigma["actuator_mechanics"] ** 2
                    + derived_velocity_noise_variance(pr, p, self.position_noise))
            pr.mech_noise = self.sigma_at(i, "actuator_mechanics")
            # the contact force is computed from the model current (noise-free); a small
            # hysteresis keeps it from chattering on the screw acceleration's quantisation
            pr.gap_hysteresis = 5.0
        #: the per-recording noise levels from the sensors alone, before any model's floor
        #: (:func:`~tvc_estimator.diagnosis.model_floor.relation_floors` starts from these)
        self.sensor_sigma_recording = dict(self.sigma_recording)

    def inter_sample_noise(self, ctrl) -> None:
        """Per recording, what a correct model leaves in the relations whose inputs change
        between samples logged slower than the control period (``sigma_recording``):

        * controller: the re-run sees the sensors interpolated between logged samples,
          where the real controller saw samples with their own noise: re-running it with
          white noise of each sensor's rms (resolver resolution, current and load-cell
          noise from the data) added at those instants only, against the plain re-run;
        * motor electrics: the drive applied commands between the logged ones, with the
          noise the logged voltage shows sample to sample: the current predicted with such
          noise added between samples, against the plain prediction, on top of the
          current sensor's own noise;
        * the voltage channel (``sensors``): the model's voltage for the same noisy re-run
          against the plain one's, on top of the channel's own noise.

        Nothing is set on recordings at the control period (the relations are then exact
        up to the sensor noise)."""
        between = (self.position_noise, self.noise.current, self.noise.load,
                   self.noise.pendulum_position)
        for i, pr in enumerate(self.preps):
            if pr.at_control_rate:
                continue
            p = rig_plant(self.plant, pr.inputs.rig)
            view = undelayed(pr, p)
            if pr.Ic is not None or "sensors" in self.available:
                base = self.controller_rerun(i, ctrl)
                noisy = controller_rerun(view, ctrl, between, seed=i,
                                         loop_current_offset=loop_offset(p))
            if pr.Ic is not None:
                d = (noisy.current_command - base.current_command)[base.k][pr.skip:]
                self.sigma_recording[(i, "controller")] = max(
                    math.sqrt(float(d @ d) / max(d.size, 1)), CONTROLLER_EXACT_NOISE)
            if pr.V is not None and "sensors" in self.available:
                d = (voltage_channel_prediction(view, p, noisy)
                     - voltage_channel_prediction(view, p, base))[pr.skip:]
                self.sigma_recording[(i, "sensors")] = math.sqrt(
                    self.voltage_noise ** 2 + float(d @ d) / max(d.size, 1))
            if pr.V is not None:
                sv = diff2_sigma(pr.V)
                d = (electrics_prediction(view, p, 0.0, sv, seed=i)
                     - electrics_prediction(view, p, 0.0))[pr.skip:]
                self.sigma_recording[(i, "motor_electrics")] = math.sqrt(
                    self.sigma["motor_electrics"] ** 2 + float(d @ d) / max(d.size, 1))

    # ---------------------------------------------------------------- split
    def masks(self, i: int, t: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(held-in, held-out) masks of recording ``i`` on the time base ``t``."""
        pr = self.preps[i]
        if self.holdout == "recordings" and len(self.preps) > 1:
            out = (i % 2) == 1
            return np.full(len(t), not out), np.full(len(t), out)
        return block_masks(t, pr.t[0], self.block)

    def _available(self) -> List[str]:
        have = set()
        for pr in self.preps:
            if pr.V is not None:
                have.add("motor_electrics")
            if pr.Ft is not None or not pr.attached:
                have.add("actuator_mechanics")
            if pr.x2 is not None and pr.Ft is not None and pr.attached:
                have.add("transmission")
            if pr.x2 is not None:
                have.add("pendulum")
            if pr.Ic is not None:
                have.add("controller")
            if pr.V is not None and not self.ctrl.current_loop_in_drive:
                have.add("sensors")
        return [s for s in SUBSYSTEMS if s in have]

    # ---------------------------------------------------------------- relations
    def current_offset(self, plant) -> float:
        """Current-sensor dc offset (a nuisance): mean electrics residual, held-in."""
        key = (plant.R, plant.L, plant.k_b, plant.N, plant.voltage_limit,
               plant.actuation_delay, plant.voltage_measured, plant.voltage_delay,
               plant.voltage_offset, plant.resolver_log_delay)
        if key in self._offset_cache:
            return self._offset_cache[key]
        num, cnt = 0.0, 0
        for i, pr in enumerate(self.preps):
            p = rig_plant(plant, pr.inputs.rig)
            rel = electrics(undelayed(pr, p), p, 0.0)
            if rel is None:
                continue
            m_in, _ = self.masks(i, rel.t)
            sel = rel.valid & m_in & ~end_mask(len(rel.valid), pr)
            num += float(np.sum(rel.r[sel]))
            cnt += int(sel.sum())
        off = num / cnt if cnt else 0.0
        self._offset_cache[key] = off
        return off

    def forget(self, i: int) -> None:
        """Drop what is cached for recording ``i`` (its controller re-runs)."""
        for key in [k for k in self._ctrl_cache if k[0] == i]:
            del self._ctrl_cache[key]

    def controller_rerun(self, i: int, ctrl, plant=None) -> Rerun:
        """The controller re-run on recording ``i`` as the loop saw it under ``plant``'s
        sensor chain (default: the model diagnosed) - its resolver undelayed, its current
        less the offset the loop did not see - cached per controller parameters and chain."""
        p = rig_plant(self.plant if plant is None else plant, self.preps[i].inputs.rig)
        view = undelayed(self.preps[i], p)
        off = loop_offset(p)
        key = (i, p.resolver_log_delay, off, tuple(sorted(ctrl.to_mapping().items())))
        if key not in self._ctrl_cache:
            self._ctrl_cache[key] = controller_rerun(view, ctrl, loop_current_offset=off)
        return self._ctrl_cache[key]

    def controller_prediction(self, i: int, ctrl, plant=None) -> Optional[np.ndarray]:
        """The re-run's current command at recording ``i``'s samples
        (:meth:`controller_rerun`); None without a recorded current command."""
        if self.preps[i].Ic is None:
            return None
        run = self.controller_rerun(i, ctrl, plant)
        return run.current_command[run.k]

    def relation(self, i: int, subsystem: str, plant, ctrl, offset: float
                 ) -> Optional[Relation]:
        """Relation ``subsystem`` of recording ``i`` under ``plant`` (with the recording's rig
        overrides), ``ctrl`` and the current-sensor ``offset``; None where it has no data."""
        p = rig_plant(plant, self.preps[i].inputs.rig)
        pr = undelayed(self.preps[i], p)
        if subsystem == "motor_electrics":
            rel = electrics(pr, p, offset)
        elif subsystem == "actuator_mechanics":
            rel = mechanics(pr, p, offset)
        elif subsystem == "transmission":
            rel = transmission(pr, p)
        elif subsystem == "pendulum":
            rel = pendulum(pr, p)
        elif subsystem == "controller":
            rel = None if pr.Ic is None else controller_relation(
                pr, ctrl, self.controller_prediction(i, ctrl, plant))
        elif subsystem == "sensors":
            rel = None if pr.V is None or ctrl.current_loop_in_drive else voltage_channel(
                pr, p, ctrl, self.controller_rerun(i, ctrl, plant))
        else:
            raise KeyError(subsystem)
        if rel is not None:
            rel.valid = rel.valid & ~end_mask(len(rel.valid), pr)
        return rel

    def relations(self, plant, ctrl, subsystems: Sequence[str]
                  ) -> Dict[str, List[Tuple[int, Relation]]]:
        """Every available relation of ``subsystems`` on every recording:
        ``{subsystem: [(recording index, Relation)]}``, the offset re-estimated for ``plant``."""
        offset = self.current_offset(plant)
        out: Dict[str, List[Tuple[int, Relation]]] = {}
        for s in subsystems:
            if s not in self.available:
                continue
            rows = []
            for i in range(len(self.preps)):
                rel = self.relation(i, s, plant, ctrl, offset)
                if rel is not None:
                    rows.append((i, rel))
            out[s] = rows
        return out

    def sigma_at(self, i: int, subsystem: str) -> float:
        """The noise rms of ``subsystem``'s relation on recording ``i``: the recording's own
        where a relation's noise depends on what it ran (``sigma_recording``), else the
        relation's over all recordings."""
        return self.sigma_recording.get((i, subsystem), self.sigma.get(subsystem, 1.0))

    def vector(self, plant, ctrl, subsystems: Sequence[str], part: str = "in"
               ) -> np.ndarray:
        """Noise-normalised residuals of ``subsystems`` over the held-in or held-out part."""
        chunks = []
        for s, rows in self.relations(plant, ctrl, subsystems).items():
            for i, rel in rows:
                sig = self.sigma_at(i, s)
                m_in, m_out = self.masks(i, rel.t)
                sel = rel.valid & (m_in if part == "in" else m_out if part == "out"
                                   else np.ones_like(m_in))
                chunks.append(rel.r[sel] / sig)
        return np.concatenate(chunks) if chunks else np.zeros(0)

    def relation_scale(self, i: int, subsystem: str) -> Optional[np.ndarray]:
        """The measured quantity a relation's residual is compared with, in its unit: the
        load-cell force (transmission, pendulum: the force that drives it), the motor
        current (electrics, A), its force k_t I / N (actuator mechanics), the current
        command (controller), the logged voltage (sensors: the voltage channel)."""
        pr = self.preps[i]
        if subsystem in ("transmission", "pendulum"):
            return pr.Ft
        if subsystem == "motor_electrics":
            return pr.current
        if subsystem == "actuator_mechanics":
            return pr.plant.k_t / pr.plant.N * pr.current
        if subsystem == "controller":
            return pr.Ic
        if subsystem == "sensors":
            return pr.V
        return None

    def relation_nrmse(self, plant, ctrl, subsystems: Sequence[str], part: str = "out"
                       ) -> Dict[str, float]:
        """Per relation: rms of its held-out residual over the rms variation of the
        measured quantity it predicts (:meth:`relation_scale`), pooled over recordings -
        the one-step (subsystem) counterpart of the closed-loop NRMSE."""
        out = {}
        for s, rows in self.relations(plant, ctrl, subsystems).items():
            num = 0.0
            ys = []
            for i, rel in rows:
                m_in, m_out = self.masks(i, rel.t)
                sel = rel.valid & (m_out if part == "out" else m_in)
                y = self.relation_scale(i, s)
                if y is None or not sel.any():
                    continue
                num += float(rel.r[sel] @ rel.r[sel])
                # the scale on the relation's own time base (the pendulum's drops one
                # sample at each end; the mechanics' interval midpoints are taken at their
                # start sample: half a sample off, immaterial for a variance)
                yy = np.asarray(y, float)
                k = (len(yy) - len(rel.t)) // 2
                ys.append(yy[k:k + len(rel.t)][sel])
            if ys:
                y = np.concatenate(ys)
                den = float(np.sum((y - y.mean()) ** 2))
                if den > 0:
                    out[s] = math.sqrt(num / den)
        return out

    def noise_correction(self, plant, subsystems: Sequence[str], part: str = "in") -> float:
        """How much more noise energy (normalised, like :meth:`vector`) the relations of
        ``subsystems`` carry under ``plant`` than under the same plant without its mode.

        Only a mode changes the filter the noise passes through
        (:func:`~tvc_estimator.diagnosis.relations.pendulum.pendulum_noise_variance`); a fit
        or a test that compares sums of squares subtracts this, so that no mode is fitted to
        the noise it shapes.
        """
        if "pendulum" not in subsystems or "pendulum" not in self.available:
            return 0.0
        total = 0.0
        for i, pr in enumerate(self.preps):
            if pr.x2 is None:
                continue
            p = rig_plant(plant, pr.inputs.rig)
            if not p.mode_frequency > 0:
                continue
            sig2 = self.sigma_at(i, "pendulum") ** 2
            key = (p.mode_frequency, p.mode_damping, p.mode_mass_ratio, p.m2, p.b2, p.b2_detached,
                   p.brace_damping, p.k2,
                   p.attachment, p.brace_stiffness, pr.T)
            if key not in self._noise_cache:
                sF = self.noise.load if pr.attached else 0.0
                sx = self.noise.pendulum_position
                v1 = pendulum_noise_variance(p, pr.T, sF, sx)
                v0 = pendulum_noise_variance(p, pr.T, sF, sx, (0.0, 0.0, 0.0))
                self._noise_cache[key] = v1 - v0
            t = pr.t[1:-1]
            m_in, m_out = self.masks(i, t)
            sel = (m_in if part == "in" else m_out).copy()
            sel &= ~unresolved_blows(pr, t)
            sel[:pr.skip] = False
            if pr.skip:
                sel[-pr.skip:] = False
            total += float(sel.sum()) * self._noise_cache[key] / sig2
        return total

    def segments(self, plant, ctrl, subsystems: Sequence[str], part: str = "out"
                 ) -> List[Tuple[str, int, np.ndarray]]:
        """Like :meth:`vector`, per (subsystem, recording)."""
        out = []
        for s, rows in self.relations(plant, ctrl, subsystems).items():
            for i, rel in rows:
                sig = self.sigma_at(i, s)
                m_in, m_out = self.masks(i, rel.t)
                sel = rel.valid & (m_in if part == "in" else m_out)
                out.append((s, i, rel.r[sel] / sig))
        return out


def loop_offset(p) -> float:
    """The part of the current sensor's offset [A] the controller's loop did not see: the
    model file's ``current_offset`` when ``current_offset_in_loop`` is false, else 0."""
    return 0.0 if p.current_offset_in_loop else float(p.current_offset)


def voltage_channel_noise(plant, preps: Sequence[Prepared]) -> float:
    """The logged voltage channel's own noise rms [V]: the model file's datasheet
    (``voltage_noise``, quantisation ``voltage_resolution``) or the resolution the recordings
    show (:func:`recorded_step`), whichever is coarser; at least ``VOLTAGE_EXACT_NOISE``."""
    q = max(float(plant.voltage_resolution),
            recorded_step([pr.V for pr in preps if pr.V is not None]))
    return max(math.sqrt(float(plant.voltage_noise) ** 2 + q * q / 12.0),
               VOLTAGE_EXACT_NOISE)


def position_noise(plant, preps: Sequence[Prepared], step: float) -> float:
    """The actuator position's noise rms [m]: from the model file's resolver datasheet
    (quantisation ``screw_lead / 2^resolver_bits`` and ``resolver_noise``) where it gives
    one, else from the data - the recorded resolution ``step`` or, beyond it, fourth
    differences (blind to motion; they overstate a quantised signal's noise somewhat)."""
    q = plant.screw_lead / (1 << int(plant.resolver_bits)) if plant.resolver_bits else 0.0
    sheet = math.sqrt(q * q / 12.0 + float(getattr(plant, "resolver_noise", 0.0)) ** 2)
    if sheet > 0:
        return sheet
    return max(step / math.sqrt(12.0), float(np.median([diff4_sigma(pr.x1) for pr in preps])))


#: A recorded velocity departing from the position's derivative by more than this many
#: times the derivative's own noise is not the actuator's velocity as the force balance
#: needs it (a filtered or lagging sensor): the relations read the derivative instead.
VELOCITY_DEPARTURE = 3.0


def choose_velocity(preps: Sequence[Prepared], position_noise: float) -> List[str]:
    """Per recording, the velocity the relations read: the recorded one, unless it departs
    from the derivative of the recorded position by more than ``VELOCITY_DEPARTURE`` times
    that derivative's own noise (then ``Prepared.v1`` is replaced by the derivative) - and
    unless the derivative advanced by a few samples (up to ``Prepared.tail``) matches it:
    then the position is the late channel (a resolver logged late, which a model's
    ``resolver_log_delay`` undoes), not the velocity. One line each saying which and why."""
    notes = []
    for pr in preps:
        if not pr.velocity_measured:
            notes.append(f"{pr.name}: velocity from the actuator position (none recorded)")
            continue
        derived = smooth_velocity(pr.x1, pr.T)
        w = np.random.default_rng(2).standard_normal(4001) * max(position_noise, 1e-30)
        own = float(np.std(smooth_velocity(w, pr.T)[50:-50]))
        span = slice(pr.skip, len(pr.v1) - max(pr.skip, pr.tail + 1))

        def departure(lag: int) -> float:
            e = (pr.v1 - shift_forward(derived, lag))[span]
            return float(np.sqrt(np.mean(e * e))) if e.size else 0.0

        dep = departure(0)
        limit = VELOCITY_DEPARTURE * max(own, 1e-12)
        late = 0
        if dep > limit and pr.tail > 0:
            deps = [departure(k) for k in range(1, pr.tail + 1)]
            best = int(np.argmin(deps))
            late = best + 1 if deps[best] <= limit else 0
        if late:
            notes.append(f"{pr.name}: recorded velocity; the actuator position's derivative "
                         f"lags it by {late * pr.T * 1e3:.3g} ms (the resolver channel "
                         "logged late)")
        elif dep > limit:
            pr.v1 = derived
            pr.velocity_measured = False
            notes.append(f"{pr.name}: velocity from the actuator position; the recorded "
                         f"velocity departs from its derivative by {dep:.3g} m/s rms "
                         f"({dep / max(own, 1e-12):.0f}x the derivative's noise: a filtered "
                         "or lagging sensor)")
        else:
            notes.append(f"{pr.name}: recorded velocity")
    return notes


def resolver_step(preps: Sequence[Prepared]) -> float:
    """The actuator position's resolution [m] as recorded (:func:`recorded_step`)."""
    return recorded_step([pr.x1 for pr in preps])


def recorded_step(channels: Sequence[np.ndarray]) -> float:
    """A channel's resolution as recorded (one array per recording): its smallest non-zero
    step (the model need not know its sensor's resolution; the recording shows it). 0 when
    it is not visibly quantised (its steps vary more than 1 % around the smallest)."""
    steps = []
    for a in channels:
        d = np.abs(np.diff(a))
        d = d[d > 0]
        if d.size:
            steps.append(float(np.min(d)))
    if not steps:
        return 0.0
    q = min(steps)
    d = np.abs(np.diff(channels[0]))
    d = d[d > 0]
    # quantised: every step a whole multiple of q
    k = d / q
    return q if np.all(np.abs(k - np.round(k)) < 0.01) else 0.0
