"""The one anchor index <-> metre mapping (`AnchorGrid.waypoints` / `nearest`) and its torch
twin (`anchors_torch`): the same numbers on both grids, the same errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, RELEASE_ANCHOR_GRID, AnchorGrid
from gsdrive_msgs_py.core.anchors_torch import (
    anchor_tensors,
    anchor_waypoints,
    check_anchor_indices,
    nearest_anchors,
)


@pytest.mark.parametrize(
    'grid', [DEFAULT_ANCHOR_GRID, RELEASE_ANCHOR_GRID], ids=['default', 'release']
)
def test_torch_twin_matches_numpy(grid: AnchorGrid) -> None:
    rng = np.random.default_rng(0)
    wp = np.stack(
        [
            rng.uniform(grid.x_min_m - 2, grid.x_max_m + 2, 500),
            rng.uniform(grid.y_min_m - 2, grid.y_max_m + 2, 500),
        ],
        axis=1,
    )
    ix, iy = grid.nearest(wp[:, 0], wp[:, 1])
    ax, ay = anchor_tensors(grid)
    idx = nearest_anchors(ax, ay, torch.as_tensor(wp))
    assert idx.dtype == torch.int64
    np.testing.assert_array_equal(idx.numpy(), np.stack([ix, iy], axis=1))
    # Outside the box: the edge anchors.
    assert {int(ix.min()), int(ix.max())} == {0, grid.num_x - 1}
    back = grid.waypoints(idx.numpy())
    np.testing.assert_array_equal(anchor_waypoints(ax, ay, idx).numpy(), back)
    # Mapping an anchor's own waypoint gives its indices back, on every anchor pair.
    every = np.stack(
        np.meshgrid(np.arange(grid.num_x), np.arange(grid.num_y), indexing='ij'), axis=-1
    ).reshape(-1, 2)
    np.testing.assert_array_equal(
        nearest_anchors(ax, ay, anchor_waypoints(ax, ay, torch.as_tensor(every))).numpy(), every
    )
    # Leading dims are kept.
    assert nearest_anchors(ax, ay, torch.zeros(3, 4, 2)).shape == (3, 4, 2)
    assert grid.waypoint(1, 2) == (float(grid.anchors_x[1]), float(grid.anchors_y[2]))


def test_index_checks_name_the_grid() -> None:
    g = DEFAULT_ANCHOR_GRID
    for bad in ([[g.num_x, 0]], [[0, -1]], [[0, g.num_y]]):
        with pytest.raises(ValueError, match='outside the 121x61 grid'):
            g.waypoints(np.array(bad))
        with pytest.raises(ValueError, match='outside the 121x61 grid'):
            check_anchor_indices(torch.tensor(bad), g)
    with pytest.raises(ValueError, match='must be integers'):
        check_anchor_indices(torch.tensor([[1.0, 2.0]]), g)
    with pytest.raises(ValueError, match='outside'):
        g.waypoints(np.array([[1.0, 2.0]]))  # float indices are not anchor indices
    with pytest.raises(ValueError, match='outside'):
        g.waypoint(-1, 0)
    assert check_anchor_indices(torch.tensor([[3, 4]], dtype=torch.int32), g).dtype == torch.int64
    with pytest.raises(ValueError, match='NaN'):
        g.nearest(np.array([np.nan]), np.array([0.0]))
