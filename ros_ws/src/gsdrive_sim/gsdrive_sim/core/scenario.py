"""Driving scenarios on procedural streets: agent logs, the expert ego log and its route.

`make_scenario(seed, ScenarioConfig())` is deterministic in the seed and renders nothing:
it plans the street's road map (no Gaussians: `Scenario.build_scene` builds those when a
camera needs them), puts the ego on a lane with a route through lane successors (random
turns at junctions), puts the scene's actor vehicles on other spawn points, each with a path
along its lanes (some with a lane change to a same-direction neighbour), and simulates
everyone, ego included, with the IDM of `gsdrive_sim.core.agents` (curve speeds, car
following, yielding to whatever enters the corridor ahead) at the step rate. That joint
run is the log: agents replay it, and the ego's part is the expert. The expert's IDM is
comfort-limited (its step-rate acceleration held in [-expert_max_decel, IDM max accel] and
changed by at most expert_max_jerk x dt per step, inside nuPlan's comfort box), so the
expert never needs an emergency stop; an agent that would then force one ends up in
contact with the expert's clearance box and is removed by the safety pass. A safety pass then
checks the expert's boxes against every agent (with a clearance) and the drivable area:
an agent the expert would touch is removed and everything re-simulated; a route that
leaves the road is replaced by another draw.

Seeds split like the paper's 600/200 scenes: `SPLITS['train']` = [0, 600),
`SPLITS['test']` = [10000, 10200), plus `SPLITS['val']` = [20000, 20200), where every
setting (inference, reward weights, training knobs) is chosen; test is for final tables.
The hazard family (`gsdrive_sim.core.hazard`: cut-ins, stopped cars past a curve, junction
crossings, slow leaders) has its own: `SPLITS['hazard_train']` = [30000, 30600),
`'hazard_val'` = [40000, 40200), `'hazard_test'` = [50000, 50200); `make_scenario` draws a
hazard scene for those seeds, whose hazard agent (actor 0) the safety pass never removes.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

from gsdrive_msgs_py.core import TRAJECTORY_SPEC
from gsdrive_msgs_py.core.geometry import arc_length
from gsdrive_sim.core.agents import (
    IdmParams,
    Paths,
    find_leaders,
    idm_step,
    make_paths,
    path_boxes,
    path_pose,
    polyline_curvature,
)
from gsdrive_sim.core.collision import RasterMap, boxes_overlap
from gsdrive_sim.core.dynamics import VehicleParams
from gsdrive_sim.core.hazard import (
    HAZARD_SPLITS,
    HazardConfig,
    hazard_kind,
    hazard_layout,
    near_any,
    pick_route,
    place_hazard,
    street_seed,
)
from gsdrive_sim.core.lane_paths import chain_polyline, lane_chain, lane_change_path
from gsdrive_sim.core.procedural import StreetConfig, build_street, street_map
from gsdrive_sim.core.procedural.placement import pick_ego_spawn, place_actors
from gsdrive_sim.core.road_map import RoadMap
from gsdrive_sim.core.scene import GaussianScene

logger = logging.getLogger(__name__)

# Positions per step at which the safety pass looks for contacts with the expert.
_SAFETY_SUBSTEPS = 5

SPLITS: dict[str, tuple[int, int]] = {'train': (0, 600), 'val': (20_000, 20_200),
                                      'test': (10_000, 10_200), **HAZARD_SPLITS}


def split_seeds(split: str) -> range:
    """The scenario seeds of a split ('train', 'val', 'test' or a hazard split)."""
    if split not in SPLITS:
        raise ValueError(f'unknown split {split!r}; choose one of {sorted(SPLITS)}')
    lo, hi = SPLITS[split]
    return range(lo, hi)


def split_of(seed: int) -> str | None:
    """The split a seed belongs to, or None."""
    for name, (lo, hi) in SPLITS.items():
        if lo <= seed < hi:
            return name
    return None


@dataclass(frozen=True)
class ScenarioConfig:
    """How scenarios are drawn.

    Attributes:
        street: Procedural street options (its `n_actors` vehicles become the agents; its
            `n_gaussians` only matters for `Scenario.build_scene`).
        max_expert_steps: Longest expert log [steps of TRAJECTORY_SPEC.dt_s].
        time_limit_slack_steps: Steps the ego gets beyond the expert's log.
        log_padding_steps: Extra logged steps past the time limit, so probes near the end
            still see agents move (covers probe horizons up to this).
        lane_change_prob: Probability that an agent with a neighbour lane changes lanes.
        reactive_agents: Agents follow IDM reacting to the ego instead of replaying the log
            (a `SimConfig` may override it).
        ego_speed_factor: Range of the expert's desired speed as a fraction of the limit.
        agent_speed_factor: Same for the agents.
        initial_speed_factor: Range of initial speeds as a fraction of the desired speed.
        expert_clearance_m: Clearance the expert keeps to every agent box [m].
        expert_max_decel_mps2: Hardest braking of the expert (positive) [m/s^2]; nuPlan's
            comfort bound is 4.05, the margin is for the anchor rounding of a policy.
        expert_max_jerk_mps3: Largest change of the expert's acceleration per second at the
            step rate [m/s^3] (nuPlan's bound: 4.13).
        route_attempts: Draws of ego spawn and route before giving up on staying on road.
        min_route_ahead_m: Route length wanted ahead of the ego [m].
        idm: IDM settings shared by the expert and the agents.
        vehicle: The ego vehicle.
    """

    street: StreetConfig = field(default_factory=lambda: StreetConfig(n_gaussians=50_000))
    max_expert_steps: int = 40
    time_limit_slack_steps: int = 10
    log_padding_steps: int = 16
    lane_change_prob: float = 0.35
    reactive_agents: bool = False
    ego_speed_factor: tuple[float, float] = (0.7, 0.95)
    agent_speed_factor: tuple[float, float] = (0.5, 0.95)
    initial_speed_factor: tuple[float, float] = (0.4, 0.9)
    expert_clearance_m: float = 0.35
    expert_max_decel_mps2: float = 3.0
    expert_max_jerk_mps3: float = 2.0
    route_attempts: int = 6
    min_route_ahead_m: float = 150.0
    idm: IdmParams = field(default_factory=IdmParams)
    vehicle: VehicleParams = field(default_factory=VehicleParams)

    def __post_init__(self) -> None:
        if not 1 <= self.max_expert_steps <= 10_000:
            raise ValueError(f'max_expert_steps must be in 1..10000, got {self.max_expert_steps}')
        if self.time_limit_slack_steps < 0 or self.log_padding_steps < 0:
            raise ValueError('time_limit_slack_steps and log_padding_steps must be >= 0')
        if not 0.0 <= self.lane_change_prob <= 1.0:
            raise ValueError(f'lane_change_prob must be in [0, 1], got {self.lane_change_prob}')
        for name in ('ego_speed_factor', 'agent_speed_factor', 'initial_speed_factor'):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi <= 1.5:
                raise ValueError(f'{name} must be 0 <= lo <= hi <= 1.5, got {(lo, hi)}')
        if not (self.expert_max_decel_mps2 > 0 and self.expert_max_jerk_mps3 > 0):
            raise ValueError('expert_max_decel_mps2 and expert_max_jerk_mps3 must be > 0')
        if self.expert_clearance_m < 0 or self.route_attempts < 1:
            raise ValueError('expert_clearance_m must be >= 0 and route_attempts >= 1')


@dataclass(frozen=True, eq=False)
class Scenario:
    """One scenario: the map, the agents' paths and log, the expert log and route.

    Logs are sampled at TRAJECTORY_SPEC.dt_s; index t is sim step t. A agents, T + 1 log
    rows with T = time_limit_steps + log_padding_steps.

    Attributes:
        seed: Scenario seed.
        config: How it was drawn.
        road_map: Drivable area, lanes, static obstacles.
        agent_ids: Actor ids of the agents in the scene ('actor_<i>').
        agent_categories: Their categories ('car', 'truck', 'bus').
        agent_sizes: [A, 3] boxes (length, width, height) [m].
        agent_paths: A polylines [P_i, 2], the path of every agent box centre.
        agent_desired_speed_mps: [A] IDM desired speeds.
        log_s_m: [T + 1, A] arc length along the path.
        log_speed_mps: [T + 1, A].
        log_pose: [T + 1, A, 3] (x, y, yaw) of the boxes.
        log_valid: [T + 1, A] bool (False: removed or left the map).
        ego_log: [T + 1, 4] expert (x, y, yaw, speed) of the rear axle.
        ego_route_s_m: [T + 1] route arc length of the expert.
        ego_initial_steer_rad: Steering of the expert at t = 0.
        ego_desired_speed_mps: Expert's desired speed.
        route_xy: [R, 2] the expert route (world, 1 m spacing), from the start of its lane.
        route_start_s_m: Route arc length of the ego at t = 0.
        goal_s_m: Route arc length that completes the route.
        expert_steps: Steps the expert log takes to the goal.
        time_limit_steps: Step index at which an episode is truncated.
        removed_agents: Agents removed by the safety pass.
        hazard: The hazard kind of a hazard scene (`gsdrive_sim.core.hazard`), else None.
        street_seed: Seed of the street when it is not the scenario seed (hazard scenes).
    """

    seed: int
    config: ScenarioConfig
    road_map: RoadMap
    agent_ids: tuple[str, ...]
    agent_categories: tuple[str, ...]
    agent_sizes: np.ndarray
    agent_paths: tuple[np.ndarray, ...]
    agent_desired_speed_mps: np.ndarray
    log_s_m: np.ndarray
    log_speed_mps: np.ndarray
    log_pose: np.ndarray
    log_valid: np.ndarray
    ego_log: np.ndarray
    ego_route_s_m: np.ndarray
    ego_initial_steer_rad: float
    ego_desired_speed_mps: float
    route_xy: np.ndarray
    route_start_s_m: float
    goal_s_m: float
    expert_steps: int
    time_limit_steps: int
    removed_agents: tuple[int, ...] = ()
    hazard: str | None = None
    street_seed: int | None = None

    @property
    def num_agents(self) -> int:
        return len(self.agent_ids)

    @property
    def log_steps(self) -> int:
        """Last log index T."""
        return self.log_s_m.shape[0] - 1

    @property
    def route_s_m(self) -> np.ndarray:  # [R]
        return arc_length(self.route_xy)

    @property
    def split(self) -> str | None:
        return split_of(self.seed)

    def build_scene(self, device: torch.device | str = 'cpu',
                    n_gaussians: int | None = None) -> GaussianScene:
        """The Gaussian street of this scenario (actor k is agent k).

        Args:
            device: Device of the Gaussians.
            n_gaussians: Override of the street's Gaussian budget (the map and the vehicle
                sizes do not depend on it).
        """
        street = self.config.street
        if n_gaussians is not None:
            street = dataclasses.replace(street, n_gaussians=int(n_gaussians))
        seed = self.seed if self.street_seed is None else self.street_seed
        scene = build_street(seed, street, device)
        sizes = scene.actor_sizes().numpy()
        if sizes.shape != self.agent_sizes.shape or not np.allclose(sizes, self.agent_sizes):
            raise ValueError(f'scene of seed {self.seed} has actor sizes {sizes.tolist()}, the '
                             f'scenario {self.agent_sizes.tolist()}')
        return scene


# --- the road map without Gaussians ---------------------------------------------------------


def street_road_map(seed: int, config: StreetConfig,
                    ) -> tuple[RoadMap, np.ndarray, tuple[str, ...]]:
    """The road map and actor boxes [A, 3] and categories `build_street` would make.

    `procedural.street_map`: no Gaussians, the sizes come from the assets' first draws, so
    they match `build_street` exactly (tested).
    """
    m = street_map(seed, config)
    return m.road_map, m.actor_sizes, m.actor_categories


# --- the joint IDM run ------------------------------------------------------------------------


def _simulate(paths: Paths, s0: np.ndarray, v0: np.ndarray, active: np.ndarray, steps: int,
              idm: IdmParams, dt_s: float, ego_decel_mps2: float, ego_jerk_mps3: float,
              ego_speed_mps: float | None = None,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Everyone on their paths for `steps` steps: s, speed [steps + 1, N], valid.

    The last row is the expert: its IDM acceleration over each step is clamped to
    [-ego_decel, IDM max accel] and to within ego_jerk x dt of its previous step's, and it
    then moves at that constant acceleration (no reversing). With `ego_speed_mps` the last
    row instead holds that speed whatever is ahead (a constant-velocity driver, which the
    agents still react to).
    """
    s = torch.as_tensor(s0, dtype=torch.float64)[None]
    v = torch.as_tensor(v0, dtype=torch.float64)[None]
    valid = torch.as_tensor(active, dtype=torch.bool)[None]
    out_s, out_v, out_ok = [s[0]], [v[0]], [valid[0]]
    a_prev = 0.0
    for step in range(steps):
        boxes = path_boxes(paths, s)
        lead = find_leaders(paths, s, valid, boxes, v, valid, idm)
        s_old, v_old = s, v
        s, v, valid = idm_step(paths, s, v, valid, lead, idm, dt_s)
        if ego_speed_mps is not None:
            s, v = s.clone(), v.clone()
            s[0, -1] = s_old[0, -1] + ego_speed_mps * dt_s
            v[0, -1] = ego_speed_mps
            out_s.append(s[0])
            out_v.append(v[0])
            out_ok.append(valid[0])
            continue
        a = float(v[0, -1] - v_old[0, -1]) / dt_s
        lo, hi = -ego_decel_mps2, idm.max_accel_mps2
        if step > 0:
            jump = ego_jerk_mps3 * dt_s
            lo, hi = max(lo, a_prev - jump), min(hi, a_prev + jump)
        a = min(max(a, lo), hi)
        ve0 = float(v_old[0, -1])
        ve1 = ve0 + a * dt_s
        if ve1 < 0.0:  # stops within the step: no reversing
            ds_e = 0.5 * ve0 * ve0 / max(-a, 1e-9)
            ve1 = 0.0
        else:
            ds_e = 0.5 * (ve0 + ve1) * dt_s
        a_prev = (ve1 - ve0) / dt_s
        s = s.clone()
        v = v.clone()
        s[0, -1] = s_old[0, -1] + ds_e
        v[0, -1] = ve1
        out_s.append(s[0])
        out_v.append(v[0])
        out_ok.append(valid[0])
    return (torch.stack(out_s).numpy(), torch.stack(out_v).numpy(),
            torch.stack(out_ok).numpy())


