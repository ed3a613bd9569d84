"""Trajectory text <-> waypoint arrays, frame conversion and validation (numpy only).

The model writes (and is trained on) the paper's format::

    <description>
    <trajectory>
    [x1,y1,z1],[x2,y2,z2],...,[xN,yN,zN]

in the model frame (ORAD-3D vehicle frame: x right, y forward, z up, metres). ROS consumers get
REP-103 ``base_link`` (x forward, y left, z up). Model output is parsed with regular expressions
only; it is never evaluated as Python.
"""
from __future__ import annotations

import functools
import re
from typing import Optional, Tuple

import numpy as np

TRAJECTORY_MARKER = '<trajectory>'
DEFAULT_NUM_WAYPOINTS = 8
DEFAULT_DT = 0.5
DEFAULT_DECIMALS = 2

# Largest coordinate magnitude (m) accepted from a model; ORAD-3D futures stay well inside it.
DEFAULT_MAX_ABS = 200.0

_NUMBER = r'[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?'
_NUMBER_RE = re.compile(_NUMBER)
_TRIPLET_BODY = rf'\s*({_NUMBER})\s*,\s*({_NUMBER})\s*,\s*({_NUMBER})\s*'
_STRICT_POINT_RE = re.compile(rf'\[{_TRIPLET_BODY}\]')
_BRACKET_GROUP_RE = re.compile(r'[\[(]([^\[\]()]*)[\])]')
_BARE_TRIPLET_RE = re.compile(rf'(?<![\d.])({_NUMBER})\s*,\s*({_NUMBER})\s*,\s*({_NUMBER})'
                              r'(?![\d.]|\s*,\s*\d)')
# Characters VLMs emit for a minus sign besides ASCII '-'.
_MINUS_LOOKALIKES = str.maketrans({'\u2212': '-', '\u2013': '-', '\u2014': '-', '\ufe63': '-',
                                   '\uff0d': '-'})


def format_trajectory(waypoints, decimals: int = 2) -> str:
    """Format (N, 3) waypoints as ``[x,y,z],[x,y,z],...`` with fixed decimals and no spaces.

    Raises:
        ValueError: if ``waypoints`` is not a non-empty (N, 3) array of finite numbers or
            ``decimals`` is negative.
    """
    points = as_waypoints(waypoints, name='waypoints')
    if decimals < 0:
        raise ValueError(f'decimals must be >= 0, got {decimals}')
    body = _trajectory_template(len(points), decimals).format(*points.ravel().tolist())
    if '-' not in body:
        return body
    # '-0.00' carries no information and costs a token. Every number has exactly `decimals`
    # decimals, so a '-' followed by the zero and a ',' or ']' is exactly a negative zero.
    zero = f'{0.0:.{decimals}f}'
    return body.replace(f'-{zero},', f'{zero},').replace(f'-{zero}]', f'{zero}]')


@functools.lru_cache(maxsize=64)
def _trajectory_template(num_points: int, decimals: int) -> str:
    fmt = f'{{:.{decimals}f}}'
    return ','.join([f'[{fmt},{fmt},{fmt}]'] * num_points)


def format_completion(description: str, waypoints, decimals: int = 2, bins=None) -> str:
    """The full target text: description, the marker, then the trajectory (in the compact
    format of ``bins``, a ``compact.CompactBins``, when given)."""
    description = ' '.join(description.split())
    body = format_trajectory(waypoints, decimals) if bins is None else bins.format(
        as_waypoints(waypoints))
    if description:
        return f'{description}\n{TRAJECTORY_MARKER}\n{body}'
    return f'{TRAJECTORY_MARKER}\n{body}'


def split_completion(text: str) -> Tuple[str, Optional[str]]:
    """Split a model answer into (description, trajectory text after the last marker).

    The trajectory part is None when the answer has no ``<trajectory>`` marker.
    """
    idx = text.rfind(TRAJECTORY_MARKER)
    if idx < 0:
        return text.strip(), None
    return text[:idx].strip(), text[idx + len(TRAJECTORY_MARKER):].strip()


