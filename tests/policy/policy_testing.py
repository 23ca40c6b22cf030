"""Shared builders for the policy tests (tiny batches, explicit generators)."""

from __future__ import annotations

import torch

from gsdrive_policy.core.config import PolicyConfig
from gsdrive_policy.core.observation import Observation, synthetic_observation


def random_observation(cfg: PolicyConfig, batch: int, num_agents: int,
                       generator: torch.Generator) -> Observation:
    """A random but well-formed observation batch for `cfg`."""
    return synthetic_observation(cfg, batch, num_agents, generator)


def straight_trajectories(batch: int, speed_mps: float = 5.0) -> torch.Tensor:
    """[B, 6, 2] straight trajectories at a constant speed."""
    t = 0.5 * torch.arange(1, 7, dtype=torch.float32)
    traj = torch.stack([speed_mps * t, torch.zeros(6)], dim=-1)
    return traj.expand(batch, -1, -1).clone()
