"""Constrained trajectory decoding: the character grammar, the token automaton of the answers
the tokenizer itself writes, forced tokens, and generation with it."""
import numpy as np
import pytest
import torch

from offroad_vla_planner.char_grammar import (FINISHED, REJECT, CharGrammar, GrammarConfig,
                                              reason_token_budget, trajectory_only_token_budget)
from offroad_vla_planner.constraint import TrajectoryConstraint, TrajectoryLogitsProcessor
from offroad_vla_planner.decoding import TrajectoryGrammar, grammar_for
from offroad_vla_planner.vocabulary import vocabulary_texts
from offroad_vla_planner.trajectory import (TRAJECTORY_MARKER, format_completion,
                                            format_trajectory, parse_trajectory)

DESCRIPTIONS = ('Turn gently left, keep clear of the rock, flat ground.',
                'Go straight and climb the slope.', 'Drive on; the track is wet (mud).')


@pytest.fixture(scope='module')
def tokenizer():
    from transformers import AutoTokenizer

    from offroad_vla_training.training.tiny_model import qwen_tokenizer_dir

    return AutoTokenizer.from_pretrained(str(qwen_tokenizer_dir()))


@pytest.fixture(scope='module', params=['qwen', 'byte', 'byte_merges'])
def any_tokenizer(request, tokenizer):
    """The real Qwen3 vocabulary and the demo's byte-level one (plain, and with BPE merges)."""
    from offroad_vla_training.training.tiny_model import _byte_tokenizer

    if request.param == 'qwen':
        return tokenizer
    return _byte_tokenizer(64 if request.param == 'byte_merges' else 0)


def _random_points(rng, n=8, scale=30.0):
    points = rng.uniform(-scale, scale, size=(n, 3))
    points[rng.random(points.shape) < 0.15] = 0.0       # zeros, and -0.00 after rounding
    points[rng.random(points.shape) < 0.1] = -0.001
    return points


def _answer_ids(tokenizer, grammar, text):
    """What training sees: the completion tokenized as one string, then end of sequence."""
    return tokenizer(text, add_special_tokens=False)['input_ids'] + [grammar.eos_token_id]


def _walk(grammar, state, ids):
    for token_id in ids:
        state = grammar.advance(state, token_id)
        if state == REJECT and token_id != grammar.eos_token_id:
            return REJECT
    return state


def test_char_grammar_accepts_exactly_the_format():
    rng = np.random.default_rng(0)
    for decimals in (0, 1, 2, 3):
        grammar = CharGrammar(GrammarConfig(num_waypoints=8, decimals=decimals))
        for _ in range(50):
            assert grammar.accepts(format_trajectory(_random_points(rng), decimals))
    grammar = CharGrammar(GrammarConfig(num_waypoints=2, decimals=2))
    good = '[1.00,-2.50,0.00],[10.25,3.00,-0.07]'
    assert grammar.accepts(good)
    for bad in ('[1.00,-2.50,0.00]',                       # too few points
                good + ',[1.00,1.00,1.00]',                # too many
                '[1.0,-2.50,0.00],[10.25,3.00,-0.07]',     # wrong decimals
                '[100.00,-2.50,0.00],[10.25,3.00,-0.07]',  # beyond 2 integer digits
                '[01.00,-2.50,0.00],[10.25,3.00,-0.07]',   # leading zero
                '[1.00,-2.50],[10.25,3.00,-0.07]',         # a pair, not a triplet
                '[1.00, -2.50,0.00],[10.25,3.00,-0.07]',   # space inside
                '[-0.00,-2.50,0.00],[10.25,3.00,-0.07]',   # negative zero (never written)
                '\n' + good):                              # the newline belongs to the marker
        assert not grammar.accepts(bad), bad
    assert not CharGrammar(GrammarConfig(1, 0)).accepts('[-0,1,2]')
    assert CharGrammar(GrammarConfig(1, 0)).accepts('[0,-1,2]')


