"""ROS messages <-> numpy for the planner node (message classes only, no rclpy).

Camera input: ``sensor_msgs/Image`` and ``sensor_msgs/CompressedImage`` (JPEG, PNG) become an
(H, W, 3) uint8 RGB array by the project's one pixel conversion (``offroad_vla_planner.pixels``,
which the bag reader shares), after checks that the header fields agree with the data; anything
else raises :class:`InvalidImageError` naming the field and value, so the node can count it and
go on. ``check_image`` / ``check_compressed_image`` are the cheap checks (no pixel decoded) a
callback runs; ``image_to_rgb`` / ``compressed_to_rgb`` check and convert.

Output: a :class:`~offroad_vla_planner.plan.Plan` becomes a REP-103 ``nav_msgs/Path`` (DESIGN.md
section 2: model frame -> base_link, poses oriented along the path, pitch from the slope, stamp
of the source image, each pose stamped with its own time), optionally transformed into a fixed
frame (``odom``) with the vehicle's pose at the image stamp; "no plan" is an empty Path with the
image stamp. The reasoning becomes a ``std_msgs/String`` and a ``visualization_msgs/MarkerArray``
(line strip coloured by elevation, text); node statistics become a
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
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Path
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import ColorRGBA, Header, String
from visualization_msgs.msg import Marker, MarkerArray

from offroad_vla_planner import pixels
from offroad_vla_planner.pixels import COMPRESSED_FORMATS
from offroad_vla_planner.plan import Plan
from offroad_vla_planner.trajectory import model_to_ros, path_orientations, validate_waypoints


# ---------------------------------------------------------------------------- camera input

def check_image(msg: Image) -> pixels.RawLayout:
    """The cheap checks of a raw ``sensor_msgs/Image`` (header fields against the data size);
    no pixel is read. Raises :class:`InvalidImageError` (see ``pixels.check_raw``)."""
    return pixels.check_raw(msg.height, msg.width, msg.encoding, msg.step, len(msg.data),
                            bool(msg.is_bigendian))


def image_to_rgb(msg: Image) -> np.ndarray:
    """Convert a raw ``sensor_msgs/Image`` to a contiguous (H, W, 3) uint8 RGB array.

    mono16 is scaled linearly from the full 16-bit range to 8 bits (65535 -> 255); its byte
    order follows ``is_bigendian``. Alpha channels are dropped.

    Raises:
        InvalidImageError: unsupported ``encoding``; ``width``/``height`` zero or absurd;
            ``step`` smaller than a row or not a whole number of pixels' channel size; ``data``
            size different from ``step * height``.
    """
    return pixels.raw_to_rgb(check_image(msg), msg.data)


def check_compressed_image(msg: CompressedImage) -> Tuple[bytes, pixels.CompressedHeader]:
    """The cheap checks of a ``sensor_msgs/CompressedImage``: container signature, JPEG
    end-of-image marker and the dimensions in the header; returns (data, header) for
    ``compressed_to_rgb``. Raises :class:`InvalidImageError` (``pixels.check_compressed``)."""
    data = bytes(msg.data)
    return data, pixels.check_compressed(data, msg.format)


def compressed_to_rgb(msg: CompressedImage) -> np.ndarray:
    """Decode a JPEG or PNG ``sensor_msgs/CompressedImage`` to (H, W, 3) uint8 RGB.

    The container is recognised from the data's signature, not the free-form ``format``
    string (drivers fill it inconsistently: ``jpeg``, ``rgb8; jpeg compressed bgr8``, ...).
    A JPEG without its end-of-image marker is rejected: libjpeg would silently fill the
    missing part of a truncated frame with grey.

    Raises:
        InvalidImageError: empty data, a container other than JPEG/PNG (e.g.
            ``compressedDepth``), truncated or undecodable data, a header claiming more
            pixels than the data can hold.
    """
    data, header = check_compressed_image(msg)
    return pixels.decode_compressed(data, msg.format, header)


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

def add_seconds(stamp: Time, seconds: float) -> Time:
    """``stamp`` + ``seconds`` as a ``builtin_interfaces/Time``."""
    ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec) + int(round(seconds * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def waypoints_to_path(waypoints_model, stamp: Time, frame_id: str, dt: Optional[float] = None,
                      transform=None) -> Path:
    """REP-103 ``nav_msgs/Path`` from (N, 3) model-frame waypoints.

    The header carries ``stamp`` (the source image's) and ``frame_id``. Pose i is stamped with
    its own time, ``stamp + (i + 1) * dt`` (the waypoints are ``dt`` apart), or with ``stamp``
    when ``dt`` is None (distance-spaced targets). ``transform``
    (``poses.RigidTransform``): the vehicle's pose in ``frame_id`` at the image stamp; the
    base_link waypoints are moved into ``frame_id`` with it. Without it ``frame_id`` is the
    vehicle frame itself.

    Raises:
        ValueError: if the waypoints are not a finite (N, 3) array or ``frame_id`` is empty.
    """
    if not frame_id:
        raise ValueError('frame_id must be a non-empty string')
    points = model_to_ros(validate_waypoints(waypoints_model, name='waypoints'))
    quats = path_orientations(points)
    if transform is not None:
        points = transform.apply(points)
        quats = transform.rotate(quats)
    path = Path()
    path.header.stamp = stamp
    path.header.frame_id = frame_id
    poses = []
    for i, ((x, y, z), (qx, qy, qz, qw)) in enumerate(zip(points.tolist(), quats.tolist())):
        pose = PoseStamped()
        pose.header.stamp = stamp if dt is None else add_seconds(stamp, (i + 1) * dt)
        pose.header.frame_id = frame_id
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = x, y, z
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = qx, qy, qz, qw
        poses.append(pose)
    path.poses = poses
    return path


def empty_path(stamp: Time, frame_id: str) -> Path:
    """The documented "no plan": a Path without poses, stamped with the image (Nav2's
    controllers and most others stop on it)."""
    path = Path()
    path.header.stamp = stamp
    path.header.frame_id = frame_id
    return path


def path_points(path: Path) -> np.ndarray:
    """(N, 3) positions of a Path's poses."""
    return np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                     for p in path.poses], dtype=np.float64).reshape(-1, 3)


