"""Console scripts of the planner node: exit handling first, then the imports.

``ros2 run offroad_vla_planner planner_node`` (and ``ros2 launch``) may send SIGINT/SIGTERM at
any moment, also while rclpy, numpy or torch are still being imported; the handlers installed
here make that an immediate exit 0. ``node_run.run`` takes over once rclpy is up.
``python -m offroad_vla_planner.node_entry`` is the same as ``planner_node``.
"""
import os
import signal
import sys
from typing import Optional, Sequence


def _leave(signum, frame) -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _exit_on_signals() -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _leave)


def main(args: Optional[Sequence[str]] = None) -> int:
    """``planner_node``: the node; ``--lifecycle`` (before ``--ros-args``) runs the managed
    one."""
    _exit_on_signals()
    argv = list(sys.argv if args is None else args)
    head = argv[:argv.index('--ros-args')] if '--ros-args' in argv else argv
    if '--lifecycle' in head:
        argv.remove('--lifecycle')
        return lifecycle_main(argv)
    from offroad_vla_planner.node_run import run_and_exit
    from offroad_vla_planner.planner_node import PlannerNode

    run_and_exit(PlannerNode, args=argv)
    return 0  # not reached


def lifecycle_main(args: Optional[Sequence[str]] = None) -> int:
    """``planner_lifecycle_node``: the managed (lifecycle) node."""
    _exit_on_signals()
    from offroad_vla_planner.node_lifecycle import LifecyclePlannerNode
    from offroad_vla_planner.node_run import run_and_exit

    run_and_exit(LifecyclePlannerNode, args=list(sys.argv if args is None else args))
    return 0  # not reached


if __name__ == '__main__':
    main()
