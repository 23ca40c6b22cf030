"""The driving simulator: immutable batched state, exact stepping, render-free probing.

API (what the sim node, the gymnasium env and trainers call)::

    scenario = make_scenario(seed)                         # gsdrive_sim.core.scenario
    sim = Simulator(scenario, SimConfig(), device='cpu')
    state = sim.reset(seed=0)                               # SimState, B = 1
    state = sim.reset_batch([0, 1, 2])                      # B = 3 (same scenario, own RNG)
    state, out = sim.step(state, waypoint_xy)               # waypoint_xy [B, 2] ego frame [m]
    out.reward            # [B] float64, sum of the weighted terms
    out.terms             # RewardTerms: survival, progress, completion, collision_dynamic,
                          #   collision_static, off_road, off_route, deviation, heading,
                          #   comfort_accel, comfort_jerk ([B] each; see reward.py)
    out.terminated        # [B] bool: collision, off-road, off-route or route complete
    out.truncated         # [B] bool: time limit only (and not terminated)
    out.info              # StepInfo: collided_dynamic, collided_static, off_road, deviated,
                          #   wrong_way, route_complete, time_limit ([B] bool), progress_m,
                          #   route_progress_m, lateral_offset_m, heading_error_rad,
                          #   speed_mps, accel_mps2, jerk_mps3 ([B] float),
                          #   step_index ([B] int64, index of the new state)
    returns = sim.probe(state, trajectories, horizon=6, gamma=0.9)  # [B, K]
    returns, actions = sim.probe(state, trajectories, 6, 0.9, return_actions=True)
                          # ProbeOutput: actions [B, K, H, 2] int64 anchor indices (x, y)
    images = sim.render(state, rig, b=0, backend='auto')   # RenderOutput color [C, H, W, 3]
    sim.ego_state(state, b) -> EgoState          # world frame
    sim.detections(state, b) -> Detections       # ego frame, agents and static obstacles
    sim.route(state, b) -> Route                 # world frame, the expert route + road edges
    sim.stamp_ns(state, b) -> int                # SIM_EPOCH_NS + step * 0.5 s
    sim.expert_waypoint(state) -> Tensor [B, 2]  # the expert's next waypoint (ego frame)
    sim.waypoint_from_action(index_xy) -> Tensor [B, 2]   # anchor indices -> waypoint
    sim.observation(state, b) -> Observation     # render-free part of the gym observation
    sim.done(state) -> Tensor [B] bool

State, snapshot, restore: `SimState` is a frozen dataclass of tensors with a leading batch
dim; `step` never mutates its input. A snapshot is keeping the object, a restore is passing
it to `step` again. Randomness (reset perturbations, optional action noise) comes from a
counter-based generator whose key and counter live in the state, so a restored state
replays bit-identically.

Collisions and off-road are tested at every dynamics sub-step (`_sweep`), in real steps and
probes alike, so fast cars cannot pass through each other within a step.

Time: sim time starts at `SIM_EPOCH_NS` (1e9 ns) and advances `TRAJECTORY_SPEC.dt_s`
(0.5 s) per step. Stepping an element that is already done (terminated or truncated)
leaves it unchanged with zero reward and its flags repeated; the node should refuse that.

Probing (`probe`): the K candidates [B, K, T, 2] (ego frame of `state`, point j at
(j + 1) * 0.5 s) are mapped to the world frame once; if the horizon H exceeds T they are
extended at constant velocity from their last segment (the segment from the ego to the
first point when T = 1). The batch is expanded to B * K and stepped H times with the very
same `step` code (ego dynamics, agents, collisions, rewards); at probe step h the target is
candidate point h re-expressed in the ego frame of the probe state at step h. What is
executed is `SimConfig.probe_execution`:
- 'anchors' (the default; the paper: "each predicted trajectory is converted into
  executable action anchors following the action logit construction"): the target snapped
  to the nearest anchor on each axis of the config's grid (points outside the grid's box
  go to its edge anchor), i.e. the argmax of the policy's action logits for a one-mode
  trajectory whose first point is the target. This is the action the policy would take if
  it replanned the candidate at every step, so a candidate earns only what the action
  space can drive; `probe(..., return_actions=True)` also returns the executed anchor
  indices, and executing them with `step(state, waypoint_from_action(...))` replays the
  probe (see the RNG and the time limit below).
- 'continuous': the target itself, as a waypoint the action space may not hold (the first
  release's probe; an optimistic upper bound).
The return is sum_{h=0}^{H-1} gamma^h r_h, where r_h is the reward of the transition from
probe state h to h + 1: H rewards (the paper's sum_{h=0}^{H} counts H + 1; we count the
rewards of the H transitions the trajectory drives). A candidate that terminates
(collision, off-road, off-route, route complete) stops earning. The episode's time limit
does not apply inside a probe: a candidate rolls on to H however close the limit is, and
completing the route pays the survival bonus of the probe steps left (H - h - 1 at probe
step h) instead of the episode's, so a probe's returns do not depend on how far the time
limit is (there, and only there, a probe differs from real steps: those truncate at the
limit and pay a completion the survival to it). A state that is already done earns
nothing. `state` itself is untouched.

The probe's action noise (`action_noise_m`) comes from its own stream: the state's key
salted (`probe_rng_key`) with the real step's counters (c + h at probe step h), so a probe
is deterministic per state but does not know the noise of the real steps to come; real
steps from `state.replace(rng_key=probe_rng_key(state.rng_key))` draw the probe's noise.
It is drawn up front for all H steps; with `compile_probe` the H steps then run as one
torch.compile graph of the same `_transition` code (equal to the eager probe to ~1e-15;
`_compiled_rollout`).
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
import torch.fx.experimental._config as fx_config
from torch import Tensor

from gsdrive_msgs_py.core import (
    DEFAULT_ANCHOR_GRID,
    STATIC_TRACK_ID_BASE,
    TRAJECTORY_SPEC,
    AnchorGrid,
    CameraRig,
    Detections,
    EgoState,
    Route,
)
from gsdrive_msgs_py.core.checks import require_finite
from gsdrive_msgs_py.core.types import AGENT_CATEGORIES, canonical_category
from gsdrive_sim.core.agents import find_leaders, idm_step, make_paths, path_pose
from gsdrive_sim.core.collision import RasterMap, box_features, sat_overlap
from gsdrive_sim.core.dynamics import (
    DynamicsConfig,
    EgoKinematics,
    StepDynamics,
    bicycle_step,
    ego_box,
    ego_to_world,
    world_to_ego,
)
from gsdrive_sim.core.render import RasterConfig, RenderOutput
from gsdrive_sim.core.render_rig import ego_pose, render_rig, to_rgb8
from gsdrive_sim.core.reward import (
    RewardConfig,
    RewardTerms,
    RouteEvents,
    base_reward,
    off_route,
)
from gsdrive_sim.core.road_map import polyline_normals
from gsdrive_sim.core.scenario import Scenario
from gsdrive_sim.core.scene import GaussianScene
from gsdrive_sim.core.state import (
    SIM_EPOCH_NS,
    SimState,
    rng_key_from_seed,
    rng_normal,
    splitmix64,
)

logger = logging.getLogger(__name__)

_DTYPE = torch.float64
# RNG streams: one per use, so adding a use never shifts another's numbers.
_STREAM_RESET = 1
_STREAM_ACTION = 2
# The salt of the probe's RNG key (`probe_rng_key`): a probe draws its own numbers.
_PROBE_KEY_SALT = 0x5052_4F42_4520_4B31  # 'PROBE K1'
PROBE_EXECUTIONS = ('anchors', 'continuous')
# Widest road edge searched beside the route (`RoadMap.edge_offsets`) [m].
ROAD_EDGE_SEARCH_M = 12.0


def probe_rng_key(key: Tensor,  # [N] int64 a state's RNG keys
                  ) -> Tensor:  # [N] int64
    """The RNG keys a probe draws its action noise from (unrelated to the real steps')."""
    return splitmix64(key ^ _PROBE_KEY_SALT)


@dataclass(frozen=True)
class SimConfig:
    """Simulator options (the vehicle and the IDM come from the scenario's config).

    Attributes:
        dynamics: Step length and integration sub-steps (dt_s must match the trajectory
            spec's step).
        reward: Weights of the base reward.
        reactive_agents: Override of the scenario's agent mode (None: the scenario's).
        anchor_grid: The action grid (`waypoint_from_action`).
        time_limit_steps: Override of the scenario's time limit (None: the scenario's).
        reset_lateral_noise_m: Std of a lateral offset of the ego at reset [m].
        reset_yaw_noise_rad: Std of a heading offset at reset [rad].
        reset_speed_noise_mps: Std of a speed offset at reset [m/s].
        action_noise_m: Std of a Gaussian perturbation of every waypoint [m].
        route_points: Route samples ahead of the ego in an observation.
        route_spacing_m: Their spacing [m].
        max_detections: Rows of the padded detection array of an observation (agents
            and static obstacles, nearest first; a street holds 5-30 obstacles within
            the default range, so 48 leaves room for its agents).
        detection_range_m: Agents and static obstacles whose centre lies farther than
            this from the ego are not detected [m].
        scene_n_gaussians: Gaussian budget of the scene built for rendering (None: the
            scenario's street config).
        route_window_m: Route projection searches [s - window / 4, s + window] [m].
        compile_probe: Run `probe`'s H steps as one torch.compile graph (what trainers
            want): ~3.5x faster on 2 CPU cores (2.2 against 8.3 ms at K=5, H=6) after a
            one-off compile per process, horizon, agent mode and probe execution (30-90 s
            there); the graph then serves every scenario and batch size.
        probe_execution: What a probe step executes: 'anchors' (the candidate's target
            snapped to the nearest anchor pair, what the policy can do) or 'continuous'
            (the target itself); see the module docstring.
    """

    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    reactive_agents: bool | None = None
    anchor_grid: AnchorGrid = DEFAULT_ANCHOR_GRID
    time_limit_steps: int | None = None
    reset_lateral_noise_m: float = 0.0
    reset_yaw_noise_rad: float = 0.0
    reset_speed_noise_mps: float = 0.0
    action_noise_m: float = 0.0
    route_points: int = 20
    route_spacing_m: float = 2.0
    max_detections: int = 48
    detection_range_m: float = 60.0
    scene_n_gaussians: int | None = None
    route_window_m: float = 40.0
    compile_probe: bool = False
    probe_execution: str = 'anchors'

    def __post_init__(self) -> None:
        if abs(self.dynamics.dt_s - TRAJECTORY_SPEC.dt_s) > 1e-12:
            raise ValueError(f'dynamics.dt_s {self.dynamics.dt_s} must equal the trajectory '
                             f'step {TRAJECTORY_SPEC.dt_s}')
        if self.time_limit_steps is not None and self.time_limit_steps < 1:
            raise ValueError(f'time_limit_steps must be >= 1, got {self.time_limit_steps}')
        require_finite(self, ('reset_lateral_noise_m', 'reset_yaw_noise_rad',
                              'reset_speed_noise_mps', 'action_noise_m'), positive=False)
        if self.route_points < 2 or self.max_detections < 1:
            raise ValueError('route_points must be >= 2 and max_detections >= 1')
        require_finite(self, ('route_spacing_m', 'detection_range_m', 'route_window_m'),
                       positive=True)
        if self.probe_execution not in PROBE_EXECUTIONS:
            raise ValueError(f'probe_execution must be one of {PROBE_EXECUTIONS}, got '
                             f'{self.probe_execution!r}')


# The events that end an episode, in the order an outcome is named by (the first set).
EPISODE_EVENTS = ('collided_dynamic', 'collided_static', 'off_road', 'deviated', 'wrong_way',
                  'route_complete', 'time_limit')


class StepInfo(NamedTuple):
    """What happened in a step, each [B].

    Attributes:
        collided_dynamic: The ego box overlapped an agent box at some sub-step.
        collided_static: The ego box overlapped a static obstacle at some sub-step.
        off_road: A footprint corner left the drivable area at some sub-step.
        deviated: The ego ended the step more than `RewardConfig.max_deviation_m` from
            the route.
        wrong_way: The ego ended the step facing more than `RewardConfig.wrong_way_rad`
            away from the route.
        route_complete: The ego reached the route's goal.
        time_limit: The new step index reached the time limit.
        progress_m: Metres gained along the route this step.
        route_progress_m: Route arc length of the ego.
        lateral_offset_m: Signed offset from the route (left positive) [m].
        heading_error_rad: Ego heading minus the route's [rad].
        speed_mps: Ego speed at the end of the step.
        accel_long_mps2, accel_lat_mps2: Mean accelerations of the step.
        jerk_mps3: Norm of the acceleration change per second.
        step_index: Step index of the new state (int64).
    """

    collided_dynamic: Tensor
    collided_static: Tensor
    off_road: Tensor
    deviated: Tensor
    wrong_way: Tensor
    route_complete: Tensor
    time_limit: Tensor
    progress_m: Tensor
    route_progress_m: Tensor
    lateral_offset_m: Tensor
    heading_error_rad: Tensor
    speed_mps: Tensor
    accel_long_mps2: Tensor
    accel_lat_mps2: Tensor
    jerk_mps3: Tensor
    step_index: Tensor


class StepOutput(NamedTuple):
    """reward [B], terms, terminated [B], truncated [B], info."""

    reward: Tensor
    terms: RewardTerms
    terminated: Tensor
    truncated: Tensor
    info: StepInfo


class ProbeOutput(NamedTuple):
    """What `probe(..., return_actions=True)` returns.

    Attributes:
        returns: [B, K] float64 discounted returns.
        actions: [B, K, H, 2] int64 anchor indices (x, y) executed at every probe step
            (`waypoint_from_action` names their waypoints); after a candidate has
            terminated, the anchors its frozen state would take (not executed).
    """

    returns: Tensor
    actions: Tensor


class Observation(NamedTuple):
    """The render-free part of an observation of one batch element (numpy).

    Attributes:
        detections: [D, 10] rows (x, y, z, length, width, height, yaw, vx, vy, track_id)
            in the ego frame (velocity world-fixed, expressed in ego axes), zero padded:
            the agents and static obstacles of `Simulator.detections`, nearest first
            (track ids from STATIC_TRACK_ID_BASE up are static obstacles).
        detections_mask: [D] bool, True for a real row.
        ego: [2] (speed [m/s], yaw rate [rad/s]).
        route: [R, 2] route points ahead of the ego, ego frame [m].
        detection_categories: [D] int64 index of each row's category in the contract's
            AGENT_CATEGORIES (0 on padding rows).
        road_edges: [R, 2, 2] the drivable area's edge (left, right) beside each route
            point, ego frame [m] (`Simulator.road_edges_ahead`).
    """

    detections: np.ndarray
    detections_mask: np.ndarray
    ego: np.ndarray
    route: np.ndarray
    detection_categories: np.ndarray
    road_edges: np.ndarray


class Simulator:
    """One scenario, simulated in batches of independent copies (see the module docstring).

    Args:
        scenario: The map, logs and route.
        config: Simulator options.
        device: Where every tensor lives.
    """

    def __init__(self, scenario: Scenario, config: SimConfig | None = None,
                 device: torch.device | str = 'cpu') -> None:
        self.scenario = scenario
        self.config = config = SimConfig() if config is None else config
        self.device = dev = torch.device(device)
        self.vehicle = scenario.config.vehicle
        self.idm = scenario.config.idm
        self.reactive = (scenario.config.reactive_agents if config.reactive_agents is None
                         else config.reactive_agents)
        self.time_limit_steps = (scenario.time_limit_steps if config.time_limit_steps is None
                                 else config.time_limit_steps)
        self.dt_s = config.dynamics.dt_s
        rm = scenario.road_map

        def t(a: np.ndarray, dtype: torch.dtype = _DTYPE) -> Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=dev)

        self.raster = RasterMap(*rm.drivable_raster(), device=dev)
        obs = rm.obstacles
        self.obstacle_boxes = t(np.stack([obs[:, 0], obs[:, 1], obs[:, 3], obs[:, 4],
                                          obs[:, 6]], axis=1).reshape(-1, 5))  # [O, 5]
        self.log_pose = t(scenario.log_pose)  # [T + 1, A, 3]
        self.log_speed = t(scenario.log_speed_mps)  # [T + 1, A]
        self.log_s = t(scenario.log_s_m)
        self.log_valid = t(scenario.log_valid, torch.bool)
        self.log_last = scenario.log_steps
        self.agent_sizes = t(scenario.agent_sizes).reshape(-1, 3)  # [A, 3]
        self.agent_paths = make_paths(list(scenario.agent_paths), scenario.agent_sizes,
                                      scenario.agent_desired_speed_mps, device=dev)
        self.ego_log = t(scenario.ego_log)  # [T + 1, 4]
        self.ego_route_s = t(scenario.ego_route_s_m)  # [T + 1]
        route = scenario.route_xy
        self.route_xy = t(route)  # [R, 2]
        self.route_a = t(route[:-1])  # [R - 1, 2] segment starts
        d = np.diff(route, axis=0)
        self.route_d = t(d)
        self.route_len2 = t(np.maximum((d * d).sum(1), 1e-12))
        self.route_seg_s = t(scenario.route_s_m[:-1])
        self.route_s = t(scenario.route_s_m)
        self.goal_s_m = float(scenario.goal_s_m)
        self._scene: GaussianScene | None = None
        self._prepare_step()

    def _prepare_step(self) -> None:
        """Per-scenario tensors of `_step`, made once: a step is a few hundred tiny tensor
        ops, so everything that does not depend on the state is precomputed here.

        Static obstacles are held as `box_features` rows (cx, cy, cos, sin, half length,
        half width), tested against the ego at every sub-step with one `sat_overlap`.
        """
        dev, veh = self.device, self.vehicle
        self._obstacle_feat = box_features(self.obstacle_boxes)  # [O, 6]
        self._agent_half = 0.5 * self.agent_sizes[:, :2]  # [A, 2]
        # The ego footprint: half extents and the corner offsets of `box_corners_torch`.
        hl, hw = 0.5 * veh.length_m, 0.5 * veh.width_m
        self._ego_half = (hl, hw)
        self._ego_corner_x = torch.tensor([hl, -hl, -hl, hl], dtype=_DTYPE, device=dev)
        self._ego_corner_y = torch.tensor([hw, hw, -hw, -hw], dtype=_DTYPE, device=dev)
        self.route_len = torch.sqrt(self.route_len2)  # [R - 1] segment lengths
        # Scenario numbers the step compares against, as 0-d tensors: the compiled probe
        # reads them as data, so one graph serves every scenario (see `_rollout`).
        self._goal_s = torch.tensor(self.goal_s_m, dtype=_DTYPE, device=dev)
        self._time_limit = torch.tensor(self.time_limit_steps, dtype=torch.int64, device=dev)
        grid = self.config.anchor_grid
        self._anchors_x = torch.as_tensor(grid.anchors_x, dtype=_DTYPE, device=dev)  # [Nx]
        self._anchors_y = torch.as_tensor(grid.anchors_y, dtype=_DTYPE, device=dev)  # [Ny]

    # --- reset ----------------------------------------------------------------------------

    def reset(self, seed: int = 0) -> SimState:
        """A fresh episode, B = 1; the seed keys the state's RNG."""
        return self.reset_batch([seed])

    def reset_batch(self, seeds: Sequence[int]) -> SimState:
        """A fresh episode per seed (B = len(seeds)), all of this scenario."""
        if len(seeds) < 1:
            raise ValueError('reset_batch needs at least one seed')
        dev, cfg = self.device, self.config
        b = len(seeds)
        key = rng_key_from_seed([int(s) for s in seeds], dev)
        counter = torch.zeros(b, dtype=torch.int64, device=dev)
        noise = rng_normal(key, counter, 3, _STREAM_RESET)  # [B, 3]
        e0 = self.ego_log[0]
        yaw = e0[2] + cfg.reset_yaw_noise_rad * noise[:, 1]
        lat = cfg.reset_lateral_noise_m * noise[:, 0]
        xy = e0[None, :2] + lat[:, None] * torch.stack([-torch.sin(e0[2]), torch.cos(e0[2])])
        speed = (e0[3] + cfg.reset_speed_noise_mps * noise[:, 2]).clamp_min(0.0)
        steer = torch.full((b,), self.scenario.ego_initial_steer_rad, dtype=_DTYPE,
                           device=dev)
        start_s = torch.full((b,), self.scenario.route_start_s_m, dtype=_DTYPE, device=dev)
        route_s = self._project_route(xy, start_s)
        false = torch.zeros(b, dtype=torch.bool, device=dev)
        return SimState(
            step=torch.zeros(b, dtype=torch.int64, device=dev), ego_xy_m=xy,
            ego_yaw_rad=yaw, ego_speed_mps=speed, ego_steer_rad=steer,
            ego_yaw_rate_rps=speed * torch.tan(steer) / self.vehicle.wheelbase_m,
            ego_accel_mps2=torch.zeros(b, 2, dtype=_DTYPE, device=dev), route_s_m=route_s,
            agent_pose=self.log_pose[0].expand(b, -1, -1).clone(),
            agent_speed_mps=self.log_speed[0].expand(b, -1).clone(),
            agent_s_m=self.log_s[0].expand(b, -1).clone(),
            agent_valid=self.log_valid[0].expand(b, -1).clone(),
            terminated=false, truncated=false.clone(), rng_key=key,
            rng_counter=counter + 1)

    # --- step -----------------------------------------------------------------------------

    def step(self, state: SimState, waypoint_xy: Tensor,  # [B, 2] ego frame [m]
             ) -> tuple[SimState, StepOutput]:
        """Advance every batch element by one step towards its waypoint.

        Raises:
            ValueError: waypoint_xy is not [B, 2] or holds NaN/inf.
        """
        b = state.batch_size
        wp = torch.as_tensor(waypoint_xy, device=self.device).to(_DTYPE)
        if tuple(wp.shape) != (b, 2):
            raise ValueError(f'waypoint_xy must be [{b}, 2], got {list(wp.shape)}')
        if not bool(torch.isfinite(wp).all()):
            raise ValueError(f'waypoint_xy contains NaN/inf: {wp.tolist()}')
        return self._step(state, wp)

    def _step(self, state: SimState, wp: Tensor) -> tuple[SimState, StepOutput]:
        return self._transition(state, wp + self._action_noise(state.rng_key,
                                                               state.rng_counter))

    def _action_noise(self, key: Tensor, counter: Tensor,  # [N] int64 each
                      ) -> Tensor | float:  # [N, 2] [m], or 0.0 without action noise
        """The waypoint perturbation drawn at RNG (key, counter)."""
        noise = self.config.action_noise_m
        if noise <= 0:
            return 0.0
        return noise * rng_normal(key, counter, 2, _STREAM_ACTION)

    def _transition(self, state: SimState, wp: Tensor,
                    probe_steps_left: int | None = None) -> tuple[SimState, StepOutput]:
        """One step to the (perturbed) waypoint: everything of `step` but the RNG draw.

        The compiled probe runs exactly this (int64 RNG arithmetic stays out of compiled
        graphs: Inductor folds wrapping constants with unbounded integers). A probe step
        passes `probe_steps_left` (the probe steps after this one): the time limit then
        neither truncates nor counts, and a completion pays the survival of those steps.
        """
        cfg, veh = self.config, self.vehicle
        ex, ey = state.ego_xy_m.unbind(1)
        ego = EgoKinematics(ex, ey, state.ego_yaw_rad, state.ego_speed_mps, state.ego_steer_rad)
        dyn = bicycle_step(ego, wp, veh, cfg.dynamics)
        x, y, yaw = dyn.state.x_m, dyn.state.y_m, dyn.state.yaw_rad
        xy = torch.stack([x, y], dim=1)
        step = state.step + 1
        if self.reactive:
            a_pose, a_speed, a_s, a_valid = self._agents_reactive(state)
        else:
            idx = step.clamp(max=self.log_pose.shape[0] - 1)  # a shape, not an int: see `_rollout`
            a_pose, a_speed = self.log_pose[idx], self.log_speed[idx]
            a_s, a_valid = self.log_s[idx], self.log_valid[idx]
        hit_dyn, hit_static, off_road = self._sweep(state, dyn, a_pose, a_valid)
        route_s, seg = self._project_route_segment(xy, state.route_s_m)
        progress = route_s - state.route_s_m
        lateral, heading_err = self._route_offsets(xy, yaw, route_s, seg)
        complete = route_s >= self._goal_s
        if probe_steps_left is None:
            steps_left = (self._time_limit - step).clamp_min(0).to(_DTYPE)
        else:
            steps_left = torch.full_like(progress, float(probe_steps_left))
        route_ev = RouteEvents(lateral, heading_err, complete, steps_left)
        deviated, wrong_way = off_route(route_ev, cfg.reward)
        terms, jerk = base_reward(progress, hit_dyn, hit_static, off_road, route_ev,
                                  dyn.accel_mps2, state.ego_accel_mps2, self.dt_s, cfg.reward)
        terminated = hit_dyn | hit_static | off_road | deviated | wrong_way | complete
        time_limit = (step >= self._time_limit if probe_steps_left is None
                      else torch.zeros_like(complete))
        truncated = time_limit & ~terminated
        new = SimState(step=step, ego_xy_m=xy, ego_yaw_rad=yaw,
                       ego_speed_mps=dyn.state.speed_mps, ego_steer_rad=dyn.state.steer_rad,
                       ego_yaw_rate_rps=dyn.yaw_rate_rps, ego_accel_mps2=dyn.accel_mps2,
                       route_s_m=route_s, agent_pose=a_pose, agent_speed_mps=a_speed,
                       agent_s_m=a_s, agent_valid=a_valid, terminated=terminated,
                       truncated=truncated, rng_key=state.rng_key,
                       rng_counter=state.rng_counter + 1)
        accel = dyn.accel_mps2.unbind(1)
        info = StepInfo(hit_dyn, hit_static, off_road, deviated, wrong_way, complete,
                        time_limit, progress, route_s, lateral, heading_err,
                        dyn.state.speed_mps, accel[0], accel[1], jerk, step)
        done = state.done
        # Compiled (the probe), the masking always runs: a data-dependent branch would
        # split the graph; eagerly it is skipped when nothing is done (most steps).
        if torch.compiler.is_compiling() or bool(done.any()):
            # Finished elements stay as they were, earn nothing and repeat their flags.
            keep = ~done
            old = state.tensors()
            masks = {t.ndim: _batch_mask(done, t.ndim) for t in old.values()}
            new = SimState(**{k: torch.where(masks[o.ndim], o, n) for (k, o), n in
                              zip(old.items(), new.tensors().values(), strict=True)})
            terms = terms.masked(keep)
            info = StepInfo(*(torch.where(done, 0, v) if v.dtype != torch.bool else v & keep
                              for v in info))
            info = info._replace(step_index=new.step, route_progress_m=new.route_s_m)
            terminated, truncated = new.terminated, new.truncated
        return new, StepOutput(terms.total(), terms, terminated, truncated, info)

    def _sweep(self, state: SimState, dyn: StepDynamics,
               a_pose: Tensor,  # [B, A, 3] agents at the end of the step
               a_valid: Tensor,  # [B, A] bool
               ) -> tuple[Tensor, Tensor, Tensor]:  # [B] bool each
        """Collisions (dynamic, static) and off-road at every dynamics sub-step.

        The ego is where the integrator put it at the end of each sub-step; agents move
        linearly (position, and heading the short way round) from their pose at the start
        of the step to the end, and count at a sub-step only when valid at both ends (the
        last sub-step: at the end). At 20 m/s a sub-step is 1 m, a fifth of a car: two cars
        cannot pass through each other between tests.
        """
        veh = self.vehicle
        n_sub = dyn.substep_yaw_rad.shape[1]
        yaw = dyn.substep_yaw_rad  # [B, S]
        c, s = torch.cos(yaw), torch.sin(yaw)
        off = veh.box_offset_m
        cx = dyn.substep_xy_m[..., 0] + off * c  # [B, S] ego box centre
        cy = dyn.substep_xy_m[..., 1] + off * s
        frac = torch.arange(1, n_sub + 1, dtype=_DTYPE, device=self.device) / n_sub  # [S]
        p0 = state.agent_pose  # [B, A, 3]
        d_xy = a_pose[..., :2] - p0[..., :2]
        d_yaw = torch.remainder(a_pose[..., 2] - p0[..., 2] + math.pi, 2.0 * math.pi) - math.pi
        f = frac[None, :, None]  # [1, S, 1]
        ax = p0[:, None, :, 0] + f * d_xy[:, None, :, 0]  # [B, S, A]
        ay = p0[:, None, :, 1] + f * d_xy[:, None, :, 1]
        ayaw = p0[:, None, :, 2] + f * d_yaw[:, None]
        last = (frac >= 1.0)[None, :, None]  # [1, S, 1]
        a_ok = torch.where(last, a_valid[:, None], (a_valid & state.agent_valid)[:, None])
        hl, hw = self._ego_half
        e = (cx[..., None], cy[..., None], c[..., None], s[..., None])  # [B, S, 1] each
        half = self._agent_half  # [A, 2]
        hit_a = sat_overlap(*e, hl, hw, ax, ay, torch.cos(ayaw), torch.sin(ayaw),
                            half[:, 0], half[:, 1]) & a_ok  # [B, S, A]
        ob = self._obstacle_feat  # [O, 6]
        hit_o = sat_overlap(*e, hl, hw, *ob.unbind(-1))  # [B, S, O]
        lx, ly = self._ego_corner_x, self._ego_corner_y  # [4]
        px = cx[..., None] + c[..., None] * lx - s[..., None] * ly  # [B, S, 4]
        py = cy[..., None] + s[..., None] * lx + c[..., None] * ly
        road = self.raster.lookup_xy(px, py)  # [B, S, 4]
        return (hit_a.flatten(1).any(1), hit_o.flatten(1).any(1),
                ~road.flatten(1).all(1))

    def _route_offsets(self, xy: Tensor,  # [B, 2] world [m]
                       yaw: Tensor,  # [B]
                       route_s: Tensor,  # [B] the ego's route arc length
                       seg: Tensor,  # [B] long, the route segment it projects on
                       ) -> tuple[Tensor, Tensor]:  # lateral [B] [m], heading error [B]
        """Signed lateral offset (left positive) from the route at `route_s`, and the ego
        heading minus the route's there, wrapped to [-pi, pi]."""
        d = self.route_d[seg]  # [B, 2]
        t = d / self.route_len[seg][:, None]
        rel = xy - (self.route_a[seg] + (route_s - self.route_seg_s[seg])[:, None] * t)
        lateral = t[:, 0] * rel[:, 1] - t[:, 1] * rel[:, 0]
        err = yaw - torch.atan2(d[:, 1], d[:, 0])
        return lateral, torch.remainder(err + math.pi, 2.0 * math.pi) - math.pi

    def _agents_reactive(self, state: SimState) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        paths = self.agent_paths
        b = state.batch_size
        a_boxes = torch.cat([state.agent_pose[..., :2], self.agent_sizes[None, :, :2].expand(
            b, -1, -1), state.agent_pose[..., 2:3]], dim=-1)  # [B, A, 5]
        e_box = ego_box(state.ego_xy_m, state.ego_yaw_rad, self.vehicle)[:, None]  # [B, 1, 5]
        boxes = torch.cat([a_boxes, e_box], dim=1)
        speeds = torch.cat([state.agent_speed_mps, state.ego_speed_mps[:, None]], dim=1)
        ok = torch.cat([state.agent_valid, torch.ones(b, 1, dtype=torch.bool,
                                                      device=self.device)], dim=1)
        lead = find_leaders(paths, state.agent_s_m, state.agent_valid, boxes, speeds, ok,
                            self.idm)
        s, v, valid = idm_step(paths, state.agent_s_m, state.agent_speed_mps,
                               state.agent_valid, lead, self.idm, self.dt_s)
        xy, yaw = path_pose(paths, s)
        pose = torch.cat([xy, yaw[..., None]], dim=-1)
        pose = torch.where(valid[..., None], pose, state.agent_pose)
        return pose, v, s, valid

    def _project_route(self, xy: Tensor,  # [B, 2]
                       prev_s: Tensor,  # [B]
                       ) -> Tensor:  # [B] route arc length
        """Nearest route point among segments near the previous arc length."""
        return self._project_route_segment(xy, prev_s)[0]

    def _project_route_segment(self, xy: Tensor,  # [B, 2]
                               prev_s: Tensor,  # [B]
                               ) -> tuple[Tensor, Tensor]:  # s [B] [m], segment [B] long
        """`_project_route`, with the index of the segment the point projects on."""
        d = self.route_d  # [S, 2]
        rel = xy[:, None, :] - self.route_a  # [B, S, 2]
        u = ((rel * d).sum(-1) / self.route_len2).clamp(0.0, 1.0)  # [B, S]
        e = rel - u[..., None] * d
        dist2 = (e * e).sum(-1)
        w = self.config.route_window_m
        prev = prev_s[:, None]
        seg_s = self.route_seg_s  # [S]
        outside = (seg_s < prev - 0.25 * w - 1.0) | (seg_s > prev + w)
        best = torch.where(outside, math.inf, dist2).argmin(1, keepdim=True)  # [B, 1]
        u_b = torch.gather(u, 1, best)[:, 0]
        best = best[:, 0]
        return seg_s[best] + u_b * self.route_len[best], best

    # --- probing --------------------------------------------------------------------------

    def probe_waypoints_world(self, state: SimState,
                              trajectories: Tensor,  # [B, K, T, 2] ego frame of state [m]
                              horizon: int) -> Tensor:  # [B, K, H, 2] world [m]
        """The world-frame targets of every probe step (extended at constant velocity)."""
        b = state.batch_size
        traj = torch.as_tensor(trajectories, device=self.device).to(_DTYPE)
        if traj.ndim != 4 or traj.shape[0] != b or traj.shape[-1] != 2 or traj.shape[2] < 1:
            raise ValueError(f'trajectories must be [{b}, K, T >= 1, 2], got '
                             f'{list(traj.shape)}')
        if not bool(torch.isfinite(traj).all()):
            raise ValueError('trajectories contain NaN/inf')
        if horizon < 1:
            raise ValueError(f'horizon must be >= 1, got {horizon}')
        k, t = traj.shape[1], traj.shape[2]
        world = ego_to_world(traj.reshape(b, k * t, 2), state.ego_xy_m,
                             state.ego_yaw_rad).reshape(b, k, t, 2)
        if horizon <= t:
            return world[:, :, :horizon]
        last = world[:, :, -1]
        prev = world[:, :, -2] if t >= 2 else state.ego_xy_m[:, None].expand(-1, k, -1)
        j = torch.arange(1, horizon - t + 1, dtype=_DTYPE, device=self.device)
        extra = last[:, :, None] + j[None, None, :, None] * (last - prev)[:, :, None]
        return torch.cat([world, extra], dim=2)

    def probe(self, state: SimState,
              trajectories: Tensor,  # [B, K, T, 2] ego frame of state [m]
              horizon: int, gamma: float,
              return_actions: bool = False) -> Tensor | ProbeOutput:
        """Discounted base-reward returns of K candidate trajectories (module docstring).

        Args:
            state: The state to probe from (untouched).
            trajectories: [B, K, T, 2] candidates, ego frame of `state` [m].
            horizon: Probe steps H (>= 1).
            gamma: Discount in [0, 1].
            return_actions: Also return the executed anchor indices (needs
                `probe_execution` 'anchors').

        Returns:
            returns [B, K] float64; with `return_actions`, ProbeOutput(returns,
            actions [B, K, H, 2] int64).
        """
        if not (math.isfinite(gamma) and 0.0 <= gamma <= 1.0):
            raise ValueError(f'gamma must be in [0, 1], got {gamma}')
        if return_actions and self.config.probe_execution != 'anchors':
            raise ValueError(f'return_actions needs probe_execution \'anchors\', got '
                             f'{self.config.probe_execution!r}')
        targets = self.probe_waypoints_world(state, trajectories, horizon)  # [B, K, H, 2]
        if torch.is_grad_enabled() and (targets.requires_grad or any(
                t.requires_grad for t in state.tensors().values())):
            returns, actions = self._probe(state, targets, gamma)
        else:
            # Nothing to differentiate: the rollout's intermediate states are never seen,
            # so it runs in inference mode (less work per tensor op); the results are
            # copied out of it.
            with torch.inference_mode():
                returns, actions = self._probe(state, targets, gamma)
            returns = returns.clone()
            actions = None if actions is None else actions.clone()
        return ProbeOutput(returns, actions) if return_actions else returns

    def _probe(self, state: SimState,
               targets: Tensor,  # [B, K, H, 2] world [m]
               gamma: float) -> tuple[Tensor, Tensor | None]:  # [B, K], [B, K, H, 2]
        b, k, horizon = targets.shape[:3]
        noise = None
        if self.config.action_noise_m > 0:
            # Every probe step's action noise, drawn up front (int64 RNG arithmetic stays
            # out of compiled graphs): row b * K + k of the probe batch, still running at
            # probe step h, has element b's probe key and counter c + h, as h real steps
            # from the state with that key would.
            key = probe_rng_key(state.rng_key).repeat_interleave(k * horizon)  # [N * H]
            ctr = (state.rng_counter.repeat_interleave(k)[:, None]
                   + torch.arange(horizon, device=self.device)).reshape(-1)
            noise = self._action_noise(key, ctr).reshape(b * k, horizon, 2)
        disc = torch.tensor([gamma ** h for h in range(horizon)], dtype=_DTYPE,
                            device=self.device)
        if not self.config.compile_probe:
            return _rollout(self, state, targets, noise, disc)
        # The graph's guards tell views (a slice of a step's output) from fresh tensors (a
        # reset) and inference tensors from others: fresh copies made here keep to one graph.
        return _compiled_rollout()(self, state.map(torch.clone), targets.clone(),
                                   None if noise is None else noise.clone(), disc)

    def nearest_action(self, waypoint_xy: Tensor,  # [N, 2] ego frame [m]
                       ) -> Tensor:  # [N, 2] int64 anchor indices (x, y)
        """The anchor pair nearest to waypoints on each axis (the edge anchor for a waypoint
        outside the grid's box), as `AnchorGrid.nearest`: what a probe executes for a
        target, and `waypoint_from_action`'s inverse on anchors."""
        ix = (waypoint_xy[:, 0:1] - self._anchors_x).abs().argmin(1)
        iy = (waypoint_xy[:, 1:2] - self._anchors_y).abs().argmin(1)
        return torch.stack([ix, iy], dim=1)

    # --- actions, expert ------------------------------------------------------------------

    def waypoint_from_action(self, index_xy: Tensor | np.ndarray,  # [B, 2] int
                             ) -> Tensor:  # [B, 2] ego frame [m]
        """Anchor indices (x, y) -> waypoints on the config's anchor grid."""
        idx = torch.as_tensor(np.asarray(index_xy), dtype=torch.long).reshape(-1, 2)
        g = self.config.anchor_grid
        if (idx[:, 0].min() < 0 or idx[:, 0].max() >= g.num_x or idx[:, 1].min() < 0
                or idx[:, 1].max() >= g.num_y):
            raise ValueError(f'anchor indices {idx.tolist()} outside the {g.num_x}x{g.num_y} '
                             'grid')
        ax = torch.as_tensor(g.anchors_x, dtype=_DTYPE)
        ay = torch.as_tensor(g.anchors_y, dtype=_DTYPE)
        return torch.stack([ax[idx[:, 0]], ay[idx[:, 1]]], dim=1).to(self.device)

    def expert_waypoint(self, state: SimState) -> Tensor:  # [B, 2] ego frame [m]
        """The expert's action: where the rule-based driver wants to be one step ahead.

        Longitudinally it follows the expert log. With the `speed` controller (the waypoint
        is the step's mean velocity, reached by the step's end) it asks for the log's speed
        at the next step plus a correction of the position error it would have then,
        v* = max(v_log(t+1) + e / 2 s, 0), e = s_log(t+1) - s - dt (v0 + v_log(t+1)) / 2,
        i.e. the arc ds = v* dt; with the `position` controller ds is the log's arc length
        at the next step minus the ego's (the first release's expert). Laterally it is
        pure pursuit of the route point `lookahead` ahead, with lookahead =
        clamp(2 x distance, 4, 20) m (longer than a step, so the loop is damped): the
        waypoint is the point at that distance on the pursuit circle, which the controller
        then drives exactly.
        """
        idx = (state.step + 1).clamp(max=self.log_last)
        to_go = self.ego_route_s[idx] - state.route_s_m  # [B]
        if self.config.dynamics.controller == 'speed':
            v_next = self.ego_log[idx, 3]
            err = to_go - 0.5 * self.dt_s * (state.ego_speed_mps + v_next)
            ds = (v_next + err / self._expert_error_tau_s).clamp_min(0.0) * self.dt_s
        else:
            ds = to_go.clamp_min(0.0)
        return self.lane_keeping_waypoint(state, ds)

    # Time constant of the expert's correction of its position error to the log [s].
    _expert_error_tau_s = 2.0

    def lane_keeping_waypoint(self, state: SimState,
                              ds: Tensor,  # [B] arc length to drive this step [m]
                              ) -> Tensor:  # [B, 2] ego frame [m]
        """The waypoint `ds` along the pure-pursuit circle toward the route (the expert's
        lateral rule: lookahead clamp(2 ds, 4, 20) m on the route ahead)."""
        look = (2.0 * ds).clamp(4.0, 20.0)
        target = world_to_ego(self._route_point(state.route_s_m + look), state.ego_xy_m,
                              state.ego_yaw_rad)  # [B, 2]
        d2 = (target * target).sum(-1).clamp_min(1e-9)
        kappa = 2.0 * target[:, 1] / d2
        phi = kappa * ds
        small = phi.abs() < 1e-6
        safe = torch.where(small, 1.0, kappa)
        x = torch.where(small, ds, torch.sin(phi) / safe)
        y = torch.where(small, 0.5 * kappa * ds * ds, (1.0 - torch.cos(phi)) / safe)
        return torch.stack([x, y], dim=1)

    def _route_point(self, s: Tensor,  # [...] route arc length [m]
                     ) -> Tensor:  # [..., 2] world [m]
        rs = self.route_s
        k = (torch.searchsorted(rs, s.contiguous(), right=True) - 1).clamp(0, rs.shape[0] - 2)
        u = ((s - rs[k]) / (rs[k + 1] - rs[k])).clamp(0.0, 1.0)[..., None]
        return self.route_xy[k] + u * (self.route_xy[k + 1] - self.route_xy[k])

    def done(self, state: SimState) -> Tensor:  # [B] bool
        return state.done

    # --- what the node publishes ----------------------------------------------------------

    def stamp_ns(self, state: SimState, b: int = 0) -> int:
        return SIM_EPOCH_NS + int(state.step[b]) * int(round(self.dt_s * 1e9))

    def ego_state(self, state: SimState, b: int = 0) -> EgoState:
        x, y = state.ego_xy_m[b].tolist()
        return EgoState(self.stamp_ns(state, b), x, y, float(state.ego_yaw_rad[b]),
                        float(state.ego_speed_mps[b]), float(state.ego_yaw_rate_rps[b]))

    def route(self, state: SimState, b: int = 0) -> Route:
        """The scenario's route (world frame) with its road edges (`route_edges_xy`)."""
        left, right = self.route_edges_xy
        return Route(self.stamp_ns(state, b), self.scenario.route_xy,
                     left_edge_xy=left, right_edge_xy=right)

    @functools.cached_property
    def route_edges_xy(self) -> tuple[np.ndarray, np.ndarray]:  # ([R, 2], [R, 2]) world
        """The drivable area's boundary left and right of every route vertex (world frame
        [m]): the vertex moved along the route's normal by `RoadMap.edge_offsets` (at most
        ROAD_EDGE_SEARCH_M). Computed once per simulator."""
        route = self.scenario.route_xy
        offsets = self.scenario.road_map.edge_offsets(route, ROAD_EDGE_SEARCH_M)  # [R, 2]
        n = polyline_normals(route)
        return route + offsets[:, :1] * n, route - offsets[:, 1:] * n

    @functools.cached_property
    def _route_edges(self) -> Tensor:  # [R, 2, 2] world (left, right) x (x, y)
        left, right = self.route_edges_xy
        return torch.as_tensor(np.stack([left, right], axis=1), dtype=_DTYPE,
                               device=self.device)

    def _agents_ego_frame(self, state: SimState, b: int) -> tuple[np.ndarray, ...]:
        pose = state.agent_pose[b:b + 1]  # [1, A, 3]
        rel = world_to_ego(pose[..., :2], state.ego_xy_m[b:b + 1],
                           state.ego_yaw_rad[b:b + 1])[0].cpu().numpy()  # [A, 2]
        yaw_w = pose[0, :, 2].cpu().numpy()
        ego_yaw = float(state.ego_yaw_rad[b])
        yaw = np.arctan2(np.sin(yaw_w - ego_yaw), np.cos(yaw_w - ego_yaw))
        v = state.agent_speed_mps[b].cpu().numpy()
        vel = np.stack([v * np.cos(yaw), v * np.sin(yaw)], axis=1)
        ok = state.agent_valid[b].cpu().numpy() & (np.linalg.norm(rel, axis=1)
                                                   <= self.config.detection_range_m)
        return rel, yaw, vel, ok

    def _boxes_ego_frame(self, state: SimState, b: int) -> _EgoFrameBoxes:
        """Every detected box of element b: the valid agents within range (track id =
        agent index + 1), then the static obstacles within range (track id =
        STATIC_TRACK_ID_BASE + obstacle index, velocity 0), in the ego frame."""
        rel, yaw, vel, ok = self._agents_ego_frame(state, b)
        idx = np.flatnonzero(ok)
        sizes = self.scenario.agent_sizes
        obs = self.scenario.road_map.obstacles  # [O, 7]
        o_rel = world_to_ego(torch.tensor(obs[None, :, :2], dtype=_DTYPE,
                                             device=self.device),
                             state.ego_xy_m[b:b + 1], state.ego_yaw_rad[b:b + 1])[0]
        o_rel = o_rel.cpu().numpy().reshape(-1, 2)  # [O, 2]
        o_idx = np.flatnonzero(np.linalg.norm(o_rel, axis=1) <= self.config.detection_range_m)
        o_yaw = obs[o_idx, 6] - float(state.ego_yaw_rad[b])
        cats = self.scenario.agent_categories
        o_cats = self.scenario.road_map.obstacle_categories
        return _EgoFrameBoxes(
            center_m=np.concatenate([
                np.concatenate([rel[idx], 0.5 * sizes[idx, 2:3]], axis=1),
                np.concatenate([o_rel[o_idx], obs[o_idx, 2:3] + 0.5 * obs[o_idx, 5:6]],
                               axis=1)]).reshape(-1, 3),
            size_m=np.concatenate([sizes[idx], obs[o_idx, 3:6]]).reshape(-1, 3),
            yaw_rad=np.concatenate([yaw[idx], np.arctan2(np.sin(o_yaw), np.cos(o_yaw))]),
            velocity_xy_mps=np.concatenate([vel[idx], np.zeros((len(o_idx), 2))]),
            category=tuple(canonical_category(cats[i]) for i in idx)
            + tuple(canonical_category(o_cats[i]) for i in o_idx),
            track_id=np.concatenate([idx + 1, STATIC_TRACK_ID_BASE + o_idx]).astype(np.int64))

    def detections(self, state: SimState, b: int = 0) -> Detections:
        """Valid agents and static obstacles (parked cars, cones, barriers, ...) within
        `detection_range_m`, in the ego frame, named as nuScenes labels them (the contract's
        `canonical_category`: a parked car is a 'car' with velocity 0, a bin 'other').
        Track ids: agent index + 1, and STATIC_TRACK_ID_BASE + obstacle index."""
        boxes = self._boxes_ego_frame(state, b)
        n = len(boxes.category)
        return Detections(
            self.stamp_ns(state, b), center_m=boxes.center_m, size_m=boxes.size_m,
            yaw_rad=boxes.yaw_rad,
            velocity_mps=np.concatenate([boxes.velocity_xy_mps, np.zeros((n, 1))], axis=1),
            category=boxes.category, track_id=boxes.track_id.astype(np.uint32),
            score=np.ones(n, dtype=np.float32))

    def _route_ahead_s(self, state: SimState) -> Tensor:  # [B, R] route arc length [m]
        cfg = self.config
        return state.route_s_m[:, None] + cfg.route_spacing_m * torch.arange(
            1, cfg.route_points + 1, dtype=_DTYPE, device=self.device)

    def route_ahead(self, state: SimState) -> Tensor:  # [B, R, 2] ego frame [m]
        """Route points ahead of the ego (spacing and count from the config)."""
        return world_to_ego(self._route_point(self._route_ahead_s(state)), state.ego_xy_m,
                            state.ego_yaw_rad)

    def road_edges_ahead(self, state: SimState) -> Tensor:  # [B, R, 2, 2] ego frame [m]
        """The road edges (left, right) beside each `route_ahead` point: the edge points of
        `route_edges_xy` interpolated at the same arc lengths, in the ego frame."""
        s = self._route_ahead_s(state)  # [B, R]
        rs = self.route_s
        k = (torch.searchsorted(rs, s.contiguous(), right=True) - 1).clamp(0, rs.shape[0] - 2)
        u = ((s - rs[k]) / (rs[k + 1] - rs[k])).clamp(0.0, 1.0)[..., None, None]
        e = self._route_edges
        world = e[k] + u * (e[k + 1] - e[k])  # [B, R, 2, 2]
        b, r = s.shape
        ego = world_to_ego(world.reshape(b, 2 * r, 2), state.ego_xy_m, state.ego_yaw_rad)
        return ego.reshape(b, r, 2, 2)

    def observation(self, state: SimState, b: int = 0) -> Observation:
        """The render-free observation of element b (see `Observation`)."""
        boxes = self._boxes_ego_frame(state, b)
        d = self.config.max_detections
        order = np.argsort(np.linalg.norm(boxes.center_m[:, :2], axis=1), kind='stable')[:d]
        rows = np.zeros((d, 10), dtype=np.float32)
        n = len(order)
        rows[:n, 0:3] = boxes.center_m[order]
        rows[:n, 3:6] = boxes.size_m[order]
        rows[:n, 6] = boxes.yaw_rad[order]
        rows[:n, 7:9] = boxes.velocity_xy_mps[order]
        rows[:n, 9] = boxes.track_id[order]
        mask = np.zeros(d, dtype=bool)
        mask[:n] = True
        cats = np.zeros(d, dtype=np.int64)
        cats[:n] = [AGENT_CATEGORIES.index(boxes.category[i]) for i in order]
        ego = np.array([float(state.ego_speed_mps[b]), float(state.ego_yaw_rate_rps[b])],
                       dtype=np.float32)
        one = state.select(b)
        route = self.route_ahead(one)[0].cpu().numpy().astype(np.float32)
        edges = self.road_edges_ahead(one)[0].cpu().numpy().astype(np.float32)
        return Observation(rows, mask, ego, route, cats, edges)

    # --- rendering ------------------------------------------------------------------------

    def scene(self) -> GaussianScene:
        """The scenario's Gaussian scene on the sim's device (built once, on first use)."""
        if self._scene is None:
            self._scene = self.scenario.build_scene(self.device, self.config.scene_n_gaussians)
        return self._scene

    def use_scene(self, scene: GaussianScene) -> None:
        """Render from `scene` (e.g. loaded from a file) instead of building the scenario's.

        Its actors must match the scenario's agents (the same count and box sizes).
        """
        sizes = scene.actor_sizes().numpy()
        if sizes.shape != self.scenario.agent_sizes.shape or \
                not np.allclose(sizes, self.scenario.agent_sizes):
            raise ValueError(f'scene actors {sizes.tolist()} do not match the scenario '
                             f'agents {self.scenario.agent_sizes.tolist()}')
        self._scene = scene.to(self.device)

    def render_rgb8(self, state: SimState, rig: CameraRig, b: int = 0,
                    backend: str = 'auto') -> np.ndarray:  # [C, H, W, 3] uint8
        """`render`'s colour as 8-bit RGB images (what the node publishes and episodes hold)."""
        return to_rgb8(self.render(state, rig, b, backend).color)

    def render(self, state: SimState, rig: CameraRig, b: int = 0, backend: str = 'auto',
               config: RasterConfig | None = None) -> RenderOutput:
        """The rig's cameras from the ego of element b (hidden agents are not drawn)."""
        if not 0 <= b < state.batch_size:
            raise ValueError(f'batch index {b} outside batch of {state.batch_size}')
        scene = self.scene()
        pose = state.agent_pose[b]
        poses = torch.stack([pose[:, 0], pose[:, 1], torch.zeros_like(pose[:, 0]),
                             pose[:, 2]], dim=1)  # [A, 4]
        T = ego_pose(float(state.ego_xy_m[b, 0]), float(state.ego_xy_m[b, 1]),
                     float(state.ego_yaw_rad[b]))
        return render_rig(scene, poses if scene.num_actors else None, T, rig, config,
                          backend, self.device, state.agent_valid[b].clone())


