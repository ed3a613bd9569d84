"""Loading the VLM, its processor and LoRA adapters the same way for tests, training and the node.

Everything goes through ``from_pretrained`` with safetensors only and ``trust_remote_code`` off,
so the tiny test model (``offroad_vla_training.tiny_model``) takes exactly the path that
``Qwen/Qwen3-VL-2B-Instruct`` takes.

Without torchvision the stock ``Qwen3VLProcessor`` cannot be built (it insists on a video
processor) and ``AutoProcessor`` silently falls back to the bare tokenizer. So this module
defines :class:`Qwen3VLImageOnlyProcessor`, the Qwen3-VL processor minus video, on top of the
PIL image processor, and registers it for ``AutoProcessor``. Importing this module is enough
for ``AutoProcessor.from_pretrained`` to resolve folders saved with it.

``render_prompt`` is the one way to turn chat messages into model text; the trainers and the
planner both use it, so training and inference see the same tokens.
"""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Optional, Sequence, Union

from transformers import AutoProcessor, Qwen3VLConfig
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil
from transformers.models.qwen3_vl.processing_qwen3_vl import Qwen3VLProcessor

# The one resize rule lives with the pixel conversion (training, planner and node share it).

HOW_TO_PROVIDE = (
    'Pass a local folder written by save_pretrained (a test model comes from '
    '`python -m offroad_vla_training.tiny_model --out DIR`), or a Hugging Face id such as '
    'Qwen/Qwen3-VL-2B-Instruct that is already in the local Hugging Face cache (downloads are '
    'off when HF_HUB_OFFLINE=1; fetch it once with `hf download <id>` where a network is '
    'allowed, or copy the folder and pass its path).'
)

# The Qwen3-VL chat layout: ChatML turns, an image item becomes the vision placeholder that the
# processor expands to one <|image_pad|> per merged patch. Written here (not taken from the
# text-only Qwen3 tokenizer, whose template knows nothing about images).
QWEN3_VL_CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{{- '<|im_start|>' + message['role'] + '\\n' -}}"
    "{%- if message['content'] is string -%}"
    "{{- message['content'] -}}"
    "{%- else -%}"
    "{%- for item in message['content'] -%}"
    "{%- if item['type'] == 'image' or 'image' in item or 'image_url' in item -%}"
    "{{- '<|vision_start|><|image_pad|><|vision_end|>' -}}"
    "{%- elif item['type'] == 'video' or 'video' in item -%}"
    "{{- '<|vision_start|><|video_pad|><|vision_end|>' -}}"
    "{%- elif 'text' in item -%}"
    "{{- item['text'] -}}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{%- endif -%}"
    "{{- '<|im_end|>\\n' -}}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}"
    "{{- '<|im_start|>assistant\\n' -}}"
    "{%- endif -%}"
)


class ModelNotFoundError(FileNotFoundError):
    """A model, processor or adapter folder / id that cannot be found; says how to provide it."""


class Qwen3VLImageOnlyProcessor(Qwen3VLProcessor):
    """The Qwen3-VL processor for images and text only (no video processor, no torchvision).

    Token expansion, ``mm_token_type_ids`` and chat templating are inherited unchanged from
    ``Qwen3VLProcessor``; only the video sub-processor is dropped from the signature, which is
    what ``ProcessorMixin`` reads to decide which sub-processors to load and save.
    """

    def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
        super().__init__(image_processor=image_processor, tokenizer=tokenizer,
                         video_processor=None, chat_template=chat_template, **kwargs)


AutoProcessor.register(Qwen3VLConfig, Qwen3VLImageOnlyProcessor, exist_ok=True)

PathLike = Union[str, os.PathLike]


def torchvision_available() -> bool:
    """Whether torchvision can be imported (then the stock processors work)."""
    return importlib.util.find_spec('torchvision') is not None


def _looks_local(name: str) -> bool:
    # Hub ids are "name" or "org/name"; anything else that is not there is a missing folder.
    return (Path(name).expanduser().exists() or os.path.isabs(name)
            or name.startswith(('.', '~')) or name.count('/') > 1 or '\\' in name)