def make_scenario(seed: int, config: ScenarioConfig = ScenarioConfig()) -> Scenario:
    """Draw the scenario of a seed (see the module docstring); no rendering, no Gaussians.

    Seeds of the hazard splits draw hazard scenes (`gsdrive_sim.core.hazard`).
    """
    if seed < 0:
        raise ValueError(f'seed must be >= 0, got {seed}')
    kind = hazard_kind(seed)
    if kind is not None:
        return _make_hazard_scenario(seed, kind, config, HazardConfig())
    dt = TRAJECTORY_SPEC.dt_s
    road_map, sizes, cats = street_road_map(seed, config.street)
    raster = RasterMap(*road_map.drivable_raster(), device='cpu')
    time_limit_cap = config.max_expert_steps + config.time_limit_slack_steps
    total_steps = time_limit_cap + config.log_padding_steps
    best = None
    for attempt in range(config.route_attempts):
        rng = np.random.default_rng([seed, 11, attempt])
        result = _draw(seed, config, road_map, raster, sizes, rng, total_steps, dt)
        if best is None or result['off_road_steps'] < best['off_road_steps']:
            best = result
        if result['off_road_steps'] == 0:
            break
    assert best is not None
    if best['off_road_steps']:
        logger.warning('scenario %d: the expert leaves the road or turns tighter than it can '
                       'steer (%d steps flagged); kept the best draw',
                       seed, best['off_road_steps'])
    return _scenario(seed, config, road_map, sizes, cats, best)


