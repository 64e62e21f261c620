"""The one parameters-file format: a ROS 2 parameters YAML (``<node>: {ros__parameters: ...}``).

The same file feeds ``ros2 run ... --ros-args --params-file``, the in-process simulation, the
diagnosis, and is what ``tvc-estimate`` writes. Section :data:`PLANT_SECTION` holds the plant's
parameters (read by ``tvc_plant_sim``), :data:`CONTROLLER_SECTION` the controller's,
:data:`RIGID_AXIS_SECTION` the rigid single-axis model (``M, Fv, Fc, offset`` ...; read by the
estimator's rigid-axis diagnosis and validation, written by ``tvc-estimate`` for a rigid-axis
campaign, by ``tvc-emps`` and by ``tvc-diagnose``).
"""

from __future__ import annotations

import difflib
from typing import Any, Dict, Iterable, Mapping

import yaml

from tvc_common.errors import InvalidParameter
from tvc_common.output import atomic_write_text

__all__ = ["PLANT_SECTION", "CONTROLLER_SECTION", "RIGID_AXIS_SECTION", "KNOWN_SECTIONS",
           "close_match", "load_params_file", "write_params_file"]

PLANT_SECTION = "tvc_plant_sim"
CONTROLLER_SECTION = "tvc_controller"
RIGID_AXIS_SECTION = "tvc_rigid_axis"
#: Every section a suite's parameters file may hold: the three models and the other nodes
#: (recorder, replay, estimator node). Anything else is a typo: a misspelt section would
#: otherwise be ignored and its values silently replaced by the defaults.
KNOWN_SECTIONS = (PLANT_SECTION, CONTROLLER_SECTION, RIGID_AXIS_SECTION, "tvc_recorder",
                  "tvc_replay", "tvc_estimator")


def close_match(name: str, choices: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``choices`` to a misspelt ``name``, else
    ``""``: the hint of every unknown-name error."""
    best = difflib.get_close_matches(str(name), list(choices), n=1, cutoff=0.6)
    return f" (did you mean {best[0]!r}?)" if best else ""


def load_params_file(path: str) -> Dict[str, Dict[str, Any]]:
    """Read a ROS 2 parameters YAML into ``{section: {name: value}}``.

    Raises :class:`InvalidParameter` with the path in the message for unreadable files and
    for a section that is not one of :data:`KNOWN_SECTIONS` (naming the closest).
    """
    try:
        with open(path, encoding="utf-8") as fh:
            raw = yaml.safe_load(fh)
    except OSError as exc:
        raise InvalidParameter(f"{path}: cannot read parameters file ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        at = f" at line {line + 1}" if line is not None else ""
        raise InvalidParameter(f"{path}: not valid YAML{at}") from None
    if not isinstance(raw, dict):
        raise InvalidParameter(f"{path}: expected a mapping of node names to ros__parameters")
    out: Dict[str, Dict[str, Any]] = {}
    for section, body in raw.items():
        if not isinstance(body, dict) or not isinstance(body.get("ros__parameters", {}), dict):
            raise InvalidParameter(f"{path}: section {section!r} has no ros__parameters mapping")
        name = str(section).lstrip("/")
        if name not in KNOWN_SECTIONS:
            raise InvalidParameter(f"{path}: unknown section {name!r}"
                                   f"{close_match(name, KNOWN_SECTIONS)}; the sections are "
                                   f"{', '.join(KNOWN_SECTIONS)}")
        out[name] = dict(body.get("ros__parameters") or {})
    return out


def write_params_file(path: str, sections: Mapping[str, Mapping[str, Any]],
                      header: str = "") -> None:
    """Write ``{section: {name: value}}`` as a ROS 2 parameters YAML, atomically."""
    doc = {name: {"ros__parameters": dict(values)} for name, values in sections.items()}
    text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=False)
    if header:
        text = "".join(f"# {line}\n" for line in header.splitlines()) + text
    atomic_write_text(path, text)