class _EgoFrameBoxes(NamedTuple):
    """The detected boxes of one batch element in the ego frame (`_boxes_ego_frame`)."""

    center_m: np.ndarray  # [N, 3]
    size_m: np.ndarray  # [N, 3]
    yaw_rad: np.ndarray  # [N]
    velocity_xy_mps: np.ndarray  # [N, 2] world-fixed, in ego axes
    category: tuple[str, ...]  # N contract category names
    track_id: np.ndarray  # [N] int64


def _rollout(sim: Simulator, state: SimState,
             targets: Tensor,  # [B, K, H, 2] world [m]
             noise: Tensor | None,  # [B * K, H, 2] action noise of every step [m]
             disc: Tensor,  # [H] gamma^h
             ) -> tuple[Tensor, Tensor | None]:  # returns [B, K], anchors [B, K, H, 2]
    """The probe's H steps (`Simulator.probe`), written to compile into one graph.

    With 'anchors' execution each step's target, in the ego frame of the probe state,
    becomes its nearest anchor pair (`nearest_action`), whose waypoint is executed.
    """
    b, k, horizon = targets.shape[:3]
    anchors = sim.config.probe_execution == 'anchors'
    state = state.repeat_interleave(k)
    targets = targets.flatten(0, 1)  # [B * K, H, 2]
    ret = torch.zeros_like(disc[0]).expand(b * k)
    actions = []
    for h in range(horizon):
        wp = world_to_ego(targets[:, h], state.ego_xy_m, state.ego_yaw_rad)  # [B * K, 2]
        if anchors:
            idx = sim.nearest_action(wp)  # [B * K, 2]
            wp = torch.stack([sim._anchors_x[idx[:, 0]], sim._anchors_y[idx[:, 1]]], dim=1)
            actions.append(idx)
        state, out = sim._transition(state, wp if noise is None else wp + noise[:, h],
                                     probe_steps_left=horizon - 1 - h)
        ret = ret + disc[h] * out.reward
    executed = torch.stack(actions, dim=1).reshape(b, k, horizon, 2) if anchors else None
    return ret.reshape(b, k), executed


