"""Plant and controller nodes in one process, on one executor (no entry point; run as a
module)::

    python -m tvc_estimator.ros.composed --ros-args --params-file src/tvc_plant_sim/config/paper.yaml \\
        -p tvc_plant_sim:duration:=2.0

The same nodes, topics and lockstep protocol as the two-process run (``docs/topics.md``):
a recorder or any other node in the domain sees exactly the same traffic. Node-specific
parameters take the node's name as prefix on the command line (``-p tvc_plant_sim:duration:=2``,
``-p tvc_controller:profile:=...``) or come from the parameters file's sections. Exits with
the plant's exit code when the plant is done (``duration``) or on SIGINT/SIGTERM.
"""

from __future__ import annotations

import sys
import time
from typing import List, Optional

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions


def main(args: Optional[List[str]] = None) -> int:
    from tvc_controller import controller_node
    from tvc_plant_sim import plant_node

    try:
        rclpy.init(args=args if args is not None else sys.argv,
                   signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:
        line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        print(f"[ERROR] [tvc_composed]: cannot start: {line}", file=sys.stderr)
        return 2
    flag = plant_node.StopFlag()
    plant = controller = None
    code = 0
    try:
        try:
            controller = controller_node.ControllerNode()
            plant = plant_node.PlantNode()
        except (plant_node.StartupError, controller_node.StartupError) as exc:
            name = "tvc_controller" if controller is None else "tvc_plant_sim"
            rclpy.logging.get_logger(name).error(f"invalid configuration: {exc}")
            return 2
        executor = plant_node.make_executor()
        executor.add_node(controller)
        executor.add_node(plant)
        while not flag.stop and not plant.done and rclpy.ok():
            executor.spin_until_future_complete(plant.finished, timeout_sec=0.05)
            plant.poll()
            controller.poll()
        code = plant.exit_code
        if not plant.done:
            plant._t_end = time.monotonic()
        # keep the controller answering while the plant's last messages are acknowledged
        plant.flush()
        controller.flush()
        plant.write_stats()
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    finally:
        for node in (plant, controller):
            if node is not None:
                node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
