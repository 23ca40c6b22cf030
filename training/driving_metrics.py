"""Closed-loop driving metrics of the GSDrive paper, as pure functions of an episode log.

The paper scores a closed-loop episode with eight metrics, averaged over episodes: episode
reward (ER), mean driving speed (DS), max |acceleration| (MA), lane changes (LC), max
|jerk| (MAJ), max steering angle (MSA), collision rate (CR) and success rate (SR).

    log = episode_log_from_mcap('episode.mcap')   # or EpisodeLog(t_s=..., x_m=..., ...)
    m = episode_metrics(log)                      # EpisodeMetrics; None where unknown
    m.unavailable                                 # ('episode_reward: no rewards logged', ...)
    summary = aggregate([m, ...])                 # {'success_rate': ..., 'success_rate_n': ...}

Definitions (samples t = 0..T-1 at the log's rate, dt_t = t_{t+1} - t_t):

- ER `episode_reward`: the sum of the per-transition rewards.
- DS `mean_speed_mps`: the mean of the T logged (signed, longitudinal) speeds, so
  reversing counts negative.
- MA `max_abs_accel_mps2`: max_t |a_t| with a_t = (v_{t+1} - v_t) / dt_t  [T-1] (the
  paper's forward difference, no smoothing).
- MAJ `max_abs_jerk_mps3`: max_t |j_t| with j_t = (a_{t+1} - a_t) / dtm_t  [T-2], dtm_t =
  (dt_t + dt_{t+1}) / 2 the spacing of the two accelerations (= dt on a uniform log).
- MSA `msa_motion_rad`: the paper's delta_t = atan2(dy_t, dx_t), with (dx_t, dy_t) the
  step's displacement expressed in the ego frame at t: the heading of the motion relative
  to the car (in the world frame atan2 would just be the road's direction). On a circle
  it is half the heading change of the step (the chord's angle). Steps shorter than
  `MetricsConfig.min_motion_m` are skipped (the angle of a standstill is noise); on a
  reversing step (mean speed < 0) the displacement is negated first, so backing straight
  up reads 0, not pi. Alongside: `max_yaw_rate_rps` = max |yaw rate| (the public release's
  proxy) and `max_steer_rad` = max |front-wheel steering angle| when the log has it.
- LC `lane_changes`: the signed lateral offset e_t of the ego (rear axle) from the route
  polyline (left positive, `project_on_route`) is cut into lateral runs, maximal stretches
  where e moves one way; a run ends only once e has come back more than
  `reversal_deadband_m` from the run's extreme (hysteresis: noise smaller than that
  neither ends a run nor starts one, whatever the sample rate), and its displacement is
  measured extreme to extreme. LC counts the runs whose |displacement| exceeds
  `lane_change_threshold_m` (0.6 m): a 3.5 m lane change is one, there and back is two.
  The offset is relative to the route, so a route that itself changes lanes, followed
  exactly, scores 0.
- CR `collided`: the episode had a collision (dynamic or static); over episodes, the
  fraction that did.
- SR `success`: the route was completed with no collision, no off-road and no time-out.
  Three-valued: False as soon as a logged event decides it (route not completed, or a
  collision, off-road or time-out), None while an unlogged event could still change it.
- `comfortable`: nuPlan's comfort thresholds (`ComfortThresholds`) on the same step-rate
  finite differences (nuPlan filters first; this does not): longitudinal acceleration
  a_t within [min, max], |j_t| <= max, |lateral acceleration| = |v yaw_rate| <= max and
  |yaw rate| <= max, boundaries included.

The yaw rate is the logged one [T] when the log has it; else the per-step rate
wrap(yaw_{t+1} - yaw_t) / dt_t [T-1] (heading change wrapped to [-pi, pi)), with the lateral
acceleration then the step's mean speed times it (`EpisodeMetrics.yaw_rate_source` says
which).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np

from gsdrive_msgs_py.core.checks import require_finite
from gsdrive_msgs_py.core.episode import EpisodeReader, iter_messages
from gsdrive_msgs_py.core.geometry import wrap_angle
from gsdrive_msgs_py.core.names import Topics

log = logging.getLogger(__name__)

STEP_INFO_SUFFIX = 'sim/step_info'
STEP_INFO_TYPE = 'gsdrive_interfaces/msg/StepInfo'

# Paper abbreviation -> key of `aggregate`'s result (and, but for CR/SR, of EpisodeMetrics).
PAPER_METRICS: dict[str, str] = {
    'ER': 'episode_reward',
    'DS': 'mean_speed_mps',
    'MA': 'max_abs_accel_mps2',
    'LC': 'lane_changes',
    'MAJ': 'max_abs_jerk_mps3',
    'MSA': 'msa_motion_rad',
    'CR': 'collision_rate',
    'SR': 'success_rate',
}

# EpisodeMetrics boolean field -> its key in `aggregate` (the fraction of episodes).
_RATE_KEYS: dict[str, str] = {
    'collided': 'collision_rate',
    'success': 'success_rate',
    'off_road': 'off_road_rate',
    'time_limit': 'time_limit_rate',
    'route_complete': 'route_complete_rate',
    'comfortable': 'comfortable_fraction',
}
_EVENTS = ('collided', 'off_road', 'route_complete', 'time_limit')


@dataclass(frozen=True)
class ComfortThresholds:
    """nuPlan's comfort limits (boundaries count as comfortable).

    Attributes:
        min_lon_accel_mps2: Lowest longitudinal acceleration (strongest braking) [m/s^2].
        max_lon_accel_mps2: Highest longitudinal acceleration [m/s^2].
        max_abs_jerk_mps3: Largest |longitudinal jerk| [m/s^3].
        max_abs_lat_accel_mps2: Largest |lateral acceleration| = |v yaw_rate| [m/s^2].
        max_abs_yaw_rate_rps: Largest |yaw rate| [rad/s].
    """

    min_lon_accel_mps2: float = -4.05
    max_lon_accel_mps2: float = 2.40
    max_abs_jerk_mps3: float = 4.13
    max_abs_lat_accel_mps2: float = 4.89
    max_abs_yaw_rate_rps: float = 0.95

    def __post_init__(self) -> None:
        require_finite(
            self,
            ('max_abs_jerk_mps3', 'max_abs_lat_accel_mps2', 'max_abs_yaw_rate_rps'),
            positive=True,
        )
        if not (
            math.isfinite(self.min_lon_accel_mps2)
            and math.isfinite(self.max_lon_accel_mps2)
            and self.min_lon_accel_mps2 < self.max_lon_accel_mps2
        ):
            raise ValueError(
                f'min_lon_accel_mps2 ({self.min_lon_accel_mps2}) must be finite '
                f'and below max_lon_accel_mps2 ({self.max_lon_accel_mps2})'
            )


@dataclass(frozen=True)
class MetricsConfig:
    """Settings the paper leaves open (see the module docstring).

    Attributes:
        lane_change_threshold_m: A lateral run longer than this is a lane change [m].
        reversal_deadband_m: A lateral run reverses only once the offset has come back
            more than this from the run's extreme [m].
        route_search_back_m: The route projection of a sample searches from this far
            behind the previous sample's arc length [m] ...
        route_search_ahead_m: ... to this far ahead of it plus the step's length [m].
        min_motion_m: Steps shorter than this have no motion heading (MSA skips them) [m].
        comfort: nuPlan's comfort thresholds.
    """

    lane_change_threshold_m: float = 0.6
    reversal_deadband_m: float = 0.05
    route_search_back_m: float = 2.0
    route_search_ahead_m: float = 5.0
    min_motion_m: float = 1e-3
    comfort: ComfortThresholds = field(default_factory=ComfortThresholds)

    def __post_init__(self) -> None:
        require_finite(
            self,
            (
                'lane_change_threshold_m',
                'reversal_deadband_m',
                'route_search_back_m',
                'route_search_ahead_m',
                'min_motion_m',
            ),
            positive=False,
        )


def _read_only(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


def _series(name: str, value: Any, length: int) -> np.ndarray:  # [length] float64
    arr = np.array(value, dtype=np.float64)
    if arr.shape != (length,):
        raise ValueError(f'{name}: expected shape [{length}], got {list(arr.shape)}')
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(f'{name}: NaN/inf at index {int(bad[0])}')
    return _read_only(arr)


def _per_step(
    name: str, value: Any, steps: int, kind: Literal['float', 'bool']
) -> np.ndarray | None:  # [] or [steps]
    """A per-transition [steps] or per-episode [] series, validated."""
    if value is None:
        return None
    arr = np.array(value)
    if arr.shape not in ((), (steps,)):
        raise ValueError(
            f'{name}: expected shape [{steps}] (per transition) or [] (per '
            f'episode), got {list(arr.shape)}'
        )
    if arr.dtype.kind not in 'biuf':
        raise ValueError(f'{name}: expected numbers, got dtype {arr.dtype}')
    bad = np.flatnonzero(~np.isfinite(arr.astype(np.float64).reshape(-1)))
    if bad.size:
        raise ValueError(f'{name}: NaN/inf at index {int(bad[0])}')
    if kind == 'float':
        return _read_only(arr.astype(np.float64))
    if arr.dtype.kind != 'b' and not np.isin(arr, (0, 1)).all():
        raise ValueError(f'{name}: expected booleans (or 0/1), got values {np.unique(arr)}')
    return _read_only(arr.astype(bool))


@dataclass(frozen=True)
class EpisodeLog:
    """One episode at its step rate, everything in the world frame.

    Attributes:
        t_s: [T] sample times [s], strictly increasing, T >= 2.
        x_m, y_m: [T] rear-axle position [m].
        yaw_rad: [T] heading [rad].
        speed_mps: [T] signed longitudinal speed [m/s].
        yaw_rate_rps: [T] yaw rate [rad/s] (None: derived from yaw_rad per step).
        steer_rad: [T] front-wheel steering angle [rad], when known (the sim knows it).
        reward: [T-1] reward of each transition, or [] the episode's total.
        collided: [T-1] a collision (dynamic or static) in each transition, or [] for the
            episode; likewise `off_road`, `route_complete` (the route's end was reached)
            and `time_limit` (the episode ran out of time). None: not logged.
        route_xy: [R, 2] the route polyline [m], R >= 2 (None: no LC).
    """

    t_s: np.ndarray  # [T]
    x_m: np.ndarray  # [T]
    y_m: np.ndarray  # [T]
    yaw_rad: np.ndarray  # [T]
    speed_mps: np.ndarray  # [T]
    yaw_rate_rps: np.ndarray | None = None  # [T]
    steer_rad: np.ndarray | None = None  # [T]
    reward: np.ndarray | None = None  # [T-1] or []
    collided: np.ndarray | None = None  # [T-1] or [] bool
    off_road: np.ndarray | None = None  # [T-1] or [] bool
    route_complete: np.ndarray | None = None  # [T-1] or [] bool
    time_limit: np.ndarray | None = None  # [T-1] or [] bool
    route_xy: np.ndarray | None = None  # [R, 2]

    def __post_init__(self) -> None:
        t = np.array(self.t_s, dtype=np.float64)
        if t.ndim != 1 or t.shape[0] < 2:
            raise ValueError(f't_s: expected shape [T] with T >= 2, got {list(t.shape)}')
        n = t.shape[0]
        t = _series('t_s', t, n)
        steps = np.flatnonzero(np.diff(t) <= 0.0)
        if steps.size:
            i = int(steps[0])
            raise ValueError(
                f't_s: must be strictly increasing, but t_s[{i + 1}] = '
                f'{t[i + 1]} <= t_s[{i}] = {t[i]}'
            )
        set_ = object.__setattr__
        set_(self, 't_s', t)
        for name in ('x_m', 'y_m', 'yaw_rad', 'speed_mps'):
            set_(self, name, _series(name, getattr(self, name), n))
        for name in ('yaw_rate_rps', 'steer_rad'):
            if getattr(self, name) is not None:
                set_(self, name, _series(name, getattr(self, name), n))
        set_(self, 'reward', _per_step('reward', self.reward, n - 1, 'float'))
        for name in _EVENTS:
            set_(self, name, _per_step(name, getattr(self, name), n - 1, 'bool'))
        if self.route_xy is not None:
            route = np.array(self.route_xy, dtype=np.float64)
            if route.ndim != 2 or route.shape[1] != 2 or route.shape[0] < 2:
                raise ValueError(
                    f'route_xy: expected shape [R, 2] with R >= 2, got {list(route.shape)}'
                )
            if not np.isfinite(route).all():
                raise ValueError('route_xy: has NaN/inf')
            if not (np.linalg.norm(np.diff(route, axis=0), axis=1) > 0.0).any():
                raise ValueError('route_xy: all points coincide (no segment to project on)')
            set_(self, 'route_xy', _read_only(route))

    @property
    def num_samples(self) -> int:
        return int(self.t_s.shape[0])


@dataclass(frozen=True)
class EpisodeMetrics:
    """The metrics of one episode (None where the log cannot give one).

    Attributes:
        num_samples: T.
        duration_s: t_s[-1] - t_s[0] [s].
        episode_reward: ER, the sum of the transitions' rewards.
        mean_speed_mps: DS [m/s].
        max_abs_accel_mps2: MA [m/s^2].
        lane_changes: LC.
        max_abs_jerk_mps3: MAJ [m/s^3].
        msa_motion_rad: MSA, the paper's motion-heading version [rad].
        max_yaw_rate_rps: Max |yaw rate| [rad/s] (the release's MSA proxy).
        max_steer_rad: Max |front-wheel steering angle| [rad] (when logged).
        collided: A collision, dynamic or static (CR over episodes).
        off_road: The ego left the drivable area.
        route_complete: The route's end was reached.
        time_limit: The episode ran out of time.
        success: SR: route complete, no collision, no off-road, no time-out.
        comfortable: Within `ComfortThresholds` throughout.
        max_lon_accel_mps2, min_lon_accel_mps2: Extremes of a_t [m/s^2].
        max_abs_lat_accel_mps2: Max |v yaw_rate| [m/s^2].
        yaw_rate_source: 'logged' or 'yaw' (derived per step from the headings).
        unavailable: 'field: reason' for every None field above.
    """

    num_samples: int
    duration_s: float
    episode_reward: float | None
    mean_speed_mps: float
    max_abs_accel_mps2: float
    lane_changes: int | None
    max_abs_jerk_mps3: float | None
    msa_motion_rad: float | None
    max_yaw_rate_rps: float
    max_steer_rad: float | None
    collided: bool | None
    off_road: bool | None
    route_complete: bool | None
    time_limit: bool | None
    success: bool | None
    comfortable: bool | None
    max_lon_accel_mps2: float
    min_lon_accel_mps2: float
    max_abs_lat_accel_mps2: float
    yaw_rate_source: Literal['logged', 'yaw']
    unavailable: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly dict of every field (`unavailable` as a list)."""
        out = asdict(self)
        out['unavailable'] = list(self.unavailable)
        return out


def accelerations(
    t_s: np.ndarray,  # [T]
    speed_mps: np.ndarray,  # [T]
) -> np.ndarray:  # [T-1]
    """a_t = (v_{t+1} - v_t) / dt_t [m/s^2], one per transition."""
    return np.diff(speed_mps) / np.diff(t_s)


def jerks(
    t_s: np.ndarray,  # [T]
    accel_mps2: np.ndarray,  # [T-1] from `accelerations`
) -> np.ndarray:  # [T-2]
    """j_t = (a_{t+1} - a_t) / dtm_t [m/s^3], dtm_t the spacing of the two accelerations.

    Args:
        t_s: [T] sample times [s].
        accel_mps2: [T-1] the transitions' accelerations (at the steps' midpoints).
    Returns:
        [T-2] jerks (empty when T < 3).
    """
    dt = np.diff(t_s)  # [T-1]
    return np.diff(accel_mps2) / (0.5 * (dt[:-1] + dt[1:]))


def motion_steering_angles(
    x_m: np.ndarray,  # [T]
    y_m: np.ndarray,  # [T]
    yaw_rad: np.ndarray,  # [T]
    speed_mps: np.ndarray,  # [T]
    min_motion_m: float = 1e-3,
) -> np.ndarray:  # [T-1]
    """The paper's steering angle delta_t = atan2(dy_t, dx_t) of each step's motion.

    Args:
        x_m, y_m: [T] rear-axle position in the world frame [m].
        yaw_rad: [T] heading [rad]; the step's displacement is rotated into the ego frame
            at its start.
        speed_mps: [T] signed speed; a step whose mean speed is negative is reversing, and
            its displacement is negated first (backing straight up reads 0).
        min_motion_m: Steps shorter than this get NaN (no heading).
    Returns:
        [T-1] angles in (-pi, pi] [rad], NaN for steps shorter than `min_motion_m`.
    """
    dx, dy = np.diff(x_m), np.diff(y_m)  # [T-1]
    c, s = np.cos(yaw_rad[:-1]), np.sin(yaw_rad[:-1])
    fwd, left = c * dx + s * dy, -s * dx + c * dy  # ego frame at t
    sign = np.where(speed_mps[:-1] + speed_mps[1:] < 0.0, -1.0, 1.0)
    angle = np.arctan2(sign * left, sign * fwd)
    return np.where(np.hypot(dx, dy) >= max(min_motion_m, 1e-12), angle, np.nan)


class RouteProjection(NamedTuple):
    """Where the samples lie relative to a route polyline."""

    offset_m: np.ndarray  # [T] signed lateral offset, left of the route positive [m]
    arc_m: np.ndarray  # [T] arc length of the projection (< 0 / > length past the ends) [m]


def project_on_route(
    x_m: np.ndarray,  # [T]
    y_m: np.ndarray,  # [T]
    route_xy: np.ndarray,  # [R, 2]
    search_back_m: float = 2.0,
    search_ahead_m: float = 5.0,
) -> RouteProjection:
    """Project a trajectory on a route, following it in arc length.

    Not the simulator's projector (`gsdrive_msgs_py.core.geometry.project_to_polyline`), on
    purpose: a metric of any recorded trajectory (a real car's too) needs the end segments
    extended (arc < 0 or > length, offset perpendicular), a side at vertices from the mean
    of the two segment directions, and a search window that grows with each step's length;
    the simulator clamps to its route and searches a fixed window.

    The first sample takes the nearest point of the whole route; each later one the
    nearest point on the segments whose arc lengths overlap [s_prev - search_back_m,
    s_prev + step length + search_ahead_m], so a route that comes back near itself does
    not make the projection jump. The first and last segments extend beyond the route's
    ends (the offset stays perpendicular there). At a vertex the side is taken from the
    mean direction of the two segments meeting there.

    Args:
        x_m, y_m: [T] positions in the route's frame [m].
        route_xy: [R, 2] the polyline (repeated points are dropped) [m].
        search_back_m: How far back along the route a step may move [m].
        search_ahead_m: How far beyond the step's own length ahead it may move [m].
    Returns:
        RouteProjection with the signed offsets and arc lengths [T].
    """
    pts = np.asarray(route_xy, dtype=np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 0.0])
    pts = pts[keep]
    if pts.shape[0] < 2:
        raise ValueError('route_xy: all points coincide (no segment to project on)')
    start, seg = pts[:-1], np.diff(pts, axis=0)  # [S, 2]
    seg_len = np.linalg.norm(seg, axis=1)  # [S]
    seg_dir = seg / seg_len[:, None]  # [S, 2]
    seg_s0 = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])  # [S]
    n_seg = seg.shape[0]
    vertex_dir = np.empty((n_seg + 1, 2))  # [S+1, 2] tangent at each vertex
    vertex_dir[0], vertex_dir[-1] = seg_dir[0], seg_dir[-1]
    mean_dir = seg_dir[:-1] + seg_dir[1:]  # [S-1, 2]
    norm = np.linalg.norm(mean_dir, axis=1, keepdims=True)
    vertex_dir[1:-1] = np.where(norm > 1e-9, mean_dir / np.maximum(norm, 1e-12), seg_dir[:-1])
    u_lo = np.zeros(n_seg)
    u_hi = np.ones(n_seg)
    u_lo[0], u_hi[-1] = -np.inf, np.inf
    total_len = float(seg_s0[-1] + seg_len[-1])

    xy = np.stack([np.asarray(x_m, np.float64), np.asarray(y_m, np.float64)], axis=-1)
    offset, arc = np.empty(xy.shape[0]), np.empty(xy.shape[0])
    for t in range(xy.shape[0]):
        p = xy[t]
        if t == 0:
            cand = np.arange(n_seg)
        else:
            step = float(np.linalg.norm(p - xy[t - 1]))
            lo, hi = arc[t - 1] - search_back_m, arc[t - 1] + step + search_ahead_m
            mask = (seg_s0 <= hi) & (seg_s0 + seg_len >= lo)
            here = np.searchsorted(seg_s0, min(max(arc[t - 1], 0.0), total_len), 'right') - 1
            mask[min(max(here, 0), n_seg - 1)] = True
            cand = np.flatnonzero(mask)
        rel = p - start[cand]  # [C, 2]
        u = np.clip(
            np.einsum('cd,cd->c', rel, seg_dir[cand]) / seg_len[cand], u_lo[cand], u_hi[cand]
        )  # [C]
        foot = start[cand] + u[:, None] * seg[cand]  # [C, 2]
        dist = np.linalg.norm(p - foot, axis=1)  # [C]
        k = int(np.argmin(dist))
        i, uk = int(cand[k]), float(u[k])
        if uk <= 0.0 and i > 0:
            tangent = vertex_dir[i]
        elif uk >= 1.0 and i < n_seg - 1:
            tangent = vertex_dir[i + 1]
        else:
            tangent = seg_dir[i]
        r = p - foot[k]
        side = np.sign(tangent[0] * r[1] - tangent[1] * r[0])
        offset[t] = side * dist[k]
        arc[t] = seg_s0[i] + uk * seg_len[i]
    return RouteProjection(offset, arc)


