"""The frozen scenario tensors: what a step reads but never changes (Waymax's roadgraph and
log trajectories), built once per scenario and config.

`build_world(scenario, config, device)` turns a `Scenario` (numpy) into a `World` of tensors
on one device: the drivable raster and static obstacles, the agents' logs, sizes and paths,
the expert log, the route (`gsdrive_sim.core.route.RouteLine`), the action grid and the
per-scenario constants of the transition (`gsdrive_sim.core.step`). Everything that does not
depend on the state is precomputed here, since a step is a few hundred tiny tensor ops.
The state lives in `SimState`; the transition is `step.transition(world, state, waypoint)`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, TRAJECTORY_SPEC, AnchorGrid
from gsdrive_msgs_py.core.anchors_torch import anchor_tensors
from gsdrive_msgs_py.core.checks import require_finite
from gsdrive_sim.core.agents import IdmParams, Paths, make_paths
from gsdrive_sim.core.collision import RasterMap, box_features
from gsdrive_sim.core.dynamics import DynamicsConfig, VehicleParams
from gsdrive_sim.core.reward import RewardConfig
from gsdrive_sim.core.road_map import polyline_normals
from gsdrive_sim.core.route import RouteLine
from gsdrive_sim.core.scenario import Scenario

DTYPE = torch.float64
PROBE_EXECUTIONS = ('anchors', 'continuous')
# Widest road edge searched beside the route (`RoadMap.edge_offsets`) [m].
ROAD_EDGE_SEARCH_M = 12.0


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
        compile_step: Run `step`'s transition as one torch.compile graph
            (`compiled.compiled`; what the RL trainers' batched back end wants): ~4x
            faster a call on 2 CPU cores (0.7 against 2.9 ms for 16 rows) after a one-off
            compile per process and agent mode (~35 s). Equal to the eager step to float
            rounding (bit for bit in the tests here), but only the eager step is what
            the sim node and the evaluation run.
        probe_execution: What a probe step executes: 'anchors' (the candidate's target
            snapped to the nearest anchor pair, what the policy can do) or 'continuous'
            (the target itself); see `gsdrive_sim.core.probe`.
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
    compile_step: bool = False
    probe_execution: str = 'anchors'

    def __post_init__(self) -> None:
        if abs(self.dynamics.dt_s - TRAJECTORY_SPEC.dt_s) > 1e-12:
            raise ValueError(
                f'dynamics.dt_s {self.dynamics.dt_s} must equal the trajectory '
                f'step {TRAJECTORY_SPEC.dt_s}'
            )
        if self.time_limit_steps is not None and self.time_limit_steps < 1:
            raise ValueError(f'time_limit_steps must be >= 1, got {self.time_limit_steps}')
        require_finite(
            self,
            (
                'reset_lateral_noise_m',
                'reset_yaw_noise_rad',
                'reset_speed_noise_mps',
                'action_noise_m',
            ),
            positive=False,
        )
        if self.route_points < 2 or self.max_detections < 1:
            raise ValueError('route_points must be >= 2 and max_detections >= 1')
        require_finite(
            self, ('route_spacing_m', 'detection_range_m', 'route_window_m'), positive=True
        )
        if self.probe_execution not in PROBE_EXECUTIONS:
            raise ValueError(
                f'probe_execution must be one of {PROBE_EXECUTIONS}, got {self.probe_execution!r}'
            )


@dataclass(frozen=True, eq=False)
class World:
    """One scenario's tensors on one device, with the options they were built for.

    Attributes (shapes: T + 1 log steps, A agents, O static obstacles):
        scenario, config, device: What it was built from.
        vehicle, idm: The ego's parameters and the agents' IDM (the scenario's).
        reactive: IDM agents (True) or log replay.
        time_limit_steps: The episode's step limit.
        dt_s: The step length [s].
        raster: The drivable area.
        obstacle_boxes: [O, 5] static boxes (x, y, length, width, yaw).
        log_pose, log_speed, log_s, log_valid: [T + 1, A, 3], [T + 1, A] x 3: the agents'
            logs (pose, speed, path arc length, validity).
        log_last: Index of the last log step.
        agent_sizes: [A, 3] (length, width, height) [m].
        agent_paths: The agents' paths (reactive mode).
        ego_log: [T + 1, 4] the expert log (x, y, yaw, speed).
        ego_route_s: [T + 1] its route arc length [m].
        route_line: The route polyline's tensors.
        goal_s_m: Route arc length of the goal [m].
        obstacle_feat: [O, 6] `box_features` of the obstacles.
        agent_half: [A, 2] half length and width of the agents.
        ego_half: Half length and width of the ego box [m].
        ego_corner_x, ego_corner_y: [4] the ego box's corner offsets (`box_corners_torch`).
        goal_s, time_limit: 0-d tensors of goal_s_m and time_limit_steps (the compiled
            probe reads them as data, so one graph serves every scenario).
        anchors_x, anchors_y: [Nx], [Ny] the action grid's anchors [m].
    """

    scenario: Scenario
    config: SimConfig
    device: torch.device
    vehicle: VehicleParams
    idm: IdmParams
    reactive: bool
    time_limit_steps: int
    dt_s: float
    raster: RasterMap
    obstacle_boxes: Tensor
    log_pose: Tensor
    log_speed: Tensor
    log_s: Tensor
    log_valid: Tensor
    log_last: int
    agent_sizes: Tensor
    agent_paths: Paths
    ego_log: Tensor
    ego_route_s: Tensor
    route_line: RouteLine
    goal_s_m: float
    obstacle_feat: Tensor
    agent_half: Tensor
    ego_half: tuple[float, float]
    ego_corner_x: Tensor
    ego_corner_y: Tensor
    goal_s: Tensor
    time_limit: Tensor
    anchors_x: Tensor
    anchors_y: Tensor

    @functools.cached_property
    def route_edges_xy(self) -> tuple[np.ndarray, np.ndarray]:  # ([R, 2], [R, 2]) world
        """The drivable area's boundary left and right of every route vertex (world frame
        [m]): the vertex moved along the route's normal by `RoadMap.edge_offsets` (at most
        ROAD_EDGE_SEARCH_M). Computed once per world, on first use."""
        route = self.scenario.route_xy
        offsets = self.scenario.road_map.edge_offsets(route, ROAD_EDGE_SEARCH_M)  # [R, 2]
        n = polyline_normals(route)
        return route + offsets[:, :1] * n, route - offsets[:, 1:] * n

    @functools.cached_property
    def route_edges(self) -> Tensor:  # [R, 2, 2] world (left, right) x (x, y)
        left, right = self.route_edges_xy
        return torch.as_tensor(np.stack([left, right], axis=1), dtype=DTYPE, device=self.device)


def build_world(
    scenario: Scenario, config: SimConfig, device: torch.device | str = 'cpu'
) -> World:
    """The scenario's tensors on `device` for `config` (see `World`)."""
    dev = torch.device(device)
    vehicle = scenario.config.vehicle
    reactive = (
        scenario.config.reactive_agents
        if config.reactive_agents is None
        else config.reactive_agents
    )
    time_limit = (
        scenario.time_limit_steps if config.time_limit_steps is None else config.time_limit_steps
    )
    rm = scenario.road_map

    def t(a: np.ndarray, dtype: torch.dtype = DTYPE) -> Tensor:
        return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=dev)

    obs = rm.obstacles
    obstacle_boxes = t(
        np.stack([obs[:, 0], obs[:, 1], obs[:, 3], obs[:, 4], obs[:, 6]], axis=1).reshape(-1, 5)
    )  # [O, 5]
    agent_sizes = t(scenario.agent_sizes).reshape(-1, 3)  # [A, 3]
    hl, hw = 0.5 * vehicle.length_m, 0.5 * vehicle.width_m
    anchors = anchor_tensors(config.anchor_grid, DTYPE, dev)
    return World(
        scenario=scenario,
        config=config,
        device=dev,
        vehicle=vehicle,
        idm=scenario.config.idm,
        reactive=reactive,
        time_limit_steps=time_limit,
        dt_s=config.dynamics.dt_s,
        raster=RasterMap(*rm.drivable_raster(), device=dev),
        obstacle_boxes=obstacle_boxes,
        log_pose=t(scenario.log_pose),
        log_speed=t(scenario.log_speed_mps),
        log_s=t(scenario.log_s_m),
        log_valid=t(scenario.log_valid, torch.bool),
        log_last=scenario.log_steps,
        agent_sizes=agent_sizes,
        agent_paths=make_paths(
            list(scenario.agent_paths),
            scenario.agent_sizes,
            scenario.agent_desired_speed_mps,
            device=dev,
        ),
        ego_log=t(scenario.ego_log),
        ego_route_s=t(scenario.ego_route_s_m),
        route_line=RouteLine.from_polyline(scenario.route_xy, scenario.route_s_m, dev),
        goal_s_m=float(scenario.goal_s_m),
        obstacle_feat=box_features(obstacle_boxes),
        agent_half=0.5 * agent_sizes[:, :2],
        ego_half=(hl, hw),
        ego_corner_x=torch.tensor([hl, -hl, -hl, hl], dtype=DTYPE, device=dev),
        ego_corner_y=torch.tensor([hw, hw, -hw, -hw], dtype=DTYPE, device=dev),
        goal_s=torch.tensor(float(scenario.goal_s_m), dtype=DTYPE, device=dev),
        time_limit=torch.tensor(time_limit, dtype=torch.int64, device=dev),
        anchors_x=anchors[0],
        anchors_y=anchors[1],
    )
