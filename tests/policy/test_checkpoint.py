"""Checkpoints: round trip with weights_only, and clear errors for every bad file."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from gsdrive_msgs_py.core import AnchorGrid, AnchorGridMismatch, nuscenes_rig
from gsdrive_policy.core.checkpoint import (
    config_from_dict,
    config_to_dict,
    load_checkpoint,
    save_checkpoint,
)
from gsdrive_policy.core.config import PolicyConfig, get_config
from gsdrive_policy.core.policy import GSDrivePolicy


@pytest.fixture(scope='module')
def policy() -> GSDrivePolicy:
    with torch.random.fork_rng():  # seeded weights without touching the global RNG
        torch.manual_seed(0)
        return GSDrivePolicy(get_config('image_free'))


def test_config_round_trip() -> None:
    for name in ('small', 'paper', 'image_free'):
        cfg = get_config(name)
        assert config_from_dict(PolicyConfig, config_to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match='no fields'):
        config_from_dict(PolicyConfig, {'name': 'x', 'bogus': 1})


def test_round_trip_is_exact(policy: GSDrivePolicy, tmp_path: Path) -> None:
    path = tmp_path / 'ckpt.pt'
    rig = nuscenes_rig(112, 64)
    save_checkpoint(path, policy, step=42, rig=rig, metadata={'seed': 3})
    loaded = load_checkpoint(path)
    assert loaded.step == 42 and loaded.metadata == {'seed': 3} and loaded.rig == rig
    assert loaded.config == policy.cfg and not loaded.policy.training
    for (k, a), (k2, b) in zip(
        policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True
    ):
        assert k == k2 and torch.equal(a, b)


def test_bad_checkpoints(policy: GSDrivePolicy, tmp_path: Path) -> None:
    path = tmp_path / 'ckpt.pt'
    save_checkpoint(path, policy, step=1)
    data = path.read_bytes()
    (tmp_path / 'cut.pt').write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match='cut.pt: not a readable checkpoint'):
        load_checkpoint(tmp_path / 'cut.pt')
    torch.save({'hello': 1}, tmp_path / 'other.pt')
    with pytest.raises(ValueError, match='not a GSDrive policy checkpoint'):
        load_checkpoint(tmp_path / 'other.pt')
    with pytest.raises(AnchorGridMismatch, match='ckpt.pt'):
        load_checkpoint(path, expected_grid=AnchorGrid(num_x=11))
    raw = torch.load(path, weights_only=True)
    raw['state_dict'].pop(next(iter(raw['state_dict'])))
    torch.save(raw, tmp_path / 'short.pt')
    with pytest.raises(ValueError, match='weights do not fit'):
        load_checkpoint(tmp_path / 'short.pt')
    raw = torch.load(path, weights_only=True)
    raw['config']['image_width'] = 3
    torch.save(raw, tmp_path / 'badcfg.pt')
    with pytest.raises(ValueError, match='config does not build'):
        load_checkpoint(tmp_path / 'badcfg.pt')
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / 'none.pt')
