"""Constrained trajectory decoding: the grammar, its token tables and generation with it."""
import numpy as np
import pytest
import torch

from offroad_vla_planner.decoding import (CharGrammar, GrammarConfig, TrajectoryLogitsProcessor,
                                          grammar_for, reason_token_budget,
                                          trajectory_only_token_budget, vocabulary_texts)
from offroad_vla_planner.trajectory import (TRAJECTORY_MARKER, format_completion,
                                            format_trajectory, parse_trajectory)


@pytest.fixture(scope='module')
def tokenizer():
    from transformers import AutoTokenizer

    from offroad_vla_training.tiny_model import qwen_tokenizer_dir

    return AutoTokenizer.from_pretrained(str(qwen_tokenizer_dir()))


def _random_points(rng, n=8, scale=30.0):
    return rng.uniform(-scale, scale, size=(n, 3))


def _accepts(grammar: CharGrammar, text: str) -> bool:
    return grammar.run(grammar.start, text) == grammar.done


def test_char_grammar_accepts_exactly_the_format():
    rng = np.random.default_rng(0)
    for decimals in (0, 1, 2, 3):
        grammar = CharGrammar(GrammarConfig(num_waypoints=8, decimals=decimals))
        for _ in range(50):
            text = format_trajectory(_random_points(rng), decimals)
            assert _accepts(grammar, text), text
            assert _accepts(grammar, '\n' + text)
    grammar = CharGrammar(GrammarConfig(num_waypoints=2, decimals=2))
    good = '[1.00,-2.50,0.00],[10.25,3.00,-0.07]'
    assert _accepts(grammar, good)
    for bad in ('[1.00,-2.50,0.00]',                       # too few points
                good + ',[1.00,1.00,1.00]',                # too many
                '[1.0,-2.50,0.00],[10.25,3.00,-0.07]',     # wrong decimals
                '[100.00,-2.50,0.00],[10.25,3.00,-0.07]',  # beyond 2 integer digits
                '[01.00,-2.50,0.00],[10.25,3.00,-0.07]',   # leading zero
                '[1.00,-2.50],[10.25,3.00,-0.07]',         # a pair, not a triplet
                '[1.00, -2.50,0.00],[10.25,3.00,-0.07]',   # space inside
                '\n\n' + good):                            # more than one leading blank
        assert grammar.run(grammar.start, bad) != grammar.done, bad


def test_vocabulary_texts_match_per_token_decoding(tokenizer):
    texts = vocabulary_texts(tokenizer)
    assert len(texts) == len(tokenizer) == 151_669
    rng = np.random.default_rng(1)
    for token_id in rng.choice(151_643, size=300, replace=False):
        assert texts[token_id] == tokenizer.decode([int(token_id)])
    assert texts[tokenizer.convert_tokens_to_ids('<|im_end|>')] is None


def test_grammar_admits_how_the_tokenizer_writes_real_trajectories(tokenizer):
    """Every token of a tokenized target (e.g. '],[', '[-', '>\\n') is allowed where it occurs."""
    grammar = grammar_for(tokenizer, GrammarConfig(num_waypoints=8, decimals=2))
    rng = np.random.default_rng(2)
    multi_char = set()
    for i in range(40):
        description = ('Turn gently left, keep clear of the rock, flat ground.' if i % 2
                       else 'Go straight and climb the slope.')
        text = format_completion(description, _random_points(rng, scale=40.0), 2)
        ids = tokenizer(text, add_special_tokens=False)['input_ids']
        state = 0
        for token_id in ids:
            if grammar.is_grammar(state):
                assert token_id in grammar.allowed[state], tokenizer.decode([token_id])
                token_text = tokenizer.decode([token_id])
                if len(token_text) > 1:
                    multi_char.add(token_text)
            else:
                assert token_id not in grammar.desc_banned[state]
            state = grammar.advance(state, token_id)
            assert state >= 0
        assert state == grammar.done_state
        assert grammar.allowed[state] == [tokenizer.eos_token_id]
    assert {'],[', '[-'} <= multi_char


