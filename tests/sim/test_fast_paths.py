"""The cheap paths behind the step and scenario generation equal what they replace:
`street_map` vs `build_street`, `sat_overlap` on `box_features` vs `boxes_overlap`, the
padded raster lookup vs a plain bounds test, and the probe in inference mode (returns and
anchors)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _sim_helpers import scenario

from gsdrive_sim.core.collision import RasterMap, box_features, boxes_overlap, sat_overlap
from gsdrive_sim.core.procedural import StreetConfig, asset_size, build_street, street_map
from gsdrive_sim.core.procedural.assets import (
    barrier_asset,
    bin_asset,
    cone_asset,
    vehicle_asset,
)
from gsdrive_sim.core.sim import SimConfig, Simulator


@pytest.mark.parametrize('seed', [3, 10_001])
def test_street_map_equals_the_built_scene(seed: int) -> None:
    config = StreetConfig(
        n_gaussians=5_000, length_m=140.0, parked_car_density=0.6, obstacle_density=0.3
    )
    m = street_map(seed, config)
    scene = build_street(seed, config)
    np.testing.assert_array_equal(m.actor_sizes, scene.actor_sizes().numpy())
    assert m.actor_categories == tuple(a.category for a in scene.actors)
    np.testing.assert_array_equal(m.road_map.obstacles, scene.road_map.obstacles)
    assert m.road_map.obstacle_categories == scene.road_map.obstacle_categories
    np.testing.assert_array_equal(m.road_map.spawn_points, scene.road_map.spawn_points)
    np.testing.assert_array_equal(
        m.road_map.drivable_raster()[0], scene.road_map.drivable_raster()[0]
    )


def test_asset_size_matches_the_built_asset() -> None:
    builders = {'cone': cone_asset, 'barrier': barrier_asset, 'bin': bin_asset}
    for i in range(20):
        for kind in ('sedan', 'hatchback', 'suv', 'van', 'truck', 'bus', 'cone', 'barrier', 'bin'):
            size, cat = asset_size(kind, np.random.default_rng([i, 7]))
            rng = np.random.default_rng([i, 7])
            asset = builders[kind](rng) if kind in builders else vehicle_asset(rng, kind, 200)
            assert size == asset.size and cat == asset.category
    with pytest.raises(ValueError, match='kind'):
        asset_size('tree', np.random.default_rng(0))


def test_sat_overlap_on_features_equals_boxes_overlap() -> None:
    g = torch.Generator().manual_seed(3)
    a = torch.rand(400, 5, generator=g, dtype=torch.float64) * torch.tensor(
        [8.0, 8.0, 5.0, 2.5, 6.3], dtype=torch.float64
    )
    b = torch.rand(400, 5, generator=g, dtype=torch.float64) * torch.tensor(
        [8.0, 8.0, 5.0, 2.5, 6.3], dtype=torch.float64
    )
    fa, fb = box_features(a).unbind(-1), box_features(b).unbind(-1)
    got = sat_overlap(*fa, *fb)
    want = boxes_overlap(a, b)
    assert torch.equal(got, want) and 0.1 < float(want.double().mean()) < 0.9


def test_raster_lookup_matches_a_bounds_test() -> None:
    rng = np.random.default_rng(0)
    grid = rng.random((30, 50)) < 0.6
    raster = RasterMap(grid, (-1.0, 2.0), 0.1, 'cpu')
    xy = torch.as_tensor(rng.uniform([-2.0, 1.0], [5.0, 6.0], (2000, 2)))
    c = np.floor((xy[:, 0].numpy() + 1.0) * 10.0).astype(int)
    r = np.floor((xy[:, 1].numpy() - 2.0) * 10.0).astype(int)
    inside = (c >= 0) & (c < 50) & (r >= 0) & (r < 30)
    want = np.zeros(len(c), dtype=bool)
    want[inside] = grid[r[inside], c[inside]]
    assert raster.lookup(xy).numpy().tolist() == want.tolist()
    assert 0 < (~inside).sum() and want.any()


def test_probe_returns_are_ordinary_tensors() -> None:
    sim = Simulator(scenario(3), SimConfig())
    state = sim.reset(0)
    traj = torch.stack([sim.expert_waypoint(state) * (i + 1) for i in range(6)], dim=1)
    returns, actions = sim.probe(
        state, traj[:, None].repeat(1, 3, 1, 1), 6, 0.9, return_actions=True
    )
    assert not returns.is_inference() and not actions.is_inference()
    returns += 1.0  # in-place use outside inference mode is allowed
    actions += 0
    # A differentiable candidate keeps its graph (no inference mode then) where it is
    # executed as it is; anchors are a choice, with no gradient.
    cont = Simulator(scenario(3), SimConfig(probe_execution='continuous'))
    wp = traj[:, None].repeat(1, 2, 1, 1).clone().requires_grad_()
    assert cont.probe(state, wp, 6, 0.9).requires_grad
    torch.testing.assert_close(sim.probe(state, wp, 6, 0.9), sim.probe(state, wp.detach(), 6, 0.9))
