"""ROS messages <-> numpy for the planner node (message classes only, no rclpy).

Camera input: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8, mono16) and
``sensor_msgs/CompressedImage`` (JPEG, PNG) become an (H, W, 3) uint8 RGB array, after checks
that the header fields agree with the data; anything else raises :class:`InvalidImageError`
naming the field and value, so the node can count it and go on.

Output: a :class:`~offroad_vla_planner.plan.Plan` becomes a REP-103 ``nav_msgs/Path`` (DESIGN.md
section 2: model frame -> base_link, poses oriented along the path, pitch from the slope, stamp
of the source image) and a ``std_msgs/String``; node statistics become a
``diagnostic_msgs/DiagnosticArray``; the debug view draws the path into the camera frame with
the ``CameraInfo`` intrinsics and a configurable camera pose.
"""
from __future__ import annotations

import array
import math
from typing import Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header, String

from offroad_vla_planner.plan import Plan
from offroad_vla_planner.trajectory import model_to_ros, path_orientations, validate_waypoints

# encoding -> (channels, numpy dtype of one channel)
RAW_ENCODINGS = {
    'rgb8': (3, np.uint8),
    'bgr8': (3, np.uint8),
    'rgba8': (4, np.uint8),
    'bgra8': (4, np.uint8),
    'mono8': (1, np.uint8),
    'mono16': (1, np.uint16),
}
COMPRESSED_FORMATS = ('jpeg', 'png')

_JPEG_MAGIC = b'\xff\xd8\xff'
_JPEG_EOI = b'\xff\xd9'
_PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
# Largest side accepted; beyond it a header is corrupt rather than a camera.
MAX_IMAGE_SIDE = 16384


class InvalidImageError(ValueError):
    """A camera message that cannot be turned into an RGB image (the message says why)."""


# ---------------------------------------------------------------------------- camera input

