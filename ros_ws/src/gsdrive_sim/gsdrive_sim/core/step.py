"""Reset and the transition as pure functions of a `World` and a `SimState` (Waymax's
`step(state, action) -> state`): ego dynamics, the agents (log replay or reactive IDM), the
collision and off-road sweep at every dynamics sub-step, route progress, the base reward and
the episode's end.

    state = reset(world, seeds)                              # SimState, B = len(seeds)
    state, out = step(world, state, waypoint_xy)             # waypoint_xy [B, 2] ego frame

Stepping an element that is already done (terminated or truncated) leaves it unchanged with
zero reward and its flags repeated. Randomness (reset perturbations, optional action noise)
comes from the state's counter-based generator, so a restored state replays bit-identically.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from gsdrive_msgs_py.core.geometry_torch import wrap_angle
from gsdrive_sim.core.agents import find_leaders, idm_step, path_pose
from gsdrive_sim.core.collision import sat_overlap
from gsdrive_sim.core.compiled import compiled
from gsdrive_sim.core.dynamics import EgoKinematics, StepDynamics, bicycle_step, ego_box
from gsdrive_sim.core.reward import RewardTerms, RouteEvents, base_reward, off_route
from gsdrive_sim.core.route import project_route_segment, route_offsets
from gsdrive_sim.core.state import SimState, rng_key_from_seed, rng_normal
from gsdrive_sim.core.world import DTYPE, World

# RNG streams: one per use, so adding a use never shifts another's numbers.
_STREAM_RESET = 1
_STREAM_ACTION = 2

# The events that end an episode, in the order an outcome is named by (the first set).
EPISODE_EVENTS = (
    'collided_dynamic',
    'collided_static',
    'off_road',
    'deviated',
    'wrong_way',
    'route_complete',
    'time_limit',
)


class StepEvents(NamedTuple):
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
    info: StepEvents


def reset(world: World, seeds: Sequence[int]) -> SimState:
    """A fresh episode per seed (B = len(seeds)); each seed keys its element's RNG."""
    if len(seeds) < 1:
        raise ValueError('reset_batch needs at least one seed')
    dev, cfg = world.device, world.config
    b = len(seeds)
    key = rng_key_from_seed([int(s) for s in seeds], dev)
    counter = torch.zeros(b, dtype=torch.int64, device=dev)
    noise = rng_normal(key, counter, 3, _STREAM_RESET)  # [B, 3]
    e0 = world.ego_log[0]
    yaw = e0[2] + cfg.reset_yaw_noise_rad * noise[:, 1]
    lat = cfg.reset_lateral_noise_m * noise[:, 0]
    xy = e0[None, :2] + lat[:, None] * torch.stack([-torch.sin(e0[2]), torch.cos(e0[2])])
    speed = (e0[3] + cfg.reset_speed_noise_mps * noise[:, 2]).clamp_min(0.0)
    steer = torch.full((b,), world.scenario.ego_initial_steer_rad, dtype=DTYPE, device=dev)
    start_s = torch.full((b,), world.scenario.route_start_s_m, dtype=DTYPE, device=dev)
    route_s = project_route_segment(world.route_line, xy, start_s, cfg.route_window_m)[0]
    false = torch.zeros(b, dtype=torch.bool, device=dev)
    return SimState(
        step=torch.zeros(b, dtype=torch.int64, device=dev),
        ego_xy_m=xy,
        ego_yaw_rad=yaw,
        ego_speed_mps=speed,
        ego_steer_rad=steer,
        ego_yaw_rate_rps=speed * torch.tan(steer) / world.vehicle.wheelbase_m,
        ego_accel_mps2=torch.zeros(b, 2, dtype=DTYPE, device=dev),
        route_s_m=route_s,
        agent_pose=world.log_pose[0].expand(b, -1, -1).clone(),
        agent_speed_mps=world.log_speed[0].expand(b, -1).clone(),
        agent_s_m=world.log_s[0].expand(b, -1).clone(),
        agent_valid=world.log_valid[0].expand(b, -1).clone(),
        terminated=false,
        truncated=false.clone(),
        rng_key=key,
        rng_counter=counter + 1,
    )


def step(
    world: World,
    state: SimState,
    waypoint_xy: Tensor,  # [B, 2] ego frame [m]
) -> tuple[SimState, StepOutput]:
    """Advance every batch element by one step towards its (noise-perturbed) waypoint.

    Raises:
        ValueError: waypoint_xy is not [B, 2] or holds NaN/inf.
    """
    b = state.batch_size
    wp = torch.as_tensor(waypoint_xy, device=world.device).to(DTYPE)
    if tuple(wp.shape) != (b, 2):
        raise ValueError(f'waypoint_xy must be [{b}, 2], got {list(wp.shape)}')
    if not bool(torch.isfinite(wp).all()):
        raise ValueError(f'waypoint_xy contains NaN/inf: {wp.tolist()}')
    wp = wp + action_noise(world, state.rng_key, state.rng_counter)
    if world.config.compile_step:  # fresh tensors keep to one graph (`compiled`)
        return compiled(transition)(world, state.map(torch.clone), wp.clone())
    return transition(world, state, wp)


