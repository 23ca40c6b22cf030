"""The `tiny` configs (issue 23): the paper's structure, narrow, and candidates sharing work."""

from __future__ import annotations

import pytest
import torch

from gsdrive_policy.core.config import CONFIGS, get_config
from gsdrive_policy.core.observation import synthetic_observation
from gsdrive_policy.core.policy import GSDrivePolicy

TINY = ('tiny', 'tiny_state', 'tiny_map', 'tiny_state_map')


@pytest.mark.parametrize('name', TINY)
def test_tiny_keeps_the_structure(name: str) -> None:
    cfg = get_config(name)
    small = get_config('small')
    assert name in CONFIGS and cfg.name == name
    assert cfg.use_images == (not name.startswith('tiny_state'))
    m = name.endswith('_map')
    assert cfg.fusion.use_static_detections == m and cfg.fusion.use_road_edges == m
    assert cfg.fusion.d_model < small.fusion.d_model
    assert cfg.flow.num_modes < small.flow.num_modes and cfg.flow.solver == 'euler'
    assert cfg.logits.action_head == 'residual' and cfg.flow.cond_dropout > 0
    policy = GSDrivePolicy(cfg, seed=0).eval()
    assert (policy.backbone is None) == (not cfg.use_images)
    obs = synthetic_observation(cfg, 2, 3, torch.Generator().manual_seed(0))
    out = policy.act(obs, cfg_scale=2.0)  # CFG through both branches
    assert out.trajectories.shape == (2, cfg.flow.num_modes, 6, 2)
    assert out.logits_x.shape == (2, cfg.grid.num_x)
    assert policy.num_parameters() < GSDrivePolicy(small).num_parameters() / 3


@pytest.mark.parametrize('name', ['tiny_state', 'image_free'])
def test_shared_first_euler_step_equals_separate_runs(name: str) -> None:
    cfg = get_config(name)
    policy = GSDrivePolicy(cfg, seed=0).eval()
    torch.nn.init.normal_(policy.flow.out.weight, std=0.05)
    obs = synthetic_observation(cfg, 3, 4, torch.Generator().manual_seed(0))
    with torch.no_grad():
        fused = policy.encode(obs)
        scales = torch.rand(3, 5, generator=torch.Generator().manual_seed(2)) * 2.0
        got = policy._candidate_trajectories(fused, scales, cfg.flow.ode_steps, None)
        ref = policy.sample_trajectories(
            fused.repeat_interleave(5, 0), scales.flatten(), cfg.flow.ode_steps
        ).view(3, 5, *got.shape[2:])
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)


def test_sample_candidates_rejects_bad_settings() -> None:
    cfg = get_config('tiny_state')
    policy = GSDrivePolicy(cfg, seed=0).eval()
    obs = synthetic_observation(cfg, 1, 2, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match='mode_rule'):
        policy.sample_candidates(obs, 2, torch.Generator(), mode_rule='best')
    with pytest.raises(ValueError, match='start_noise_m'):
        policy.sample_candidates(obs, 2, torch.Generator(), start_noise_m=-1.0)
