"""Message <-> numpy conversion of the planner node, on message objects only (no rclpy graph)."""
import array
import json
import math

import cv2
import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from offroad_vla_planner import messages
from offroad_vla_planner.pixels import InvalidImageError
from offroad_vla_planner.plan import Plan
from offroad_vla_planner.trajectory import model_to_ros


def _rgb(height=6, width=5, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def _raw(pixels: np.ndarray, encoding: str, pad: int = 0, bigendian: bool = False) -> Image:
    """An Image whose rows carry ``pad`` extra bytes, as many drivers align rows."""
    height, width = pixels.shape[:2]
    rows = pixels.reshape(height, -1).view(np.uint8)
    rows = np.concatenate([rows, np.full((height, pad), 7, np.uint8)], axis=1)
    return Image(height=height, width=width, encoding=encoding, is_bigendian=int(bigendian),
                 step=rows.shape[1], data=array.array('B', rows.tobytes()))


# ---------------------------------------------------------------------------- raw images

@pytest.mark.parametrize('pad', [0, 3])
def test_color_encodings_convert_to_rgb(pad):
    rgb = _rgb()
    alpha = np.full(rgb.shape[:2] + (1,), 9, np.uint8)
    cases = {
        'rgb8': rgb,
        'bgr8': rgb[:, :, ::-1],
        'rgba8': np.concatenate([rgb, alpha], axis=2),
        'bgra8': np.concatenate([rgb[:, :, ::-1], alpha], axis=2),
    }
    for encoding, pixels in cases.items():
        out = messages.image_to_rgb(_raw(np.ascontiguousarray(pixels), encoding, pad))
        assert out.dtype == np.uint8 and out.shape == rgb.shape and out.flags.c_contiguous
        np.testing.assert_array_equal(out, rgb, err_msg=encoding)


def test_mono8_becomes_grey_rgb():
    grey = _rgb()[:, :, 0].copy()
    out = messages.image_to_rgb(_raw(grey, 'mono8', pad=1))
    for c in range(3):
        np.testing.assert_array_equal(out[:, :, c], grey)


@pytest.mark.parametrize('bigendian', [False, True])
def test_mono16_is_scaled_to_eight_bits_in_either_byte_order(bigendian):
    values = np.array([[0, 257, 32896, 65535]], dtype=np.uint16)
    stored = values.astype('>u2' if bigendian else '<u2')
    msg = _raw(stored.view(np.uint8).reshape(1, 4, 2), 'mono16', bigendian=bigendian)
    msg.step = 8
    out = messages.image_to_rgb(msg)
    np.testing.assert_array_equal(out[0, :, 0], [0, 1, 128, 255])
    np.testing.assert_array_equal(out[..., 0], out[..., 2])


def test_unsupported_encoding_is_named():
    msg = _raw(_rgb(), 'rgb8')
    msg.encoding = '32FC1'
    with pytest.raises(InvalidImageError, match=r"unsupported encoding '32FC1'"):
        messages.image_to_rgb(msg)


def test_step_smaller_than_a_row_is_rejected():
    msg = _raw(_rgb(), 'rgb8')
    msg.step = 14
    with pytest.raises(InvalidImageError, match='step 14 is smaller than one row'):
        messages.image_to_rgb(msg)


def test_odd_step_of_sixteen_bit_rows_is_read_row_by_row():
    """The bag reader always accepted padded 16-bit rows of odd length; the shared
    conversion does too (each row is copied before it is read as 16-bit values)."""
    values = np.array([[0, 65535, 257], [32896, 514, 65535]], dtype='<u2')
    msg = _raw(values.view(np.uint8).reshape(2, 3, 2), 'mono16', pad=1)
    assert msg.step == 7
    np.testing.assert_array_equal(messages.image_to_rgb(msg)[..., 1],
                                  [[0, 255, 1], [128, 2, 255]])


@pytest.mark.parametrize('delta', [-1, 1, -15])
def test_data_size_must_equal_step_times_height(delta):
    msg = _raw(_rgb(), 'rgb8')
    data = bytes(msg.data)
    msg.data = array.array('B', data[:delta] if delta < 0 else data + bytes(delta))
    with pytest.raises(InvalidImageError, match=r'data has \d+ bytes, but step 15 x height 6'):
        messages.image_to_rgb(msg)


def test_width_height_that_disagree_with_data_are_rejected():
    msg = _raw(_rgb(), 'rgb8')
    msg.height = 7
    with pytest.raises(InvalidImageError, match='height 7'):
        messages.image_to_rgb(msg)


def test_empty_image_is_rejected():
    with pytest.raises(InvalidImageError, match='empty image: width 0, height 0'):
        messages.image_to_rgb(Image(encoding='rgb8'))


def test_rgb_to_image_round_trips_both_orders():
    rgb = _rgb(4, 3)
    for encoding in ('rgb8', 'bgr8'):
        msg = messages.rgb_to_image(rgb, encoding=encoding)
        assert (msg.width, msg.height, msg.step) == (3, 4, 9)
        np.testing.assert_array_equal(messages.image_to_rgb(msg), rgb)
    with pytest.raises(ValueError, match="encoding must be 'rgb8' or 'bgr8', got 'mono8'"):
        messages.rgb_to_image(rgb, encoding='mono8')
    with pytest.raises(ValueError, match=r'shape \(4, 3\)'):
        messages.rgb_to_image(rgb[:, :, 0])


# ---------------------------------------------------------------------------- compressed

def _smooth(height=48, width=64):
    yy, xx = np.mgrid[0:height, 0:width]
    return np.stack([xx * 4, yy * 5, (xx + yy) * 2], axis=2).clip(0, 255).astype(np.uint8)


def test_png_decodes_exactly_and_jpeg_closely():
    rgb = _smooth()
    png = messages.rgb_to_compressed(rgb, fmt='png')
    np.testing.assert_array_equal(messages.compressed_to_rgb(png), rgb)
    jpeg = messages.rgb_to_compressed(rgb, fmt='jpeg', quality=95)
    decoded = messages.compressed_to_rgb(jpeg)
    assert decoded.shape == rgb.shape
    # Channel order: a BGR/RGB swap would give errors of ~100 grey levels here.
    assert np.abs(decoded.astype(int) - rgb).mean() < 3.0


def test_container_is_recognised_from_the_data_not_the_format_string():
    rgb = _smooth()
    msg = messages.rgb_to_compressed(rgb, fmt='png')
    msg.format = 'rgb8; jpeg compressed bgr8'
    np.testing.assert_array_equal(messages.compressed_to_rgb(msg), rgb)


def test_grey_png_becomes_three_channels():
    grey = _smooth()[:, :, 0]
    ok, data = cv2.imencode('.png', grey)
    assert ok
    out = messages.compressed_to_rgb(CompressedImage(format='png',
                                                     data=array.array('B', data.tobytes())))
    assert out.shape == grey.shape + (3,)
    np.testing.assert_array_equal(out[:, :, 1], grey)


def _compressed(data: bytes, fmt='jpeg') -> CompressedImage:
    return CompressedImage(format=fmt, data=array.array('B', data))


def test_bad_compressed_data_is_rejected_with_reason():
    jpeg = bytes(messages.rgb_to_compressed(_smooth(), fmt='jpeg').data)
    with pytest.raises(InvalidImageError, match='has no data'):
        messages.compressed_to_rgb(_compressed(b''))
    with pytest.raises(InvalidImageError, match="format 'compressedDepth png'.*neither JPEG"):
        # compressedDepth prepends a 12-byte header to its PNG.
        messages.compressed_to_rgb(_compressed(bytes(12) + jpeg, 'compressedDepth png'))
    with pytest.raises(InvalidImageError, match='truncated'):
        messages.compressed_to_rgb(_compressed(jpeg[:len(jpeg) // 2]))
    with pytest.raises(InvalidImageError, match='could not decode'):
        messages.compressed_to_rgb(_compressed(jpeg[:4] + bytes(range(256)) * 4 + b'\xff\xd9'))
    png = bytes(messages.rgb_to_compressed(_smooth(), fmt='png').data)
    with pytest.raises(InvalidImageError, match='could not decode'):
        messages.compressed_to_rgb(_compressed(png[:40], 'png'))


# ---------------------------------------------------------------------------- Path, String

def _quat_rotate(q, v):
    x, y, z, w = q
    u = np.array([x, y, z])
    return 2 * np.dot(u, v) * u + (w * w - np.dot(u, u)) * np.asarray(v) + 2 * w * np.cross(u, v)


def test_path_is_rep103_with_source_stamp_and_frame(real_data_dir):
    line = (real_data_dir / 'test_frames_claude_haiku_outputs.jsonl').open().readline()
    points_model = np.asarray(json.loads(line)['gt_points'][:8])
    stamp = Time(sec=1623733081, nanosec=524000000)
    path = messages.waypoints_to_path(points_model, stamp, 'base_link')
    assert path.header.stamp == stamp and path.header.frame_id == 'base_link'
    assert len(path.poses) == 8
    got = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                    for p in path.poses])
    # x_ros = y_model (forward), y_ros = -x_model (left), z carried through.
    np.testing.assert_allclose(got[:, 0], points_model[:, 1])
    np.testing.assert_allclose(got[:, 1], -points_model[:, 0])
    np.testing.assert_allclose(got[:, 2], points_model[:, 2])
    previous = np.zeros(3)
    for pose, point in zip(path.poses, got):
        assert pose.header.stamp == stamp and pose.header.frame_id == 'base_link'
        o = pose.pose.orientation
        q = np.array([o.x, o.y, o.z, o.w])
        assert math.isclose(np.linalg.norm(q), 1.0, rel_tol=1e-9)
        # Each pose's x axis points along its segment, slope included (no roll).
        step = point - previous
        np.testing.assert_allclose(_quat_rotate(q, [1, 0, 0]), step / np.linalg.norm(step),
                                   atol=1e-9)
        previous = point


def test_path_rejects_bad_waypoints_and_empty_frame():
    with pytest.raises(ValueError, match='frame_id'):
        messages.waypoints_to_path(np.ones((8, 3)), Time(), '')
    with pytest.raises(ValueError, match=r'shape \(N, 3\), got \(8, 2\)'):
        messages.waypoints_to_path(np.ones((8, 2)), Time(), 'base_link')


def _plan(waypoints=None, error=None, description='gentle left turn, uphill'):
    return Plan(description, waypoints, error=error)


def test_check_plan_says_why_a_plan_is_not_publishable():
    good = np.tile([0.0, 1.0, 0.0], (8, 1))
    assert messages.check_plan(_plan(good), num_waypoints=8) is None
    assert messages.check_plan(_plan(good, error='parse failed'), 8) == 'parse failed'
    assert 'no waypoints' in messages.check_plan(_plan(None), 8)
    assert 'has 3 waypoints, expected 8' in messages.check_plan(_plan(good[:3]), 8)
    bad = good.copy()
    bad[2, 1] = np.nan
    assert 'non-finite' in messages.check_plan(_plan(bad), 8)
    bad[2, 1] = 1e6
    assert 'beyond the bound' in messages.check_plan(_plan(bad), 8)


def test_plan_text_is_the_description_or_the_reason():
    assert messages.plan_text(_plan(description=' keep\n right ')).data == 'keep right'
    text = messages.plan_text(_plan(), 'trajectory has 3 waypoints, expected 8').data
    assert text == ('[no valid trajectory: trajectory has 3 waypoints, expected 8] '
                    'gentle left turn, uphill')
    assert messages.plan_text(_plan(description=''), 'empty').data == \
        '[no valid trajectory: empty]'


def test_diagnostics_carry_level_and_formatted_values():
    out = messages.diagnostics(Time(sec=5), 'planner', DiagnosticStatus.WARN, 'slow',
                               {'frames_dropped': 3, 'latency_ms': 12.3456789,
                                'rate': math.nan, 'last_error': 'boom'}, hardware_id='/cam')
    assert out.header.stamp.sec == 5 and len(out.status) == 1
    status = out.status[0]
    assert status.level == DiagnosticStatus.WARN and status.message == 'slow'
    assert status.hardware_id == '/cam'
    assert {kv.key: kv.value for kv in status.values} == {
        'frames_dropped': '3', 'latency_ms': '12.3457', 'rate': 'nan', 'last_error': 'boom'}
    assert messages.diagnostics(Time(), 'p', 2, '', {}).status[0].level == \
        DiagnosticStatus.ERROR


# ---------------------------------------------------------------------------- debug view

K = np.array([[400.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])


def test_camera_matrix_rescales_to_the_image_size():
    info = CameraInfo(width=1280, height=960, k=K.ravel().tolist())
    np.testing.assert_allclose(messages.camera_matrix(info), K)
    half = messages.camera_matrix(info, (640, 480))
    np.testing.assert_allclose(half, [[200, 0, 160], [0, 200, 120], [0, 0, 1]])
    with pytest.raises(ValueError, match='focal lengths'):
        messages.camera_matrix(CameraInfo())


def test_projection_geometry():
    xyz = [0.0, 0.0, 1.5]
    points = np.array([[10.0, 0.0, 1.5], [10.0, 2.0, 1.5], [10.0, 0.0, 0.0], [-5.0, 0.0, 0.0]])
    uv, front = messages.project_points(points, K, xyz, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(uv[0], [320.0, 240.0])
    assert uv[1, 0] < 320.0 and math.isclose(uv[1, 1], 240.0)   # left of centre
    assert uv[2, 1] > 240.0 and math.isclose(uv[2, 0], 320.0)   # ground is below the horizon
    assert front.tolist() == [True, True, True, False] and np.all(np.isnan(uv[3]))
    # Positive pitch tilts the camera down (REP-103): the horizon point moves up in the image.
    uv_down, _ = messages.project_points(points[:1], K, xyz, [0.0, 0.1, 0.0])
    assert uv_down[0, 1] < 240.0


def test_projection_agrees_with_opencv():
    rng = np.random.default_rng(3)
    points = np.column_stack([rng.uniform(3, 30, 20), rng.uniform(-5, 5, 20),
                              rng.uniform(-1, 1, 20)])
    xyz, rpy = [0.4, -0.1, 1.3], [0.02, 0.15, -0.05]
    uv, front = messages.project_points(points, K, xyz, rpy)
    assert front.all()
    # OpenCV's extrinsics: world (base_link) -> optical camera frame.
    rot_body = messages.rotation_rpy(*rpy)
    body_to_opt = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], dtype=float)
    r = body_to_opt @ rot_body.T
    t = -r @ np.asarray(xyz)
    expected, _ = cv2.projectPoints(points, cv2.Rodrigues(r)[0], t, K, np.zeros(5))
    np.testing.assert_allclose(uv, expected.reshape(-1, 2), atol=1e-6)


def test_draw_path_marks_visible_points_only_on_a_copy():
    image = np.full((480, 640, 3), 30, np.uint8)
    points = model_to_ros(np.array([[0.0, 4.0 * i, 0.0] for i in range(1, 9)]))
    uv, front = messages.project_points(points, K, [0.0, 0.0, 1.5], [0.0, 0.0, 0.0])
    out = messages.draw_path(image, uv, front)
    assert np.all(image == 30)
    changed = np.any(out != 30, axis=2)
    assert changed.sum() > 100
    rows, cols = np.nonzero(changed)
    # The path runs straight ahead on the ground: centred, below the horizon.
    assert abs(cols.mean() - 320) < 5 and rows.min() > 240
    nothing = messages.draw_path(image, uv, np.zeros(len(uv), bool))
    assert np.all(nothing == 30)