def resolve_model_path(name_or_path: PathLike, what: str = 'model') -> str:
    """Return a local folder or hub id for ``from_pretrained``, or raise ModelNotFoundError.

    A name that looks like a path (absolute, relative with ./ or ~, or existing) must be a folder
    with a ``config.json`` (model) or the files named by ``what``; a bare ``org/name`` is passed
    on as a hub id and checked when loaded.
    """
    if not isinstance(name_or_path, (str, os.PathLike)) or not str(name_or_path).strip():
        raise ModelNotFoundError(f'{what} must be a folder or a Hugging Face id, got '
                                 f'{name_or_path!r}. {HOW_TO_PROVIDE}')
    name = os.fspath(name_or_path)
    if not _looks_local(name):
        return name
    path = Path(name).expanduser()
    if not path.is_dir():
        raise ModelNotFoundError(f'{what} {name!r} not found: {path} is not a folder. '
                                 f'{HOW_TO_PROVIDE}')
    return str(path)


def _hub_error(what: str, name: str, exc: Exception) -> ModelNotFoundError:
    return ModelNotFoundError(f'cannot load {what} {name!r}: {exc.__class__.__name__}: '
                              f'{str(exc).splitlines()[0] if str(exc) else ""}. '
                              f'{HOW_TO_PROVIDE}')


def load_processor(name_or_path: PathLike, min_pixels: Optional[int] = None,
                   max_pixels: Optional[int] = None):
    """The processor of a Qwen3-VL model folder or id: image-only when torchvision is absent.

    ``min_pixels`` / ``max_pixels`` override the image processor's pixel budget (the processor
    resizes every image into that range, keeping the aspect ratio, in multiples of
    ``patch_size * merge_size``).
    """
    name = resolve_model_path(name_or_path, 'processor')
    try:
        if torchvision_available():
            processor = AutoProcessor.from_pretrained(name, trust_remote_code=False)
            if not hasattr(processor, 'image_processor'):
                raise TypeError(f'{name!r} has no image processor')
        else:
            image_processor = Qwen2VLImageProcessorPil.from_pretrained(name)
            processor = Qwen3VLImageOnlyProcessor.from_pretrained(
                name, image_processor=image_processor, trust_remote_code=False)
    except (OSError, ValueError) as exc:
        raise _hub_error('processor', name, exc) from exc
    if not processor.chat_template:
        # Hub folders always ship one; a bare tokenizer folder may not.
        processor.chat_template = QWEN3_VL_CHAT_TEMPLATE
    size = dict(processor.image_processor.size)
    if max_pixels is not None:
        size['longest_edge'] = int(max_pixels)
        # A lower budget than the checkpoint's minimum wins (Qwen3-VL ships a high minimum).
        size['shortest_edge'] = min(size.get('shortest_edge', 0), int(max_pixels))
    if min_pixels is not None:
        size['shortest_edge'] = int(min_pixels)
    if size.get('shortest_edge', 0) > size.get('longest_edge', float('inf')):
        raise ValueError(f'min_pixels {size["shortest_edge"]} exceeds max_pixels '
                         f'{size["longest_edge"]}')
    processor.image_processor.size = size
    return processor


def render_prompt(processor, messages: Sequence[dict], add_generation_prompt: bool = True
                  ) -> str:
    """Chat messages -> the model's input text (image placeholders not yet expanded).

    The planner renders ``prompt_messages(...)`` with the generation prompt; trainers render
    prompt + completion messages with ``add_generation_prompt=False``, and the rendered prompt
    is a prefix of that text.
    """
    return processor.apply_chat_template(list(messages), tokenize=False,
                                         add_generation_prompt=add_generation_prompt)


def resolve_device(device: str = 'auto') -> str:
    """'auto' -> 'cuda' when a GPU is usable, else 'cpu'; anything else is returned as is."""
    import torch

    if device in (None, 'auto'):
        return 'cuda' if torch.cuda.is_available() else 'cpu'
    return str(device)


def resolve_dtype(dtype='auto', device: str = 'cpu'):
    """'auto' -> bfloat16 on GPUs that support it (else float16), float32 on CPU.

    Also accepts a torch dtype or its name ('bfloat16', 'float16', 'float32').
    """
    import torch

    if isinstance(dtype, torch.dtype):
        return dtype
    if dtype in (None, 'auto'):
        if str(device).startswith('cuda'):
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.float32
    names = {'bfloat16': torch.bfloat16, 'bf16': torch.bfloat16, 'float16': torch.float16,
             'fp16': torch.float16, 'half': torch.float16, 'float32': torch.float32,
             'fp32': torch.float32, 'float': torch.float32}
    if dtype not in names:
        raise ValueError(f'dtype must be "auto", a torch dtype or one of {sorted(names)}, '
                         f'got {dtype!r}')
    return names[dtype]


