"""Trajectory text, parsing (strict and lenient, on the real VLM answers), frames, orientations."""
import json
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from offroad_vla_planner import trajectory as T

# The paper's own point regex (its evaluation scripts), to compare with on the real answers.
_PAPER_NUM = r'[-+]?\d*\.?\d+(?:[eE][-+]?\d+)?'
PAPER_POINT_RE = re.compile(rf'\[\s*({_PAPER_NUM})\s*,\s*({_PAPER_NUM})\s*,\s*({_PAPER_NUM})\s*\]')


def paper_points(text):
    return [[float(v) for v in m.groups()] for m in PAPER_POINT_RE.finditer(text)]


coord = st.floats(-150, 150, allow_nan=False, allow_infinity=False)
waypoints = st.lists(st.tuples(coord, coord, coord), min_size=1, max_size=12).map(np.array)


@settings(max_examples=80, deadline=None)
@given(waypoints, st.integers(0, 4))
def test_round_trip_within_rounding(points, decimals):
    text = T.format_trajectory(points, decimals)
    assert ' ' not in text and '-0.' + '0' * decimals + ']' not in text
    parsed = T.parse_trajectory(text, num_waypoints=len(points))
    assert parsed.shape == points.shape
    assert np.all(np.abs(parsed - points) <= 0.5 * 10.0 ** -decimals + 1e-9)
    # Our own output is also read by the lenient parser and by the paper's regex.
    assert np.array_equal(T.parse_trajectory_lenient(text), parsed)
    assert np.array_equal(np.array(paper_points(text)), parsed)


def test_format_matches_paper_layout_and_completion_split():
    points = np.array([[0.0, 2.0, 0.004], [-0.004, 4.126, -1.5]])
    assert T.format_trajectory(points) == '[0.00,2.00,0.00],[0.00,4.13,-1.50]'
    text = T.format_completion('  Gentle   left turn,\nflat. ', points)
    assert text == 'Gentle left turn, flat.\n<trajectory>\n[0.00,2.00,0.00],[0.00,4.13,-1.50]'
    description, body = T.split_completion(text)
    assert description == 'Gentle left turn, flat.' and body.startswith('[0.00')
    assert T.parse_trajectory(text).shape == (2, 3)
    assert T.split_completion('no marker here') == ('no marker here', None)
    assert T.format_completion('', points).startswith(T.TRAJECTORY_MARKER)


@pytest.mark.parametrize('text, message', [
    ('', 'empty'),
    ('desc\n<trajectory>\n  ', 'empty'),
    ('[1,2,3],[4,5]', r'expected a point "\[x,y,z\]" at character 8'),
    ('[1,2,3] [4,5,6]', r'expected "," or the end after point 1'),
    ('[1,2,3],[4,5,6]x', "found 'x'"),
    ('[1,2,3],', 'at character 8'),
    ('(1,2,3)', 'at character 0'),
    ('[1e400,0,0]', 'non-finite'),
    ('[250,0,0]', 'magnitude 250 m'),
])
def test_strict_parse_errors_name_the_problem(text, message):
    with pytest.raises(ValueError, match=message):
        T.parse_trajectory(text)


def test_strict_parse_count_whitespace_and_type():
    text = '[1, 2, 3] ,\n [4,5,6]'
    assert T.parse_trajectory(text).tolist() == [[1, 2, 3], [4, 5, 6]]
    with pytest.raises(ValueError, match='has 2 waypoints, expected 8'):
        T.parse_trajectory(text, num_waypoints=8)
    with pytest.raises(TypeError, match='str'):
        T.parse_trajectory(b'[1,2,3]')
    with pytest.raises(ValueError, match=r'shape \(N, 3\)'):
        T.format_trajectory(np.zeros((2, 2)))
    with pytest.raises(ValueError, match='decimals'):
        T.format_trajectory(np.zeros((2, 3)), decimals=-1)
    with pytest.raises(ValueError, match='empty'):
        T.validate_waypoints(np.zeros((0, 3)))