_COMPILED: dict[str, Callable[..., tuple[Tensor, Tensor | None]]] = {}


def _compiled_rollout() -> Callable[..., tuple[Tensor, Tensor | None]]:
    """`_rollout` under torch.compile (made once per process; eager where it fails).

    One graph holds all H steps: a compiled call costs a few hundred microseconds of
    guards and wrappers (its inputs are the state and every scenario tensor), paid once
    per probe instead of once per step. Shapes are dynamic (rows, agents, obstacles, map
    and route sizes), so every scenario and batch shares the graph of a horizon, agent
    mode and config. The first call compiles: about a minute on 2 CPU cores, more for
    reactive agents and long horizons (torch caches the kernels on disk).
    """
    if 'fn' not in _COMPILED:
        # Scalar CPU kernels: the rows are few (B x K), and torch 2.13's vectorised loop
        # tails trip a false index-bounds check in the reactive agents' gathers.
        fn = torch.compile(_rollout, dynamic=True, fullgraph=True,
                           options={'cpp.simdlen': 1})

        def guarded(*args: object) -> tuple[Tensor, Tensor | None]:
            try:
                # No duck shaping: equal sizes (say 8 rows and an 8-step horizon) would
                # share one symbol, and the horizon's specialisation would fix both.
                # Config floats become constants (the scenario's numbers are tensors):
                # fewer graph inputs, a cheaper call.
                with fx_config.patch(use_duck_shape=False), \
                        torch._dynamo.config.patch(specialize_float=True):
                    return fn(*args)
            except Exception as e:  # no compiler, an unsupported op on this platform ...
                logger.warning('compiling the probe failed (%s: %s); it runs eagerly from '
                               'now on', type(e).__name__, e)
                _COMPILED['fn'] = _rollout
                return _rollout(*args)

        _COMPILED['fn'] = guarded
    return _COMPILED['fn']


def _batch_mask(cond: Tensor,  # [B] bool
                ndim: int) -> Tensor:  # [B, 1, ...] with ndim dims
    """A per-batch-element condition shaped to broadcast against ndim-dim tensors."""
    return cond.reshape(-1, *([1] * (ndim - 1)))
