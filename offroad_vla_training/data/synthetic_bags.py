"""Write a synthetic drive as a rosbag2 MCAP folder (rosbags), the way a robot would log it.

Topics: ``/camera/image_raw`` (``sensor_msgs/Image`` rgb8) or ``/camera/image_raw/compressed``
(``CompressedImage`` jpeg), ``/camera/camera_info``, ``/odom`` (``nav_msgs/Odometry``,
``odom`` -> ``base_link``) and ``/tf`` (``tf2_msgs/TFMessage`` with the same transform).
Poses are REP-103: the model/ORAD pose ``T`` becomes ``A T A^-1`` with
``x_ros = y_m, y_ros = -x_m, z_ros = z_m`` on both sides (DESIGN.md section 2).
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

# Model (x right, y forward, z up) -> REP-103 (x forward, y left, z up).
MODEL_TO_ROS = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])

IMAGE_TOPIC = '/camera/image_raw'
COMPRESSED_TOPIC = '/camera/image_raw/compressed'
INFO_TOPIC = '/camera/camera_info'
ODOM_TOPIC = '/odom'
TF_TOPIC = '/tf'
CAMERA_FRAME = 'camera'
ODOM_FRAME = 'odom'
BASE_FRAME = 'base_link'


def model_pose_to_ros(T: np.ndarray) -> np.ndarray:
    """(4, 4) pose in the model/ORAD convention -> the same pose in REP-103 axes."""
    A = np.eye(4)
    A[:3, :3] = MODEL_TO_ROS
    return A @ np.asarray(T, dtype=np.float64) @ A.T


class DriveBagWriter:
    """Streams one drive into a new rosbag2 MCAP folder; the folder appears only on close."""

    def __init__(self, path: Path, K: np.ndarray, width: int, height: int,
                 image: str = 'raw'):
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        if image not in ('raw', 'compressed'):
            raise ValueError(f"bag_image must be 'raw' or 'compressed', got {image!r}")
        self.path = Path(path)
        self.image = image
        self.K = np.asarray(K, dtype=np.float64)
        self.width, self.height = int(width), int(height)
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self._tmp = self.path.parent / f'.{self.path.name}.partial'
        if self._tmp.exists():
            shutil.rmtree(self._tmp)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = Writer(self._tmp, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        t = self.ts.types
        self._T = t
        img_type = 'sensor_msgs/msg/Image' if image == 'raw' else 'sensor_msgs/msg/CompressedImage'
        img_topic = IMAGE_TOPIC if image == 'raw' else COMPRESSED_TOPIC
        self._c_img = self._writer.add_connection(img_topic, img_type, typestore=self.ts)
        self._c_info = self._writer.add_connection(INFO_TOPIC, 'sensor_msgs/msg/CameraInfo',
                                                   typestore=self.ts)
        self._c_odom = self._writer.add_connection(ODOM_TOPIC, 'nav_msgs/msg/Odometry',
                                                   typestore=self.ts)
        self._c_tf = self._writer.add_connection(TF_TOPIC, 'tf2_msgs/msg/TFMessage',
                                                 typestore=self.ts)

    def _header(self, stamp_ns: int, frame_id: str):
        t = self._T
        stamp = t['builtin_interfaces/msg/Time'](sec=int(stamp_ns // 1_000_000_000),
                                                 nanosec=int(stamp_ns % 1_000_000_000))
        return t['std_msgs/msg/Header'](stamp=stamp, frame_id=frame_id)

    def write_image(self, stamp_ns: int, rgb: np.ndarray) -> None:
        """One camera frame (RGB uint8) and its CameraInfo, both stamped ``stamp_ns``."""
        t = self._T
        header = self._header(stamp_ns, CAMERA_FRAME)
        if self.image == 'raw':
            data = np.ascontiguousarray(rgb, dtype=np.uint8)
            msg = t['sensor_msgs/msg/Image'](header=header, height=data.shape[0],
                                             width=data.shape[1], encoding='rgb8',
                                             is_bigendian=0, step=data.shape[1] * 3,
                                             data=data.reshape(-1))
            mtype = 'sensor_msgs/msg/Image'
        else:
            ok, buf = cv2.imencode('.jpg', cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, 92])
            if not ok:
                raise ValueError('JPEG encoding of a synthetic frame failed')
            msg = t['sensor_msgs/msg/CompressedImage'](header=header, format='jpeg',
                                                       data=buf.reshape(-1))
            mtype = 'sensor_msgs/msg/CompressedImage'
        self._writer.write(self._c_img, stamp_ns, self.ts.serialize_cdr(msg, mtype))
        K = self.K
        P = np.zeros((3, 4))
        P[:, :3] = K
        roi = t['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0, width=0,
                                                    do_rectify=False)
        info = t['sensor_msgs/msg/CameraInfo'](
            header=header, height=self.height, width=self.width, distortion_model='plumb_bob',
            d=np.zeros(5), k=K.reshape(-1), r=np.eye(3).reshape(-1), p=P.reshape(-1),
            binning_x=0, binning_y=0, roi=roi)
        self._writer.write(self._c_info, stamp_ns,
                           self.ts.serialize_cdr(info, 'sensor_msgs/msg/CameraInfo'))

    def write_pose(self, stamp_ns: int, T_model: np.ndarray,
                   lin_vel_model: Optional[np.ndarray] = None,
                   ang_vel_model: Optional[np.ndarray] = None) -> None:
        """Odometry + /tf for a model-frame pose (odom = first frame); twists in the body."""
        t = self._T
        T = model_pose_to_ros(T_model)
        qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
        pos = T[:3, 3]
        point = t['geometry_msgs/msg/Point'](x=float(pos[0]), y=float(pos[1]), z=float(pos[2]))
        quat = t['geometry_msgs/msg/Quaternion'](x=float(qx), y=float(qy), z=float(qz),
                                                 w=float(qw))
        lin = np.zeros(3) if lin_vel_model is None else MODEL_TO_ROS @ lin_vel_model
        ang = np.zeros(3) if ang_vel_model is None else MODEL_TO_ROS @ ang_vel_model
        vec = t['geometry_msgs/msg/Vector3']
        twist = t['geometry_msgs/msg/Twist'](linear=vec(x=float(lin[0]), y=float(lin[1]),
                                                        z=float(lin[2])),
                                             angular=vec(x=float(ang[0]), y=float(ang[1]),
                                                         z=float(ang[2])))
        cov = np.zeros(36)
        odom = t['nav_msgs/msg/Odometry'](
            header=self._header(stamp_ns, ODOM_FRAME), child_frame_id=BASE_FRAME,
            pose=t['geometry_msgs/msg/PoseWithCovariance'](
                pose=t['geometry_msgs/msg/Pose'](position=point, orientation=quat),
                covariance=cov),
            twist=t['geometry_msgs/msg/TwistWithCovariance'](twist=twist, covariance=cov))
        self._writer.write(self._c_odom, stamp_ns,
                           self.ts.serialize_cdr(odom, 'nav_msgs/msg/Odometry'))
        tf = t['geometry_msgs/msg/TransformStamped'](
            header=self._header(stamp_ns, ODOM_FRAME), child_frame_id=BASE_FRAME,
            transform=t['geometry_msgs/msg/Transform'](
                translation=vec(x=float(pos[0]), y=float(pos[1]), z=float(pos[2])),
                rotation=quat))
        msg = t['tf2_msgs/msg/TFMessage'](transforms=[tf])
        self._writer.write(self._c_tf, stamp_ns,
                           self.ts.serialize_cdr(msg, 'tf2_msgs/msg/TFMessage'))

    def close(self) -> Path:
        """Finish the bag and move it into place (replacing an older bag of the same drive)."""
        self._writer.close()
        if self.path.exists():
            shutil.rmtree(self.path)
        os.replace(self._tmp, self.path)
        # rosbags names the storage file after the folder it was opened in.
        for f in self.path.glob(f'.{self.path.name}.partial*'):
            f.rename(self.path / (self.path.name + f.name[len(self._tmp.name):]))
        meta = self.path / 'metadata.yaml'
        text = meta.read_text()
        if self._tmp.name in text:
            meta.write_text(text.replace(self._tmp.name, self.path.name))
        return self.path

    def abort(self) -> None:
        try:
            self._writer.abort()
        finally:
            if self._tmp.exists():
                shutil.rmtree(self._tmp)
