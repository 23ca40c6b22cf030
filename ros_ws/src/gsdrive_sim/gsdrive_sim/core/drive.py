"""Render-free episodes of the batched simulator under simple drivers.

A driver maps a state to waypoints ([B, 2], ego frame); `run_episodes` steps a batch to the
end of every element's episode and keeps what the closed-loop metrics read (the poses,
speeds, steering, per-step rewards and events). The drivers here are the privileged
references that need no images:

- `planner_driver`: the privileged expert that plans from the current state (route
  following, IDM against the current agents and obstacles: `gsdrive_sim.core.expert`), the
  upper bound from any state, and the labeller of DAgger;
- `expert_driver`: the log expert (`Simulator.expert_waypoint`: the scenario's logged speed
  schedule, right only on the log itself);
- `snapped_driver`: the expert rounded to its nearest anchor pair of the sim's grid, i.e. the
  best a policy of that action space can do by imitating the expert;
- `stop_driver`: brake to a stop and stay (what the reward must not pay for);
- `scaled_expert_driver(f)`: the expert's waypoint scaled by f (f < 1 dawdles);
- `constant_velocity_driver`: hold the current speed and follow the lane ahead (pure
  pursuit of the route at the current speed: the lane-keeping lower bound).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from gsdrive_sim.core.expert import expert_for
from gsdrive_sim.core.perturb import StartPerturbation, perturb_start
from gsdrive_sim.core.sim import EPISODE_EVENTS, Simulator
from gsdrive_sim.core.state import SimState

Driver = Callable[[Simulator, SimState], Tensor]  # (sim, state) -> [B, 2] ego frame [m]

EVENTS = EPISODE_EVENTS


@dataclass(frozen=True)
class EpisodeTrace:
    """One episode as the metrics read it (numpy; T states, T - 1 transitions).

    Attributes:
        seed: Reset seed of the episode.
        t_s: [T] sim time from the start [s].
        x_m, y_m, yaw_rad: [T] rear-axle pose (world frame).
        speed_mps, yaw_rate_rps, steer_rad: [T] speed, yaw rate, front-wheel angle.
        reward: [T - 1] reward of each transition.
        events: Event name (`EVENTS`) -> [T - 1] bool per transition.
        route_xy: [R, 2] the route (world frame).
        outcome: The event that ended the episode ('route_complete', 'time_limit', a
            failure), or 'max_steps'.
    """

    seed: int
    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    speed_mps: np.ndarray
    yaw_rate_rps: np.ndarray
    steer_rad: np.ndarray
    reward: np.ndarray
    events: dict[str, np.ndarray]
    route_xy: np.ndarray
    outcome: str

    @property
    def episode_return(self) -> float:
        return float(self.reward.sum())


def run_episodes(
    sim: Simulator,
    driver: Driver,
    seeds: Sequence[int] = (0,),
    max_steps: int | None = None,
    start: StartPerturbation | None = None,
) -> list[EpisodeTrace]:
    """Reset one element per seed and drive each to the end of its episode.

    Args:
        sim: The simulator of one scenario.
        driver: Waypoints of every element from its state.
        seeds: Reset seeds (one batch element each).
        max_steps: Stop after this many steps (default: the time limit + 1).
        start: Start each element off its logged start (`perturb.perturb_start`; one row
            per seed), e.g. to test recovery.

    Returns:
        One EpisodeTrace per seed.
    """
    state = sim.reset_batch(list(seeds))
    if start is not None:
        state = perturb_start(sim, state, start)
    limit = sim.time_limit_steps + 1 if max_steps is None else max_steps
    snaps, rewards, events = [_snapshot(state)], [], {k: [] for k in EVENTS}
    ended = state.done.cpu().clone()
    lengths = torch.full((state.batch_size,), limit, dtype=torch.int64)
    for k in range(limit):
        if bool(ended.all()):
            break
        state, out = sim.step(state, driver(sim, state))
        snaps.append(_snapshot(state))
        rewards.append(out.reward.cpu().numpy())
        for name in EVENTS:
            events[name].append(getattr(out.info, name).cpu().numpy())
        now = (out.terminated | out.truncated).cpu() & ~ended
        lengths[now] = k + 1
        ended |= now
    traces = []
    route = np.asarray(sim.scenario.route_xy, dtype=np.float64)
    for b, seed in enumerate(seeds):
        n = int(lengths[b])
        cols = {key: np.array([s[key][b] for s in snaps[: n + 1]]) for key in snaps[0]}
        ev = {name: np.array([e[b] for e in events[name][:n]], dtype=bool) for name in EVENTS}
        outcome = next((name for name in EVENTS if n and ev[name][-1]), 'max_steps')
        traces.append(
            EpisodeTrace(
                seed=int(seed),
                t_s=sim.dt_s * np.arange(n + 1, dtype=np.float64),
                **cols,
                reward=np.array([r[b] for r in rewards[:n]], dtype=np.float64),
                events=ev,
                route_xy=route,
                outcome=outcome,
            )
        )
    return traces


def _snapshot(state: SimState) -> dict[str, np.ndarray]:
    xy = state.ego_xy_m.cpu().numpy()
    return {
        'x_m': xy[:, 0],
        'y_m': xy[:, 1],
        'yaw_rad': state.ego_yaw_rad.cpu().numpy(),
        'speed_mps': state.ego_speed_mps.cpu().numpy(),
        'yaw_rate_rps': state.ego_yaw_rate_rps.cpu().numpy(),
        'steer_rad': state.ego_steer_rad.cpu().numpy(),
    }


def expert_driver(sim: Simulator, state: SimState) -> Tensor:
    """The rule-based expert's waypoint (privileged: it reads the expert log)."""
    return sim.expert_waypoint(state)


def planner_driver(sim: Simulator, state: SimState) -> Tensor:
    """The privileged expert's waypoint from the current state (`expert.Expert`)."""
    return expert_for(sim).waypoint(state)


def snapped_planner_driver(sim: Simulator, state: SimState) -> Tensor:
    """The privileged expert rounded to the nearest anchor pair of the simulator's grid."""
    return sim.waypoint_from_action(sim.nearest_action(expert_for(sim).waypoint(state)))


def snapped_driver(sim: Simulator, state: SimState) -> Tensor:
    """The expert rounded to the nearest anchor pair of the simulator's grid."""
    wp = sim.expert_waypoint(state).cpu().numpy()
    ix, iy = sim.config.anchor_grid.nearest(wp[:, 0], wp[:, 1])
    return sim.waypoint_from_action(np.stack([ix, iy], axis=1))


def stop_driver(sim: Simulator, state: SimState) -> Tensor:
    """Waypoint at the ego: brake as hard as allowed and stay stopped."""
    return torch.zeros(state.batch_size, 2, dtype=torch.float64, device=sim.device)


def scaled_expert_driver(factor: float) -> Driver:
    """The expert's waypoint times `factor` (< 1: slower along the same curve)."""

    def drive(sim: Simulator, state: SimState) -> Tensor:
        return factor * sim.expert_waypoint(state)

    return drive


def constant_velocity_driver(sim: Simulator, state: SimState) -> Tensor:
    """Keep the current speed and follow the route (pure pursuit, no look at agents)."""
    return sim.lane_keeping_waypoint(state, state.ego_speed_mps * sim.dt_s)
