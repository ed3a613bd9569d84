"""VlaPlanner on the tiny Qwen3-VL: plans, prompts, batching, adapters and error messages."""
import numpy as np
import pytest

from offroad_vla_planner.char_grammar import GrammarConfig, reason_token_budget
from offroad_vla_planner.model_io import ModelNotFoundError, render_prompt
from offroad_vla_planner.pixels import fit_pixel_budget
from offroad_vla_planner.plan import Plan
from offroad_vla_planner.policy import VlaPlanner
from offroad_vla_planner.prompting import message_text, prompt_messages
from offroad_vla_planner.trajectory import TRAJECTORY_MARKER


def _images(n, seed=0, sizes=((144, 256), (96, 128), (120, 200))):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, size=(*sizes[i % len(sizes)], 3), dtype=np.uint8)
            for i in range(n)]


@pytest.fixture(scope='module')
def planner(tiny_model_dir):
    # The untrained model never writes the marker itself: a short description budget keeps
    # the test fast (the marker is forced when only the trajectory still fits).
    return VlaPlanner(tiny_model_dir, device='cpu',
                      max_new_tokens=reason_token_budget(GrammarConfig(8, 2), 16))


@pytest.fixture(scope='module')
def small(planner):
    """4 waypoints at 1 decimal: a third of the tokens, for tests about plumbing."""
    return VlaPlanner(planner.model, processor=planner.processor, num_waypoints=4, decimals=1,
                      max_new_tokens=reason_token_budget(GrammarConfig(4, 1), 8))


def test_plan_returns_finite_waypoints_description_and_timings(planner):
    plan = planner.plan(_images(1)[0])
    assert isinstance(plan, Plan) and plan.valid, plan.error
    assert plan.waypoints.shape == (8, 3) and np.all(np.isfinite(plan.waypoints))
    assert isinstance(plan.description, str)
    assert TRAJECTORY_MARKER in plan.raw_text
    assert plan.description == plan.raw_text[:plan.raw_text.rfind(TRAJECTORY_MARKER)].strip()
    assert 0 < plan.num_generated_tokens <= planner.max_new_tokens
    assert set(plan.timings) == {'preprocess_s', 'vision_s', 'prefill_s', 'decode_s',
                                 'generate_s', 'parse_s', 'total_s'}
    timings = plan.timings
    assert timings['total_s'] >= timings['generate_s'] > 0
    assert min(timings['vision_s'], timings['prefill_s'], timings['decode_s']) > 0
    phases = timings['vision_s'] + timings['prefill_s'] + timings['decode_s']
    assert phases <= timings['generate_s'] <= phases + 0.5
    # one pass per token the model chose: the forced ones (marker, ']', end, ...) ride along
    decode = planner.last_decode
    assert decode.forward_passes == plan.num_generated_tokens - decode.forced_tokens[0]
    assert decode.forced_tokens[0] >= len(planner.grammar.marker_ids) + 2


def test_default_budget_covers_description_and_trajectory(planner, tiny_model_dir):
    # 127 tokens for 8 points at 2 decimals and ~92 (max 124) for a description, measured.
    default = VlaPlanner(planner.model, processor=planner.processor)
    assert default.max_new_tokens >= 127 + 124 + len(TRAJECTORY_MARKER)
    short = VlaPlanner(tiny_model_dir, device='cpu', mode='trajectory_only',
                       processor=planner.processor)
    assert 127 < short.max_new_tokens < default.max_new_tokens
    plan = short.plan(_images(1, seed=5)[0])
    assert plan.valid and plan.raw_text.startswith(TRAJECTORY_MARKER)
    assert plan.description == ''


def test_prompt_is_the_records_prompt(planner, tmp_path):
    """One source: the planner's messages and rendered text equal those of a training record."""
    from offroad_vla_training.training.collate import render_texts
    from training_records import DECIMALS, NUM_WAYPOINTS, write_records

    files = write_records(tmp_path / 'records')
    import json
    record = json.loads(files['sft'].read_text().splitlines()[0])
    same = VlaPlanner(planner.model, processor=planner.processor, num_waypoints=NUM_WAYPOINTS,
                      decimals=DECIMALS)
    assert same.messages() == record['prompt']
    assert message_text(same.messages()) == message_text(
        prompt_messages('reason', NUM_WAYPOINTS, 0.5, DECIMALS))
    assert same.prompt_text == render_prompt(planner.processor, record['prompt'])
    prompt_text, completion_text = render_texts(planner.processor, record['prompt'],
                                                record['completion'])
    assert same.prompt_text == prompt_text
    assert completion_text.endswith('<|im_end|>')


def test_plan_batch_equals_plan_one_by_one(small):
    """Greedy decoding with left padding gives each image the answer it gets alone.

    The images have different sizes, so prompts differ in length and padding is exercised.
    """
    images = _images(3, seed=1)
    batched = small.plan_batch(images)
    single = [small.plan(img) for img in images]
    for b, s in zip(batched, single):
        assert b.valid and s.valid
        assert b.raw_text == s.raw_text
        np.testing.assert_array_equal(b.waypoints, s.waypoints)