def test_vocabulary_texts_match_per_token_decoding(tokenizer):
    texts = vocabulary_texts(tokenizer)
    assert len(texts) == len(tokenizer) == 151_669
    rng = np.random.default_rng(1)
    for token_id in rng.choice(151_643, size=300, replace=False):
        assert texts[token_id] == tokenizer.decode([int(token_id)])
    assert texts[tokenizer.convert_tokens_to_ids('<|im_end|>')] is None


@pytest.mark.parametrize('decimals', [1, 2, 3])
def test_grammar_admits_exactly_the_tokens_the_tokenizer_writes(any_tokenizer, decimals):
    """Every tokenized answer is admitted token by token in both modes; every answer the
    automaton can produce is what the tokenizer writes for its text (canonical)."""
    tokenizer = any_tokenizer
    grammar = TrajectoryGrammar(tokenizer, GrammarConfig(num_waypoints=8, decimals=decimals))
    rng = np.random.default_rng(decimals)
    for i in range(60):
        points = _random_points(rng, scale=40.0)
        for description in ('', DESCRIPTIONS[i % 3]):
            text = format_completion(description, points, decimals)
            start = grammar.reason_start if description else grammar.marker_start
            assert _walk(grammar, start, _answer_ids(tokenizer, grammar, text)) == FINISHED, text
    for _ in range(60):
        state, ids = grammar.marker_start, []
        while state != FINISHED:
            allowed = grammar.allowed(state)
            token_id = allowed[rng.integers(len(allowed))]
            ids.append(token_id)
            state = grammar.advance(state, token_id)
        assert ids[-1] == grammar.eos_token_id
        text = tokenizer.decode(ids[:-1])
        assert tokenizer(text, add_special_tokens=False)['input_ids'] == ids[:-1]
        assert text.startswith(TRAJECTORY_MARKER + '\n[')
        assert parse_trajectory(text, num_waypoints=8).shape == (8, 3)


def test_other_spellings_of_a_valid_text_are_refused(tokenizer):
    """'],[' is one Qwen token: ']' ',' '[' spell the same text but training never saw it."""
    grammar = grammar_for(tokenizer, GrammarConfig(num_waypoints=2, decimals=1))
    one = [tokenizer.convert_tokens_to_ids(t) for t in ('],[',)]
    assert tokenizer.decode(one) == '],['
    head = tokenizer('<trajectory>\n[1.0,2.0,3.0', add_special_tokens=False)['input_ids']
    state = _walk(grammar, grammar.marker_start, head)
    assert state >= 0 and one[0] in grammar.allowed(state)
    split = [tokenizer(c, add_special_tokens=False)['input_ids'][0] for c in '],[']
    assert grammar.advance(state, split[0]) == REJECT
    # ',' then '-' instead of ',-'
    head = tokenizer('<trajectory>\n[1.0', add_special_tokens=False)['input_ids']
    state = _walk(grammar, grammar.marker_start, head)
    comma, minus = (tokenizer(c, add_special_tokens=False)['input_ids'][0] for c in ',-')
    assert grammar.advance(grammar.advance(state, comma), minus) == REJECT
    assert grammar.advance(state, tokenizer(',-', add_special_tokens=False)['input_ids'][0]) >= 0


def test_forced_tokens_marker_dot_bracket_and_end(tokenizer):
    grammar = grammar_for(tokenizer, GrammarConfig(num_waypoints=2, decimals=2))
    marker = tokenizer('<trajectory>\n', add_special_tokens=False)['input_ids']
    assert [tokenizer.decode([t]) for t in marker] == ['<', 'trajectory', '>\n']
    assert list(grammar.forced(grammar.marker_start)) == marker == grammar.marker_ids
    assert grammar.forced(grammar.reason_start) == ()

    def state_after(text):
        ids = tokenizer(text, add_special_tokens=False)['input_ids']
        return _walk(grammar, grammar.marker_start, ids)

    dot = tokenizer('.', add_special_tokens=False)['input_ids']
    assert list(grammar.forced(state_after('<trajectory>\n[0'))) == dot       # no '05'
    assert list(grammar.forced(state_after('<trajectory>\n[12'))) == dot      # 2 digits max
    assert grammar.forced(state_after('<trajectory>\n[1')) == ()              # '1.' or '12'
    end = grammar.forced(state_after('<trajectory>\n[1.00,2.00,3.00],[4.00,5.00,6.0'))
    assert end == ()                                                         # the last digit
    end = grammar.forced(state_after('<trajectory>\n[1.00,2.00,3.00],[4.00,5.00,6.00'))
    assert list(end) == tokenizer(']', add_special_tokens=False)['input_ids'] + [
        grammar.eos_token_id]
    # -0.0 must not end in 0
    state = state_after('<trajectory>\n[-0.0')
    assert tokenizer.convert_tokens_to_ids('0') not in grammar.allowed(state)


