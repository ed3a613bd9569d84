"""The train/serve contract saved beside every adapter (no torch, no ROS).

A planner must reproduce exactly what its adapter was trained on: the trajectory it asks for
(mode, waypoint count, interval, decimals, target kind), the image budget its images are
resized to, and the prompt text itself. The trainers write ``answer_format.json`` into their
output folder from the training records and their image settings; ``VlaPlanner``, ``evaluate``
and the node read it, and every such setting they are not given explicitly comes from it. A
setting given explicitly that contradicts the contract is refused with a message naming both
values (``allow_mismatch`` turns the refusal into a loud warning, for experiments).

Schema: ``schema_version`` 4 holds every field below (version 4 added the vehicle's speed in
the prompt, ``ego_speed`` and its wording ``speed_prompt``; version 3 the trajectory format
and, for the compact format, its bins and token ids); version 3 files read without the speed,
version 2 files as the text format,
and version 1 files (mode, num_waypoints, decimals, dt only, written before the contract
existed) still read, their missing fields unset. Unknown fields of a newer version are
ignored, so fields added later never break an older reader, and fields missing from an older
file never break a newer one.
"""
from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Dict, Iterable, Optional, Tuple, Union

from offroad_vla_planner.compact import CompactBins, check_trajectory_format
from offroad_vla_planner.prompting import SPEED_PROMPT, check_mode, speed_sentence
from offroad_vla_planner.trajectory import DEFAULT_DECIMALS, DEFAULT_DT, DEFAULT_NUM_WAYPOINTS

FORMAT_FILE = 'answer_format.json'
SCHEMA_VERSION = 4
TARGETS = ('poses', 'local_path')

# What a planner uses when neither the caller nor a contract says otherwise (the paper's
# authors' settings: 8 waypoints, 2 decimals, 65,536-pixel images).
DEFAULTS: Dict[str, object] = {
    'mode': 'reason', 'num_waypoints': DEFAULT_NUM_WAYPOINTS, 'dt': DEFAULT_DT,
    'decimals': DEFAULT_DECIMALS, 'target': 'poses', 'image_max_pixels': 65536,
    'image_min_pixels': None, 'trajectory_format': 'text', 'ego_speed': False,
}
# The settings a caller may give and the contract fixes.
SETTINGS = tuple(DEFAULTS)

PathLike = Union[str, os.PathLike]


class ContractMismatch(ValueError):
    """An explicit setting contradicts the adapter's contract (the message names both)."""


@dataclass(frozen=True)
class AnswerFormat:
    """The contract. A field left None is unknown (e.g. a caption-pretrained base model has an
    image budget but no trajectory format)."""

    mode: Optional[str] = None
    num_waypoints: Optional[int] = None
    decimals: Optional[int] = None
    dt: Optional[float] = None
    target: Optional[str] = None
    image_max_pixels: Optional[int] = None
    image_min_pixels: Optional[int] = None
    system_prompt: Optional[str] = None
    user_prompt: Optional[str] = None
    trajectory_format: Optional[str] = None
    # The compact format only: the bins (from the training records) and the ids of their
    # tokens in the trained tokenizer (written by the trainer, checked by the planner).
    compact_bins: Optional[CompactBins] = None
    compact_token_ids: Optional[Tuple[int, ...]] = None
    # Whether the prompt holds the vehicle's speed at the image time, and its wording (the
    # template of ``prompting.speed_sentence``).
    ego_speed: Optional[bool] = None
    speed_prompt: Optional[str] = None
    schema_version: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        if self.mode is not None:
            check_mode(self.mode)
        if self.num_waypoints is not None and self.num_waypoints < 1:
            raise ValueError(f'num_waypoints must be >= 1, got {self.num_waypoints}')
        if self.decimals is not None and not 0 <= self.decimals <= 6:
            raise ValueError(f'decimals must be in 0..6, got {self.decimals}')
        if self.dt is not None and not self.dt > 0:
            raise ValueError(f'dt must be > 0, got {self.dt}')
        if self.target is not None and self.target not in TARGETS:
            raise ValueError(f'target must be one of {TARGETS}, got {self.target!r}')
        if self.trajectory_format is not None:
            check_trajectory_format(self.trajectory_format)
        if self.trajectory_format == 'compact' and self.compact_bins is None:
            raise ValueError('the compact trajectory format needs its bins (compact_bins)')
        if (self.compact_token_ids is not None and self.compact_bins is not None
                and len(self.compact_token_ids) != 3 * self.compact_bins.count):
            raise ValueError(f'{len(self.compact_token_ids)} compact token ids for '
                             f'{self.compact_bins.count} bins per axis (need '
                             f'{3 * self.compact_bins.count})')
        if self.speed_prompt is not None:
            try:
                speed_sentence(1.0, self.speed_prompt)
            except (KeyError, IndexError, ValueError) as exc:
                raise ValueError(f'speed_prompt {self.speed_prompt!r} is not a template with '
                                 f'one {{speed}} field ({exc})') from None
        for name in ('image_max_pixels', 'image_min_pixels'):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f'{name} must be >= 1, got {value}')
        if (self.image_max_pixels is not None and self.image_min_pixels is not None
                and self.image_min_pixels > self.image_max_pixels):
            raise ValueError(f'image_min_pixels {self.image_min_pixels} exceeds '
                             f'image_max_pixels {self.image_max_pixels}')

    @property
    def plans(self) -> bool:
        """Whether this contract fixes a trajectory format (a planner adapter's does)."""
        return self.mode is not None and self.num_waypoints is not None

    def to_dict(self) -> Dict[str, object]:
        data = asdict(self)
        data['compact_bins'] = (None if self.compact_bins is None
                                else self.compact_bins.to_dict())
        if self.compact_token_ids is not None:
            data['compact_token_ids'] = list(self.compact_token_ids)
        return data

    def merged(self, fallback: Optional['AnswerFormat']) -> 'AnswerFormat':
        """This contract with its unknown fields taken from ``fallback`` (e.g. the base
        model's image budget under an adapter contract of schema 1)."""
        if fallback is None:
            return self
        return replace(self, **{f.name: getattr(fallback, f.name) for f in fields(self)
                                if getattr(self, f.name) is None
                                and getattr(fallback, f.name) is not None})


