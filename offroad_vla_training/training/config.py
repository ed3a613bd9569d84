"""Training configurations for SFT and ORPO: dataclasses, YAML files and command-line overrides.

A run is described by one frozen dataclass. ``parse_config(SftConfig, argv)`` reads
``--config FILE.yaml`` (optional) and then applies ``--field value`` (or ``--field=value``) for
any field, so every setting of a YAML file can be changed on the command line::

    python -m offroad_vla_training.sft --config config/sft.yaml --max_steps 20 \\
        --output_dir /tmp/run --lora_r 8

Unknown keys, in the file or on the command line, are errors that suggest the closest field
name; values are converted to the field's type and range-checked in ``__post_init__`` with
messages that name the field and the value. No torch import here.
"""
from __future__ import annotations

import dataclasses
import difflib
import os
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Type, TypeVar

TRAIN_MODULES = ('lora', 'full', 'language')
BF16_CHOICES = ('auto', 'true', 'false')
DEVICE_CHOICES = ('auto', 'cpu', 'cuda')
LR_SCHEDULERS = ('linear', 'cosine', 'cosine_with_restarts', 'polynomial', 'constant',
                 'constant_with_warmup', 'inverse_sqrt')
# q, k, v, o of attention and gate, up, down of the MLP: the decoder's linear layers (the
# authors' configs train LoRA on all language-model linear layers).
DEFAULT_LORA_TARGETS = ('q_proj', 'k_proj', 'v_proj', 'o_proj', 'gate_proj', 'up_proj',
                        'down_proj')
_TRUE = ('true', 'yes', 'on', '1')
_FALSE = ('false', 'no', 'off', '0')

C = TypeVar('C', bound='TrainConfig')


def _f(default: Any, help: str, **kw) -> Any:
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda: tuple(default), metadata={'help': help}, **kw)
    return field(default=default, metadata={'help': help}, **kw)


