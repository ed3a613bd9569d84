"""The decode loop (generation.Decoder) against step-by-step constrained greedy decoding.

Real forward passes of the tiny Qwen3-VL (real Qwen3 tokenizer): whatever the switches
(jump-forward, static cache), the loop writes token for token what ``model.generate`` writes
one token per pass with ``TrajectoryLogitsProcessor``, for single images and for batches of
different image sizes (different prompt lengths, so left padding), in both modes and with a
teacher-forced description; with jump-forward it needs a pass only per token the model chose.
"""
import numpy as np
import pytest
import torch

from offroad_vla_planner.char_grammar import GrammarConfig, reason_token_budget
from offroad_vla_planner.generation import DecodeOptions, Decoder, FreeConstraint
from offroad_vla_planner.policy import VlaPlanner

SIZES = ((144, 256), (96, 128), (120, 200))


def _images(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, size=(*SIZES[i % len(SIZES)], 3), dtype=np.uint8)
            for i in range(n)]


@pytest.fixture(scope='module')
def planners(tiny_model_dir):
    """4 waypoints at 1 decimal in both modes, one model."""
    reason = VlaPlanner(tiny_model_dir, device='cpu', mode='reason', num_waypoints=4,
                        decimals=1, max_new_tokens=reason_token_budget(GrammarConfig(4, 1), 6))
    only = VlaPlanner(reason.model, processor=reason.processor, mode='trajectory_only',
                      num_waypoints=4, decimals=1)
    return {'reason': reason, 'trajectory_only': only}


def _reference(planner, inputs, after_description=False):
    """model.generate, one token per pass, constrained by the logits processor."""
    with torch.inference_mode():
        out = planner.model.generate(
            **inputs, max_new_tokens=planner.max_new_tokens, do_sample=False,
            pad_token_id=planner.tokenizer.pad_token_id, eos_token_id=planner.eos_token_ids(),
            logits_processor=[planner._logits_processor(after_description)])
    rows = []
    for row in out[:, inputs['input_ids'].shape[1]:].tolist():
        end = next((i for i, t in enumerate(row) if t in planner.eos_token_ids()), None)
        rows.append(row if end is None else row[:end + 1])
    return rows


def _loop(planner, inputs, options, after_description=False):
    decoder = Decoder(planner.model, options)
    return decoder.generate(inputs, planner.constraint(inputs['input_ids'].shape[0],
                                                       after_description),
                            planner.max_new_tokens, planner.eos_token_ids(),
                            planner.tokenizer.pad_token_id)


@pytest.mark.slow
@pytest.mark.parametrize('mode', ['trajectory_only', 'reason'])
def test_loop_equals_step_by_step_generate_batched_and_single(planners, mode):
    planner = planners[mode]
    images = _images(3, seed=1)
    batch = planner.model_inputs(images)
    reference = _reference(planner, batch)
    eos = planner.tokenizer.eos_token_id
    assert all(row[-1] == eos for row in reference)
    jumped = _loop(planner, batch, DecodeOptions(jump_forward=True))
    stepped = _loop(planner, batch, DecodeOptions(jump_forward=False))
    static = _loop(planner, batch, DecodeOptions(jump_forward=True, static_cache=True))
    for result in (jumped, stepped, static):
        assert result.tokens == reference
    # Step by step: one pass per token of the longest row (its end of sequence is chosen from
    # the last pass). Jump-forward: forced tokens ride along, and no pass follows the end.
    longest = max(len(r) for r in reference)
    assert stepped.forward_passes == longest and sum(stepped.forced_tokens) == 0
    marker = len(planner.grammar.marker_ids)
    for forced in jumped.forced_tokens:
        # at least the marker, the closing ']' and the end of sequence
        assert forced >= marker + 2
    # Each pass gives every unfinished row one choice: passes = the most choices of a row.
    assert jumped.forward_passes == max(len(r) - f for r, f in zip(reference,
                                                                   jumped.forced_tokens))
    assert jumped.forward_passes < stepped.forward_passes
    # The same tokens alone as in the batch (left padding changes nothing).
    single = planner.model_inputs(images[1:2])
    alone = _loop(planner, single, DecodeOptions(jump_forward=True))
    assert alone.tokens == [reference[1]] == _reference(planner, single)
    assert alone.forward_passes == len(reference[1]) - alone.forced_tokens[0]


@pytest.mark.slow
def test_teacher_forced_description_equals_step_by_step(planners):
    planner = planners['reason']
    images = _images(2, seed=3)
    descriptions = ['Go straight on the dirt track, flat ground.',
                    'Turn gently left around the rock, the ground climbs.']
    inputs = planner.model_inputs(images, descriptions)
    reference = _reference(planner, inputs, after_description=True)
    result = _loop(planner, inputs, DecodeOptions(jump_forward=True), after_description=True)
    assert result.tokens == reference
    marker = planner.grammar.marker_ids
    # The description's newline is in the prompt: the answer opens with the forced marker,
    # run with the prefill.
    for row in result.tokens:
        assert row[:len(marker)] == marker
    plans = planner.plan_batch(images, descriptions)
    for plan, description in zip(plans, descriptions):
        assert plan.valid and plan.description == description
        assert plan.raw_text.startswith(description + '\n<trajectory>\n[')


@pytest.mark.slow
def test_unconstrained_loop_equals_plain_generate(planners):
    planner = planners['trajectory_only']
    inputs = planner.model_inputs(_images(2, seed=4))
    budget = 12
    with torch.inference_mode():
        out = planner.model.generate(**inputs, max_new_tokens=budget, do_sample=False,
                                     pad_token_id=planner.tokenizer.pad_token_id)
    result = Decoder(planner.model).generate(inputs, FreeConstraint(2), budget,
                                             planner.eos_token_ids(),
                                             planner.tokenizer.pad_token_id)
    reference = out[:, inputs['input_ids'].shape[1]:].tolist()
    for got, want in zip(result.tokens, reference):
        assert got == want[:len(got)]
        assert len(got) == budget or got[-1] in planner.eos_token_ids()
    assert result.forward_passes == max(len(t) for t in result.tokens)
    assert set(result.timings) == {'vision_s', 'prefill_s', 'decode_s'}
