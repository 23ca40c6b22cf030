"""Pure data types that travel between simulator, policy, recorder and trainers.

Every type validates itself on construction (shapes, finiteness), so a malformed value is
rejected where it is made, not three nodes later. Stamps are integer nanoseconds
(`stamp_ns`); frames are ROS frame ids; units are SI.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gsdrive_msgs_py.core.anchors import AnchorGrid, check_grid_hash
from gsdrive_msgs_py.core.names import EGO_FRAME, WORLD_FRAME


def _finite(name: str, arr: np.ndarray) -> None:
    if not np.isfinite(arr).all():
        raise ValueError(f'{name} contains NaN/inf')


def _frozen_array(
    arr: np.ndarray, dtype: type, shape_tail: tuple[int, ...], name: str
) -> np.ndarray:
    out = np.array(arr, dtype=dtype, copy=True)
    if out.ndim != 1 + len(shape_tail) or out.shape[1:] != shape_tail:
        raise ValueError(
            f'{name} must have shape [N, {", ".join(map(str, shape_tail))}], got {list(out.shape)}'
        )
    out.setflags(write=False)
    return out


def _frozen_vector(arr: np.ndarray, dtype: type, n: int, name: str) -> np.ndarray:
    out = np.array(arr, dtype=dtype, copy=True).reshape(-1)
    if out.shape != (n,):
        raise ValueError(f'{name} must have {n} entries, got {out.shape[0]}')
    out.setflags(write=False)
    return out


# The agent categories of the stack's detections (the policy's one-hot, log scenarios,
# markers) and the other spellings met in logs and scenes.
AGENT_CATEGORIES: tuple[str, ...] = (
    'car',
    'truck',
    'bus',
    'pedestrian',
    'bicycle',
    'motorcycle',
    'barrier',
    'cone',
    'other',
)
CATEGORY_ALIASES: dict[str, str] = {
    'parked_car': 'car',
    'van': 'car',
    'cyclist': 'bicycle',
    'traffic_cone': 'cone',
}


# Track ids from here up name static map obstacles (parked cars, cones, barriers, ...):
# the simulator publishes obstacle i of its road map as track STATIC_TRACK_ID_BASE + i,
# with velocity 0, beside its agents (track ids 1 ... A). No agent id reaches this range.
STATIC_TRACK_ID_BASE = 100_000


def is_static_track(track_id: np.ndarray) -> np.ndarray:  # [N] bool
    """Which track ids [N] name static map obstacles (see STATIC_TRACK_ID_BASE)."""
    return np.asarray(track_id, dtype=np.int64) >= STATIC_TRACK_ID_BASE


def canonical_category(name: str) -> str:
    """A detection category in AGENT_CATEGORIES ('van' -> 'car', 'trailer' -> 'other')."""
    name = CATEGORY_ALIASES.get(name, name)
    return name if name in AGENT_CATEGORIES else 'other'


@dataclass(frozen=True, eq=False)
class Detections:
    """Agent boxes at one instant, column-wise.

    Attributes:
        stamp_ns: Observation time [ns].
        frame_id: Frame of every box (the ego frame by default).
        center_m: [N, 3] box centres.
        size_m: [N, 3] length, width, height.
        yaw_rad: [N] heading about +z.
        velocity_mps: [N, 3] velocity of the centre over the ground [m/s], in the axes
            of `frame_id` (not relative to the ego: a parked car reads 0 from a moving
            ego).
        category: N class names.
        track_id: [N] identities, stable within an episode; ids from STATIC_TRACK_ID_BASE
            up are static map obstacles.
        score: [N] confidences in [0, 1].
    """

    stamp_ns: int
    frame_id: str = EGO_FRAME
    center_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    size_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    yaw_rad: np.ndarray = field(default_factory=lambda: np.zeros((0,)))
    velocity_mps: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    category: tuple[str, ...] = ()
    track_id: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.uint32))
    score: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.float32))

    def __post_init__(self) -> None:
        center = _frozen_array(self.center_m, np.float64, (3,), 'center_m')
        n = center.shape[0]
        set_ = object.__setattr__
        set_(self, 'center_m', center)
        set_(self, 'size_m', _frozen_array(self.size_m, np.float64, (3,), 'size_m'))
        set_(self, 'yaw_rad', _frozen_vector(self.yaw_rad, np.float64, n, 'yaw_rad'))
        set_(
            self,
            'velocity_mps',
            _frozen_array(self.velocity_mps, np.float64, (3,), 'velocity_mps'),
        )
        set_(self, 'category', tuple(str(c) for c in self.category))
        set_(self, 'track_id', _frozen_vector(self.track_id, np.uint32, n, 'track_id'))
        set_(self, 'score', _frozen_vector(self.score, np.float32, n, 'score'))
        for name in ('size_m', 'velocity_mps'):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f'{name} has {getattr(self, name).shape[0]} rows, expected {n}')
        if len(self.category) != n:
            raise ValueError(f'category has {len(self.category)} entries, expected {n}')
        for name in ('center_m', 'size_m', 'yaw_rad', 'velocity_mps', 'score'):
            _finite(name, getattr(self, name))
        if (self.size_m < 0).any():
            raise ValueError('box sizes must be non-negative')

    def __len__(self) -> int:
        return self.center_m.shape[0]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Detections):
            return NotImplemented
        return (
            self.stamp_ns == other.stamp_ns
            and self.frame_id == other.frame_id
            and self.category == other.category
            and all(
                np.array_equal(getattr(self, k), getattr(other, k))
                for k in ('center_m', 'size_m', 'yaw_rad', 'velocity_mps', 'track_id', 'score')
            )
        )

    __hash__ = None  # type: ignore[assignment]


def agent_detections(detections: Detections) -> Detections:
    """The detections without the static map obstacles (`is_static_track`): what a consumer
    that models only moving things (actor nodes, log agents) takes; the same object when
    there are none."""
    keep = ~is_static_track(detections.track_id)
    if keep.all():
        return detections
    return Detections(
        detections.stamp_ns,
        detections.frame_id,
        detections.center_m[keep],
        detections.size_m[keep],
        detections.yaw_rad[keep],
        detections.velocity_mps[keep],
        tuple(c for c, k in zip(detections.category, keep, strict=True) if k),
        detections.track_id[keep],
        detections.score[keep],
    )


@dataclass(frozen=True, eq=False)
class MultiModeTrajectory:
    """Candidate futures of the ego, one per mode, in the ego frame at `stamp_ns`.

    Attributes:
        stamp_ns: Stamp of the observation planned on [ns].
        points_xy: [M, T, 2] waypoints (x, y) [m].
        mode_scores: [M] non-negative mode probabilities.
        dt_s: Time between points [s].
        chosen_mode: Index of the mode followed, or -1.
        frame_id: The ego frame.
    """

    stamp_ns: int
    points_xy: np.ndarray
    mode_scores: np.ndarray
    dt_s: float = 0.5
    chosen_mode: int = -1
    frame_id: str = EGO_FRAME

    def __post_init__(self) -> None:
        pts = np.array(self.points_xy, dtype=np.float32, copy=True)
        if pts.ndim != 3 or pts.shape[2] != 2 or pts.shape[0] < 1 or pts.shape[1] < 1:
            raise ValueError(
                f'points_xy must have shape [modes, points, 2], got {list(pts.shape)}'
            )
        scores = _frozen_vector(self.mode_scores, np.float32, pts.shape[0], 'mode_scores')
        _finite('trajectory points_xy', pts)
        _finite('trajectory mode_scores', scores)
        if (scores < 0).any():
            raise ValueError('mode_scores must be non-negative')
        if not (np.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f'dt_s must be positive, got {self.dt_s}')
        if not -1 <= self.chosen_mode < pts.shape[0]:
            raise ValueError(f'chosen_mode {self.chosen_mode} outside [-1, {pts.shape[0]})')
        pts.setflags(write=False)
        object.__setattr__(self, 'points_xy', pts)
        object.__setattr__(self, 'mode_scores', scores)

    @property
    def num_modes(self) -> int:
        return self.points_xy.shape[0]

    @property
    def num_points(self) -> int:
        return self.points_xy.shape[1]

    def best_mode(self) -> int:
        """The chosen mode, or the highest-scoring one when none was chosen."""
        return self.chosen_mode if self.chosen_mode >= 0 else int(self.mode_scores.argmax())

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MultiModeTrajectory):
            return NotImplemented
        return (
            self.stamp_ns == other.stamp_ns
            and self.frame_id == other.frame_id
            and self.dt_s == other.dt_s
            and self.chosen_mode == other.chosen_mode
            and np.array_equal(self.points_xy, other.points_xy)
            and np.array_equal(self.mode_scores, other.mode_scores)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class AnchorAction:
    """One action: an anchor per axis of the grid, i.e. the next waypoint (ego frame).

    Attributes:
        stamp_ns: Stamp of the observation this action answers [ns].
        index_x, index_y: Anchor indices.
        waypoint_x_m, waypoint_y_m: The waypoint those indices name.
        grid_hash: Hash of the anchor grid the indices refer to.
        frame_id: The ego frame.
    """

    stamp_ns: int
    index_x: int
    index_y: int
    waypoint_x_m: float
    waypoint_y_m: float
    grid_hash: str
    frame_id: str = EGO_FRAME

    def __post_init__(self) -> None:
        if not (np.isfinite(self.waypoint_x_m) and np.isfinite(self.waypoint_y_m)):
            raise ValueError(
                f'action waypoint has NaN/inf: ({self.waypoint_x_m}, {self.waypoint_y_m})'
            )
        if self.index_x < 0 or self.index_y < 0:
            raise ValueError(f'anchor indices must be >= 0: ({self.index_x}, {self.index_y})')

    @classmethod
    def from_indices(
        cls, grid: AnchorGrid, index_x: int, index_y: int, stamp_ns: int
    ) -> AnchorAction:
        x, y = grid.waypoint(index_x, index_y)
        return cls(stamp_ns, int(index_x), int(index_y), x, y, grid.hash)

    def validate(self, grid: AnchorGrid) -> None:
        """Check the action against the receiver's grid (hash, indices, waypoint)."""
        check_grid_hash(self.grid_hash, grid, 'action')
        x, y = grid.waypoint(self.index_x, self.index_y)
        if abs(x - self.waypoint_x_m) > 1e-6 or abs(y - self.waypoint_y_m) > 1e-6:
            raise ValueError(
                f'action waypoint ({self.waypoint_x_m}, {self.waypoint_y_m}) does '
                f'not match anchors ({self.index_x}, {self.index_y}) = ({x}, {y})'
            )


