"""Hazard scenes: scenarios where looking ahead matters, with their own seed splits.

A hazard seed (`HAZARD_SPLITS`: hazard_train [30000, 30600), hazard_val [40000, 40200),
hazard_test [50000, 50200)) names one hazard kind, `HAZARD_KINDS[seed % 4]`:

- `cut_in`: a slower car in a same-direction neighbour lane, a few metres ahead of the ego,
  changes into the ego lane over 12-22 m (straight or curved multi-lane streets);
- `stopped_vehicle`: a car stands in the ego lane past a curve (or 35-60 m ahead on a
  straight street behind the parked-car row), then crawls off at 0.8-2 m/s;
- `crossing`: a slow vehicle on a crossing path through a junction, timed to be in the
  ego's path when a driver holding its speed gets there (it does not yield: it is there
  first);
- `slow_leader`: a car at a quarter to half the ego's desired speed 15-35 m ahead in the
  ego lane, to follow.

`gsdrive_sim.core.scenario.make_scenario` builds them: the street (layout from the kind,
`HAZARD_LAYOUTS`), the ego's route, the street's ordinary agents, the hazard agent (actor 0,
so it renders like any actor) and the joint IDM run whose ego part is the expert log; the
safety pass may remove ordinary agents but never the hazard agent. A draw is kept when the
comfort-limited expert handles the hazard without contact and a driver holding its initial
speed along the route hits the hazard agent before the goal, both against the log and
against IDM agents that react to it; otherwise another draw (or another street: a street
seed `street_seed(seed, k)`) is tried. Every choice comes from generators seeded by the
scenario seed, so a hazard scene is deterministic in its seed.

This module holds the family's definition and the geometry of each hazard (pure numpy on a
`RoadMap`); the check that drivers solve them is `training.hazard_check`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from gsdrive_msgs_py.core.geometry import arc_length
from gsdrive_sim.core.lane_paths import chain_polyline, lane_chain, lane_change_path
from gsdrive_sim.core.procedural.layout import LAYOUTS
from gsdrive_sim.core.procedural.placement import pick_ego_spawn
from gsdrive_sim.core.road_map import RoadMap

HAZARD_KINDS: tuple[str, ...] = ('cut_in', 'stopped_vehicle', 'crossing', 'slow_leader')

HAZARD_SPLITS: dict[str, tuple[int, int]] = {
    'hazard_train': (30_000, 30_600),
    'hazard_val': (40_000, 40_200),
    'hazard_test': (50_000, 50_200),
}

# Street layouts each kind is drawn on (one per street attempt, from the seed).
HAZARD_LAYOUTS: dict[str, tuple[str, ...]] = {
    'cut_in': ('straight', 'curve'),
    'stopped_vehicle': ('curve', 'curve', 'straight'),
    'crossing': ('junction', 't_junction'),
    'slow_leader': tuple(LAYOUTS),
}

# Street seeds of later street attempts: far from every split, so no two scenes share one.
_STREET_SEED_STRIDE = 1_000_000


def hazard_kind(seed: int) -> str | None:
    """The hazard kind of a seed, or None outside the hazard splits."""
    if any(lo <= seed < hi for lo, hi in HAZARD_SPLITS.values()):
        return HAZARD_KINDS[seed % len(HAZARD_KINDS)]
    return None


def street_seed(seed: int, attempt: int) -> int:
    """The street of a hazard seed's `attempt`-th street draw (the seed itself first)."""
    return seed + _STREET_SEED_STRIDE * attempt


def hazard_layout(seed: int, attempt: int) -> str:
    """The street layout of a hazard seed's `attempt`-th street draw."""
    kind = hazard_kind(seed)
    if kind is None:
        raise ValueError(f'seed {seed} is not a hazard seed ({HAZARD_SPLITS})')
    options = HAZARD_LAYOUTS[kind]
    rng = np.random.default_rng([seed, 17, attempt])
    return options[int(rng.integers(len(options)))]


