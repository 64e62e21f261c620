"""The rigid axis's model and its file: ``tau = M ddq + Fv dq + Fc sign(dq) + offset`` with
the optional asymmetric friction, break-away, actuation delay and voltage limit; the
``tvc_rigid_axis`` section of a ROS 2 parameters YAML; which subsystems a rigid-axis
recording can assess; how such a recording is recognised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, Sequence

from tvc_common.params_file import RIGID_AXIS_SECTION
from tvc_estimator.model import rigid_axis as RA

#: Section of the model file (ROS 2 parameters YAML) holding the rigid-axis model.
MODEL_SECTION = RIGID_AXIS_SECTION


@dataclass(frozen=True)
class RigidModel:
    """The rigid axis, SI: ``M`` kg, ``Fv`` N s/m (for ``dq > 0``, and both ways unless
    ``Fv_neg``), ``Fc`` N (likewise, ``Fc_neg``), ``offset`` N, ``static`` break-away N
    (None: equal to the Coulomb friction), ``delay_s`` s (actuation transport delay, whole
    control periods), ``voltage_limit`` V (None: none beyond the controller's own clamp)."""

    M: float
    Fv: float
    Fc: float = 0.0
    offset: float = 0.0
    Fv_neg: Optional[float] = None
    Fc_neg: Optional[float] = None
    static: Optional[float] = None
    delay_s: float = 0.0
    voltage_limit: Optional[float] = None

    @property
    def asymmetric(self) -> bool:
        """Whether the friction differs for ``dq < 0`` (``Fv_neg`` or ``Fc_neg`` set)."""
        return self.Fv_neg is not None or self.Fc_neg is not None

    @property
    def fv_neg(self) -> float:
        """The viscous friction for ``dq < 0`` [N s/m]."""
        return self.Fv if self.Fv_neg is None else self.Fv_neg

    @property
    def fc_neg(self) -> float:
        """The Coulomb friction for ``dq < 0`` [N]."""
        return self.Fc if self.Fc_neg is None else self.Fc_neg

    def standard(self) -> Optional[RA.RigidAxisParams]:
        """The benchmark model (:class:`~tvc_estimator.model.rigid_axis.RigidAxisParams`) when
        this is one, else None."""
        if self.asymmetric or self.delay_s or self.voltage_limit is not None or (
                self.static is not None and self.static != self.Fc):
            return None
        return RA.RigidAxisParams(M=self.M, Fv=self.Fv, Fc=self.Fc, offset=self.offset)


MODEL_KEYS = {"M": "kg", "Fv": "N s/m", "Fc": "N", "offset": "N", "Fv_neg": "N s/m",
              "Fc_neg": "N", "static_friction": "N", "delay_s": "s", "voltage_limit_V": "V"}


def model_from_mapping(values: Mapping[str, Any], where: str = "model") -> RigidModel:
    """A :class:`RigidModel` from the ``tvc_rigid_axis`` section's ``ros__parameters``.

    Raises ValueError (one line) for unknown names, missing M/Fv, or bad values."""
    unknown = sorted(set(values) - set(MODEL_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown {MODEL_SECTION} parameter(s) {', '.join(unknown)}; "
                         f"known: {', '.join(MODEL_KEYS)}")
    for k in ("M", "Fv"):
        if values.get(k) is None:
            raise ValueError(f"{where}: {MODEL_SECTION} needs {k} ({MODEL_KEYS[k]})")
    out: Dict[str, Any] = {}
    for k, v in values.items():
        if v is None:
            out[k] = None
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{where}: {MODEL_SECTION}.{k} = {v!r} must be a finite number "
                             f"({MODEL_KEYS[k]})")
        out[k] = float(v)
    if out["M"] <= 0:
        raise ValueError(f"{where}: {MODEL_SECTION}.M = {out['M']} must be > 0 kg")
    for k in ("Fc", "Fc_neg", "static_friction", "delay_s"):
        if out.get(k) is not None and out[k] < 0:
            raise ValueError(f"{where}: {MODEL_SECTION}.{k} = {out[k]} must be >= 0")
    if out.get("voltage_limit_V") is not None and out["voltage_limit_V"] <= 0:
        raise ValueError(f"{where}: {MODEL_SECTION}.voltage_limit_V must be > 0 V")
    return RigidModel(M=out["M"], Fv=out["Fv"], Fc=out.get("Fc") or 0.0,
                      offset=out.get("offset") or 0.0, Fv_neg=out.get("Fv_neg"),
                      Fc_neg=out.get("Fc_neg"), static=out.get("static_friction"),
                      delay_s=out.get("delay_s") or 0.0,
                      voltage_limit=out.get("voltage_limit_V"))


def model_to_mapping(m: RigidModel) -> Dict[str, float]:
    """The ``ros__parameters`` of the ``tvc_rigid_axis`` section (optional terms only when
    the model has them, so a file reads as the model it is)."""
    d: Dict[str, float] = {"M": float(m.M), "Fv": float(m.Fv), "Fc": float(m.Fc),
                           "offset": float(m.offset)}
    if m.Fv_neg is not None:
        d["Fv_neg"] = float(m.Fv_neg)
    if m.Fc_neg is not None:
        d["Fc_neg"] = float(m.Fc_neg)
    if m.static is not None:
        d["static_friction"] = float(m.static)
    if m.delay_s:
        d["delay_s"] = float(m.delay_s)
    if m.voltage_limit is not None:
        d["voltage_limit_V"] = float(m.voltage_limit)
    return d


#: subsystem -> (signals it needs, why the rigid axis cannot have it regardless)
SUBSYSTEM_NEEDS = {
    "actuator_mechanics": (("actuator_position",), None),
    "motor_electrics": (("motor_current", "motor_voltage"), None),
    "transmission": (("load_force",), "the rigid rig has no spring"),
    "pendulum": (("pendulum_position",), "the rigid rig has no pendulum"),
    "sensors": (("load_force",), "one position sensor only: a delay on it cannot be told "
                                 "from one on the actuation"),
}


def subsystem_coverage(present: Sequence[str]) -> List[Dict[str, Any]]:
    """Which of the diagnosis's subsystems a rigid-axis recording can assess, and why not.

    The force balance (actuator mechanics) needs the position and a drive force; the motor
    electrics need the motor current beside the voltage; the transmission, pendulum and
    load-cell effects need a spring, a pendulum and a load cell the rigid rig lacks. The
    controller is checked apart (``controller_check``: the documented law on the recorded
    reference and position against the recorded output)."""
    have = set(present)
    out = []
    for sub, (needs, structural) in SUBSYSTEM_NEEDS.items():
        missing = [n for n in needs if n not in have]
        reasons = ([structural] if structural else []) + (
            ["missing " + ", ".join(missing)] if missing else [])
        out.append({"subsystem": sub, "assessable": not reasons,
                    "why_not": "; ".join(reasons)})
    return out


def is_rigid_description(desc: Mapping[str, Any]) -> bool:
    """A recording of the rigid axis: its description carries the drive gain and a cascaded
    P/PV controller (what the EMPS mapping writes), or says ``rig: rigid``."""
    if not isinstance(desc, Mapping):
        return False
    c = desc.get("controller")
    ppv = isinstance(c, Mapping) and c.get("kind") == "cascaded_p_pv"
    return bool((ppv and "drive_gain_N_per_V" in desc) or desc.get("rig") == "rigid")