def lateral_runs(
    offset_m: np.ndarray,  # [T]
    reversal_deadband_m: float = 0.05,
) -> np.ndarray:  # [K]
    """Signed displacements of the maximal one-way stretches of a lateral offset.

    A run ends when the offset has come back more than `reversal_deadband_m` from the
    run's extreme; the next run starts at that extreme. Displacements are extreme to
    extreme (the deadband does not shorten them). Until the first move larger than the
    deadband there is no run.

    Args:
        offset_m: [T] signed lateral offset [m].
        reversal_deadband_m: Hysteresis of a reversal [m].
    Returns:
        [K] run displacements [m] (+ leftward, - rightward), in order.
    """
    e = np.asarray(offset_m, dtype=np.float64)
    runs: list[float] = []
    if e.size == 0:
        return np.zeros(0)
    direction, start, extreme = 0, float(e[0]), float(e[0])
    low = high = float(e[0])
    for value in e[1:].tolist():
        if direction == 0:
            low, high = min(low, value), max(high, value)
            if value - low > reversal_deadband_m:
                direction, start, extreme = 1, low, value
            elif high - value > reversal_deadband_m:
                direction, start, extreme = -1, high, value
        elif direction * (value - extreme) > 0.0:
            extreme = value
        elif direction * (extreme - value) > reversal_deadband_m:
            runs.append(extreme - start)
            direction, start, extreme = -direction, extreme, value
    if direction != 0:
        runs.append(extreme - start)
    return np.array(runs)


