"""Equivalent masses and the gravity spring from design data, eqs. (1), (2), (8), (12).

- Screw-and-gear ratio, nut travel per motor radian: ``N = n1 l / (2 pi n2)`` (eq. 2).
- Actuator equivalent mass at the nut: ``m1 = (J_m + J_g1)/N^2 + (J_s + J_g2)(2 pi / l)^2``
  (eq. 1, exact).
- Pendulum equivalent mass at the actuator arm: ``m2 = J_p / d1^2`` (eq. 8, small angles).
- Pendulum gravity spring at the actuator arm: ``k2 = m_p g d_cg / d1^2`` (eq. 12).

:func:`masses_from_design_data` reads a plain mapping (the lead loads it from the design-data
YAML) and returns Estimates with first-order propagated uncertainties from optional
``<key>_std`` entries.
"""

from __future__ import annotations

import math
from typing import Callable, Dict, Mapping

from tvc_common.paper import STANDARD_GRAVITY
from tvc_plant_sim import parameters as _eq

from .result import Estimate, ExperimentError, ExperimentResult, make_estimate

__all__ = ["screw_ratio", "actuator_mass", "pendulum_mass", "gravity_spring",
           "masses_from_design_data", "STANDARD_GRAVITY"]

REQUIRED = ("J_m", "J_g1", "J_s", "J_g2", "n1", "n2", "lead", "J_p", "d1")
OPTIONAL = ("m_p", "d_cg", "g", "k_t")
UNITS = {"J_m": "kg m^2", "J_g1": "kg m^2", "J_s": "kg m^2", "J_g2": "kg m^2", "n1": "teeth",
         "n2": "teeth", "lead": "m", "J_p": "kg m^2", "d1": "m", "m_p": "kg", "d_cg": "m",
         "g": "m/s^2", "k_t": "N m/A"}
# may be zero (e.g. no separate gear inertia); the rest must be > 0
MAY_BE_ZERO = ("J_m", "J_g1", "J_s", "J_g2")


def screw_ratio(n1: float, n2: float, lead: float) -> float:
    """Nut translation per motor radian, eq. (2): ``N = n1 l / (2 pi n2)`` [m/rad].

    Parameters
    ----------
    n1, n2 : float
        Teeth on gear 1 (motor) and gear 2 (screw).
    lead : float
        Screw lead l [m/rev].
    """
    _positive(n1=n1, n2=n2, lead=lead)
    return _eq.screw_ratio(n1, n2, lead)


def actuator_mass(J_m: float, J_g1: float, J_s: float, J_g2: float, n1: float, n2: float,
                  lead: float) -> float:
    """Actuator equivalent translational mass, eq. (1) [kg].

    ``m1 = (J_m + J_g1) / N^2 + (J_s + J_g2) (2 pi / l)^2`` with N from eq. (2): the motor
    armature and gear 1 turn at motor speed, the screw and gear 2 at screw speed.
    """
    _nonnegative(J_m=J_m, J_g1=J_g1, J_s=J_s, J_g2=J_g2)
    _positive(n1=n1, n2=n2, lead=lead)
    return _eq.actuator_mass(J_m, J_g1, J_s, J_g2, n1, n2, lead)


def pendulum_mass(J_p: float, d1: float) -> float:
    """Pendulum equivalent translational mass at the actuator arm, eq. (8): ``J_p / d1^2`` [kg]."""
    _positive(J_p=J_p, d1=d1)
    return _eq.pendulum_mass(J_p, d1)


def gravity_spring(m_p: float, d_cg: float, d1: float, g: float = STANDARD_GRAVITY) -> float:
    """Pendulum gravity spring at the actuator arm, eq. (12): ``m_p g d_cg / d1^2`` [N/m]."""
    _positive(m_p=m_p, d_cg=d_cg, d1=d1, g=g)
    return _eq.gravity_spring(m_p, d_cg, d1, g)


def _check(name, v, allow_zero):
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ExperimentError(f"{name} = {v!r} is not a number; fix the design data") from None
    if not math.isfinite(f) or f < 0 or (f == 0 and not allow_zero):
        raise ExperimentError(
            f"{name} = {v!r} must be finite and {'>= 0' if allow_zero else '> 0'}; "
            "fix the design data")
    return f


def _positive(**kw):
    for k, v in kw.items():
        _check(k, v, False)


def _nonnegative(**kw):
    for k, v in kw.items():
        _check(k, v, True)


def _propagate(func: Callable[..., float], values: Dict[str, float],
               stds: Dict[str, float], names) -> float:
    """First-order (linear) propagation: sqrt(sum (df/dx_i sigma_i)^2), central differences."""
    var = 0.0
    for n in names:
        s = stds.get(n, 0.0)
        if s <= 0:
            continue
        x = values[n]
        h = 1e-6 * abs(x) if x != 0 else 1e-6 * s
        hi = dict(values)
        lo = dict(values)
        hi[n] = x + h
        lo[n] = x - h if x - h > 0 or n in MAY_BE_ZERO else x
        denom = hi[n] - lo[n]
        d = (func(**{k: hi[k] for k in names}) - func(**{k: lo[k] for k in names})) / denom
        var += (d * s) ** 2
    return math.sqrt(var)


