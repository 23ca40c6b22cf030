"""The torch twin of `AnchorGrid`'s index <-> metre mapping, for the hot paths: the sim's
step and probe (`gsdrive_sim.core.actions`, traced by the compiled probe, so no checks or
Python branching on values), the policy's greedy or sampled action, the RL back end.

The anchors are `AnchorGrid.anchors_x` / `anchors_y` as tensors (`anchor_tensors`), held by
whoever maps (the sim's `World`, the policy's logits module); `anchor_waypoints` and
`nearest_anchors` give the same numbers as `AnchorGrid.waypoints` and `AnchorGrid.nearest`
(tests/msgs/test_anchors_torch.py). Kept apart so that the contract's numpy users never
import torch.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gsdrive_msgs_py.core.anchors import AnchorGrid


def anchor_tensors(
    grid: AnchorGrid, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
) -> tuple[Tensor, Tensor]:
    """The grid's anchors ([num_x], [num_y], metres) as tensors."""
    return (
        torch.as_tensor(grid.anchors_x, dtype=dtype, device=device),
        torch.as_tensor(grid.anchors_y, dtype=dtype, device=device),
    )


def anchor_waypoints(
    anchors_x: Tensor,  # [num_x]
    anchors_y: Tensor,  # [num_y]
    index_xy: Tensor,  # [..., 2] int64 anchor indices (x, y), on the grid
) -> Tensor:  # [..., 2] ego-frame waypoints [m]
    """The waypoints that in-grid anchor index pairs name (unchecked: see
    `check_anchor_indices`)."""
    return torch.stack([anchors_x[index_xy[..., 0]], anchors_y[index_xy[..., 1]]], dim=-1)


def nearest_anchors(
    anchors_x: Tensor,  # [num_x]
    anchors_y: Tensor,  # [num_y]
    waypoint_xy: Tensor,  # [..., 2] ego frame [m]
) -> Tensor:  # [..., 2] int64 anchor indices (x, y)
    """The anchor pair nearest to waypoints on each axis (the edge anchor outside the box)."""
    ix = (waypoint_xy[..., 0:1] - anchors_x).abs().argmin(-1)
    iy = (waypoint_xy[..., 1:2] - anchors_y).abs().argmin(-1)
    return torch.stack([ix, iy], dim=-1)


def check_anchor_indices(index_xy: Tensor, grid: AnchorGrid) -> Tensor:
    """`index_xy` ([..., 2]) as int64 on its device; ValueError unless every pair is on
    `grid` (the message `AnchorGrid.check_index_array` gives)."""
    idx = torch.as_tensor(index_xy)
    if idx.is_floating_point() or idx.is_complex() or idx.dtype == torch.bool:
        raise ValueError(f'anchor indices must be integers, got {idx.dtype}')
    grid.check_index_array(idx.detach().cpu().numpy())
    return idx.long()
