"""The procedural street builder: determinism, layouts, budget, and the road map the driving
simulation relies on (lanes inside the drivable area, obstacles outside lanes, junction
connectivity, spawn points), plus vehicle assets and a rendered sanity check."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core.rig import nuscenes_rig
from gsdrive_sim.core.procedural import (
    LAYOUTS,
    VEHICLE_STYLES,
    StreetConfig,
    build_street,
    plan_street,
    vehicle_asset,
)
from gsdrive_sim.core.procedural.layout import resample
from gsdrive_sim.core.procedural.placement import pick_ego_spawn, place_actors
from gsdrive_sim.core.road_map import Lane, RoadMap
from gsdrive_sim.core.scene import GaussianScene, load_scene

SMALL = 20_000


@cache
def _street(
    seed: int, layout: str | None, n: int = SMALL, length_m: float = 140.0
) -> GaussianScene:
    return build_street(seed, StreetConfig(n_gaussians=n, layout=layout, length_m=length_m))


def _lane_samples(lane, lateral: float) -> np.ndarray:
    c = resample(np.asarray(lane.centreline), 0.5)[1:-1]  # ends may sit on the map's edge
    d = np.diff(c, axis=0)
    t = np.concatenate([d, d[-1:]]) / np.linalg.norm(
        np.concatenate([d, d[-1:]]), axis=1, keepdims=True
    )
    n = np.stack([-t[:, 1], t[:, 0]], 1)
    return np.concatenate([c, c + lateral * n, c - lateral * n])


def test_same_seed_same_scene_and_different_seeds_differ() -> None:
    a = build_street(11, StreetConfig(n_gaussians=SMALL, length_m=140.0))
    b = build_street(11, StreetConfig(n_gaussians=SMALL, length_m=140.0))
    for x, y in zip(a.background.tensors(), b.background.tensors(), strict=True):
        assert torch.equal(x, y)
    for na, nb in zip(a.actors, b.actors, strict=True):
        assert na.size == nb.size and torch.equal(na.gaussians.means, nb.gaussians.means)
    assert np.array_equal(a.road_map.obstacles, b.road_map.obstacles)
    c = build_street(12, StreetConfig(n_gaussians=SMALL, length_m=140.0))
    assert len(c.background) != len(a.background) or not torch.equal(
        c.background.means, a.background.means
    )


def test_global_rng_is_untouched() -> None:
    np.random.seed(0)
    torch.manual_seed(0)
    ref_np, ref_t = np.random.random(), torch.rand(1)
    np.random.seed(0)
    torch.manual_seed(0)
    _street(21, None)
    build_street(22, StreetConfig(n_gaussians=SMALL, layout='curve', length_m=100.0))
    assert np.random.random() == ref_np and torch.equal(torch.rand(1), ref_t)


def test_every_layout_is_drawn_from_seeds() -> None:
    kinds = {plan_street(seed, StreetConfig()).layout.kind for seed in range(24)}
    assert kinds == set(LAYOUTS)


@pytest.mark.parametrize('layout', LAYOUTS)
def test_lanes_lie_inside_the_drivable_area(layout: str) -> None:
    scene = _street(3, layout)
    m = scene.road_map
    assert scene.metadata['layout'] == layout
    assert len(m.lanes) >= 2
    for lane in m.lanes:
        pts = _lane_samples(lane, 0.5 * lane.width_m - 0.25)
        assert m.is_drivable_exact(pts).all(), f'lane {lane.lane_id} leaves the drivable area'
        assert m.is_drivable(pts).all(), f'lane {lane.lane_id} leaves the raster'
    # Both directions exist (two-way streets) and lanes have plausible widths.
    road = [ln for ln in m.lanes if not ln.in_junction]
    starts = np.array([ln.headings()[0] for ln in road])
    ends = np.array([ln.headings()[-1] for ln in road])
    assert np.cos(starts[:, None] - ends[None, :]).min() < -0.95
    assert all(2.8 <= ln.width_m <= 4.0 for ln in m.lanes)


@pytest.mark.parametrize('layout', LAYOUTS)
def test_obstacles_are_outside_lanes_and_on_the_carriageway(layout: str) -> None:
    m = _street(4, layout).road_map
    assert m.obstacles.shape[0] > 0
    lanes = [ln.lane_id for ln in m.lanes]
    corners = m.obstacle_corners()  # [O, 4, 2]
    # Sample each footprint densely (corners, edges, centre).
    t = np.linspace(0, 1, 6)[:, None]
    edges = [corners[:, k, None] * (1 - t) + corners[:, (k + 1) % 4, None] * t for k in range(4)]
    pts = np.concatenate(edges + [m.obstacles[:, None, :2]], axis=1)  # [O, K, 2]
    lid, _, lateral, _ = m.project_to_lanes(pts.reshape(-1, 2), lanes)
    widths = np.array([m.lanes[i].width_m for i in lid])
    assert (np.abs(lateral) > 0.5 * widths).all(), 'an obstacle overlaps a lane'
    assert m.is_drivable_exact(m.obstacles[:, :2]).all()
    assert set(m.obstacle_categories) <= {'parked_car', 'cone', 'barrier', 'bin'}
    assert 'parked_car' in m.obstacle_categories


@pytest.mark.parametrize('layout', ['junction', 't_junction'])
def test_junction_connectivity(layout: str) -> None:
    m = _street(5, layout).road_map
    connectors = [ln for ln in m.lanes if ln.in_junction]
    assert len(connectors) >= (8 if layout == 'junction' else 4)
    turns = set()
    for c in connectors:
        assert len(c.predecessors) == 1 and len(c.successors) == 1
        pre, suc = m.lanes[c.predecessors[0]], m.lanes[c.successors[0]]
        assert np.linalg.norm(pre.centreline[-1] - c.centreline[0]) < 0.05
        assert np.linalg.norm(suc.centreline[0] - c.centreline[-1]) < 0.05
        assert c.lane_id in pre.successors and c.lane_id in suc.predecessors
        d = (suc.headings()[0] - pre.headings()[-1] + math.pi) % (2 * math.pi) - math.pi
        turns.add(int(round(d / (math.pi / 2))))
    assert turns == {-1, 0, 1}  # right, straight and left turns
    # Every lane entering the junction continues; lanes of one road have neighbours.
    incoming = [
        ln for ln in m.lanes if not ln.in_junction and not ln.predecessors and ln.successors
    ]
    assert incoming
    for lane in m.lanes:
        for nb in (lane.left_id, lane.right_id):
            if nb >= 0:
                assert m.lanes[nb].road_id == lane.road_id


def test_spawn_points_are_on_lane_centrelines() -> None:
    m = _street(6, None).road_map
    assert len(m.spawn_points) > 10
    lid, _, lateral, heading = m.project_to_lanes(m.spawn_points[:, :2])
    assert np.abs(lateral).max() < 0.05
    assert np.cos(heading - m.spawn_points[:, 2]).min() > 0.99
    for k, (lane_id, s) in enumerate(zip(m.spawn_lane_ids, m.spawn_s_m, strict=True)):
        x, y, _ = m.lane_pose_at(int(lane_id), float(s))
        assert math.hypot(x - m.spawn_points[k, 0], y - m.spawn_points[k, 1]) < 0.05
    assert m.is_drivable(m.spawn_points[:, :2]).all()


def test_raster_query_matches_polygons_and_takes_tensors() -> None:
    m = _street(7, 'junction').road_map
    x0, y0, x1, y1 = m.bounds()
    rng = np.random.default_rng(0)
    pts = rng.uniform([x0 - 5, y0 - 5], [x1 + 5, y1 + 5], (20_000, 2))
    exact = m.is_drivable_exact(pts)
    fast = m.is_drivable(pts)
    # Disagreement only within a cell of the boundary.
    near = m.is_drivable_exact(pts + [0.15, 0]) != m.is_drivable_exact(pts - [0.15, 0])
    near |= m.is_drivable_exact(pts + [0, 0.15]) != m.is_drivable_exact(pts - [0, 0.15])
    assert ((exact != fast) & ~near).sum() == 0
    assert 0.05 < exact.mean() < 0.95
    t = m.is_drivable(torch.from_numpy(pts).float().reshape(100, 200, 2))
    assert t.dtype == torch.bool and t.shape == (100, 200)
    assert np.array_equal(t.reshape(-1).numpy(), fast)


def test_raster_of_overlapping_polygons_is_their_union() -> None:
    """Two overlapping squares (as a user's map or a junction may have): the overlap is
    drivable in the raster as in the exact test."""
    a = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    m = RoadMap(
        (a, a + 5.0),
        (Lane(0, 0, np.array([[1.0, 1.0], [9.0, 1.0]]), 3.5),),
        np.zeros((0, 7)),
        (),
        np.zeros((0, 3)),
        np.zeros(0, dtype=np.int64),
        np.zeros(0),
    )
    pts = np.array([[7.5, 7.5], [2.0, 2.0], [13.0, 13.0], [12.0, 2.0], [2.0, 12.0]])
    assert m.is_drivable_exact(pts).tolist() == [True, True, True, False, False]
    assert m.is_drivable(pts).tolist() == [True, True, True, False, False]


def test_budget_is_met_and_scales() -> None:
    for n in (50_000, 200_000):
        scene = _street(8, 'straight', n, 240.0)
        assert abs(scene.num_gaussians() / n - 1) < 0.05, scene.num_gaussians()
    scene = _street(8, 'straight', 50_000, 240.0)
    assert scene.metadata['n_gaussians'] == scene.num_gaussians()


def test_actors_are_vehicles_inside_their_boxes() -> None:
    scene = _street(3, None)
    assert scene.num_actors == StreetConfig().n_actors
    for actor in scene.actors:
        assert actor.category in {'car', 'truck', 'bus'}
        length, w, h = actor.size
        m = actor.gaussians.means
        assert (m[:, 0].abs() <= length / 2 + 0.02).all() and (m[:, 1].abs() <= w / 2 + 0.05).all()
        assert (m[:, 2] >= 0).all() and (m[:, 2] <= h + 0.02).all()


@pytest.mark.parametrize('style', VEHICLE_STYLES)
def test_vehicle_asset_has_paint_glass_and_wheels(style: str) -> None:
    asset = vehicle_asset(np.random.default_rng(1), style, 1500)
    _, _, _, _, rgb = asset.buffer.arrays()
    assert 600 < len(asset.buffer) < 3000
    tyre = (rgb.max(1) < 0.07).mean()
    glass = ((rgb[:, 2] > rgb[:, 0] + 0.03) & (rgb.max(1) < 0.45)).mean()
    assert tyre > 0.02 and glass > 0.02, (tyre, glass)
    with pytest.raises(ValueError, match='unknown vehicle style'):
        vehicle_asset(np.random.default_rng(1), 'spaceship')


def test_config_validation() -> None:
    with pytest.raises(ValueError, match='layout'):
        StreetConfig(layout='roundabout')
    with pytest.raises(ValueError, match='n_gaussians'):
        StreetConfig(n_gaussians=10)
    with pytest.raises(ValueError, match='parked_car_density'):
        StreetConfig(parked_car_density=1.5)
    with pytest.raises(ValueError, match='seed'):
        build_street(-1)


def test_procedural_scene_round_trips_through_a_file(tmp_path) -> None:
    scene = _street(3, 'junction')
    path = tmp_path / 'street.npz'
    scene.save(path)
    back = load_scene(path)
    for x, y in zip(scene.background.tensors(), back.background.tensors(), strict=True):
        assert torch.equal(x, y)
    assert back.metadata == scene.metadata
    assert np.array_equal(back.road_map.obstacles, scene.road_map.obstacles)
    assert [ln.successors for ln in back.road_map.lanes] == [
        ln.successors for ln in scene.road_map.lanes
    ]


def test_front_camera_sees_road_ahead() -> None:
    """Rendered sanity: asphalt below the horizon straight ahead, sky above, a street."""
    from gsdrive_sim.core.render_rig import ego_pose, render_rig

    scene = _street(3, 'straight')
    m = scene.road_map
    rng = np.random.default_rng(0)
    k = pick_ego_spawn(m, rng)
    poses = place_actors(m, k, scene.actor_sizes().numpy(), rng)
    x, y, yaw = m.spawn_points[k]
    rig = nuscenes_rig(112, 64)
    out = render_rig(
        scene, torch.from_numpy(poses).float(), ego_pose(x, y, yaw), rig, backend='torch'
    )
    front = out.color[rig.names.index('front')]
    road = front[56:64, 40:72]
    assert out.alpha[rig.names.index('front'), 40:].min() > 0.9  # ground everywhere below
    grey = road.mean((0, 1))
    assert 0.15 < float(grey.mean()) < 0.5 and float(grey.max() - grey.min()) < 0.06
    assert out.alpha.mean() > 0.6
    assert float(front[:, :, :].std()) > 0.05  # not a flat image
