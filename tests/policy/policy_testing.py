"""Shared builders for the policy tests (tiny batches, explicit generators)."""

from __future__ import annotations

import torch

from gsdrive_policy.core.observation import synthetic_observation

# A random but well-formed observation batch for a config (the core's seeded builder).
random_observation = synthetic_observation


def straight_trajectories(batch: int, speed_mps: float = 5.0) -> torch.Tensor:
    """[B, 6, 2] straight trajectories at a constant speed."""
    t = 0.5 * torch.arange(1, 7, dtype=torch.float32)
    traj = torch.stack([speed_mps * t, torch.zeros(6)], dim=-1)
    return traj.expand(batch, -1, -1).clone()