def _scenario(seed: int, config: ScenarioConfig, road_map: RoadMap, sizes: np.ndarray,
              cats: tuple[str, ...], r: dict, hazard: str | None = None,
              street_seed: int | None = None) -> Scenario:
    n_agents = sizes.shape[0]
    expert_steps = r['expert_steps']
    return Scenario(
        seed=int(seed), config=config, road_map=road_map,
        agent_ids=tuple(f'actor_{i}' for i in range(n_agents)), agent_categories=cats,
        agent_sizes=sizes, agent_paths=tuple(r['agent_paths']),
        agent_desired_speed_mps=r['agent_v0'],
        log_s_m=r['s'][:, :n_agents], log_speed_mps=r['v'][:, :n_agents],
        log_pose=r['pose'], log_valid=r['valid'][:, :n_agents],
        ego_log=r['ego_log'], ego_route_s_m=r['s'][:, -1], ego_initial_steer_rad=r['steer0'],
        ego_desired_speed_mps=float(r['ego_v0']), route_xy=r['route'],
        route_start_s_m=float(r['s'][0, -1]), goal_s_m=r['goal_s'],
        expert_steps=expert_steps,
        time_limit_steps=expert_steps + config.time_limit_slack_steps,
        removed_agents=tuple(r['removed']), hazard=hazard, street_seed=street_seed)