@dataclass(frozen=True)
class TrainConfig:
    """Settings shared by SFT and ORPO. Defaults follow the authors' published configs."""

    # --- model and data ---
    model_name_or_path: str = _f('', 'Hugging Face id or local folder of the base VLM')
    train_file: str = _f('', 'JSON-lines training records (build_sft / build_orpo output)')
    eval_file: str = _f('', 'optional JSON-lines records evaluated every eval_steps')
    output_dir: str = _f('', 'folder for checkpoints, the final adapter/model and the log')
    max_train_samples: int = _f(0, 'use only the first N training records (0 = all)')
    # --- what is trained ---
    train_modules: str = _f('lora', "'lora': LoRA on the decoder's linear layers only; "
                                    "'full': every parameter (tiny from-scratch models); "
                                    "'language': every parameter but the vision tower's")
    lora_r: int = _f(32, 'LoRA rank')
    lora_alpha: int = _f(64, 'LoRA alpha (scale = alpha / r)')
    lora_dropout: float = _f(0.0, 'dropout on the LoRA branch')
    lora_target_modules: Tuple[str, ...] = _f(
        DEFAULT_LORA_TARGETS, 'linear layer names under language_model that get LoRA '
                              '(the vision tower never does)')
    # --- optimisation ---
    learning_rate: float = _f(1e-4, 'peak learning rate')
    lr_scheduler_type: str = _f('cosine', 'learning-rate schedule')
    warmup_ratio: float = _f(0.1, 'fraction of the steps spent warming up, in [0, 1)')
    num_train_epochs: float = _f(10.0, 'epochs (ignored when max_steps > 0)')
    max_steps: int = _f(-1, 'optimizer steps to run; -1 = use num_train_epochs')
    per_device_train_batch_size: int = _f(8, 'records per device per micro-batch')
    gradient_accumulation_steps: int = _f(2, 'micro-batches per optimizer step')
    weight_decay: float = _f(0.0, 'AdamW weight decay')
    max_grad_norm: float = _f(1.0, 'gradient clipping norm (0 = off)')
    bf16: str = _f('auto', "'auto' (bf16 when the GPU supports it), 'true' or 'false'")
    gradient_checkpointing: bool = _f(False, 'recompute activations to save memory')
    seed: int = _f(0, 'random seed (LoRA init, data order)')
    # --- inputs ---
    image_max_pixels: int = _f(65536, 'images with more pixels are resized to this budget '
                                      'before the processor (aspect ratio kept)')
    max_length: int = _f(0, 'truncate completions so a sequence has at most this many tokens '
                            '(0 = no limit; the prompt and image are never cut)')
    # --- checkpoints, logging, devices ---
    logging_steps: int = _f(10, 'log the loss every N optimizer steps')
    save_steps: int = _f(500, 'write a checkpoint every N optimizer steps')
    save_total_limit: int = _f(3, 'keep at most N checkpoints (0 = keep all)')
    eval_steps: int = _f(0, 'evaluate eval_file every N steps (0 = at save_steps)')
    resume_from_checkpoint: str = _f('', "'' = start fresh, 'last' = newest checkpoint in "
                                         "output_dir if there is one, or a checkpoint folder")
    dataloader_num_workers: int = _f(0, 'worker processes that load and encode batches')
    device: str = _f('auto', "'auto' (CUDA when available), 'cpu' or 'cuda'")

    def __post_init__(self) -> None:
        _convert_fields(self)
        self._validate()

    # ----- validation -----
    def _validate(self) -> None:
        _choice(self, 'train_modules', TRAIN_MODULES)
        _choice(self, 'bf16', BF16_CHOICES)
        _choice(self, 'device', DEVICE_CHOICES)
        _choice(self, 'lr_scheduler_type', LR_SCHEDULERS)
        for name in ('lora_r', 'lora_alpha', 'per_device_train_batch_size',
                     'gradient_accumulation_steps', 'logging_steps', 'save_steps'):
            _at_least(self, name, 1)
        for name in ('max_train_samples', 'save_total_limit', 'eval_steps', 'max_length',
                     'dataloader_num_workers'):
            _at_least(self, name, 0)
        if self.max_steps == 0 or self.max_steps < -1:
            raise ValueError(f'max_steps must be -1 (use num_train_epochs) or >= 1, '
                             f'got {self.max_steps}')
        if not self.learning_rate > 0:
            raise ValueError(f'learning_rate must be > 0, got {self.learning_rate}')
        if not 0.0 <= self.warmup_ratio < 1.0:
            raise ValueError(f'warmup_ratio must be in [0, 1), got {self.warmup_ratio}')
        if not 0.0 <= self.lora_dropout < 1.0:
            raise ValueError(f'lora_dropout must be in [0, 1), got {self.lora_dropout}')
        if self.max_steps == -1 and not self.num_train_epochs > 0:
            raise ValueError(f'num_train_epochs must be > 0 when max_steps is -1, '
                             f'got {self.num_train_epochs}')
        for name in ('weight_decay', 'max_grad_norm'):
            if getattr(self, name) < 0:
                raise ValueError(f'{name} must be >= 0, got {getattr(self, name)}')
        # The image processor needs at least one 2x2 block of 16-pixel patches.
        if self.image_max_pixels < 32 * 32:
            raise ValueError(f'image_max_pixels must be >= {32 * 32}, got {self.image_max_pixels}')
        if not self.lora_target_modules:
            raise ValueError('lora_target_modules must name at least one layer')
        for name in self.lora_target_modules:
            if not name.isidentifier():
                raise ValueError(f'lora_target_modules entries must be layer names such as '
                                 f"'q_proj', got {name!r}")

    def check_ready(self) -> None:
        """Raise ValueError if a field a run needs is empty or names a missing file."""
        for name in ('model_name_or_path', 'train_file', 'output_dir'):
            if not getattr(self, name):
                raise ValueError(f'{name} is required: set it in the --config file or pass '
                                 f'--{name} VALUE')
        for name in ('train_file', 'eval_file'):
            path = getattr(self, name)
            if path and not Path(path).is_file():
                raise ValueError(f'{name} {path!r} is not a file')
        resume = self.resume_from_checkpoint
        if resume and resume != 'last' and not Path(resume).is_dir():
            raise ValueError(f"resume_from_checkpoint {resume!r} is not a folder (use 'last' "
                             f'for the newest checkpoint in output_dir)')

    def use_bf16(self, cuda_available: bool, bf16_supported: bool) -> bool:
        """Resolve ``bf16='auto'`` for the device at hand."""
        if self.bf16 == 'auto':
            return cuda_available and bf16_supported and self.device != 'cpu'
        return self.bf16 == 'true'

    def to_dict(self) -> Dict[str, Any]:
        out = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