# Marker namespaces and ids (one of each, replaced on every plan).
MARKER_PATH_NS = 'planner_path'
MARKER_TEXT_NS = 'planner_text'
# Elevation colour scale: |dz| of this many metres from the start saturates blue/red.
ELEVATION_COLOUR_RANGE_M = 1.0


def elevation_colour(dz: float, scale: float = ELEVATION_COLOUR_RANGE_M) -> ColorRGBA:
    """Blue (down) -> green (level) -> red (up) for a height ``dz`` relative to the start."""
    u = max(-1.0, min(1.0, dz / scale)) if scale > 0 else 0.0
    if u >= 0:
        return ColorRGBA(r=float(u), g=float(1.0 - u), b=0.0, a=1.0)
    return ColorRGBA(r=0.0, g=float(1.0 + u), b=float(-u), a=1.0)


def plan_markers(path: Path, origin, text: str, ok: bool = True,
                 line_width: float = 0.15, text_height: float = 0.5) -> MarkerArray:
    """RViz/Foxglove markers of one plan, in the Path's frame and stamped with its stamp.

    A LINE_STRIP from ``origin`` (the vehicle's position at the image time, (3,)) through the
    waypoints, each point coloured by its elevation relative to the start (blue down, green
    level, red up), and a TEXT_VIEW_FACING marker with ``text`` above the vehicle. With
    ``ok`` False (no plan) the line strip is deleted and the text (the reason) is red.
    """
    header = Header(stamp=path.header.stamp, frame_id=path.header.frame_id)
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    line = Marker(header=header, ns=MARKER_PATH_NS, id=0)
    line.pose.orientation.w = 1.0
    if ok and path.poses:
        line.type, line.action = Marker.LINE_STRIP, Marker.ADD
        line.scale.x = float(line_width)
        points = np.vstack([origin, path_points(path)])
        line.points = [Point(x=x, y=y, z=z) for x, y, z in points.tolist()]
        line.colors = [elevation_colour(z - origin[2]) for z in points[:, 2].tolist()]
        line.color = ColorRGBA(r=0.0, g=1.0, b=0.0, a=1.0)
    else:
        line.action = Marker.DELETE
    label = Marker(header=header, ns=MARKER_TEXT_NS, id=0, type=Marker.TEXT_VIEW_FACING,
                   action=Marker.ADD, text=text or ' ')
    label.pose.position.x, label.pose.position.y = float(origin[0]), float(origin[1])
    label.pose.position.z = float(origin[2]) + 2.0
    label.pose.orientation.w = 1.0
    label.scale.z = float(text_height)
    label.color = (ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0) if ok
                   else ColorRGBA(r=1.0, g=0.2, b=0.2, a=1.0))
    return MarkerArray(markers=[line, label])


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