@dataclass(frozen=True)
class EgoState:
    """Ego pose and motion at one instant (pose in the world frame).

    Attributes:
        stamp_ns: Time [ns].
        x_m, y_m, z_m: Rear-axle position in the world frame.
        yaw_rad: Heading in the world frame.
        speed_mps: Longitudinal speed (signed).
        yaw_rate_rps: Yaw rate.
        frame_id: World frame id; child frame is the ego frame.
    """

    stamp_ns: int
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    yaw_rate_rps: float
    z_m: float = 0.0
    frame_id: str = WORLD_FRAME

    def __post_init__(self) -> None:
        values = (self.x_m, self.y_m, self.z_m, self.yaw_rad, self.speed_mps, self.yaw_rate_rps)
        if not np.isfinite(values).all():
            raise ValueError(f'ego state has NaN/inf: {values}')

    @property
    def T_world_ego(self) -> np.ndarray:  # [4, 4]
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        T = np.eye(4)
        T[:2, :2] = ((c, -s), (s, c))
        T[:3, 3] = (self.x_m, self.y_m, self.z_m)
        return T


# The weighted reward terms of a step, as `StepReport.terms` keys and, prefixed `reward_`,
# as gsdrive_interfaces/StepInfo fields (comfort is the sum of the simulator's
# acceleration and jerk terms).
STEP_REWARD_TERMS: tuple[str, ...] = (
    'survival',
    'progress',
    'collision_dynamic',
    'collision_static',
    'off_road',
    'comfort',
    'completion',
    'off_route',
    'deviation',
    'heading',
)


