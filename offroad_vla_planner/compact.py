"""The compact trajectory format: one token per coordinate (numpy only, no torch, no ROS).

The paper's text format spells every coordinate digit by digit (an 8-point trajectory is about
130 tokens, so about 130 sequential decoder passes). The compact format writes each coordinate
as one token from a reserved set, one set per axis, as RT-2 and OpenVLA write actions::

    <description>
    <trajectory>
    <x131><y042><z127><x133><y085><z127>...

Each axis has ``count`` equal bins over its range ``[lo, hi]`` (fitted from the training
trajectories by the record builders); a value is written as the token of its bin and read back
as the bin's centre, and values outside the range are clamped to the end bins (a z-flipped
hard negative included). The token texts are ``<x000>``..., ``<y000>``..., ``<z000>``...; the
tokenizer gets them as ordinary added tokens (``compact_tokens``), so they never split and never
merge with their neighbours. The bins go into the records' ``meta`` and from there into the
adapter's train/serve contract.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Dict, List, Sequence, Tuple

import numpy as np

AXES = ('x', 'y', 'z')
TRAJECTORY_FORMATS = ('text', 'compact')
DEFAULT_BINS = 256
MAX_BINS = 1000
_TOKEN_RE = re.compile(r'<([xyz])(\d{3})>')


def check_trajectory_format(name: str) -> str:
    if name not in TRAJECTORY_FORMATS:
        raise ValueError(f'trajectory_format must be one of {TRAJECTORY_FORMATS}, got {name!r}')
    return name


@dataclass(frozen=True)
class CompactBins:
    """``count`` bins per axis over ``ranges`` ((lo, hi) of x, y, z in metres)."""

    count: int
    ranges: Tuple[Tuple[float, float], Tuple[float, float], Tuple[float, float]]

    def __post_init__(self) -> None:
        if not 2 <= self.count <= MAX_BINS:
            raise ValueError(f'compact bins: count must be in 2..{MAX_BINS}, got {self.count}')
        if len(self.ranges) != 3:
            raise ValueError(f'compact bins: need a (lo, hi) range per axis {AXES}, got '
                             f'{self.ranges!r}')
        for axis, (lo, hi) in zip(AXES, self.ranges):
            if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
                raise ValueError(f'compact bins: the {axis} range must be finite with hi > lo, '
                                 f'got ({lo}, {hi})')

    @property
    def widths(self) -> np.ndarray:
        r = np.asarray(self.ranges, dtype=np.float64)
        return (r[:, 1] - r[:, 0]) / self.count

    def token_texts(self) -> List[str]:
        """Every token text, axis by axis (x bins, then y, then z)."""
        return [f'<{axis}{i:03d}>' for axis in AXES for i in range(self.count)]

    def quantize(self, waypoints) -> np.ndarray:
        """(N, 3) metres -> (N, 3) bin indices (clamped to the end bins)."""
        p = np.asarray(waypoints, dtype=np.float64)
        lo = np.asarray(self.ranges, dtype=np.float64)[:, 0]
        index = np.floor((p - lo) / self.widths)
        return np.clip(index, 0, self.count - 1).astype(np.int64)

    def values(self, indices) -> np.ndarray:
        """(N, 3) bin indices -> (N, 3) bin centres in metres."""
        lo = np.asarray(self.ranges, dtype=np.float64)[:, 0]
        return lo + (np.asarray(indices, dtype=np.float64) + 0.5) * self.widths

    def format(self, waypoints) -> str:
        """The trajectory as token texts, waypoint by waypoint (x, y, z)."""
        return ''.join(f'<{AXES[k]}{i:03d}>' for row in self.quantize(waypoints)
                       for k, i in enumerate(row))

    def parse(self, body: str, num_waypoints: int) -> np.ndarray:
        """Token texts -> (N, 3) bin centres; whitespace between tokens is tolerated.

        Raises:
            ValueError: naming the first unexpected text, a token of the wrong axis or beyond
                ``count``, or the wrong number of waypoints.
        """
        indices: List[int] = []
        pos = 0
        body = body.strip()
        while pos < len(body):
            match = _TOKEN_RE.match(body, pos)
            if match is None:
                raise ValueError(f'expected a compact token such as <x000> at character {pos} '
                                 f'of the trajectory, found {body[pos:pos + 12]!r}')
            axis = AXES[len(indices) % 3]
            if match.group(1) != axis:
                raise ValueError(f'coordinate {len(indices)} must be a {axis} token, found '
                                 f'{match.group(0)}')
            value = int(match.group(2))
            if value >= self.count:
                raise ValueError(f'{match.group(0)} is beyond the {self.count} bins')
            indices.append(value)
            pos = match.end()
            while pos < len(body) and body[pos].isspace():
                pos += 1
        if len(indices) != 3 * num_waypoints:
            raise ValueError(f'the trajectory has {len(indices)} compact tokens, expected '
                             f'{3 * num_waypoints} ({num_waypoints} waypoints)')
        return self.values(np.asarray(indices).reshape(-1, 3))

    def to_dict(self) -> Dict[str, object]:
        return {'count': int(self.count), 'ranges': [[float(lo), float(hi)]
                                                     for lo, hi in self.ranges]}

    @classmethod
    def from_dict(cls, data) -> 'CompactBins':
        try:
            ranges = tuple((float(lo), float(hi)) for lo, hi in data['ranges'])
            return cls(count=int(data['count']), ranges=ranges)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f'not a compact bin description ({exc}): {data!r}') from None


def fit_bins(trajectories: Sequence, count: int = DEFAULT_BINS,
             margin: float = 0.05) -> CompactBins:
    """Bins whose ranges hold every training coordinate, widened by ``margin`` of the span
    on each side (rounded outward to centimetres, so ranges print and compare cleanly).

    Raises:
        ValueError: no trajectories, or a degenerate range.
    """
    points = [np.asarray(t, dtype=np.float64).reshape(-1, 3) for t in trajectories]
    if not points:
        raise ValueError('compact bins need at least one training trajectory')
    allp = np.concatenate(points)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    span = np.maximum(hi - lo, 0.1)
    lo = np.floor((lo - margin * span) * 100.0) / 100.0
    hi = np.ceil((hi + margin * span) * 100.0) / 100.0
    return CompactBins(count=count, ranges=tuple(zip(lo.tolist(), hi.tolist())))


def quantization_error(bins: CompactBins, trajectories: Sequence) -> Dict[str, float]:
    """How far the bin centres lie from the true waypoints: mean and max absolute error per
    axis (m), the mean XY distance (m) and the share of coordinates clamped to an end bin."""
    p = np.concatenate([np.asarray(t, dtype=np.float64).reshape(-1, 3) for t in trajectories])
    q = bins.values(bins.quantize(p))
    err = np.abs(q - p)
    r = np.asarray(bins.ranges)
    clamped = (p < r[:, 0]) | (p >= r[:, 1])
    out = {f'mean_abs_{a}_m': float(err[:, k].mean()) for k, a in enumerate(AXES)}
    out.update({f'max_abs_{a}_m': float(err[:, k].max()) for k, a in enumerate(AXES)})
    out['mean_xy_m'] = float(np.hypot(err[:, 0], err[:, 1]).mean())
    out['clamped_share'] = float(clamped.mean())
    return out
