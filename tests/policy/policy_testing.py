"""Shared builders for the policy tests (tiny batches, explicit generators)."""

from __future__ import annotations

import torch

from gsdrive_msgs_py.core import nuscenes_rig
from gsdrive_policy.core.agents import DETECTION_DIM
from gsdrive_policy.core.config import PolicyConfig
from gsdrive_policy.core.observation import Observation


def random_observation(cfg: PolicyConfig, batch: int, num_agents: int,
                       generator: torch.Generator) -> Observation:
    """A random but well-formed observation batch for `cfg`."""
    g = generator
    im = K = T = None
    if cfg.use_images:
        rig = nuscenes_rig(cfg.image_width, cfg.image_height)
        im = torch.rand(batch, cfg.num_cameras, 3, cfg.image_height, cfg.image_width,
                        generator=g)
        K = torch.tensor(rig.K, dtype=torch.float32).expand(batch, -1, -1, -1).clone()
        T = torch.tensor(rig.T_ego_camera, dtype=torch.float32).expand(batch, -1, -1, -1).clone()
    det = torch.randn(batch, num_agents, DETECTION_DIM, generator=g) * 10.0
    mask = torch.ones(batch, num_agents, dtype=torch.bool)
    ego = torch.stack([torch.rand(batch, generator=g) * 10.0,
                       torch.randn(batch, generator=g) * 0.1], dim=1)
    steps = torch.arange(cfg.fusion.route_points, dtype=torch.float32) * 4.0
    route = torch.stack([steps.expand(batch, -1),
                         torch.randn(batch, 1, generator=g) * steps * 0.05], dim=-1)
    return Observation(im, K, T, det, mask, ego, route)


def straight_trajectories(batch: int, speed_mps: float = 5.0) -> torch.Tensor:
    """[B, 6, 2] straight trajectories at a constant speed."""
    t = 0.5 * torch.arange(1, 7, dtype=torch.float32)
    traj = torch.stack([speed_mps * t, torch.zeros(6)], dim=-1)
    return traj.expand(batch, -1, -1).clone()
