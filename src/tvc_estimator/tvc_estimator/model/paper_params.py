"""The paper's rig as a parameters file (``tvc_plant_sim/config/paper.yaml``): both sections,
generated from the one table (:mod:`tvc_common.paper`).

Regenerate the shipped file with ``python -m tvc_estimator.model.paper_params
src/tvc_plant_sim/config/paper.yaml``; a test checks that the shipped file matches.
"""

from __future__ import annotations

import sys
from typing import Any, Dict

from tvc_common.params_file import CONTROLLER_SECTION, PLANT_SECTION, write_params_file
from tvc_controller.parameters import paper_controller_values
from tvc_plant_sim.parameters import PlantParameters

PAPER_PARAMS_HEADER = (
    "The paper's rig in SI, generated from tvc_common/paper.py (the one table).\n"
    "Regenerate: python -m tvc_estimator.model.paper_params src/tvc_plant_sim/config/paper.yaml\n"
    "null = infinity (no limit). Sections are ROS 2 node names: use with --params-file.")


def paper_params_sections() -> Dict[str, Dict[str, Any]]:
    """The paper's rig as parameters-file sections (plant and controller)."""
    return {PLANT_SECTION: PlantParameters().to_mapping(),
            CONTROLLER_SECTION: paper_controller_values()}


if __name__ == "__main__":  # pragma: no cover - regenerates the shipped file
    write_params_file(sys.argv[1], paper_params_sections(), header=PAPER_PARAMS_HEADER)