@pytest.mark.parametrize('text, expected', [
    ('[0.1,2,0] [0.2,4,0.1]', [[0.1, 2, 0], [0.2, 4, 0.1]]),
    ('Sure! Path: (0.1, 2, 0), (0.2, 4, 0.1).', [[0.1, 2, 0], [0.2, 4, 0.1]]),
    ('0.1,2,0 0.2,4,0.1', [[0.1, 2, 0], [0.2, 4, 0.1]]),
    ('[0.1, 2, 0, 0.2, 4, 0.1]', [[0.1, 2, 0], [0.2, 4, 0.1]]),
    ('0.1 2 0\n0.2 4 0.1', [[0.1, 2, 0], [0.2, 4, 0.1]]),
    ('Bends left.\n<trajectory>\n[\u22120.5,2,0],[\u22121,4,0]', [[-0.5, 2, 0], [-1, 4, 0]]),
])
def test_lenient_recovers_point_sequences(text, expected):
    assert np.allclose(T.parse_trajectory_lenient(text), expected)


@pytest.mark.parametrize('text', [
    '', '   ', 'I cannot plan a trajectory from this image.',
    'Drive 5 m forward, then turn 2 times.',   # prose with numbers
    '[1,2,3] [4,5]',                           # mixed structure
    '1,2,3 4,5',                               # bare numbers not in triplets
    '[500,1,2],[1,2,3]',                       # beyond the magnitude bound
])
def test_lenient_returns_none_when_ambiguous(text):
    assert T.parse_trajectory_lenient(text) is None


def load_answers(real_data_dir):
    path = real_data_dir / 'test_frames_claude_haiku_outputs.jsonl'
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_lenient_on_all_real_answers(real_data_dir):
    rows = load_answers(real_data_dir)
    assert len(rows) == 797
    unicode_minus = 0
    for row in rows:
        text = row['output_text']
        parsed = T.parse_trajectory_lenient(text)
        assert parsed is not None, text
        assert 4 <= len(parsed) <= 9
        # What the paper's regex read, once the unicode minus is made ASCII.
        expected = paper_points(text.replace('\u2212', '-'))
        assert parsed.tolist() == expected, row['key']
        if '\u2212' in text:
            unicode_minus += 1
            assert not row['valid']            # the paper's regex rejected these
            assert np.all(parsed[:, 0] < 0)    # and they all veer left
        else:
            assert row['valid']
            assert parsed.tolist() == paper_points(text)
    assert unicode_minus == 5


def test_frame_conversion():
    model = np.array([[1.0, 2.0, 3.0], [-0.5, 10.0, -1.0]])  # x right, y forward, z up
    ros = T.model_to_ros(model)
    assert ros.tolist() == [[2.0, -1.0, 3.0], [10.0, 0.5, -1.0]]  # x forward, y left
    assert np.array_equal(T.ros_to_model(ros), model)
    assert T.model_to_ros([0.0, 1.0, 0.0]).tolist() == [1.0, 0.0, 0.0]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(coord, coord, coord), min_size=1, max_size=10).map(np.array))
def test_path_orientations_unit_and_along_tangent(points):
    quats = T.path_orientations(points)
    assert quats.shape == (len(points), 4)
    assert np.allclose(np.linalg.norm(quats, axis=1), 1.0)
    prev = np.vstack([np.zeros((1, 3)), points[:-1]])
    rot = Rotation.from_quat(quats)  # scipy uses (x, y, z, w), like ROS
    assert np.allclose(rot.as_euler('ZYX')[:, 2], 0.0, atol=1e-9)  # no roll
    for i, (a, b) in enumerate(zip(prev, points)):
        delta = b - a
        if math.hypot(delta[0], delta[1]) > 1e-6:
            forward = rot[i].apply([1.0, 0.0, 0.0])
            assert np.allclose(forward, delta / np.linalg.norm(delta), atol=1e-7)


def test_path_orientations_yaw_pitch_by_hand():
    # Left along +y, then climbing forward at 45 degrees, then straight up (no XY motion).
    ros = np.array([[0.0, 2.0, 0.0], [1.0, 2.0, 1.0], [1.0, 2.0, 3.0]])
    quats = T.path_orientations(ros)
    yaw, pitch, roll = Rotation.from_quat(quats).as_euler('ZYX').T
    assert yaw[0] == pytest.approx(math.pi / 2) and pitch[0] == pytest.approx(0.0)
    assert yaw[1] == pytest.approx(0.0) and pitch[1] == pytest.approx(-math.pi / 4)  # nose up
    assert yaw[2] == pytest.approx(0.0)  # keeps the last heading
    assert quats[0] == pytest.approx([0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