@dataclass(frozen=True)
class HazardConfig:
    """How hazard scenes are drawn (ranges are uniform draws).

    Attributes:
        street_attempts: Streets tried before keeping the best draw.
        draws_per_street: Hazard draws (route, agents, hazard) tried on each street.
        initial_speed_factor: Initial ego speed as a fraction of its desired speed (near
            1: a driver that holds its speed drives at the expert's pace).
        cut_in_gap_m: Bumper gap from the ego's front to the cut-in car's rear at t = 0 [m].
        cut_in_speed_factor: Cut-in car speed as a fraction of the ego's desired speed.
        cut_in_start_m: Distance the cut-in car drives before it starts changing lanes [m].
        cut_in_length_m: Length of its lane change [m].
        stopped_past_curve_m: Distance past the point where the route has turned by
            `stopped_turn_rad` from the ego's heading (the car is out of sight) [m].
        stopped_turn_rad: Heading change that hides what is past a curve [rad].
        stopped_ahead_m: Distance ahead of the ego's front on a street without such a
            curve [m].
        stopped_crawl_mps: Speed the stopped car crawls off at [m/s].
        crossing_speed_mps: Speed of the crossing vehicle [m/s], at most what keeps it in
            the ego's path for the lead time (below).
        crossing_warning_m: The crossing vehicle's front enters the ego's path when a
            driver holding its initial speed v is v^2 / (2 b) + v x 1 s + this from the
            crossing (b: the IDM's comfortable deceleration): the expert, who sees it from
            then on, can stop comfortably, and it is still there when the other arrives [m].
        slow_gap_m: Bumper gap to the slow leader at t = 0 [m].
        slow_speed_factor: Slow leader speed as a fraction of the ego's desired speed.
        corridor_clear_m: Ordinary agents starting within this of the hazard's paths (the
            route up to the hazard, the hazard agent's path up to the conflict) are left
            out, so nothing shields the hazard [m].
    """

    street_attempts: int = 8
    draws_per_street: int = 6
    initial_speed_factor: tuple[float, float] = (0.85, 1.0)
    cut_in_gap_m: tuple[float, float] = (6.0, 16.0)
    cut_in_speed_factor: tuple[float, float] = (0.5, 0.75)
    cut_in_start_m: tuple[float, float] = (2.0, 8.0)
    cut_in_length_m: tuple[float, float] = (12.0, 22.0)
    stopped_past_curve_m: tuple[float, float] = (5.0, 15.0)
    stopped_turn_rad: float = 0.3
    stopped_ahead_m: tuple[float, float] = (35.0, 60.0)
    stopped_crawl_mps: tuple[float, float] = (0.8, 2.0)
    crossing_speed_mps: tuple[float, float] = (1.5, 3.0)
    crossing_warning_m: tuple[float, float] = (4.0, 8.0)
    slow_gap_m: tuple[float, float] = (15.0, 35.0)
    slow_speed_factor: tuple[float, float] = (0.25, 0.5)
    corridor_clear_m: float = 3.0

    def __post_init__(self) -> None:
        if self.street_attempts < 1 or self.draws_per_street < 1:
            raise ValueError('street_attempts and draws_per_street must be >= 1')
        for name in (
            'initial_speed_factor',
            'cut_in_gap_m',
            'cut_in_speed_factor',
            'cut_in_start_m',
            'cut_in_length_m',
            'stopped_past_curve_m',
            'stopped_ahead_m',
            'stopped_crawl_mps',
            'crossing_speed_mps',
            'crossing_warning_m',
            'slow_gap_m',
            'slow_speed_factor',
        ):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi:
                raise ValueError(f'{name} must be 0 <= lo <= hi, got {(lo, hi)}')


class HazardRoute(NamedTuple):
    """Where the ego starts and the lanes its route takes."""

    spawn: int
    chain: list[int]