def action_noise(
    world: World,
    key: Tensor,
    counter: Tensor,  # [N] int64 each
) -> Tensor | float:  # [N, 2] [m], or 0.0 without action noise
    """The waypoint perturbation drawn at RNG (key, counter)."""
    noise = world.config.action_noise_m
    if noise <= 0:
        return 0.0
    return noise * rng_normal(key, counter, 2, _STREAM_ACTION)


def transition(
    world: World,
    state: SimState,
    wp: Tensor,  # [B, 2] ego frame [m]
    probe_steps_left: int | None = None,
) -> tuple[SimState, StepOutput]:
    """One step to the (perturbed) waypoint: everything of `step` but the RNG draw.

    The compiled probe runs exactly this (int64 RNG arithmetic stays out of compiled
    graphs: Inductor folds wrapping constants with unbounded integers). A probe step
    passes `probe_steps_left` (the probe steps after this one): the time limit then
    neither truncates nor counts, and a completion pays the survival of those steps.
    """
    cfg = world.config
    ex, ey = state.ego_xy_m.unbind(1)
    ego = EgoKinematics(ex, ey, state.ego_yaw_rad, state.ego_speed_mps, state.ego_steer_rad)
    dyn = bicycle_step(ego, wp, world.vehicle, cfg.dynamics)
    x, y, yaw = dyn.state.x_m, dyn.state.y_m, dyn.state.yaw_rad
    xy = torch.stack([x, y], dim=1)
    step_index = state.step + 1
    if world.reactive:
        a_pose, a_speed, a_s, a_valid = agents_reactive(world, state)
    else:
        # A shape, not an int: see `probe.rollout`.
        idx = step_index.clamp(max=world.log_pose.shape[0] - 1)
        a_pose, a_speed = world.log_pose[idx], world.log_speed[idx]
        a_s, a_valid = world.log_s[idx], world.log_valid[idx]
    hit_dyn, hit_static, off_road = sweep(world, state, dyn, a_pose, a_valid)
    route_s, seg = project_route_segment(world.route_line, xy, state.route_s_m, cfg.route_window_m)
    progress = route_s - state.route_s_m
    lateral, heading_err = route_offsets(world.route_line, xy, yaw, route_s, seg)
    complete = route_s >= world.goal_s
    if probe_steps_left is None:
        steps_left = (world.time_limit - step_index).clamp_min(0).to(DTYPE)
    else:
        steps_left = torch.full_like(progress, float(probe_steps_left))
    route_ev = RouteEvents(lateral, heading_err, complete, steps_left)
    deviated, wrong_way = off_route(route_ev, cfg.reward)
    terms, jerk = base_reward(
        progress,
        hit_dyn,
        hit_static,
        off_road,
        route_ev,
        dyn.accel_mps2,
        state.ego_accel_mps2,
        world.dt_s,
        cfg.reward,
    )
    terminated = hit_dyn | hit_static | off_road | deviated | wrong_way | complete
    time_limit = (
        step_index >= world.time_limit if probe_steps_left is None else torch.zeros_like(complete)
    )
    truncated = time_limit & ~terminated
    new = SimState(
        step=step_index,
        ego_xy_m=xy,
        ego_yaw_rad=yaw,
        ego_speed_mps=dyn.state.speed_mps,
        ego_steer_rad=dyn.state.steer_rad,
        ego_yaw_rate_rps=dyn.yaw_rate_rps,
        ego_accel_mps2=dyn.accel_mps2,
        route_s_m=route_s,
        agent_pose=a_pose,
        agent_speed_mps=a_speed,
        agent_s_m=a_s,
        agent_valid=a_valid,
        terminated=terminated,
        truncated=truncated,
        rng_key=state.rng_key,
        rng_counter=state.rng_counter + 1,
    )
    accel = dyn.accel_mps2.unbind(1)
    info = StepEvents(
        hit_dyn,
        hit_static,
        off_road,
        deviated,
        wrong_way,
        complete,
        time_limit,
        progress,
        route_s,
        lateral,
        heading_err,
        dyn.state.speed_mps,
        accel[0],
        accel[1],
        jerk,
        step_index,
    )
    done = state.done
    # Compiled (the probe), the masking always runs: a data-dependent branch would
    # split the graph; eagerly it is skipped when nothing is done (most steps).
    if torch.compiler.is_compiling() or bool(done.any()):
        # Finished elements stay as they were, earn nothing and repeat their flags.
        keep = ~done
        old = state.tensors()
        masks = {t.ndim: _batch_mask(done, t.ndim) for t in old.values()}
        new = SimState(
            **{
                k: torch.where(masks[o.ndim], o, n)
                for (k, o), n in zip(old.items(), new.tensors().values(), strict=True)
            }
        )
        terms = terms.masked(keep)
        info = StepEvents(
            *(torch.where(done, 0, v) if v.dtype != torch.bool else v & keep for v in info)
        )
        info = info._replace(step_index=new.step, route_progress_m=new.route_s_m)
        terminated, truncated = new.terminated, new.truncated
    return new, StepOutput(terms.total(), terms, terminated, truncated, info)


