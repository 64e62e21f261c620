"""Fitting candidate effects on held-in blocks, with uncertainties.

The fit works on the subsystem relations (:mod:`.residuals`), not on closed-loop
re-simulations: a relation is evaluated in milliseconds (vectorised numpy; the gear-backlash
motor model and the controller re-run are short Python loops), so a candidate with its
re-estimated linear parameters is fitted by bounded least squares in well under a second.
Each relation's residual is divided by its expected noise rms, so relations of different
units combine and a correct model leaves unit-variance residuals.

Uncertainty (ci95)
------------------
* continuous parameters: Gauss-Newton covariance ``s^2 (J^T J)^-1`` at the optimum, with
  ``s^2`` the residual variance and inflated by the residual's integrated autocorrelation
  time (coloured residuals carry fewer independent samples); log-scaled parameters get the
  interval in log space (asymmetric);
* whole-period delays and backlash widths: profile of the held-in cost over the parameter,
  the set where it rises by less than ``3.84 s^2 tau``;
* break-away friction: spread over the break-away events (Student t).

Contract parameters that are functions of fit-space ones get their interval by the delta
method.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy.optimize import least_squares

from tvc_estimator.diagnosis import residuals as R
from tvc_estimator.diagnosis.library import Candidate, Param, contract_parameters

CHI2_95 = 3.841
MESH_DAMPING = 0.05     # tvc_plant_sim.structure: gear-mesh contact damping ratio
IMPACT_STEPS = 8        # intervals an impact lasts before the contact counts as settled
GAP_SMOOTH = 5          # intervals: smoothing of the screw acceleration (contact test)


# ------------------------------------------------------------------------------------------
# the gear-backlash motor model (a hybrid of contact and free flight, driven by measurements)
# ------------------------------------------------------------------------------------------

_GEAR_CACHE: Dict[Tuple, Tuple[np.ndarray, np.ndarray]] = {}


def gear_motor_model(pr: R.Prepared, p, width: float, current_offset: float = 0.0
                     ) -> Tuple[np.ndarray, np.ndarray]:
    """Motor current and motor velocity with play of ``width`` between motor and screw.

    A hybrid model driven by the recorded voltage command and the measured screw motion
    (the resolver is on the screw): the motor's electrics ``L I' = V - R I - k_b v_m / N``
    are integrated throughout; in contact the motor moves with the screw (``v_m = v1``); the
    contact opens when the force the motor would pass to the screw,
    ``k_t I/N - b1 v1 - m_m a1``, reverses; the motor (``m_m = f m1``, damping b1, the
    model current's force - noise-free, unlike the measured current) then flies free until
    it meets the other flank (inelastic). The recording starts with the motor in the middle
    of the play, as the simulator's initial state. Returns ``(I_model, v_m)`` at samples.
    """
    key = (id(pr), width, p.R, p.L, p.k_b, p.N, p.k_t, p.b1, p.m1, p.gear_motor_fraction,
           p.voltage_limit, p.actuation_delay, p.coulomb_friction, current_offset)
    if key in _GEAR_CACHE:
        return _GEAR_CACHE[key]
    if len(_GEAR_CACHE) > 64:
        _GEAR_CACHE.clear()
    f = p.gear_motor_fraction
    m_m = f * p.m1
    m_s = p.m1 - m_m
    T = pr.T
    kf = p.k_t / p.N
    kbN = p.k_b / p.N
    a = math.exp(-p.R * T / p.L)
    c = (1.0 - a) / p.R
    V = np.clip(pr.V, -p.voltage_limit, p.voltage_limit) if pr.V is not None else \
        np.zeros(pr.n)
    V = R._shift_back(V, int(round(p.actuation_delay / T)))
    a_s = np.diff(pr.v1) / T
    a_s = R._moving_average(a_s, GAP_SMOOTH)
    V_l = V.tolist()
    vs_l = pr.v1.tolist()
    a_raw = (np.diff(pr.v1) / T).tolist()
    Ft = R.true_load_force(pr, p) if (pr.Ft is not None and pr.attached) else np.zeros(pr.n)
    Ft_l = (0.5 * (Ft[:-1] + Ft[1:])).tolist()
    dx_l = (0.5 * (pr.v1[:-1] + pr.v1[1:]) * T).tolist() if pr.velocity_measured else \
        np.diff(pr.x1).tolist()
    b1 = p.b1
    fc = p.coulomb_friction
    h = 0.5 * width
    n = pr.n
    from scipy.signal import lfilter

    I_out = np.empty(n)
    vm_out = np.empty(n)
    I = float(pr.I[0]) - current_offset
    vm = vs_l[0]
    g = 0.0
    # phase: 0 free flight; +-1 pinned contact on that flank; +-2 impact on that flank (the
    # mesh force is then what the measured screw acceleration and load need)
    phase = 0
    impact_steps = 0
    hyst = getattr(pr, "gap_hysteresis", 0.0)
    I_out[0], vm_out[0] = I, vm
    # pinned stretches are integrated in bulk: the electrics are linear there
    vbar_all = 0.5 * (pr.v1[:-1] + pr.v1[1:])
    u_all = c * (V[:-1] - kbN * vbar_all)
    fc_base = -b1 * pr.v1[:-1] - m_m * a_s        # contact force without the motor's
    CHUNK = 2048
    k = 0
    while k < n - 1:
        if phase in (1, -1):
            j1 = min(n - 1, k + CHUNK)
            seq, _ = lfilter([1.0], [1.0, -a], u_all[k:j1], zi=[a * I])
            Iseq = np.r_[I, seq]                 # I at k .. j1
            Fc = kf * Iseq[:-1] + fc_base[k:j1]
            bad = np.flatnonzero(phase * Fc < -hyst)
            if bad.size == 0:
                I_out[k + 1:j1 + 1] = seq
                vm_out[k + 1:j1 + 1] = pr.v1[k + 1:j1 + 1]
                I = float(seq[-1])
                k = j1
                continue
            i = int(bad[0])
            if i > 0:
                I_out[k + 1:k + i + 1] = seq[:i]
                vm_out[k + 1:k + i + 1] = pr.v1[k + 1:k + i + 1]
                I = float(seq[i - 1])
                k += i
            phase = 0
            vm = vs_l[k]
        fr = (fc if vm > 0 else -fc if vm < 0 else 0.0) if fc > 0 else 0.0
        if phase == 0:
            mesh = 0.0
        else:
            mesh = m_s * a_raw[k] + Ft_l[k]
            if (phase > 0 and mesh < 0) or (phase < 0 and mesh > 0):
                mesh = 0.0
        am = (kf * I - b1 * vm - fr - mesh) / m_m
        vm_mid = vm + 0.5 * am * T
        I_new = a * I + c * (V_l[k] - kbN * vm_mid)
        am = (kf * 0.5 * (I + I_new) - b1 * vm_mid - fr - mesh) / m_m
        vm_new = vm + am * T
        g += 0.5 * (vm + vm_new) * T - dx_l[k]
        I, vm = I_new, vm_new
        if phase == 0:
            if g >= h:
                phase, impact_steps = 2, 0
            elif g <= -h:
                phase, impact_steps = -2, 0
        else:
            impact_steps += 1
            wall = 1.0 if phase > 0 else -1.0
            if wall * g < h or wall * (vm - vs_l[k + 1]) < 0:
                phase = 0                       # bounced off the flank
                if wall * g > h:
                    g = wall * h
            elif impact_steps >= IMPACT_STEPS:
                phase = int(wall)               # settled: pinned contact
                g = wall * h
                vm = vs_l[k + 1]
        I_out[k + 1] = I
        vm_out[k + 1] = vm
        k += 1
    out = (I_out, vm_out)
    _GEAR_CACHE[key] = out
    return out


def gear_backlash_residual(pr: R.Prepared, p, mt: R.MechanicsTerms, r: np.ndarray,
                           width: float, current_offset: float = 0.0) -> np.ndarray:
    """Mechanics residual with play of ``width`` between motor and screw: the momentum
    balance of motor and screw together, ``m_m a_m + m_s a_s = k_t I/N - b1 v_m - F_t`` (the
    mesh force is internal), with the motor's motion from :func:`gear_motor_model`. ``r`` is
    the rigid balance ``k_t I/N - b1 v1 - F_t - m1 a1 - friction``."""
    f = p.gear_motor_fraction
    m_m = f * p.m1
    T = pr.T
    _, vm = gear_motor_model(pr, p, width, current_offset)
    # (the mesh's compliance in contact, ~7 um at full force, is not modelled: a correction
    # from the model's contact force made the relation worse, not better)
    a_m = np.diff(vm) / T
    a_s = np.diff(pr.v1) / T
    vm_bar = 0.5 * (vm[:-1] + vm[1:])
    return r - p.b1 * (vm_bar - mt.v) - m_m * (a_m - a_s)


# ------------------------------------------------------------------------------------------
# the fitting context: prepared recordings, held-in/out masks, noise levels, caches
# ------------------------------------------------------------------------------------------

class Context:
    """Recordings prepared for the relations, the held-in / held-out split and noise levels.

    Parameters
    ----------
    preps : the prepared recordings (:func:`residuals.prepare`).
    plant, ctrl : the model being diagnosed (its linear part is the starting point).
    block : held-out block length [s]; blocks alternate held-in / held-out per recording.
    holdout : ``"blocks"`` (default) or ``"recordings"`` (every second recording held out).
    """

    def __init__(self, preps: Sequence[R.Prepared], plant, ctrl, block: float = 0.3,
                 holdout: str = "blocks"):
        self.preps = list(preps)
        self.plant, self.ctrl = plant, ctrl
        self.block = block
        self.holdout = holdout
        self.period = self.preps[0].T
        self._ctrl_cache: Dict[Tuple[int, Tuple], np.ndarray] = {}
        self._offset_cache: Dict[Tuple, float] = {}
        self._noise_cache: Dict[Tuple, float] = {}
        self.available = self._available()
        self.resolver_step = resolver_step(self.preps)
        self.noise = self._noise()
        self.sigma = {k: math.sqrt(max(v, 1e-30)) for k, v in self.noise.variance.items()}
        self.sigma["controller"] = 1e-3     # an exact relation: 1 mA is a real difference
        for pr in self.preps:
            pr.mech_noise = self.sigma.get("actuator_mechanics", 0.0)
            # the contact force is computed from the model current (noise-free); a small
            # hysteresis keeps it from chattering on the screw acceleration's quantisation
            pr.gap_hysteresis = 5.0

    # ---------------------------------------------------------------- split
    def masks(self, i: int, t: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        pr = self.preps[i]
        if self.holdout == "recordings" and len(self.preps) > 1:
            out = (i % 2) == 1
            return np.full(len(t), not out), np.full(len(t), out)
        return R.block_masks(t, pr.t[0], self.block)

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
        return [s for s in R.SUBSYSTEMS if s in have]

    def _noise(self) -> R.NoiseLevels:
        nl = R.noise_levels(self.preps, self.plant)
        self.pot_fusion = []
        for pr in self.preps:
            if (pr.x2 is not None and pr.Ft is not None and pr.attached
                    and pr.plant.spring_rate * nl.pendulum_position
                    > R.POT_FUSION_MIN * nl.load):
                pr.x2_smoothed, sd = R.smoothed_pendulum_position(
                    pr, pr.plant, nl.pendulum_position, nl.load)
                self.pot_fusion.append((pr.name, sd))
        # better: from the white residuals of the electrics and transmission relations
        cur, load = [], []
        for pr in self.preps:
            off = 0.0
            rel = R.electrics(pr, pr.plant, off)
            if rel is not None:
                cur.append(R._diff_sigma(rel.r[rel.valid]))
            rel = R.transmission(pr, pr.plant)
            if rel is not None:
                load.append(R._diff_sigma(rel.r[rel.valid]))
        sI = float(np.median(cur)) if cur else nl.current
        sF = float(np.median(load)) if load else nl.load
        p = self.plant
        kf = p.k_t / p.N
        nl.current, nl.load = sI, sF
        nl.variance["motor_electrics"] = max(sI ** 2, 1e-12)
        raw = max(0.5 * (kf ** 2 * sI ** 2 + sF ** 2), 1e-6)
        nl.variance["actuator_mechanics_raw"] = raw
        w0 = R.current_mean_weight(p, self.period)
        nl.variance["actuator_mechanics"] = max(
            kf ** 2 * sI ** 2 * R.lowpass_noise_factor(self.period, w0)
            + sF ** 2 * R.lowpass_noise_factor(self.period, 0.5), 1e-6)
        nl.variance["transmission"] = max(sF ** 2, 1e-6)
        nl.variance["pendulum"] = max(R.pendulum_noise_variance(
            p, self.period, sF, nl.pendulum_position, (0.0, 0.0, 0.0)), 1e-6)
        return nl

    # ---------------------------------------------------------------- relations
    def current_offset(self, plant) -> float:
        """Current-sensor dc offset (a nuisance): mean electrics residual, held-in."""
        key = (plant.R, plant.L, plant.k_b, plant.N, plant.voltage_limit,
               plant.actuation_delay)
        if key in self._offset_cache:
            return self._offset_cache[key]
        num, cnt = 0.0, 0
        for i, pr in enumerate(self.preps):
            p = R.rig_plant(plant, pr.inputs.rig)
            rel = R.electrics(pr, p, 0.0)
            if rel is None:
                continue
            m_in, _ = self.masks(i, rel.t)
            sel = rel.valid & m_in
            num += float(np.sum(rel.r[sel]))
            cnt += int(sel.sum())
        off = num / cnt if cnt else 0.0
        self._offset_cache[key] = off
        return off

    def controller_prediction(self, i: int, ctrl) -> Optional[np.ndarray]:
        key = (i, tuple(sorted(ctrl.to_mapping().items())))
        if key not in self._ctrl_cache:
            self._ctrl_cache[key] = R.controller_prediction(self.preps[i], ctrl)
        return self._ctrl_cache[key]

    def relation(self, i: int, subsystem: str, plant, ctrl, offset: float
                 ) -> Optional[R.Relation]:
        pr = self.preps[i]
        p = R.rig_plant(plant, pr.inputs.rig)
        if subsystem == "motor_electrics":
            return R.electrics(pr, p, offset)
        if subsystem == "actuator_mechanics":
            return R.mechanics(pr, p, offset)
        if subsystem == "transmission":
            return R.transmission(pr, p)
        if subsystem == "pendulum":
            return R.pendulum(pr, p)
        if subsystem == "controller":
            if pr.Ic is None:
                return None
            return R.controller_relation(pr, ctrl, self.controller_prediction(i, ctrl))
        raise KeyError(subsystem)

    def relations(self, plant, ctrl, subsystems: Sequence[str]
                  ) -> Dict[str, List[Tuple[int, R.Relation]]]:
        offset = self.current_offset(plant)
        out: Dict[str, List[Tuple[int, R.Relation]]] = {}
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

    def vector(self, plant, ctrl, subsystems: Sequence[str], part: str = "in"
               ) -> np.ndarray:
        """Noise-normalised residuals of ``subsystems`` over the held-in or held-out part."""
        chunks = []
        for s, rows in self.relations(plant, ctrl, subsystems).items():
            sig = self.sigma.get(s, 1.0)
            for i, rel in rows:
                m_in, m_out = self.masks(i, rel.t)
                sel = rel.valid & (m_in if part == "in" else m_out if part == "out"
                                   else np.ones_like(m_in))
                chunks.append(rel.r[sel] / sig)
        return np.concatenate(chunks) if chunks else np.zeros(0)

    def relation_scale(self, i: int, subsystem: str) -> Optional[np.ndarray]:
        """The measured quantity a relation's residual is compared with, in its unit: the
        load-cell force (transmission, pendulum: the force that drives it), the motor
        current (electrics, A), its force k_t I / N (actuator mechanics), the current
        command (controller)."""
        pr = self.preps[i]
        if subsystem in ("transmission", "pendulum"):
            return pr.Ft
        if subsystem == "motor_electrics":
            return pr.I
        if subsystem == "actuator_mechanics":
            return pr.plant.k_t / pr.plant.N * pr.I
        if subsystem == "controller":
            return pr.Ic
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
        (:func:`residuals.pendulum_noise_variance`); a fit or a test that compares sums of
        squares subtracts this, so that no mode is fitted to the noise it shapes.
        """
        if "pendulum" not in subsystems or "pendulum" not in self.available:
            return 0.0
        total = 0.0
        sig2 = self.sigma["pendulum"] ** 2
        for i, pr in enumerate(self.preps):
            if pr.x2 is None:
                continue
            p = R.rig_plant(plant, pr.inputs.rig)
            if not p.mode_frequency > 0:
                continue
            key = (p.mode_frequency, p.mode_damping, p.mode_mass_ratio, p.m2, p.b2, p.k2,
                   p.attachment, p.brace_stiffness, pr.T)
            if key not in self._noise_cache:
                sF, sx = self.noise.load, self.noise.pendulum_position
                v1 = R.pendulum_noise_variance(p, pr.T, sF, sx)
                v0 = R.pendulum_noise_variance(p, pr.T, sF, sx, (0.0, 0.0, 0.0))
                self._noise_cache[key] = v1 - v0
            t = pr.t[1:-1]
            m_in, m_out = self.masks(i, t)
            sel = (m_in if part == "in" else m_out).copy()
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
            sig = self.sigma.get(s, 1.0)
            for i, rel in rows:
                m_in, m_out = self.masks(i, rel.t)
                sel = rel.valid & (m_in if part == "in" else m_out)
                out.append((s, i, rel.r[sel] / sig))
        return out


def resolver_step(preps: Sequence[R.Prepared]) -> float:
    """The actuator position's resolution [m] as recorded: its smallest non-zero step (the
    model need not know its sensor's resolution; the recording shows it). 0 when the
    position is not visibly quantised (its steps vary more than 1 % around the smallest)."""
    steps = []
    for pr in preps:
        d = np.abs(np.diff(pr.x1))
        d = d[d > 0]
        if d.size:
            steps.append(float(np.min(d)))
    if not steps:
        return 0.0
    q = min(steps)
    d = np.abs(np.diff(preps[0].x1))
    d = d[d > 0]
    # quantised: every step a whole multiple of q
    k = d / q
    return q if np.all(np.abs(k - np.round(k)) < 0.01) else 0.0


# ------------------------------------------------------------------------------------------
# fitting
# ------------------------------------------------------------------------------------------

@dataclass
class FitResult:
    candidates: List[Candidate]
    params: List[Param]
    x: np.ndarray                       # fit-space values (integers in periods)
    cov: Optional[np.ndarray]           # covariance of x (None: not available)
    ci: List[Optional[Tuple[float, float]]]   # per fit-space param, in its field's units
    plant: Any
    ctrl: Any
    cost_in: float                      # held-in sum of squares (normalised)
    n_in: int
    tau: float
    extra: Dict[str, Any] = field(default_factory=dict)

    def value(self, field_name: str) -> Optional[float]:
        for p, v in zip(self.params, self.x):
            if p.field == field_name:
                return float(v)
        return None


def active_params(cands: Sequence[Candidate], plant) -> List[Param]:
    """The joint fit-space parameters (unique fields; Coulomb asymmetry only with Coulomb)."""
    seen = set()
    out = []
    coulomb_on = plant.coulomb_friction > 0 or any(c.name == "coulomb_friction" for c in cands)
    for c in cands:
        for p in c.all_params:
            if p.field == "coulomb_asymmetry" and not coulomb_on:
                continue
            key = (p.on, p.field)
            if key in seen:
                continue
            seen.add(key)
            out.append(p)
    return out


def apply_params(plant, ctrl, cands: Sequence[Candidate], params: Sequence[Param],
                 x: Sequence[float], period: float, extra: Optional[Dict[str, Any]] = None):
    pc: Dict[str, Any] = {}
    cc: Dict[str, Any] = {}
    for c in cands:
        pc.update(dict(c.fixed))
    for p, v in zip(params, x):
        v = float(v)
        if p.kind == "integer":
            v = float(int(round(v))) * period
        (pc if p.on == "plant" else cc)[p.field] = v
    if extra:
        pc.update(extra)
    if "static_friction" in pc and "coulomb_friction" in pc:
        if pc["static_friction"] <= pc["coulomb_friction"]:
            pc["static_friction"] = 0.0
    elif "coulomb_friction" in pc and plant.static_friction and \
            plant.static_friction < pc["coulomb_friction"]:
        pc["static_friction"] = 0.0
    new_plant = plant.with_(**pc) if pc else plant
    new_ctrl = ctrl.replace(**cc).validate() if cc else ctrl
    return new_plant, new_ctrl


def _to_u(p: Param, v: float) -> float:
    return math.log(max(v, p.lo)) if p.kind == "log" else float(v)


def _from_u(p: Param, u: float) -> float:
    return math.exp(u) if p.kind == "log" else float(u)


def _scale(p: Param, v: float) -> float:
    if p.kind == "log":
        return 1.0
    return max(abs(v), 1e-3 * max(abs(p.lo), abs(p.hi), 1e-12), 1e-12)


def breakaway_force(ctx: Context, plant, min_stuck: int = 8
                    ) -> Tuple[Optional[float], Optional[Tuple[float, float]], int]:
    """Break-away (static) friction from the held-in stick-to-slide events (Student-t ci).

    At the instant a stuck actuator breaks away, the net force on it (motor force minus
    load) equals the break-away force. The measured current is no good for this instant:
    the current loop turns the sensor's noise into a real current ripple, whose peaks break
    the stick early, and the measurement noise hides them. The motor current predicted from
    the recorded voltage command (the electrics relation) carries the ripple and not the
    sensor noise; the load force is smoothed over 2 ms (it changes slowly while stuck)."""
    from scipy.stats import t as student

    offset = ctx.current_offset(plant)
    values = []
    for i, pr in enumerate(ctx.preps):
        if pr.V is None:
            continue
        p = R.rig_plant(plant, pr.inputs.rig)
        mt = R.mechanics_terms(pr, p, offset)
        if mt is None:
            continue
        m_in, _ = ctx.masks(i, mt.t)
        I_true = R.electrics_prediction(pr, p, offset)
        Ft = R.true_load_force(pr, p) if (pr.Ft is not None and pr.attached) else \
            np.zeros(pr.n)
        Ft = R._moving_average(Ft, 9)
        net = p.k_t / p.N * I_true - Ft
        stuck = mt.stuck
        edges = np.flatnonzero(np.diff(stuck.astype(int)) == -1)   # last stuck interval
        for e in edges:
            if e < pr.skip or e + 2 >= pr.n or not m_in[e]:
                continue
            if not stuck[max(0, e - min_stuck + 1):e + 1].all():
                continue
            values.append(abs(float(net[e + 1])))
    if len(values) < 2:
        return None, None, len(values)
    v = np.asarray(values)
    m = float(np.mean(v))
    s = float(np.std(v, ddof=1)) / math.sqrt(len(v))
    q = float(student.ppf(0.975, len(v) - 1))
    return m, (m - q * s, m + q * s), len(v)


def fit(ctx: Context, plant, ctrl, cands: Sequence[Candidate],
        start: Optional[Dict[str, float]] = None, subsystems: Optional[Sequence[str]] = None
        ) -> FitResult:
    """Fit ``cands`` jointly (with their linked linear parameters) on the held-in blocks of
    their relations, starting from ``plant``/``ctrl`` (and ``start`` field values)."""
    cands = list(cands)
    params = active_params(cands, plant)
    subs = list(subsystems) if subsystems else sorted({s for c in cands for s in c.relations})
    subs = [s for s in subs if s in ctx.available]
    T = ctx.period
    x0 = []
    for p in params:
        cur = getattr(plant if p.on == "plant" else ctrl, p.field)
        if start and p.field in start:
            cur = start[p.field]
        if p.kind == "integer":
            cur = cur / T if cur and cur < 1 else cur
        if not (isinstance(cur, (int, float)) and math.isfinite(cur) and p.lo <= cur <= p.hi):
            cur = {"log": math.sqrt(p.lo * p.hi)}.get(p.kind, max(p.lo, min(p.hi, 0.0)))
        x0.append(float(cur))
    extra: Dict[str, Any] = {}
    names = {c.name for c in cands}

    # ---- special forms --------------------------------------------------------------
    if "saturation" in names and any(c.variant == "current" for c in cands):
        lim = current_limit_estimate(ctx, ctrl)
        if lim is not None:
            for j, p in enumerate(params):
                if p.field == "current_limit":
                    x0[j] = lim
    if "coulomb_friction" in names:
        fs, fs_ci, n_ev = breakaway_force(ctx, plant)
        extra_info = {"static": fs, "static_ci": fs_ci, "breakaway_events": n_ev}
    else:
        extra_info = {}

    def model(x):
        ex = dict(extra)
        if "coulomb_friction" in names and extra_info.get("static") is not None:
            ex["static_friction"] = float(extra_info["static"])
        return apply_params(plant, ctrl, cands, params, x, T, ex)

    # a mode shapes the noise it passes: the cost is the sum of squares less the noise
    # energy the mode adds (Context.noise_correction), carried by one pseudo-residual
    pseudo = "unmodeled_mode" in names and "pendulum" in subs
    pseudo_top = 1e8

    def cost_vec(x):
        try:
            p_, c_ = model(x)
        except ValueError:
            return None
        v = ctx.vector(p_, c_, subs, "in")
        if pseudo:
            corr = ctx.noise_correction(p_, subs, "in")
            v = np.r_[v, math.sqrt(max(pseudo_top - corr, 0.0))]
        return v

    # integer parameters and non-smooth ones (widths): grid first
    grid_idx = [j for j, p in enumerate(params) if p.kind == "integer" or (
        p.kind == "log" and p.field in ("gear_backlash", "mount_backlash"))]
    profile: Dict[int, List[Tuple[float, float]]] = {}
    fixed_mask = np.zeros(len(params), dtype=bool)
    x = np.array(x0, dtype=float)
    for j in grid_idx:
        p = params[j]
        if p.kind == "integer":
            # coarse (roughly log-spaced) first, then every integer around the best
            coarse = sorted({int(round(v)) for v in np.exp(np.linspace(
                math.log(max(p.lo, 1)), math.log(p.hi), 12))} | {int(p.lo)})
            values = np.array(coarse, dtype=float)
        else:
            values = np.exp(np.linspace(math.log(p.lo), math.log(p.hi), 25))
        rows = []

        def cost_at(v):
            xx = x.copy()
            xx[j] = v
            vec = cost_vec(xx)
            return None if vec is None else float(vec @ vec)

        for v in values:
            c = cost_at(float(v))
            if c is not None:
                rows.append((float(v), c))
        if not rows:
            continue
        best = min(rows, key=lambda r: r[1])
        if p.kind == "integer":
            done = {v for v, _ in rows}
            k0 = int(best[0])
            for v in range(max(int(p.lo), k0 - 4), min(int(p.hi), k0 + 4) + 1):
                if float(v) not in done:
                    c = cost_at(float(v))
                    if c is not None:
                        rows.append((float(v), c))
            best = min(rows, key=lambda r: r[1])
        if p.kind != "integer":
            # golden-section refinement in log width between the best point's neighbours
            from scipy.optimize import minimize_scalar

            k = [v for v, _ in rows].index(best[0])
            lo_v = rows[max(0, k - 1)][0]
            hi_v = rows[min(len(rows) - 1, k + 1)][0]
            if hi_v > lo_v:
                res = minimize_scalar(lambda u: cost_at(math.exp(u)) or 1e300,
                                      bounds=(math.log(lo_v), math.log(hi_v)),
                                      method="bounded", options={"xatol": 2e-3, "maxiter": 16})
                v = math.exp(float(res.x))
                c = cost_at(v)
                if c is not None:
                    rows.append((v, c))
                    if c < best[1]:
                        best = (v, c)
            # a fine profile around the optimum for the interval
            for f_ in (0.9, 0.95, 0.98, 1.02, 1.05, 1.1):
                c = cost_at(best[0] * f_)
                if c is not None:
                    rows.append((best[0] * f_, c))
        x[j] = best[0]
        profile[j] = sorted(rows)
        fixed_mask[j] = True
    if "unmodeled_mode" in names:
        x = _mode_grid(ctx, plant, ctrl, cands, params, x, subs, T, extra)
    if "saturation" in names and any(c.variant == "voltage" for c in cands):
        x = _voltage_grid(ctx, plant, ctrl, cands, params, x, subs, T)

    # ---- continuous refinement ------------------------------------------------------
    free = [j for j in range(len(params)) if not fixed_mask[j]]
    cov = None
    if "saturation" in names and any(c.variant == "current" for c in cands):
        free = [j for j in free if params[j].field != "current_limit"]
    if free:
        u0 = np.array([_to_u(params[j], x[j]) for j in free])
        scale = np.array([_scale(params[j], x[j]) for j in free])
        lo = np.array([_to_u(params[j], params[j].lo) for j in free])
        hi = np.array([_to_u(params[j], params[j].hi) for j in free])
        u0 = np.clip(u0, lo, hi)
        n0 = len(cost_vec(x))

        def fun(z):
            xx = x.copy()
            for k, j in enumerate(free):
                xx[j] = _from_u(params[j], z[k] * scale[k] if params[j].kind != "log"
                                else z[k])
            v = cost_vec(xx)
            if v is None or len(v) != n0:
                return np.full(n0, 1e6)
            return v

        z0 = np.array([u0[k] / scale[k] if params[free[k]].kind != "log" else u0[k]
                       for k in range(len(free))])
        zlo = np.array([lo[k] / scale[k] if params[free[k]].kind != "log" else lo[k]
                        for k in range(len(free))])
        zhi = np.array([hi[k] / scale[k] if params[free[k]].kind != "log" else hi[k]
                        for k in range(len(free))])
        diff_step = [1e-3 if params[j].kind == "log" else 1e-4 for j in free]
        try:
            # the pseudo-residual's constant inflates the cost ~1e8: a relative ftol must be
            # that much smaller to stop on the same change of the sum of squares
            res = least_squares(fun, z0, bounds=(zlo, zhi), x_scale="jac", diff_step=diff_step,
                                max_nfev=60 * (len(free) + 1), method="trf",
                                ftol=1e-8 * (1e-4 if pseudo else 1.0))
            z = res.x
            J = res.jac
        except (ValueError, np.linalg.LinAlgError):
            z, J = z0, None
        for k, j in enumerate(free):
            x[j] = _from_u(params[j], z[k] * scale[k] if params[j].kind != "log" else z[k])
        if J is not None:
            r_final = fun(z)
            if pseudo:
                r_final = r_final[:-1]
            # the held-in cost is piecewise smooth (stick masks, clip limits switch samples):
            # a Jacobian over finite, not infinitesimal, steps
            Jc = np.empty((len(r_final), len(free)))
            for kk, j in enumerate(free):
                hstep = 0.01 if params[j].kind == "log" else 0.01 * max(abs(z[kk]), 1e-3)
                zp, zm = z.copy(), z.copy()
                zp[kk] += hstep
                zm[kk] -= hstep
                zp = np.minimum(zp, zhi)
                zm = np.maximum(zm, zlo)
                span = zp[kk] - zm[kk]
                Jc[:, kk] = ((fun(zp) - fun(zm))[:len(r_final)] / span if span > 0
                             else 0.0)
            J = Jc
            dof = max(1, len(r_final) - len(free))
            s2 = float(r_final @ r_final) / dof
            tau = R.integrated_time(r_final)
            try:
                cz = np.linalg.pinv(J.T @ J) * s2 * tau
                D = np.diag([scale[k] if params[free[k]].kind != "log" else 1.0
                             for k in range(len(free))])
                cov_u = D @ cz @ D
                cov = np.full((len(params), len(params)), np.nan)
                for a, ja in enumerate(free):
                    for b, jb in enumerate(free):
                        cov[ja, jb] = cov_u[a, b]
            except np.linalg.LinAlgError:
                cov = None
    p_fit, c_fit = model(x)
    vec = ctx.vector(p_fit, c_fit, subs, "in")
    cost = float(vec @ vec)
    n_in = len(vec)
    dof = max(1, n_in - len(params))
    s2 = cost / dof
    tau = R.integrated_time(vec) if n_in else 1.0
    ci: List[Optional[Tuple[float, float]]] = []
    for j, p in enumerate(params):
        iv = _interval(p, x[j], cov[j, j] if cov is not None and np.isfinite(
            cov[j, j]) else None, profile.get(j), s2 * tau, T)
        ci.append(_with_systematic(iv, x[j], width_systematic(p.field, x[j],
                                                              ctx.resolver_step)))
    out = FitResult(cands, params, x, cov, ci, p_fit, c_fit, cost, n_in, tau,
                    extra=dict(extra_info))
    out.extra["subsystems"] = subs
    return out


#: Systematic (type B) allowances of the backlash widths, combined in quadrature with the
#: statistical interval: the resolver resolves x1 to q = lead / 2^bits, and a play is seen
#: through x1 (a quarter count, the rms error of averaging a quantised edge); the gear model
#: leaves out the mesh's compliance in contact (~7 um at full force), which shortens the
#: fitted play by a few per cent (3 %; the benchmark's gear cases err by -2 to -7 %).
WIDTH_QUANTISATION_SHARE = 0.25
GEAR_COMPLIANCE_SHARE = 0.03


def width_systematic(field_name: str, value: float, resolver_step: float) -> float:
    """Standard systematic uncertainty [m] of a fitted play (0 for other parameters);
    ``resolver_step`` is the recordings' x1 resolution (:attr:`Context.resolver_step`)."""
    if field_name not in ("gear_backlash", "mount_backlash"):
        return 0.0
    s = (WIDTH_QUANTISATION_SHARE * resolver_step) ** 2
    if field_name == "gear_backlash":
        s += (GEAR_COMPLIANCE_SHARE * value) ** 2
    return math.sqrt(s)


def _with_systematic(iv: Optional[Tuple[float, float]], value: float, sys_sd: float
                     ) -> Optional[Tuple[float, float]]:
    if iv is None or not sys_sd > 0:
        return iv
    half = 1.96 * sys_sd
    lo = value - math.hypot(value - iv[0], half)
    hi = value + math.hypot(iv[1] - value, half)
    return (max(lo, 0.0), hi)


def _interval(p: Param, value: float, var_u: Optional[float],
              profile: Optional[List[Tuple[float, float]]], s2tau: float, T: float
              ) -> Optional[Tuple[float, float]]:
    """ci95 in the field's units (integers: periods converted to seconds)."""
    if p.kind == "integer" and profile:
        best = min(c for _, c in profile)
        ok = [v for v, c in profile if c <= best + CHI2_95 * s2tau]
        lo_n, hi_n = min(ok), max(ok)
        return ((lo_n - 0.5) * T if lo_n > 0 else 0.0, (hi_n + 0.5) * T)
    if var_u is not None and var_u >= 0:
        sd = math.sqrt(var_u)
        if p.kind == "log":
            return (value * math.exp(-1.96 * sd), value * math.exp(1.96 * sd))
        return (value - 1.96 * sd, value + 1.96 * sd)
    if profile:
        best = min(c for _, c in profile)
        ok = [v for v, c in profile if c <= best + CHI2_95 * s2tau]
        if len(ok) > 1:
            return (min(ok), max(ok))
        # the profile's grid is coarser than the interval: curvature of a parabola in
        # log(value) through the points near the optimum
        pts = [(math.log(v), c) for v, c in profile
               if v > 0 and abs(math.log(v / value)) <= 0.12]
        if len(pts) >= 3:
            u = np.array([q[0] for q in pts]) - math.log(value)
            cc = np.array([q[1] for q in pts])
            A = np.c_[u ** 2, u, np.ones_like(u)]
            coef, *_ = np.linalg.lstsq(A, cc, rcond=None)
            if coef[0] > 0:
                sd = math.sqrt(s2tau / coef[0])
                return (value * math.exp(-1.96 * sd), value * math.exp(1.96 * sd))
        return (min(ok), max(ok))
    return None


def _mode_grid(ctx, plant, ctrl, cands, params, x, subs, T, extra):
    """Start values of the mode: a coarse (f, zeta, ratio) grid on the exact relation.

    The relation ``m2 a2 = H f_net`` (:func:`residuals.mode_force_filter`) is evaluated
    exactly at every grid point: any form linear in the ratio needs a regressor built from
    the pot's second difference or from the net force, and both share their noise with the
    residual they would explain (errors in variables: a mode fitted to noise). The low-pass
    commutes with ``H``, so the forces and accelerations are low-passed once.
    """
    from scipy.signal import lfilter

    jf = next(j for j, p in enumerate(params) if p.field == "mode_frequency")
    jz = next(j for j, p in enumerate(params) if p.field == "mode_damping")
    jr = next(j for j, p in enumerate(params) if p.field == "mode_mass_ratio")
    base_plant, _ = apply_params(plant, ctrl, [c for c in cands if c.name != "unmodeled_mode"],
                                 [p for p in params if not p.field.startswith("mode_")],
                                 [v for p, v in zip(params, x) if not p.field.startswith("mode_")],
                                 T, extra)
    terms = []
    for i, pr in enumerate(ctx.preps):
        p = R.rig_plant(base_plant, pr.inputs.rig)
        tt = R.pendulum_terms(pr, p)
        if tt is None:
            continue
        t, _, a2, _, f_net = tt
        m_in, _ = ctx.masks(i, t)
        sel = m_in.copy()
        sel[:pr.skip] = False
        if pr.skip:
            sel[-pr.skip:] = False
        terms.append((R.lowpass(f_net, pr.T, R.PENDULUM_BAND),
                      R.lowpass(p.m2 * a2, pr.T, R.PENDULUM_BAND), sel, p))
    if not terms:
        return x
    sF, sx = ctx.noise.load, ctx.noise.pendulum_position
    v0: Dict[Any, float] = {}

    def noise_added(p, f, z, ratio):
        key = (p.m2, p.b2, p.k2, p.attachment, p.brace_stiffness)
        if key not in v0:
            v0[key] = R.pendulum_noise_variance(p, T, sF, sx, (0.0, 0.0, 0.0))
        return R.pendulum_noise_variance(p, T, sF, sx, (f, z, ratio)) - v0[key]

    best = (math.inf, x[jf], x[jz], x[jr])
    fs = 1.0 / T
    K = 2.0 * fs
    for f in np.exp(np.linspace(math.log(5.0), math.log(250.0), 40)):
        w = 2 * math.pi * f
        wp = 2 * fs * math.tan(w / (2 * fs)) if w / (2 * fs) < 1.5 else w
        for z in (0.006, 0.015, 0.035, 0.08, 0.2):
            num = [K * K + 2 * z * wp * K + wp * wp, 2 * wp * wp - 2 * K * K,
                   K * K - 2 * z * wp * K + wp * wp]
            for ratio in (0.002, 0.006, 0.02, 0.06, 0.15, 0.35, 0.7):
                m = 1.0 - ratio
                den = [m * K * K + 2 * z * wp * K + wp * wp, 2 * wp * wp - 2 * m * K * K,
                       m * K * K - 2 * z * wp * K + wp * wp]
                sse = 0.0
                for lf, la, sel, p in terms:
                    e = (lfilter(num, den, lf) - la)[sel]
                    sse += float(e @ e) - float(sel.sum()) * noise_added(p, f, z, ratio)
                if sse < best[0]:
                    best = (sse, f, z, ratio)
    x = x.copy()
    x[jf], x[jz], x[jr] = best[1], best[2], best[3]
    return x


def _voltage_grid(ctx, plant, ctrl, cands, params, x, subs, T):
    j = next(j for j, p in enumerate(params) if p.field == "voltage_limit")
    vmax = max((float(np.max(np.abs(pr.V))) for pr in ctx.preps if pr.V is not None),
               default=0.0)
    if vmax <= 0:
        return x
    rows = []
    for frac in np.linspace(0.3, 1.02, 37):
        xx = x.copy()
        xx[j] = frac * vmax
        try:
            p_, c_ = apply_params(plant, ctrl, cands, params, xx, T)
        except ValueError:
            continue
        v = ctx.vector(p_, c_, subs, "in")
        rows.append((float(v @ v), xx[j]))
    x = x.copy()
    x[j] = min(rows)[1]
    return x


def current_limit_estimate(ctx: Context, ctrl) -> Optional[float]:
    """The drive's current-command clamp, from plateaus of the recorded command."""
    peaks = []
    for pr in ctx.preps:
        if pr.Ic is None:
            continue
        a = np.abs(pr.Ic)
        m = float(a.max())
        if m <= 0:
            continue
        if int(np.sum(a >= m * (1 - 1e-9))) >= 4:
            peaks.append(m)
    if not peaks:
        return None
    return float(max(peaks))


def contract_with_ci(fr: FitResult, cand: Candidate) -> Dict[str, Dict[str, Any]]:
    """The contract parameters of ``cand`` with ci95 (delta method on the fit covariance)."""
    base = contract_parameters(cand, fr.plant, fr.ctrl,
                               breakaway_seen=fr.extra.get("static") is not None)
    out: Dict[str, Dict[str, Any]] = {}
    idx = {p.field: j for j, p in enumerate(fr.params)}
    for name, (value, unit) in base.items():
        ci = None
        if value is None:
            out[name] = {"value": None, "unit": unit, "ci95": None}
            continue
        direct = {"width_m": ("gear_backlash" if cand.name == "gear_backlash"
                              else "mount_backlash"),
                  "coulomb_N": "coulomb_friction", "voltage_limit_V": "voltage_limit",
                  "current_limit_A": "current_limit", "frequency_hz": "mode_frequency",
                  "damping_ratio": "mode_damping", "mass_ratio": "mode_mass_ratio",
                  "k2_N_per_m": "gravity_spring_rate", "k3_N_per_m3": "nonlinear_stiffness",
                  "offset_N": "force_offset",
                  "delay_s": "actuation_delay" if cand.variant == "actuation"
                  else "sensor_delay"}.get(name)
        if name == "static_N":
            ci = fr.extra.get("static_ci")
            if ci is not None and not ci[0] <= value <= ci[1]:
                # break-away read below the sliding friction: static = coulomb (the plant's
                # static_friction 0); the interval spans both, the sliding value's own
                # interval included
                ci = (min(ci[0], value), max(ci[1], value))
                if "coulomb_friction" in idx and fr.ci[idx["coulomb_friction"]] is not None:
                    c_lo, c_hi = fr.ci[idx["coulomb_friction"]]
                    ci = (min(ci[0], c_lo), max(ci[1], c_hi))
        elif direct is not None and direct in idx:
            ci = fr.ci[idx[direct]]
        elif cand.name == "asymmetric_friction" and fr.cov is not None:
            ci = _delta_ci(fr, cand, name)
        if name == "current_limit_A" and ci is None:
            ci = (value, value)
        out[name] = {"value": float(value), "unit": unit,
                     "ci95": None if ci is None else [float(ci[0]), float(ci[1])]}
    return out


def _delta_ci(fr: FitResult, cand: Candidate, name: str) -> Optional[Tuple[float, float]]:
    """Delta-method ci95 of a derived contract parameter."""
    cov = np.nan_to_num(fr.cov, nan=0.0)
    x = fr.x.astype(float)
    period = 1.0

    def value(xx):
        p, c = apply_params(fr.plant, fr.ctrl, fr.candidates, fr.params, xx, period)
        return contract_parameters(cand, p, c)[name][0]

    try:
        v0 = value(x)
        g = np.zeros(len(x))
        for j in range(len(x)):
            h = 1e-6 * max(abs(x[j]), 1e-6)
            xx = x.copy()
            xx[j] += h
            g[j] = (value(xx) - v0) / h
        sd = math.sqrt(max(float(g @ cov @ g), 0.0))
        return (v0 - 1.96 * sd, v0 + 1.96 * sd)
    except (ValueError, TypeError):
        return None
