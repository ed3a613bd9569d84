"""Reading JSON lines (records, predictions): the one helper for it."""
from __future__ import annotations

import json
import os
from typing import Iterator, List, Union


def iter_jsonl(path: Union[str, os.PathLike]) -> Iterator[dict]:
    """The objects of a JSON-lines file, one per non-empty line.

    Raises:
        ValueError: a line is not JSON (names the file and the line number).
    """
    with open(path, encoding='utf-8') as handle:
        for number, line in enumerate(handle, 1):
            if not line.strip():
                continue
            try:
                yield json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f'{path}: line {number} is not JSON: {exc}') from None


def read_jsonl(path: Union[str, os.PathLike]) -> List[dict]:
    """All objects of a JSON-lines file (see :func:`iter_jsonl`)."""
    return list(iter_jsonl(path))
