"""Numbers as table text: fixed decimals, one word for a value that is not there."""
from __future__ import annotations

import math
from typing import Optional


def fixed(value: Optional[float], digits: int = 2, scale: float = 1.0, unit: str = '',
          missing: str = 'n/a') -> str:
    """``scale * value`` with ``digits`` decimals and ``unit``; ``missing`` for None, NaN and
    infinities (metrics undefined for a run)."""
    if value is None or not math.isfinite(value):
        return missing
    return f'{scale * value:.{digits}f}{unit}'


def percent(value: Optional[float], digits: int = 1) -> str:
    """A fraction as ``12.3 %`` (``n/a`` when missing)."""
    return fixed(value, digits, 100.0, ' %')
