"""The text of every token of a tokenizer, decoded once (no torch, no ROS): what the token
grammars (``decoding``) are built from."""
from __future__ import annotations

from typing import Dict, List, Optional


def vocabulary_texts(tokenizer) -> List[Optional[str]]:
    """The text of every token id (None for special tokens), decoded once per tokenizer."""
    key = (id(tokenizer), len(tokenizer))
    cached = _VOCAB_CACHE.get(key)
    if cached is not None and cached[0] is tokenizer:
        return cached[1]
    size = len(tokenizer)
    texts: List[Optional[str]] = _byte_level_texts(tokenizer, size)
    if texts is None:
        texts = tokenizer.batch_decode([[i] for i in range(size)], skip_special_tokens=False,
                                       clean_up_tokenization_spaces=False)
    special = set(tokenizer.all_special_ids)
    for token_id, added in getattr(tokenizer, 'added_tokens_decoder', {}).items():
        if getattr(added, 'special', False):
            special.add(token_id)
    for token_id in special:
        if 0 <= token_id < size:
            texts[token_id] = None
    _VOCAB_CACHE[key] = (tokenizer, texts)
    return texts


_VOCAB_CACHE: Dict[tuple, tuple] = {}


def _byte_level_texts(tokenizer, size: int) -> Optional[List[Optional[str]]]:
    """Fast path for byte-level BPE vocabularies (Qwen, GPT-2): map symbols back to bytes."""
    backend = getattr(tokenizer, 'backend_tokenizer', None)
    if backend is None or 'ByteLevel' not in repr(backend.decoder):
        return None
    from tokenizers import pre_tokenizers

    alphabet = pre_tokenizers.ByteLevel.alphabet()
    # The GPT-2 byte <-> printable-unicode table: printable bytes map to themselves, the rest
    # to 256 + n in order; rebuild it to invert token symbols.
    printable = [b for b in range(256) if chr(b) in alphabet and _gpt2_printable(b)]
    to_byte = {chr(b): b for b in printable}
    shift = 0
    for b in range(256):
        if b not in to_byte.values():
            to_byte[chr(256 + shift)] = b
            shift += 1
    if set(to_byte) != set(alphabet):
        return None
    tokens = tokenizer.convert_ids_to_tokens(list(range(size)))
    added = {i: t.content for i, t in getattr(tokenizer, 'added_tokens_decoder', {}).items()}
    texts: List[Optional[str]] = []
    for token_id, symbol in enumerate(tokens):
        if token_id in added:
            texts.append(added[token_id])
            continue
        if symbol is None:
            texts.append(None)
            continue
        try:
            texts.append(bytes(to_byte[c] for c in symbol).decode('utf-8', errors='replace'))
        except KeyError:
            texts.append(tokenizer.decode([token_id]))
    return texts


def _gpt2_printable(b: int) -> bool:
    return ord('!') <= b <= ord('~') or 0xA1 <= b <= 0xAC or 0xAE <= b <= 0xFF


class TokenizerNotSupported(ValueError):
    """The tokenizer writes trajectories in a way the token grammar cannot follow."""
