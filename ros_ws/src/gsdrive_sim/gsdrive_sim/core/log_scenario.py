"""Scenarios from logged episodes: expert, route, agents and road map of an episode MCAP.

A scene reconstructed from a driving log (the sim's own recordings, a nuScenes scene
converted by `training.import_nuscenes`, a live recording) has no procedural seed, so its
`Scenario` is made from the log itself (`scenario_from_frames`):

- Expert: the ego odometry of every frame is the expert log (`ego_log` [T + 1, 4] x, y,
  yaw, speed of the rear axle, as `EgoState`); row t is sim step t, so the frames must be
  `TRAJECTORY_SPEC.dt_s` (0.5 s) apart. The expert log ends at the last frame:
  `expert_steps` = T, the goal is the expert's route arc length there minus 0.5 m (as
  procedural scenarios), the time limit T + `time_limit_slack_steps` (default 0: past the
  log the simulator holds its last row, so agents would stand still).
- Route: `Frame.route` of the first frame that has one, cut to `route_behind_m` before
  the first ego pose and `route_ahead_m` past the last (extended straight along its end
  segments where it is shorter); else the ego path (its poses thinned to >= 1 m apart)
  extended by those lengths straight along the first and last ego headings. Either is resampled at
  1 m like procedural routes. 40 m ahead covers the observation's route points
  (20 x 2 m) and the expert's pursuit lookahead (<= 20 m).
- Agents: every track id of the detections is an agent (except the sim's static map
  obstacles, track ids from STATIC_TRACK_ID_BASE up: dropped), agent i being the i-th
  track id in ascending order (in sim episodes agent index + 1, from `import_nuscenes` the
  order of first appearance), with id 'track_<id>' and as size the median of the track's box sizes
  (per dimension). A reconstruction builds its actor nodes in this same order and with
  these sizes, so `Simulator.use_scene` accepts its scene (`attach_log_scenario` checks it).
  The boxes (ego frame) are put in the world with the frame's ego pose (planar: x, y, yaw;
  z, pitch and roll are dropped); `log_valid` is False, and the pose hidden far away
  (`agents.hidden_pose`), in the frames where a track is not detected. The category is
  the track's most frequent one mapped by `agent_category` to the contract's
  `AGENT_CATEGORIES`.
  Paths: a track that stays within `static_motion_m` of where it was first seen is static,
  its path a straight segment along its mean yaw from 1 m behind its median centre to
  `static_path_ahead_m` ahead; a moving track's path is its centres (thinned to >= 0.5 m
  apart) extended `agent_path_ahead_m` straight ahead. `log_s_m` is each detected centre
  projected on the path, `log_speed_mps` its rate of change (central differences within a
  run of detections, one-sided at its ends, 0 for a single detection, never negative: the
  IDM of reactive agents does not reverse). Desired speeds (reactive agents' IDM v0) are
  the track's top speed, at least 0.1 m/s (`idm_step` clamps v0 there anyway, so with
  reactive agents a static track creeps along its path at up to that speed).
- Road map (one `RoadMap`, mirroring what `street_road_map` fills): one lane of
  `lane_width_m` (3.5 m) along the route (lane 0, road 0, no neighbours); the drivable
  area is a corridor of `corridor_half_width_m` (5.25 m: the ego lane plus a lane-wide
  margin each side) around the route and the ego path (the set of points within that
  distance of either polyline, traced from a `corridor_resolution_m` raster, so exact to
  about one cell; a hole the corridor encloses, e.g. inside a loop, counts as drivable);
  no static obstacles: static tracks are agents (their boxes collide as dynamic ones),
  listing them as obstacles too would double them and keep them where the log no longer
  sees them; spawn points every 10 m along the lane, 4 m from its ends.

Of the `ScenarioConfig`, the simulator reads `vehicle`, `idm` and `reactive_agents`; the
other fields only describe procedural draws and are kept as given. The scenario's seed is
`LOG_SCENARIO_SEED` (-1: no procedural seed, so `Scenario.build_scene` cannot build it: a
log scenario renders from the reconstructed scene given to `Simulator.use_scene`).

Serialisation (`gsdrive_sim.core.scenario_json`, its names re-exported here):
`scenario_to_json` / `scenario_from_json` (plain JSON types, float64 exact), and
`attach_log_scenario` stores a scenario in a scene file, which the sim node's session then
drives.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from gsdrive_msgs_py.core import EGO_FRAME, TRAJECTORY_SPEC
from gsdrive_msgs_py.core.episode import Frame
from gsdrive_msgs_py.core.geometry import arc_length, project_to_polyline, wrap_angle
from gsdrive_msgs_py.core.types import agent_detections, canonical_category
from gsdrive_sim.core.corridor import corridor_polygons
from gsdrive_sim.core.procedural.layout import resample
from gsdrive_sim.core.road_map import OBSTACLE_COLUMNS, Lane, RoadMap
from gsdrive_sim.core.scenario import Scenario, ScenarioConfig, signed_curvature
from gsdrive_sim.core.scenario_json import (  # re-exported: callers import them from here
    LOG_SCENARIO_FORMAT,
    LOG_SCENARIO_VERSION,
    METADATA_KEY,
    attach_log_scenario,
    check_scenario,
    road_map_from_json,
    road_map_to_json,
    scenario_from_json,
    scenario_to_json,
)

__all__ = [
    'LOG_SCENARIO_FORMAT',
    'LOG_SCENARIO_SEED',
    'LOG_SCENARIO_VERSION',
    'METADATA_KEY',
    'LogScenarioOptions',
    'agent_category',
    'attach_log_scenario',
    'check_scenario',
    'corridor_polygons',
    'log_road_map',
    'road_map_from_json',
    'road_map_to_json',
    'scenario_from_frames',
    'scenario_from_json',
    'scenario_to_json',
]

logger = logging.getLogger(__name__)

# The seed of every log scenario: none (procedural seeds are >= 0).
LOG_SCENARIO_SEED = -1

_ROUTE_SPACING_M = 1.0  # as procedural routes
_SPAWN_SPACING_M = 10.0  # as procedural spawn points
_SPAWN_END_MARGIN_M = 4.0
_EGO_PATH_MIN_STEP_M = 1.0  # thinning of the ego path used as a route
_AGENT_PATH_MIN_STEP_M = 0.5  # thinning of a moving agent's centres
_STEER_MIN_SPEED_MPS = 1.0  # below, the initial steer comes from the route's curvature


@dataclass(frozen=True)
class LogScenarioOptions:
    """How a logged episode becomes a scenario (see the module docstring).

    Attributes:
        lane_width_m: Width of the lane along the route [m].
        corridor_half_width_m: Half-width of the drivable corridor around the route and
            the ego path [m].
        corridor_resolution_m: Cell of the raster the corridor polygon is traced from [m].
        raster_resolution_m: Cell of the road map's drivable raster [m].
        route_behind_m: Route kept (or added) behind the first ego pose [m].
        route_ahead_m: Route kept (or added) past the last ego pose [m].
        dt_tolerance_s: Largest deviation of a frame interval from TRAJECTORY_SPEC.dt_s [s]
            (a nuScenes keyframe interval may be one 20 Hz LiDAR sweep, 0.05 s, off).
        static_motion_m: A track that never gets farther than this from its first centre
            is static [m].
        static_path_ahead_m: Length of a static agent's path ahead of its centre [m].
        agent_path_ahead_m: Straight extension of a moving agent's path past its last
            centre [m].
        time_limit_slack_steps: Steps the ego gets beyond the expert log.
    """

    lane_width_m: float = 3.5
    corridor_half_width_m: float = 5.25
    corridor_resolution_m: float = 0.1
    raster_resolution_m: float = 0.1
    route_behind_m: float = 20.0
    route_ahead_m: float = 40.0
    dt_tolerance_s: float = 0.06
    static_motion_m: float = 1.0
    static_path_ahead_m: float = 10.0
    agent_path_ahead_m: float = 30.0
    time_limit_slack_steps: int = 0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == 'time_limit_slack_steps':
                if value < 0:
                    raise ValueError(f'time_limit_slack_steps must be >= 0, got {value}')
            elif not (math.isfinite(value) and value > 0):
                raise ValueError(f'{f.name} must be finite and > 0, got {value}')
        if self.corridor_half_width_m < 0.5 * self.lane_width_m:
            raise ValueError(
                f'corridor_half_width_m {self.corridor_half_width_m} must hold '
                f'the lane (>= lane_width_m / 2 = {0.5 * self.lane_width_m})'
            )
        if self.dt_tolerance_s >= 0.5 * TRAJECTORY_SPEC.dt_s:
            raise ValueError(
                f'dt_tolerance_s must be < {0.5 * TRAJECTORY_SPEC.dt_s}, got {self.dt_tolerance_s}'
            )


def agent_category(name: str) -> str:
    """The log scenario category of a detection category ('van' -> 'car', 'trailer' ->
    'other'): the contract's `canonical_category`."""
    return canonical_category(name)


