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
leaves the road is replaced by another draw. The joint run and the safety pass are
`gsdrive_sim.core.scenario_run`'s.

Seeds split like the paper's 600/200 scenes (`gsdrive_sim.core.scenario_config`, with
`ScenarioConfig`; both re-exported here). The hazard family (`gsdrive_sim.core.hazard`:
cut-ins, stopped cars past a curve, junction crossings, slow leaders) has its own splits;
`make_scenario` draws a hazard scene for those seeds, whose hazard agent (actor 0) the
safety pass never removes.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass

import numpy as np
import torch

from gsdrive_msgs_py.core import TRAJECTORY_SPEC
from gsdrive_msgs_py.core.geometry import arc_length
from gsdrive_sim.core.agents import Paths
from gsdrive_sim.core.collision import RasterMap
from gsdrive_sim.core.hazard import (
    HazardConfig,
    hazard_kind,
    hazard_layout,
    near_any,
    pick_route,
    place_hazard,
    street_seed,
)
from gsdrive_sim.core.lane_paths import chain_polyline, lane_chain
from gsdrive_sim.core.procedural import StreetConfig, build_street, street_map
from gsdrive_sim.core.procedural.placement import pick_ego_spawn
from gsdrive_sim.core.road_map import RoadMap
from gsdrive_sim.core.scenario_config import SPLITS, ScenarioConfig, split_of, split_seeds
from gsdrive_sim.core.scenario_run import (
    DrawnAgents,
    contacts,
    ordinary_agents,
    settle,
    signed_curvature,
    simulate_joint,
)
from gsdrive_sim.core.scene import GaussianScene

# The names callers import from here (the config, splits and curvature live beside).
__all__ = [
    'SPLITS',
    'Scenario',
    'ScenarioConfig',
    'cached_scenario',
    'make_scenario',
    'signed_curvature',
    'split_of',
    'split_seeds',
    'street_road_map',
]

logger = logging.getLogger(__name__)
_DEFAULT_CONFIG = ScenarioConfig()  # the default draw (a frozen config: shared, never changed)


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

    def build_scene(
        self, device: torch.device | str = 'cpu', n_gaussians: int | None = None
    ) -> GaussianScene:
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
            raise ValueError(
                f'scene of seed {self.seed} has actor sizes {sizes.tolist()}, the '
                f'scenario {self.agent_sizes.tolist()}'
            )
        return scene


# --- the road map without Gaussians ---------------------------------------------------------


def street_road_map(
    seed: int,
    config: StreetConfig,
) -> tuple[RoadMap, np.ndarray, tuple[str, ...]]:
    """The road map and actor boxes [A, 3] and categories `build_street` would make.

    `procedural.street_map`: no Gaussians, the sizes come from the assets' first draws, so
    they match `build_street` exactly (tested).
    """
    m = street_map(seed, config)
    return m.road_map, m.actor_sizes, m.actor_categories


def make_scenario(seed: int, config: ScenarioConfig = _DEFAULT_CONFIG) -> Scenario:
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
        logger.warning(
            'scenario %d: the expert leaves the road or turns tighter than it can '
            'steer (%d steps flagged); kept the best draw',
            seed,
            best['off_road_steps'],
        )
    return _scenario(seed, config, road_map, sizes, cats, best)