def test_marker_is_detected_however_it_is_split(tokenizer):
    grammar = grammar_for(tokenizer, GrammarConfig(num_waypoints=8, decimals=2))
    splits = (['<', 'trajectory', '>\n'], ['<', 'tra', 'ject', 'ory', '>'],
              ['Fine.<', 'trajectory', '>'])
    for pieces in splits:
        ids = [i for piece in pieces
               for i in tokenizer(piece, add_special_tokens=False)['input_ids']]
        assert TRAJECTORY_MARKER in tokenizer.decode(ids)
        assert len(ids) >= 3
        state = 0
        for token_id in ids:
            state = grammar.advance(state, token_id)
        assert grammar.is_grammar(state), pieces
    # '<trajectory' followed by anything but '>' is just text.
    state = 0
    for token_id in tokenizer('<trajectory is', add_special_tokens=False)['input_ids']:
        state = grammar.advance(state, token_id)
    assert not grammar.is_grammar(state)


def _greedy_with_random_scores(processor, vocab, batch, steps, eos, seed):
    gen = torch.Generator().manual_seed(seed)
    ids = torch.zeros((batch, 5), dtype=torch.long)
    done = torch.zeros(batch, dtype=torch.bool)
    for _ in range(steps):
        scores = torch.randn((batch, vocab), generator=gen)
        scores = processor(ids, scores)
        nxt = scores.argmax(dim=1)
        nxt[done] = eos
        done |= nxt == eos
        ids = torch.cat([ids, nxt[:, None]], dim=1)
        if bool(done.all()):
            break
    return ids[:, 5:]


@pytest.mark.parametrize('mode', ['trajectory_only', 'reason'])
def test_random_logits_always_give_a_parseable_trajectory(tokenizer, mode):
    config = GrammarConfig(num_waypoints=8, decimals=2)
    grammar = grammar_for(tokenizer, config)
    budget = (trajectory_only_token_budget(config) if mode == 'trajectory_only'
              else reason_token_budget(config, description_tokens=20))
    processor = TrajectoryLogitsProcessor(grammar, mode=mode, max_new_tokens=budget)
    out = _greedy_with_random_scores(processor, 151_936, batch=4, steps=budget,
                                     eos=tokenizer.eos_token_id, seed=3)
    for row in out.tolist():
        assert tokenizer.eos_token_id in row
        text = tokenizer.decode(row, skip_special_tokens=True)
        points = parse_trajectory(text, num_waypoints=8)
        assert points.shape == (8, 3) and np.all(np.abs(points) < 100)


def test_budget_too_small_is_refused(tokenizer):
    grammar = grammar_for(tokenizer, GrammarConfig(num_waypoints=8, decimals=2))
    with pytest.raises(ValueError, match='max_new_tokens 50'):
        TrajectoryLogitsProcessor(grammar, mode='trajectory_only', max_new_tokens=50)


@pytest.mark.slow
def test_untrained_model_parses_only_when_constrained(tiny_model_dir):
    """The acceptance check: 100 % parseable with the grammar, (almost) never without.

    3 waypoints at 1 decimal keep the 151k-row output layer affordable on CPU for 50 images;
    the budget leaves the random model a few free description tokens, then the marker is
    forced. Unconstrained decoding gets the very same budget.
    """
    from offroad_vla_planner.policy import VlaPlanner

    rng = np.random.default_rng(4)
    images = [rng.integers(0, 256, size=(int(rng.integers(64, 160)),
                                         int(rng.integers(64, 200)), 3), dtype=np.uint8)
              for _ in range(50)]
    config = GrammarConfig(num_waypoints=3, decimals=1)
    budget = reason_token_budget(config, description_tokens=4)
    settings = dict(device='cpu', mode='reason', num_waypoints=3, decimals=1,
                    max_new_tokens=budget)
    constrained = VlaPlanner(tiny_model_dir, **settings)
    plans = constrained.plan_batch(images)
    assert len(plans) == 50
    assert all(p.valid and p.waypoints.shape == (3, 3) for p in plans), \
        [p.error for p in plans if not p.valid][:3]
    assert all(np.isfinite(p.waypoints).all() for p in plans)

    free = VlaPlanner(tiny_model_dir, constrained=False, processor=constrained.processor,
                      **settings)
    free_plans = free.plan_batch(images)
    parsed = sum(p.valid for p in free_plans)
    assert parsed <= 2, f'{parsed} of 50 unconstrained answers parsed'