class HazardAgent(NamedTuple):
    """The hazard agent before the joint run.

    Attributes:
        path: [P, 2] path of its box centre (world) [m].
        s0_m: Its arc length on the path at t = 0 [m].
        desired_speed_mps: IDM desired speed [m/s].
        initial_speed_mps: Speed at t = 0 [m/s].
        route_s_m: Route arc length of the hazard (where the ego meets it) [m].
        keep_clear: [K, 2] points (world) near which no ordinary agent may start.
    """

    path: np.ndarray
    s0_m: float
    desired_speed_mps: float
    initial_speed_mps: float
    route_s_m: float
    keep_clear: np.ndarray


# --- routes -----------------------------------------------------------------------------------


def pick_route(
    kind: str, road_map: RoadMap, rng: np.random.Generator, min_route_ahead_m: float
) -> HazardRoute | None:
    """An ego spawn and lane chain suited to the hazard kind (None: the street has none)."""
    lanes = road_map.lanes
    lengths = np.array([ln.length_m for ln in lanes])
    lid = road_map.spawn_lane_ids.astype(int)
    s = road_map.spawn_s_m
    if kind == 'cut_in':
        has_nb = np.array(
            [
                (lanes[k].left_id >= 0 or lanes[k].right_id >= 0) and not lanes[k].in_junction
                for k in lid
            ],
            dtype=bool,
        )
        ok = np.flatnonzero(has_nb & (s >= 15.0) & (lengths[lid] - s >= 70.0))
    elif kind == 'crossing':
        conflicts = junction_conflicts(road_map)
        leads = np.array(
            [any(conflicts.get(c) for c in lanes[k].successors) for k in lid], dtype=bool
        )
        to_end = lengths[lid] - s
        ok = np.flatnonzero(leads & (to_end >= 25.0) & (to_end <= 50.0))
    else:
        spawn = pick_ego_spawn(road_map, rng, ahead_m=80.0, behind_m=20.0)
        ego_lane = int(lid[spawn])
        chain = lane_chain(road_map, ego_lane, float(s[spawn]) + min_route_ahead_m, rng)
        return HazardRoute(spawn, chain)
    if ok.size == 0:
        return None
    spawn = int(rng.choice(ok))
    ego_lane = int(lid[spawn])
    if kind == 'crossing':
        conflicts = junction_conflicts(road_map)
        options = [c for c in lanes[ego_lane].successors if conflicts.get(c)]
        conn = int(options[int(rng.integers(len(options)))])
        rest = lane_chain(
            road_map, conn, float(s[spawn]) + min_route_ahead_m - lengths[ego_lane], rng
        )
        return HazardRoute(spawn, [ego_lane] + rest)
    chain = lane_chain(road_map, ego_lane, float(s[spawn]) + min_route_ahead_m, rng)
    return HazardRoute(spawn, chain)


def junction_conflicts(road_map: RoadMap) -> dict[int, list[int]]:
    """Junction connector -> the connectors that cross it (other entry and exit lanes)."""
    conn = [ln for ln in road_map.lanes if ln.in_junction]
    out: dict[int, list[int]] = {ln.lane_id: [] for ln in conn}
    for a in conn:
        for b in conn:
            if (
                b.lane_id <= a.lane_id
                or set(a.predecessors) & set(b.predecessors)
                or set(a.successors) & set(b.successors)
            ):
                continue
            if polyline_crossing(np.asarray(a.centreline), np.asarray(b.centreline)) is None:
                continue
            out[a.lane_id].append(b.lane_id)
            out[b.lane_id].append(a.lane_id)
    return out


