"""The policies that ship with gsdrive_policy (the DAgger default, the IL camera policy and
the RL one): installed, intact, and float16 storage that infers what the float32 network
did."""

from __future__ import annotations

import dataclasses
import hashlib
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import ROOT
from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID
from gsdrive_policy.core.checkpoint import load_checkpoint, save_checkpoint
from gsdrive_policy.core.config import FlowConfig, FusionConfig, LogitsConfig, get_config
from gsdrive_policy.core.policy import GSDrivePolicy
from training.export_policy import reference_outputs

MODELS = ROOT / 'ros_ws/src/gsdrive_policy/models'
SOURCE = MODELS / 'dagger_image_free_map.pt'  # the default
IL_SOURCE = MODELS / 'il_small.pt'


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_default_policy_is_installed_and_intact() -> None:
    from gsdrive_policy.ros.share import default_checkpoint

    path = default_checkpoint()
    assert path.is_file(), path
    assert path.stat().st_size <= 16e6
    recorded = (SOURCE.parent / (SOURCE.name + '.sha256')).read_text().split()[0]
    assert _sha256(path) == recorded == _sha256(SOURCE)
    ck = load_checkpoint(path)
    assert ck.config.name == 'image_free_map' and ck.config.grid == DEFAULT_ANCHOR_GRID
    assert ck.config.fusion.use_static_detections and ck.config.fusion.use_road_edges
    assert ck.optimizer is None and path.stat().st_size <= 16e6
    assert (ck.config.flow.ode_steps, ck.config.flow.cfg_scale) == (2, 1.0)
    meta = ck.metadata
    assert meta['weights_dtype'] == 'float16' and meta['source_metadata']['iteration'] >= 1


def test_the_il_camera_policy_ships_beside_it() -> None:
    from gsdrive_policy.ros.share import default_checkpoint

    path = default_checkpoint().with_name(IL_SOURCE.name)
    recorded = (MODELS / (IL_SOURCE.name + '.sha256')).read_text().split()[0]
    assert _sha256(path) == recorded == _sha256(IL_SOURCE)
    ck = load_checkpoint(path)
    assert ck.config.name == 'small' and ck.rig is not None and ck.optimizer is None
    assert (ck.config.flow.ode_steps, ck.config.flow.cfg_scale) == (2, 1.0)  # chosen on val
    assert ck.metadata['weights_dtype'] == 'float16'
    assert ck.metadata['train_args']['seed'] == '0'


def test_the_gsdrive_rl_policy_ships_beside_it() -> None:
    """`make demo` drives the GSDrive (PPO + probing) checkpoint beside the IL default: it
    is installed, intact, a PPO run from the default IL policy, and infers as exported."""
    from gsdrive_policy.ros.share import default_checkpoint

    source = MODELS / 'gsdrive_small.pt'
    path = default_checkpoint().with_name(source.name)
    assert path.is_file() and path.stat().st_size <= 16e6, path
    recorded = (source.parent / (source.name + '.sha256')).read_text().split()[0]
    assert _sha256(path) == recorded == _sha256(source)
    ck = load_checkpoint(path)
    assert ck.config.name == 'small' and ck.optimizer is None and ck.step == 200
    train = ck.metadata['train_args']
    assert train['init'] == 'ros_ws/src/gsdrive_policy/models/il_small.pt'
    assert "'probe': True" in train['rl'] and "'w_probe': 0.5" in train['reward']
    ref, got = ck.metadata['reference_outputs'], reference_outputs(ck.policy)
    diff = {k: float(np.abs(np.asarray(ref[k]) - np.asarray(got[k])).max()) for k in ref}
    assert diff['logits_x'] <= 0.01 and diff['logits_y'] <= 0.01, diff
    assert diff['waypoint'] <= DEFAULT_ANCHOR_GRID.spacing_x_m + 1e-6, diff


@pytest.mark.parametrize('source', [SOURCE, IL_SOURCE], ids=lambda p: p.stem)
def test_float16_weights_infer_like_the_float32_network(source: Path) -> None:
    ck = load_checkpoint(source)
    assert all(p.dtype == torch.float32 for p in ck.policy.parameters())
    ref = ck.metadata['reference_outputs']
    got = reference_outputs(ck.policy)
    # Stated tolerance: 2 cm on trajectory points, 0.01 on logits and mode weights, the
    # greedy waypoint within one anchor. Measured at export: 3 mm, 1.1e-3, 1.2e-4, equal.
    diff = {k: float(np.abs(np.asarray(ref[k]) - np.asarray(got[k])).max()) for k in ref}
    assert diff['trajectories'] <= 0.02, diff
    assert diff['logits_x'] <= 0.01 and diff['logits_y'] <= 0.01, diff
    assert diff['mode_probs'] <= 0.01, diff
    assert diff['waypoint'] <= DEFAULT_ANCHOR_GRID.spacing_x_m + 1e-6, diff


def test_float16_storage_round_trip(tmp_path: Path) -> None:
    cfg = dataclasses.replace(
        get_config('image_free'),
        name='tiny',
        fusion=FusionConfig(d_model=32, num_heads=4, num_layers=1, num_queries=2),
        flow=FlowConfig(num_modes=4, d_model=32, num_layers=1),
        logits=LogitsConfig(hidden=32),
    )
    policy = GSDrivePolicy(cfg, seed=0).eval()
    full, half = tmp_path / 'full.pt', tmp_path / 'half.pt'
    save_checkpoint(full, policy, 1)
    save_checkpoint(half, policy, 1, weights_dtype=torch.float16)
    assert half.stat().st_size < 0.7 * full.stat().st_size
    raw = torch.load(half, weights_only=True)['state_dict']
    names = {n for n, _ in policy.named_parameters()}
    assert all(raw[n].dtype == torch.float16 for n in names)
    assert raw['centers'].dtype == torch.float32  # buffers are kept as they are
    a = reference_outputs(load_checkpoint(full).policy)
    b = reference_outputs(load_checkpoint(half).policy)
    assert np.abs(np.asarray(a['trajectories']) - np.asarray(b['trajectories'])).max() < 0.02


def test_a_file_that_is_not_a_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    bogus = tmp_path / 'notes.pt'
    bogus.write_bytes(pickle.dumps({'hello': object.__name__}) + b'garbage')
    with pytest.raises(ValueError, match='not a readable checkpoint'):
        load_checkpoint(bogus)
    text = tmp_path / 'readme.pt'
    text.write_text('just text\n')
    with pytest.raises(ValueError, match='not a readable checkpoint'):
        load_checkpoint(text)
