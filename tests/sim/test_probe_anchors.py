"""The probe scores what the policy can do: anchor execution against real steps of the anchors
it reports (targets outside the grid clamped, the release grid's coarse anchors), the probe's
own RNG stream, and no time limit inside a probe."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _sim_helpers import scenario

from gsdrive_msgs_py.core.anchors import RELEASE_ANCHOR_GRID
from gsdrive_sim.core.sim import SimConfig, Simulator, probe_rng_key
from gsdrive_sim.core.state import SimState
from gsdrive_sim.core.step import action_noise

GAMMA = 0.9


def _mid_episode(sim: Simulator, steps: int = 3, seed: int = 0) -> SimState:
    state = sim.reset(seed)
    for _ in range(steps):
        state, _ = sim.step(state, sim.expert_waypoint(state))
    return state


def _replay(
    sim: Simulator,
    state: SimState,
    waypoints: list[torch.Tensor],  # H x [1, 2] ego frame [m]
) -> tuple[float, list[SimState]]:
    """The discounted return of real `step`s to the waypoints, and the states they visit."""
    total, states = 0.0, [state]
    for h, wp in enumerate(waypoints):
        state, out = sim.step(state, wp)
        total += GAMMA**h * float(out.reward[0])
        states.append(state)
    return total, states


def _anchor_replay(
    sim: Simulator,
    state: SimState,
    actions: torch.Tensor,  # [H, 2] anchor indices
) -> tuple[float, list[SimState]]:
    return _replay(sim, state, [sim.waypoint_from_action(a[None]) for a in actions])


def _in_ego_frame(
    point_xy: np.ndarray,  # [2] world [m]
    state: SimState,
) -> np.ndarray:  # [2] ego frame of state
    x, y = state.ego_xy_m[0].tolist()
    yaw = float(state.ego_yaw_rad[0])
    d = point_xy - np.array([x, y])
    return np.array(
        [np.cos(yaw) * d[0] + np.sin(yaw) * d[1], -np.sin(yaw) * d[0] + np.cos(yaw) * d[1]]
    )


def _in_world(
    traj: np.ndarray,  # [T, 2] ego frame of state
    state: SimState,
) -> np.ndarray:  # [T, 2] world
    x, y = state.ego_xy_m[0].tolist()
    yaw = float(state.ego_yaw_rad[0])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack(
        [x + c * traj[:, 0] - s * traj[:, 1], y + s * traj[:, 0] + c * traj[:, 1]], axis=1
    )


def test_targets_outside_the_grid_are_clamped_and_executed() -> None:
    # A lateral jump of 5 m within 0.5 s: no anchor names it (y in [-3, 3] m).
    sim = Simulator(scenario(0), SimConfig())
    cont = Simulator(scenario(0), SimConfig(probe_execution='continuous'))
    grid = sim.config.anchor_grid
    state = _mid_episode(sim)
    v = float(state.ego_speed_mps[0])
    t = np.arange(1, 7, dtype=np.float64)
    h = 6
    for lat in (5.0, -5.0):
        traj = np.stack([v * sim.dt_s * t, np.full_like(t, lat)], axis=1)  # [T, 2]
        traj_t = torch.as_tensor(traj)[None, None]
        returns, actions = sim.probe(state, traj_t, h, GAMMA, return_actions=True)
        # The first step asks for the edge anchor on y: the target clamped into the grid.
        assert int(actions[0, 0, 0, 1]) == (grid.num_y - 1 if lat > 0 else 0)
        anchor_return, _ = _anchor_replay(sim, state, actions[0, 0])
        assert float(returns[0, 0]) == pytest.approx(anchor_return, abs=1e-9)
        # The continuous probe follows the raw target (re-expressed in the probe's ego
        # frame each step), which the anchors cannot name.
        world = _in_world(traj, state)
        cont_return = cont.probe(state, traj_t, h, GAMMA)
        total, s = 0.0, state
        for hi in range(h):
            wp = torch.as_tensor(_in_ego_frame(world[hi], s))[None]
            if hi == 0:
                assert abs(float(wp[0, 1])) > grid.y_max_m
            s, out = cont.step(s, wp)
            total += GAMMA**hi * float(out.reward[0])
        assert float(cont_return[0, 0]) == pytest.approx(total, abs=1e-9)
        assert abs(float(cont_return[0, 0]) - anchor_return) > 1e-3


def test_release_grid_anchors_score_the_expert_below_its_continuous_future() -> None:
    """The review's measurement (appendix A1): the expert's own future scored through the
    release's 9 x 9 anchors earns far less than driven continuously (it leaves the road),
    and the anchor probe reports exactly what real steps of its anchors earn; on the default
    grid the two agree."""
    sc = scenario(0)
    release = Simulator(sc, SimConfig(anchor_grid=RELEASE_ANCHOR_GRID))
    default = Simulator(sc, SimConfig())
    cont = Simulator(sc, SimConfig(probe_execution='continuous'))
    state = release.reset(0)
    future = release.ego_log[1:7, :2].numpy()  # [T, 2] the expert's next positions, world
    traj = torch.as_tensor(np.stack([_in_ego_frame(p, state) for p in future]))[None, None]
    h = 6
    r_cont = float(cont.probe(state, traj, h, GAMMA)[0, 0])
    r_anchor, actions = release.probe(state, traj, h, GAMMA, return_actions=True)
    replayed, states = _anchor_replay(release, state, actions[0, 0])
    assert float(r_anchor[0, 0]) == pytest.approx(replayed, abs=1e-9)
    assert float(r_anchor[0, 0]) < r_cont - 3.0
    assert bool(states[-1].terminated[0])
    g = RELEASE_ANCHOR_GRID
    assert int(actions[..., 0].max()) < g.num_x and int(actions[..., 1].max()) < g.num_y
    r_default = float(default.probe(state, traj, h, GAMMA)[0, 0])
    assert r_default == pytest.approx(r_cont, abs=0.05)


def test_the_probe_draws_its_own_noise_and_repeats_it() -> None:
    sim = Simulator(scenario(4), SimConfig(action_noise_m=0.3))
    state = _mid_episode(sim)
    h = 4
    ctr = state.rng_counter + torch.arange(h)
    key = state.rng_key.expand(h)
    real_noise = action_noise(sim.world, key, ctr)  # [H, 2] the next H real steps' noise
    probe_noise = action_noise(sim.world, probe_rng_key(key), ctr)
    assert (real_noise - probe_noise).abs().min() > 1e-6
    # Uncorrelated over many counters.
    many = torch.arange(4096) + 7
    a = action_noise(sim.world, state.rng_key.expand(4096), many).flatten()
    b = action_noise(sim.world, probe_rng_key(state.rng_key.expand(4096)), many).flatten()
    assert abs(float(torch.corrcoef(torch.stack([a, b]))[0, 1])) < 0.05
    traj = torch.stack([sim.expert_waypoint(state) * (i + 1) for i in range(6)], dim=1)
    traj = traj[:, None].repeat(1, 3, 1, 1)
    traj[..., 1] += torch.tensor([-0.5, 0.0, 0.5], dtype=torch.float64)[None, :, None]
    first = sim.probe(state, traj, h, GAMMA, return_actions=True)
    again = sim.probe(state, traj, h, GAMMA, return_actions=True)
    assert torch.equal(first.returns, again.returns)
    assert torch.equal(first.actions, again.actions)
    # Real steps of the reported anchors replay the probe only with the probe's key.
    salted = state.replace(rng_key=probe_rng_key(state.rng_key))
    for k in range(3):
        replayed, _ = _anchor_replay(sim, salted, first.actions[0, k])
        assert float(first.returns[0, k]) == pytest.approx(replayed, abs=1e-9)
        with_real_noise, _ = _anchor_replay(sim, state, first.actions[0, k])
        assert abs(with_real_noise - float(first.returns[0, k])) > 1e-6


def _goal_near(sim: Simulator, metres: float) -> SimState:
    state = sim.reset(0)
    while float(state.route_s_m[0]) < sim.goal_s_m - metres:
        state, _ = sim.step(state, sim.expert_waypoint(state))
        assert not bool(state.done[0])
    return state


@pytest.mark.parametrize('where', ['mid_route', 'near_goal'])
def test_the_time_limit_does_not_end_a_probe(where: str) -> None:
    sc = scenario(0)
    base = Simulator(sc, SimConfig())
    state = _mid_episode(base) if where == 'mid_route' else _goal_near(base, 30.0)
    step = int(state.step[0])
    near = Simulator(sc, SimConfig(time_limit_steps=step + 2))
    far = Simulator(sc, SimConfig(time_limit_steps=step + 1000))
    traj = torch.stack([base.expert_waypoint(state) * (i + 1) for i in range(6)], dim=1)
    traj = traj[:, None].repeat(1, 3, 1, 1)
    traj[:, 1] *= 0.5  # slower
    traj[:, 2, :, 1] += 0.3
    h = 6
    r_near, actions = near.probe(state, traj, h, GAMMA, return_actions=True)
    r_far = far.probe(state, traj, h, GAMMA)
    torch.testing.assert_close(r_near, r_far, rtol=0.0, atol=1e-12)
    completed = []
    for k in range(3):
        # Real steps end at the limit (as the probe did before): they earn otherwise.
        truncated, states = _anchor_replay(near, state, actions[0, k])
        assert bool(states[2].truncated[0]) and abs(truncated - float(r_near[0, k])) > 1e-6
        replayed, states = _anchor_replay(far, state, actions[0, k])
        done = any(bool(s.terminated[0]) and float(s.route_s_m[0]) >= sc.goal_s_m for s in states)
        completed.append(done)
        if not done:  # a completion pays the survival of the episode's steps left instead
            assert float(r_far[0, k]) == pytest.approx(replayed, abs=1e-9)
    assert any(completed) == (where == 'near_goal')


def test_probe_execution_is_validated() -> None:
    with pytest.raises(ValueError, match='probe_execution'):
        SimConfig(probe_execution='nearest')
    sim = Simulator(scenario(3), SimConfig(probe_execution='continuous'))
    state = sim.reset(0)
    with pytest.raises(ValueError, match='return_actions'):
        sim.probe(state, torch.zeros(1, 2, 6, 2), 6, 0.9, return_actions=True)
