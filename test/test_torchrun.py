"""Both trainers under ``torchrun --nproc_per_node 2`` (gloo on CPU, loopback only)."""
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from training_records import write_records

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def records(tmp_path_factory):
    return write_records(tmp_path_factory.mktemp('torchrun_records'))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


def torchrun(module, model_dir, train_file, out):
    env = dict(os.environ, MASTER_ADDR='127.0.0.1', GLOO_SOCKET_IFNAME='lo',
               OMP_NUM_THREADS='1', HF_HUB_OFFLINE='1', PYTHONUNBUFFERED='1')
    env['PYTHONPATH'] = os.pathsep.join(p for p in (str(REPO), env.get('PYTHONPATH')) if p)
    cmd = [sys.executable, '-m', 'torch.distributed.run', '--nproc_per_node', '2',
           '--master_addr', '127.0.0.1', '--master_port', '{port}', '-m', module,
           '--model_name_or_path', str(model_dir), '--train_file', str(train_file),
           '--output_dir', str(out), '--max_steps', '2', '--save_steps', '2',
           '--per_device_train_batch_size', '2', '--gradient_accumulation_steps', '1',
           '--logging_steps', '1', '--learning_rate', '1e-3', '--device', 'cpu',
           '--gradient_checkpointing', 'false']
    for attempt in range(2):
        port = str(_free_port())
        proc = subprocess.run([port if c == '{port}' else c for c in cmd], cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=300)
        # The free port can be taken by another process before torchrun binds it: retry once.
        if proc.returncode == 0 or 'Address already in use' not in proc.stderr:
            break
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def check_one_adapter(out: Path, kind: str):
    adapters = sorted(p.relative_to(out) for p in out.rglob('adapter_model.safetensors'))
    # One final adapter, plus the one inside the checkpoint, written by rank 0 only.
    assert adapters == [Path('adapter_model.safetensors'),
                        Path('checkpoint-2') / 'adapter_model.safetensors']
    log = json.loads((out / 'training_log.json').read_text())
    assert log['kind'] == kind and log['world_size'] == 2 and log['global_step'] == 2
    state = json.loads((out / 'checkpoint-2' / 'trainer_state.json').read_text())
    assert state['global_step'] == 2
    # Each rank saved its own RNG state for an exact resume.
    assert sorted(p.name for p in (out / 'checkpoint-2').glob('rng_state_*.pth')) == [
        'rng_state_0.pth', 'rng_state_1.pth']


@pytest.mark.slow
def test_two_process_sft_saves_one_adapter(tiny_byte_model_dir, records, tmp_path):
    out = tmp_path / 'sft'
    torchrun('offroad_vla_training.sft', tiny_byte_model_dir, records['sft'], out)
    check_one_adapter(out, 'sft')


@pytest.mark.slow
def test_two_process_orpo_saves_one_adapter(tiny_byte_model_dir, records, tmp_path):
    out = tmp_path / 'orpo'
    torchrun('offroad_vla_training.orpo', tiny_byte_model_dir, records['orpo'], out)
    check_one_adapter(out, 'orpo')
    log = json.loads((out / 'training_log.json').read_text())
    assert all('log_odds_margin' in h for h in log['log_history'] if 'loss' in h)