def check_adapter(adapter: PathLike) -> str:
    """Return the adapter folder, or raise ModelNotFoundError saying what is missing."""
    name = os.fspath(adapter)
    path = Path(name).expanduser()
    if not path.is_dir():
        raise ModelNotFoundError(
            f'LoRA adapter {name!r} not found: {path} is not a folder. Pass the output folder '
            f'of `python -m offroad_vla_training.sft` / `.orpo` (it holds adapter_config.json '
            f'and adapter_model.safetensors), or leave the adapter unset to run the base model.')
    if not (path / 'adapter_config.json').is_file():
        raise ModelNotFoundError(
            f'LoRA adapter {name!r} has no adapter_config.json: {path} is not a peft adapter '
            f'folder (a trainer output_dir holds it at the top level or in checkpoint-*/).')
    return str(path)


def load_model(name_or_path: PathLike, dtype='auto', device: str = 'auto',
               adapter: Optional[PathLike] = None, merge: bool = False,
               embedding_rows: Optional[int] = None):
    """Load an image-text-to-text model (safetensors only, no remote code), in eval mode.

    Args:
        name_or_path: a local save_pretrained folder or a Hugging Face id in the local cache.
        dtype: 'auto' (bf16/fp16 on GPU, fp32 on CPU), a torch dtype or its name.
        device: 'auto', 'cpu', 'cuda', 'cuda:1', ...
        adapter: optional peft LoRA adapter folder applied on top.
        merge: fold the adapter into the base weights (faster inference, no peft wrapper).
        embedding_rows: grow the token embedding to at least this many rows before the
            adapter is applied (an adapter trained with added compact tokens).

    Raises:
        ModelNotFoundError: the model or adapter cannot be found (the message says how to
            provide it).
    """
    from transformers import AutoModelForImageTextToText

    name = resolve_model_path(name_or_path, 'model')
    adapter_path = check_adapter(adapter) if adapter is not None else None
    device = resolve_device(device)
    torch_dtype = resolve_dtype(dtype, device)
    try:
        model = AutoModelForImageTextToText.from_pretrained(
            name, dtype=torch_dtype, use_safetensors=True, trust_remote_code=False)
    except (OSError, ValueError) as exc:
        raise _hub_error('model', name, exc) from exc
    if embedding_rows is not None:
        fit_embedding_rows(model, embedding_rows)
    if adapter_path is not None:
        from peft import PeftModel

        model = PeftModel.from_pretrained(model, adapter_path, is_trainable=False)
        if merge:
            model = model.merge_and_unload()
    model.to(device)
    model.eval()
    return model


def add_compact_tokens(tokenizer, bins) -> tuple:
    """Give ``tokenizer`` the compact format's tokens (``compact.CompactBins.token_texts``) as
    ordinary added tokens, adding those it lacks in order; returns their ids (x bins, then y,
    then z). Added tokens are matched before the byte-level pre-tokenizer, so a token's text
    always becomes that one token and never merges with a neighbour.

    Raises:
        ValueError: a token's text does not tokenize to exactly its own id.
    """
    from tokenizers import AddedToken

    texts = bins.token_texts()
    vocab = tokenizer.get_vocab()
    missing = [t for t in texts if t not in vocab]
    if missing:
        tokenizer.add_tokens([AddedToken(t, single_word=False, lstrip=False, rstrip=False,
                                         normalized=False, special=False) for t in missing])
    ids = tuple(int(i) for i in tokenizer.convert_tokens_to_ids(texts))
    probe = tokenizer(''.join(texts[:3]) + texts[-1], add_special_tokens=False)['input_ids']
    if list(probe) != [ids[0], ids[1], ids[2], ids[-1]]:
        raise ValueError(f'the compact tokens do not tokenize as single tokens: {probe}')
    return ids


def fit_embedding_rows(model, rows: int) -> None:
    """Grow the (tied) token embedding of ``model`` to at least ``rows`` rows (for added
    compact tokens; the new rows' values do not matter: the adapter's trainable tokens replace
    them). A real Qwen3-VL has 267 unused rows, so up to 89 bins per axis need no growth."""
    if model.get_input_embeddings().num_embeddings < rows:
        model.resize_token_embeddings(rows, mean_resizing=False)
