"""The paper's rig as a parameters file (``tvc_plant_sim/config/paper.yaml``): both sections,
generated from the one table (:mod:`tvc_common.paper`); and the models of any parameters file,
the paper's values wherever the file says nothing.

Regenerate the shipped file with ``python -m tvc_estimator.model.paper_params
src/tvc_plant_sim/config/paper.yaml``; a test checks that the shipped file matches.
"""

from __future__ import annotations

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
    ``require_plant``. Raises :class:`~tvc_common.errors.InvalidParameter` (one line).
    """
    if path is None:
        values = paper_controller_values()
        return PlantParameters(), ControllerParameters.from_mapping(values), values
    sections = load_params_file(path)
    if require_plant and PLANT_SECTION not in sections:
        raise InvalidParameter(f"{path}: no {PLANT_SECTION} section")
    plant = PlantParameters.from_mapping(sections.get(PLANT_SECTION, {}), where=path)
    values = {**paper_controller_values(), **sections.get(CONTROLLER_SECTION, {})}
    return plant, ControllerParameters.from_mapping(values), values


if __name__ == "__main__":  # pragma: no cover - regenerates the shipped file
    write_params_file(sys.argv[1], paper_params_sections(), header=PAPER_PARAMS_HEADER)
