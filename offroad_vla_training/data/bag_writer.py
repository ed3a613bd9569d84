"""Writing rosbag2 bags (MCAP or sqlite3) with rosbags, plus builders for the messages we use.

Used by ``replay --record`` (raw bytes as received), by tests that need a drive with known motion,
and by the bag benchmark. Messages are rosbags objects of the ROS 2 Jazzy typestore, serialized
to CDR, so the files read back in ``ros2 bag``, rosbags and the ``mcap`` library alike.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np


def typestore():
    """The ROS 2 Jazzy typestore (message classes and CDR serialization)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


class BagWriter:
    """A new rosbag2 bag at ``path`` (which must not exist): ``write(topic, type, ns, msg)``.

    ``storage`` is ``mcap`` (default) or ``sqlite3``. Use as a context manager.
    """

    def __init__(self, path, storage: str = 'mcap'):
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugins = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
        if storage not in plugins:
            raise ValueError(f'storage must be one of {sorted(plugins)}, got {storage!r}')
        self.path = Path(path)
        self.store = typestore()
        self._writer = Writer(self.path, version=9, storage_plugin=plugins[storage])
        self._conns: Dict[str, object] = {}

    def __enter__(self) -> 'BagWriter':
        self._writer.open()
        return self

    def __exit__(self, *exc) -> None:
        self._writer.close()

    def connection(self, topic: str, msgtype: str, msgdef: Optional[str] = None):
        conn = self._conns.get(topic)
        if conn is None:
            if msgdef is None:
                conn = self._writer.add_connection(topic, msgtype, typestore=self.store)
            else:
                conn = self._writer.add_connection(topic, msgtype, msgdef=msgdef,
                                                   rihs01='')
            self._conns[topic] = conn
        return conn

    def write(self, topic: str, msgtype: str, log_ns: int, msg) -> None:
        """Serialize a typestore message and write it at log time ``log_ns``."""
        data = self.store.serialize_cdr(msg, msgtype)
        self._writer.write(self.connection(topic, msgtype), int(log_ns), data)

    def write_raw(self, topic: str, msgtype: str, log_ns: int, data: bytes) -> None:
        """Write already serialized CDR bytes (what replay receives)."""
        self._writer.write(self.connection(topic, msgtype), int(log_ns), bytes(data))


class Messages:
    """Builders for the message objects a drive consists of (Jazzy typestore types)."""

    def __init__(self, store=None):
        self.store = store or typestore()
        self.T = self.store.types

    def header(self, stamp_ns: int, frame_id: str):
        stamp = self.T['builtin_interfaces/msg/Time'](sec=int(stamp_ns // 1_000_000_000),
                                                      nanosec=int(stamp_ns % 1_000_000_000))
        return self.T['std_msgs/msg/Header'](stamp=stamp, frame_id=frame_id)

    def pose(self, position, quat_xyzw):
        p = self.T['geometry_msgs/msg/Point'](x=float(position[0]), y=float(position[1]),
                                              z=float(position[2]))
        q = self.T['geometry_msgs/msg/Quaternion'](x=float(quat_xyzw[0]), y=float(quat_xyzw[1]),
                                                   z=float(quat_xyzw[2]), w=float(quat_xyzw[3]))
        return self.T['geometry_msgs/msg/Pose'](position=p, orientation=q)

    def odometry(self, stamp_ns: int, position, quat_xyzw, frame_id: str = 'odom',
                 child: str = 'base_link'):
        T = self.T
        cov = np.zeros(36)
        twist = T['geometry_msgs/msg/Twist'](linear=T['geometry_msgs/msg/Vector3'](x=0.0, y=0.0,
                                                                                   z=0.0),
                                             angular=T['geometry_msgs/msg/Vector3'](x=0.0, y=0.0,
                                                                                    z=0.0))
        return T['nav_msgs/msg/Odometry'](
            header=self.header(stamp_ns, frame_id), child_frame_id=child,
            pose=T['geometry_msgs/msg/PoseWithCovariance'](pose=self.pose(position, quat_xyzw),
                                                           covariance=cov),
            twist=T['geometry_msgs/msg/TwistWithCovariance'](twist=twist, covariance=cov.copy()))

    def pose_stamped(self, stamp_ns: int, position, quat_xyzw, frame_id: str = 'odom'):
        return self.T['geometry_msgs/msg/PoseStamped'](header=self.header(stamp_ns, frame_id),
                                                       pose=self.pose(position, quat_xyzw))

    def transform(self, stamp_ns: int, parent: str, child: str, position, quat_xyzw):
        T = self.T
        tr = T['geometry_msgs/msg/Transform'](
            translation=T['geometry_msgs/msg/Vector3'](x=float(position[0]),
                                                       y=float(position[1]),
                                                       z=float(position[2])),
            rotation=T['geometry_msgs/msg/Quaternion'](x=float(quat_xyzw[0]),
                                                       y=float(quat_xyzw[1]),
                                                       z=float(quat_xyzw[2]),
                                                       w=float(quat_xyzw[3])))
        return T['geometry_msgs/msg/TransformStamped'](header=self.header(stamp_ns, parent),
                                                       child_frame_id=child, transform=tr)

    def tf(self, transforms: Sequence):
        return self.T['tf2_msgs/msg/TFMessage'](transforms=list(transforms))

    def image(self, stamp_ns: int, rgb: np.ndarray, frame_id: str = 'camera_optical_frame',
              encoding: str = 'rgb8'):
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        h, w = rgb.shape[:2]
        channels = 1 if rgb.ndim == 2 else rgb.shape[2]
        return self.T['sensor_msgs/msg/Image'](header=self.header(stamp_ns, frame_id), height=h,
                                               width=w, encoding=encoding, is_bigendian=0,
                                               step=w * channels, data=rgb.reshape(-1))

    def compressed_image(self, stamp_ns: int, payload: bytes, fmt: str = 'jpeg',
                         frame_id: str = 'camera_optical_frame'):
        return self.T['sensor_msgs/msg/CompressedImage'](
            header=self.header(stamp_ns, frame_id), format=fmt,
            data=np.frombuffer(payload, dtype=np.uint8))

    def camera_info(self, stamp_ns: int, K, width: int, height: int,
                    frame_id: str = 'camera_optical_frame'):
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        P = np.hstack([K, np.zeros((3, 1))]).reshape(-1)
        roi = self.T['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0,
                                                         width=0, do_rectify=False)
        return self.T['sensor_msgs/msg/CameraInfo'](
            header=self.header(stamp_ns, frame_id), height=int(height), width=int(width),
            distortion_model='plumb_bob', d=np.zeros(5), k=K.reshape(-1), r=np.eye(3).reshape(-1),
            p=P, binning_x=0, binning_y=0, roi=roi)
