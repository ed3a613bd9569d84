"""Reading JSON lines (records, predictions) and JSON files that may be missing: the one
helper for each."""
from __future__ import annotations

import json
import os
from typing import Iterator, List, Optional, Union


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


def read_json(path: Union[str, os.PathLike]) -> Optional[dict]:
    """The JSON in ``path``, or None when it is missing or not JSON (a stage not run yet)."""
    try:
        with open(path, encoding='utf-8') as handle:
            return json.load(handle)
    except (OSError, json.JSONDecodeError):
        return None