def _make_hazard_scenario(seed: int, kind: str, config: ScenarioConfig,
                          hazard: HazardConfig) -> Scenario:
    """A hazard scene (see `gsdrive_sim.core.hazard`): streets and draws are tried in a fixed
    order until one passes every check, else the draw that passed the most is kept."""
    if config.street.n_actors < 1:
        raise ValueError(f'hazard seed {seed} needs a street with actors (n_actors >= 1)')
    dt = TRAJECTORY_SPEC.dt_s
    total_steps = (config.max_expert_steps + config.time_limit_slack_steps
                   + config.log_padding_steps)
    best, best_score = None, -1
    for attempt in range(hazard.street_attempts):
        street = dataclasses.replace(config.street, layout=hazard_layout(seed, attempt))
        cfg = dataclasses.replace(config, street=street)
        sseed = street_seed(seed, attempt)
        road_map, sizes, cats = street_road_map(sseed, street)
        raster = RasterMap(*road_map.drivable_raster(), device='cpu')
        for draw in range(hazard.draws_per_street):
            rng = np.random.default_rng([seed, 19, attempt, draw])
            r = _draw_hazard(kind, cfg, hazard, road_map, raster, sizes, rng, total_steps, dt)
            if r is None:
                continue
            score = r['hazard_score']
            if score > best_score:
                best_score = score
                best = (cfg, road_map, sizes, cats, r, sseed)
            if score == _HAZARD_FULL_SCORE:
                break
        if best_score == _HAZARD_FULL_SCORE:
            break
    if best is None:
        raise RuntimeError(f'hazard seed {seed} ({kind}): no street fits the hazard')
    if best_score < _HAZARD_FULL_SCORE:
        logger.warning('hazard scenario %d (%s): no draw passed every check (score %d of %d); '
                       'kept the best', seed, kind, best_score, _HAZARD_FULL_SCORE)
    cfg, road_map, sizes, cats, r, sseed = best
    return _scenario(seed, cfg, road_map, sizes, cats, r, kind, sseed)