def count_lane_changes(
    offset_m: np.ndarray,  # [T]
    threshold_m: float = 0.6,
    reversal_deadband_m: float = 0.05,
) -> int:
    """The number of lateral runs longer than `threshold_m` (see `lateral_runs`)."""
    runs = lateral_runs(offset_m, reversal_deadband_m)
    return int((np.abs(runs) > threshold_m).sum())


def yaw_rates(episode: EpisodeLog) -> tuple[np.ndarray, np.ndarray, Literal['logged', 'yaw']]:
    """The yaw rates of an episode and the speeds that go with them.

    Args:
        episode: The log.
    Returns:
        (yaw rate [N] [rad/s], speed [N] [m/s], source): the logged rates at the T samples,
        or, without them, the T-1 per-step rates wrap(yaw_{t+1} - yaw_t) / dt_t with the
        steps' mean speeds.
    """
    if episode.yaw_rate_rps is not None:
        return episode.yaw_rate_rps, episode.speed_mps, 'logged'
    rate = wrap_angle(np.diff(episode.yaw_rad)) / np.diff(episode.t_s)  # [T-1]
    v = 0.5 * (episode.speed_mps[:-1] + episode.speed_mps[1:])  # [T-1]
    return rate, v, 'yaw'


def _any_event(value: np.ndarray | None) -> bool | None:
    return None if value is None else bool(np.any(value))


