"""Bags with known motion for the bag tests and the bag benchmark.

The drive is a constant-curvature arc on a constant slope: the vehicle turns left at curvature
``kappa`` (1/m) at horizontal speed ``speed`` while climbing at ``grade`` (dz per horizontal m),
pitched nose-up along the slope. Its poses and the future of any instant are closed-form.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from offroad_vla_training.data.bag_writer import BagWriter, Messages

K_CAMERA = np.array([[200.0, 0.0, 128.0], [0.0, 200.0, 72.0], [0.0, 0.0, 1.0]])


def arc_pose(t, speed=5.0, kappa=0.05, grade=0.1, yaw0=0.3, origin=(10.0, -4.0, 2.0)):
    """REP-103 pose (position (N,3), Rotation) in odom at times ``t`` (s)."""
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    s = speed * t
    yaw = yaw0 + kappa * s
    x = origin[0] + (np.sin(yaw) - np.sin(yaw0)) / kappa
    y = origin[1] - (np.cos(yaw) - np.cos(yaw0)) / kappa
    z = origin[2] + grade * s
    pitch = -np.arctan(grade)  # nose up is a negative rotation about +y
    rot = Rotation.from_euler('ZY', np.stack([yaw, np.full_like(yaw, pitch)], axis=1))
    return np.stack([x, y, z], axis=1), rot


def analytic_future(t0, num_waypoints=8, dt=0.5, **kw):
    """Future positions at t0 + k*dt in the vehicle frame at t0, REP-103 axes."""
    times = t0 + dt * np.arange(num_waypoints + 1)
    p, r = arc_pose(times, **kw)
    return r[0].inv().apply(p[1:] - p[0])


def image_for(index: int, base: np.ndarray) -> np.ndarray:
    """The image written for the ``index``-th frame (1-based), so tests can compare pixels."""
    return np.roll(base, index, axis=1)


def base_image(width: int, height: int) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, size=(height, width, 3), dtype=np.uint8)


def write_arc_bag(path: Path, duration=8.0, pose_kind='odom', image_kind='raw', width=64,
                  height=48, image_hz=10.0, pose_hz=50.0, image_t0=0.013, storage='mcap',
                  camera_tf=True, start_ns=1_700_000_000_000_000_000, skip_pose=None,
                  stamp_shift=None, **kw):
    """Write the arc drive; ``pose_kind`` is ``odom``, ``pose`` or ``tf``.

    ``skip_pose(t) -> bool`` drops poses (to make gaps); ``stamp_shift`` maps an image index to
    seconds added to its header stamp (not its log time). Returns the image header stamps (ns).
    """
    msgs = Messages()
    image_stamps = []
    events = []
    for i in range(int(duration * pose_hz) + 1):
        t = i / pose_hz
        if skip_pose is None or not skip_pose(t):
            events.append((t, 'pose'))
    for i in range(int((duration - image_t0) * image_hz) + 1):
        events.append((image_t0 + i / image_hz, 'image'))
    events.sort(key=lambda e: (e[0], e[1]))
    base = base_image(width, height)
    with BagWriter(path, storage=storage) as bag:
        if camera_tf:
            mount = Rotation.from_matrix([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
            bag.write('/tf_static', 'tf2_msgs/msg/TFMessage', start_ns, msgs.tf([
                msgs.transform(start_ns, 'base_link', 'camera_optical_frame', (0.5, 0.0, 1.2),
                               mount.as_quat())]))
        for t, kind in events:
            ns = start_ns + int(round(t * 1e9))
            if kind == 'pose':
                p, r = arc_pose(t, **kw)
                q = r.as_quat()[0]
                if pose_kind == 'odom':
                    bag.write('/odom', 'nav_msgs/msg/Odometry', ns, msgs.odometry(ns, p[0], q))
                elif pose_kind == 'pose':
                    bag.write('/pose', 'geometry_msgs/msg/PoseStamped', ns,
                              msgs.pose_stamped(ns, p[0], q))
                else:
                    # odom -> base_footprint moves; base_footprint -> base_link is a fixed
                    # lift, so the chain has to be composed.
                    lift = np.array([0.0, 0.0, 0.3])
                    p_fp = p[0] - r[0].apply(lift)
                    bag.write('/tf', 'tf2_msgs/msg/TFMessage', ns, msgs.tf([
                        msgs.transform(ns, 'odom', 'base_footprint', p_fp, q),
                        msgs.transform(ns, 'base_footprint', 'base_link', lift,
                                       (0.0, 0.0, 0.0, 1.0))]))
            else:
                log_ns = ns
                ns += int(round((stamp_shift or {}).get(len(image_stamps), 0.0) * 1e9))
                image_stamps.append(ns)
                rgb = image_for(len(image_stamps), base)
                if image_kind == 'raw':
                    bag.write('/camera/image_raw', 'sensor_msgs/msg/Image', log_ns,
                              msgs.image(ns, rgb))
                else:
                    ok, jpg = cv2.imencode('.jpg', rgb[..., ::-1])
                    assert ok
                    bag.write('/camera/image_raw/compressed', 'sensor_msgs/msg/CompressedImage',
                              log_ns, msgs.compressed_image(ns, jpg.tobytes()))
                bag.write('/camera/camera_info', 'sensor_msgs/msg/CameraInfo', log_ns,
                          msgs.camera_info(ns, K_CAMERA, width, height))
    return image_stamps