# --- frames -> scenario -----------------------------------------------------------------------


def scenario_from_frames(
    frames: Sequence[Frame],
    config: ScenarioConfig | None = None,
    options: LogScenarioOptions | None = None,
) -> Scenario:
    """The scenario of a logged episode (see the module docstring).

    Args:
        frames: T + 1 >= 2 frames of one episode (`EpisodeReader`), TRAJECTORY_SPEC.dt_s
            apart, each with odometry; detections in the ego frame.
        config: Vehicle, IDM and agent mode of the scenario (default `ScenarioConfig()`).
        options: How the route, agents and map are made.

    Returns:
        The scenario: A agents (the track ids in ascending order), logs of T + 1 rows.

    Raises:
        ValueError: fewer than 2 frames, frames of several episodes, a frame without
            odometry, frames not dt apart, detections not in the ego frame or a track id
            twice in one frame.
    """
    config = ScenarioConfig() if config is None else config
    opt = LogScenarioOptions() if options is None else options
    # The sim's static map obstacles (`agent_detections`) are not agents.
    frames = [dataclasses.replace(f, detections=agent_detections(f.detections)) for f in frames]
    _check_frames(frames, opt)
    ego = np.array(
        [(f.ego.x_m, f.ego.y_m, f.ego.yaw_rad, f.ego.speed_mps) for f in frames], dtype=np.float64
    )  # [T + 1, 4]
    ego_xy = ego[:, :2]
    route_src = next((f.route.points_xy for f in frames if f.route is not None), None)
    if route_src is None:
        path = _thin(ego_xy, _EGO_PATH_MIN_STEP_M)
        yaw_end = ego[-1, 2]
        if len(path) < 2 or arc_length(path)[-1] < _EGO_PATH_MIN_STEP_M:
            path, yaw_end = ego_xy[:1], ego[0, 2]  # (nearly) standing: its first heading
        base = _dedupe(
            np.concatenate(
                [
                    path[:1] - opt.route_behind_m * _heading(ego[0, 2]),
                    path,
                    path[-1:] + opt.route_ahead_m * _heading(yaw_end),
                ]
            )
        )
    else:
        base = _dedupe(np.asarray(route_src, dtype=np.float64))
        if base.shape[0] < 2:
            raise ValueError(f'the logged route has {base.shape[0]} distinct points')
    base_s = _project_sequence(base, ego_xy)
    route = _cut_route(
        base, float(base_s[0]) - opt.route_behind_m, float(base_s[-1]) + opt.route_ahead_m
    )
    route_s = _project_sequence(route, ego_xy)
    t_last = len(frames) - 1
    goal_s = max(float(route_s[-1]) - 0.5, float(route_s[0]) + 0.5)
    road_map = log_road_map(route, ego_xy, opt)
    agents = _agents(frames, opt)
    veh = config.vehicle
    steer0 = _initial_steer(
        frames[0], route, float(route_s[0]), veh.wheelbase_m, veh.max_steer_rad
    )
    scenario = Scenario(
        seed=LOG_SCENARIO_SEED,
        config=config,
        road_map=road_map,
        agent_ids=agents.ids,
        agent_categories=agents.categories,
        agent_sizes=agents.sizes,
        agent_paths=agents.paths,
        agent_desired_speed_mps=agents.desired_speed_mps,
        log_s_m=agents.s_m,
        log_speed_mps=agents.speed_mps,
        log_pose=agents.pose,
        log_valid=agents.valid,
        ego_log=ego,
        ego_route_s_m=route_s,
        ego_initial_steer_rad=steer0,
        ego_desired_speed_mps=float(max(ego[:, 3].max(), 0.0)),
        route_xy=route,
        route_start_s_m=float(route_s[0]),
        goal_s_m=goal_s,
        expert_steps=t_last,
        time_limit_steps=t_last + opt.time_limit_slack_steps,
        removed_agents=(),
    )
    check_scenario(scenario)
    logger.debug(
        'log scenario: %d steps, %d agents, route %.1f m',
        t_last,
        scenario.num_agents,
        float(scenario.route_s_m[-1]),
    )
    return scenario


