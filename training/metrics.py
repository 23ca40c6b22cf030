"""Open-loop trajectory metrics and the two baselines they are compared against."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from gsdrive_msgs_py.core import TRAJECTORY_SPEC, TrajectorySpec


def displacement(pred: Tensor, gt: Tensor) -> Tensor:  # [B, M, T, 2], [B, T, 2] -> [B, M, T]
    """Euclidean error of every mode at every point [m]."""
    return (pred - gt.unsqueeze(1)).norm(dim=-1)


def open_loop_metrics(
    pred: Tensor,  # [B, M, T, 2]
    mode_probs: Tensor,  # [B, M]
    gt: Tensor,  # [B, T, 2]
) -> dict[str, float]:
    """minADE / minFDE over modes and ADE / FDE of the top-scored mode (means over B) [m]."""
    if (
        pred.ndim != 4
        or gt.shape != (pred.shape[0], *pred.shape[2:])
        or mode_probs.shape != pred.shape[:2]
    ):
        raise ValueError(
            f'shapes do not fit: pred {list(pred.shape)}, mode_probs '
            f'{list(mode_probs.shape)}, gt {list(gt.shape)}'
        )
    d = displacement(pred, gt)  # [B, M, T]
    ade, fde = d.mean(-1), d[..., -1]  # [B, M]
    top = mode_probs.argmax(-1, keepdim=True)  # [B, 1]
    return {
        'min_ade_m': float(ade.min(-1).values.mean()),
        'min_fde_m': float(fde.min(-1).values.mean()),
        'top_ade_m': float(ade.gather(1, top).mean()),
        'top_fde_m': float(fde.gather(1, top).mean()),
        'samples': int(pred.shape[0]),
    }


def constant_velocity(
    speed_mps: Tensor,  # [B]
    spec: TrajectorySpec = TRAJECTORY_SPEC,
) -> Tensor:  # [B, 1, T, 2]
    """The ego keeps its speed and heading: points (v t, 0) in the ego frame."""
    t = torch.as_tensor(spec.times_s(), dtype=speed_mps.dtype, device=speed_mps.device)
    x = speed_mps[:, None] * t  # [B, T]
    return torch.stack([x, torch.zeros_like(x)], dim=-1).unsqueeze(1)


class MLPRegressor(nn.Module):
    """Single-mode baseline: an MLP from the image-free inputs to the trajectory.

    Inputs are the ego state (speed, yaw rate), the route ahead in the ego frame and the
    nearest detections (padded rows), flattened.
    """

    def __init__(
        self, in_features: int, spec: TrajectorySpec = TRAJECTORY_SPEC, hidden: int = 256
    ) -> None:
        super().__init__()
        self.spec = spec
        self.net = nn.Sequential(
            nn.Linear(in_features, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, spec.num_points * 2),
        )

    def forward(self, features: Tensor) -> Tensor:  # [B, F] -> [B, 1, T, 2]
        return self.net(features).view(-1, 1, self.spec.num_points, 2)


def mlp_features(
    ego: Tensor,  # [B, 2]
    route: Tensor,  # [B, P, 2]
    detections: Tensor,  # [B, N, D]
    mask: Tensor,  # [B, N]
    max_agents: int = 8,
) -> Tensor:  # [B, F]
    """Flattened image-free inputs of the MLP baseline (fixed width)."""
    b, n, d = detections.shape
    dets = torch.zeros(b, max_agents, d, dtype=ego.dtype, device=ego.device)
    keep = min(n, max_agents)
    dets[:, :keep] = (detections[:, :keep] * mask[:, :keep, None]).to(ego.dtype)
    return torch.cat([ego, route.flatten(1), dets.flatten(1)], dim=1)
