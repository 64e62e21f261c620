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
           "PARAMETERS_KEY", "DuplicateKey", "close_match", "load_params_file", "safe_load_unique",
           "write_params_file", "yaml_problem"]

PLANT_SECTION = "tvc_plant_sim"
CONTROLLER_SECTION = "tvc_controller"
RIGID_AXIS_SECTION = "tvc_rigid_axis"
#: Every section a suite's parameters file may hold: the three models and the other nodes
#: (recorder, replay, estimator node). Anything else is a typo: a misspelt section would
#: otherwise be ignored and its values silently replaced by the defaults.
KNOWN_SECTIONS = (PLANT_SECTION, CONTROLLER_SECTION, RIGID_AXIS_SECTION, "tvc_recorder",
                  "tvc_replay", "tvc_estimator")
#: The one key a section holds (ROS 2's): a misspelt one would leave the section empty and
#: every value the default.
PARAMETERS_KEY = "ros__parameters"


def close_match(name: str, choices: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``choices`` to a misspelt ``name``, else
    ``""``: the hint of every unknown-name error."""
    best = difflib.get_close_matches(str(name), list(choices), n=1, cutoff=0.6)
    return f" (did you mean {best[0]!r}?)" if best else ""


class DuplicateKey(yaml.constructor.ConstructorError):
    """A mapping of a YAML file names one key twice (YAML's loaders keep the last silently).
    ``key``, ``line`` and ``first_line`` (1-based) say which and where."""

    def __init__(self, key: Any, node: yaml.Node, first: yaml.Node):
        super().__init__(None, None, f"key {key!r} given twice", node.start_mark)
        self.key = key
        self.line = node.start_mark.line + 1
        self.first_line = first.start_mark.line + 1


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a key given twice in one mapping."""


def _construct_unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode,
                              deep: bool = False) -> Dict[Any, Any]:
    seen: Dict[Any, yaml.Node] = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue      # a merge (<<) may override: that is what it is for
        key = loader.construct_object(key_node, deep=True)
        try:
            first = seen.get(key)
        except TypeError:          # an unhashable key: SafeLoader says so itself
            break
        if first is not None:
            raise DuplicateKey(key, key_node, first)
        seen[key] = key_node
    return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
                                 _construct_unique_mapping)


def safe_load_unique(stream: Any) -> Any:
    """``yaml.safe_load`` of a file written by hand (parameters, mapping, design data),
    except that a key given twice in one mapping raises :class:`DuplicateKey` (a
    ``yaml.YAMLError``) instead of the last one silently winning."""
    return yaml.load(stream, Loader=_UniqueKeyLoader)


def yaml_problem(exc: yaml.YAMLError) -> str:
    """Where and what of a YAML error, for the one line that follows a file's name:
    `` at line N`` (when known), and for :class:`DuplicateKey` which key and what to do."""
    if isinstance(exc, DuplicateKey):
        return (f" at line {exc.line}: key {exc.key!r} given twice (first at line "
                f"{exc.first_line}); keep one")
    line = getattr(getattr(exc, "problem_mark", None), "line", None)
    return f" at line {line + 1}" if line is not None else ""


def load_params_file(path: str) -> Dict[str, Dict[str, Any]]:
    """Read a ROS 2 parameters YAML into ``{section: {name: value}}``.

    Raises :class:`InvalidParameter` with the path in the message for unreadable files, a key
    given twice, a section that is not one of :data:`KNOWN_SECTIONS` and a key in a section
    other than :data:`PARAMETERS_KEY` (each naming the closest).
    """
    try:
        with open(path, encoding="utf-8") as fh:
            raw = safe_load_unique(fh)
    except OSError as exc:
        raise InvalidParameter(f"{path}: cannot read parameters file ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise InvalidParameter(f"{path}: not valid YAML{yaml_problem(exc)}") from None
    if not isinstance(raw, dict):
        raise InvalidParameter(f"{path}: expected a mapping of node names to ros__parameters")
    out: Dict[str, Dict[str, Any]] = {}
    for section, body in raw.items():
        if not isinstance(body, dict) or not isinstance(body.get(PARAMETERS_KEY, {}), dict):
            raise InvalidParameter(f"{path}: section {section!r} has no {PARAMETERS_KEY} "
                                   "mapping")
        name = str(section).lstrip("/")
        if name not in KNOWN_SECTIONS:
            raise InvalidParameter(f"{path}: unknown section {name!r}"
                                   f"{close_match(name, KNOWN_SECTIONS)}; the sections are "
                                   f"{', '.join(KNOWN_SECTIONS)}")
        for key in body:
            if key != PARAMETERS_KEY:
                # ignored, it would leave the section's values the defaults without a word
                raise InvalidParameter(
                    f"{path}: section {name!r}: unknown key {key!r}"
                    f"{close_match(key, [PARAMETERS_KEY])}; a section holds only "
                    f"{PARAMETERS_KEY}: (its values indented below it)")
        out[name] = dict(body.get(PARAMETERS_KEY) or {})
    return out


def write_params_file(path: str, sections: Mapping[str, Mapping[str, Any]],
                      header: str = "") -> None:
    """Write ``{section: {name: value}}`` as a ROS 2 parameters YAML, atomically."""
    doc = {name: {"ros__parameters": dict(values)} for name, values in sections.items()}
    text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=False)
    if header:
        text = "".join(f"# {line}\n" for line in header.splitlines()) + text
    atomic_write_text(path, text)