def test_description_is_one_line_without_the_marker(tokenizer):
    """The description's newline-ending token leads to the forced marker; the marker can
    never appear inside a description, however it is split."""
    grammar = grammar_for(tokenizer, GrammarConfig(num_waypoints=8, decimals=2))
    ids = tokenizer('Go straight and climb the slope.\n', add_special_tokens=False)['input_ids']
    assert tokenizer.decode(ids[-1:]) == '.\n'
    state = _walk(grammar, grammar.reason_start, ids)
    assert state == grammar.marker_start
    assert not grammar.is_description(state)
    for pieces in (['Fine', '<', 'trajectory', '>'], ['Fine.<', 'tra', 'ject', 'ory', '>\n'],
                   ['<', 'trajectory', '>\n'], ['a <trajectory', '>']):
        ids = [i for piece in pieces
               for i in tokenizer(piece, add_special_tokens=False)['input_ids']]
        assert TRAJECTORY_MARKER in tokenizer.decode(ids)
        state = grammar.reason_start
        for token_id in ids[:-1]:
            state = grammar.advance(state, token_id)
            assert grammar.is_description(state)
        assert grammar.advance(state, ids[-1]) == REJECT, pieces
        assert ids[-1] in grammar.banned(state)
    # '<trajectory' followed by anything but '>' is just text.
    state = _walk(grammar, grammar.reason_start,
                  tokenizer('<trajectory is', add_special_tokens=False)['input_ids'])
    assert grammar.is_description(state)
    inside = tokenizer('Flat.\n\n', add_special_tokens=False)['input_ids']
    state = _walk(grammar, grammar.reason_start, inside[:-1])
    assert inside[-1] in grammar.banned(state)                    # two newlines
    for name in ('<|im_end|>', '<|endoftext|>', '<|image_pad|>'):
        assert tokenizer.convert_tokens_to_ids(name) in grammar.banned(grammar.reason_start)
    # An empty description cannot end the description ...
    assert tokenizer.convert_tokens_to_ids('Ċ') in grammar.banned(grammar.reason_start)
    # ... but a forced end (budget) always can.
    assert grammar.advance(grammar.reason_start, grammar.newline_id) == grammar.marker_start


def _greedy_with_random_scores(constraint, vocab, batch, steps, eos, seed):
    gen = torch.Generator().manual_seed(seed)
    out = [[] for _ in range(batch)]
    for _ in range(steps):
        scores = constraint.restrict(torch.randn((batch, vocab), generator=gen))
        for row, token_id in enumerate(scores.argmax(dim=1).tolist()):
            if not constraint.done(row):
                out[row].append(token_id)
                constraint.advance(row, token_id)
        if all(constraint.done(r) for r in range(batch)):
            break
    return out


@pytest.mark.parametrize('mode', ['trajectory_only', 'reason'])
def test_random_logits_always_give_a_parseable_trajectory(tokenizer, mode):
    config = GrammarConfig(num_waypoints=8, decimals=2)
    grammar = grammar_for(tokenizer, config)
    budget = (trajectory_only_token_budget(config) if mode == 'trajectory_only'
              else reason_token_budget(config, description_tokens=20))
    constraint = TrajectoryConstraint(grammar, 4, mode=mode, max_new_tokens=budget)
    out = _greedy_with_random_scores(constraint, 151_936, batch=4, steps=budget,
                                     eos=tokenizer.eos_token_id, seed=3)
    for row in out:
        assert row[-1] == tokenizer.eos_token_id and len(row) <= budget
        text = tokenizer.decode(row, skip_special_tokens=True)
        points = parse_trajectory(text, num_waypoints=8)
        assert points.shape == (8, 3) and np.all(np.abs(points) < 100)
        # Canonical: the tokenizer writes the answer's text with exactly these tokens.
        if mode == 'trajectory_only':
            assert tokenizer(text, add_special_tokens=False)['input_ids'] == row[:-1]
        else:
            assert text.count('\n' + TRAJECTORY_MARKER + '\n[') == 1


