"""Shared test setup.

DDS safety first (DESIGN.md section 8): before anything can import rclpy, discovery is limited
to localhost, the domain is random per run and Fast DDS uses shared memory only. Child
processes inherit these through ``os.environ`` (use the ``ros_env`` fixture for their env).
"""
import os
import random
from pathlib import Path

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(1, 100)))
os.environ.setdefault('FASTDDS_BUILTIN_TRANSPORTS', 'SHM?max_msg_size=4MB&sockets_size=16MB')
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
os.environ.setdefault('HF_HUB_OFFLINE', '1')
os.environ.setdefault('TRANSFORMERS_OFFLINE', '1')
os.environ.setdefault('TOKENIZERS_PARALLELISM', 'false')

REPO_ROOT = Path(__file__).resolve().parents[1]
REAL_DATA = REPO_ROOT / 'test' / 'data' / 'orad3d_real'


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    # Kept on the test item so fixtures can tell, at teardown, that the test failed.
    report = yield
    setattr(item, f'report_{report.when}', report)
    return report


@pytest.fixture(scope='session')
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope='session')
def real_data_dir() -> Path:
    """Real ORAD-3D samples copied into test/data (provenance in its README)."""
    if not REAL_DATA.is_dir():
        pytest.fail(f'real ORAD-3D samples not found at {REAL_DATA}')
    return REAL_DATA


@pytest.fixture
def ros_env() -> dict:
    """Environment for child processes that start rclpy (loopback-only DDS, same domain)."""
    env = dict(os.environ)
    env['PYTHONUNBUFFERED'] = '1'
    return env


@pytest.fixture(scope='session')
def tiny_model_dir(tmp_path_factory) -> Path:
    """A tiny random Qwen3-VL with the real Qwen3 tokenizer, saved with save_pretrained."""
    from offroad_vla_training.training.tiny_model import build_tiny_model

    out = tmp_path_factory.mktemp('tiny_qwen3vl')
    build_tiny_model(out, seed=0)
    return out


@pytest.fixture(scope='session')
def tiny_byte_model_dir(tmp_path_factory) -> Path:
    """A tiny random Qwen3-VL with the byte-level vocabulary, for tests that train many steps.

    With 270 tokens a step costs ~0.1 s on CPU instead of seconds for the 151k-row LM head.
    Weights start at std 0.1: at the usual 0.02, tied random embeddings bound the logits so
    tightly that LoRA alone cannot fit anything (a real checkpoint has no such bound).
    """
    from offroad_vla_training.training.tiny_model import build_tiny_model

    out = tmp_path_factory.mktemp('tiny_qwen3vl_byte')
    build_tiny_model(out, seed=0, tokenizer='byte', initializer_range=0.1)
    return out


@pytest.fixture(scope='session')
def synthetic_root(tmp_path_factory) -> Path:
    """A small synthetic world in the ORAD-3D layout (all splits); MCAP bags in ../bags."""
    from offroad_vla_training.data.synthetic import generate_world

    out = tmp_path_factory.mktemp('synthetic_world') / 'ORAD-3D'
    generate_world(out, scenes=2, frames=70, seed=0, width=256, height=144,
                   bags_dir=out.parent / 'bags')
    return out