def _success(events: dict[str, bool | None]) -> bool | None:
    """Three-valued: False once a known event rules success out, None while unknown."""
    if events['route_complete'] is False or any(
        events[k] is True for k in ('collided', 'off_road', 'time_limit')
    ):
        return False
    if any(v is None for v in events.values()):
        return None
    return True


def episode_metrics(episode: EpisodeLog, config: MetricsConfig | None = None) -> EpisodeMetrics:
    """Every metric of one episode (see the module docstring for the definitions).

    Args:
        episode: The log.
        config: Lane-change, MSA and comfort settings (defaults: `MetricsConfig()`).
    Returns:
        EpisodeMetrics; the metrics the log cannot give are None and named, with the
        reason, in `unavailable`.
    """
    config = config or MetricsConfig()
    comfort = config.comfort
    missing: list[str] = []
    n = episode.num_samples

    accel = accelerations(episode.t_s, episode.speed_mps)  # [T-1]
    jerk = jerks(episode.t_s, accel)  # [T-2]
    rate, rate_speed, rate_source = yaw_rates(episode)
    lat = rate_speed * rate  # [T] or [T-1]

    if episode.reward is None:
        reward = None
        missing.append('episode_reward: no rewards logged')
    else:
        reward = float(np.sum(episode.reward))

    if jerk.size:
        max_jerk = float(np.abs(jerk).max())
    else:
        max_jerk = None
        missing.append('max_abs_jerk_mps3: needs >= 3 samples')

    angles = motion_steering_angles(
        episode.x_m, episode.y_m, episode.yaw_rad, episode.speed_mps, config.min_motion_m
    )
    if np.isfinite(angles).any():
        msa = float(np.nanmax(np.abs(angles)))
    else:
        msa = None
        missing.append(f'msa_motion_rad: no step moved >= {config.min_motion_m} m')

    if episode.steer_rad is None:
        max_steer = None
        missing.append('max_steer_rad: no steering angle logged')
    else:
        max_steer = float(np.abs(episode.steer_rad).max())

    if episode.route_xy is None:
        lane_changes = None
        missing.append('lane_changes: no route')
    else:
        proj = project_on_route(
            episode.x_m,
            episode.y_m,
            episode.route_xy,
            config.route_search_back_m,
            config.route_search_ahead_m,
        )
        lane_changes = count_lane_changes(
            proj.offset_m, config.lane_change_threshold_m, config.reversal_deadband_m
        )

    events = {k: _any_event(getattr(episode, k)) for k in _EVENTS}
    for k in _EVENTS:
        if events[k] is None:
            missing.append(f'{k}: no {k} events logged')
    success = _success(events)
    if success is None:
        unknown = [k for k in _EVENTS if events[k] is None]
        missing.append(f'success: undecided without {", ".join(unknown)} events')

    if jerk.size:
        comfortable = bool(
            accel.min() >= comfort.min_lon_accel_mps2
            and accel.max() <= comfort.max_lon_accel_mps2
            and np.abs(jerk).max() <= comfort.max_abs_jerk_mps3
            and np.abs(lat).max() <= comfort.max_abs_lat_accel_mps2
            and np.abs(rate).max() <= comfort.max_abs_yaw_rate_rps
        )
    else:
        comfortable = None
        missing.append('comfortable: needs >= 3 samples (for the jerk)')

    return EpisodeMetrics(
        num_samples=n,
        duration_s=float(episode.t_s[-1] - episode.t_s[0]),
        episode_reward=reward,
        mean_speed_mps=float(episode.speed_mps.mean()),
        max_abs_accel_mps2=float(np.abs(accel).max()),
        lane_changes=lane_changes,
        max_abs_jerk_mps3=max_jerk,
        msa_motion_rad=msa,
        max_yaw_rate_rps=float(np.abs(rate).max()),
        max_steer_rad=max_steer,
        collided=events['collided'],
        off_road=events['off_road'],
        route_complete=events['route_complete'],
        time_limit=events['time_limit'],
        success=success,
        comfortable=comfortable,
        max_lon_accel_mps2=float(accel.max()),
        min_lon_accel_mps2=float(accel.min()),
        max_abs_lat_accel_mps2=float(np.abs(lat).max()),
        yaw_rate_source=rate_source,
        unavailable=tuple(missing),
    )


