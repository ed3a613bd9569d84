"""Turn side, slope sign and speed change agreement: clear frames only, balanced accuracy, no
answer counts as wrong, and the description parser on the refined language's own wording."""
import math

import numpy as np
import pytest

from offroad_vla_training.evaluation import directions
from offroad_vla_training.language.refine import OfflineRefiner
from offroad_vla_training.language.refine_obstacles import Obstacle


def _gt(x, z):
    t = np.arange(1, 9) / 8
    return np.stack([x * t ** 2, 16 * t, z * t], axis=1).tolist()


def _row(gt_x, gt_z, pred_x=None, pred_z=None, description=''):
    pred = None if pred_x is None else _gt(pred_x, pred_z)
    return {'key': f'k{gt_x}_{gt_z}_{pred_x}', 'gt': _gt(gt_x, gt_z), 'pred': pred,
            'description': description}


def test_balanced_accuracy_on_hand_made_rows():
    rows = [
        # clear left turns (x < -1.5): 2 of 3 answered left by the trajectory
        _row(-3.0, 0.0, -1.0, 0.0, 'The path curves gently to the left.'),
        _row(-2.0, 0.0, -0.1, 0.0, 'The line swings sharply right.'),
        _row(-4.0, 0.0, 0.5, 0.0, ''),
        # one clear right turn, answered right; its description has no turn
        _row(2.5, 0.0, 1.0, 0.0, 'The track stays straight.'),
        # not clear (|x| <= 1.5): left out whatever the answer
        _row(1.0, 0.0, -3.0, 0.0, 'left'),
        _row(-1.5, 0.0, None, None, 'left'),
        # clear slopes: climb answered up, descent answered by nothing (no trajectory)
        _row(0.0, 1.0, 0.0, 0.2, 'It is a steep uphill run.'),
        _row(0.0, -0.8, None, None, 'The terrain drops steadily ahead.'),
        _row(0.0, -0.5, 0.0, -0.1, 'The ground stays level.'),
        _row(0.0, 0.3, 0.0, -1.0, 'downhill'),  # not clear (0.3 <= 0.4)
    ]
    got = directions.direction_agreement(rows)
    turn = got['turn']['trajectory']
    assert turn['num_frames'] == 4
    assert turn['per_class']['left'] == {'num': 3, 'correct': 2, 'recall': pytest.approx(2 / 3)}
    assert turn['per_class']['right']['correct'] == 1
    assert turn['balanced_accuracy'] == pytest.approx((2 / 3 + 1) / 2)
    text = got['turn']['description']
    assert text['per_class']['left']['correct'] == 1 and text['per_class']['right']['correct'] == 0
    assert text['num_unanswered'] == 2 and text['balanced_accuracy'] == pytest.approx(1 / 6)

    slope = got['slope']['trajectory']
    assert slope['num_frames'] == 3 and slope['num_unanswered'] == 1
    assert slope['per_class']['up']['correct'] == 1
    assert slope['per_class']['down'] == {'num': 2, 'correct': 1, 'recall': 0.5}
    assert slope['balanced_accuracy'] == pytest.approx(0.75)
    words = got['slope']['description']
    assert words['per_class']['up']['correct'] == 1 and words['per_class']['down']['correct'] == 1
    assert words['balanced_accuracy'] == pytest.approx(0.75)
    assert directions.format_agreement(slope) == '75.0 % (up 1/1, down 1/2)'


def test_always_one_side_scores_half_whatever_the_balance():
    rows = [_row(-3.0, 0.0, -1.0, 0.0) for _ in range(9)] + [_row(3.0, 0.0, -1.0, 0.0)]
    turn = directions.direction_agreement(rows)['turn']['trajectory']
    assert turn['num_correct'] == 9 and turn['balanced_accuracy'] == pytest.approx(0.5)
    # A straight line (x exactly 0) and a flat one answer nothing.
    assert directions.trajectory_turn(_gt(0.0, 0.0)) is None
    assert directions.trajectory_slope(_gt(0.0, 0.0)) is None
    empty = directions.direction_agreement([_row(0.0, 0.0, 0.0, 0.0)])
    assert math.isnan(empty['turn']['trajectory']['balanced_accuracy'])
    assert directions.format_agreement(empty['slope']['description']).startswith('n/a')


