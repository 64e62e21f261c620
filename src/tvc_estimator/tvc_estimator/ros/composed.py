"""Plant and controller nodes in one process, on one executor (no entry point; run as a
module)::

    python -m tvc_estimator.ros.composed --ros-args \\
        --params-file install/tvc_plant_sim/share/tvc_plant_sim/config/paper.yaml \\
        -p tvc_plant_sim:duration:=2.0

(the parameters file is ``tvc_common.config.config_file("tvc_plant_sim", "paper.yaml")``).
The same nodes, topics and lockstep protocol as the two-process run (``docs/topics.md``):
a recorder or any other node in the domain sees exactly the same traffic. Node-specific
parameters take the node's name as prefix on the command line (``-p tvc_plant_sim:duration:=2``,
``-p tvc_controller:profile:=...``) or come from the parameters file's sections. Exits with
the plant's exit code when the plant is done (``duration``) or on SIGINT/SIGTERM (2 on an
invalid configuration).
"""

from __future__ import annotations

import sys
from typing import List, Optional

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions

from tvc_common.errors import StartupError
from tvc_common.ros_runtime import StopFlag, make_executor, one_line, spin_until_done
from tvc_controller.controller_node import NODE_NAME as CONTROLLER_NAME
from tvc_controller.controller_node import ControllerNode
from tvc_plant_sim.plant_node import NODE_NAME as PLANT_NAME
from tvc_plant_sim.plant_node import PlantNode


def main(args: Optional[List[str]] = None) -> int:
    """``python -m tvc_estimator.ros.composed``: the plant and controller nodes in one process;
    see the module docstring."""
    try:
        rclpy.init(args=args if args is not None else sys.argv,
                   signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # bad --ros-args / params file
        print(f"[ERROR] [tvc_composed]: cannot start: {one_line(exc)}", file=sys.stderr)
        return 2
    stop = StopFlag()
    plant = controller = None
    try:
        controller = ControllerNode()
        plant = PlantNode()
        stop.notify(plant.stop)
        executor = make_executor()
        executor.add_node(controller)
        executor.add_node(plant)
        spin_until_done(executor, plant.finished)
        plant.deactivate()
        code = plant.end_run()
        controller.deactivate()
        controller.flush()
        return code
    except StartupError as exc:
        name = CONTROLLER_NAME if controller is None else PLANT_NAME
        rclpy.logging.get_logger(name).error(f"invalid configuration: {exc}")
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        for node in (plant, controller):
            if node is not None:
                node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    sys.exit(main())