# A hazard draw's checks: on road, the expert past the hazard, a constant-velocity driver
# hits the hazard agent against the log and against reactive agents (one point each).
_HAZARD_FULL_SCORE = 4


def _draw_hazard(kind: str, config: ScenarioConfig, hazard: HazardConfig, road_map: RoadMap,
                 raster: RasterMap, sizes: np.ndarray, rng: np.random.Generator,
                 total_steps: int, dt: float) -> dict | None:
    """One hazard draw: route, ordinary agents, the hazard agent (actor 0), the joint run and
    its checks (`hazard_score`); None when the hazard does not fit or the safety pass would
    remove the hazard agent."""
    veh = config.vehicle
    picked = pick_route(kind, road_map, rng, config.min_route_ahead_m)
    if picked is None:
        return None
    spawn, chain = picked
    ego_lane = chain[0]
    route = chain_polyline(road_map, chain)
    limit = road_map.lanes[ego_lane].speed_limit_mps
    ego_v0 = limit * rng.uniform(*config.ego_speed_factor)
    ego_init_v = ego_v0 * rng.uniform(*hazard.initial_speed_factor)
    agents = _ordinary_agents(config, road_map, spawn, sizes, rng)
    route_s0 = float(road_map.project_to_lanes(road_map.spawn_points[spawn:spawn + 1, :2],
                                               [ego_lane])[1][0])
    front = route_s0 + veh.box_offset_m + 0.5 * veh.length_m
    h = place_hazard(kind, road_map, chain, route, front, ego_v0, ego_init_v, veh.width_m,
                     sizes[0], config.idm.comfort_decel_mps2, rng, hazard)
    if h is None:
        return None
    # The hazard agent is actor 0; ordinary agents that would shield it are left out.
    starts = np.array([_path_point(p, s) for p, s in zip(agents.paths, agents.s0,
                                                          strict=True)]).reshape(-1, 2)
    blocked = near_any(starts, h.keep_clear, hazard.corridor_clear_m + 2.0)
    active = [bool(a and not b) for a, b in zip(agents.active, blocked, strict=True)]
    agents = _Agents([h.path] + agents.paths[1:], [h.s0_m] + agents.s0[1:],
                     [h.desired_speed_mps] + agents.desired_speed_mps[1:],
                     [h.initial_speed_mps] + agents.initial_speed_mps[1:],
                     [True] + active[1:])
    r = _settle(config, raster, sizes, agents, route, route_s0, ego_v0, ego_init_v,
                total_steps, dt, protected=(0,))
    if r is None:
        return None
    # A constant-velocity driver (its initial speed, along the route) against the log and
    # against agents that react to it: does it hit the hazard agent before its goal?
    horizon = r['expert_steps'] + config.time_limit_slack_steps + 1
    s_cv = r['s'].copy()
    s_cv[:, -1] = route_s0 + ego_init_v * dt * np.arange(s_cv.shape[0])
    cv_log = _hits_before_goal(r['paths'], s_cv, r['valid'], horizon, r['goal_s'])
    s_re, _, valid_re = _simulate(r['paths'], r['s0'], r['v_init'], r['active'], horizon,
                                  config.idm, dt, config.expert_max_decel_mps2,
                                  config.expert_max_jerk_mps3, ego_speed_mps=ego_init_v)
    cv_reactive = _hits_before_goal(r['paths'], s_re, valid_re, horizon, r['goal_s'])
    past = r['goal_s'] > h.route_s_m
    r['hazard_score'] = (int(r['off_road_steps'] == 0) + int(past) + int(cv_log)
                         + int(cv_reactive))
    return r


