"""The paper's rig as a parameters file (``tvc_plant_sim/config/paper.yaml``): both sections,
generated from the one table (:mod:`tvc_common.paper`); and the models of any parameters file,
the paper's values wherever the file says nothing.

Regenerate the shipped file with ``python -m tvc_estimator.model.paper_params
src/tvc_plant_sim/config/paper.yaml``; a test checks that the shipped file matches.
"""

from __future__ import annotations

import math
import sys
from typing import Any, Dict, Optional, Tuple

from tvc_common.errors import InvalidParameter
from tvc_common.params_file import (
    CONTROLLER_SECTION,
    PLANT_SECTION,
    load_params_file,
    write_params_file,
)
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_plant_sim.parameters import DRIVE_HARDWARE_LIMITS, PlantParameters

PAPER_PARAMS_HEADER = (
    "The paper's rig in SI, generated from tvc_common/paper.py (the one table).\n"
    "Regenerate: python -m tvc_estimator.model.paper_params src/tvc_plant_sim/config/paper.yaml\n"
    "null = infinity (no limit). Sections are ROS 2 node names: use with --params-file.")


#: The controller's build fields (how the rig implements the gains): written to the shipped
#: file with their defaults, so it shows where a foreign rig's build sheet goes.
CONTROLLER_BUILD_FIELDS = ("integrator", "derivative_discretisation", "dff_discretisation",
                           "current_loop", "current_loop_rate", "integrator_rail")


def paper_params_sections() -> Dict[str, Dict[str, Any]]:
    """The paper's rig as parameters-file sections (plant, with the drive's hardware limits
    :data:`~tvc_plant_sim.parameters.DRIVE_HARDWARE_LIMITS`, and controller, with the
    controller's build at its defaults)."""
    values = paper_controller_values()
    build = ControllerParameters.from_mapping(values).to_mapping()
    values.update({name: build[name] for name in CONTROLLER_BUILD_FIELDS})
    plant = PlantParameters(**DRIVE_HARDWARE_LIMITS)
    return {PLANT_SECTION: plant.to_mapping(), CONTROLLER_SECTION: values}


def load_models(path: Optional[str], require_plant: bool = False
                ) -> Tuple[PlantParameters, ControllerParameters, Dict[str, Any]]:
    """(plant, controller, the controller's values) from a parameters YAML.

    ``None`` gives the paper's rig. A file's controller section is laid over the paper's
    controller values; a missing plant section means the paper's plant unless
    ``require_plant``. The controller's stroke must lie inside the plant's hard stops.
    Raises :class:`~tvc_common.errors.InvalidParameter` (one line naming the file).
    """
    if path is None:
        values = paper_controller_values()
        return PlantParameters(), ControllerParameters.from_mapping(values), values
    sections = load_params_file(path)
    if require_plant and PLANT_SECTION not in sections:
        raise InvalidParameter(f"{path}: no {PLANT_SECTION} section; give the plant model "
                               "there (e.g. copy src/tvc_plant_sim/config/paper.yaml), or "
                               "leave out the file for the paper's rig")
    plant = PlantParameters.from_mapping(sections.get(PLANT_SECTION, {}), where=path)
    values = {**paper_controller_values(), **sections.get(CONTROLLER_SECTION, {})}
    try:
        ctrl = ControllerParameters.from_mapping(values)
    except InvalidParameter as exc:
        raise InvalidParameter(f"{path}: {CONTROLLER_SECTION}: {exc}") from None
    check_limits(plant, ctrl, path)
    return plant, ctrl, values


def check_limits(plant: PlantParameters, ctrl: ControllerParameters, where: str) -> None:
    """The controller's stroke clamp inside the actuator's hard stops: a command the clamp
    lets through must not drive the nut into the stop. Raises
    :class:`~tvc_common.errors.InvalidParameter` (one line)."""
    if math.isfinite(plant.hard_stop) and not ctrl.stroke_limit < plant.hard_stop:
        raise InvalidParameter(
            f"{where}: {CONTROLLER_SECTION}.stroke_limit = {ctrl.stroke_limit:g} m is not "
            f"inside the hard stops ({PLANT_SECTION}.hard_stop = {plant.hard_stop:g} m); "
            "lower the stroke limit or move the stops")


#: The plant fields a prior's line names when the file leaves them out: the linear model's.
PRIOR_NAMED = ("m1", "m2", "b1", "b2", "spring_rate", "R", "L", "k_t", "k_b", "N", "d1", "d2")


def prior_line(path: Optional[str]) -> str:
    """One line saying where a model's values come from: the file's sections, and the
    paper's values for every field a section leaves out (what an engineer must know before
    trusting an estimate chained on the prior)."""
    if path is None:
        return "prior: the paper's rig (no --params)"
    sections = load_params_file(path)
    parts = []
    for name, total, paper in ((PLANT_SECTION, PlantParameters().to_mapping(), ()),
                               (CONTROLLER_SECTION, ControllerParameters.from_mapping(
                                   paper_controller_values()).to_mapping(),
                                paper_controller_values())):
        given = sections.get(name)
        if given is None:
            parts.append(f"no {name} section: the paper's values")
            continue
        left = [k for k in total if k not in given]
        named = [k for k in left if k in PRIOR_NAMED] if name == PLANT_SECTION else left
        parts.append(f"{name}: {len(given)} given" + (
            f", the paper's (or default) values for {len(left)}"
            + (f" (among them {', '.join(named)})" if named else "") if left else ""))
    return f"prior: {path} ({'; '.join(parts)})"


if __name__ == "__main__":  # pragma: no cover - regenerates the shipped file
    write_params_file(sys.argv[1], paper_params_sections(), header=PAPER_PARAMS_HEADER)
