"""Confidence intervals (ci95) of fitted parameters: from the Gauss-Newton covariance, from
the profile of the held-in cost (whole-period delays, backlash widths), and the widths'
systematic (type B) allowances.
"""

from __future__ import annotations

import math
from typing import List, Optional, Tuple

import numpy as np

from tvc_estimator.diagnosis.library import Param

CHI2_95 = 3.841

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


def with_systematic(iv: Optional[Tuple[float, float]], value: float, sys_sd: float
                    ) -> Optional[Tuple[float, float]]:
    """``iv`` widened on each side by the systematic standard uncertainty ``sys_sd``
    (1.96 sys_sd in quadrature), floored at 0."""
    if iv is None or not sys_sd > 0:
        return iv
    half = 1.96 * sys_sd
    lo = value - math.hypot(value - iv[0], half)
    hi = value + math.hypot(iv[1] - value, half)
    return (max(lo, 0.0), hi)


def interval(p: Param, value: float, var_u: Optional[float],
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
            # a parameter the data do not inform has a log-space spread beyond exp's range:
            # its interval is then everything above zero
            w = min(1.96 * sd, 700.0)
            return (value * math.exp(-w), value * math.exp(w) if w < 700.0 else math.inf)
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