_CASTS = {'mode': str, 'num_waypoints': int, 'decimals': int, 'dt': float, 'target': str,
          'image_max_pixels': int, 'image_min_pixels': int, 'system_prompt': str,
          'user_prompt': str, 'trajectory_format': str, 'compact_bins': CompactBins.from_dict,
          'compact_token_ids': lambda ids: tuple(int(i) for i in ids), 'ego_speed': bool,
          'speed_prompt': str}


def contract_path(folder: Optional[PathLike]) -> Optional[Path]:
    """Where the contract of ``folder`` is (or would be); None for no folder."""
    return Path(folder) / FORMAT_FILE if folder else None


def read_format(folder: Optional[PathLike]) -> Optional[AnswerFormat]:
    """The contract saved in ``folder``, or None when there is none (e.g. a Hub id).

    Raises:
        ValueError: the file exists but is not a valid contract (names the file).
    """
    path = contract_path(folder)
    if path is None or not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        if not isinstance(data, dict):
            raise TypeError('not a JSON object')
        version = int(data.get('schema_version', 1))
        if version > SCHEMA_VERSION:
            warnings.warn(f'{path} has schema_version {version}, newer than this planner '
                          f'reads ({SCHEMA_VERSION}); only the fields it knows are used',
                          stacklevel=2)
        values = {name: (None if data.get(name) is None else cast(data[name]))
                  for name, cast in _CASTS.items()}
        return AnswerFormat(**values, schema_version=version)
    except (OSError, ValueError, TypeError) as exc:
        raise ValueError(f'{path} is not a valid answer format: {exc}') from None


def write_format(folder: PathLike, fmt: AnswerFormat) -> Path:
    """Write ``answer_format.json`` into ``folder`` atomically; returns its path."""
    path = Path(folder) / FORMAT_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f'.{FORMAT_FILE}.{os.getpid()}.tmp')
    tmp.write_text(json.dumps(replace(fmt, schema_version=SCHEMA_VERSION).to_dict(),
                              indent=1) + '\n')
    os.replace(tmp, path)
    return path


def _prompt_texts(record: dict) -> Tuple[Optional[str], Optional[str]]:
    """(system text, user instruction text) of a record's prompt messages."""
    system = user = None
    for message in record.get('prompt') or ():
        content = message.get('content')
        parts = [content] if isinstance(content, str) else [
            c.get('text') for c in content or () if isinstance(c, dict) and c.get('text')]
        text = '\n'.join(p for p in parts if p)
        if message.get('role') == 'system':
            system = text
        elif message.get('role') == 'user':
            user = text  # the last user turn is the query
    return system, user


