"""The tiny Qwen3-VL saves and loads through from_pretrained like a real checkpoint."""
import json

import numpy as np
import pytest
import torch

from offroad_vla_planner.model_io import (ModelNotFoundError, Qwen3VLImageOnlyProcessor,
                                          load_model, load_processor, render_prompt)
from offroad_vla_planner.prompting import prompt_messages


def test_saved_with_real_tokenizer_and_loads_with_from_pretrained(tiny_model_dir):
    from transformers import AutoModelForImageTextToText, AutoProcessor

    files = {p.name for p in tiny_model_dir.iterdir()}
    assert {'config.json', 'model.safetensors', 'tokenizer.json', 'processor_config.json',
            'chat_template.jinja'} <= files
    assert not any(name.endswith('.bin') for name in files)
    config = json.loads((tiny_model_dir / 'config.json').read_text())
    assert config['model_type'] == 'qwen3_vl'
    assert config['text_config']['num_hidden_layers'] == 2
    assert config['text_config']['hidden_size'] == 64
    assert config['vision_config']['out_hidden_size'] == 64

    processor = AutoProcessor.from_pretrained(tiny_model_dir)
    assert isinstance(processor, Qwen3VLImageOnlyProcessor)
    tokenizer = processor.tokenizer
    assert len(tokenizer) == 151_669
    ids = tokenizer.convert_tokens_to_ids(['<|vision_start|>', '<|image_pad|>', '<|im_end|>'])
    assert ids == [151652, 151655, 151645]
    # The real Qwen3 vocabulary writes every digit as its own token.
    assert len(tokenizer('[12.34,-5.60,0.07]')['input_ids']) > 12

    model = AutoModelForImageTextToText.from_pretrained(tiny_model_dir, use_safetensors=True)
    assert type(model).__name__ == 'Qwen3VLForConditionalGeneration'
    assert model.config.image_token_id == ids[1]
    # Tied embeddings: the output head is the input embedding.
    assert model.lm_head.weight.data_ptr() == model.get_input_embeddings().weight.data_ptr()
    assert sum(p.numel() for p in model.parameters()) < 15_000_000


def test_image_token_counts_follow_the_patch_grid(tiny_model_dir):
    processor = load_processor(tiny_model_dir)
    text = render_prompt(processor, prompt_messages())
    assert text.endswith('<|im_start|>assistant\n')
    assert text.count('<|image_pad|>') == 1
    image_pad = processor.tokenizer.convert_tokens_to_ids('<|image_pad|>')
    for height, width in ((144, 256), (96, 128), (200, 200)):
        image = np.zeros((height, width, 3), dtype=np.uint8)
        inputs = processor(text=[text], images=[image], return_tensors='pt')
        t, gh, gw = inputs['image_grid_thw'][0].tolist()
        assert t == 1 and gh % 2 == 0 and gw % 2 == 0
        # 16 px patches, resized to multiples of 32 px, 2x2 patches merged into one token.
        assert gh * 16 >= 0.5 * height and gw * 16 >= 0.5 * width
        n_tokens = int((inputs['input_ids'][0] == image_pad).sum())
        assert n_tokens == t * gh * gw // 4
        assert inputs['pixel_values'].shape[0] == t * gh * gw
        assert int(inputs['mm_token_type_ids'].sum()) == n_tokens


def test_generate_runs(tiny_model_dir):
    model = load_model(tiny_model_dir, device='cpu')
    processor = load_processor(tiny_model_dir)
    text = render_prompt(processor, prompt_messages(mode='trajectory_only'))
    inputs = processor(text=[text], images=[np.full((64, 96, 3), 128, np.uint8)],
                       return_tensors='pt')
    with torch.no_grad():
        out = model.generate(**inputs, max_new_tokens=5, do_sample=False)
    assert out.shape[1] == inputs['input_ids'].shape[1] + 5