def _scenario(
    seed: int,
    config: ScenarioConfig,
    road_map: RoadMap,
    sizes: np.ndarray,
    cats: tuple[str, ...],
    r: dict,
    hazard: str | None = None,
    street_seed: int | None = None,
) -> Scenario:
    n_agents = sizes.shape[0]
    expert_steps = r['expert_steps']
    return Scenario(
        seed=int(seed),
        config=config,
        road_map=road_map,
        agent_ids=tuple(f'actor_{i}' for i in range(n_agents)),
        agent_categories=cats,
        agent_sizes=sizes,
        agent_paths=tuple(r['agent_paths']),
        agent_desired_speed_mps=r['agent_v0'],
        log_s_m=r['s'][:, :n_agents],
        log_speed_mps=r['v'][:, :n_agents],
        log_pose=r['pose'],
        log_valid=r['valid'][:, :n_agents],
        ego_log=r['ego_log'],
        ego_route_s_m=r['s'][:, -1],
        ego_initial_steer_rad=r['steer0'],
        ego_desired_speed_mps=float(r['ego_v0']),
        route_xy=r['route'],
        route_start_s_m=float(r['s'][0, -1]),
        goal_s_m=r['goal_s'],
        expert_steps=expert_steps,
        time_limit_steps=expert_steps + config.time_limit_slack_steps,
        removed_agents=tuple(r['removed']),
        hazard=hazard,
        street_seed=street_seed,
    )


# Streets tried for a hazard seed whose first `HazardConfig.street_attempts` fit nothing, as
# a multiple of those (seed 30100 of hazard_train is one).
HAZARD_FALLBACK_FACTOR = 4


def _make_hazard_scenario(
    seed: int, kind: str, config: ScenarioConfig, hazard: HazardConfig
) -> Scenario:
    """A hazard scene (see `gsdrive_sim.core.hazard`): streets and draws are tried in a fixed
    order until one passes every check, else the draw that passed the most is kept. Where
    none of the first `street_attempts` streets fits the hazard at all, further streets are
    tried (up to `HAZARD_FALLBACK_FACTOR` times as many) until one does: a seed that fits
    within the first ones is built exactly as before."""
    if config.street.n_actors < 1:
        raise ValueError(f'hazard seed {seed} needs a street with actors (n_actors >= 1)')
    dt = TRAJECTORY_SPEC.dt_s
    total_steps = (
        config.max_expert_steps + config.time_limit_slack_steps + config.log_padding_steps
    )
    best, best_score = None, -1
    for attempt in range(hazard.street_attempts * HAZARD_FALLBACK_FACTOR):
        if attempt >= hazard.street_attempts and best is not None:
            break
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
        logger.warning(
            'hazard scenario %d (%s): no draw passed every check (score %d of %d); kept the best',
            seed,
            kind,
            best_score,
            _HAZARD_FULL_SCORE,
        )
    cfg, road_map, sizes, cats, r, sseed = best
    return _scenario(seed, cfg, road_map, sizes, cats, r, kind, sseed)


# A hazard draw's checks: on road, the expert past the hazard, a constant-velocity driver
# hits the hazard agent against the log and against reactive agents (one point each).
_HAZARD_FULL_SCORE = 4


def _draw_hazard(
    kind: str,
    config: ScenarioConfig,
    hazard: HazardConfig,
    road_map: RoadMap,
    raster: RasterMap,
    sizes: np.ndarray,
    rng: np.random.Generator,
    total_steps: int,
    dt: float,
) -> dict | None:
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
    agents = ordinary_agents(config, road_map, spawn, sizes, rng)
    route_s0 = float(
        road_map.project_to_lanes(road_map.spawn_points[spawn : spawn + 1, :2], [ego_lane])[1][0]
    )
    front = route_s0 + veh.box_offset_m + 0.5 * veh.length_m
    h = place_hazard(
        kind,
        road_map,
        chain,
        route,
        front,
        ego_v0,
        ego_init_v,
        veh.width_m,
        sizes[0],
        config.idm.comfort_decel_mps2,
        rng,
        hazard,
    )
    if h is None:
        return None
    # The hazard agent is actor 0; ordinary agents that would shield it are left out.
    starts = np.array(
        [_path_point(p, s) for p, s in zip(agents.paths, agents.s0, strict=True)]
    ).reshape(-1, 2)
    blocked = near_any(starts, h.keep_clear, hazard.corridor_clear_m + 2.0)
    active = [bool(a and not b) for a, b in zip(agents.active, blocked, strict=True)]
    agents = DrawnAgents(
        [h.path] + agents.paths[1:],
        [h.s0_m] + agents.s0[1:],
        [h.desired_speed_mps] + agents.desired_speed_mps[1:],
        [h.initial_speed_mps] + agents.initial_speed_mps[1:],
        [True] + active[1:],
    )
    r = settle(
        config,
        raster,
        sizes,
        agents,
        route,
        route_s0,
        ego_v0,
        ego_init_v,
        total_steps,
        dt,
        protected=(0,),
    )
    if r is None:
        return None
    # A constant-velocity driver (its initial speed, along the route) against the log and
    # against agents that react to it: does it hit the hazard agent before its goal?
    horizon = r['expert_steps'] + config.time_limit_slack_steps + 1
    s_cv = r['s'].copy()
    s_cv[:, -1] = route_s0 + ego_init_v * dt * np.arange(s_cv.shape[0])
    cv_log = _hits_before_goal(r['paths'], s_cv, r['valid'], horizon, r['goal_s'])
    s_re, _, valid_re = simulate_joint(
        r['paths'],
        r['s0'],
        r['v_init'],
        r['active'],
        horizon,
        config.idm,
        dt,
        config.expert_max_decel_mps2,
        config.expert_max_jerk_mps3,
        ego_speed_mps=ego_init_v,
    )
    cv_reactive = _hits_before_goal(r['paths'], s_re, valid_re, horizon, r['goal_s'])
    past = r['goal_s'] > h.route_s_m
    r['hazard_score'] = int(r['off_road_steps'] == 0) + int(past) + int(cv_log) + int(cv_reactive)
    return r