@dataclass(frozen=True)
class StepReport:
    """One simulator step of one episode as plain values: what the sim's step service
    answers and what `sim/step_info` carries (`codecs.step_report_to_msg`).

    Attributes:
        reward: The step's reward (the sum of `terms`).
        terminated, truncated: The episode ended at this step (by an event / at the time
            limit).
        terms: STEP_REWARD_TERMS name -> weighted reward term.
        collided_dynamic, collided_static, off_road, deviated, wrong_way, route_complete,
            time_limit: The step's events (the simulator's `StepEvents` flags).
        progress_m: Metres gained along the route this step.
        route_progress_m: Route arc length of the ego.
        lateral_offset_m: Signed offset from the route (left positive).
        heading_error_rad: Ego heading minus the route's.
        step_index: Step index of the new state.
    """

    reward: float
    terminated: bool
    truncated: bool
    terms: dict[str, float]
    collided_dynamic: bool
    collided_static: bool
    off_road: bool
    deviated: bool
    wrong_way: bool
    route_complete: bool
    time_limit: bool
    progress_m: float
    route_progress_m: float
    lateral_offset_m: float
    heading_error_rad: float
    step_index: int

    def __post_init__(self) -> None:
        if set(self.terms) != set(STEP_REWARD_TERMS):
            raise ValueError(
                f'step report terms must be {sorted(STEP_REWARD_TERMS)}, got {sorted(self.terms)}'
            )