def aggregate(metrics: Sequence[EpisodeMetrics]) -> dict[str, float | int | None]:
    """Means over episodes, each over the episodes where the metric is known.

    Numeric fields keep their names; boolean ones become fractions of episodes:
    collided -> 'collision_rate' (CR), success -> 'success_rate' (SR), comfortable ->
    'comfortable_fraction', off_road / time_limit / route_complete -> '<name>_rate'.
    Every key `k` comes with `k + '_n'`, the number of episodes its mean covers (None
    when it is 0).

    Args:
        metrics: The episodes' metrics.
    Returns:
        {'n_episodes': E, key: mean or None, key + '_n': count, ...}.
    """
    out: dict[str, float | int | None] = {'n_episodes': len(metrics)}
    for f in fields(EpisodeMetrics):
        if f.name in ('yaw_rate_source', 'unavailable'):
            continue
        key = _RATE_KEYS.get(f.name, f.name)
        values = [float(v) for v in (getattr(m, f.name) for m in metrics) if v is not None]
        out[key] = float(np.mean(values)) if values else None
        out[f'{key}_n'] = len(values)
    return out


def _step_info_topic(channels: dict[str, Any], topics: Topics) -> str | None:
    found = sorted(
        t
        for t, c in channels.items()
        if t.endswith(STEP_INFO_SUFFIX) and c.typename == STEP_INFO_TYPE
    )
    own = f'{topics.namespace}/{STEP_INFO_SUFFIX}'
    if own in found:
        return own
    if len(found) > 1:
        raise ValueError(
            f'several StepInfo topics {found}, none is {own!r}: pass the Topics of the episode'
        )
    return found[0] if found else None


