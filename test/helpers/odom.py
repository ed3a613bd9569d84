"""A scripted drive: publishes ``nav_msgs/Odometry`` of ``base_link`` in ``odom``.

    python test/helpers/odom.py --topic /odom --rate 50 --t0 1700000000.0 --duration 30
    python test/helpers/odom.py --line-speed 3.0 --log samples.jsonl

The vehicle drives a left circle of radius ``RADIUS_M`` at ``YAW_RATE`` rad/s, climbing
``CLIMB_MPS``, with a constant small pitch and roll, so the pose has every degree of freedom.
``drive_pose(t - t0)`` gives the exact pose at any time; each message is stamped with the wall
clock at publish time and carries ``drive_pose`` of that stamp, so a test can compute the pose
at any image stamp analytically. With ``--line-speed V`` it drives ``V`` m/s along x instead,
level and heading along x, from ``t0`` (default: the start). ``--log`` writes every published
sample as a JSON line ``{"ns", "x", "y", "z"}``.
"""
import argparse
import json
import math
import sys
import time

import numpy as np

RADIUS_M = 10.0
YAW_RATE = 0.2     # rad/s: 2 m/s along the circle
CLIMB_MPS = 0.1
PITCH = 0.05       # rad, constant
ROLL = 0.02


def _quat_axis(axis, angle):
    half = angle / 2.0
    v = np.zeros(3)
    v['xyz'.index(axis)] = math.sin(half)
    return np.array([v[0], v[1], v[2], math.cos(half)])


def _quat_mul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


def drive_pose(t):
    """(position (3,), quaternion x, y, z, w) of base_link in odom, ``t`` s into the drive."""
    yaw = YAW_RATE * t
    position = np.array([RADIUS_M * math.sin(yaw), RADIUS_M * (1.0 - math.cos(yaw)),
                         CLIMB_MPS * t])
    q = _quat_mul(_quat_mul(_quat_axis('z', yaw), _quat_axis('y', PITCH)),
                  _quat_axis('x', ROLL))
    return position, q


def rotation(q):
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--topic', default='/odom')
    parser.add_argument('--rate', type=float, default=50.0)
    parser.add_argument('--t0', type=float, default=None, help='default: the start time')
    parser.add_argument('--duration', type=float, default=60.0)
    parser.add_argument('--frame', default='odom')
    parser.add_argument('--child', default='base_link')
    parser.add_argument('--line-speed', type=float, default=None, metavar='V')
    parser.add_argument('--log', default=None)
    opts = parser.parse_args()
    # Integer nanoseconds: seconds since 1970 in a float lose 0.2 us.
    t0_ns = time.time_ns() if opts.t0 is None else int(round(opts.t0 * 1e9))
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import ExternalShutdownException

    rclpy.init()
    node = rclpy.create_node('scripted_odometry')
    pub = node.create_publisher(Odometry, opts.topic, 50)
    msg = Odometry()
    msg.header.frame_id, msg.child_frame_id = opts.frame, opts.child
    log = open(opts.log, 'w') if opts.log else None
    try:
        t_end = time.monotonic() + opts.duration
        period = 1.0 / opts.rate
        while rclpy.ok() and time.monotonic() < t_end:
            ns = time.time_ns()
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
            t = (ns - t0_ns) / 1e9
            if opts.line_speed is None:
                p, q = drive_pose(t)
            else:
                p, q = np.array([opts.line_speed * t, 0.0, 0.0]), np.array([0, 0, 0, 1.0])
            pose = msg.pose.pose
            pose.position.x, pose.position.y, pose.position.z = (float(v) for v in p)
            o = pose.orientation
            o.x, o.y, o.z, o.w = (float(v) for v in q)
            pub.publish(msg)
            if log is not None:
                log.write(json.dumps({'ns': ns, 'x': pose.position.x, 'y': pose.position.y,
                                      'z': pose.position.z}) + '\n')
                log.flush()
            time.sleep(period)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if log is not None:
            log.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
