"""Run the real PlannerNode with a ScriptedPlanner, spun exactly as ``planner_node`` is.

    python test/helpers/scripted_node.py --delay 0.2 --ros-args -p image_topic:=/cam

Everything after ``--ros-args`` goes to rclpy (parameters, remaps), as with the console script.
``--load-delay S`` hands the node a factory that takes S seconds to "load" the planner (a slow
model load: plain mode loads it in the background, ``--lifecycle`` in ``configure``);
``--stall S`` makes frames of the stall marker take S seconds to plan.
"""
import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)  # scripted_planner, beside this file
sys.path.insert(1, os.path.dirname(os.path.dirname(HERE)))  # the repo, when not installed

from offroad_vla_planner.node_lifecycle import LifecyclePlannerNode  # noqa: E402
from offroad_vla_planner.node_run import run_and_exit  # noqa: E402
from offroad_vla_planner.planner_node import PlannerNode  # noqa: E402
from rclpy.utilities import remove_ros_args  # noqa: E402
from scripted_planner import ScriptedPlanner  # noqa: E402


def main(argv=None) -> int:
    argv = list(sys.argv if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--delay', type=float, default=0.0, help='seconds per plan')
    parser.add_argument('--num-waypoints', type=int, default=8)
    parser.add_argument('--stall', type=float, default=0.0,
                        help='seconds a stall-marker frame takes to plan')
    parser.add_argument('--load-delay', type=float, default=None,
                        help='load the planner through a factory that takes this long')
    parser.add_argument('--lifecycle', action='store_true', help='run the managed node')
    opts = parser.parse_args(remove_ros_args(argv)[1:])
    cls = LifecyclePlannerNode if opts.lifecycle else PlannerNode

    def planner():
        return ScriptedPlanner(opts.delay, opts.num_waypoints, stall_s=opts.stall)

    if opts.load_delay is None and not opts.lifecycle:
        given = planner()
        return run_and_exit(lambda: cls(planner=given), args=argv)

    def factory(params):
        time.sleep(opts.load_delay or 0.0)  # the "model load"
        return planner()

    return run_and_exit(lambda: cls(planner_factory=factory), args=argv)


if __name__ == '__main__':
    main()