def _step_reward(msg: Any) -> float:
    """A StepInfo's reward: its `reward` field, else the sum of its `reward_*` terms."""
    if hasattr(msg, 'reward'):
        return float(msg.reward)
    names = [n for n in getattr(msg, '__dataclass_fields__', vars(msg)) if n.startswith('reward_')]
    return float(sum(getattr(msg, n) for n in names))


def _episode_split(infos: list[Any], episode: int) -> list[Any]:
    """The StepInfo messages of one episode: a new one starts where the stamps go back."""
    out: list[list[Any]] = [[]]
    last = None
    for m in infos:
        ns = m.stamp.sec * 1_000_000_000 + m.stamp.nanosec
        if last is not None and ns < last:
            out.append([])
        out[-1].append(m)
        last = ns
    return out[episode] if episode < len(out) else []


def episode_log_from_mcap(
    path: str | Path,
    topics: Topics | None = None,
    on_error: Literal['raise', 'stop'] = 'raise',
    episode: int | None = None,
) -> EpisodeLog:
    """An episode MCAP as an EpisodeLog at its frame rate.

    A file recorded across resets holds several episodes (stamps start again at each);
    `episode` picks one (0 = the first; `EpisodeReader` numbers them). With None, a file
    of several episodes is a ValueError rather than one log mixing them.

    The samples are the odometry of the `EpisodeReader` frames (one per camera tick, the
    sim's step rate; frames missing a camera are kept, frames with no odometry skipped),
    times relative to the first. The route is the last one in force. Rewards and events
    come from the gsdrive_interfaces/StepInfo messages on `<namespace>/sim/step_info`
    (or the one topic ending in it), per episode: ER their summed reward, an event set
    when any step had it, collided = collided_dynamic or collided_static. Without such
    messages the events and rewards are None; the steering angle is never in the file.

    Args:
        path: The .mcap file.
        topics: Topic names of the episode (default namespace when None).
        on_error: 'raise' at a truncated or corrupt file, or 'stop' (use what was read).
    Returns:
        The EpisodeLog.
    """
    path = Path(path)
    topics = topics or Topics()
    egos, route, no_ego = [], None, 0
    reader = EpisodeReader(path, topics, require_all_cameras=False, on_error=on_error)
    frames = list(reader)
    # Episodes are the reader's stretches of time that hold frames (a recorder started
    # between episodes also gets the previous episode's latched rig and route: a stretch
    # without frames, not an episode).
    driven = sorted({f.episode_index for f in frames})
    if episode is None and len(driven) > 1:
        raise ValueError(
            f'{path} holds {len(driven)} episodes (stamps start again); '
            'pass episode=k for one of them'
        )
    wanted = episode or 0
    if driven and not 0 <= wanted < len(driven):
        raise ValueError(f'{path} holds {len(driven)} episodes; no episode {wanted}')
    for frame in frames:
        if driven and frame.episode_index != driven[wanted]:
            continue
        if frame.route is not None:
            route = frame.route
        if frame.ego is None:
            no_ego += 1
        elif not egos or frame.ego.stamp_ns > egos[-1].stamp_ns:
            egos.append(frame.ego)
    if no_ego:
        log.warning('%s: %d frames without odometry skipped', path, no_ego)
    if len(egos) < 2:
        raise ValueError(
            f'{path}: {len(egos)} frames with odometry on {topics.odometry}; an episode needs >= 2'
        )

    channels: dict[str, Any] = {}
    for _ in iter_messages(path, set(), on_error, decode=False, channels_out=channels):
        pass
    step_topic = _step_info_topic(channels, topics)
    reward = None
    events: dict[str, bool | None] = dict.fromkeys(_EVENTS)
    if step_topic is not None:
        infos = _episode_split(
            [raw.msg for raw in iter_messages(path, {step_topic}, on_error)], wanted
        )
        if infos:
            reward = sum(_step_reward(m) for m in infos)
            events = {
                'collided': any(m.collided_dynamic or m.collided_static for m in infos),
                # As the in-process trace: leaving the road, the route (deviated) or
                # its direction (wrong_way) all end the episode off road.
                'off_road': any(m.off_road or m.deviated or m.wrong_way for m in infos),
                'route_complete': any(m.route_complete for m in infos),
                'time_limit': any(m.time_limit for m in infos),
            }
        else:
            log.warning('%s: no messages on %s; events and rewards unknown', path, step_topic)

    t0 = egos[0].stamp_ns
    return EpisodeLog(
        t_s=np.array([(e.stamp_ns - t0) * 1e-9 for e in egos]),
        x_m=np.array([e.x_m for e in egos]),
        y_m=np.array([e.y_m for e in egos]),
        yaw_rad=np.array([e.yaw_rad for e in egos]),
        speed_mps=np.array([e.speed_mps for e in egos]),
        yaw_rate_rps=np.array([e.yaw_rate_rps for e in egos]),
        reward=None if reward is None else np.float64(reward),
        route_xy=None if route is None else route.points_xy,
        **events,
    )