def format_from_records(records: Iterable[dict]) -> Optional[AnswerFormat]:
    """The trajectory format and prompt of planner training records (``meta`` of build_sft /
    build_orpo output); the image fields stay unset (they are the trainer's settings).

    Returns None when the records carry no planner meta (e.g. generic caption records).

    Raises:
        ValueError: records disagree on the format or the prompt (names the first
            disagreeing record).
    """
    found: Optional[AnswerFormat] = None
    for i, record in enumerate(records):
        meta = record.get('meta') or {}
        waypoints = meta.get('waypoints')
        if meta.get('task', 'plan') != 'plan' or not waypoints or 'decimals' not in meta:
            continue
        target = meta.get('target') or 'poses'
        system, user = _prompt_texts(record)
        speed_prompt = None
        if meta.get('speed') is not None:
            speed_prompt = meta.get('speed_prompt') or SPEED_PROMPT
            said = '\n' + speed_sentence(meta['speed'], speed_prompt)
            if user is None or not user.endswith(said):
                raise ValueError(f'record {i}: meta speed {meta["speed"]} but its prompt does '
                                 f'not end with {said.strip()!r}')
            user = user[:-len(said)]
        bins = meta.get('compact_bins')
        fmt = AnswerFormat(mode=meta.get('mode', 'reason'), num_waypoints=len(waypoints),
                           decimals=int(meta['decimals']),
                           dt=float(meta.get('dt') or DEFAULT_DT), target=target,
                           system_prompt=system, user_prompt=user,
                           trajectory_format=meta.get('trajectory_format', 'text'),
                           compact_bins=None if bins is None else CompactBins.from_dict(bins),
                           ego_speed=speed_prompt is not None, speed_prompt=speed_prompt)
        if found is None:
            found = fmt
        elif fmt != found:
            raise ValueError(f'training records disagree on the answer format: record {i} has '
                             f'{fmt}, earlier ones {found}')
    return found


def _same(a, b) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    return a == b


def resolve(contract: Optional[AnswerFormat], given: Dict[str, object],
            source: str = FORMAT_FILE, allow_mismatch: bool = False
            ) -> Dict[str, object]:
    """Every setting of ``SETTINGS``: the caller's value where given (not None), else the
    contract's, else ``DEFAULTS``.

    Raises:
        ContractMismatch: a given value differs from the contract's (unless
            ``allow_mismatch``, which warns instead); the message names both values.
    """
    unknown = set(given) - set(SETTINGS)
    if unknown:
        raise ValueError(f'unknown contract settings: {sorted(unknown)}')
    settings: Dict[str, object] = {}
    for name in SETTINGS:
        value = given.get(name)
        trained = getattr(contract, name) if contract is not None else None
        if value is None:
            settings[name] = trained if trained is not None else DEFAULTS[name]
            continue
        if trained is not None and not _same(value, trained):
            message = (f'{name}={value!r} was asked for, but the model was trained with '
                       f'{name}={trained!r} ({source}); leave {name} unset to use the trained '
                       'value')
            if not allow_mismatch:
                raise ContractMismatch(message + ' (or allow the mismatch explicitly)')
            warnings.warn('CONTRACT MISMATCH, plans will suffer: ' + message, stacklevel=2)
        settings[name] = value
    return settings


def find_contract(adapter: Optional[PathLike], model: Optional[PathLike]
                  ) -> Tuple[Optional[AnswerFormat], str]:
    """(contract, where it came from) for a planner of ``model`` + optional ``adapter``.

    The adapter's contract wins; fields it lacks (schema 1) come from the model's (a demo base
    writes its image budget). ``where`` is the file path(s), or 'none'. An adapter without a
    contract is warned about loudly: the planner then falls back to ``DEFAULTS``.
    """
    from_adapter = read_format(adapter)
    if adapter and from_adapter is None:
        warnings.warn(f'NO TRAIN/SERVE CONTRACT: {contract_path(adapter)} does not exist, so '
                      f'the planner uses its defaults ({DEFAULTS}); if the adapter was trained '
                      'otherwise its plans will be wrong. Retrain with this version, or give '
                      'every setting explicitly.', stacklevel=2)
    from_model = read_format(model) if isinstance(model, (str, os.PathLike)) else None
    if from_adapter is not None:
        where = str(contract_path(adapter))
        if from_model is not None:
            merged = from_adapter.merged(from_model)
            if merged != from_adapter:
                where += f' (+ {contract_path(model)})'
            return merged, where
        return from_adapter, where
    if from_model is not None:
        return from_model, str(contract_path(model))
    return None, 'none'