def polyline_crossing(
    a: np.ndarray,  # [P, 2]
    b: np.ndarray,  # [Q, 2]
) -> tuple[float, float] | None:
    """Arc lengths (along a, along b) of the first crossing of two polylines, or None."""
    p, r = a[:-1], np.diff(a, axis=0)  # [P - 1, 2]
    q, t = b[:-1], np.diff(b, axis=0)  # [Q - 1, 2]
    denom = r[:, None, 0] * t[None, :, 1] - r[:, None, 1] * t[None, :, 0]  # [P - 1, Q - 1]
    qp = q[None] - p[:, None]
    with np.errstate(divide='ignore', invalid='ignore'):
        u = (qp[..., 0] * t[None, :, 1] - qp[..., 1] * t[None, :, 0]) / denom
        w = (qp[..., 0] * r[:, None, 1] - qp[..., 1] * r[:, None, 0]) / denom
    hit = (np.abs(denom) > 1e-9) & (u >= 0) & (u <= 1) & (w >= 0) & (w <= 1)
    if not hit.any():
        return None
    i, j = np.argwhere(hit)[0]
    sa, sb = arc_length(a), arc_length(b)
    return (
        float(sa[i] + u[i, j] * np.linalg.norm(r[i])),
        float(sb[j] + w[i, j] * np.linalg.norm(t[j])),
    )


# --- hazard agents ----------------------------------------------------------------------------


def _point_at(p: np.ndarray, s_m: float) -> np.ndarray:  # [2]
    s = arc_length(p)
    return np.array([np.interp(s_m, s, p[:, 0]), np.interp(s_m, s, p[:, 1])])


def _stretch(p: np.ndarray, s_lo: float, s_hi: float) -> np.ndarray:  # [K, 2]
    s = arc_length(p)
    keep = (s >= s_lo) & (s <= s_hi)
    return p[keep] if keep.any() else p[:1]


def place_hazard(
    kind: str,
    road_map: RoadMap,
    route_chain: list[int],
    route: np.ndarray,
    ego_front_s_m: float,
    ego_desired_speed_mps: float,
    ego_initial_speed_mps: float,
    ego_width_m: float,
    agent_size: np.ndarray,  # [3] length, width, height [m]
    comfort_decel_mps2: float,
    rng: np.random.Generator,
    config: HazardConfig,
) -> HazardAgent | None:
    """Draw the hazard agent of a kind on the ego's route (None: it does not fit here).

    Args:
        kind: One of HAZARD_KINDS.
        road_map: The street.
        route_chain: The lanes of the ego's route.
        route: [R, 2] the route (from the start of its first lane, 1 m spacing).
        ego_front_s_m: Route arc length of the ego box's front at t = 0 [m].
        ego_desired_speed_mps, ego_initial_speed_mps: The expert's speeds [m/s].
        ego_width_m: Ego box width [m].
        agent_size: Box of the hazard agent (actor 0 of the street).
        comfort_decel_mps2: The IDM's comfortable deceleration [m/s^2].
        rng: Draws.
        config: Ranges.
    """
    length_a = float(agent_size[0])
    route_len = float(arc_length(route)[-1])
    if kind in ('slow_leader', 'stopped_vehicle'):
        if kind == 'slow_leader':
            centre = ego_front_s_m + rng.uniform(*config.slow_gap_m) + 0.5 * length_a
            v = ego_desired_speed_mps * rng.uniform(*config.slow_speed_factor)
            v_init = v
        else:
            centre = _past_curve(route, ego_front_s_m, rng, config) + 0.5 * length_a
            v = float(rng.uniform(*config.stopped_crawl_mps))
            v_init = 0.0
        if centre > route_len - 20.0:
            return None
        keep = _stretch(route, ego_front_s_m, centre + length_a)
        return HazardAgent(route, float(centre), float(v), float(v_init), float(centre), keep)
    if kind == 'cut_in':
        ego_lane = route_chain[0]
        ln = road_map.lanes[ego_lane]
        options = [k for k in (ln.left_id, ln.right_id) if k >= 0]
        if not options:
            return None
        nb = int(options[int(rng.integers(len(options)))])
        centre = ego_front_s_m + rng.uniform(*config.cut_in_gap_m) + 0.5 * length_a
        xy = _point_at(route, centre)
        s_nb = float(road_map.project_to_lanes(xy[None], [nb])[1][0])
        s_start = s_nb + float(rng.uniform(*config.cut_in_start_m))
        s_len = float(rng.uniform(*config.cut_in_length_m))
        if s_start + s_len > road_map.lanes[nb].length_m - 5.0:
            return None
        path = lane_change_path(road_map, nb, ego_lane, s_start, s_len, rng, s_nb + 250.0)
        v = ego_desired_speed_mps * rng.uniform(*config.cut_in_speed_factor)
        keep = np.concatenate(
            [
                _stretch(route, ego_front_s_m, centre + 30.0),
                _stretch(path, s_nb - 10.0, s_start + s_len + 10.0),
            ]
        )
        return HazardAgent(path, s_nb, float(v), float(v), float(centre), keep)
    if kind == 'crossing':
        conn = route_chain[1] if len(route_chain) > 1 else -1
        others = junction_conflicts(road_map).get(conn, [])
        if not others:
            return None
        cross = int(others[int(rng.integers(len(others)))])
        entry = int(road_map.lanes[cross].predecessors[0])
        path = chain_polyline(road_map, [entry] + lane_chain(road_map, cross, 250.0, rng))
        hit = polyline_crossing(route, path)
        if hit is None:
            return None
        s_route, s_path = hit
        # When a driver holding its initial speed reaches the near side of the path.
        v_e = max(ego_initial_speed_mps, 0.5)
        t_meet = (s_route - 0.5 * float(agent_size[1]) - ego_front_s_m) / v_e
        warning = (
            v_e * v_e / (2.0 * comfort_decel_mps2)
            + v_e
            + float(rng.uniform(*config.crossing_warning_m))
        )
        lead = warning / v_e
        # Its front enters the ego's path `lead` before the meeting and stays in it for
        # 2 reach / v: slow enough to be there for 1.2 leads.
        reach = 0.5 * length_a + 0.5 * ego_width_m
        v = min(float(rng.uniform(*config.crossing_speed_mps)), 2.0 * reach / (1.2 * lead))
        s0 = s_path - reach + v * lead - v * t_meet
        if t_meet <= 0.0 or s0 < 2.0:
            return None
        keep = np.concatenate(
            [
                _stretch(route, ego_front_s_m, s_route + 10.0),
                _stretch(path, s0 - 15.0, s_path + 10.0),
            ]
        )
        return HazardAgent(path, float(s0), v, v, float(s_route), keep)
    raise ValueError(f'unknown hazard kind {kind!r}; choose one of {HAZARD_KINDS}')


