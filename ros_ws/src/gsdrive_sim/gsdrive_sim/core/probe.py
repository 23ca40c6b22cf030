"""Multi-mode trajectory probing (the paper's eq. 17): roll K candidate trajectories H steps
on copies of a state, without rendering, and score each with the discounted base reward.

    returns = probe(world, state, trajectories, horizon=6, gamma=0.9)        # [B, K]
    out = probe(world, state, trajectories, 6, 0.9, return_actions=True)     # ProbeOutput

The K candidates [B, K, T, 2] (ego frame of `state`, point j at (j + 1) * 0.5 s) are mapped
to the world frame once; if the horizon H exceeds T they are extended at constant velocity
from their last segment (the segment from the ego to the first point when T = 1). The batch
is expanded to B * K and stepped H times with the very same `step.transition` code (ego
dynamics, agents, collisions, rewards); at probe step h the target is candidate point h
re-expressed in the ego frame of the probe state at step h. What is executed is
`SimConfig.probe_execution`:
- 'anchors' (the default; the paper: "each predicted trajectory is converted into
  executable action anchors following the action logit construction"): the target snapped
  to the nearest anchor on each axis of the config's grid (points outside the grid's box
  go to its edge anchor), i.e. the argmax of the policy's action logits for a one-mode
  trajectory whose first point is the target. This is the action the policy would take if
  it replanned the candidate at every step, so a candidate earns only what the action
  space can drive; `return_actions=True` also returns the executed anchor indices, and
  executing them with `step(state, waypoint_from_action(...))` replays the probe (see the
  RNG and the time limit below).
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
torch.compile graph of the same `transition` code (equal to the eager probe to ~1e-15;
`compiled.compiled`, made once per process).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from gsdrive_msgs_py.core.geometry_torch import ego_to_world, world_to_ego
from gsdrive_sim.core.actions import anchor_waypoint, nearest_action
from gsdrive_sim.core.compiled import compiled
from gsdrive_sim.core.state import SimState, splitmix64
from gsdrive_sim.core.step import action_noise, transition
from gsdrive_sim.core.world import DTYPE, World

# The salt of the probe's RNG key (`probe_rng_key`): a probe draws its own numbers.
_PROBE_KEY_SALT = 0x5052_4F42_4520_4B31  # 'PROBE K1'


def probe_rng_key(
    key: Tensor,  # [N] int64 a state's RNG keys
) -> Tensor:  # [N] int64
    """The RNG keys a probe draws its action noise from (unrelated to the real steps')."""
    return splitmix64(key ^ _PROBE_KEY_SALT)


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


def probe_waypoints_world(
    world: World,
    state: SimState,
    trajectories: Tensor,  # [B, K, T, 2] ego frame of state [m]
    horizon: int,
) -> Tensor:  # [B, K, H, 2] world [m]
    """The world-frame targets of every probe step (extended at constant velocity)."""
    b = state.batch_size
    traj = torch.as_tensor(trajectories, device=world.device).to(DTYPE)
    if traj.ndim != 4 or traj.shape[0] != b or traj.shape[-1] != 2 or traj.shape[2] < 1:
        raise ValueError(f'trajectories must be [{b}, K, T >= 1, 2], got {list(traj.shape)}')
    if not bool(torch.isfinite(traj).all()):
        raise ValueError('trajectories contain NaN/inf')
    if horizon < 1:
        raise ValueError(f'horizon must be >= 1, got {horizon}')
    k, t = traj.shape[1], traj.shape[2]
    pts = ego_to_world(traj.reshape(b, k * t, 2), state.ego_xy_m, state.ego_yaw_rad).reshape(
        b, k, t, 2
    )
    if horizon <= t:
        return pts[:, :, :horizon]
    last = pts[:, :, -1]
    prev = pts[:, :, -2] if t >= 2 else state.ego_xy_m[:, None].expand(-1, k, -1)
    j = torch.arange(1, horizon - t + 1, dtype=DTYPE, device=world.device)
    extra = last[:, :, None] + j[None, None, :, None] * (last - prev)[:, :, None]
    return torch.cat([pts, extra], dim=2)


def probe(
    world: World,
    state: SimState,
    trajectories: Tensor,  # [B, K, T, 2] ego frame of state [m]
    horizon: int,
    gamma: float,
    return_actions: bool = False,
) -> Tensor | ProbeOutput:
    """Discounted base-reward returns of K candidate trajectories (module docstring).

    Args:
        world: The scenario's tensors.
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
    if return_actions and world.config.probe_execution != 'anchors':
        raise ValueError(
            f"return_actions needs probe_execution 'anchors', got {world.config.probe_execution!r}"
        )
    targets = probe_waypoints_world(world, state, trajectories, horizon)  # [B, K, H, 2]
    if torch.is_grad_enabled() and (
        targets.requires_grad or any(t.requires_grad for t in state.tensors().values())
    ):
        returns, actions = _probe(world, state, targets, gamma)
    else:
        # Nothing to differentiate: the rollout's intermediate states are never seen,
        # so it runs in inference mode (less work per tensor op); the results are
        # copied out of it.
        with torch.inference_mode():
            returns, actions = _probe(world, state, targets, gamma)
        returns = returns.clone()
        actions = None if actions is None else actions.clone()
    return ProbeOutput(returns, actions) if return_actions else returns


def _probe(
    world: World,
    state: SimState,
    targets: Tensor,  # [B, K, H, 2] world [m]
    gamma: float,
) -> tuple[Tensor, Tensor | None]:  # [B, K], [B, K, H, 2]
    b, k, horizon = targets.shape[:3]
    noise = None
    if world.config.action_noise_m > 0:
        # Every probe step's action noise, drawn up front (int64 RNG arithmetic stays
        # out of compiled graphs): row b * K + k of the probe batch, still running at
        # probe step h, has element b's probe key and counter c + h, as h real steps
        # from the state with that key would.
        key = probe_rng_key(state.rng_key).repeat_interleave(k * horizon)  # [N * H]
        ctr = (
            state.rng_counter.repeat_interleave(k)[:, None]
            + torch.arange(horizon, device=world.device)
        ).reshape(-1)
        noise = action_noise(world, key, ctr).reshape(b * k, horizon, 2)
    disc = torch.tensor([gamma**h for h in range(horizon)], dtype=DTYPE, device=world.device)
    if not world.config.compile_probe:
        return rollout(world, state, targets, noise, disc)
    # One graph holds all H steps: a compiled call's guards and wrappers (a few hundred
    # microseconds: its inputs are the state and every scenario tensor) are paid once per
    # probe, not per step. Fresh copies keep every call to one graph (`compiled`).
    return compiled(rollout)(
        world,
        state.map(torch.clone),
        targets.clone(),
        None if noise is None else noise.clone(),
        disc,
    )


def rollout(
    world: World,
    state: SimState,
    targets: Tensor,  # [B, K, H, 2] world [m]
    noise: Tensor | None,  # [B * K, H, 2] action noise of every step [m]
    disc: Tensor,  # [H] gamma^h
) -> tuple[Tensor, Tensor | None]:  # returns [B, K], anchors [B, K, H, 2]
    """The probe's H steps, written to compile into one graph.

    With 'anchors' execution each step's target, in the ego frame of the probe state,
    becomes its nearest anchor pair (`nearest_action`), whose waypoint is executed.
    """
    b, k, horizon = targets.shape[:3]
    anchors = world.config.probe_execution == 'anchors'
    state = state.repeat_interleave(k)
    targets = targets.flatten(0, 1)  # [B * K, H, 2]
    ret = torch.zeros_like(disc[0]).expand(b * k)
    actions = []
    for h in range(horizon):
        wp = world_to_ego(targets[:, h], state.ego_xy_m, state.ego_yaw_rad)  # [B * K, 2]
        if anchors:
            idx = nearest_action(world, wp)  # [B * K, 2]
            wp = anchor_waypoint(world, idx)
            actions.append(idx)
        state, out = transition(
            world,
            state,
            wp if noise is None else wp + noise[:, h],
            probe_steps_left=horizon - 1 - h,
        )
        ret = ret + disc[h] * out.reward
    executed = torch.stack(actions, dim=1).reshape(b, k, horizon, 2) if anchors else None
    return ret.reshape(b, k), executed