def _path_point(path: np.ndarray, s_m: float) -> np.ndarray:  # [2]
    s = arc_length(path)
    return np.array([np.interp(s_m, s, path[:, 0]), np.interp(s_m, s, path[:, 1])])


def _hits_before_goal(
    paths: Paths,
    s: np.ndarray,  # [T + 1, N]
    valid: np.ndarray,  # [T + 1, N]
    horizon: int,
    goal_s_m: float,
) -> bool:
    """Does the ego (last row) touch agent 0 before it reaches the goal, within horizon?"""
    hits = contacts(paths, s, valid, horizon, 0.0)[:, 0]  # [horizon]
    done = np.flatnonzero(s[:horizon, -1] >= goal_s_m)
    end = int(done[0]) if done.size else horizon
    return bool(hits[: end + 1].any())


@functools.lru_cache(maxsize=64)
def cached_scenario(seed: int, config: ScenarioConfig = _DEFAULT_CONFIG) -> Scenario:
    """`make_scenario`, memoised per process (scenarios are immutable)."""
    return make_scenario(seed, config)


def _draw(
    seed: int,
    config: ScenarioConfig,
    road_map: RoadMap,
    raster: RasterMap,
    sizes: np.ndarray,
    rng: np.random.Generator,
    total_steps: int,
    dt: float,
) -> dict:
    # Ego spawn and route.
    spawn = pick_ego_spawn(
        road_map, rng, ahead_m=60.0, behind_m=20.0, approach_junction=bool(rng.random() < 0.6)
    )
    ego_lane = int(road_map.spawn_lane_ids[spawn])
    ego_s = float(road_map.spawn_s_m[spawn])
    chain = lane_chain(road_map, ego_lane, ego_s + config.min_route_ahead_m, rng)
    route = chain_polyline(road_map, chain)
    limit = road_map.lanes[ego_lane].speed_limit_mps
    ego_v0 = limit * rng.uniform(*config.ego_speed_factor)
    ego_init_v = ego_v0 * rng.uniform(*config.initial_speed_factor)
    agents = ordinary_agents(config, road_map, spawn, sizes, rng)
    route_s0 = float(
        road_map.project_to_lanes(road_map.spawn_points[spawn : spawn + 1, :2], [ego_lane])[1][0]
    )
    # The route starts at the start of the ego lane, so its arc length is the lane's.
    result = settle(
        config, raster, sizes, agents, route, route_s0, ego_v0, ego_init_v, total_steps, dt
    )
    assert result is not None  # nothing is protected from the safety pass
    return result
