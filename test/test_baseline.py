"""Baseline mode: three automatically picked in-context demos and lenient parsing."""
import json

import numpy as np
import pytest

from offroad_vla_planner.baseline import (classify_turn, demos_for_prompt, heading_deg,
                                          load_demos, select_demos)
from offroad_vla_planner.prompting import completion_messages, prompt_messages
from offroad_vla_planner.trajectory import format_completion, parse_trajectory


def _arc(lateral_end, n=8, forward=20.0):
    t = np.linspace(1.0 / n, 1.0, n)
    return np.stack([lateral_end * t ** 2, forward * t, 0.1 * t], axis=1)


def _record(path, points, text='Drive on.'):
    return {'prompt': prompt_messages('reason', len(points), 0.5, 2),
            'completion': completion_messages(format_completion(text, points, 2)),
            'images': [str(path)],
            'meta': {'dataset': 'test', 'split': 'training', 'sequence': 's',
                     'timestamp': 0, 'waypoints': points.tolist(), 'dt': 0.5}}


def _write(tmp_path, laterals):
    from PIL import Image

    rows = []
    for i, lateral in enumerate(laterals):
        image = tmp_path / f'img_{i}.png'
        Image.fromarray(np.full((32, 48, 3), i * 20, np.uint8)).save(image)
        rows.append(_record(image, _arc(lateral), text=f'Scene {i}.'))
    path = tmp_path / 'sft.jsonl'
    path.write_text(''.join(json.dumps(r) + '\n' for r in rows) + 'not json\n')
    return path, rows


def test_turn_classification_uses_the_final_heading():
    assert classify_turn(_arc(-8.0)) == 'left'
    assert classify_turn(_arc(8.0)) == 'right'
    assert classify_turn(_arc(0.5)) == 'straight'
    assert heading_deg(_arc(20.0, forward=20.0)) == pytest.approx(45.0)


def test_picks_the_typical_left_right_and_straight_record(tmp_path):
    path, rows = _write(tmp_path, [-12.0, -6.0, -3.0, 0.2, -0.4, 0.1, 5.0, 9.0, 14.0])
    picked = select_demos(json.loads(line) for line in path.read_text().splitlines()[:-1])
    assert set(picked) == {'left', 'right', 'straight'}
    for direction, record in picked.items():
        assert classify_turn(record['meta']['waypoints']) == direction
    # The median of each group: lateral -6 of (-12, -6, -3 beyond 8 deg), etc.
    assert picked['left']['meta']['waypoints'][-1][0] == pytest.approx(-6.0)
    assert picked['right']['meta']['waypoints'][-1][0] == pytest.approx(9.0)
    assert abs(picked['straight']['meta']['waypoints'][-1][0]) <= 0.4
    demos = load_demos(path)
    assert [d[0] for d in demos] == [picked[d]['images'][0] for d in ('left', 'right', 'straight')]
    assert all(parse_trajectory(answer, 8).shape == (8, 3) for _, answer in demos)


def test_falls_back_when_a_direction_is_missing_and_needs_three_records(tmp_path):
    path, rows = _write(tmp_path, [4.0, 6.0, 9.0, 12.0])
    picked = select_demos(rows)
    assert len({id(r['images'][0]) for r in picked.values()}) == 3
    assert len({r['images'][0] for r in picked.values()}) == 3
    # All four turn right: straight falls back to the least turning drive, left to the
    # leftmost one left over, right to the median of the rest.
    lateral = {d: r['meta']['waypoints'][-1][0] for d, r in picked.items()}
    assert lateral == {'straight': 4.0, 'left': 6.0, 'right': 12.0}
    with pytest.raises(ValueError, match='at least 3 usable'):
        select_demos(rows[:2])
    with pytest.raises(ValueError, match='at least 3 usable'):
        select_demos(rows, num_waypoints=4)
    with pytest.raises(FileNotFoundError, match='build_sft'):
        load_demos(tmp_path / 'missing.jsonl')


def test_demos_follow_the_planner_mode_and_precision(tmp_path):
    path, _ = _write(tmp_path, [-9.0, 0.0, 9.0])
    demos = load_demos(path)
    short = demos_for_prompt(demos, 'trajectory_only', decimals=1)
    assert all(answer.startswith('<trajectory>\n[') for _, answer in short)
    assert '[' in short[0][1] and short[0][1].count('.') == 24


def test_planner_in_baseline_mode_prompts_with_demos_and_parses_leniently(
        tiny_model_dir, tmp_path):
    from offroad_vla_planner.model_io import render_prompt
    from offroad_vla_planner.policy import VlaPlanner

    path, _ = _write(tmp_path, [-9.0, -1.0, 0.0, 0.5, 9.0])
    planner = VlaPlanner(tiny_model_dir, device='cpu', baseline_demos=path, constrained=False,
                         max_new_tokens=12)
    assert planner.baseline and len(planner.demos) == 3
    messages = planner.messages()
    assert [m['role'] for m in messages] == ['system'] + ['user', 'assistant'] * 3 + ['user']
    assert planner.prompt_text == render_prompt(planner.processor, messages)
    assert planner.prompt_text.count('<|vision_start|>') == 4
    plans = planner.plan_batch([np.zeros((64, 96, 3), np.uint8)] * 2)
    assert all(p.num_generated_tokens == 12 for p in plans)
    # Lenient parsing of answers the way base VLMs write them.
    bare = ' '.join(f'{x:.1f},{y:.1f},{z:.1f}' for x, y, z in _arc(3.0))
    plan = planner._parse(f'I will go right. {bare}', 40)
    assert plan.valid and plan.waypoints.shape == (8, 3)
    assert planner._parse('Go right about 3 m.', 5).error == 'no trajectory found in the answer'
    longer = ' '.join(f'[{x:.1f}, {y:.1f}, {z:.1f}]' for x, y, z in _arc(3.0, n=10))
    assert planner._parse(longer, 60).waypoints.shape == (8, 3)
