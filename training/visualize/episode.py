"""What a picture of an episode is drawn from: plain numpy arrays in the world frame (the
map frame, x east, y north, metres), built from a simulated episode
(`episode_arrays_from_trace`) or from a recorded one (`episode_arrays_from_log`, with
`track_boxes` and `boxes_ego_to_world` for the detections of an MCAP), so both are drawn
alike.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from gsdrive_sim.core.drive import EpisodeTrace
from gsdrive_sim.core.dynamics import VehicleParams
from gsdrive_sim.core.road_map import RoadMap, box_corners
from gsdrive_sim.core.scenario import Scenario
from training.driving_metrics import EpisodeLog

# The events that fail an episode (`gsdrive_sim.core.sim.EPISODE_EVENTS`) -> marker label.
FAILURE_LABELS: dict[str, str] = {
    'collided_dynamic': 'collision',
    'collided_static': 'collision (static)',
    'off_road': 'off road',
    'deviated': 'off route',
    'wrong_way': 'wrong way',
}


# --- inputs -----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class MapArrays:
    """The static layer of a bird's-eye view (world frame, metres).

    Attributes:
        drivable_polygons: Simple polygons [V_i, 2] whose union is the drivable area.
        lane_centrelines: Lane centrelines [P_i, 2] (driving direction).
        lane_in_junction: [L] bool, True for connector lanes inside junctions (not dashed).
        obstacle_boxes: [O, 5] static obstacles (cx, cy, length, width, yaw).
    """

    drivable_polygons: tuple[np.ndarray, ...]
    lane_centrelines: tuple[np.ndarray, ...] = ()
    lane_in_junction: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    obstacle_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))

    def __post_init__(self) -> None:
        polys = tuple(np.asarray(p, dtype=np.float64) for p in self.drivable_polygons)
        for i, p in enumerate(polys):
            if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
                raise ValueError(f'drivable polygon {i} must be [V >= 3, 2], got {list(p.shape)}')
        lanes = tuple(np.asarray(c, dtype=np.float64) for c in self.lane_centrelines)
        for i, c in enumerate(lanes):
            if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2:
                raise ValueError(f'lane centreline {i} must be [P >= 2, 2], got {list(c.shape)}')
        junction = np.asarray(self.lane_in_junction, dtype=bool).reshape(-1)
        if junction.size == 0:
            junction = np.zeros(len(lanes), dtype=bool)
        if junction.shape != (len(lanes),):
            raise ValueError(
                f'lane_in_junction must be [{len(lanes)}], got {list(junction.shape)}'
            )
        obs = np.asarray(self.obstacle_boxes, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != 5:
            raise ValueError(f'obstacle_boxes must be [O, 5], got {list(obs.shape)}')
        object.__setattr__(self, 'drivable_polygons', polys)
        object.__setattr__(self, 'lane_centrelines', lanes)
        object.__setattr__(self, 'lane_in_junction', junction)
        object.__setattr__(self, 'obstacle_boxes', obs)


@dataclass(frozen=True)
class BevEvent:
    """Where an episode failed, for a marker.

    Attributes:
        label: Text next to the marker ('collision', 'off road', ...).
        xy_m: World position of the marker [m].
        t_index: Sample index at which it happened (agents are drawn then by default).
    """

    label: str
    xy_m: tuple[float, float]
    t_index: int


@dataclass(frozen=True, eq=False)
class EpisodeArrays:
    """One episode for drawing: T samples at the step rate, world frame.

    Attributes:
        ego_xy_m: [T, 2] rear-axle position (what odometry and `EpisodeTrace` hold).
        ego_yaw_rad: [T] heading.
        speed_mps: [T] signed speed (the path's colour).
        route_xy: [R, 2] the route polyline, R >= 2.
        agent_boxes: [T, A, 5] agent footprints (cx, cy, length, width, yaw) per sample, or
            None (no agents drawn).
        agent_valid: [T, A] bool, which boxes exist (None: all of them).
        event: The failure marker, or None.
        goal_xy_m: Where the route counts as complete (a green flag), or None.
        ego_size_m: (length, width) of the ego box [m].
        ego_box_offset_m: Rear axle to the box centre along the heading [m].
        dt_s: Sample spacing [s] (for the video's clock).
    """

    ego_xy_m: np.ndarray  # [T, 2]
    ego_yaw_rad: np.ndarray  # [T]
    speed_mps: np.ndarray  # [T]
    route_xy: np.ndarray  # [R, 2]
    agent_boxes: np.ndarray | None = None  # [T, A, 5]
    agent_valid: np.ndarray | None = None  # [T, A]
    event: BevEvent | None = None
    goal_xy_m: tuple[float, float] | None = None
    ego_size_m: tuple[float, float] = (VehicleParams().length_m, VehicleParams().width_m)
    ego_box_offset_m: float = VehicleParams().box_offset_m
    dt_s: float = 0.5

    def __post_init__(self) -> None:
        xy = np.asarray(self.ego_xy_m, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 1:
            raise ValueError(f'ego_xy_m must be [T >= 1, 2], got {list(xy.shape)}')
        n = xy.shape[0]
        yaw = np.asarray(self.ego_yaw_rad, dtype=np.float64).reshape(-1)
        speed = np.asarray(self.speed_mps, dtype=np.float64).reshape(-1)
        if yaw.shape != (n,) or speed.shape != (n,):
            raise ValueError(
                f'ego_yaw_rad and speed_mps must be [{n}], got '
                f'{list(yaw.shape)} and {list(speed.shape)}'
            )
        if not (np.isfinite(xy).all() and np.isfinite(yaw).all() and np.isfinite(speed).all()):
            raise ValueError('the ego path has NaN/inf')
        route = np.asarray(self.route_xy, dtype=np.float64)
        if route.ndim != 2 or route.shape[1] != 2 or route.shape[0] < 2:
            raise ValueError(f'route_xy must be [R >= 2, 2], got {list(route.shape)}')
        set_ = object.__setattr__
        set_(self, 'ego_xy_m', xy)
        set_(self, 'ego_yaw_rad', yaw)
        set_(self, 'speed_mps', speed)
        set_(self, 'route_xy', route)
        if self.agent_boxes is not None:
            boxes = np.asarray(self.agent_boxes, dtype=np.float64)
            if boxes.ndim != 3 or boxes.shape[0] != n or boxes.shape[2] != 5:
                raise ValueError(f'agent_boxes must be [{n}, A, 5], got {list(boxes.shape)}')
            valid = (
                np.ones(boxes.shape[:2], dtype=bool)
                if self.agent_valid is None
                else np.asarray(self.agent_valid, dtype=bool)
            )
            if valid.shape != boxes.shape[:2]:
                raise ValueError(
                    f'agent_valid must be {list(boxes.shape[:2])}, got {list(valid.shape)}'
                )
            set_(self, 'agent_boxes', boxes)
            set_(self, 'agent_valid', valid & np.isfinite(boxes).all(-1))
        if self.event is not None and not 0 <= self.event.t_index < n:
            raise ValueError(f'event t_index {self.event.t_index} outside 0..{n - 1}')

    @property
    def num_steps(self) -> int:
        """Samples T."""
        return self.ego_xy_m.shape[0]

    def ego_box(self, t_index: int) -> np.ndarray:  # [5]
        """The ego footprint (cx, cy, length, width, yaw) at a sample."""
        x, y = self.ego_xy_m[t_index]
        yaw = float(self.ego_yaw_rad[t_index])
        off = self.ego_box_offset_m
        return np.array(
            [
                x + off * math.cos(yaw),
                y + off * math.sin(yaw),
                self.ego_size_m[0],
                self.ego_size_m[1],
                yaw,
            ]
        )


# --- from the simulator and from logs ---------------------------------------------------------


def map_arrays(road_map: RoadMap) -> MapArrays:
    """The drawable layer of a road map."""
    obs = road_map.obstacles
    return MapArrays(
        drivable_polygons=road_map.drivable_polygons,
        lane_centrelines=tuple(ln.centreline for ln in road_map.lanes),
        lane_in_junction=np.array([ln.in_junction for ln in road_map.lanes], dtype=bool),
        obstacle_boxes=np.stack(
            [obs[:, 0], obs[:, 1], obs[:, 3], obs[:, 4], obs[:, 6]], axis=1
        ).reshape(-1, 5),
    )


def scenario_agent_boxes(
    scenario: Scenario,
    t_indices: np.ndarray,  # [T] int
) -> tuple[np.ndarray, np.ndarray]:  # [T, A, 5], [T, A] bool
    """The agents' logged boxes at sim steps (clamped to the log's length).

    This is where the log-replay simulator puts them. With reactive agents the simulator
    moves them off the log, and `EpisodeTrace` does not keep agent states: the boxes drawn
    from a trace are then still the log's.
    """
    t = np.clip(np.asarray(t_indices, dtype=np.int64), 0, scenario.log_steps)
    pose = scenario.log_pose[t]  # [T, A, 3]
    sizes = np.broadcast_to(scenario.agent_sizes[None, :, :2], pose.shape[:2] + (2,))
    boxes = np.concatenate([pose[..., :2], sizes, pose[..., 2:3]], axis=-1)
    return boxes, scenario.log_valid[t].astype(bool)


def failure_event(
    outcome: str,
    episode: EpisodeArrays,
    t_index: int,
    map_: MapArrays | None = None,
    road_map: RoadMap | None = None,
) -> BevEvent | None:
    """The marker of a failed episode (None for 'route_complete', 'time_limit', ...).

    It sits between the ego box and the nearest agent (a collision) or obstacle (a static
    collision), on the ego corners off the road (off road, when `road_map` is given), else
    at the ego box centre, at sample t_index.
    """
    label = FAILURE_LABELS.get(outcome)
    if label is None:
        return None
    box = episode.ego_box(t_index)
    xy = box[:2]
    others = None
    if outcome == 'collided_dynamic' and episode.agent_boxes is not None:
        assert episode.agent_valid is not None
        others = episode.agent_boxes[t_index, episode.agent_valid[t_index], :2]
    elif outcome == 'collided_static' and map_ is not None:
        others = map_.obstacle_boxes[:, :2]
    if others is not None and others.shape[0]:
        near = others[np.argmin(np.linalg.norm(others - xy, axis=1))]
        if np.linalg.norm(near - xy) < 10.0:
            xy = 0.5 * (xy + near)
    if outcome == 'off_road' and road_map is not None:
        corners = box_corners(box[None, :2], box[None, 2], box[None, 3], box[None, 4])[0]
        off = ~road_map.is_drivable(corners)
        if off.any():
            xy = corners[off].mean(0)
    return BevEvent(label, (float(xy[0]), float(xy[1])), int(t_index))


def episode_arrays_from_trace(scenario: Scenario, trace: EpisodeTrace) -> EpisodeArrays:
    """A simulated episode as drawing arrays: the trace's ego, the scenario's agents.

    `EpisodeTrace` keeps the ego and not the agents, so the agent boxes are the scenario's
    log at the trace's steps (exact for log replay; for reactive agents the boxes shown are
    the log's, not where the simulator moved them). The failure marker comes from the
    trace's outcome at its last sample; the goal flag is the route at `goal_s_m`.
    """
    n = trace.t_s.shape[0]
    boxes, valid = scenario_agent_boxes(scenario, np.arange(n))
    route = np.asarray(trace.route_xy, dtype=np.float64)
    s = scenario.route_s_m
    goal = (
        float(np.interp(scenario.goal_s_m, s, route[:, 0])),
        float(np.interp(scenario.goal_s_m, s, route[:, 1])),
    )
    veh = scenario.config.vehicle
    dt = float(trace.t_s[1] - trace.t_s[0]) if n > 1 else 0.5
    episode = EpisodeArrays(
        ego_xy_m=np.stack([trace.x_m, trace.y_m], axis=1),
        ego_yaw_rad=trace.yaw_rad,
        speed_mps=trace.speed_mps,
        route_xy=route,
        agent_boxes=boxes,
        agent_valid=valid,
        goal_xy_m=goal,
        ego_size_m=(veh.length_m, veh.width_m),
        ego_box_offset_m=veh.box_offset_m,
        dt_s=dt,
    )
    event = failure_event(
        trace.outcome, episode, n - 1, map_arrays(scenario.road_map), scenario.road_map
    )
    return replace(episode, event=event)


def episode_arrays_from_log(
    log: EpisodeLog,
    route_xy: np.ndarray | None = None,
    agent_boxes: np.ndarray | None = None,
    agent_valid: np.ndarray | None = None,
    vehicle: VehicleParams | None = None,
) -> EpisodeArrays:
    """An `EpisodeLog` (e.g. `episode_log_from_mcap`) as drawing arrays.

    Args:
        log: The ego's samples and events.
        route_xy: [R, 2] the route (default the log's).
        agent_boxes: [T, A, 5] world boxes per sample (`track_boxes`), or None.
        agent_valid: [T, A] bool.
        vehicle: The ego's box (default `VehicleParams()`).

    The failure marker is at the ego box after the first transition that collided or left
    the road (the log's `off_road` may include leaving the route).
    """
    route = log.route_xy if route_xy is None else route_xy
    vehicle = VehicleParams() if vehicle is None else vehicle
    if route is None:
        raise ValueError('the log has no route: pass route_xy')
    n = log.t_s.shape[0]
    episode = EpisodeArrays(
        ego_xy_m=np.stack([log.x_m, log.y_m], axis=1),
        ego_yaw_rad=log.yaw_rad,
        speed_mps=log.speed_mps,
        route_xy=route,
        agent_boxes=agent_boxes,
        agent_valid=agent_valid,
        ego_size_m=(vehicle.length_m, vehicle.width_m),
        ego_box_offset_m=vehicle.box_offset_m,
        dt_s=float(np.median(np.diff(log.t_s))) if n > 1 else 0.5,
    )
    for name, outcome in (('collided', 'collided_dynamic'), ('off_road', 'off_road')):
        flags = getattr(log, name)
        if flags is not None and flags.ndim == 1 and flags.any():
            t = int(np.argmax(flags)) + 1
            return replace(episode, event=failure_event(outcome, episode, t))
    return episode


def boxes_ego_to_world(
    center_xy_m: np.ndarray,  # [N, 2] ego frame
    size_lw_m: np.ndarray,  # [N, 2] (length, width)
    yaw_rad: np.ndarray,  # [N] ego frame
    ego_xy_m: np.ndarray,  # [2] world, rear axle
    ego_yaw_rad: float,
) -> np.ndarray:  # [N, 5] world boxes
    """Detections (ego frame) as world footprints (cx, cy, length, width, yaw)."""
    c, s = math.cos(ego_yaw_rad), math.sin(ego_yaw_rad)
    p = np.asarray(center_xy_m, dtype=np.float64).reshape(-1, 2)
    x = ego_xy_m[0] + c * p[:, 0] - s * p[:, 1]
    y = ego_xy_m[1] + s * p[:, 0] + c * p[:, 1]
    lw = np.asarray(size_lw_m, dtype=np.float64).reshape(-1, 2)
    return np.stack(
        [x, y, lw[:, 0], lw[:, 1], np.asarray(yaw_rad).reshape(-1) + ego_yaw_rad], axis=1
    )


def track_boxes(
    frames: Sequence[tuple[np.ndarray, np.ndarray]],  # T x ([N_t], [N_t, 5])
) -> tuple[np.ndarray, np.ndarray]:  # [T, A, 5], [T, A] bool
    """Per-frame detections (track ids, world boxes) as one array per track id.

    Tracks are the sorted union of the ids; a track absent from a frame is invalid there.
    """
    ids = sorted({int(i) for track_ids, _ in frames for i in np.asarray(track_ids).ravel()})
    col = {tid: k for k, tid in enumerate(ids)}
    boxes = np.full((len(frames), len(ids), 5), np.nan)
    valid = np.zeros((len(frames), len(ids)), dtype=bool)
    for t, (track_ids, b) in enumerate(frames):
        b = np.asarray(b, dtype=np.float64).reshape(-1, 5)
        for tid, row in zip(np.asarray(track_ids).ravel(), b, strict=True):
            boxes[t, col[int(tid)]] = row
            valid[t, col[int(tid)]] = True
    return boxes, valid


def trace_title(scenario: Scenario, trace: EpisodeTrace, method: str) -> str:
    """A title line: scene, method, outcome and the numbers success depends on."""
    s = scenario.route_s_m
    route = trace.route_xy
    start = int(np.argmin(np.linalg.norm(route - [trace.x_m[0], trace.y_m[0]], axis=1)))
    end = int(np.argmin(np.linalg.norm(route - [trace.x_m[-1], trace.y_m[-1]], axis=1)))
    goal = scenario.goal_s_m - s[start]
    progress = s[end] - s[start]
    return (
        f'seed {scenario.seed}  |  {method}  |  {trace.outcome}  |  '
        f'{trace.t_s.shape[0] - 1} steps ({trace.t_s[-1]:.1f} s of '
        f'{scenario.time_limit_steps * (trace.t_s[1] - trace.t_s[0]):.0f})  |  '
        f'progress {progress:.0f} / {goal:.0f} m  |  mean speed '
        f'{trace.speed_mps.mean():.1f} m/s  |  return {trace.episode_return:.2f}'
    )