def test_decoding_switches_give_the_same_plans(small):
    """Jump-forward on or off, dynamic or static cache: the same plans, fewer passes."""
    from offroad_vla_planner.generation import DecodeOptions

    images = _images(2, seed=6)
    base = small.plan_batch(images)
    passes = small.last_decode.forward_passes
    other = VlaPlanner(small.model, processor=small.processor, num_waypoints=4, decimals=1,
                       max_new_tokens=small.max_new_tokens,
                       decoding=dict(jump_forward=False, static_cache=True))
    assert other.decode_options == DecodeOptions(jump_forward=False, static_cache=True)
    stepped = other.plan_batch(images)
    assert [p.raw_text for p in stepped] == [p.raw_text for p in base]
    assert other.last_decode.forward_passes > passes
    # The static cache is kept for the next call of the same shape.
    cache = other.decoder._static[1]
    assert [p.raw_text for p in other.plan_batch(images)] == [p.raw_text for p in base]
    assert other.decoder._static[1] is cache


def test_bad_images_are_rejected_with_their_index(planner):
    good = _images(1)[0]
    with pytest.raises(ValueError, match='image 1 must have shape'):
        planner.plan_batch([good, good[..., :2]])
    with pytest.raises(ValueError, match='image 0 must be uint8'):
        planner.plan(good.astype(np.float32))
    with pytest.raises(TypeError, match='numpy array'):
        planner.plan('image.png')
    assert planner.plan_batch([]) == []


def test_missing_model_or_adapter_gives_one_clear_error(tiny_model_dir, tmp_path):
    missing = tmp_path / 'no_such_model'
    with pytest.raises(ModelNotFoundError) as info:
        VlaPlanner(missing, device='cpu')
    message = str(info.value)
    assert str(missing) in message and 'save_pretrained' in message
    assert 'tiny_model' in message
    with pytest.raises(ModelNotFoundError, match='adapter.*no_adapter'):
        VlaPlanner(tiny_model_dir, adapter=tmp_path / 'no_adapter', device='cpu')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(ModelNotFoundError, match='adapter_config.json'):
        VlaPlanner(tiny_model_dir, adapter=tmp_path / 'empty', device='cpu')
    with pytest.raises(ModelNotFoundError, match='Qwen/NoSuchModel-0B'):
        VlaPlanner('Qwen/NoSuchModel-0B', device='cpu')


def test_pixel_budget_shrinks_large_images(small):
    from PIL import Image

    big = Image.fromarray(np.zeros((720, 1280, 3), np.uint8))
    shrunk = fit_pixel_budget(big, 65536)
    assert shrunk.size[0] * shrunk.size[1] <= 65536
    assert abs(shrunk.size[0] / shrunk.size[1] - 1280 / 720) < 0.02
    assert fit_pixel_budget(shrunk, 65536) is shrunk
    plan = small.plan(np.zeros((720, 1280, 3), np.uint8))
    assert plan.valid
    assert small.processor.image_processor.size['longest_edge'] <= 65536


@pytest.mark.slow
def test_lora_adapter_loads_and_merges(tiny_model_dir, tmp_path, planner):
    import torch
    from peft import LoraConfig, get_peft_model

    from offroad_vla_planner.model_io import load_model

    base = load_model(tiny_model_dir, device='cpu')
    config = LoraConfig(r=8, lora_alpha=16, init_lora_weights=False,
                        target_modules=r'.*language_model.*\.(q_proj|k_proj|v_proj|o_proj|'
                                       r'gate_proj|up_proj|down_proj)')
    torch.manual_seed(0)
    lora = get_peft_model(base, config)
    with torch.no_grad():
        for name, param in lora.named_parameters():
            if 'lora_B' in name:
                param.normal_(0.0, 0.5)
    adapter_dir = tmp_path / 'adapter'
    lora.save_pretrained(adapter_dir)
    assert (adapter_dir / 'adapter_model.safetensors').is_file()

    image = _images(1, seed=2)[0]
    settings = dict(num_waypoints=4, decimals=1, processor=planner.processor, device='cpu',
                    max_new_tokens=reason_token_budget(GrammarConfig(4, 1), 8))
    base_plan = VlaPlanner(planner.model, **{k: v for k, v in settings.items()
                                             if k != 'device'}).plan(image)
    adapted = VlaPlanner(tiny_model_dir, adapter=adapter_dir, **settings)
    assert type(adapted.model).__name__ == 'PeftModel'
    plan = adapted.plan(image)
    assert plan.valid and plan.waypoints.shape == (4, 3)
    assert plan.raw_text != base_plan.raw_text

    merged = VlaPlanner(tiny_model_dir, adapter=adapter_dir, merge_adapter=True, **settings)
    assert type(merged.model).__name__ == 'Qwen3VLForConditionalGeneration'
    assert not any('lora' in n for n, _ in merged.model.named_parameters())
    merged_plan = merged.plan(image)
    assert merged_plan.valid
    assert merged_plan.raw_text[:40] == plan.raw_text[:40]