def _check_frames(frames: list[Frame], opt: LogScenarioOptions) -> None:
    if len(frames) < 2:
        raise ValueError(f'a log scenario needs at least 2 frames, got {len(frames)}')
    episodes = sorted({f.episode_index for f in frames})
    if len(episodes) > 1:
        raise ValueError(f'frames come from several episodes {episodes}; pass one episode')
    missing = [k for k, f in enumerate(frames) if f.ego is None]
    if missing:
        raise ValueError(
            f'frames {missing[:10]} (of {len(frames)}) have no odometry: the '
            'expert log needs the ego pose of every frame'
        )
    stamps = np.array([f.stamp_ns for f in frames], dtype=np.int64)
    dt = np.diff(stamps) * 1e-9
    bad = np.flatnonzero(np.abs(dt - TRAJECTORY_SPEC.dt_s) > opt.dt_tolerance_s)
    if bad.size:
        k = int(bad[0])
        raise ValueError(
            f'frames must be {TRAJECTORY_SPEC.dt_s} s apart (+- '
            f'{opt.dt_tolerance_s} s), the sim step; frame {k} -> {k + 1} is '
            f'{dt[k]:.3f} s apart ({bad.size} bad intervals)'
        )
    for k, f in enumerate(frames):
        det = f.detections
        if len(det) and det.frame_id != EGO_FRAME:
            raise ValueError(
                f'frame {k}: detections are in frame {det.frame_id!r}, not the '
                f'ego frame {EGO_FRAME!r}'
            )
        ids, counts = np.unique(det.track_id, return_counts=True)
        if (counts > 1).any():
            raise ValueError(
                f'frame {k}: track ids {ids[counts > 1].tolist()} appear more than once'
            )