def _path_point(path: np.ndarray, s_m: float) -> np.ndarray:  # [2]
    s = arc_length(path)
    return np.array([np.interp(s_m, s, path[:, 0]), np.interp(s_m, s, path[:, 1])])


def _hits_before_goal(paths: Paths, s: np.ndarray,  # [T + 1, N]
                      valid: np.ndarray,  # [T + 1, N]
                      horizon: int, goal_s_m: float) -> bool:
    """Does the ego (last row) touch agent 0 before it reaches the goal, within horizon?"""
    hits = _contacts(paths, s, valid, horizon, 0.0)[:, 0]  # [horizon]
    done = np.flatnonzero(s[:horizon, -1] >= goal_s_m)
    end = int(done[0]) if done.size else horizon
    return bool(hits[:end + 1].any())


@functools.lru_cache(maxsize=64)
def cached_scenario(seed: int, config: ScenarioConfig = ScenarioConfig()) -> Scenario:
    """`make_scenario`, memoised per process (scenarios are immutable)."""
    return make_scenario(seed, config)


def _draw(seed: int, config: ScenarioConfig, road_map: RoadMap, raster: RasterMap,
          sizes: np.ndarray, rng: np.random.Generator, total_steps: int, dt: float) -> dict:
    # Ego spawn and route.
    spawn = pick_ego_spawn(road_map, rng, ahead_m=60.0, behind_m=20.0,
                           approach_junction=bool(rng.random() < 0.6))
    ego_lane = int(road_map.spawn_lane_ids[spawn])
    ego_s = float(road_map.spawn_s_m[spawn])
    chain = lane_chain(road_map, ego_lane, ego_s + config.min_route_ahead_m, rng)
    route = chain_polyline(road_map, chain)
    limit = road_map.lanes[ego_lane].speed_limit_mps
    ego_v0 = limit * rng.uniform(*config.ego_speed_factor)
    ego_init_v = ego_v0 * rng.uniform(*config.initial_speed_factor)
    agents = _ordinary_agents(config, road_map, spawn, sizes, rng)
    route_s0 = float(road_map.project_to_lanes(road_map.spawn_points[spawn:spawn + 1, :2],
                                               [ego_lane])[1][0])
    # The route starts at the start of the ego lane, so its arc length is the lane's.
    result = _settle(config, raster, sizes, agents, route, route_s0, ego_v0, ego_init_v,
                     total_steps, dt)
    assert result is not None  # nothing is protected from the safety pass
    return result


class _Agents(NamedTuple):
    """The agents of a draw before the joint run (lists of A)."""

    paths: list[np.ndarray]
    s0: list[float]
    desired_speed_mps: list[float]
    initial_speed_mps: list[float]
    active: list[bool]


