"""The nodes as ROS 2 managed (lifecycle) nodes, behind ``--lifecycle``, as ros2_control
hardware components are run: ``configure`` (parameters, the core), ``activate`` (topics,
timers: the node works), ``deactivate`` (the safe state: 0 V, nothing more stepped or
answered; what was sent is acknowledged, the statistics written), ``cleanup`` (back to
unconfigured), ``shutdown`` (the process exits).

A node class with the methods ``configure``, ``activate``, ``deactivate``, ``cleanup``,
``safe_state``, ``end_run`` and ``stop`` and an ``autostart`` keyword (the plant and the
controller nodes) gets the state machine and its services (``<node>/change_state``,
``<node>/get_state``, ...; rclpy.lifecycle) from :func:`managed_variant`; without
``--lifecycle`` the node configures and activates itself in its constructor, as before.

Imports rclpy: nodes only.
"""

from __future__ import annotations

import sys
from typing import Any, List, Optional, Sequence

from rclpy.lifecycle import LifecycleNodeMixin, LifecycleState, TransitionCallbackReturn
from rclpy.task import Future
from rclpy.utilities import remove_ros_args

from tvc_common.errors import StartupError
from tvc_common.ros_runtime import one_line, wall_timer

__all__ = ["LIFECYCLE_FLAG", "wants_lifecycle", "managed_variant"]

#: the command-line flag (before ``--ros-args``) that starts a node unconfigured, managed
LIFECYCLE_FLAG = "--lifecycle"
#: wall s between two looks at the stop flag while no run is active
POLL_PERIOD = 0.05


def wants_lifecycle(args: Optional[Sequence[str]] = None) -> bool:
    """Whether the node's command line (default ``sys.argv``) has :data:`LIFECYCLE_FLAG`
    outside its ``--ros-args``."""
    argv = list(sys.argv if args is None else args)
    return LIFECYCLE_FLAG in remove_ros_args(argv)[1:]


def managed_variant(node_cls: type) -> type:
    """``node_cls`` with the managed-node state machine; see the module docstring.

    The returned class's ``lifecycle_done`` future is done after the ``shutdown`` transition
    or a stop request (SIGINT/SIGTERM); :meth:`end_managed` then brings the node down from
    whatever state it is in (active: deactivated, the safe state) and returns the exit code.
    """

    class Managed(LifecycleNodeMixin, node_cls):
        __doc__ = f"{node_cls.__name__} as a managed (lifecycle) node."

        def __init__(self, **kwargs: Any) -> None:
            node_cls.__init__(self, autostart=False, **kwargs)
            LifecycleNodeMixin.__init__(self)
            self.lifecycle_done = Future()
            self.managed_state = "unconfigured"
            self.transitions: List[str] = []
            self._lifecycle_stop = False
            self._lifecycle_timer = wall_timer(self, POLL_PERIOD, self._lifecycle_poll)

        def _lifecycle_poll(self) -> None:
            if self._lifecycle_stop and not self.lifecycle_done.done():
                self.lifecycle_done.set_result(True)

        def stop(self) -> None:
            """SIGINT/SIGTERM: end the spin (only sets flags)."""
            node_cls.stop(self)
            self._lifecycle_stop = True

        def _done(self, name: str, state: str) -> TransitionCallbackReturn:
            self.managed_state = state
            self.transitions.append(name)
            self.get_logger().info(f"lifecycle: {name} -> {state}")
            return TransitionCallbackReturn.SUCCESS

        def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
            try:
                self.configure()
            except StartupError as exc:
                self.get_logger().error(f"lifecycle: configure refused: {exc}")
                return TransitionCallbackReturn.FAILURE
            return self._done("configure", "inactive")

        def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
            self.activate()
            return self._done("activate", "active")

        def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
            self._bring_down()
            return self._done("deactivate", "inactive")

        def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
            self.cleanup()
            return self._done("cleanup", "unconfigured")

        def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
            self._end()
            result = self._done("shutdown", "finalized")
            if not self.lifecycle_done.done():
                self.lifecycle_done.set_result(True)
            return result

        def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
            self.get_logger().error(f"lifecycle: error in state {state.label}")
            try:
                self._end()
            except Exception as exc:  # the state machine must reach unconfigured
                self.get_logger().error(f"lifecycle: cleanup after the error: {one_line(exc)}")
            self.managed_state = "unconfigured"
            return TransitionCallbackReturn.SUCCESS

        def _bring_down(self) -> None:
            """active -> inactive: the safe state first, then stop working, then flush."""
            self.safe_state()
            self.deactivate()
            self.exit_code_managed = self.end_run()

        def _end(self) -> None:
            if self.managed_state == "active":
                self._bring_down()
            if self.managed_state in ("active", "inactive"):
                self.cleanup()
            self.managed_state = "unconfigured"

        def end_managed(self) -> int:
            """After the spin: down to unconfigured from any state; the last run's exit
            code (0 if none ran)."""
            self._end()
            code = getattr(self, "exit_code_managed", 0)
            return int(code or 0)

    Managed.__name__ = Managed.__qualname__ = f"Managed{node_cls.__name__}"
    return Managed
