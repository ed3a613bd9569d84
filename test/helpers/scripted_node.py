"""Run the real PlannerNode with a ScriptedPlanner, spun exactly as ``planner_node`` is.

    python test/helpers/scripted_node.py --delay 0.2 --ros-args -p image_topic:=/cam

Everything after ``--ros-args`` goes to rclpy (parameters, remaps), as with the console script.
"""
import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)  # scripted_planner, beside this file
sys.path.insert(1, os.path.dirname(os.path.dirname(HERE)))  # the repo, when not installed

from offroad_vla_planner.planner_node import PlannerNode, run  # noqa: E402
from rclpy.utilities import remove_ros_args  # noqa: E402
from scripted_planner import ScriptedPlanner  # noqa: E402


def main(argv=None) -> int:
    argv = list(sys.argv if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--delay', type=float, default=0.0, help='seconds per plan')
    parser.add_argument('--num-waypoints', type=int, default=8)
    opts = parser.parse_args(remove_ros_args(argv)[1:])
    planner = ScriptedPlanner(opts.delay, opts.num_waypoints)
    return run(lambda: PlannerNode(planner=planner), args=argv)


if __name__ == '__main__':
    sys.exit(main())
