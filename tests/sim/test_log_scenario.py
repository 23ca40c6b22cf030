"""Scenarios from logged episodes: a recorded procedural episode becomes a scenario whose
expert is its odometry and whose agents are its tracks, the simulator and the sim node's
session drive it from a scene file, it round-trips through JSON exactly, and bad logs get
clear errors."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core import STATIC_TRACK_ID_BASE, Detections, EgoState, nuscenes_rig
from gsdrive_msgs_py.core.episode import EpisodeReader, Frame
from gsdrive_sim.core.agents import make_paths, path_pose
from gsdrive_sim.core.log_scenario import (
    LOG_SCENARIO_SEED,
    METADATA_KEY,
    LogScenarioOptions,
    agent_category,
    attach_log_scenario,
    corridor_polygons,
    scenario_from_frames,
    scenario_from_json,
    scenario_to_json,
)
from gsdrive_sim.core.road_map import Lane, RoadMap
from gsdrive_sim.core.scenario import Scenario, cached_scenario
from gsdrive_sim.core.scene import GaussianScene
from gsdrive_sim.core.session import SimSession, SimSessionConfig, SimSessionError
from gsdrive_sim.core.sim import SimConfig, Simulator
from gsdrive_sim.ros.record_scenario import record_scenario

# Scenario 4: a turn at a junction within the first 12 steps, three tracks (one seen
# throughout, one that leaves and comes back in range, one seen in two frames only).
SEED = 4
STEPS = 12
TOL_M = 1e-9  # float64 odometry; yaw through a quaternion


@pytest.fixture(scope='module')
def frames(tmp_path_factory: pytest.TempPathFactory) -> list[Frame]:
    path = tmp_path_factory.mktemp('log') / 'episode.mcap'
    record_scenario(
        SEED,
        path,
        64,
        32,
        sim_config=SimConfig(scene_n_gaussians=5_000),
        max_steps=STEPS,
        lidar_stride=0,
    )
    return list(EpisodeReader(path))


@pytest.fixture(scope='module')
def log_scenario(frames: list[Frame]) -> Scenario:
    return scenario_from_frames(frames)


@pytest.fixture(scope='module')
def procedural() -> Scenario:
    return cached_scenario(SEED)  # what record_scenario drew


def _track_ids(s: Scenario) -> list[int]:
    return [int(a.removeprefix('track_')) for a in s.agent_ids]


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def _distance_to(
    poly: np.ndarray,  # [P, 2]
    q: np.ndarray,  # [N, 2]
) -> np.ndarray:  # [N] distance of each point to the polyline [m]
    a, d = poly[:-1], np.diff(poly, axis=0)
    u = np.clip(((q[:, None] - a) * d).sum(-1) / (d * d).sum(-1), 0.0, 1.0)
    return np.linalg.norm(q[:, None] - (a + u[..., None] * d), axis=-1).min(1)


def test_the_expert_is_the_odometry_and_the_goal_lies_on_the_route(
    frames: list[Frame], log_scenario: Scenario, procedural: Scenario
) -> None:
    s = log_scenario
    assert len(frames) == STEPS + 1 and s.log_steps == STEPS == s.expert_steps
    odom = np.array([(f.ego.x_m, f.ego.y_m, f.ego.yaw_rad, f.ego.speed_mps) for f in frames])
    np.testing.assert_array_equal(s.ego_log, odom)
    # The sim's recorded expert is close to the procedural expert log it tracked.
    np.testing.assert_allclose(s.ego_log[:, :2], procedural.ego_log[: STEPS + 1, :2], atol=0.1)
    assert s.seed == LOG_SCENARIO_SEED and s.time_limit_steps == STEPS
    assert s.ego_initial_steer_rad == pytest.approx(procedural.ego_initial_steer_rad, abs=1e-9)
    seg = np.linalg.norm(np.diff(s.route_xy, axis=0), axis=1)
    assert 0.9 < seg.min() and seg.max() <= 1.0 + 1e-9  # resampled at 1 m
    # The route follows the logged route from 20 m behind the ego to 40 m past its end.
    assert _distance_to(procedural.route_xy, s.route_xy).max() < 0.03
    assert s.route_start_s_m == pytest.approx(20.0, abs=0.05)
    assert np.all(np.diff(s.ego_route_s_m) > 0)
    assert s.route_s_m[-1] - s.ego_route_s_m[-1] == pytest.approx(40.0, abs=0.05)
    assert s.goal_s_m == pytest.approx(s.ego_route_s_m[-1] - 0.5)
    (lane,) = s.road_map.lanes
    assert lane.width_m == 3.5 and np.array_equal(lane.centreline, s.route_xy)
    assert s.road_map.obstacles.shape == (0, 7) and len(s.road_map.spawn_points) > 5
    assert s.road_map.is_drivable(s.route_xy).all()
    assert s.road_map.is_drivable(s.ego_log[:, :2]).all()


def test_the_agents_are_the_tracks_posed_in_the_world(
    frames: list[Frame], log_scenario: Scenario, procedural: Scenario
) -> None:
    s, p = log_scenario, procedural
    tracks = {int(t) for f in frames for t in f.detections.track_id}
    seen = sorted(t for t in tracks if t < STATIC_TRACK_ID_BASE)
    assert len(tracks) > len(seen)  # the recording holds static obstacles: not agents
    assert _track_ids(s) == seen and len(seen) >= 3  # ascending track ids
    cols = np.array(seen) - 1  # sim episodes: track id = agent index + 1
    np.testing.assert_array_equal(s.agent_sizes, p.agent_sizes[cols])
    assert s.agent_categories == tuple(p.agent_categories[c] for c in cols)
    # Seen exactly where the procedural agent was valid and within the detection range.
    ego = s.ego_log[:, None, :2]
    in_range = p.log_valid[: STEPS + 1, cols] & (
        np.linalg.norm(p.log_pose[: STEPS + 1, cols, :2] - ego, axis=-1) <= 60.0
    )
    np.testing.assert_array_equal(s.log_valid, in_range)
    assert not s.log_valid.all(1).all()  # some track is out of sight somewhere
    v = s.log_valid
    ref = p.log_pose[: STEPS + 1, cols]
    np.testing.assert_allclose(s.log_pose[v][:, :2], ref[v][:, :2], atol=TOL_M)
    assert np.abs(_wrap(s.log_pose[v][:, 2] - ref[v][:, 2])).max() < TOL_M
    assert (s.log_pose[~v][:, 0] >= 1e6).all()  # hidden far away


def test_the_agent_logs_are_consistent_with_their_paths(
    log_scenario: Scenario, procedural: Scenario
) -> None:
    s = log_scenario
    cols = np.array(_track_ids(s)) - 1
    paths = make_paths(list(s.agent_paths), s.agent_sizes, s.agent_desired_speed_mps)
    xy, _ = path_pose(paths, torch.as_tensor(s.log_s_m).T[None])  # [1, A, T + 1, 2]
    xy = xy[0].transpose(0, 1).numpy()  # [T + 1, A, 2]
    v = s.log_valid
    assert np.linalg.norm(xy[v] - s.log_pose[v][:, :2], axis=-1).max() < 0.05
    assert (s.log_speed_mps >= 0).all() and (s.agent_desired_speed_mps > 0).all()
    n_inner = 0
    for i, c in enumerate(cols):
        rows = np.flatnonzero(v[:, i])
        run = rows[np.concatenate([[True], np.diff(rows) == 1])][1:]  # rows after a seen one
        ds = s.log_s_m[run, i] - s.log_s_m[run - 1, i]
        ds_ref = procedural.log_s_m[run, c] - procedural.log_s_m[run - 1, c]
        np.testing.assert_allclose(ds, ds_ref, atol=0.1)
        # Inside a run the speed is the central difference of s, the mean speed over
        # [t - 1, t + 1]: (v[t - 1] + 2 v[t] + v[t + 1]) / 4 at a constant acceleration per
        # step (the path through the centres cuts the corners of a curve a little).
        inner = rows[1:-1][(np.diff(rows)[1:] == 1) & (np.diff(rows)[:-1] == 1)]
        n_inner += inner.size
        central = (s.log_s_m[inner + 1, i] - s.log_s_m[inner - 1, i]) / 1.0
        np.testing.assert_allclose(s.log_speed_mps[inner, i], np.maximum(central, 0.0), atol=1e-12)
        v_ref = procedural.log_speed_mps[:, c]
        mean = 0.25 * (v_ref[inner - 1] + 2.0 * v_ref[inner] + v_ref[inner + 1])
        np.testing.assert_allclose(s.log_speed_mps[inner, i], mean, atol=0.4)
    assert n_inner >= 10


def test_the_simulator_drives_the_log_with_the_expert(log_scenario: Scenario) -> None:
    sim = Simulator(log_scenario)
    state = sim.reset(0)
    for step in range(1, STEPS + 1):
        state, out = sim.step(state, sim.expert_waypoint(state))
        info = out.info
        for event in ('collided_dynamic', 'collided_static', 'off_road', 'deviated', 'wrong_way'):
            assert not bool(getattr(info, event)[0]), (event, step)
        np.testing.assert_allclose(
            state.ego_xy_m[0].numpy(), log_scenario.ego_log[step, :2], atol=0.2
        )
        if bool(state.done[0]):
            break
    assert step >= STEPS - 1 and bool(info.route_complete[0])


def _synthetic_frames(n: int = 11) -> list[Frame]:
    """A log without a route (as a real car's): the ego on a left arc of 30 m radius at
    8 m/s, a parked car (track 9), a walking pedestrian (track 2) and a trailer (track 5)
    seen from frame 4 on."""
    out = []
    radius, speed = 30.0, 8.0
    for k in range(n):
        phi = speed * 0.5 * k / radius
        x, y, yaw = radius * math.sin(phi), radius * (1.0 - math.cos(phi)), phi
        world = [
            (9, 'parked_car', (30.0, 8.0 - 3.2), 0.3, (4.5, 1.9, 1.5)),
            (2, 'pedestrian', (12.0 + 0.7 * k, 8.0), 0.0, (0.6, 0.6, 1.8)),
        ]
        if k >= 4:
            world.append((5, 'trailer', (-20.0, -6.0), 0.0, (8.0, 2.5, 3.0)))
        c, s = math.cos(yaw), math.sin(yaw)
        rel = [
            (c * (px - x) + s * (py - y), -s * (px - x) + c * (py - y))
            for _, _, (px, py), _, _ in world
        ]
        det = Detections(
            1_000_000_000 + 500_000_000 * k,
            center_m=np.array(
                [(rx, ry, 0.5 * size[2]) for (rx, ry), (*_, size) in zip(rel, world, strict=True)]
            ),
            size_m=np.array([w[4] for w in world]),
            yaw_rad=np.array([w[3] - yaw for w in world]),
            velocity_mps=np.zeros((len(world), 3)),
            category=tuple(w[1] for w in world),
            track_id=np.array([w[0] for w in world]),
            score=np.ones(len(world)),
        )
        ego = EgoState(det.stamp_ns, x, y, yaw, speed, speed / radius)
        out.append(Frame(det.stamp_ns, {}, {}, None, det, ego, None))
    return out


def test_a_log_without_a_route_follows_the_ego_path() -> None:
    frames = _synthetic_frames()
    s = scenario_from_frames(frames)
    assert s.agent_ids == ('track_2', 'track_5', 'track_9')
    assert s.agent_categories == ('pedestrian', 'other', 'car')
    np.testing.assert_array_equal(s.log_valid[:, 1], np.arange(len(frames)) >= 4)
    assert s.log_valid[:, [0, 2]].all()
    # The parked car (and the trailer) are static: a straight segment along their yaw.
    for i, yaw in ((1, 0.0), (2, 0.3)):
        path = s.agent_paths[i]
        assert path.shape == (2, 2)
        d = path[1] - path[0]
        assert math.atan2(d[1], d[0]) == pytest.approx(yaw, abs=1e-9)
        np.testing.assert_allclose(s.log_speed_mps[:, i], 0.0, atol=1e-9)
    np.testing.assert_allclose(s.log_speed_mps[:, 0], 1.4, atol=1e-9)  # 0.7 m per step
    np.testing.assert_allclose(s.log_pose[:, 2, :2], [[30.0, 4.8]] * len(frames), atol=1e-9)
    # The route runs through the ego poses, from 20 m behind the first to 40 m past the last.
    assert _distance_to(s.route_xy, s.ego_log[:, :2]).max() < 0.05
    assert s.route_start_s_m == pytest.approx(20.0, abs=0.01)
    assert s.route_s_m[-1] - s.ego_route_s_m[-1] == pytest.approx(40.0, abs=0.05)
    first = s.ego_log[0]
    np.testing.assert_allclose(
        s.route_xy[0],
        first[:2] - 20.0 * np.array([math.cos(first[2]), math.sin(first[2])]),
        atol=0.05,
    )
    assert s.ego_initial_steer_rad == pytest.approx(math.atan(2.8 / 30.0), abs=1e-9)
    for agents in (True, False):
        log = (
            frames
            if agents
            else [dataclasses.replace(f, detections=Detections(f.stamp_ns)) for f in frames]
        )
        scenario = s if agents else scenario_from_frames(log)
        assert scenario.num_agents == (3 if agents else 0)
        sim = Simulator(scenario)
        state = sim.reset(0)
        for _ in range(scenario.expert_steps):
            state, out = sim.step(state, sim.expert_waypoint(state))
            assert not (bool(out.info.collided_dynamic[0]) or bool(out.info.off_road[0]))
            if bool(state.done[0]):
                break
        assert bool(out.info.route_complete[0])


def test_the_corridor_holds_the_points_within_its_half_width() -> None:
    # A hairpin tighter than the half-width and a straight: offsets of the sides would
    # cross there, the traced corridor does not.
    t = np.linspace(0.0, math.pi, 30)
    hairpin = np.concatenate(
        [
            np.stack([np.linspace(-30, 0, 31), np.full(31, -3.0)], 1),
            np.stack([3.0 * np.sin(t), -3.0 * np.cos(t)], 1)[1:],
            np.stack([np.linspace(-1, -30, 30), np.full(30, 3.0)], 1),
        ]
    )
    half = 5.25
    polys = corridor_polygons([hairpin], half, 0.1)
    rm = RoadMap(
        tuple(polys),
        (Lane(0, 0, hairpin, 3.5),),
        np.zeros((0, 7)),
        (),
        np.zeros((0, 3)),
        np.zeros(0, dtype=np.int64),
        np.zeros(0),
    )
    rng = np.random.default_rng(0)
    q = rng.uniform((-40.0, -12.0), (12.0, 12.0), (20_000, 2))
    dist = _distance_to(hairpin, q)
    sure = np.abs(dist - half) > 0.2
    np.testing.assert_array_equal(rm.is_drivable_exact(q)[sure], (dist <= half)[sure])
    np.testing.assert_array_equal(rm.is_drivable(q)[sure], (dist <= half)[sure])


def _assert_same(a: Scenario, b: Scenario) -> None:
    for f in dataclasses.fields(Scenario):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == 'road_map':
            assert all(
                np.array_equal(p, q)
                for p, q in zip(x.drivable_polygons, y.drivable_polygons, strict=True)
            )
            assert [ln.to_json() for ln in x.lanes] == [ln.to_json() for ln in y.lanes]
            assert all(
                np.array_equal(p.centreline, q.centreline)
                for p, q in zip(x.lanes, y.lanes, strict=True)
            )
            for k in ('obstacles', 'spawn_points', 'spawn_lane_ids', 'spawn_s_m'):
                assert np.array_equal(getattr(x, k), getattr(y, k)), k
            assert x.obstacle_categories == y.obstacle_categories
        elif f.name == 'agent_paths':
            assert all(np.array_equal(p, q) for p, q in zip(x, y, strict=True))
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), f.name
        else:
            assert x == y and type(x) is type(y), f.name


def test_json_round_trips_exactly(log_scenario: Scenario, procedural: Scenario) -> None:
    for s in (log_scenario, procedural):
        data = json.loads(json.dumps(scenario_to_json(s), allow_nan=False))
        back = scenario_from_json(data)
        _assert_same(back, s)
        assert scenario_to_json(back) == data
    bare = scenario_to_json(log_scenario, include_road_map=False)
    assert 'road_map' not in bare
    _assert_same(scenario_from_json(bare, log_scenario.road_map), log_scenario)
    with pytest.raises(ValueError, match='no road map'):
        scenario_from_json(bare)
    with pytest.raises(ValueError, match='not a .gsdrive.log_scenario'):
        scenario_from_json({'format': 'something else'})
    with pytest.raises(ValueError, match='version'):
        scenario_from_json({**bare, 'version': 99}, log_scenario.road_map)
    with pytest.raises(ValueError, match='malformed.*ego_log'):
        scenario_from_json(
            {k: v for k, v in bare.items() if k != 'ego_log'}, log_scenario.road_map
        )
    short = {**bare, 'ego_route_s_m': bare['ego_route_s_m'][:-1]}
    with pytest.raises(ValueError, match=r'ego_route_s_m has shape \[12\], expected \[13\]'):
        scenario_from_json(short, log_scenario.road_map)


def test_bad_logs_give_clear_errors(frames: list[Frame], log_scenario: Scenario) -> None:
    no_odom = list(frames)
    no_odom[3] = dataclasses.replace(frames[3], ego=None)
    with pytest.raises(ValueError, match=r'frames \[3\] .* have no odometry'):
        scenario_from_frames(no_odom)
    late = [
        dataclasses.replace(f, stamp_ns=f.stamp_ns + (200_000_000 if k >= 5 else 0))
        for k, f in enumerate(frames)
    ]
    with pytest.raises(ValueError, match=r'0\.5 s apart .* frame 4 -> 5 is 0\.700 s'):
        scenario_from_frames(late)
    # nuScenes keyframe jitter (one 20 Hz sweep) is accepted.
    jitter = [
        dataclasses.replace(f, stamp_ns=f.stamp_ns + (50_000_000 if k % 2 else 0))
        for k, f in enumerate(frames)
    ]
    assert scenario_from_frames(jitter).num_agents == log_scenario.num_agents
    with pytest.raises(ValueError, match='at least 2 frames'):
        scenario_from_frames(frames[:1])
    det = frames[0].detections
    other = dataclasses.replace(frames[0], detections=dataclasses.replace(det, frame_id='map'))
    with pytest.raises(ValueError, match="frame 0: detections are in frame 'map'"):
        scenario_from_frames([other, *frames[1:]])
    twice = Detections(
        det.stamp_ns,
        center_m=np.zeros((2, 3)),
        size_m=np.ones((2, 3)),
        yaw_rad=np.zeros(2),
        velocity_mps=np.zeros((2, 3)),
        category=('car', 'car'),
        track_id=np.array([7, 7]),
        score=np.ones(2),
    )
    with pytest.raises(ValueError, match=r'frame 0: track ids \[7\] appear more than once'):
        scenario_from_frames([dataclasses.replace(frames[0], detections=twice), *frames[1:]])
    with pytest.raises(ValueError, match='corridor_half_width_m'):
        LogScenarioOptions(corridor_half_width_m=1.0)


def test_categories_map_to_the_known_classes() -> None:
    assert [
        agent_category(c)
        for c in (
            'car',
            'truck',
            'bus',
            'van',
            'parked_car',
            'pedestrian',
            'cyclist',
            'trailer',
            'animal',
        )
    ] == ['car', 'truck', 'bus', 'car', 'car', 'pedestrian', 'bicycle', 'other', 'other']


def test_a_saved_log_scene_drives_the_session_like_any_scene(
    tmp_path: Path, log_scenario: Scenario, procedural: Scenario
) -> None:
    built = procedural.build_scene('cpu', 5_000)
    with pytest.raises(ValueError, match='do not match the scenario agents'):
        attach_log_scenario(built, log_scenario)  # all six actors, three agents
    actors = [built.actors[t - 1] for t in _track_ids(log_scenario)]
    metadata = {k: v for k, v in built.metadata.items() if k != 'seed'}  # no seed needed
    scene = attach_log_scenario(
        GaussianScene(built.background, actors, None, metadata), log_scenario
    )
    assert scene.road_map is log_scenario.road_map and METADATA_KEY in scene.metadata
    path = tmp_path / 'log.gsscene'
    scene.save(path)
    session = SimSession(SimSessionConfig(scene_file=str(path)), nuscenes_rig(32, 16))
    assert 'log scenario' in session.reset('', 0)
    _assert_same(session.sim.scenario, log_scenario)
    sim = Simulator(log_scenario)
    state = sim.reset(0)
    for _ in range(4):
        wp = sim.expert_waypoint(state)
        state, _ = sim.step(state, wp)
        result = session.step(wp[0].numpy())
        assert not (result.collided_dynamic or result.off_road or result.terminated)
    assert session.state.equal(state)
    images = session.render()
    assert sorted(images) == sorted(c.name for c in session.rig.cameras)
    assert images['front'].shape == (16, 32, 3)
    # A broken log scenario is refused (and the episode goes on); so is a scene with
    # neither a seed nor a log scenario.
    broken = tmp_path / 'broken.gsscene'
    bad = {**scene.metadata[METADATA_KEY], 'version': 99}
    dataclasses.replace(scene, metadata={**scene.metadata, METADATA_KEY: bad}).save(broken)
    with pytest.raises(SimSessionError, match='unsupported log scenario version 99'):
        session.reset(str(broken), 0)
    assert session.state.equal(state)
    bare = tmp_path / 'bare.gsscene'
    GaussianScene(built.background, actors, None, {}).save(bare)
    with pytest.raises(SimSessionError, match='cannot be drawn'):
        session.reset(str(bare), 0)