def _ordinary_agents(config: ScenarioConfig, road_map: RoadMap, spawn: int, sizes: np.ndarray,
                     rng: np.random.Generator) -> _Agents:
    """The street's actors on free spawn points, each on its lanes (some change lanes)."""
    n_agents = sizes.shape[0]
    poses = place_actors(road_map, spawn, sizes, rng, min_gap_m=3.0, ego_clearance_m=9.0)
    plain = np.array([not ln.in_junction for ln in road_map.lanes])
    lane_ids = np.flatnonzero(plain)
    agent_paths, agent_s0, agent_v0, agent_v_init, active = [], [], [], [], []
    for i in range(n_agents):
        x, y, z, yaw = poses[i]
        if z < -50.0:
            agent_paths.append(np.array([[1e6 + 100.0 * i, 0.0], [1e6 + 100.0 * i + 1.0, 0.0]]))
            agent_s0.append(0.0)
            agent_v0.append(1.0)
            agent_v_init.append(0.0)
            active.append(False)
            continue
        lid, s_lane, _, _ = road_map.project_to_lanes(np.array([[x, y]]), lane_ids)
        lane, s_lane = int(lid[0]), float(s_lane[0])
        ln = road_map.lanes[lane]
        neighbours = [k for k in (ln.left_id, ln.right_id) if k >= 0]
        s_start = s_lane + float(rng.uniform(8.0, 40.0))
        s_len = float(rng.uniform(30.0, 45.0))
        if (neighbours and rng.random() < config.lane_change_prob
                and s_start + s_len < ln.length_m - 5.0):
            target = neighbours[int(rng.integers(len(neighbours)))]
            path = lane_change_path(road_map, lane, target, s_start, s_len, rng,
                                    s_lane + 250.0)
        else:
            path = chain_polyline(road_map, lane_chain(road_map, lane, s_lane + 250.0, rng))
        agent_paths.append(path)
        agent_s0.append(s_lane)
        v_des = ln.speed_limit_mps * rng.uniform(*config.agent_speed_factor)
        agent_v0.append(v_des)
        agent_v_init.append(v_des * rng.uniform(*config.initial_speed_factor))
        active.append(True)
    return _Agents(agent_paths, agent_s0, agent_v0, agent_v_init, active)


