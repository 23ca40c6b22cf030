"""Collisions: SAT against the brute-force polygon twin, and off-road footprints."""

from __future__ import annotations

import numpy as np
import torch

from gsdrive_sim.core.collision import (
    RasterMap,
    box_corners_torch,
    boxes_overlap,
    boxes_overlap_reference,
)
from gsdrive_sim.core.road_map import box_corners


def _random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack(
        [
            rng.uniform(-4, 4, n),
            rng.uniform(-4, 4, n),
            rng.uniform(0.5, 6, n),
            rng.uniform(0.3, 3, n),
            rng.uniform(-np.pi, np.pi, n),
        ],
        axis=1,
    )


def test_sat_matches_polygon_intersection() -> None:
    rng = np.random.default_rng(0)
    a, b = _random_boxes(rng, 800), _random_boxes(rng, 800)
    fast = boxes_overlap(torch.as_tensor(a), torch.as_tensor(b)).numpy()
    slow = np.array([boxes_overlap_reference(x, y) for x, y in zip(a, b, strict=True)])
    assert (fast == slow).all()
    assert 0.1 < fast.mean() < 0.9  # both outcomes exercised


def test_sat_broadcasts_and_handles_contact_cases() -> None:
    ego = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.0]], dtype=torch.float64)
    others = torch.tensor(
        [
            [3.9, 0.0, 4.0, 2.0, 0.0],  # overlapping tail
            [4.1, 0.0, 4.0, 2.0, 0.0],  # 0.1 m gap
            [0.0, 0.0, 1.0, 1.0, 0.7],  # contained
            [2.9, 1.9, 2.0, 2.0, np.pi / 4],
        ],  # corner to corner, apart
        dtype=torch.float64,
    )
    got = boxes_overlap(ego[:, None], others[None])[0].tolist()
    assert got == [True, False, True, False]


def test_corners_match_the_numpy_helper() -> None:
    rng = np.random.default_rng(1)
    b = _random_boxes(rng, 10)
    ref = box_corners(b[:, :2], b[:, 2], b[:, 3], b[:, 4])
    np.testing.assert_allclose(box_corners_torch(torch.as_tensor(b)).numpy(), ref, atol=1e-12)


def test_off_road_when_a_corner_leaves_the_raster_area() -> None:
    grid = np.zeros((100, 200), dtype=bool)  # 20 m x 10 m at 0.1 m, origin (0, 0)
    grid[20:80, :] = True  # drivable y in [2, 8)
    raster = RasterMap(grid, (0.0, 0.0), 0.1, 'cpu')
    boxes = torch.tensor(
        [
            [10.0, 5.0, 4.0, 2.0, 0.0],  # inside
            [10.0, 2.5, 4.0, 2.0, 0.0],  # right side below y = 2
            [10.0, 5.0, 7.0, 2.0, np.pi / 2],  # turned across the band
            [19.5, 5.0, 4.0, 2.0, 0.0],
        ],  # front past the raster edge
        dtype=torch.float64,
    )
    assert raster.off_road(boxes).tolist() == [False, True, True, True]