class _Agents(NamedTuple):
    """The agents of a log: A tracks, T + 1 rows (the `Scenario` fields of the same names)."""

    ids: tuple[str, ...]
    categories: tuple[str, ...]
    sizes: np.ndarray  # [A, 3]
    paths: tuple[np.ndarray, ...]  # A x [P_i, 2]
    desired_speed_mps: np.ndarray  # [A]
    s_m: np.ndarray  # [T + 1, A]
    speed_mps: np.ndarray  # [T + 1, A]
    pose: np.ndarray  # [T + 1, A, 3]
    valid: np.ndarray  # [T + 1, A] bool


def _agents(frames: list[Frame], opt: LogScenarioOptions) -> _Agents:
    """Per-track logs, sizes, categories and paths (agent i = i-th track id)."""
    n_rows = len(frames)
    track_ids = sorted({int(t) for f in frames for t in f.detections.track_id})
    index = {tid: i for i, tid in enumerate(track_ids)}
    n = len(track_ids)
    pose = np.zeros((n_rows, n, 3))
    valid = np.zeros((n_rows, n), dtype=bool)
    sizes: list[list[np.ndarray]] = [[] for _ in range(n)]
    cats: list[list[str]] = [[] for _ in range(n)]
    for t, f in enumerate(frames):
        det = f.detections
        if not len(det):
            continue
        c, s = math.cos(f.ego.yaw_rad), math.sin(f.ego.yaw_rad)
        cx, cy = det.center_m[:, 0], det.center_m[:, 1]
        cols = np.array([index[int(tid)] for tid in det.track_id])
        pose[t, cols, 0] = f.ego.x_m + c * cx - s * cy
        pose[t, cols, 1] = f.ego.y_m + s * cx + c * cy
        pose[t, cols, 2] = wrap_angle(f.ego.yaw_rad + det.yaw_rad)
        valid[t, cols] = True
        for j, col in enumerate(cols):
            sizes[col].append(det.size_m[j])
            cats[col].append(det.category[j])
    log_s = np.zeros((n_rows, n))
    speed = np.zeros((n_rows, n))
    paths, v0 = [], np.zeros(n)
    for i in range(n):
        rows = np.flatnonzero(valid[:, i])
        path, s_rows = _agent_path(pose[rows, i], opt)
        paths.append(path)
        log_s[rows, i] = s_rows
        log_s[:, i] = _hold(log_s[:, i], valid[:, i])
        speed[rows, i] = _run_rates(s_rows, rows)
        v0[i] = max(float(speed[:, i].max()), 0.1)
    hidden = 1e6 + 100.0 * np.arange(n)  # as agents.hidden_pose
    pose[..., 0] = np.where(valid, pose[..., 0], hidden[None])
    pose[..., 1:] = np.where(valid[..., None], pose[..., 1:], 0.0)
    return _Agents(
        ids=tuple(f'track_{tid}' for tid in track_ids),
        categories=tuple(agent_category(Counter(c).most_common(1)[0][0]) for c in cats),
        sizes=np.array([np.median(np.stack(s), axis=0) for s in sizes], dtype=np.float64).reshape(
            n, 3
        ),
        paths=tuple(paths),
        desired_speed_mps=v0,
        s_m=log_s,
        speed_mps=speed,
        pose=pose,
        valid=valid,
    )


