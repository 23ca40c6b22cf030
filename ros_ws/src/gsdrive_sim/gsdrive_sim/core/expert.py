"""The privileged expert that plans from any state: route following and IDM, batched.

`Simulator.expert_waypoint` replays the scenario's logged speed schedule, which is only
right on the log itself: a policy that drifts, lags or speeds up leaves it, and the log's
schedule then says nothing useful (it would ask a car that is 2 m off the lane and 10 m
behind to drive the log's speed into whoever is in front). This expert reads the current
`SimState` only, so it labels any state a policy visits (DAgger) and recovers from
perturbed starts:

- Longitudinal: the scenario's IDM (`IdmParams`, the one the agents and the log use) along
  the route, with the desired speed the scenario gave its expert and the route's curve
  speeds. Leaders are found with the same corridor test as the agents (`find_leaders`):
  agents where they are now and, for cars going its way, where they will be at constant
  velocity 0.5 and 1 s from now (a cut-in is braked for before it is in the lane; longer
  or all-direction predictions braked for oncoming and crossing cars that were gone in
  time, and timed out: reports/dagger), and the static obstacles (parked cars, cones,
  barriers) with a narrower margin. The step's
  acceleration is the smallest IDM answer, held inside comfort limits (max acceleration,
  comfortable deceleration, a jerk limit) unless the IDM asks for harder braking, which is
  then allowed up to `max_decel_mps2`.
- Lateral: pure pursuit of the route (the lane centre) with a speed-dependent lookahead,
  its correction curvature held to `max_correction_accel_mps2` of lateral acceleration
  beyond what the route's own curvature needs, so a car that is off the lane steers back
  smoothly instead of overshooting.
- The route's end: the episode completes there; the IDM path ends past it, and no leader
  is invented at the end.

The 6-point, 0.5 s trajectory label is what this expert would drive from the state: the
expert is rolled `TRAJECTORY_SPEC.num_points` steps on a copy of the batch with the
simulator's own transition (no action noise, the agents of the state's mode), and the ego
positions are expressed in the ego frame of the state. The anchor label is the nearest
anchor pair of the first waypoint.

    expert = Expert(sim)                   # or expert_for(sim): one cached per simulator
    wp = expert.waypoint(state)            # [B, 2] ego frame [m]
    plan = expert.plan(state)              # ExpertPlan: waypoint, trajectory, speeds, action
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from gsdrive_msgs_py.core import TRAJECTORY_SPEC
from gsdrive_msgs_py.core.checks import require_finite
from gsdrive_msgs_py.core.geometry_torch import wrap_angle
from gsdrive_sim.core.agents import Leaders, find_leaders, idm_step, make_paths
from gsdrive_sim.core.dynamics import ego_box, world_to_ego
from gsdrive_sim.core.route import route_heading, route_point
from gsdrive_sim.core.sim import Simulator
from gsdrive_sim.core.state import SimState
from gsdrive_sim.core.step import transition

_DTYPE = torch.float64


@dataclass(frozen=True)
class ExpertConfig:
    """How the privileged expert drives.

    Attributes:
        desired_speed_mps: Free-road speed (None: the scenario's expert speed).
        max_accel_mps2: Largest acceleration it asks for (None: the IDM's).
        comfort_decel_mps2: Braking it stays within unless the IDM needs more (None: the
            scenario's expert limit).
        max_decel_mps2: Hardest braking it asks for when a leader forces it.
        max_jerk_mps3: Largest change of its acceleration per second while not braking
            hard (None: the scenario's expert limit).
        prediction_times_s: Times ahead at which agents, moved at constant velocity, are
            also tested against the corridor (0 is always tested).
        obstacle_margin_m: Lateral margin of the corridor test against static obstacles
            (agents use the IDM's `lateral_margin_m`) [m].
        min_lookahead_m, max_lookahead_m: Bounds of the pure-pursuit lookahead [m].
        lookahead_time_s: The lookahead is this many seconds of travel at the planned
            speed (within the bounds).
        max_correction_accel_mps2: Lateral acceleration it may use beyond the route's own
            curvature to steer back toward the lane centre [m/s^2].
    """

    desired_speed_mps: float | None = None
    max_accel_mps2: float | None = None
    comfort_decel_mps2: float | None = None
    max_decel_mps2: float = 6.0
    max_jerk_mps3: float | None = None
    prediction_times_s: tuple[float, ...] = (0.5, 1.0)
    obstacle_margin_m: float = 0.15
    min_lookahead_m: float = 8.0
    max_lookahead_m: float = 20.0
    lookahead_time_s: float = 1.0
    max_correction_accel_mps2: float = 3.0
    predict_same_direction_only: bool = True

    def __post_init__(self) -> None:
        require_finite(
            self,
            (
                'max_decel_mps2',
                'min_lookahead_m',
                'max_lookahead_m',
                'lookahead_time_s',
                'max_correction_accel_mps2',
            ),
            positive=True,
        )
        for name in ('desired_speed_mps', 'max_accel_mps2', 'comfort_decel_mps2', 'max_jerk_mps3'):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f'{name} must be a positive number or None, got {value}')
        if self.min_lookahead_m > self.max_lookahead_m:
            raise ValueError('min_lookahead_m must be <= max_lookahead_m')
        if any(not (math.isfinite(t) and t > 0) for t in self.prediction_times_s):
            raise ValueError(f'prediction_times_s must be positive, got {self.prediction_times_s}')
        if not (math.isfinite(self.obstacle_margin_m) and self.obstacle_margin_m >= 0):
            raise ValueError(f'obstacle_margin_m must be >= 0, got {self.obstacle_margin_m}')


class ExpertPlan(NamedTuple):
    """What the expert would do from a state.

    Attributes:
        waypoint_xy: [B, 2] the next waypoint, ego frame [m] (the action of `Simulator.step`).
        trajectory_xy: [B, T, 2] where it would be at +0.5 s ... +3 s, ego frame [m].
        speed_mps: [B, T] its speed at those times.
        action_xy: [B, 2] int64 the anchor pair nearest to the waypoint.
    """

    waypoint_xy: Tensor
    trajectory_xy: Tensor
    speed_mps: Tensor
    action_xy: Tensor


class Expert:
    """The privileged expert of one simulator (module docstring).

    Args:
        sim: The simulator whose states it plans from.
        config: How it drives.
    """

    def __init__(self, sim: Simulator, config: ExpertConfig | None = None) -> None:
        self.sim = sim
        self.config = cfg = ExpertConfig() if config is None else config
        scen = sim.scenario
        sc = scen.config
        veh = sim.vehicle
        self.idm = sim.idm
        v0 = scen.ego_desired_speed_mps if cfg.desired_speed_mps is None else cfg.desired_speed_mps
        self.max_accel = (
            self.idm.max_accel_mps2 if cfg.max_accel_mps2 is None else cfg.max_accel_mps2
        )
        self.comfort_decel = (
            sc.expert_max_decel_mps2 if cfg.comfort_decel_mps2 is None else cfg.comfort_decel_mps2
        )
        self.max_jerk = sc.expert_max_jerk_mps3 if cfg.max_jerk_mps3 is None else cfg.max_jerk_mps3
        size = [[veh.length_m, veh.width_m, veh.height_m]]
        self.path = make_paths(
            [scen.route_xy], size, [max(float(v0), 0.1)], [veh.box_offset_m], device=sim.device
        )
        # Static obstacles [1, O, 5] (cx, cy, length, width, yaw), narrowed so that the agents'
        # corridor margin becomes `obstacle_margin_m` for them (see `_accel`).
        obs = sim.obstacle_boxes.clone()
        obs[:, 3] -= 2.0 * (self.idm.lateral_margin_m - cfg.obstacle_margin_m)
        self._obstacle_boxes = obs[None]
        self._no_obstacles = obs.shape[0] == 0

    # --- longitudinal ---------------------------------------------------------------------

    def _accel(self, state: SimState) -> Tensor:  # [B] step acceleration [m/s^2]
        """The IDM acceleration against every leader, the smallest of all.

        Agents are tested where they are and where they will be at each prediction time t
        (constant velocity along their heading). A predicted leader counts only when the
        ego, holding its speed, would have reached it by then (gap < v t + s0), and (with
        `predict_same_direction_only`) when it moves our way: a car that crosses the road
        far ahead and is gone before the ego arrives, or an oncoming one in its own lane
        that a straight-line prediction swings into ours, is no leader. Static obstacles are
        tested with `obstacle_margin_m`, as boxes narrowed by twice the difference to the
        agents' margin (the corridor's reach is half both widths plus the margin). Every
        variant (now, each prediction time, the obstacles) is one slice of a single
        `find_leaders` batch [V * B].
        """
        sim, b = self.sim, state.batch_size
        dev = sim.device
        s = state.route_s_m[:, None]  # [B, 1] rear-axle arc length on the route
        v = state.ego_speed_mps[:, None]
        self_box = ego_box(state.ego_xy_m, state.ego_yaw_rad, sim.vehicle)[:, None]  # [B,1,5]
        a_boxes = torch.cat(
            [
                state.agent_pose[..., :2],
                sim.agent_sizes[None, :, :2].expand(b, -1, -1),
                state.agent_pose[..., 2:3],
            ],
            dim=-1,
        )  # [B, A, 5]
        a_speed = state.agent_speed_mps  # [B, A]
        yaw = state.agent_pose[..., 2]
        vel = torch.stack([a_speed * torch.cos(yaw), a_speed * torch.sin(yaw)], dim=-1)
        times = (0.0, *self.config.prediction_times_s)
        boxes = [
            a_boxes + torch.cat([t * vel, vel.new_zeros(b, vel.shape[1], 3)], dim=-1)
            for t in times
        ]
        speeds = [a_speed] * len(times)
        valid = [state.agent_valid] * len(times)
        if not self._no_obstacles:
            boxes.append(self._obstacle_boxes.expand(b, -1, -1))
            speeds.append(torch.zeros(b, self._obstacle_boxes.shape[1], dtype=_DTYPE, device=dev))
            valid.append(
                torch.ones(b, self._obstacle_boxes.shape[1], dtype=torch.bool, device=dev)
            )
        m = max(x.shape[1] for x in boxes)
        pad = [m - x.shape[1] for x in boxes]
        n_var = len(boxes)
        all_boxes = torch.cat(
            [
                torch.cat([self_box, torch.nn.functional.pad(x, (0, 0, 0, p))], dim=1)
                for x, p in zip(boxes, pad, strict=True)
            ]
        )
        all_speeds = torch.cat(
            [
                torch.cat([v, torch.nn.functional.pad(x, (0, p))], dim=1)
                for x, p in zip(speeds, pad, strict=True)
            ]
        )
        ok = torch.ones(b, 1, dtype=torch.bool, device=dev)
        all_valid = torch.cat(
            [
                torch.cat([ok, torch.nn.functional.pad(x, (0, p))], dim=1)
                for x, p in zip(valid, pad, strict=True)
            ]
        )
        s_all, v_all = s.repeat(n_var, 1), v.repeat(n_var, 1)  # [V * B, 1]
        ok_all = ok.repeat(n_var, 1)
        lead = find_leaders(self.path, s_all, ok_all, all_boxes, all_speeds, all_valid, self.idm)
        # Predicted variants: only leaders the ego would reach by then (and going our way).
        t_all = torch.tensor(
            [*times] + [0.0] * (n_var - len(times)), dtype=_DTYPE, device=dev
        ).repeat_interleave(b)[:, None]  # [V * B, 1]
        reached = (t_all == 0.0) | (lead.gap_m < v_all * t_all + self.idm.min_gap_m)
        if self.config.predict_same_direction_only:
            reached = reached & ((t_all == 0.0) | (lead.speed_mps > 0.0))
        lead = Leaders(
            torch.where(reached, lead.gap_m, math.inf),
            torch.where(reached, lead.speed_mps, 0.0),
            lead.speed_cap_mps,
        )
        _, v_new, _ = idm_step(self.path, s_all, v_all, ok_all, lead, self.idm, sim.dt_s)
        accel = ((v_new - v_all) / sim.dt_s)[:, 0].reshape(n_var, b)
        return accel.amin(0)

    def target_speed(self, state: SimState) -> Tensor:  # [B] speed at the step's end [m/s]
        """The speed the expert wants one step from now (comfort-limited IDM)."""
        dt = self.sim.dt_s
        a_idm = self._accel(state)
        a_prev = state.ego_accel_mps2[:, 0]
        jump = self.max_jerk * dt
        lo = torch.maximum(torch.full_like(a_idm, -self.comfort_decel), a_prev - jump)
        hi = torch.minimum(torch.full_like(a_idm, self.max_accel), a_prev + jump)
        a = torch.minimum(torch.maximum(a_idm, lo), hi.clamp_min(lo))
        # Harder braking than the comfort box allows, when the IDM asks for it.
        a = torch.where(a_idm < lo, a_idm.clamp_min(-self.config.max_decel_mps2), a)
        return (state.ego_speed_mps + a * dt).clamp_min(0.0)

    # --- lateral --------------------------------------------------------------------------

    def waypoint_at(
        self,
        state: SimState,
        v_end: Tensor,  # [B] target speed at the step's end [m/s]
    ) -> Tensor:  # [B, 2] ego frame [m]
        """The waypoint of a step that ends at `v_end` (arc v_end dt, the speed controller's
        reading) on the pursuit circle toward the route, its correction bounded."""
        sim, cfg = self.sim, self.config
        ds = v_end * sim.dt_s  # [B]
        look = (cfg.lookahead_time_s * torch.maximum(v_end, state.ego_speed_mps)).clamp(
            cfg.min_lookahead_m, cfg.max_lookahead_m
        )
        target = world_to_ego(
            route_point(sim.world.route_line, state.route_s_m + look),
            state.ego_xy_m,
            state.ego_yaw_rad,
        )  # [B, 2]
        d2 = (target * target).sum(-1).clamp_min(1e-9)
        kappa = 2.0 * target[:, 1] / d2
        # The route's own curvature over the lookahead: heading change per metre.
        line = self.sim.world.route_line
        h0, h1 = route_heading(line, state.route_s_m), route_heading(line, state.route_s_m + look)
        dh = wrap_angle(h1 - h0)
        kappa_route = dh / look
        vv = torch.maximum(v_end, state.ego_speed_mps).clamp_min(1.0)
        dk = cfg.max_correction_accel_mps2 / (vv * vv)
        kappa = torch.minimum(torch.maximum(kappa, kappa_route - dk), kappa_route + dk)
        phi = kappa * ds
        small = phi.abs() < 1e-6
        safe = torch.where(small, 1.0, kappa)
        x = torch.where(small, ds, torch.sin(phi) / safe)
        y = torch.where(small, 0.5 * kappa * ds * ds, (1.0 - torch.cos(phi)) / safe)
        return torch.stack([x, y], dim=1)

    # --- the plan -------------------------------------------------------------------------

    def waypoint(self, state: SimState) -> Tensor:  # [B, 2] ego frame [m]
        """The expert's next waypoint from `state`."""
        return self.waypoint_at(state, self.target_speed(state))

    def plan(self, state: SimState) -> ExpertPlan:
        """The waypoint, the trajectory it would drive (rolled with the sim's transition on a
        copy) and the anchor pair of the waypoint."""
        sim = self.sim
        n = TRAJECTORY_SPEC.num_points
        with torch.inference_mode():
            first = self.waypoint(state)
            cur, pts, speeds = state, [], []
            wp = first
            for j in range(n):
                if j:
                    wp = self.waypoint(cur)
                cur, _ = transition(sim.world, cur, wp)
                pts.append(cur.ego_xy_m)
                speeds.append(cur.ego_speed_mps)
            world = torch.stack(pts, dim=1)  # [B, T, 2]
            traj = world_to_ego(world, state.ego_xy_m, state.ego_yaw_rad)
            action = sim.nearest_action(first)
        return ExpertPlan(
            first.clone(), traj.clone(), torch.stack(speeds, 1).clone(), action.clone()
        )


_EXPERTS: weakref.WeakKeyDictionary[Simulator, Expert] = weakref.WeakKeyDictionary()


def expert_for(sim: Simulator) -> Expert:
    """The default-config expert of a simulator, made once per simulator (its route path
    and obstacle tensors are per scenario)."""
    exp = _EXPERTS.get(sim)
    if exp is None:
        exp = _EXPERTS[sim] = Expert(sim)
    return exp
