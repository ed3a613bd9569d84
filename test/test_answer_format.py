"""The train/serve contract travels with the adapter: what is saved, how it reads back, and
how explicit settings are checked against it."""
import json

import pytest

from offroad_vla_planner.answer_format import (DEFAULTS, FORMAT_FILE, SCHEMA_VERSION,
                                               AnswerFormat, ContractMismatch, find_contract,
                                               format_from_records, read_format, resolve,
                                               write_format)
from offroad_vla_planner.prompting import (SPEED_PROMPT, SYSTEM_PROMPT, prompt_messages,
                                           user_prompt)


def _record(decimals=1, n=8, mode='reason', dt=0.5, task=None, target='poses'):
    meta = {'waypoints': [[0.0, 1.0 + i, 0.0] for i in range(n)], 'decimals': decimals,
            'mode': mode, 'dt': dt, 'target': target}
    if task:
        meta['task'] = task
    return {'prompt': prompt_messages(mode, n, dt or 0.5, decimals), 'meta': meta}


def test_format_from_records_reads_meta_and_prompt_and_ignores_caption_records():
    fmt = format_from_records([_record(task='caption'), _record(decimals=1, n=6)])
    assert fmt == AnswerFormat(mode='reason', num_waypoints=6, decimals=1, dt=0.5,
                               target='poses', system_prompt=SYSTEM_PROMPT,
                               user_prompt=user_prompt('reason', 6, 0.5, 1),
                               trajectory_format='text', ego_speed=False)
    assert format_from_records([_record(task='caption')]) is None
    # local_path targets have no interval; the prompt's default one is kept.
    assert format_from_records([_record(dt=None, target='local_path')]).target == 'local_path'


def _speed_record(speed, said=None):
    record = _record()
    record['prompt'] = prompt_messages('reason', 8, 0.5, 1, speed=speed if said is None
                                       else said)
    record['meta'].update(speed=speed, speed_prompt=SPEED_PROMPT)
    return record


def test_records_with_the_speed_give_one_contract_with_the_speed_and_its_wording(tmp_path):
    fmt = format_from_records([_speed_record(3.14), _speed_record(5.0)])
    assert fmt.ego_speed is True and fmt.speed_prompt == SPEED_PROMPT
    # The saved instruction is the one every record shares, without the speed.
    assert fmt.user_prompt == user_prompt('reason', 8, 0.5, 1)
    assert read_format(write_format(tmp_path, fmt).parent) == fmt
    # A record whose prompt does not say its speed, or records with and without it.
    with pytest.raises(ValueError, match='does not end with'):
        format_from_records([_speed_record(3.14, said=2.0)])
    with pytest.raises(ValueError, match='record 1'):
        format_from_records([_speed_record(3.14), _record()])
    # A planner asked for no speed by an adapter trained with it is refused.
    with pytest.raises(ContractMismatch, match='ego_speed'):
        resolve(fmt, {'ego_speed': False})
    assert resolve(fmt, {})['ego_speed'] is True
    assert resolve(None, {})['ego_speed'] is False
    with pytest.raises(ValueError, match='speed_prompt'):
        AnswerFormat(speed_prompt='no field here {}')


def test_disagreeing_records_are_an_error_naming_the_record():
    with pytest.raises(ValueError, match='record 1'):
        format_from_records([_record(decimals=1), _record(decimals=2)])


def test_round_trip_older_and_newer_schemas_and_bad_file(tmp_path):
    fmt = AnswerFormat(mode='trajectory_only', num_waypoints=4, decimals=3, dt=0.25,
                       target='poses', image_max_pixels=12288, image_min_pixels=1024,
                       system_prompt='s', user_prompt='u')
    write_format(tmp_path, fmt)
    assert json.loads((tmp_path / FORMAT_FILE).read_text())['schema_version'] == SCHEMA_VERSION
    assert read_format(tmp_path) == fmt
    assert read_format(tmp_path / 'missing') is None and read_format(None) is None
    # Schema 1 (before the contract held the image budget and prompt): the rest is unset.
    (tmp_path / FORMAT_FILE).write_text(json.dumps(
        {'mode': 'reason', 'num_waypoints': 8, 'decimals': 1, 'dt': 0.5}))
    old = read_format(tmp_path)
    assert old.schema_version == 1 and old.decimals == 1 and old.image_max_pixels is None
    # A newer schema's unknown fields are ignored, with a warning.
    (tmp_path / FORMAT_FILE).write_text(json.dumps(
        {'schema_version': SCHEMA_VERSION + 1, 'mode': 'reason', 'num_waypoints': 8,
         'decimals': 1, 'dt': 0.5, 'token_bins': [1, 2]}))
    with pytest.warns(UserWarning, match='newer'):
        assert read_format(tmp_path).decimals == 1
    (tmp_path / FORMAT_FILE).write_text(json.dumps({'mode': 'fly'}))
    with pytest.raises(ValueError, match=FORMAT_FILE):
        read_format(tmp_path)


def test_resolve_takes_unset_settings_from_the_contract_and_refuses_contradictions():
    contract = AnswerFormat(mode='trajectory_only', num_waypoints=6, decimals=1, dt=0.5,
                            target='poses', image_max_pixels=12288)
    settings = resolve(contract, {}, source='x/answer_format.json')
    assert settings['mode'] == 'trajectory_only' and settings['decimals'] == 1
    assert settings['image_max_pixels'] == 12288
    assert settings['image_min_pixels'] is None  # unknown: the processor's own
    assert resolve(None, {}) == DEFAULTS
    # A given value equal to the contract's is fine (ints for floats too).
    assert resolve(contract, {'num_waypoints': 6, 'dt': 0.5})['num_waypoints'] == 6
    with pytest.raises(ContractMismatch) as info:
        resolve(contract, {'decimals': 2}, source='x/answer_format.json')
    message = str(info.value)
    assert 'decimals=2' in message and 'decimals=1' in message
    assert 'x/answer_format.json' in message
    with pytest.warns(UserWarning, match='CONTRACT MISMATCH'):
        assert resolve(contract, {'image_max_pixels': 65536},
                       allow_mismatch=True)['image_max_pixels'] == 65536
    with pytest.raises(ValueError, match='unknown'):
        resolve(contract, {'colour': 'red'})


def test_adapter_contract_wins_its_gaps_come_from_the_base_and_none_is_warned(tmp_path):
    base, adapter, bare = tmp_path / 'base', tmp_path / 'adapter', tmp_path / 'bare'
    bare.mkdir()
    write_format(base, AnswerFormat(image_max_pixels=12288, image_min_pixels=1024))
    (adapter).mkdir()
    (adapter / FORMAT_FILE).write_text(json.dumps(
        {'mode': 'reason', 'num_waypoints': 8, 'decimals': 1, 'dt': 0.5}))  # schema 1
    contract, where = find_contract(adapter, base)
    assert contract.decimals == 1 and contract.image_max_pixels == 12288
    assert str(adapter) in where and str(base) in where
    assert find_contract(None, base)[0].image_max_pixels == 12288
    assert find_contract(None, 'Qwen/Qwen3-VL-2B-Instruct') == (None, 'none')
    with pytest.warns(UserWarning, match='NO TRAIN/SERVE CONTRACT'):
        assert find_contract(bare, None) == (None, 'none')
