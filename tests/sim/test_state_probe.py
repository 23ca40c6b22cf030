"""SimState: counter-based RNG, snapshot/restore determinism (states, rewards, images),
probing equal to K real rollouts of the anchors it reports (and of continuous targets),
termination and truncation, bad inputs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from _sim_helpers import scenario

from gsdrive_msgs_py.core import TRAJECTORY_SPEC, nuscenes_rig
from gsdrive_sim.core.sim import SimConfig, Simulator, probe_rng_key
from gsdrive_sim.core.state import SIM_EPOCH_NS, SimState, rng_key_from_seed, rng_uniform

NOISY = SimConfig(
    action_noise_m=0.05,
    reset_lateral_noise_m=0.1,
    reset_speed_noise_mps=0.2,
    scene_n_gaussians=8_000,
)


def _actions(sim: Simulator, state: SimState, n: int) -> list[torch.Tensor]:
    """A fixed action sequence: expert waypoints with a swerve (no state dependence)."""
    out = []
    for i in range(n):
        wp = torch.tensor([[4.0 + 0.1 * i, 0.3 * (-1) ** i]], dtype=torch.float64)
        out.append(wp)
    return out


def test_rng_is_a_pure_function_of_key_and_counter() -> None:
    key = rng_key_from_seed([1, 2, 1])
    ctr = torch.tensor([5, 5, 5])
    u = rng_uniform(key, ctr, 1000)
    assert torch.equal(u[0], u[2]) and not torch.equal(u[0], u[1])
    assert float(u.min()) >= 0.0 and float(u.max()) < 1.0
    assert abs(float(u.mean()) - 0.5) < 0.03
    assert not torch.equal(rng_uniform(key, ctr + 1, 1000), u)
    assert torch.equal(rng_uniform(key, ctr, 1000), u)


def test_snapshot_restore_is_bit_identical_states_rewards_images() -> None:
    sim = Simulator(scenario(3), NOISY)
    rig = nuscenes_rig(64, 32)
    state = sim.reset(7)
    for wp in _actions(sim, state, 2):
        state, _ = sim.step(state, wp)
    snapshot = state
    saved = snapshot.map(torch.clone)
    actions = _actions(sim, state, 20)

    def run(s: SimState) -> tuple[list[SimState], list[torch.Tensor], list[torch.Tensor]]:
        states, rewards, images = [], [], []
        for i, wp in enumerate(actions):
            s, out = sim.step(s, wp)
            states.append(s)
            rewards.append(torch.stack(list(out.terms) + [out.reward]))
            if i % 4 == 0:
                images.append(sim.render(s, rig).color)
        return states, rewards, images

    a = run(snapshot)
    b = run(snapshot)
    assert snapshot.equal(saved)  # stepping never mutates a state
    assert all(x.equal(y) for x, y in zip(a[0], b[0], strict=True))
    assert all(torch.equal(x, y) for x, y in zip(a[1], b[1], strict=True))
    assert all(torch.equal(x, y) for x, y in zip(a[2], b[2], strict=True))
    assert float(a[2][0].std()) > 0.01  # the images show something
    # The RNG moved the ego (action noise) differently from a noise-free run.
    clean = Simulator(scenario(3), SimConfig()).step(snapshot, actions[0])[0]
    assert not torch.equal(clean.ego_xy_m, a[0][0].ego_xy_m)


# The compiled probe's tests share one horizon and the noisy config, so each agent mode
# and probe execution compiles once (the graph unrolls the horizon: a short one compiles
# faster; the eager tests go past T).
COMPILED = dataclasses.replace(NOISY, compile_probe=True)
COMPILED_H = 3


def _in_ego_frame(
    points_xy: np.ndarray,  # [N, 2] world [m]
    state: SimState,
) -> np.ndarray:  # [N, 2] ego frame of element 0
    x, y = state.ego_xy_m[0].tolist()
    yaw = float(state.ego_yaw_rad[0])
    d = points_xy - np.array([x, y])
    return np.stack(
        [
            np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1],
            -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1],
        ],
        axis=1,
    )


def _world_targets(
    traj: np.ndarray,  # [T, 2] ego frame of state
    state: SimState,
    horizon: int,
) -> np.ndarray:  # [H, 2] world [m]
    """Each probe step's target, by hand: the trajectory in the world frame, then on at the
    velocity of its last segment."""
    x, y = state.ego_xy_m[0].tolist()
    yaw = float(state.ego_yaw_rad[0])
    c, s = np.cos(yaw), np.sin(yaw)
    world = np.stack(
        [x + c * traj[:, 0] - s * traj[:, 1], y + s * traj[:, 0] + c * traj[:, 1]], axis=1
    )
    step = world[-1] - world[-2]
    extra = [world[-1] + j * step for j in range(1, horizon - len(world) + 1)]
    return np.concatenate([world, np.array(extra).reshape(-1, 2)])[:horizon]


@pytest.mark.parametrize('reactive', [False, True], ids=['log', 'reactive'])
def test_probe_equals_k_real_rollouts_of_the_anchors_it_reports(reactive: bool) -> None:
    # Eager; the compiled probe equals the eager one, returns and anchors (the next test):
    # each compiled graph costs 50-70 s of tracing here, so the suite builds two.
    sim = Simulator(scenario(4, reactive), NOISY)
    grid = sim.config.anchor_grid
    state = sim.reset_batch([1, 2])
    for _ in range(3):
        state, _ = sim.step(state, sim.expert_waypoint(state))
    saved = state.map(torch.clone)
    b, k, t, h = 2, 4, TRAJECTORY_SPEC.num_points, 8
    base = torch.stack([sim.expert_waypoint(state) * (i + 1) for i in range(t)], dim=1)
    lateral = torch.linspace(-0.8, 0.8, k, dtype=torch.float64)
    traj = base[:, None].repeat(1, k, 1, 1)  # [B, K, T, 2]
    traj[..., 1] += lateral[None, :, None] * torch.arange(1, t + 1, dtype=torch.float64)
    traj[1, 3] = (
        torch.tensor([0.5, 6.0], dtype=torch.float64)
        * torch.arange(1, t + 1, dtype=torch.float64)[:, None]
    )  # sharp left: leaves the road
    gamma = 0.9
    returns, actions = sim.probe(state, traj, h, gamma, return_actions=True)
    assert returns.shape == (b, k) and actions.shape == (b, k, h, 2)
    assert actions.dtype == torch.int64
    assert state.equal(saved)
    assert int(actions.min()) >= 0
    assert int(actions[..., 0].max()) < grid.num_x and int(actions[..., 1].max()) < grid.num_y
    # Real rollouts: each candidate's reported anchors, executed by `step` from the same
    # state with the probe's RNG key (the probe draws its own noise).
    real = state.replace(rng_key=probe_rng_key(state.rng_key))
    terminated_any = False
    for bi in range(b):
        for ki in range(k):
            s = real.select(bi)
            targets = _world_targets(traj[bi, ki].numpy(), s, h)
            total, disc = 0.0, 1.0
            for hi in range(h):
                # The anchors are the nearest to the candidate's target in the ego frame of
                # the state they are executed from.
                ix, iy = grid.nearest(*_in_ego_frame(targets[hi : hi + 1], s).T)
                assert actions[bi, ki, hi].tolist() == [int(ix[0]), int(iy[0])]
                s, out = sim.step(s, sim.waypoint_from_action(actions[bi, ki, hi][None]))
                assert not bool(out.info.route_complete[0]) and not bool(s.truncated[0])
                total += disc * float(out.reward[0])
                disc *= gamma
            terminated_any |= bool(s.terminated[0])
            assert float(returns[bi, ki]) == pytest.approx(total, abs=1e-9)
    assert terminated_any


def test_continuous_probe_equals_k_real_rollouts_of_its_targets() -> None:
    sim = Simulator(scenario(4), dataclasses.replace(NOISY, probe_execution='continuous'))
    state = sim.reset_batch([1, 2])
    for _ in range(3):
        state, _ = sim.step(state, sim.expert_waypoint(state))
    t, h = TRAJECTORY_SPEC.num_points, 8
    traj = torch.stack([sim.expert_waypoint(state) * (i + 1) for i in range(t)], dim=1)
    traj = traj[:, None].repeat(1, 3, 1, 1)
    traj[..., 1] += torch.tensor([-2.0, 0.0, 2.0], dtype=torch.float64)[None, :, None]
    returns = sim.probe(state, traj, h, 0.9)
    real = state.replace(rng_key=probe_rng_key(state.rng_key))
    for bi in range(2):
        for ki in range(3):
            s = real.select(bi)
            targets = _world_targets(traj[bi, ki].numpy(), s, h)
            total = 0.0
            for hi in range(h):
                s, out = sim.step(s, torch.as_tensor(_in_ego_frame(targets[hi : hi + 1], s)))
                total += 0.9**hi * float(out.reward[0])
            assert float(returns[bi, ki]) == pytest.approx(total, abs=1e-9)
    targets = sim.probe_waypoints_world(state, traj, h)  # beyond T: the last segment's pace
    torch.testing.assert_close(targets[:, :, t], 2 * targets[:, :, t - 1] - targets[:, :, t - 2])


def _probe_inputs(sim: Simulator, seeds: list[int], k: int) -> tuple[SimState, torch.Tensor]:
    state = sim.reset_batch(seeds)
    base = torch.stack([sim.expert_waypoint(state) * (i + 1) for i in range(6)], dim=1)
    traj = base[:, None].repeat(1, k, 1, 1)
    traj[..., 1] += torch.linspace(-1.0, 1.0, k, dtype=torch.float64)[None, :, None]
    return state, traj


@pytest.mark.timeout(900)
@pytest.mark.parametrize('reactive', [False, True], ids=['log', 'reactive'])
def test_one_compiled_probe_graph_serves_every_scenario_and_batch(reactive: bool) -> None:
    # The default execution (anchors), in both agent modes: the graphs trainers run. The
    # continuous execution is the same `_rollout` code behind one branch; its eager
    # probe is tested against real rollouts above.
    from torch._dynamo.utils import counters

    compiled = COMPILED
    assert compiled.probe_execution == 'anchors'
    first = Simulator(scenario(4, reactive), compiled)
    first.probe(*_probe_inputs(first, [1, 2], 4), COMPILED_H, 0.9)  # compiles unless done
    graphs = counters['stats']['unique_graphs']
    other = Simulator(scenario(11, reactive), compiled)
    sizes = [
        (s.agent_sizes.shape[0], s.obstacle_boxes.shape[0], s.route_xy.shape[0])
        for s in (first, other)
    ]
    assert sizes[0] != sizes[1]  # other agents, obstacles and route: other tensor shapes
    state, traj = _probe_inputs(other, [5, 6, 7], 3)
    got = other.probe(state, traj, COMPILED_H, 0.5)
    assert counters['stats']['unique_graphs'] == graphs  # no recompilation
    eager = Simulator(scenario(11, reactive), dataclasses.replace(compiled, compile_probe=False))
    torch.testing.assert_close(
        got, eager.probe(state, traj, COMPILED_H, 0.5), rtol=1e-12, atol=1e-12
    )
    got_actions = other.probe(state, traj, COMPILED_H, 0.5, return_actions=True).actions
    assert counters['stats']['unique_graphs'] == graphs
    want = eager.probe(state, traj, COMPILED_H, 0.5, return_actions=True).actions
    assert torch.equal(got_actions, want)


def test_termination_truncation_and_frozen_done_elements() -> None:
    sim = Simulator(scenario(3), SimConfig(time_limit_steps=3))
    state = sim.reset_batch([0, 0])
    wps = torch.tensor([[3.0, 0.0], [1.5, 3.5]], dtype=torch.float64)
    flags = []
    for _ in range(6):
        state, out = sim.step(state, wps)
        flags.append((out.terminated.tolist(), out.truncated.tolist()))
    assert flags[2][1][0] and not flags[2][0][0]  # time limit truncates element 0
    assert any(f[0][1] for f in flags[:3])  # element 1 drives off the road
    assert out.info.off_road[1].item() is False  # after the end: flags repeat, info clear
    assert out.reward.tolist() == [0.0, 0.0]
    frozen = state
    state, _ = sim.step(state, wps)
    assert state.equal(frozen)
    assert sim.stamp_ns(state, 0) == SIM_EPOCH_NS + 3 * 500_000_000


def test_bad_inputs_raise_value_errors() -> None:
    sim = Simulator(scenario(3), SimConfig())
    state = sim.reset(0)
    with pytest.raises(ValueError, match='NaN'):
        sim.step(state, torch.tensor([[float('nan'), 0.0]]))
    with pytest.raises(ValueError, match=r'\[1, 2\]'):
        sim.step(state, torch.zeros(2, 2))
    with pytest.raises(ValueError, match='NaN'):
        sim.probe(state, torch.full((1, 2, 6, 2), float('nan')), 6, 0.9)
    with pytest.raises(ValueError, match='trajectories'):
        sim.probe(state, torch.zeros(1, 6, 2), 6, 0.9)
    with pytest.raises(ValueError, match='gamma'):
        sim.probe(state, torch.zeros(1, 2, 6, 2), 6, 1.5)
    with pytest.raises(ValueError, match='anchor'):
        sim.waypoint_from_action([[sim.config.anchor_grid.num_x, 0]])
    with pytest.raises(ValueError, match='batch'):
        state.select(3)


def test_the_node_session_passes_compile_probe_to_the_simulator() -> None:
    from gsdrive_sim.core.session import SimSession, SimSessionConfig

    for flag in (False, True):
        session = SimSession(SimSessionConfig(compile_probe=flag), nuscenes_rig(64, 32))
        session.reset('', 0)
        assert session.sim.config.compile_probe is flag


def _crossing(sim: Simulator, speed_mps: float) -> tuple[SimState, torch.Tensor]:
    """The ego at `speed_mps` and agent 0 crossing its path at the same speed, placed so
    that the two boxes are apart at the start and at the end of the step but overlap a
    quarter of the way through."""
    state = sim.reset(0)
    state = state.replace(ego_speed_mps=torch.full_like(state.ego_speed_mps, speed_mps))
    yaw = state.ego_yaw_rad
    fwd = torch.stack([torch.cos(yaw), torch.sin(yaw)], dim=1)[0]
    left = torch.stack([-torch.sin(yaw), torch.cos(yaw)], dim=1)[0]
    half = 0.5 * speed_mps * sim.dt_s
    meet = state.ego_xy_m[0] + (half + sim.vehicle.box_offset_m) * fwd  # box at dt / 2
    # The agent drives 4 x half across the ego's path and is at `meet` at t = dt / 4; the
    # ego's box is there at dt / 2: they overlap in between.
    start = meet - 0.5 * half * left
    end = meet + 1.5 * half * left
    a_yaw = float(yaw[0]) + math.pi / 2
    pose0 = state.agent_pose.clone()
    pose0[0, 0] = torch.tensor([start[0], start[1], a_yaw])
    log_pose = sim.log_pose.clone()
    log_pose[0, 0] = pose0[0, 0]
    log_pose[1, 0] = torch.tensor([end[0], end[1], a_yaw])
    sim.log_pose = log_pose
    valid = sim.log_valid.clone()
    valid[:2, 0] = True
    sim.log_valid = valid
    state = state.replace(agent_pose=pose0, agent_valid=valid[0:1].clone())
    wp = torch.tensor([[speed_mps * sim.dt_s, 0.0]], dtype=torch.float64)
    return state, wp


def test_fast_crossing_cars_collide_between_step_ends() -> None:
    from gsdrive_sim.core.collision import boxes_overlap
    from gsdrive_sim.core.dynamics import ego_box

    sim = Simulator(scenario(3), SimConfig())
    state, wp = _crossing(sim, 20.0)
    size = sim.agent_sizes[0]

    def agent_box(pose: torch.Tensor) -> torch.Tensor:
        return torch.stack([pose[0], pose[1], size[0], size[1], pose[2]])

    start_hit = boxes_overlap(
        ego_box(state.ego_xy_m[0], state.ego_yaw_rad[0], sim.vehicle),
        agent_box(state.agent_pose[0, 0]),
    )
    new, out = sim.step(state, wp)
    end_hit = boxes_overlap(
        ego_box(new.ego_xy_m[0], new.ego_yaw_rad[0], sim.vehicle), agent_box(new.agent_pose[0, 0])
    )
    # Both ends apart (an end-of-step test would let them pass through each other) ...
    assert not bool(start_hit) and not bool(end_hit)
    assert float(new.ego_speed_mps[0]) == pytest.approx(20.0)
    # ... yet they met in between: the sub-step sweep sees it, and the probe too.
    assert bool(out.info.collided_dynamic[0]) and bool(out.terminated[0])
    assert float(out.terms.collision_dynamic[0]) == -sim.config.reward.collision_penalty
    ret = sim.probe(state, wp[:, None, None], 1, 0.9)
    torch.testing.assert_close(ret[0], out.reward)


def test_a_state_splits_into_views_that_concatenate_back() -> None:
    sim = Simulator(scenario(3), NOISY)
    state = sim.reset_batch([0, 1, 2])
    rows = state.split()
    assert [r.batch_size for r in rows] == [1, 1, 1]
    assert SimState.cat(rows).equal(state)
    assert rows[1].select(0).equal(state.select(1))
    # Views, not copies: the rows share the batch's storage.
    assert rows[2].ego_xy_m.untyped_storage().data_ptr() == (
        state.ego_xy_m.untyped_storage().data_ptr()
    )


def test_the_compiled_step_equals_the_eager_step() -> None:
    # Log agents, action noise, a time limit that ends elements mid-way (the masking of
    # finished elements, which the compiled graph always runs); one graph for the batch
    # sizes met (3, then 2).
    from torch._dynamo.utils import counters

    config = dataclasses.replace(NOISY, time_limit_steps=3)
    eager = Simulator(scenario(3), config)
    compiled = Simulator(scenario(3), dataclasses.replace(config, compile_step=True))
    wps = torch.tensor([[3.0, 0.0], [1.5, 3.5], [4.0, -0.5]], dtype=torch.float64)
    a, b = eager.reset_batch([0, 1, 2]), compiled.reset_batch([0, 1, 2])
    graphs = None
    for i in range(5):
        if i == 3:  # another batch size
            a, b, wps = a.select([0, 2]), b.select([0, 2]), wps[[0, 2]]
        a, out_a = eager.step(a, wps)
        b, out_b = compiled.step(b, wps)
        for name, x in a.tensors().items():
            y = b.tensors()[name]
            assert x.dtype == y.dtype, name
            torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12, msg=name)
        torch.testing.assert_close(out_a.reward, out_b.reward, rtol=1e-12, atol=1e-12)
        assert torch.equal(out_a.terminated, out_b.terminated)
        assert torch.equal(out_a.truncated, out_b.truncated)
        if i == 1:
            graphs = counters['stats']['unique_graphs']
    assert bool(a.done.all()) and bool(a.truncated.any())  # every element ended
    assert counters['stats']['unique_graphs'] == graphs  # no recompilation