def parse_trajectory(text: str, num_waypoints: Optional[int] = None,
                     max_abs: float = DEFAULT_MAX_ABS) -> np.ndarray:
    """Strictly parse our own models' output into an (N, 3) float array.

    Accepts either a bare ``[x,y,z],...`` list or a full answer with a description and the
    ``<trajectory>`` marker (the list after the last marker is parsed). Whitespace between
    tokens is tolerated; anything else is an error.

    Raises:
        ValueError: naming what is wrong (no points, unexpected text at a position, wrong
            number of waypoints, non-finite or out-of-bounds values).
    """
    if not isinstance(text, str):
        raise TypeError(f'text must be str, got {type(text).__name__}')
    _, body = split_completion(text)
    if body is None:
        body = text.strip()
    if not body:
        raise ValueError('no trajectory: the text after the <trajectory> marker is empty')
    points = []
    pos = 0
    while True:
        match = _STRICT_POINT_RE.match(body, pos)
        if match is None:
            snippet = body[pos:pos + 20]
            raise ValueError(f'expected a point "[x,y,z]" at character {pos} of the trajectory, '
                             f'found {snippet!r}')
        points.append([float(g) for g in match.groups()])
        pos = match.end()
        rest = body[pos:].lstrip()
        if not rest:
            break
        if not rest.startswith(','):
            raise ValueError(f'expected "," or the end after point {len(points)} at character '
                             f'{pos}, found {rest[:20]!r}')
        pos = len(body) - len(rest) + 1
        while pos < len(body) and body[pos].isspace():
            pos += 1
    array = np.asarray(points, dtype=np.float64)
    validate_waypoints(array, num_waypoints=num_waypoints, max_abs=max_abs)
    return array


def parse_trajectory_lenient(text: str, max_abs: float = DEFAULT_MAX_ABS
                             ) -> Optional[np.ndarray]:
    """Recover an unambiguous sequence of 3D points from a free-form (baseline) answer.

    Understands, after the last ``<trajectory>`` marker if there is one: bracketed or
    parenthesised triplets (``[x,y,z] [x,y,z]``, ``(x, y, z)``), a single bracketed flat list
    whose length is a multiple of 3, bare comma triplets (``x,y,z x,y,z``) and a text that is
    only a flat number list whose length is a multiple of 3. Unicode minus signs are accepted.
    Returns None when no such structure is there (e.g. prose with a few numbers), when the
    structure is mixed, or when values are non-finite or beyond ``max_abs``.
    """
    if not isinstance(text, str) or not text.strip():
        return None
    text = text.translate(_MINUS_LOOKALIKES)
    _, body = split_completion(text)
    if body is None:
        body = text
    for candidate in (_from_groups(body), _from_bare_triplets(body), _from_flat_list(body)):
        if candidate is not None:
            try:
                validate_waypoints(candidate, max_abs=max_abs)
            except ValueError:
                return None
            return candidate
    return None


def _from_groups(body: str) -> Optional[np.ndarray]:
    groups = [_NUMBER_RE.findall(g) for g in _BRACKET_GROUP_RE.findall(body)]
    groups = [g for g in groups if g]
    if not groups:
        return None
    if all(len(g) == 3 for g in groups):
        return np.asarray(groups, dtype=np.float64)
    if len(groups) == 1 and len(groups[0]) % 3 == 0:
        return np.asarray(groups[0], dtype=np.float64).reshape(-1, 3)
    return None


def _from_bare_triplets(body: str) -> Optional[np.ndarray]:
    triplets = _BARE_TRIPLET_RE.findall(body)
    if not triplets:
        return None
    # Every number in the answer must belong to a triplet, or the reading is ambiguous.
    if 3 * len(triplets) != len(_NUMBER_RE.findall(body)):
        return None
    return np.asarray(triplets, dtype=np.float64)


