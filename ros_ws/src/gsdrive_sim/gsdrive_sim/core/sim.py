"""The driving simulator: immutable batched state, exact stepping, render-free probing.

`Simulator` is a facade over the simulator's rooms, each a module of pure functions:

    world.py      the frozen scenario tensors (`World`, `build_world`) and `SimConfig`
    step.py       reset and the transition: dynamics, agents, collision sweep, reward
    route.py      route geometry: projection, offsets, points at arc lengths
    probe.py      multi-mode trajectory probing (eq. 17) and its compile cache
    actions.py    anchor indices <-> waypoints on the action grid
    observe.py    the wire-type views (ego state, route, detections, observation) and render
    log_expert.py the log expert and lane keeping (the planner is `expert.py`)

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
    out.info              # StepEvents: collided_dynamic, collided_static, off_road, deviated,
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
    sim.expert_waypoint(state) -> Tensor [B, 2]  # the log expert's next waypoint (ego frame)
    sim.waypoint_from_action(index_xy) -> Tensor [B, 2]   # anchor indices -> waypoint
    sim.observation(state, b) -> SimObservation  # render-free part of the gym observation
    sim.done(state) -> Tensor [B] bool

State, snapshot, restore: `SimState` is a frozen dataclass of tensors with a leading batch
dim; `step` never mutates its input. A snapshot is keeping the object, a restore is passing
it to `step` again. Randomness (reset perturbations, optional action noise) comes from a
counter-based generator whose key and counter live in the state, so a restored state
replays bit-identically. Collisions and off-road are tested at every dynamics sub-step, in
real steps and probes alike, so fast cars cannot pass through each other within a step.

Time: sim time starts at `SIM_EPOCH_NS` (1e9 ns) and advances `TRAJECTORY_SPEC.dt_s`
(0.5 s) per step. Stepping an element that is already done (terminated or truncated)
leaves it unchanged with zero reward and its flags repeated; the node should refuse that.

Every `World` field reads (and, for tests that edit a scenario, writes) through the facade
(`sim.log_pose` is `sim.world.log_pose`; the route's tensors as `sim.route_xy`,
`sim.route_d`, ...).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from gsdrive_msgs_py.core import CameraRig, Detections, EgoState, Route
from gsdrive_sim.core import actions as _actions
from gsdrive_sim.core import log_expert as _log_expert
from gsdrive_sim.core import observe as _observe
from gsdrive_sim.core import probe as _probe
from gsdrive_sim.core import step as _step
from gsdrive_sim.core.probe import ProbeOutput, probe_rng_key
from gsdrive_sim.core.render import RasterConfig, RenderOutput
from gsdrive_sim.core.render_rig import to_rgb8
from gsdrive_sim.core.scenario import Scenario
from gsdrive_sim.core.scene import GaussianScene
from gsdrive_sim.core.state import SimState
from gsdrive_sim.core.step import EPISODE_EVENTS, StepEvents, StepOutput
from gsdrive_sim.core.world import (
    PROBE_EXECUTIONS,
    ROAD_EDGE_SEARCH_M,
    SimConfig,
    World,
    build_world,
)

__all__ = [
    'EPISODE_EVENTS',
    'PROBE_EXECUTIONS',
    'ROAD_EDGE_SEARCH_M',
    'ProbeOutput',
    'SimConfig',
    'SimObservation',
    'Simulator',
    'StepEvents',
    'StepOutput',
    'probe_rng_key',
]

SimObservation = _observe.SimObservation
_WORLD_FIELDS = frozenset(f.name for f in dataclasses.fields(World))
_WORLD_READ = _WORLD_FIELDS | {'route_edges_xy', 'route_edges'}  # and its cached properties
# The route's tensors under their old names: sim.route_d is sim.world.route_line.d.
_ROUTE_FIELDS = {
    'route_xy': 'xy',
    'route_a': 'a',
    'route_d': 'd',
    'route_len2': 'len2',
    'route_len': 'len',
    'route_seg_s': 'seg_s',
    'route_s': 's',
}


class Simulator:
    """One scenario, simulated in batches of independent copies (see the module docstring).

    Args:
        scenario: The map, logs and route.
        config: Simulator options.
        device: Where every tensor lives.
    """

    def __init__(
        self,
        scenario: Scenario,
        config: SimConfig | None = None,
        device: torch.device | str = 'cpu',
    ) -> None:
        config = SimConfig() if config is None else config
        self.world = build_world(scenario, config, device)
        self._scene: GaussianScene | None = None

    def __getattr__(self, name: str) -> object:
        if name in _WORLD_READ:
            return getattr(self.__dict__['world'], name)
        if name in _ROUTE_FIELDS:
            return getattr(self.__dict__['world'].route_line, _ROUTE_FIELDS[name])
        raise AttributeError(f'{type(self).__name__!r} object has no attribute {name!r}')

    def __setattr__(self, name: str, value: object) -> None:
        if name in _WORLD_FIELDS:  # a new world with that field replaced
            value = dataclasses.replace(self.world, **{name: value})
            name = 'world'
        object.__setattr__(self, name, value)

    # --- state transitions ---------------------------------------------------------------

    def reset(self, seed: int = 0) -> SimState:
        """A fresh episode, B = 1; the seed keys the state's RNG."""
        return _step.reset(self.world, [seed])

    def reset_batch(self, seeds: Sequence[int]) -> SimState:
        """A fresh episode per seed (B = len(seeds)), all of this scenario."""
        return _step.reset(self.world, seeds)

    def step(
        self,
        state: SimState,
        waypoint_xy: Tensor,  # [B, 2] ego frame [m]
    ) -> tuple[SimState, StepOutput]:
        """Advance every batch element by one step towards its waypoint (`step.step`)."""
        return _step.step(self.world, state, waypoint_xy)

    def done(self, state: SimState) -> Tensor:  # [B] bool
        return state.done

    # --- probing, actions, drivers -------------------------------------------------------

    def probe(
        self,
        state: SimState,
        trajectories: Tensor,
        horizon: int,
        gamma: float,
        return_actions: bool = False,
    ) -> Tensor | ProbeOutput:
        """Discounted returns of K candidates [B, K, T, 2] (`probe.probe`)."""
        return _probe.probe(self.world, state, trajectories, horizon, gamma, return_actions)

    def probe_waypoints_world(
        self, state: SimState, trajectories: Tensor, horizon: int
    ) -> Tensor:  # [B, K, H, 2] world [m]
        return _probe.probe_waypoints_world(self.world, state, trajectories, horizon)

    def nearest_action(self, waypoint_xy: Tensor) -> Tensor:  # [N, 2] -> [N, 2] int64
        return _actions.nearest_action(self.world, waypoint_xy)

    def waypoint_from_action(self, index_xy: Tensor | np.ndarray) -> Tensor:  # [B, 2]
        """Anchor indices (x, y) -> waypoints on the config's anchor grid."""
        return _actions.waypoint_from_action(self.config.anchor_grid, index_xy, self.device)

    def expert_waypoint(self, state: SimState) -> Tensor:  # [B, 2] ego frame [m]
        """The log expert's next waypoint (`log_expert.log_expert_waypoint`)."""
        return _log_expert.log_expert_waypoint(self.world, state)

    def lane_keeping_waypoint(self, state: SimState, ds: Tensor) -> Tensor:  # [B, 2]
        return _log_expert.lane_keeping_waypoint(self.world, state, ds)

    # --- views (what the node publishes) -------------------------------------------------

    def stamp_ns(self, state: SimState, b: int = 0) -> int:
        return _observe.stamp_ns(self.world, state, b)

    def ego_state(self, state: SimState, b: int = 0) -> EgoState:
        return _observe.ego_state(self.world, state, b)

    def route(self, state: SimState, b: int = 0) -> Route:
        return _observe.route(self.world, state, b)

    def detections(self, state: SimState, b: int = 0) -> Detections:
        return _observe.detections(self.world, state, b)

    def route_ahead(self, state: SimState) -> Tensor:  # [B, R, 2] ego frame [m]
        return _observe.route_ahead(self.world, state)

    def road_edges_ahead(self, state: SimState) -> Tensor:  # [B, R, 2, 2] ego frame [m]
        return _observe.road_edges_ahead(self.world, state)

    def observation(self, state: SimState, b: int = 0) -> SimObservation:
        return _observe.observation(self.world, state, b)

    # --- rendering -----------------------------------------------------------------------

    def scene(self) -> GaussianScene:
        """The scenario's Gaussian scene on the sim's device (built once, on first use)."""
        if self._scene is None:
            self._scene = self.scenario.build_scene(self.device, self.config.scene_n_gaussians)
        return self._scene

    def use_scene(self, scene: GaussianScene) -> None:
        """Render from `scene` (e.g. loaded from a file); its actors must match the agents."""
        _observe.check_scene(self.world, scene)
        self._scene = scene.to(self.device)

    def render(
        self,
        state: SimState,
        rig: CameraRig,
        b: int = 0,
        backend: str = 'auto',
        config: RasterConfig | None = None,
    ) -> RenderOutput:
        """The rig's cameras from the ego of element b (hidden agents are not drawn)."""
        if not 0 <= b < state.batch_size:
            raise ValueError(f'batch index {b} outside batch of {state.batch_size}')
        return _observe.render(self.world, self.scene(), state, rig, b, backend, config)

    def render_rgb8(
        self, state: SimState, rig: CameraRig, b: int = 0, backend: str = 'auto'
    ) -> np.ndarray:  # [C, H, W, 3] uint8
        """`render`'s colour as 8-bit RGB images (what the node publishes and episodes hold)."""
        return to_rgb8(self.render(state, rig, b, backend).color)