def test_same_seed_gives_same_weights(tmp_path):
    from safetensors.torch import load_file

    from offroad_vla_training.training.tiny_model import build_tiny_model

    weights = [load_file(build_tiny_model(tmp_path / str(i), seed=seed, tokenizer='byte')
                         / 'model.safetensors') for i, seed in enumerate((3, 3, 4))]
    assert weights[0].keys() == weights[1].keys()
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    key = 'model.language_model.embed_tokens.weight'
    assert not torch.equal(weights[0][key], weights[2][key])


def test_byte_tokenizer_model_is_small_and_round_trips_text(tmp_path):
    from offroad_vla_training.training.tiny_model import build_tiny_model

    out = build_tiny_model(tmp_path / 'byte', seed=1, tokenizer='byte', text_hidden_size=128,
                           text_layers=4, head_dim=32, mrope_section=(8, 4, 4),
                           vision_hidden_size=64, spatial_merge_size=1)
    processor = load_processor(out)
    tokenizer = processor.tokenizer
    assert len(tokenizer) < 300
    text = 'Turn left, uphill.\n<trajectory>\n[-1.25,3.00,0.07]'
    ids = tokenizer(text)['input_ids']
    assert len(ids) == len(text.encode())
    assert tokenizer.decode(ids) == text
    assert tokenizer.convert_tokens_to_ids('<|im_end|>') == tokenizer.eos_token_id
    model = load_model(out, device='cpu')
    assert model.config.text_config.hidden_size == 128
    image = np.zeros((64, 64, 3), dtype=np.uint8)
    inputs = processor(text=[render_prompt(processor, prompt_messages())], images=[image],
                       return_tensors='pt')
    # spatial_merge_size 1: one token per 16 px patch.
    assert int((inputs['input_ids'] == model.config.image_token_id).sum()) == 16


def test_bad_settings_and_missing_paths_are_named(tmp_path):
    from offroad_vla_training.training.tiny_model import build_tiny_model

    with pytest.raises(ValueError, match='mrope_section'):
        build_tiny_model(tmp_path / 'x', head_dim=32)
    with pytest.raises(ValueError, match='unknown tiny model setting'):
        build_tiny_model(tmp_path / 'x', hidden=3)
    with pytest.raises(ModelNotFoundError, match='tiny_model --out'):
        load_model(tmp_path / 'nope')
    with pytest.raises(ModelNotFoundError, match=str(tmp_path / 'nope')):
        load_processor(str(tmp_path / 'nope'))


def test_cli_writes_a_loadable_model(tmp_path, capsys):
    from offroad_vla_training.training.tiny_model import main

    out = tmp_path / 'cli'
    assert main(['--out', str(out), '--tokenizer', 'byte', '--seed', '2',
                 '--set', 'text_layers=1', '--set', 'mrope_section=4,2,2']) == 0
    assert capsys.readouterr().out.strip() == str(out)
    spec = json.loads((out / 'tiny_model_spec.json').read_text())
    assert spec['text_layers'] == 1 and spec['seed'] == 2 and spec['tokenizer'] == 'byte'
    assert load_model(out, device='cpu').config.text_config.num_hidden_layers == 1
    with pytest.raises(SystemExit):
        main(['--out', str(out), '--set', 'no_such=1'])


def test_byte_tokenizer_merges_never_glue_digits(tmp_path):
    from offroad_vla_training.training.tiny_model import build_tiny_model

    corpus = ['Where is the nearest rock 12 m 0.5 s [10,90],[23,70] 100 percent'] * 50
    out = build_tiny_model(tmp_path / 'merged', seed=1, tokenizer='byte', byte_merges=200,
                           corpus=corpus)
    tokenizer = load_processor(out).tokenizer
    text = 'the nearest rock [-1.25,13.0,0.07],[10,90] 100'
    ids = tokenizer(text)['input_ids']
    pieces = [tokenizer.decode([i]) for i in ids]
    assert tokenizer.decode(ids) == text
    assert len(ids) < len(text.encode())                  # words are merged ...
    assert all(not any(c.isdigit() for c in p) or p.strip() in '0123456789'
               for p in pieces)                           # ... digits never
