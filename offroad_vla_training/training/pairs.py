"""One sequence per preference pair: the chosen and the rejected completion of an ORPO pair
share the prompt (with its image) and their first tokens, so both are scored in one row.

A row, with P prompt tokens, a chosen completion of C tokens whose first K are also the
rejected completion's first K, and the R tokens of the rejected completion after those::

    [ prompt (P) | chosen (C) | copy of token S-1 | rejected tail (R) | padding ]
                     S = P + K: the completions part     M = P + C: the rejected branch

The rejected branch (the copy and the tail) attends to the positions before S-1 and to
itself, never to the chosen tail or to the original token S-1, and its positions continue
from S-1. The copy is token S-1 again, at its position, with the same context, so it predicts
the first rejected token exactly as token S-1 does in a row of its own, and every rejected
log-prob equals the one a separate rejected row gives. The prompt and the image are encoded
once per pair: a row costs P + C + 1 + R positions instead of 2 (P + C), and one image.

Why by hand: transformers and trl score a pair as two rows (trl's padding-free packing
concatenates whole sequences; it shares no prefix), and a pair differs only in its last tokens
(the trajectory), so half the work of an ORPO step would be the same prompt twice.
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import List, Sequence

IGNORE_INDEX = -100
# Whose completion each label position belongs to (0: none).
SHARED, CHOSEN, REJECTED = 1, 2, 3


@dataclass
class PackedPair:
    ids: List[int]
    labels: List[int]
    mm: List[int]
    part: List[int]
    shared_end: int     # S
    branch: int         # M


def pack_pair(prompt_ids: Sequence[int], prompt_mm: Sequence[int], chosen: Sequence[int],
              rejected: Sequence[int]) -> PackedPair:
    """The row of one pair (layout in the module docstring); pure lists."""
    if not prompt_ids:
        raise ValueError('a preference pair needs a prompt: the rejected branch starts from it')
    k = 0
    for a, b in zip(chosen, rejected):
        if a != b:
            break
        k += 1
    p = len(prompt_ids)
    main = list(prompt_ids) + list(chosen)
    if k == 0 and prompt_mm[-1] != 0:
        raise ValueError('the prompt must end with a text token (the chat template\'s '
                         'generation prompt), not an image token')
    tail = list(rejected[k:])
    ids = main + [main[p + k - 1]] + tail
    labels = [IGNORE_INDEX] * p + list(chosen) + [IGNORE_INDEX] + tail
    part = [0] * p + [SHARED] * k + [CHOSEN] * (len(chosen) - k) + [0] + [REJECTED] * len(tail)
    mm = list(prompt_mm) + [0] * (len(ids) - p)
    return PackedPair(ids, labels, mm, part, p + k, len(main))


def pair_attention(splits, lengths, width: int):
    """(B, 1, width, width) boolean mask (True: may attend) of packed rows.

    ``splits``: (B, 2) long tensor of (S, M) per row; ``lengths``: (B,) real tokens per row.
    Padding attends to itself only, so no softmax row is empty.
    """
    import torch

    q = torch.arange(width).view(1, width, 1)
    k = torch.arange(width).view(1, 1, width)
    s = splits[:, 0].view(-1, 1, 1)
    m = splits[:, 1].view(-1, 1, 1)
    n = lengths.view(-1, 1, 1)
    allowed = k <= q
    branch = q >= m
    # The rejected branch sees neither the chosen tail nor the token its copy stands in for.
    allowed = allowed & ~(branch & (k >= s - 1) & (k < m))
    padding = q >= n
    allowed = torch.where(padding, q == k, allowed)
    return allowed.unsqueeze(1)


def _rope_index(model):
    for module in model.modules():
        fn = getattr(type(module), 'get_rope_index', None)
        if fn is not None:
            return module.get_rope_index
    raise TypeError(f'{type(model).__name__} has no get_rope_index: packed preference pairs '
                    'need a Qwen-VL style model with multimodal rotary positions')


def pair_positions(model, batch: dict):
    """(3, B, L) multimodal rotary positions of packed rows.

    The prompt and the chosen completion get the model's own positions; the rejected branch
    continues from token S-1, as it would in a row of its own.
    """
    import torch

    ids = batch['input_ids']
    splits = batch['pair_split']
    width = ids.shape[1]
    cols = torch.arange(width, device=ids.device).view(1, -1)
    main = (cols < splits[:, 1:2]).long()
    rope_index = _rope_index(model)
    options = {'image_grid_thw': batch.get('image_grid_thw'), 'attention_mask': main}
    # Later transformers 5 releases tell image positions apart by mm_token_type_ids.
    if 'mm_token_type_ids' in inspect.signature(rope_index).parameters:
        options['mm_token_type_ids'] = batch['mm_token_type_ids']
    positions, _ = rope_index(ids, **options)
    lengths = batch['pair_length']
    for row in range(ids.shape[0]):
        s, m, n = int(splits[row, 0]), int(splits[row, 1]), int(lengths[row])
        offsets = torch.arange(n - m, device=ids.device).view(1, -1)
        positions[:, row, m:n] = positions[:, row, s - 1:s] + offsets
    return positions
