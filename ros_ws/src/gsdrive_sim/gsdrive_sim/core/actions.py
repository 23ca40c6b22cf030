"""The action grid in the simulator: anchor indices (x, y) <-> ego-frame waypoints on the
config's `AnchorGrid` (the policy's action space), as tensors."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from gsdrive_msgs_py.core import AnchorGrid
from gsdrive_sim.core.world import DTYPE, World


def nearest_action(world: World,
                   waypoint_xy: Tensor,  # [N, 2] ego frame [m]
                   ) -> Tensor:  # [N, 2] int64 anchor indices (x, y)
    """The anchor pair nearest to waypoints on each axis (the edge anchor for a waypoint
    outside the grid's box), as `AnchorGrid.nearest`: what a probe executes for a target,
    and `waypoint_from_action`'s inverse on anchors."""
    ix = (waypoint_xy[:, 0:1] - world.anchors_x).abs().argmin(1)
    iy = (waypoint_xy[:, 1:2] - world.anchors_y).abs().argmin(1)
    return torch.stack([ix, iy], dim=1)


def anchor_waypoint(world: World,
                    index_xy: Tensor,  # [N, 2] int64 anchor indices (x, y), in the grid
                    ) -> Tensor:  # [N, 2] ego frame [m]
    """The waypoints of in-grid anchor indices, on the world's device (no checks: the
    probe's hot path)."""
    return torch.stack([world.anchors_x[index_xy[:, 0]], world.anchors_y[index_xy[:, 1]]],
                       dim=1)


def waypoint_from_action(grid: AnchorGrid,
                         index_xy: Tensor | np.ndarray,  # [B, 2] int
                         device: torch.device) -> Tensor:  # [B, 2] ego frame [m]
    """Anchor indices (x, y) -> waypoints on `grid`.

    Raises:
        ValueError: An index outside the grid.
    """
    idx = torch.as_tensor(np.asarray(index_xy), dtype=torch.long).reshape(-1, 2)
    if (idx[:, 0].min() < 0 or idx[:, 0].max() >= grid.num_x or idx[:, 1].min() < 0
            or idx[:, 1].max() >= grid.num_y):
        raise ValueError(f'anchor indices {idx.tolist()} outside the {grid.num_x}x'
                         f'{grid.num_y} grid')
    ax = torch.as_tensor(grid.anchors_x, dtype=DTYPE)
    ay = torch.as_tensor(grid.anchors_y, dtype=DTYPE)
    return torch.stack([ax[idx[:, 0]], ay[idx[:, 1]]], dim=1).to(device)
