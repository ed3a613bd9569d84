"""The answer format a model was trained on, saved beside its adapter (no torch, no ROS).

A planner must ask for exactly the trajectory its adapter learnt (same waypoint count, interval,
decimals and mode): the prompt text states them and the constrained grammar enforces them, so a
mismatch silently ruins plans. The trainers write ``answer_format.json`` into their output
folder from the training records; ``VlaPlanner`` reads it to fill the settings it was not given.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, Optional, Union

from offroad_vla_planner.prompting import check_mode
from offroad_vla_planner.trajectory import DEFAULT_DECIMALS, DEFAULT_DT, DEFAULT_NUM_WAYPOINTS

FORMAT_FILE = 'answer_format.json'


@dataclass(frozen=True)
class AnswerFormat:
    mode: str = 'reason'
    num_waypoints: int = DEFAULT_NUM_WAYPOINTS
    decimals: int = DEFAULT_DECIMALS
    dt: float = DEFAULT_DT

    def __post_init__(self) -> None:
        check_mode(self.mode)
        if self.num_waypoints < 1:
            raise ValueError(f'num_waypoints must be >= 1, got {self.num_waypoints}')
        if not 0 <= self.decimals <= 6:
            raise ValueError(f'decimals must be in 0..6, got {self.decimals}')
        if not self.dt > 0:
            raise ValueError(f'dt must be > 0, got {self.dt}')


def read_format(folder: Optional[Union[str, os.PathLike]]) -> Optional[AnswerFormat]:
    """The format saved in ``folder``, or None when there is none (e.g. a Hub id).

    Raises:
        ValueError: the file exists but is not a valid format (names the file).
    """
    if not folder:
        return None
    path = Path(folder) / FORMAT_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        return AnswerFormat(mode=str(data['mode']), num_waypoints=int(data['num_waypoints']),
                            decimals=int(data['decimals']), dt=float(data['dt']))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f'{path} is not a valid answer format: {exc}') from None


def write_format(folder: Union[str, os.PathLike], fmt: AnswerFormat) -> Path:
    """Write ``answer_format.json`` into ``folder`` atomically; returns its path."""
    path = Path(folder) / FORMAT_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f'.{FORMAT_FILE}.{os.getpid()}.tmp')
    tmp.write_text(json.dumps(asdict(fmt), indent=1) + '\n')
    os.replace(tmp, path)
    return path


def format_from_records(records: Iterable[dict]) -> Optional[AnswerFormat]:
    """The format of planner training records (``meta`` of build_sft / build_orpo output).

    Returns None when the records carry no planner meta (e.g. generic caption records).

    Raises:
        ValueError: records disagree on the format (names the first disagreeing record).
    """
    found: Optional[AnswerFormat] = None
    for i, record in enumerate(records):
        meta = record.get('meta') or {}
        waypoints = meta.get('waypoints')
        if meta.get('task', 'plan') != 'plan' or not waypoints or 'decimals' not in meta:
            continue
        fmt = AnswerFormat(mode=meta.get('mode', 'reason'), num_waypoints=len(waypoints),
                           decimals=int(meta['decimals']),
                           dt=float(meta.get('dt') or DEFAULT_DT))
        if found is None:
            found = fmt
        elif fmt != found:
            raise ValueError(f'training records disagree on the answer format: record {i} has '
                             f'{fmt}, earlier ones {found}')
    return found