def _from_flat_list(body: str) -> Optional[np.ndarray]:
    numbers = _NUMBER_RE.findall(body)
    if len(numbers) < 3 or len(numbers) % 3:
        return None
    leftover = _NUMBER_RE.sub(' ', body)
    if re.search(r'[^\s,;\[\]()]', leftover):
        return None
    return np.asarray(numbers, dtype=np.float64).reshape(-1, 3)


def as_waypoints(waypoints, name: str = 'waypoints') -> np.ndarray:
    """Return ``waypoints`` as a float64 (N, 3) array, or raise ValueError naming the problem."""
    try:
        array = np.asarray(waypoints, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{name} must be numeric (N, 3), got {type(waypoints).__name__}: '
                         f'{exc}') from None
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f'{name} must have shape (N, 3), got {array.shape}')
    if array.shape[0] == 0:
        raise ValueError(f'{name} is empty')
    if not np.isfinite(array).all():
        raise ValueError(f'{name} contains non-finite values')
    return array


def validate_waypoints(waypoints, num_waypoints: Optional[int] = None,
                       max_abs: float = DEFAULT_MAX_ABS, name: str = 'trajectory') -> np.ndarray:
    """Check shape, finiteness, count and magnitude bounds; return the (N, 3) array.

    Raises:
        ValueError: naming the first check that failed and the offending value.
    """
    array = as_waypoints(waypoints, name=name)
    if num_waypoints is not None and array.shape[0] != num_waypoints:
        raise ValueError(f'{name} has {array.shape[0]} waypoints, expected {num_waypoints}')
    worst = float(np.max(np.abs(array)))
    if worst > max_abs:
        raise ValueError(f'{name} has a coordinate of magnitude {worst:.3g} m, beyond the bound '
                         f'{max_abs:g} m')
    return array


def speed_ratio(waypoints) -> Optional[float]:
    """Mean speed over timed waypoints' horizon against the speed over their first interval
    (from the origin; equal time steps, so no dt is needed): below 1 the vehicle slows down.
    None with fewer than two waypoints or a first interval that does not move."""
    p = np.vstack([np.zeros((1, 3)), np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)])
    steps = np.hypot(*np.diff(p[:, :2], axis=0).T)
    if len(steps) < 2 or not steps[0] > 1e-6 or not np.all(np.isfinite(steps)):
        return None
    return float(steps.mean() / steps[0])


def model_to_ros(points) -> np.ndarray:
    """Model frame (x right, y forward, z up) -> REP-103 base_link (x forward, y left, z up)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[..., 1], -p[..., 0], p[..., 2]], axis=-1)


def ros_to_model(points) -> np.ndarray:
    """REP-103 base_link (x forward, y left, z up) -> model frame (x right, y forward, z up)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([-p[..., 1], p[..., 0], p[..., 2]], axis=-1)


def path_orientations(points_ros) -> np.ndarray:
    """Unit quaternions (x, y, z, w) for poses along a REP-103 path.

    Yaw follows the XY tangent and pitch the slope dz/ds (nose up = negative pitch about +y,
    as REP-103 rotations are right-handed). The first pose looks from the ego origin to the
    first waypoint; a pose whose segment has no XY length reuses the previous heading.
    """
    p = np.asarray(points_ros, dtype=np.float64)
    prev = np.vstack([np.zeros((1, 3)), p[:-1]])
    delta = p - prev
    yaw = np.zeros(len(p))
    pitch = np.zeros(len(p))
    last_yaw = 0.0
    for i, (dx, dy, dz) in enumerate(delta):
        ds = float(np.hypot(dx, dy))
        if ds > 1e-9:
            last_yaw = float(np.arctan2(dy, dx))
            pitch[i] = -float(np.arctan2(dz, ds))
        yaw[i] = last_yaw
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    # q = q_yaw(z) * q_pitch(y); roll is zero.
    return np.stack([-sy * sp, cy * sp, sy * cp, cy * cp], axis=-1)
