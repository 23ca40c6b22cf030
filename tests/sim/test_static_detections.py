"""Static map obstacles as detections, and the road edges beside the route (issue 22).

The sim publishes its parked cars, cones and barriers like nuScenes labels them (a parked
car is a 'car' at 0 m/s), with track ids that cannot clash with agents, in the core API,
through the message codec and in recorded episodes; the road edges of the observation are
where the drivable area ends beside each route point.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from _sim_helpers import scenario

from gsdrive_msgs_py.core import STATIC_TRACK_ID_BASE, EgoState, Route
from gsdrive_msgs_py.core.episode import EpisodeReader
from gsdrive_msgs_py.core.types import AGENT_CATEGORIES, agent_detections
from gsdrive_policy.core.config import get_config
from gsdrive_policy.core.observation import observation_from_core, road_edges_in_ego_frame
from gsdrive_sim.core.road_map import RoadMap, polyline_normals
from gsdrive_sim.core.sim import SimConfig, Simulator
from gsdrive_sim.ros.record_scenario import record_scenario

# Scenario 3 (train split): a straight street whose ego starts within 60 m of parked cars,
# a barrier and three cones beside its route (29 obstacles and 3 agents in range).
SEED = 3
RES_M = 0.1  # the drivable raster's cell


@pytest.fixture(scope='module')
def sim() -> Simulator:
    return Simulator(scenario(SEED))


def _in_range(sim: Simulator) -> np.ndarray:  # [K] obstacle indices within range at reset
    e0 = sim.scenario.ego_log[0, :2]
    d = np.linalg.norm(sim.scenario.road_map.obstacles[:, :2] - e0, axis=1)
    return np.flatnonzero(d <= sim.config.detection_range_m)


def test_parked_cars_and_cones_are_detections_at_rest(sim: Simulator) -> None:
    state = sim.reset(0)
    dets = sim.detections(state)
    rm = sim.scenario.road_map
    near = _in_range(sim)
    cats = {rm.obstacle_categories[i] for i in near}
    assert {'parked_car', 'cone'} <= cats
    static = dets.track_id >= STATIC_TRACK_ID_BASE
    np.testing.assert_array_equal(dets.track_id[static], STATIC_TRACK_ID_BASE + near)
    # Agents keep their ids (agent index + 1) and come first.
    assert (dets.track_id[~static] < STATIC_TRACK_ID_BASE).all() and (~static).sum() >= 1
    assert not static[: (~static).sum()].any()
    names = {'parked_car': 'car', 'cone': 'cone', 'barrier': 'barrier', 'bin': 'other'}
    yaw0 = float(state.ego_yaw_rad[0])
    c, s = math.cos(yaw0), math.sin(yaw0)
    x0, y0 = state.ego_xy_m[0].tolist()
    for k, i in zip(np.flatnonzero(static), near, strict=True):
        o = rm.obstacles[i]
        assert dets.category[k] == names[rm.obstacle_categories[i]]
        assert dets.category[k] in AGENT_CATEGORIES
        np.testing.assert_array_equal(dets.velocity_mps[k], 0.0)
        dx, dy = o[0] - x0, o[1] - y0
        np.testing.assert_allclose(
            dets.center_m[k], [c * dx + s * dy, -s * dx + c * dy, o[2] + 0.5 * o[5]], atol=1e-9
        )
        np.testing.assert_allclose(dets.size_m[k], o[3:6])
        assert math.isclose(
            math.remainder(dets.yaw_rad[k] - (o[6] - yaw0), math.tau), 0.0, abs_tol=1e-9
        )
    assert dets.score.tolist() == [1.0] * len(dets)
    # Without the static rows the detections are the agents alone, as before.
    agents = agent_detections(dets)
    assert len(agents) == (~static).sum() and set(agents.category) <= {'car', 'truck', 'bus'}


def test_observation_rows_hold_agents_and_obstacles_nearest_first(sim: Simulator) -> None:
    state = sim.reset(0)
    obs = sim.observation(state)
    dets = sim.detections(state)
    n = min(len(dets), sim.config.max_detections)
    assert obs.detections_mask.sum() == n and len(dets) < sim.config.max_detections
    rows = obs.detections[:n]
    d = np.linalg.norm(rows[:, :2], axis=1)
    assert (np.diff(d) >= 0).all()
    static = rows[:, 9] >= STATIC_TRACK_ID_BASE
    assert static.any() and (~static).any()
    np.testing.assert_array_equal(rows[static, 7:9], 0.0)
    by_id = {int(t): k for k, t in enumerate(dets.track_id)}
    for row, cat in zip(rows, obs.detection_categories[:n], strict=True):
        k = by_id[int(row[9])]
        assert AGENT_CATEGORIES[cat] == dets.category[k]
        np.testing.assert_allclose(row[:3], dets.center_m[k], atol=1e-5)
    # A small cap keeps the nearest rows.
    small = Simulator(sim.scenario, SimConfig(max_detections=4)).observation(state)
    np.testing.assert_array_equal(small.detections, obs.detections[:4])


def test_static_rows_reach_the_policy_only_with_the_flag(sim: Simulator) -> None:
    state = sim.reset(0)
    ego, route, dets = sim.ego_state(state), sim.route(state), sim.detections(state)
    n_agents = int((dets.track_id < STATIC_TRACK_ID_BASE).sum())
    old = observation_from_core(None, None, ego, route, dets, get_config('image_free'))
    assert old.detections.shape[1] == n_agents and old.road_edges is None
    agents_only = observation_from_core(
        None, None, ego, route, agent_detections(dets), get_config('image_free')
    )
    np.testing.assert_array_equal(old.detections.numpy(), agents_only.detections.numpy())
    new = observation_from_core(None, None, ego, route, dets, get_config('image_free_map'))
    assert new.detections.shape[1] == len(dets)
    cone = 11 + AGENT_CATEGORIES.index('cone')  # the row's one-hot (agents.DETECTION_FIELDS)
    assert (new.detections[0, :, cone] == 1).sum() == sum(c == 'cone' for c in dets.category)
    assert new.road_edges is not None and new.road_edges.shape == (1, 16, 2, 2)


def test_detections_codec_round_trip_keeps_the_static_rows(sim: Simulator) -> None:
    from gsdrive_msgs_py.ros import codecs

    dets = sim.detections(sim.reset(0))
    back = codecs.detections_from_msg(codecs.detections_to_msg(dets))
    assert back == dets
    assert (back.track_id >= STATIC_TRACK_ID_BASE).any() and 'cone' in back.category


def test_route_edges_codec_round_trip(sim: Simulator) -> None:
    from gsdrive_msgs_py.ros import codecs

    route = sim.route(sim.reset(0))
    left, right = codecs.route_edges_to_paths(route)
    plain = codecs.route_from_path(codecs.route_to_path(route))
    assert not plain.has_edges
    assert codecs.route_with_edges(plain, left, right) == route
    with pytest.raises(ValueError, match='points'):
        codecs.route_with_edges(Route(route.stamp_ns, route.points_xy[:-1]), left, right)
    late = codecs.route_edges_to_paths(
        Route(
            route.stamp_ns + 1,
            route.points_xy,
            left_edge_xy=route.left_edge_xy,
            right_edge_xy=route.right_edge_xy,
        )
    )
    with pytest.raises(ValueError, match='stamped'):
        codecs.route_with_edges(plain, *late)
    with pytest.raises(ValueError, match='no road edges'):
        codecs.route_edges_to_paths(plain)


def test_recorded_episode_holds_the_static_detections(tmp_path: Path, sim: Simulator) -> None:
    path = tmp_path / 'ep.mcap'
    record_scenario(
        SEED,
        path,
        64,
        32,
        sim_config=SimConfig(scene_n_gaussians=5_000),
        max_steps=2,
        lidar_stride=0,
    )
    frames = list(EpisodeReader(path))
    assert len(frames) == 3
    state = sim.reset(0)
    first = frames[0].detections
    assert first == dataclasses.replace(sim.detections(state), stamp_ns=first.stamp_ns)
    assert 'cone' in first.category
    for f in frames:
        static = f.detections.track_id >= STATIC_TRACK_ID_BASE
        assert static.sum() >= 10 and 'car' in np.array(f.detections.category)[static]
        np.testing.assert_array_equal(f.detections.velocity_mps[static], 0.0)


def _straight_road() -> RoadMap:
    """A straight road along +x: drivable y in [-3.5, 7.0] for x in [-20, 200]."""
    poly = np.array([[-20.0, -3.5], [200.0, -3.5], [200.0, 7.0], [-20.0, 7.0]])
    return RoadMap(
        (poly,),
        (),
        np.zeros((0, 7)),
        (),
        np.zeros((0, 3)),
        np.zeros(0, dtype=np.int64),
        np.zeros(0),
    )


def test_edge_offsets_on_a_hand_made_straight_road() -> None:
    road = _straight_road()
    xs = np.arange(0.0, 100.0, 1.0)
    off = road.edge_offsets(np.stack([xs, np.full_like(xs, 0.5)], axis=1))
    np.testing.assert_allclose(off[:, 0], 6.5, atol=RES_M + 1e-9)
    np.testing.assert_allclose(off[:, 1], 4.0, atol=RES_M + 1e-9)
    assert (off[:, 0] <= 6.5 + 1e-9).all() and (off[:, 1] <= 4.0 + 1e-9).all()
    # Capped where the road is wider than the search; 0 off the road.
    wide = road.edge_offsets(np.array([[0.0, 0.5], [1.0, 0.5]]), max_offset_m=2.0)
    np.testing.assert_allclose(wide, 2.0)
    np.testing.assert_array_equal(road.edge_offsets(np.array([[0.0, 9.0], [1.0, 9.0]])), 0.0)


def test_policy_road_edges_in_the_ego_frame_on_a_straight_road() -> None:
    road = _straight_road()
    xs = np.arange(0.0, 150.0, 1.0)
    pts = np.stack([xs, np.zeros_like(xs)], axis=1)
    off = road.edge_offsets(pts)
    n = polyline_normals(pts)
    route = Route(0, pts, left_edge_xy=pts + off[:, :1] * n, right_edge_xy=pts - off[:, 1:] * n)
    yaw = 0.2
    ego = EgoState(0, 10.3, 1.0, yaw, 5.0, 0.0)
    edges = road_edges_in_ego_frame(route, ego, 16, 4.0)  # [16, 2, 2]
    # Back in the world: every left point on y = 7, every right one on y = -3.5, at the
    # x of its route point.
    c, s = math.cos(yaw), math.sin(yaw)
    world = edges @ np.array([[c, s], [-s, c]]) + np.array([ego.x_m, ego.y_m])
    np.testing.assert_allclose(world[:, 0, 1], 7.0, atol=RES_M + 1e-5)
    np.testing.assert_allclose(world[:, 1, 1], -3.5, atol=RES_M + 1e-5)
    np.testing.assert_allclose(world[:, 0, 0], 10.3 + 4.0 * np.arange(16), atol=1e-4)
    np.testing.assert_allclose(world[:, 1, 0], world[:, 0, 0], atol=1e-9)
    with pytest.raises(ValueError, match='no road edges'):
        road_edges_in_ego_frame(Route(0, pts), ego, 16, 4.0)


def test_sim_observation_road_edges_on_a_hand_made_corridor() -> None:
    """The scenario's road replaced by a corridor 6 m left and 3 m right of its route."""
    base = scenario(SEED)
    c = base.route_xy
    n = polyline_normals(c)
    corridor = np.concatenate([c + 6.0 * n, (c - 3.0 * n)[::-1]])
    road = dataclasses.replace(
        base.road_map,
        drivable_polygons=(corridor,),
        obstacles=np.zeros((0, 7)),
        obstacle_categories=(),
    )
    sim = Simulator(dataclasses.replace(base, road_map=road))
    state = sim.reset(0)
    obs = sim.observation(state)
    assert (
        obs.detections_mask.sum() == (sim.detections(state).track_id < STATIC_TRACK_ID_BASE).sum()
    )
    width = np.linalg.norm(obs.road_edges - obs.route[:, None, :], axis=-1)  # [R, 2]
    np.testing.assert_allclose(width[:, 0], 6.0, atol=2 * RES_M)
    np.testing.assert_allclose(width[:, 1], 3.0, atol=2 * RES_M)
    # Left is left of the route in the ego frame, right is right.
    heading = np.gradient(obs.route, axis=0)
    cross = lambda v: heading[:, 0] * v[:, 1] - heading[:, 1] * v[:, 0]  # noqa: E731
    assert (cross(obs.road_edges[:, 0] - obs.route) > 0).all()
    assert (cross(obs.road_edges[:, 1] - obs.route) < 0).all()
    # The policy's edges from the same route agree with the corridor too.
    pol = observation_from_core(
        None, None, sim.ego_state(state), sim.route(state), None, get_config('image_free_map')
    )
    pw = np.linalg.norm((pol.road_edges[0] - pol.route[0][:, None, :]).numpy(), axis=-1)
    np.testing.assert_allclose(pw[:, 0], 6.0, atol=2 * RES_M)
    np.testing.assert_allclose(pw[:, 1], 3.0, atol=2 * RES_M)