@pytest.mark.parametrize('text, turn, slope', [
    ('The vehicle takes a sharp left turn. The ground climbs gently the whole way.', 'left',
     'up'),
    ('The track bends hard to the right. Keep clear of rocks on the left. It is a mild '
     'downhill run.', 'right', 'down'),
    ('Mind people on the right; there is a parked vehicle right on the line, to be crossed '
     'with care. The path runs straight ahead. The terrain is flat.', None, None),
    ('The road seems to curve to the left further ahead. There may be a slight climb in the '
     'distance.', 'left', 'up'),
    ('The ground climbs at first, then descends.', None, None),
    ('The path curves left, then right.', None, None),
    ('The terrain rises steadily ahead.', None, 'up'),
    ('', None, None),
    (None, None, None),
])
def test_description_parser(text, turn, slope):
    assert directions.parse_turn(text) == turn
    assert directions.parse_slope(text) == slope


def _paced(x, z, pace):
    """_gt's path, its forward steps growing (pace > 0) or shrinking (< 0) along the horizon."""
    gt = np.asarray(_gt(x, z))
    steps = 1.0 + pace * (np.arange(8) - 3.5) / 3.5
    gt[:, 1] = 2.0 * np.cumsum(steps)
    return gt


def test_speed_change_on_hand_made_rows():
    rows = [{'key': str(i), 'gt': _paced(0.0, 0.0, g).tolist(),
             'pred': None if p is None else _paced(0.0, 0.0, p).tolist(), 'description': d}
            for i, (g, p, d) in enumerate([
                (-0.5, -0.2, 'Ease off and slow down.'),      # slower, both right
                (-0.5, 0.1, 'Keep a steady speed.'),          # slower, both wrong
                (0.5, 0.3, 'Pick up speed.'),                 # faster, both right
                (0.5, None, 'so take it slowly.'),            # faster, no answer at all
                (0.02, -0.3, 'The vehicle slows down.')])]   # not a clear change: left out
    got = directions.direction_agreement(rows)['speed']
    traj, text = got['trajectory'], got['description']
    assert traj['num_frames'] == 4 and traj['num_unanswered'] == 1
    assert traj['per_class']['slower']['correct'] == 1 and traj['per_class']['faster'][
        'correct'] == 1
    assert traj['balanced_accuracy'] == pytest.approx(0.5)
    assert text['num_unanswered'] == 2 and text['balanced_accuracy'] == pytest.approx(0.5)
    assert directions.trajectory_speed(_gt(0.0, 0.0)) is None  # exactly steady: no answer
    assert directions.truth_speed(_paced(0.0, 0.0, -0.5)) == 'slower'


@pytest.mark.parametrize('text, speed', [
    ('Slow down over the next seconds.', 'slower'), ('The vehicle slows down.', 'slower'),
    ('Ease off and slow down.', 'slower'), ('Pick up speed.', 'faster'),
    ('The vehicle speeds up.', 'faster'), ('Accelerate a little.', 'faster'),
    ('Keep a steady speed.', None), ('The line goes through rocks, so take it slowly.', None),
    ('Slow down, then speed up.', None), (None, None),
])
def test_speed_parser(text, speed):
    assert directions.parse_speed(text) == speed


def test_refined_language_of_the_ground_truth_parses_to_its_direction():
    refiner = OfflineRefiner()
    rng = np.random.default_rng(0)
    checked = 0
    for k in range(300):
        x, z = rng.uniform(-4, 4), rng.uniform(-1.5, 1.5)
        gt = _paced(x, z, rng.uniform(-0.4, 0.4))
        obstacles = [Obstacle(label=int(rng.choice([2, 3, 4, 5, 7])),
                              side=str(rng.choice(['left', 'right', 'on'])), distance=1.0,
                              along=5.0) for _ in range(rng.integers(3))]
        text = refiner.describe_waypoints(gt, key=str(k), caption='a dirt track, sunny',
                                          obstacles=obstacles, dt=0.5).text
        truth_turn, truth_slope = directions.truth_turn(gt), directions.truth_slope(gt)
        truth_speed = directions.truth_speed(gt)
        if truth_speed:
            assert directions.parse_speed(text) == truth_speed, text
            assert directions.trajectory_speed(gt) == truth_speed
            checked += 1
        if truth_turn:
            assert directions.parse_turn(text) == truth_turn, text
            checked += 1
        if truth_slope:
            assert directions.parse_slope(text) == truth_slope, text
            checked += 1
    assert checked > 400