def _agent_path(
    pose: np.ndarray,  # [K, 3] world (x, y, yaw) of the detections, K >= 1
    opt: LogScenarioOptions,
) -> tuple[np.ndarray, np.ndarray]:  # [P, 2], [K]
    """An agent's path polyline and the arc length of each detection on it."""
    xy = pose[:, :2]
    if np.linalg.norm(xy - xy[0], axis=1).max() <= opt.static_motion_m:
        centre = np.median(xy, axis=0)
        yaw = float(np.angle(np.exp(1j * pose[:, 2]).mean()))  # circular mean
        h = np.array([math.cos(yaw), math.sin(yaw)])
        path = np.stack([centre - h, centre + opt.static_path_ahead_m * h])
    else:
        pts = _thin(xy, _AGENT_PATH_MIN_STEP_M)
        d = pts[-1] - pts[-2]
        path = np.concatenate([pts, pts[-1:] + opt.agent_path_ahead_m * d / np.linalg.norm(d)])
    # The path runs through the centres in order: a centre projects near its own vertex.
    return path, _project_sequence(path, xy, ahead_m=math.inf)


def _run_rates(
    s: np.ndarray,  # [K] arc lengths at the detected rows
    rows: np.ndarray,  # [K] their row indices (increasing)
) -> np.ndarray:  # [K] speed [m/s], >= 0
    """ds/dt within each run of consecutive rows (central inside, one-sided at the ends)."""
    out = np.zeros(len(s))
    dt = TRAJECTORY_SPEC.dt_s
    breaks = np.flatnonzero(np.diff(rows) != 1) + 1
    for run in np.split(np.arange(len(s)), breaks):
        if len(run) >= 2:
            out[run] = np.gradient(s[run], dt)
    return np.maximum(out, 0.0)


