"""Console scripts of the planner node: exit handling first, then the imports.

``ros2 run offroad_vla_planner planner_node`` (and ``ros2 launch``) may send SIGINT/SIGTERM at
any moment, also while rclpy, numpy or torch are still being imported; the handlers installed
here make that an immediate exit 0. ``planner_node.run`` takes over once rclpy is up.
"""
import os
import signal
import sys


def _leave(signum, frame) -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _exit_on_signals() -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _leave)


def main() -> int:
    """``planner_node``: the node (``--lifecycle`` before ``--ros-args``: the managed one)."""
    _exit_on_signals()
    from offroad_vla_planner.planner_node import main as node_main

    return node_main()


def lifecycle_main() -> int:
    """``planner_lifecycle_node``: the managed (lifecycle) node."""
    _exit_on_signals()
    from offroad_vla_planner.planner_node import lifecycle_main as node_main

    return node_main()
