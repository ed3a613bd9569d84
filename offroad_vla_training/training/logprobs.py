"""Log-probabilities of the completion tokens of a collated batch (SFT and ORPO alike).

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


def completion_logps_from_logits(logits, labels):
    """(mean per-token log-prob, token count) per row; ``logits`` cover the last positions."""
    token, mask = token_logps_from_logits(logits, labels)
    count = mask.sum(-1)
    return token.sum(-1) / count.clamp(min=1), count


def forward_completion(model, inputs: dict):
    """The model's output with logits for the completion positions only (see the module)."""
    labels = inputs['labels']
    rest = {k: v for k, v in inputs.items() if k != 'labels'}
    rest['use_cache'] = False
    return model(**rest, logits_to_keep=completion_suffix(labels))


def completion_logps(model, inputs: dict, fused: bool):
    """Mean completion log-prob per row of a collated batch, and its token count.

    ``fused``: the model carries trl's fused LM head (``add_fused_lm_head``), which scores the
    labels in vocabulary tiles without building the logits at all.
    """
    labels = inputs['labels']
    if fused:
        rest = {k: v for k, v in inputs.items() if k != 'labels'}
        out = model(**rest, labels=labels, use_cache=False, fused_lm_head=True)
        mask = out.label_mask
        count = mask.sum(-1)
        return (out.log_probs * mask).sum(-1) / count.clamp(min=1), count
    return completion_logps_from_logits(forward_completion(model, inputs).logits, labels)