def test_choose_is_the_argmax_of_the_masked_scores(tokenizer):
    """The decode loop's sparse choice equals greedy over the fully masked logits, for rows in
    the description, with a forced end queued, at forced and free trajectory states, and
    finished, mixed in one batch; ties go to the lowest id in both."""
    grammar = grammar_for(tokenizer, GrammarConfig(num_waypoints=2, decimals=1))
    rng = np.random.default_rng(5)
    gen = torch.Generator().manual_seed(5)
    text = format_completion(DESCRIPTIONS[0], _random_points(rng, n=2), 1)
    answer = _answer_ids(tokenizer, grammar, text)
    for trial in range(40):
        batch = 5
        constraint = TrajectoryConstraint(grammar, batch, mode='reason', max_new_tokens=200)
        for row in range(batch):
            for token_id in answer[:int(rng.integers(0, len(answer) + 1))]:
                constraint.advance(row, token_id)
        if trial % 4 == 0:
            constraint.counts[0] = 200 - 2 - grammar.max_trajectory_tokens  # budget ends
        scores = torch.randn((batch, 151_936), generator=gen)
        if trial % 3 == 0:
            scores = scores.round()                                       # many ties
        choice = constraint.choose(scores.clone())
        masked = constraint.restrict(scores.clone()).argmax(dim=1).tolist()
        for row in range(batch):
            if not constraint.done(row):
                assert choice[row] == masked[row], (trial, row, constraint.states[row])


def test_processor_forces_the_jump_forward_tokens(tokenizer):
    """Step by step, the logits processor leaves exactly one token where forced() has one."""
    grammar = grammar_for(tokenizer, GrammarConfig(num_waypoints=2, decimals=1))
    processor = TrajectoryLogitsProcessor(grammar, mode='trajectory_only', max_new_tokens=60)
    ids = torch.zeros((1, 3), dtype=torch.long)
    expected = list(grammar.forced(grammar.marker_start))
    for token_id in expected:
        scores = processor(ids, torch.randn((1, 151_936)))
        assert int(torch.isfinite(scores).sum()) >= 1
        assert int((scores > torch.finfo(scores.dtype).min).sum()) == 1
        assert int(scores.argmax()) == token_id
        ids = torch.cat([ids, torch.tensor([[token_id]])], dim=1)
    scores = processor(ids, torch.randn((1, 151_936)))
    assert int((scores > torch.finfo(scores.dtype).min).sum()) == 2   # '[' or '[-'


def test_budget_too_small_is_refused(tokenizer):
    grammar = grammar_for(tokenizer, GrammarConfig(num_waypoints=8, decimals=2))
    with pytest.raises(ValueError, match='max_new_tokens 50'):
        TrajectoryLogitsProcessor(grammar, mode='trajectory_only', max_new_tokens=50)
    with pytest.raises(ValueError, match='max_new_tokens 50'):
        TrajectoryConstraint(grammar, 1, mode='reason', max_new_tokens=50)
    # The token-level bound is below the character-level budget the planner defaults to.
    assert grammar.max_trajectory_tokens <= trajectory_only_token_budget(grammar.config)


@pytest.mark.slow
def test_untrained_model_parses_only_when_constrained(tiny_model_dir):
    """The acceptance check: 100 % parseable with the grammar, (almost) never without.

    3 waypoints at 1 decimal keep the 151k-row output layer affordable on CPU for 50 images;
    the budget leaves the random model a few free description tokens, then the description
    is ended. Unconstrained decoding gets the very same budget.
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
