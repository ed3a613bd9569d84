"""Log-probabilities of the completion tokens of a collated batch (SFT and ORPO).

The labels are -100 outside the completion. The output head is applied only from the earliest
completion token of the batch on (``logits_to_keep``): the prompt, which holds the image
tokens, is most of a row, and a (rows, length, vocabulary) logits tensor over Qwen3-VL's 151k
tokens is the largest allocation of a training step.
"""
from __future__ import annotations


def completion_suffix(labels) -> int:
    """How many last positions' logits cover every completion token's prediction."""
    valid = labels != -100
    if not bool(valid.any()):
        return 1
    first = int(valid.int().argmax(dim=1)[valid.any(dim=1)].min())
    return labels.shape[1] - first + 1


def token_logps_from_logits(logits, labels):
    """(log-prob of each next token, mask of completion tokens), both (R, K - 1).

    ``logits`` is (R, K, V) for the last K positions of the rows (K <= L); the next-token
    labels of those positions are ``labels[:, L-K+1:]``.
    """
    import torch

    keep = logits.shape[1]
    targets = labels[:, labels.shape[1] - keep + 1:]
    logp = torch.log_softmax(logits[:, :-1].float(), dim=-1)
    mask = targets != -100
    token = logp.gather(-1, targets.clamp(min=0).unsqueeze(-1)).squeeze(-1) * mask
    return token, mask


def forward_completion(model, inputs: dict):
    """The model's output with logits for the completion positions only (see the module)."""
    labels = inputs['labels']
    rest = {k: v for k, v in inputs.items() if k != 'labels'}
    rest['use_cache'] = False
    return model(**rest, logits_to_keep=completion_suffix(labels))


def pair_logps(model, inputs: dict, fused: bool):
    """(chosen, rejected) mean completion log-probs, (B,) each, of packed preference pairs.

    ``inputs`` is a ``PreferenceCollator`` batch (see ``pairs``). ``fused``: the model carries
    trl's fused LM head (``add_fused_lm_head``), which scores the labels in vocabulary tiles
    without building the logits at all. The shared first tokens count in both completions.
    """
    import torch

    from offroad_vla_training.training.pairs import CHOSEN, REJECTED, SHARED, pair_positions

    labels, part = inputs['labels'], inputs['pair_part']
    rest = {k: v for k, v in inputs.items()
            if k not in ('labels', 'pair_part', 'pair_split', 'pair_length')}
    rest['position_ids'] = pair_positions(model, inputs)
    inner = model
    while not hasattr(inner, 'config') and hasattr(inner, 'module'):
        inner = inner.module  # DistributedDataParallel under torchrun
    impl = getattr(inner.config, '_attn_implementation', 'sdpa')
    if impl == 'eager':
        # Eager attention adds the mask to its scores.
        mask = rest['attention_mask']
        rest['attention_mask'] = torch.zeros(mask.shape, dtype=inner.dtype,
                                             device=mask.device).masked_fill(
            ~mask, torch.finfo(inner.dtype).min)
    elif impl != 'sdpa':
        raise ValueError(f'attention {impl!r} cannot take the tree mask of packed preference '
                         'pairs; load the model with sdpa (the default) or eager attention')
    if fused:
        out = model(**rest, labels=labels, use_cache=False, fused_lm_head=True)
        token, part = out.log_probs, part[:, 1:]
    else:
        keep = completion_suffix(labels)
        logits = model(**rest, use_cache=False, logits_to_keep=keep).logits
        token, _ = token_logps_from_logits(logits, labels)
        part = part[:, labels.shape[1] - keep + 1:]
    result = []
    for own in (CHOSEN, REJECTED):
        mask = (part == SHARED) | (part == own)
        result.append((token * mask).sum(-1) / mask.sum(-1).clamp(min=1))
    return tuple(result)
