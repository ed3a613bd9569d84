"""The image files and the camera model of the frames of a bag.

A ``CompressedImage`` is written as recorded (JPEG or PNG bytes, never re-encoded); a raw
``Image`` is converted to RGB by the planner's own pixel conversion
(``offroad_vla_planner.pixels``, so training sees what the node sees) and encoded as a
lossless PNG with OpenCV. Files are written atomically and reused when they already exist.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import List, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from offroad_vla_training.common.file_output import write_atomic
from offroad_vla_training.data.frames import Calibration

# Raw images are extracted as stored PNGs by default: lossless, at memory speed (no zlib
# pass), the size of the raw pixels. 'fast' or a zlib level trades one zlib pass per frame for
# smaller files.
STORED_PNG = 0
FAST_PNG = 'fast'
DEFAULT_PNG = STORED_PNG
PNG_LEVELS = ('stored', 'fast', '1', '2', '3', '4', '5', '6', '7', '8', '9')
# Camera mount used when no transform base_link -> camera is in the bag (assumed, configurable;
# the planner node's default camera_xyz).
DEFAULT_CAMERA_XYZ = (0.0, 0.0, 1.5)

_EXTENSIONS = {'jpeg': '.jpg', 'png': '.png'}
_MODEL_TO_ROS = np.array([[0.0, 1.0, 0.0, 0.0],
                          [-1.0, 0.0, 0.0, 0.0],
                          [0.0, 0.0, 1.0, 0.0],
                          [0.0, 0.0, 0.0, 1.0]])


def parse_png_level(text):
    """The PNG setting from a command line word: ``stored`` (= 0), ``fast`` or 0..9."""
    value = str(text).strip().lower()
    if value in ('stored', '0'):
        return STORED_PNG
    if value == FAST_PNG:
        return FAST_PNG
    if value.isdigit() and 1 <= int(value) <= 9:
        return int(value)
    raise ValueError(f"PNG level must be 'stored', 'fast' or 0..9, got {text!r}")


def png_params(png_level) -> List[int]:
    """``cv2.imencode`` parameters of a PNG setting (ValueError for an unknown one)."""
    import cv2

    if png_level == FAST_PNG:
        # The cheapest setting that still compresses camera images: Huffman coding only,
        # after the 'up' filter (neighbouring rows are alike).
        return [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP,
                cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
    if not isinstance(png_level, int) or not 0 <= png_level <= 9:
        raise ValueError(f"png_level must be 'fast' or a zlib level 0..9, got {png_level!r}")
    if png_level == STORED_PNG:  # row filters would only cost time: nothing is compressed
        return [cv2.IMWRITE_PNG_COMPRESSION, 0, cv2.IMWRITE_PNG_FILTER,
                cv2.IMWRITE_PNG_FILTER_NONE]
    return [cv2.IMWRITE_PNG_COMPRESSION, png_level]


def write_png(rgb: np.ndarray, path, png_level=FAST_PNG) -> Path:
    """Encode an (H, W, 3) uint8 RGB array as a PNG file (lossless), written atomically."""
    import cv2

    ok, buf = cv2.imencode('.png', cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           png_params(png_level))
    if not ok:
        raise ValueError(f'PNG encoding failed for a {rgb.shape} image')
    write_atomic(path, buf)
    return Path(path)


def image_file(msg, compressed: bool, stem: str) -> Path:
    """The file an image message goes to: ``stem`` + ``.png`` for a raw image, + ``.jpg`` or
    ``.png`` by the bytes of a compressed one.

    Raises:
        ValueError: for compressed bytes that are neither JPEG nor PNG.
    """
    if not compressed:
        return Path(stem + '.png')
    from offroad_vla_planner.pixels import compressed_format

    kind = compressed_format(bytes(msg.data[:8]))
    if kind is None:
        raise ValueError(f'unsupported compressed image format {str(msg.format)!r} '
                         '(neither JPEG nor PNG bytes)')
    return Path(stem + _EXTENSIONS[kind])


def write_image(msg, compressed: bool, path: Path, png_level=DEFAULT_PNG) -> None:
    """Write an image message to ``path`` (from ``image_file``) unless it is there already: a
    PNG of that name (written atomically, so complete), or compressed bytes of that size.

    Raises:
        ValueError: for an unsupported raw encoding or header fields that do not fit the data.
    """
    try:
        size = os.path.getsize(path)
    except OSError:
        size = None
    if compressed:
        if size != len(msg.data):
            write_atomic(path, msg.data)
    elif size is None:
        from offroad_vla_planner.pixels import image_to_rgb

        write_png(image_to_rgb(msg, exact_size=False), path, png_level)


def default_camera_pose(camera_xyz: Sequence[float] = DEFAULT_CAMERA_XYZ,
                        camera_rpy: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Pose (4x4, in base_link) of the optical frame of a camera mounted at ``camera_xyz`` (m)
    with body orientation ``camera_rpy`` (rad, R = Rz(yaw) Ry(pitch) Rx(roll); the planner
    node's ``camera_xyz``/``camera_rpy`` convention: zero looks straight ahead)."""
    if len(camera_xyz) != 3 or len(camera_rpy) != 3:
        raise ValueError(f'camera_xyz and camera_rpy need 3 values each, got '
                         f'{list(camera_xyz)} and {list(camera_rpy)}')
    roll, pitch, yaw = (float(v) for v in camera_rpy)
    body = Rotation.from_euler('ZYX', [yaw, pitch, roll]).as_matrix()
    pose = np.eye(4)
    # Optical axes in the camera body: z forward (= x), x right (= -y), y down (= -z).
    pose[:3, :3] = body @ np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pose[:3, 3] = np.asarray(camera_xyz, dtype=np.float64)
    return pose


def calibration_from(K, camera_pose_in_base) -> Calibration:
    """Calibration mapping model-frame points to pixels, from CameraInfo K and the camera pose.

    ``camera_pose_in_base`` is the optical frame's pose in REP-103 base_link (4x4), so
    ``RT = inv(pose) @ model_to_ros``.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    RT = np.linalg.inv(np.asarray(camera_pose_in_base, dtype=np.float64)) @ _MODEL_TO_ROS
    return Calibration(K=K, RT=RT)
