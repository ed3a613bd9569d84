"""The trained answer format travels with the adapter, so the planner asks for what it learnt."""
import json

import pytest

from offroad_vla_planner.answer_format import (FORMAT_FILE, AnswerFormat, format_from_records,
                                               read_format, write_format)


def _record(decimals=1, n=8, mode='reason', dt=0.5, task=None):
    meta = {'waypoints': [[0.0, 1.0 + i, 0.0] for i in range(n)], 'decimals': decimals,
            'mode': mode, 'dt': dt}
    if task:
        meta['task'] = task
    return {'meta': meta}


def test_format_from_records_reads_the_meta_and_ignores_caption_records():
    fmt = format_from_records([_record(task='caption'), _record(decimals=1, n=6)])
    assert fmt == AnswerFormat(mode='reason', num_waypoints=6, decimals=1, dt=0.5)
    assert format_from_records([_record(task='caption')]) is None


def test_disagreeing_records_are_an_error_naming_the_record():
    with pytest.raises(ValueError, match='record 1'):
        format_from_records([_record(decimals=1), _record(decimals=2)])


def test_round_trip_and_bad_file(tmp_path):
    fmt = AnswerFormat(mode='trajectory_only', num_waypoints=4, decimals=3, dt=0.25)
    write_format(tmp_path, fmt)
    assert read_format(tmp_path) == fmt
    assert read_format(tmp_path / 'missing') is None and read_format(None) is None
    (tmp_path / FORMAT_FILE).write_text(json.dumps({'mode': 'fly'}))
    with pytest.raises(ValueError, match=FORMAT_FILE):
        read_format(tmp_path)


@pytest.mark.slow
def test_planner_takes_decimals_from_the_adapter_and_warns_on_mismatch(tiny_model_dir, tmp_path):
    from peft import LoraConfig, get_peft_model

    from offroad_vla_planner.model_io import load_model
    from offroad_vla_planner.policy import VlaPlanner

    adapter = tmp_path / 'adapter'
    model = get_peft_model(load_model(tiny_model_dir, dtype='float32', device='cpu'),
                           LoraConfig(r=2, target_modules=['q_proj']))
    model.save_pretrained(adapter)
    write_format(adapter, AnswerFormat(decimals=1))
    planner = VlaPlanner(tiny_model_dir, adapter=adapter, device='cpu', dtype='float32')
    assert planner.decimals == 1 and '1 decimal.' in planner.prompt_text
    with pytest.warns(UserWarning, match='decimals=3 differs'):
        planner = VlaPlanner(tiny_model_dir, adapter=adapter, device='cpu', dtype='float32',
                             decimals=3)
    assert planner.decimals == 3
    assert VlaPlanner(tiny_model_dir, device='cpu', dtype='float32').decimals == 2