@dataclass(frozen=True, eq=False)
class Route:
    """The route to follow: a polyline in the world frame, optionally with its road edges.

    Attributes:
        stamp_ns: Time the route was issued [ns].
        points_xy: [N, 2] polyline vertices [m], N >= 2.
        frame_id: World frame id.
        left_edge_xy, right_edge_xy: [N, 2] the drivable area's boundary beside each
            vertex, in the same frame [m]: point i is where the drivable area ends along
            the route's left (right) normal at vertex i (capped at the searched width,
            `RoadMap.edge_offsets`). Both or neither (None: not known, e.g. a route
            received without its edge topics).
    """

    stamp_ns: int
    points_xy: np.ndarray
    frame_id: str = WORLD_FRAME
    left_edge_xy: np.ndarray | None = None
    right_edge_xy: np.ndarray | None = None

    def __post_init__(self) -> None:
        pts = _frozen_array(self.points_xy, np.float64, (2,), 'route points_xy')
        if pts.shape[0] < 2:
            raise ValueError(f'a route needs >= 2 points, got {pts.shape[0]}')
        _finite('route points_xy', pts)
        object.__setattr__(self, 'points_xy', pts)
        if (self.left_edge_xy is None) != (self.right_edge_xy is None):
            raise ValueError('a route has both road edges or neither')
        for name in ('left_edge_xy', 'right_edge_xy'):
            if getattr(self, name) is None:
                continue
            edge = _frozen_array(getattr(self, name), np.float64, (2,), f'route {name}')
            if edge.shape != pts.shape:
                raise ValueError(
                    f'route {name} has {edge.shape[0]} points, the route {pts.shape[0]}'
                )
            _finite(f'route {name}', edge)
            object.__setattr__(self, name, edge)

    @property
    def has_edges(self) -> bool:
        return self.left_edge_xy is not None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Route):
            return NotImplemented
        if self.has_edges != other.has_edges:
            return False
        edges_equal = not self.has_edges or (
            np.array_equal(self.left_edge_xy, other.left_edge_xy)
            and np.array_equal(self.right_edge_xy, other.right_edge_xy)
        )
        return (
            self.stamp_ns == other.stamp_ns
            and self.frame_id == other.frame_id
            and np.array_equal(self.points_xy, other.points_xy)
            and edges_equal
        )

    __hash__ = None  # type: ignore[assignment]
