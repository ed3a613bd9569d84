"""Optional refinement through an OpenAI-compatible chat endpoint, and refiner settings.

The paper refined its captions with a commercial VLM that saw the image together with XY and
elevation plots of the ground truth. :class:`LlmRefiner` does the same against any
OpenAI-compatible ``/chat/completions`` endpoint (a local vLLM / llama.cpp server, or a hosted
one): it sends the image and the two rendered plots as base64 data URLs, plus the offline
refiner's Stage 1/2 facts as a draft, and keeps the answer only if it is usable (non-empty,
no digits, no trajectory marker); otherwise, and on any HTTP error, the offline text is used
and counted. The offline refiner stays the default; nothing here runs unless configured.

Settings come from ``config/refine.yaml`` (``--refine-config``), then the environment:
``OFFROAD_REFINE_URL``, ``OFFROAD_REFINE_MODEL``, ``OFFROAD_REFINE_API_KEY`` (the key is read
from the environment variable named by ``llm.api_key_env``, never stored in the file).
"""
from __future__ import annotations

import base64
import io
import json
import os
import re
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from offroad_vla_training.data.frames import Frame
from offroad_vla_training.language.motion import MotionPool, RefineConfig
from offroad_vla_training.language.refine import OfflineRefiner

BACKENDS = ('offline', 'llm')
ENV_URL = 'OFFROAD_REFINE_URL'
ENV_MODEL = 'OFFROAD_REFINE_MODEL'
ENV_KEY = 'OFFROAD_REFINE_API_KEY'
_LOOPBACK = ('127.0.0.1', 'localhost', '::1')

INSTRUCTION = (
    'You rewrite the description of an off-road driving frame so that it states how the '
    'vehicle must drive. You see the front camera image, a top view of the future path '
    '(x to the right, y forward) and its elevation profile. Write two to four sentences: the '
    'turning direction and how strong it is compared with typical drives, obstacles to keep '
    'clear of and on which side, whether the ground goes uphill, downhill or stays flat '
    'and where that changes, and whether to slow down, keep the speed or speed up. Mention '
    'the surface if it matters. Use no numbers, no units and no coordinates. A draft from '
    'measured geometry follows; keep its facts (direction, side, slope, speed) and improve '
    'the wording with what the image shows.'
)


@dataclass
class LlmSettings:
    url: Optional[str] = None
    model: Optional[str] = None
    api_key_env: str = ENV_KEY
    timeout_s: float = 60.0
    max_tokens: int = 300
    temperature: float = 0.0
    send_image: bool = True
    send_plots: bool = True


@dataclass
class RefineSettings:
    """Everything ``config/refine.yaml`` can hold."""

    backend: str = 'offline'
    offline: RefineConfig = field(default_factory=RefineConfig)
    llm: LlmSettings = field(default_factory=LlmSettings)
    use_occupancy: bool = True
    use_caption: bool = True


def _dataclass_from(cls, data: dict, where: str):
    if data is None:
        return cls()
    if not isinstance(data, dict):
        raise ValueError(f'{where} must be a mapping, got {type(data).__name__}')
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f'{where}: unknown keys {unknown}; allowed: {sorted(names)}')
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    return cls(**values)


def load_settings(path=None, env: Optional[Dict[str, str]] = None) -> RefineSettings:
    """Settings from a YAML file (optional) with environment overrides for the LLM endpoint.

    Raises:
        ValueError: for unknown keys or values (named), or a backend not in ``BACKENDS``.
    """
    env = os.environ if env is None else env
    data: dict = {}
    if path is not None:
        import yaml

        with open(path, 'r', encoding='utf-8') as handle:
            data = yaml.safe_load(handle) or {}
        if not isinstance(data, dict):
            raise ValueError(f'{path}: expected a mapping at the top level')
    allowed = {f.name for f in fields(RefineSettings)}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ValueError(f'refine config: unknown keys {unknown}; allowed: {sorted(allowed)}')
    settings = RefineSettings(
        backend=data.get('backend', 'offline'),
        offline=_dataclass_from(RefineConfig, data.get('offline'), 'refine config offline'),
        llm=_dataclass_from(LlmSettings, data.get('llm'), 'refine config llm'),
        use_occupancy=bool(data.get('use_occupancy', True)),
        use_caption=bool(data.get('use_caption', True)))
    if env.get(ENV_URL):
        settings.llm.url = env[ENV_URL]
    if env.get(ENV_MODEL):
        settings.llm.model = env[ENV_MODEL]
    if settings.backend not in BACKENDS:
        raise ValueError(f'refine config backend must be one of {BACKENDS}, '
                         f'got {settings.backend!r}')
    return settings


def make_refiner(settings: RefineSettings, pool: Optional[MotionPool] = None,
                 backend: Optional[str] = None, env: Optional[Dict[str, str]] = None):
    """The configured refiner (``backend`` overrides the settings' choice).

    Raises:
        ValueError: for the llm backend without a URL or model.
    """
    backend = backend or settings.backend
    offline = OfflineRefiner(settings.offline, pool=pool, use_occupancy=settings.use_occupancy,
                             use_caption=settings.use_caption)
    if backend == 'offline':
        return offline
    if backend != 'llm':
        raise ValueError(f'backend must be one of {BACKENDS}, got {backend!r}')
    env = os.environ if env is None else env
    if not settings.llm.url or not settings.llm.model:
        raise ValueError(f'the llm refiner needs a URL and a model: set llm.url / llm.model in '
                         f'the refine config or {ENV_URL} / {ENV_MODEL}')
    return LlmRefiner(settings.llm, offline, api_key=env.get(settings.llm.api_key_env))


