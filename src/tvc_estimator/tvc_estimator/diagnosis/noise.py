"""Noise levels: what each relation's residual is when the model is right.

White sensor noise (rms) is estimated from the data - robust (MAD) spreads of first,
second or fourth differences, blind to smooth motion - and propagated through each
relation's own filters to its expected residual variance (:class:`NoiseLevels`); the fit
and the held-out test normalise every relation by it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Sequence, Tuple

import numpy as np

from tvc_estimator.diagnosis.prepared import Prepared
from tvc_estimator.diagnosis.relations.electrics import electrics
from tvc_estimator.diagnosis.relations.mechanics import current_mean_weight, lowpass_noise_factor
from tvc_estimator.diagnosis.relations.pendulum import pendulum_noise_variance
from tvc_estimator.diagnosis.relations.smoother import POT_FUSION_MIN, smoothed_pendulum_position
from tvc_estimator.diagnosis.relations.transmission import transmission


@dataclass
class NoiseLevels:
    """White sensor noise (rms) estimated from the data, and each relation's expected
    residual variance when the model is right."""

    current: float
    load: float
    pendulum_position: float
    variance: Dict[str, float] = field(default_factory=dict)


def diff_sigma(a: np.ndarray) -> float:
    """rms of white noise on a smooth signal, from first differences (robust: MAD)."""
    d = np.diff(np.asarray(a, dtype=float))
    if d.size < 10:
        return 0.0
    mad = np.median(np.abs(d - np.median(d))) * 1.4826
    return float(mad / math.sqrt(2.0))


def diff4_sigma(a: np.ndarray) -> float:
    """rms of white noise from fourth differences (var 70 sigma^2): blind to smooth motion
    and to all but the highest-frequency oscillation."""
    d = np.diff(np.asarray(a, dtype=float), 4)
    if d.size < 10:
        return 0.0
    mad = np.median(np.abs(d - np.median(d))) * 1.4826
    return float(mad / math.sqrt(70.0))


def diff2_sigma(a: np.ndarray) -> float:
    """rms of white noise from second differences (less sensitive to slopes): var/6."""
    d = np.diff(np.asarray(a, dtype=float), 2)
    if d.size < 10:
        return 0.0
    mad = np.median(np.abs(d - np.median(d))) * 1.4826
    return float(mad / math.sqrt(6.0))


def noise_levels(preps: Sequence[Prepared], plant) -> NoiseLevels:
    """Sensor noise from second differences of the raw signals (median over recordings)."""
    cur = [diff2_sigma(pr.current) for pr in preps]
    load = [diff2_sigma(pr.Ft) for pr in preps if pr.Ft is not None]
    pot = [diff4_sigma(pr.x2) for pr in preps if pr.x2 is not None]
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


def estimate_noise(preps: Sequence[Prepared], plant, period: float
                   ) -> Tuple[NoiseLevels, List[Tuple[str, float]]]:
    """The noise levels the fit normalises by, and the recordings whose pot is fused.

    First the raw sensor noise (:func:`noise_levels`); where the pot's noise seen through
    the spring is a material part of the transmission relation's (``POT_FUSION_MIN``), the
    recording's transmission relation reads the smoothed pendulum position from now on
    (``Prepared.x2_smoothed`` is set). Then the current and load-cell noise again, better,
    from the white residuals of the electrics and transmission relations under the starting
    model, and each relation's expected variance from them. Returns the levels and
    ``[(recording, smoother sigma [m])]`` of the fused recordings.
    """
    nl = noise_levels(preps, plant)
    pot_fusion = []
    for pr in preps:
        if (pr.x2 is not None and pr.Ft is not None and pr.attached
                and pr.plant.spring_rate * nl.pendulum_position
                > POT_FUSION_MIN * nl.load):
            pr.x2_smoothed, sd = smoothed_pendulum_position(
                pr, pr.plant, nl.pendulum_position, nl.load)
            pot_fusion.append((pr.name, sd))
    # better: from the white residuals of the electrics and transmission relations
    cur, load = [], []
    for pr in preps:
        off = 0.0
        rel = electrics(pr, pr.plant, off)
        if rel is not None:
            cur.append(diff_sigma(rel.r[rel.valid]))
        rel = transmission(pr, pr.plant)
        if rel is not None:
            load.append(diff_sigma(rel.r[rel.valid]))
    sI = float(np.median(cur)) if cur else nl.current
    sF = float(np.median(load)) if load else nl.load
    p = plant
    kf = p.k_t / p.N
    nl.current, nl.load = sI, sF
    nl.variance["motor_electrics"] = max(sI ** 2, 1e-12)
    raw = max(0.5 * (kf ** 2 * sI ** 2 + sF ** 2), 1e-6)
    nl.variance["actuator_mechanics_raw"] = raw
    w0 = current_mean_weight(p, period)
    nl.variance["actuator_mechanics"] = max(
        kf ** 2 * sI ** 2 * lowpass_noise_factor(period, w0)
        + sF ** 2 * lowpass_noise_factor(period, 0.5), 1e-6)
    nl.variance["transmission"] = max(sF ** 2, 1e-6)
    nl.variance["pendulum"] = max(pendulum_noise_variance(
        p, period, sF, nl.pendulum_position, (0.0, 0.0, 0.0)), 1e-6)
    return nl, pot_fusion