def _past_curve(
    route: np.ndarray, ego_front_s_m: float, rng: np.random.Generator, config: HazardConfig
) -> float:
    """Route arc length of the stopped car's rear: past the first curve that hides it, or
    `stopped_ahead_m` ahead on a street without one."""
    s = arc_length(route)
    d = np.diff(route, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    mid = 0.5 * (s[1:] + s[:-1])
    yaw0 = float(np.interp(ego_front_s_m, mid, yaw))
    ahead = (mid > ego_front_s_m + 15.0) & (mid < ego_front_s_m + 60.0)
    turned = ahead & (np.abs(yaw - yaw0) >= config.stopped_turn_rad)
    if turned.any():
        return float(mid[np.argmax(turned)] + rng.uniform(*config.stopped_past_curve_m))
    return float(ego_front_s_m + rng.uniform(*config.stopped_ahead_m))


def near_any(
    points: np.ndarray,  # [N, 2]
    keep_clear: np.ndarray,  # [K, 2]
    radius_m: float,
) -> np.ndarray:  # [N] bool
    """Which points lie within radius_m of any keep-clear point."""
    if len(points) == 0 or len(keep_clear) == 0:
        return np.zeros(len(points), dtype=bool)
    d = np.linalg.norm(points[:, None] - keep_clear[None], axis=-1)
    return d.min(1) < radius_m


def describe(kind: str) -> str:
    """A one-line description of a hazard kind (for reports)."""
    return {
        'cut_in': 'a slower car changes into the ego lane close ahead',
        'stopped_vehicle': 'a car stands in the ego lane past a curve, then crawls off',
        'crossing': 'a slow vehicle crosses the junction in front of the ego',
        'slow_leader': 'a slow car ahead in the ego lane',
    }[kind]