# ---------------------------------------------------------------------------------------------
# Plots


def render_plots(waypoints) -> Dict[str, bytes]:
    """PNG bytes of the XY path (top view) and the elevation profile over XY arc length."""
    import matplotlib

    matplotlib.use('Agg', force=False)
    from matplotlib.figure import Figure

    p = np.vstack([np.zeros((1, 3)), np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p[:, :2], axis=0).T))])
    out = {}
    for name in ('xy', 'elevation'):
        fig = Figure(figsize=(3.2, 3.2), dpi=80)
        ax = fig.add_subplot(1, 1, 1)
        if name == 'xy':
            ax.plot(p[:, 0], p[:, 1], '-o', ms=3)
            reach = max(float(np.abs(p[:, :2]).max()), 1.0)
            ax.set_xlim(-reach, reach)
            ax.set_ylim(-0.05 * reach, 1.05 * reach)
            ax.set_aspect('equal')
            ax.set_xlabel('x (right)')
            ax.set_ylabel('y (forward)')
            ax.set_title('future path, top view')
        else:
            ax.plot(s, p[:, 2], '-o', ms=3)
            # A fixed minimum span so flat paths look flat instead of noise blown up.
            mid, half = float(np.mean(p[:, 2])), max(float(np.ptp(p[:, 2])), 2.0) / 2
            ax.set_ylim(mid - half, mid + half)
            ax.set_xlabel('distance along path')
            ax.set_ylabel('z (up)')
            ax.set_title('elevation profile')
        ax.grid(True, alpha=0.3)
        fig.tight_layout()
        buffer = io.BytesIO()
        fig.savefig(buffer, format='png')
        out[name] = buffer.getvalue()
    return out


def _data_url(data: bytes, mime: str = 'image/png') -> str:
    return f'data:{mime};base64,' + base64.b64encode(data).decode('ascii')


def _mime(path: Path) -> str:
    return 'image/jpeg' if path.suffix.lower() in ('.jpg', '.jpeg') else 'image/png'


# ---------------------------------------------------------------------------------------------
# The backend


class LlmRefiner:
    """Refinement by an OpenAI-compatible chat endpoint, with the offline text as fallback."""

    name = 'llm'

    def __init__(self, settings: LlmSettings, offline: OfflineRefiner,
                 api_key: Optional[str] = None):
        self.settings = settings
        self.offline = offline
        self.api_key = api_key
        self.calls = 0
        self.fallbacks = 0
        self.last_error: Optional[str] = None

    @property
    def pool(self) -> Optional[MotionPool]:
        return self.offline.pool

    @pool.setter
    def pool(self, value: Optional[MotionPool]) -> None:
        self.offline.pool = value

    def fit(self, frames) -> 'LlmRefiner':
        self.offline.fit(frames)
        return self

    def endpoint(self) -> str:
        url = self.settings.url.rstrip('/')
        return url if url.endswith('/chat/completions') else url + '/chat/completions'

    def messages(self, frame: Frame, draft: str) -> List[dict]:
        content: List[dict] = [{'type': 'text', 'text': INSTRUCTION}]
        if self.settings.send_image:
            path = Path(frame.image_path)
            content.append({'type': 'image_url',
                            'image_url': {'url': _data_url(path.read_bytes(), _mime(path))}})
        if self.settings.send_plots:
            for png in render_plots(frame.waypoints).values():
                content.append({'type': 'image_url', 'image_url': {'url': _data_url(png)}})
        if frame.caption:
            content.append({'type': 'text', 'text': 'Original caption: ' + frame.caption})
        content.append({'type': 'text', 'text': 'Draft from geometry: ' + draft})
        return [{'role': 'user', 'content': content}]

    def ask(self, messages: List[dict]) -> str:
        body = json.dumps({'model': self.settings.model, 'messages': messages,
                           'max_tokens': self.settings.max_tokens,
                           'temperature': self.settings.temperature}).encode('utf-8')
        headers = {'Content-Type': 'application/json'}
        if self.api_key:
            headers['Authorization'] = f'Bearer {self.api_key}'
        request = urllib.request.Request(self.endpoint(), data=body, headers=headers,
                                         method='POST')
        host = urllib.parse.urlsplit(request.full_url).hostname or ''
        # A local server is reached directly, never through a proxy from the environment.
        handlers = [urllib.request.ProxyHandler({})] if host in _LOOPBACK else []
        opener = urllib.request.build_opener(*handlers)
        with opener.open(request, timeout=self.settings.timeout_s) as response:
            reply = json.loads(response.read().decode('utf-8'))
        try:
            content = reply['choices'][0]['message']['content']
        except (KeyError, IndexError, TypeError):
            raise ValueError(f'unexpected reply layout: {str(reply)[:200]}') from None
        if isinstance(content, list):  # some servers return content parts
            content = ' '.join(part.get('text', '') for part in content if isinstance(part, dict))
        return str(content)

    @staticmethod
    def usable(text: str) -> Optional[str]:
        """The cleaned answer, or None when it breaks the rules (numbers, marker, empty)."""
        text = ' '.join(text.split())
        if not text or len(text) > 1500 or re.search(r'\d', text) or '<trajectory>' in text:
            return None
        return text

    def refine(self, frame: Frame) -> str:
        draft = self.offline.refine(frame)
        self.calls += 1
        try:
            answer = self.usable(self.ask(self.messages(frame, draft)))
        except (urllib.error.URLError, OSError, ValueError, TimeoutError) as exc:
            self.last_error = f'{type(exc).__name__}: {exc}'
            answer = None
        if answer is None:
            self.fallbacks += 1
            return draft
        return answer