@dataclass(frozen=True)
class SftConfig(TrainConfig):
    """Supervised fine-tuning on prompt/completion records (``build_sft`` output)."""


@dataclass(frozen=True)
class OrpoConfig(TrainConfig):
    """ORPO on preference pairs (``build_orpo`` output)."""

    orpo_lambda: float = _f(0.1, 'weight of the odds-ratio term added to the chosen NLL')
    init_adapter: str = _f('', 'optional LoRA adapter folder to start from (e.g. the SFT '
                               "output); '' = start from the base model as the authors did")

    def _validate(self) -> None:
        super()._validate()
        if not self.orpo_lambda >= 0:
            raise ValueError(f'orpo_lambda must be >= 0, got {self.orpo_lambda}')
        if self.init_adapter and self.train_modules != 'lora':
            raise ValueError(f"init_adapter needs train_modules='lora', got "
                             f'{self.train_modules!r}')

    def check_ready(self) -> None:
        super().check_ready()
        if self.init_adapter and not Path(self.init_adapter).is_dir():
            raise ValueError(f'init_adapter {self.init_adapter!r} is not a folder')


# ----- type conversion -----

def _field_types(cls: type) -> Dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _convert(name: str, kind: Any, value: Any) -> Any:
    """Convert a YAML or command-line value to the field's type, or raise naming the field."""
    origin = typing.get_origin(kind)
    if origin is typing.Union:
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.lower() in ('none', 'null')):
            return None
        return _convert(name, args[0], value)
    if origin in (tuple, list, Tuple, List):
        if isinstance(value, str):
            value = [v.strip() for v in value.split(',') if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise TypeError(f'{name} must be a list, got {type(value).__name__} {value!r}')
        inner = typing.get_args(kind)[0] if typing.get_args(kind) else str
        return tuple(_convert(name, inner, v) for v in value)
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in _TRUE + _FALSE:
            return value.lower() in _TRUE
        raise TypeError(f'{name} must be true or false, got {value!r}')
    if kind is int:
        if isinstance(value, bool):
            raise TypeError(f'{name} must be an integer, got {value!r}')
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
        raise TypeError(f'{name} must be an integer, got {value!r}')
    if kind is float:
        if isinstance(value, bool):
            raise TypeError(f'{name} must be a number, got {value!r}')
        try:
            return float(value)
        except (TypeError, ValueError):
            raise TypeError(f'{name} must be a number, got {value!r}') from None
    if kind is str:
        if isinstance(value, bool):
            # YAML reads a bare true/false as bool; string choice fields spell them out.
            return 'true' if value else 'false'
        if value is None:
            return ''
        if isinstance(value, (int, float)):
            return str(value)
        if not isinstance(value, str):
            raise TypeError(f'{name} must be a string, got {type(value).__name__} {value!r}')
        return value
    return value


def _convert_fields(cfg: 'TrainConfig') -> None:
    for name, kind in _field_types(type(cfg)).items():
        value = getattr(cfg, name)
        object.__setattr__(cfg, name, _convert(name, kind, value))


def _choice(cfg: 'TrainConfig', name: str, choices: Sequence[str]) -> None:
    value = getattr(cfg, name)
    if value not in choices:
        raise ValueError(f'{name} must be one of {tuple(choices)}, got {value!r}')


def _at_least(cfg: 'TrainConfig', name: str, low: int) -> None:
    value = getattr(cfg, name)
    if value < low:
        raise ValueError(f'{name} must be >= {low}, got {value}')


def field_names(cls: type) -> List[str]:
    return [f.name for f in dataclasses.fields(cls)]


def _unknown_key(cls: type, key: str, where: str) -> ValueError:
    close = difflib.get_close_matches(key, field_names(cls), n=1, cutoff=0.6)
    hint = f"; did you mean '{close[0]}'?" if close else ''
    return ValueError(f'unknown {cls.__name__} field {key!r} in {where}{hint}')


def build_config(cls: Type[C], values: Mapping[str, Any], where: str = 'the settings') -> C:
    """Build ``cls`` from a mapping, rejecting unknown keys with a suggestion."""
    known = set(field_names(cls))
    for key in values:
        if key not in known:
            raise _unknown_key(cls, str(key), where)
    return cls(**dict(values))


def load_yaml(path: str) -> Dict[str, Any]:
    """Read a YAML config file into a dict (an empty file gives {})."""
    import yaml

    if not os.path.isfile(path):
        raise ValueError(f'config file {path!r} does not exist')
    with open(path, encoding='utf-8') as handle:
        data = yaml.safe_load(handle)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f'config file {path!r} must hold a mapping of field: value, '
                         f'got {type(data).__name__}')
    return data


