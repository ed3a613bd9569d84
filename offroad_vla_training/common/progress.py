"""Progress bars: tqdm on stderr when asked for and installed, else nothing."""
from __future__ import annotations

import sys
from typing import Iterable, Optional


def progress(iterable: Iterable, enabled: bool, desc: str, unit: str = 'frame') -> Iterable:
    """tqdm on stderr when enabled (and installed), else the iterable itself."""
    bar = progress_bar(None, enabled, desc, unit, iterable=iterable)
    return iterable if bar is None else bar


def progress_bar(total: Optional[int], enabled: bool, desc: str, unit: str = 'frame',
                 iterable: Optional[Iterable] = None):
    """A tqdm bar on stderr (to ``update`` by hand, or over ``iterable``), or None (disabled
    or not installed)."""
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(iterable, total=total, desc=desc, unit=unit, file=sys.stderr,
                dynamic_ncols=True, mininterval=0.5)
