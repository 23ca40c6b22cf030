"""The action grid in the simulator: anchor indices (x, y) <-> ego-frame waypoints on the
config's `AnchorGrid` (the policy's action space), as tensors: thin wrappers of the one
mapping (`AnchorGrid.waypoints` / `nearest` and their torch twins in
`gsdrive_msgs_py.core.anchors_torch`) on the world's anchors."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from gsdrive_msgs_py.core import AnchorGrid
from gsdrive_msgs_py.core.anchors_torch import (
    anchor_tensors,
    anchor_waypoints,
    check_anchor_indices,
    nearest_anchors,
)
from gsdrive_sim.core.world import DTYPE, World


def nearest_action(
    world: World,
    waypoint_xy: Tensor,  # [N, 2] ego frame [m]
) -> Tensor:  # [N, 2] int64 anchor indices (x, y)
    """The anchor pair nearest to waypoints on each axis (the edge anchor for a waypoint
    outside the grid's box), as `AnchorGrid.nearest`: what a probe executes for a target,
    and `waypoint_from_action`'s inverse on anchors."""
    return nearest_anchors(world.anchors_x, world.anchors_y, waypoint_xy)


def anchor_waypoint(
    world: World,
    index_xy: Tensor,  # [N, 2] int64 anchor indices (x, y), in the grid
) -> Tensor:  # [N, 2] ego frame [m]
    """The waypoints of in-grid anchor indices, on the world's device (no checks: the
    probe's hot path)."""
    return anchor_waypoints(world.anchors_x, world.anchors_y, index_xy)


def waypoint_from_action(
    grid: AnchorGrid,
    index_xy: Tensor | np.ndarray,  # [B, 2] int
    device: torch.device,
) -> Tensor:  # [B, 2] ego frame [m]
    """Anchor indices (x, y) -> waypoints on `grid`.

    Raises:
        ValueError: An index outside the grid, or not an integer.
    """
    idx = check_anchor_indices(torch.as_tensor(np.asarray(index_xy)).reshape(-1, 2), grid)
    ax, ay = anchor_tensors(grid, DTYPE)
    return anchor_waypoints(ax, ay, idx).to(device)