def image_to_rgb(msg: Image) -> np.ndarray:
    """Convert a raw ``sensor_msgs/Image`` to a contiguous (H, W, 3) uint8 RGB array.

    mono16 is scaled linearly from the full 16-bit range to 8 bits (65535 -> 255); its byte
    order follows ``is_bigendian``. Alpha channels are dropped.

    Raises:
        InvalidImageError: unsupported ``encoding``; ``width``/``height`` zero or absurd;
            ``step`` smaller than a row or not a whole number of pixels' channel size; ``data``
            size different from ``step * height``.
    """
    encoding = msg.encoding
    if encoding not in RAW_ENCODINGS:
        raise InvalidImageError(f'unsupported encoding {encoding!r}; supported: '
                                f'{sorted(RAW_ENCODINGS)}')
    channels, dtype = RAW_ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    _check_size(width, height)
    itemsize = np.dtype(dtype).itemsize
    row_bytes = width * channels * itemsize
    if step < row_bytes:
        raise InvalidImageError(f'step {step} is smaller than one row of {width} {encoding} '
                                f'pixels ({row_bytes} bytes)')
    if step % itemsize:
        raise InvalidImageError(f'step {step} is not a multiple of the {itemsize}-byte channel '
                                f'size of {encoding}')
    size = len(msg.data)
    if size != step * height:
        raise InvalidImageError(f'data has {size} bytes, but step {step} x height {height} = '
                                f'{step * height}')
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    rows = buf.reshape(height, step)[:, :row_bytes]
    if itemsize == 2:
        order = '>' if msg.is_bigendian else '<'
        pixels = np.ascontiguousarray(rows).view(np.dtype(order + 'u2'))
        gray = ((pixels.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
        return np.ascontiguousarray(np.repeat(gray.reshape(height, width, 1), 3, axis=2))
    pixels = rows.reshape(height, width, channels)
    if encoding == 'rgb8':
        return np.ascontiguousarray(pixels)
    if encoding == 'bgr8' or encoding == 'bgra8':
        return np.ascontiguousarray(pixels[:, :, 2::-1])
    if encoding == 'rgba8':
        return np.ascontiguousarray(pixels[:, :, :3])
    return np.ascontiguousarray(np.repeat(pixels, 3, axis=2))  # mono8


def compressed_to_rgb(msg: CompressedImage) -> np.ndarray:
    """Decode a JPEG or PNG ``sensor_msgs/CompressedImage`` to (H, W, 3) uint8 RGB.

    The container is recognised from the data's signature, not the free-form ``format``
    string (drivers fill it inconsistently: ``jpeg``, ``rgb8; jpeg compressed bgr8``, ...).
    A JPEG without its end-of-image marker is rejected: libjpeg would silently fill the
    missing part of a truncated frame with grey.

    Raises:
        InvalidImageError: empty data, a container other than JPEG/PNG (e.g.
            ``compressedDepth``), truncated or undecodable data.
    """
    data = bytes(msg.data)
    fmt = msg.format
    if not data:
        raise InvalidImageError(f'compressed image (format {fmt!r}) has no data')
    if data.startswith(_JPEG_MAGIC):
        if not data.rstrip(b'\x00').endswith(_JPEG_EOI):
            raise InvalidImageError(f'JPEG data ({len(data)} bytes) is truncated: no '
                                    f'end-of-image marker')
    elif not data.startswith(_PNG_MAGIC):
        raise InvalidImageError(f'compressed data (format {fmt!r}) is neither JPEG nor PNG; '
                                f'supported: {COMPRESSED_FORMATS}')
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise InvalidImageError(f'could not decode {len(data)} bytes of {fmt!r} data')
    _check_size(bgr.shape[1], bgr.shape[0])
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _check_size(width: int, height: int) -> None:
    if width <= 0 or height <= 0:
        raise InvalidImageError(f'empty image: width {width}, height {height}')
    if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE:
        raise InvalidImageError(f'image size {width}x{height} exceeds {MAX_IMAGE_SIDE} pixels')


def rgb_to_image(rgb: np.ndarray, header: Optional[Header] = None,
                 encoding: str = 'rgb8') -> Image:
    """Build a ``sensor_msgs/Image`` from (H, W, 3) uint8 RGB (encoding rgb8 or bgr8)."""
    rgb = _check_rgb(rgb)
    if encoding == 'bgr8':
        rgb = rgb[:, :, ::-1]
    elif encoding != 'rgb8':
        raise ValueError(f"encoding must be 'rgb8' or 'bgr8', got {encoding!r}")
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width = int(rgb.shape[0]), int(rgb.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = 3 * msg.width
    # array.array skips the per-element check the generated setter runs on other sequences.
    msg.data = array.array('B', np.ascontiguousarray(rgb).tobytes())
    return msg


def rgb_to_compressed(rgb: np.ndarray, header: Optional[Header] = None, fmt: str = 'jpeg',
                      quality: int = 90) -> CompressedImage:
    """Encode (H, W, 3) uint8 RGB as a JPEG or PNG ``sensor_msgs/CompressedImage``."""
    rgb = _check_rgb(rgb)
    if fmt not in COMPRESSED_FORMATS:
        raise ValueError(f'fmt must be one of {COMPRESSED_FORMATS}, got {fmt!r}')
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == 'jpeg' else []
    ok, encoded = cv2.imencode('.jpg' if fmt == 'jpeg' else '.png', rgb[:, :, ::-1], params)
    if not ok:
        raise ValueError(f'cv2 could not encode a {rgb.shape} image as {fmt}')
    msg = CompressedImage()
    if header is not None:
        msg.header = header
    msg.format = fmt
    msg.data = array.array('B', encoded.tobytes())
    return msg


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f'rgb must be an (H, W, 3) uint8 array, got shape {rgb.shape} '
                         f'dtype {rgb.dtype}')
    return rgb


# ---------------------------------------------------------------------------- planner output

def waypoints_to_path(waypoints_model, stamp: Time, frame_id: str) -> Path:
    """REP-103 ``nav_msgs/Path`` from (N, 3) model-frame waypoints.

    Every pose shares the path header: ``stamp`` (the source image's) and ``frame_id``.

    Raises:
        ValueError: if the waypoints are not a finite (N, 3) array or ``frame_id`` is empty.
    """
    if not frame_id:
        raise ValueError('frame_id must be a non-empty string')
    points = model_to_ros(validate_waypoints(waypoints_model, name='waypoints'))
    quats = path_orientations(points)
    path = Path()
    path.header.stamp = stamp
    path.header.frame_id = frame_id
    poses = []
    for (x, y, z), (qx, qy, qz, qw) in zip(points.tolist(), quats.tolist()):
        pose = PoseStamped()
        pose.header.stamp = stamp
        pose.header.frame_id = frame_id
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = x, y, z
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = qx, qy, qz, qw
        poses.append(pose)
    path.poses = poses
    return path


def check_plan(plan: Plan, num_waypoints: Optional[int] = None) -> Optional[str]:
    """Why ``plan`` must not be published as a Path, or None when it is fine.

    A plan is rejected when the planner flagged it invalid, or when its waypoints are not a
    finite (``num_waypoints``, 3) array within the trajectory bounds.
    """
    if plan.error:
        return str(plan.error)
    if plan.waypoints is None:
        return 'the planner returned no waypoints'
    try:
        validate_waypoints(plan.waypoints, num_waypoints=num_waypoints)
    except ValueError as exc:
        return str(exc)
    return None


def plan_text(plan: Plan, problem: Optional[str] = None) -> String:
    """The reasoning ``std_msgs/String``: the description, or why no Path was published."""
    description = ' '.join((plan.description or '').split())
    if problem is None:
        return String(data=description)
    text = f'[no valid trajectory: {problem}]'
    if description:
        text += ' ' + description
    return String(data=text)


def diagnostics(stamp: Time, name: str, level, message: str,
                values: Mapping[str, object], hardware_id: str = '') -> DiagnosticArray:
    """One-status ``DiagnosticArray``; values are formatted (floats with 6 significant digits).

    ``level`` is one of ``DiagnosticStatus.OK/WARN/ERROR/STALE`` (one byte) or its int value.
    """
    status = DiagnosticStatus()
    status.level = level if isinstance(level, bytes) else bytes([int(level)])
    status.name = name
    status.message = message
    status.hardware_id = hardware_id
    status.values = [KeyValue(key=str(k), value=_format_value(v)) for k, v in values.items()]
    out = DiagnosticArray()
    out.header.stamp = stamp
    out.status = [status]
    return out


def _format_value(value: object) -> str:
    if isinstance(value, float):
        return 'nan' if math.isnan(value) else f'{value:.6g}'
    return str(value)


# ---------------------------------------------------------------------------- debug view

def camera_matrix(info: CameraInfo, image_size: Optional[Tuple[int, int]] = None
                  ) -> np.ndarray:
    """3x3 intrinsics from ``CameraInfo.k``, rescaled when the image has another size.

    ``image_size`` is (width, height) of the image the points are drawn on; a camera driver
    that publishes a resized image but the full-size CameraInfo is common.

    Raises:
        ValueError: if ``k`` has no positive focal lengths.
    """
    k = np.asarray(info.k, dtype=np.float64).reshape(3, 3).copy()
    if not (k[0, 0] > 0 and k[1, 1] > 0 and np.all(np.isfinite(k))):
        raise ValueError(f'CameraInfo.k has no valid focal lengths: {info.k.tolist()}')
    if image_size is not None and info.width > 0 and info.height > 0:
        sx, sy = image_size[0] / info.width, image_size[1] / info.height
        k[0] *= sx
        k[1] *= sy
    return k


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll) (REP-103 fixed-axis roll, pitch, yaw)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


# Camera body (x forward, y left, z up) -> optical frame (x right, y down, z forward).
_BODY_TO_OPTICAL = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def project_points(points_ros, k: np.ndarray, camera_xyz: Sequence[float],
                   camera_rpy: Sequence[float], min_depth: float = 0.1
                   ) -> Tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of REP-103 points into the image (lens distortion ignored).

    ``camera_xyz``/``camera_rpy`` are the camera body pose (x forward, y left, z up) in the
    path's frame, metres and radians. Returns (uv (N, 2) float pixels, in_front (N,) bool);
    points less than ``min_depth`` in front of the camera get NaN pixels.
    """
    p = np.asarray(points_ros, dtype=np.float64).reshape(-1, 3)
    if len(camera_xyz) != 3 or len(camera_rpy) != 3:
        raise ValueError(f'camera_xyz and camera_rpy need 3 values each, got '
                         f'{list(camera_xyz)} and {list(camera_rpy)}')
    rot = rotation_rpy(*camera_rpy)
    body = (p - np.asarray(camera_xyz, dtype=np.float64)) @ rot  # = R^T (p - t) per row
    optical = body @ _BODY_TO_OPTICAL.T
    depth = optical[:, 2]
    in_front = depth >= min_depth
    uv = np.full((len(p), 2), np.nan)
    if np.any(in_front):
        proj = optical[in_front] @ np.asarray(k, dtype=np.float64).T
        uv[in_front] = proj[:, :2] / proj[:, 2:3]
    return uv, in_front


def draw_path(rgb: np.ndarray, uv: np.ndarray, in_front: np.ndarray,
              color: Tuple[int, int, int] = (255, 64, 0)) -> np.ndarray:
    """A copy of ``rgb`` with the projected path drawn: the ego origin is not drawn, segments
    join consecutive visible waypoints and each visible waypoint gets a dot."""
    out = np.ascontiguousarray(_check_rgb(rgb)).copy()
    thickness = max(1, out.shape[1] // 320)
    # cv2 draws with integer pixels; clip far off-screen values so int conversion stays sane.
    limit = 4 * max(out.shape[:2])
    pts = [None if not ok else tuple(int(round(float(np.clip(c, -limit, limit)))) for c in q)
           for q, ok in zip(uv, in_front)]
    for a, b in zip(pts[:-1], pts[1:]):
        if a is not None and b is not None:
            cv2.line(out, a, b, color, thickness, cv2.LINE_AA)
    for q in pts:
        if q is not None:
            cv2.circle(out, q, 2 * thickness + 1, color, -1, cv2.LINE_AA)
    return out