def masses_from_design_data(mapping: Mapping) -> ExperimentResult:
    """N, m1, m2 (and k2, k_t/N when possible) from design data, with propagated uncertainty.

    Parameters
    ----------
    mapping : mapping
        Keys (SI): ``J_m, J_g1, J_s, J_g2`` [kg m^2] (motor armature, gear 1, screw,
        gear 2), ``n1, n2`` [teeth], ``lead`` [m], ``J_p`` [kg m^2] (pendulum about its
        pivot), ``d1`` [m]; optional ``m_p`` [kg], ``d_cg`` [m] (for k2), ``g`` [m/s^2]
        (default 9.80665), ``k_t`` [N m/A] (for k_t/N, eq. 9); optional ``<key>_std``
        standard uncertainties.

    Returns
    -------
    ExperimentResult
        Estimates ``N`` [m/rad], ``m1`` [kg], ``m2`` [kg], and ``k2`` [N/m], ``k_t_over_N``
        [N/A] when their inputs are present; method ``"propagated"`` (first order).
        ``flags["motor_side_fraction"]``: share of m1 from the motor-speed inertias.

    Raises
    ------
    ExperimentError
        Naming the first missing or invalid key.
    """
    if not isinstance(mapping, Mapping):
        raise ExperimentError("design data must be a mapping of names to numbers")
    for key in REQUIRED:
        if key not in mapping or mapping[key] is None:
            raise ExperimentError(f"design data lacks '{key}' ({UNITS[key]}); add it")
    vals: Dict[str, float] = {}
    for key in REQUIRED + OPTIONAL:
        if key in mapping and mapping[key] is not None:
            vals[key] = _check(key, mapping[key], key in MAY_BE_ZERO)
    vals.setdefault("g", STANDARD_GRAVITY)
    stds: Dict[str, float] = {}
    for key in list(vals):
        sk = key + "_std"
        if sk in mapping and mapping[sk] is not None:
            stds[key] = _check(sk, mapping[sk], True)
    known = set(REQUIRED) | set(OPTIONAL) | {k + "_std" for k in REQUIRED + OPTIONAL}
    ignored = sorted(str(k) for k in mapping if k not in known)

    est: Dict[str, Estimate] = {}
    nN = ("n1", "n2", "lead")
    N = screw_ratio(vals["n1"], vals["n2"], vals["lead"])
    est["N"] = make_estimate("N", N, "m/rad", _propagate(screw_ratio, vals, stds, nN),
                             "propagated")
    n1m = ("J_m", "J_g1", "J_s", "J_g2", "n1", "n2", "lead")
    m1 = actuator_mass(*(vals[k] for k in n1m))
    est["m1"] = make_estimate("m1", m1, "kg", _propagate(actuator_mass, vals, stds, n1m),
                              "propagated")
    n2m = ("J_p", "d1")
    m2 = pendulum_mass(vals["J_p"], vals["d1"])
    est["m2"] = make_estimate("m2", m2, "kg", _propagate(pendulum_mass, vals, stds, n2m),
                              "propagated")
    flags: Dict = {}
    if "m_p" in vals and "d_cg" in vals:
        nk = ("m_p", "d_cg", "d1", "g")
        k2 = gravity_spring(vals["m_p"], vals["d_cg"], vals["d1"], vals["g"])
        est["k2"] = make_estimate("k2", k2, "N/m", _propagate(gravity_spring, vals, stds, nk),
                                  "propagated")
        # consistency: radius of gyration about the pivot must exceed d_cg
        flags["radius_of_gyration_m"] = math.sqrt(vals["J_p"] / vals["m_p"])
        flags["inertia_consistent"] = bool(vals["J_p"] >= vals["m_p"] * vals["d_cg"] ** 2)
    if "k_t" in vals:
        def ktn(k_t, n1, n2, lead):
            return k_t / screw_ratio(n1, n2, lead)
        nt = ("k_t", "n1", "n2", "lead")
        est["k_t_over_N"] = make_estimate("k_t_over_N", ktn(*(vals[k] for k in nt)), "N/A",
                                          _propagate(ktn, vals, stds, nt), "propagated")
    motor_side = (vals["J_m"] + vals["J_g1"]) / N ** 2
    flags["motor_side_fraction"] = motor_side / m1 if m1 > 0 else float("nan")
    flags["ignored_keys"] = ",".join(ignored)
    details = {"m1_motor_side_kg": motor_side, "m1_screw_side_kg": m1 - motor_side,
               "inputs": dict(vals), "input_std": dict(stds)}
    msg = f"N = {N:.5g} m/rad, m1 = {m1:.5g} kg, m2 = {m2:.5g} kg"
    if "k2" in est:
        msg += f", k2 = {est['k2'].value:.5g} N/m"
    if flags.get("inertia_consistent") is False:
        msg += "; J_p < m_p d_cg^2 is impossible for a real pendulum: check J_p, m_p, d_cg"
    return ExperimentResult("masses_from_design_data", est, flags,
                            flags.get("inertia_consistent", True), msg, details)