def _hold(values: np.ndarray, valid: np.ndarray) -> np.ndarray:  # [T + 1] -> [T + 1]
    """Rows where `valid` is False take the last valid row's value before them (rows
    before the first valid one take its value): a hidden agent stays where it was seen."""
    if not valid.any():
        return values
    idx = np.where(valid, np.arange(len(values)), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = int(np.flatnonzero(valid)[0])
    return values[idx]


def _initial_steer(
    frame: Frame, route: np.ndarray, s_m: float, wheelbase_m: float, max_steer_rad: float
) -> float:
    """Steering at t = 0: from the odometry's yaw rate and speed (kinematic bicycle, what
    the sim's odometry publishes), else (slower than 1 m/s) from the route's curvature."""
    ego = frame.ego
    if abs(ego.speed_mps) >= _STEER_MIN_SPEED_MPS:
        kappa = ego.yaw_rate_rps / ego.speed_mps
    else:
        kappa = signed_curvature(route, s_m)
    return float(np.clip(math.atan(wheelbase_m * kappa), -max_steer_rad, max_steer_rad))


# --- polylines ----------------------------------------------------------------------------


def _heading(yaw_rad: float) -> np.ndarray:  # [1, 2]
    return np.array([[math.cos(yaw_rad), math.sin(yaw_rad)]])


def _dedupe(poly: np.ndarray, eps_m: float = 1e-6) -> np.ndarray:  # [P, 2] -> [Q, 2]
    """Drop points within eps of the previous kept one."""
    return _thin(poly, eps_m)


def _thin(points: np.ndarray, min_step_m: float) -> np.ndarray:  # [P, 2] -> [Q, 2]
    """Keep points at least `min_step_m` from the previous kept one; both ends stay (the
    last point replaces the last kept one when it is closer than that to it)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return pts
    kept = [pts[0]]
    for p in pts[1:]:
        if np.linalg.norm(p - kept[-1]) >= min_step_m:
            kept.append(p)
    last = pts[-1]
    if np.linalg.norm(last - kept[-1]) > 0.0:
        if len(kept) >= 2:
            kept[-1] = last
        elif np.linalg.norm(last - kept[0]) > 1e-6:
            kept.append(last)
    return np.array(kept)


def _project_sequence(
    poly: np.ndarray,  # [P, 2], P >= 2
    xy: np.ndarray,  # [N, 2] points in driving order
    back_m: float = 5.0,
    ahead_m: float = 40.0,
) -> np.ndarray:  # [N] arc lengths [m]
    """Arc lengths of points on a polyline: the first the nearest foot point anywhere, each
    next one the nearest among segments starting in [s_prev - back, s_prev + ahead] (as the
    simulator projects the ego on its route), so a route that passes near itself does not
    make the arc length jump."""
    a, d = poly[:-1], np.diff(poly, axis=0)  # [S, 2]
    len2 = np.maximum((d * d).sum(1), 1e-12)
    seg_len, seg_s = np.sqrt(len2), arc_length(poly)[:-1]
    out = np.zeros(len(xy))
    prev = None
    for k in range(len(xy)):
        s, _ = project_to_polyline(
            xy[k : k + 1],
            a,
            d,
            len2,
            seg_len,
            seg_s,
            None if prev is None else np.array([prev]),
            back_m,
            ahead_m,
        )
        out[k] = prev = float(s[0])
    return out


def _cut_route(base: np.ndarray, s_lo: float, s_hi: float) -> np.ndarray:  # [R, 2]
    """The part [s_lo, s_hi] of a polyline, extended straight along its end segments where
    it is shorter, resampled at ~1 m (both ends kept)."""
    s = arc_length(base)
    inner = base[(s > s_lo) & (s < s_hi)]
    start, end = _point_at(base, s, s_lo), _point_at(base, s, s_hi)
    pts = _dedupe(np.concatenate([start[None], inner, end[None]]))
    route = resample(pts, _ROUTE_SPACING_M)
    return _dedupe(route)


def _point_at(poly: np.ndarray, s: np.ndarray, s_q: float) -> np.ndarray:  # [2]
    """The point at arc length s_q, straight along the end segments beyond the ends."""
    if s_q <= 0.0:
        d = poly[1] - poly[0]
        return poly[0] + s_q * d / np.linalg.norm(d)
    if s_q >= s[-1]:
        d = poly[-1] - poly[-2]
        return poly[-1] + (s_q - s[-1]) * d / np.linalg.norm(d)
    return np.array([np.interp(s_q, s, poly[:, 0]), np.interp(s_q, s, poly[:, 1])])


# --- the road map -------------------------------------------------------------------------


def log_road_map(
    route: np.ndarray,  # [R, 2] world [m]
    ego_xy: np.ndarray,  # [T + 1, 2] the expert's rear axle [m]
    options: LogScenarioOptions | None = None,
) -> RoadMap:
    """The road map of a log scenario: one lane along the route, a corridor drivable area
    around the route and the ego path, no obstacles, spawn points on the lane.

    Args:
        route: The route polyline (>= 2 distinct points).
        ego_xy: The ego path.
        options: Widths and resolutions.

    Returns:
        The RoadMap (see the module docstring).
    """
    opt = LogScenarioOptions() if options is None else options
    route = np.asarray(route, dtype=np.float64)
    lane = Lane(0, 0, route, opt.lane_width_m)
    polygons = corridor_polygons(
        [route, np.asarray(ego_xy, dtype=np.float64)],
        opt.corridor_half_width_m,
        opt.corridor_resolution_m,
    )
    spawn, spawn_s = [], []
    c = lane.centreline
    s_all = arc_length(c)
    heads = lane.headings()
    for s in np.arange(_SPAWN_END_MARGIN_M, s_all[-1] - _SPAWN_END_MARGIN_M, _SPAWN_SPACING_M):
        k = int(np.clip(np.searchsorted(s_all, s, side='right') - 1, 0, len(c) - 2))
        p = _point_at(c, s_all, float(s))
        spawn.append((p[0], p[1], heads[k]))
        spawn_s.append(s)
    return RoadMap(
        tuple(polygons),
        (lane,),
        np.zeros((0, len(OBSTACLE_COLUMNS))),
        (),
        np.array(spawn, dtype=np.float64).reshape(-1, 3),
        np.zeros(len(spawn), dtype=np.int64),
        np.array(spawn_s, dtype=np.float64),
        opt.raster_resolution_m,
    )