def _usage(cls: type, prog: str) -> str:
    lines = [f'usage: {prog} [--config FILE.yaml] [--FIELD VALUE ...]', '',
             (cls.__doc__ or '').strip(), '', 'fields (default):']
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING \
            else f.default
        if isinstance(default, tuple):
            default = ','.join(default)
        lines.append(f'  --{f.name} ({default!r}): {f.metadata.get("help", "")}')
    return '\n'.join(lines)


def parse_overrides(cls: type, argv: Sequence[str]) -> Tuple[Optional[str], Dict[str, str]]:
    """Split ``argv`` into the ``--config`` path and ``{field: raw value}`` overrides."""
    config_path = None
    overrides: Dict[str, str] = {}
    known = set(field_names(cls))
    items = list(argv)
    i = 0
    while i < len(items):
        arg = items[i]
        if not arg.startswith('--') or len(arg) == 2:
            raise ValueError(f'expected --FIELD VALUE, got {arg!r}')
        key, eq, value = arg[2:].partition('=')
        key = key.replace('-', '_')
        if not eq:
            if i + 1 >= len(items):
                raise ValueError(f'--{key} needs a value')
            value = items[i + 1]
            i += 1
        i += 1
        if key == 'config':
            config_path = value
            continue
        if key not in known:
            raise _unknown_key(cls, key, 'the command line')
        overrides[key] = value
    return config_path, overrides


def parse_config(cls: Type[C], argv: Optional[Sequence[str]] = None,
                 prog: Optional[str] = None) -> C:
    """``--config FILE`` then ``--field value`` overrides -> a validated ``cls`` instance.

    ``--help`` prints every field with its default and exits. Errors (unknown field, bad
    value) raise ValueError/TypeError naming the field; ``main()`` functions turn them into a
    one-line message and exit status 2.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if '-h' in argv or '--help' in argv:
        print(_usage(cls, prog or cls.__name__))
        raise SystemExit(0)
    config_path, overrides = parse_overrides(cls, argv)
    values: Dict[str, Any] = {}
    if config_path:
        values.update(load_yaml(config_path))
        where = f'config file {config_path!r}'
        known = set(field_names(cls))
        for key in values:
            if key not in known:
                raise _unknown_key(cls, str(key), where)
    values.update(overrides)
    return build_config(cls, values)


def replace(cfg: C, **changes: Any) -> C:
    """A copy of ``cfg`` with some fields changed (validated again)."""
    return build_config(type(cfg), {**dataclasses.asdict(cfg), **changes})