def _contacts(paths: Paths, s: np.ndarray,  # [T + 1, N] arc lengths, the ego last
              valid: np.ndarray,  # [T + 1, N] bool
              horizon: int, clearance_m: float) -> np.ndarray:  # [horizon, N - 1] bool
    """Which agents the ego's box (grown by clearance_m on every side) touches at each of
    the first `horizon` steps.

    Contacts are looked for between the steps too (the simulator tests collisions at every
    sub-step): positions along the paths at `_SAFETY_SUBSTEPS` per step.
    """
    n_agents = s.shape[1] - 1
    s_h = torch.as_tensor(s[:horizon])
    frac = torch.arange(_SAFETY_SUBSTEPS, dtype=torch.float64) / _SAFETY_SUBSTEPS
    s_sub = s_h[:-1, None] + frac[None, :, None] * (s_h[1:] - s_h[:-1])[:, None]
    s_sub = torch.cat([s_sub.reshape(-1, s.shape[1]), s_h[-1:]])  # [(H - 1) S + 1, N]
    sub = path_boxes(paths, s_sub)
    ego_box = sub[:, -1].clone()
    ego_box[:, 2:4] += 2.0 * clearance_m
    ok_sub = torch.as_tensor(valid[:horizon, :-1])
    ok_sub = torch.cat([(ok_sub[:-1] & ok_sub[1:]).repeat_interleave(_SAFETY_SUBSTEPS, 0),
                        ok_sub[-1:]])
    hits_sub = (boxes_overlap(ego_box[:, None], sub[:, :-1]) & ok_sub).numpy()
    hits = np.zeros((horizon, n_agents), dtype=bool)  # [horizon, A]: by step
    np.logical_or.at(hits, np.arange(hits_sub.shape[0]) // _SAFETY_SUBSTEPS, hits_sub)
    return hits


def _settle(config: ScenarioConfig, raster: RasterMap, sizes: np.ndarray, agents: _Agents,
            route: np.ndarray, route_s0: float, ego_v0: float, ego_init_v: float,
            total_steps: int, dt: float, protected: tuple[int, ...] = ()) -> dict | None:
    """The joint IDM run, the safety pass (None if it would remove a protected agent), the
    expert log, its goal and the off-road check."""
    veh = config.vehicle
    n_agents = sizes.shape[0]
    agent_paths = agents.paths
    polylines = agent_paths + [route]
    all_sizes = np.concatenate([sizes, [[veh.length_m, veh.width_m, veh.height_m]]])
    offsets = np.concatenate([np.zeros(n_agents), [veh.box_offset_m]])
    v_des_all = np.array(agents.desired_speed_mps + [ego_v0])
    paths = make_paths(polylines, all_sizes, v_des_all, offsets)
    s0 = np.array(agents.s0 + [route_s0])
    v_init = np.array(agents.initial_speed_mps + [ego_init_v])
    active = np.array(agents.active + [True])
    removed: list[int] = []
    clear = config.expert_clearance_m
    route_len = float(paths.length_m[-1])
    while True:
        s, v, valid = _simulate(paths, s0, v_init, active, total_steps, config.idm, dt,
                                config.expert_max_decel_mps2, config.expert_max_jerk_mps3)
        reach = np.flatnonzero(s[:, -1] >= route_len - 15.0 - veh.box_offset_m)
        expert_steps = max(1, int(min(config.max_expert_steps,
                                      reach[0] if reach.size else 10 ** 9)))
        horizon = expert_steps + config.time_limit_slack_steps + 1
        boxes = path_boxes(paths, torch.as_tensor(s)).numpy()  # [T + 1, N, 5]
        hits = _contacts(paths, s, valid, horizon, clear)
        if not hits.any():
            break
        first = np.where(hits.any(0), hits.argmax(0), 10 ** 9)  # earliest contact
        worst = int(first.argmin())
        if worst in protected:
            return None
        active[worst] = False
        removed.append(worst)
    # Expert log, goal, off-road check.
    e_s = s[:, -1]
    xy, yaw = path_pose(paths, torch.as_tensor(s).T[None])  # [1, N, T + 1, ...]
    xy, yaw = xy[0].transpose(0, 1).numpy(), yaw[0].T.numpy()  # [T + 1, N, 2], [T + 1, N]
    off = raster.off_road(torch.as_tensor(boxes[:expert_steps + 1, -1])).numpy()
    # Curves tighter than the steering allows (with a margin) count as leaving the road.
    kappa_max = 0.8 * math.tan(veh.max_steer_rad) / veh.wheelbase_m
    route_kappa = polyline_curvature(np.asarray(route))
    driven = np.arange(len(route)) <= e_s[min(expert_steps + 1, len(e_s) - 1)] + 5.0
    off = off.astype(bool)
    if (route_kappa[driven] > kappa_max).any():
        off = off | True
    pose = np.concatenate([boxes[:, :-1, :2], boxes[:, :-1, 4:5]], axis=-1)
    pose[~valid[:, :-1]] = (1e6, 0.0, 0.0)
    kappa0 = signed_curvature(np.asarray(route), route_s0)
    return {
        'agent_paths': agent_paths, 'agent_v0': np.array(agents.desired_speed_mps), 's': s,
        'v': v, 'valid': valid, 'pose': pose,
        'ego_log': np.concatenate([xy[:, -1], yaw[:, -1:], v[:, -1:]], axis=1),
        'steer0': float(np.clip(math.atan(veh.wheelbase_m * kappa0), -veh.max_steer_rad,
                                veh.max_steer_rad)),
        'ego_v0': ego_v0, 'route': route, 'goal_s': float(e_s[expert_steps]) - 0.5,
        'expert_steps': expert_steps, 'removed': removed,
        'off_road_steps': int(off.sum()),
        'paths': paths, 's0': s0, 'v_init': v_init, 'active': active,
    }


def signed_curvature(route: np.ndarray, s_m: float, window_m: float = 4.0) -> float:
    """Heading change per metre of a polyline over +-window / 2 around arc length s."""
    s = arc_length(route)
    d = np.diff(route, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    mid = 0.5 * (s[1:] + s[:-1])
    lo, hi = max(s_m - 0.5 * window_m, mid[0]), min(s_m + 0.5 * window_m, mid[-1])
    if hi <= lo:
        return 0.0
    return float((np.interp(hi, mid, yaw) - np.interp(lo, mid, yaw)) / (hi - lo))