def sweep(
    world: World,
    state: SimState,
    dyn: StepDynamics,
    a_pose: Tensor,  # [B, A, 3] agents at the end of the step
    a_valid: Tensor,  # [B, A] bool
) -> tuple[Tensor, Tensor, Tensor]:  # [B] bool each
    """Collisions (dynamic, static) and off-road at every dynamics sub-step.

    The ego is where the integrator put it at the end of each sub-step; agents move
    linearly (position, and heading the short way round) from their pose at the start
    of the step to the end, and count at a sub-step only when valid at both ends (the
    last sub-step: at the end). At 20 m/s a sub-step is 1 m, a fifth of a car: two cars
    cannot pass through each other between tests. Static obstacles are `box_features`
    rows, tested against the ego at every sub-step with one `sat_overlap`.
    """
    n_sub = dyn.substep_yaw_rad.shape[1]
    yaw = dyn.substep_yaw_rad  # [B, S]
    c, s = torch.cos(yaw), torch.sin(yaw)
    off = world.vehicle.box_offset_m
    cx = dyn.substep_xy_m[..., 0] + off * c  # [B, S] ego box centre
    cy = dyn.substep_xy_m[..., 1] + off * s
    frac = torch.arange(1, n_sub + 1, dtype=DTYPE, device=world.device) / n_sub  # [S]
    p0 = state.agent_pose  # [B, A, 3]
    d_xy = a_pose[..., :2] - p0[..., :2]
    d_yaw = wrap_angle(a_pose[..., 2] - p0[..., 2])
    f = frac[None, :, None]  # [1, S, 1]
    ax = p0[:, None, :, 0] + f * d_xy[:, None, :, 0]  # [B, S, A]
    ay = p0[:, None, :, 1] + f * d_xy[:, None, :, 1]
    ayaw = p0[:, None, :, 2] + f * d_yaw[:, None]
    last = (frac >= 1.0)[None, :, None]  # [1, S, 1]
    a_ok = torch.where(last, a_valid[:, None], (a_valid & state.agent_valid)[:, None])
    hl, hw = world.ego_half
    e = (cx[..., None], cy[..., None], c[..., None], s[..., None])  # [B, S, 1] each
    half = world.agent_half  # [A, 2]
    hit_a = (
        sat_overlap(*e, hl, hw, ax, ay, torch.cos(ayaw), torch.sin(ayaw), half[:, 0], half[:, 1])
        & a_ok
    )  # [B, S, A]
    hit_o = sat_overlap(*e, hl, hw, *world.obstacle_feat.unbind(-1))  # [B, S, O]
    lx, ly = world.ego_corner_x, world.ego_corner_y  # [4]
    px = cx[..., None] + c[..., None] * lx - s[..., None] * ly  # [B, S, 4]
    py = cy[..., None] + s[..., None] * lx + c[..., None] * ly
    road = world.raster.lookup_xy(px, py)  # [B, S, 4]
    return hit_a.flatten(1).any(1), hit_o.flatten(1).any(1), ~road.flatten(1).all(1)


def agents_reactive(world: World, state: SimState) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The agents' next (pose [B, A, 3], speed, arc length, valid [B, A]) under IDM, the
    ego one more vehicle they yield to."""
    paths = world.agent_paths
    b = state.batch_size
    a_boxes = torch.cat(
        [
            state.agent_pose[..., :2],
            world.agent_sizes[None, :, :2].expand(b, -1, -1),
            state.agent_pose[..., 2:3],
        ],
        dim=-1,
    )  # [B, A, 5]
    e_box = ego_box(state.ego_xy_m, state.ego_yaw_rad, world.vehicle)[:, None]  # [B, 1, 5]
    boxes = torch.cat([a_boxes, e_box], dim=1)
    speeds = torch.cat([state.agent_speed_mps, state.ego_speed_mps[:, None]], dim=1)
    ok = torch.cat(
        [state.agent_valid, torch.ones(b, 1, dtype=torch.bool, device=world.device)], dim=1
    )
    lead = find_leaders(paths, state.agent_s_m, state.agent_valid, boxes, speeds, ok, world.idm)
    s, v, valid = idm_step(
        paths,
        state.agent_s_m,
        state.agent_speed_mps,
        state.agent_valid,
        lead,
        world.idm,
        world.dt_s,
    )
    xy, yaw = path_pose(paths, s)
    pose = torch.cat([xy, yaw[..., None]], dim=-1)
    pose = torch.where(valid[..., None], pose, state.agent_pose)
    return pose, v, s, valid


def _batch_mask(
    cond: Tensor,  # [B] bool
    ndim: int,
) -> Tensor:  # [B, 1, ...] with ndim dims
    """A per-batch-element condition shaped to broadcast against ndim-dim tensors."""
    return cond.reshape(-1, *([1] * (ndim - 1)))
