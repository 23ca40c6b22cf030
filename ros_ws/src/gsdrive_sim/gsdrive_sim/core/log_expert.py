"""Drivers that need no policy and no planner: the log expert (the scenario's logged speed
schedule, right only on the log itself) and lane keeping (pure pursuit of the route). The
privileged planner that plans from any state is `gsdrive_sim.core.expert`."""

from __future__ import annotations

import torch
from torch import Tensor

from gsdrive_msgs_py.core.geometry_torch import world_to_ego
from gsdrive_sim.core.route import route_point
from gsdrive_sim.core.state import SimState
from gsdrive_sim.core.world import World

# Time constant of the log expert's correction of its position error to the log [s].
EXPERT_ERROR_TAU_S = 2.0


def log_expert_waypoint(world: World, state: SimState) -> Tensor:  # [B, 2] ego frame [m]
    """The log expert's action: where the rule-based driver wants to be one step ahead.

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
    idx = (state.step + 1).clamp(max=world.log_last)
    to_go = world.ego_route_s[idx] - state.route_s_m  # [B]
    if world.config.dynamics.controller == 'speed':
        v_next = world.ego_log[idx, 3]
        err = to_go - 0.5 * world.dt_s * (state.ego_speed_mps + v_next)
        ds = (v_next + err / EXPERT_ERROR_TAU_S).clamp_min(0.0) * world.dt_s
    else:
        ds = to_go.clamp_min(0.0)
    return lane_keeping_waypoint(world, state, ds)


def lane_keeping_waypoint(
    world: World,
    state: SimState,
    ds: Tensor,  # [B] arc length to drive this step [m]
) -> Tensor:  # [B, 2] ego frame [m]
    """The waypoint `ds` along the pure-pursuit circle toward the route (the expert's
    lateral rule: lookahead clamp(2 ds, 4, 20) m on the route ahead)."""
    look = (2.0 * ds).clamp(4.0, 20.0)
    target = world_to_ego(
        route_point(world.route_line, state.route_s_m + look), state.ego_xy_m, state.ego_yaw_rad
    )  # [B, 2]
    d2 = (target * target).sum(-1).clamp_min(1e-9)
    kappa = 2.0 * target[:, 1] / d2
    phi = kappa * ds
    small = phi.abs() < 1e-6
    safe = torch.where(small, 1.0, kappa)
    x = torch.where(small, ds, torch.sin(phi) / safe)
    y = torch.where(small, 0.5 * kappa * ds * ds, (1.0 - torch.cos(phi)) / safe)
    return torch.stack([x, y], dim=1)
