"""The privileged expert (plans from any state) and the perturbations it recovers from."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gsdrive_sim.core.drive import planner_driver, run_episodes
from gsdrive_sim.core.expert import Expert, ExpertConfig, expert_for
from gsdrive_sim.core.perturb import (
    DeviationSchedule,
    Deviator,
    PerturbationRanges,
    StartPerturbation,
    draw_start_perturbations,
    perturb_start,
)
from gsdrive_sim.core.route import project_route_segment, route_offsets, route_point
from gsdrive_sim.core.scenario import cached_scenario, split_seeds
from gsdrive_sim.core.sim import EPISODE_EVENTS, SimConfig, Simulator
from gsdrive_sim.core.state import SimState

VAL = list(split_seeds('val'))


def _one(x: float, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return torch.tensor([x], dtype=dtype)


def _drive(sim: Simulator, state: SimState, expert: Expert) -> tuple[str, list[float]]:
    """Drive to the end; the outcome and the lateral offset after every step."""
    lateral = []
    for _ in range(sim.time_limit_steps + 1):
        state, out = sim.step(state, expert.waypoint(state))
        lateral.append(float(out.info.lateral_offset_m[0]))
        if bool(out.terminated[0] | out.truncated[0]):
            return next(e for e in EPISODE_EVENTS if bool(getattr(out.info, e)[0])), lateral
    return 'max_steps', lateral


def test_recovers_from_a_perturbed_start() -> None:
    """1.5 m to the left, turned 0.2 rad further left, 30 % slow, two steps late: back on the
    lane centre within a few seconds and the route completed, the same way twice."""
    sim = Simulator(cached_scenario(VAL[3]), SimConfig(reactive_agents=True))
    p = StartPerturbation(_one(1.5), _one(0.2), _one(0.7), _one(-2, torch.int64))
    runs = []
    for _ in range(2):
        state = perturb_start(sim, sim.reset(), p)
        assert (
            abs(
                float(
                    route_offsets(
                        sim.world.route_line,
                        state.ego_xy_m,
                        state.ego_yaw_rad,
                        state.route_s_m,
                        project_route_segment(
                            sim.world.route_line,
                            state.ego_xy_m,
                            state.route_s_m,
                            sim.config.route_window_m,
                        )[1],
                    )[0]
                )
                - 1.5
            )
            < 0.05
        )
        runs.append(_drive(sim, state, Expert(sim)))
    (outcome, lateral), again = runs
    assert outcome == 'route_complete'
    assert again == runs[0]
    assert max(abs(x) for x in lateral[8:]) < 0.3, lateral


def test_log_replay_and_reactive_complete_from_the_log_start() -> None:
    for seed in VAL[:3]:
        for reactive in (False, True):
            sim = Simulator(cached_scenario(seed), SimConfig(reactive_agents=reactive))
            assert run_episodes(sim, planner_driver)[0].outcome == 'route_complete', (
                seed,
                reactive,
            )


def test_plan_is_what_the_expert_drives() -> None:
    """The trajectory label is the expert's own roll-out: its first point is where one step
    to the waypoint lands, and the anchor pair is the waypoint's nearest."""
    sim = Simulator(cached_scenario(VAL[0]))
    state = sim.reset_batch([0, 1])
    for _ in range(3):
        state, _ = sim.step(state, planner_driver(sim, state))
    plan = expert_for(sim).plan(state)
    assert plan.trajectory_xy.shape == (2, 6, 2) and plan.speed_mps.shape == (2, 6)
    nxt, _ = sim.step(state, plan.waypoint_xy)
    from gsdrive_sim.core.dynamics import world_to_ego

    first = world_to_ego(nxt.ego_xy_m[:, None], state.ego_xy_m, state.ego_yaw_rad)[:, 0]
    torch.testing.assert_close(plan.trajectory_xy[:, 0], first)
    assert torch.equal(plan.action_xy, sim.nearest_action(plan.waypoint_xy))
    # Forward, about the speed it drives at, and the state is untouched.
    assert bool((plan.trajectory_xy[:, -1, 0] > plan.trajectory_xy[:, 0, 0]).all())
    again = expert_for(sim).plan(state)
    assert torch.equal(again.trajectory_xy, plan.trajectory_xy)


def test_brakes_for_a_stopped_car_ahead() -> None:
    """An agent parked on the route 25 m ahead: the expert stops behind it; a car that holds
    its speed would not."""
    sim = Simulator(cached_scenario(VAL[0]), SimConfig(reactive_agents=True))
    state = sim.reset()
    ahead = float(state.route_s_m[0]) + 25.0 + sim.vehicle.box_offset_m
    xy = route_point(sim.world.route_line, torch.tensor([ahead, ahead + 1.0], dtype=torch.float64))
    yaw = torch.atan2(xy[1, 1] - xy[0, 1], xy[1, 0] - xy[0, 0])
    pose = state.agent_pose.clone()
    pose[0, 0] = torch.stack([xy[0, 0], xy[0, 1], yaw])
    valid = state.agent_valid.clone()
    valid[0, 0] = True
    speed = state.agent_speed_mps.clone()
    speed[0, 0] = 0.0
    state = state.replace(agent_pose=pose, agent_valid=valid, agent_speed_mps=speed)
    exp = Expert(sim)
    # The parked agent stays parked: every step it is put back.
    for _ in range(30):
        state, out = sim.step(state, exp.waypoint(state))
        assert not bool(out.info.collided_dynamic[0])
        state = state.replace(agent_pose=pose, agent_speed_mps=speed, agent_valid=valid)
    assert float(state.ego_speed_mps[0]) < 0.5
    gap = ahead - float(state.route_s_m[0])
    assert 2.0 < gap < 15.0, gap


def test_perturbed_start_never_starts_inside_something() -> None:
    """Draws toward a parked-car row are shrunk until the start is clear; the draws stay
    within their ranges and are deterministic in the generator."""
    ranges = PerturbationRanges()
    p = draw_start_perturbations(64, np.random.default_rng(0), ranges)
    q = draw_start_perturbations(64, np.random.default_rng(0), ranges)
    assert all(torch.equal(a, b) for a, b in zip(p, q, strict=True))
    assert float(p.lateral_m.abs().max()) <= 2.0 and float(p.yaw_rad.abs().max()) <= 0.3
    assert 0.5 <= float(p.speed_scale.min()) and float(p.speed_scale.max()) <= 1.3
    assert int(p.time_shift_steps.abs().max()) <= 3
    from gsdrive_sim.core.perturb import _start_blocked

    for seed in VAL[:6]:
        sim = Simulator(cached_scenario(seed))
        state = perturb_start(sim, sim.reset_batch(list(range(64))), p)
        assert not bool(_start_blocked(sim, state, 0.0, 0.0).any()), seed
        # A late start keeps its shift unless it was blocked (then it starts on time).
        late = (-p.time_shift_steps).clamp_min(0)
        assert bool(((state.step == late) | (state.step == 0)).all())


def test_perturb_start_refuses_bad_input() -> None:
    sim = Simulator(cached_scenario(VAL[0]))
    state = sim.reset_batch([0, 1])
    with pytest.raises(ValueError, match='elements for a batch of 2'):
        perturb_start(
            sim, state, StartPerturbation(_one(0.0), _one(0.0), _one(1.0), _one(0, torch.int64))
        )
    moved, _ = sim.step(state, planner_driver(sim, state))
    p = draw_start_perturbations(2, np.random.default_rng(0))
    with pytest.raises(ValueError, match='fresh states'):
        perturb_start(sim, moved, p)
    with pytest.raises(ValueError, match='speed_scale'):
        PerturbationRanges(speed_scale=(1.2, 0.8))
    with pytest.raises(ValueError):
        ExpertConfig(prediction_times_s=(-1.0,))
    with pytest.raises(ValueError):
        DeviationSchedule(probability=1.5)


def test_deviator_pushes_within_its_schedule() -> None:
    wp = torch.tensor([[4.0, 0.0]] * 8, dtype=torch.float64)
    off = Deviator(DeviationSchedule(probability=0.0), 8, np.random.default_rng(0))
    same, active = off(wp)
    assert torch.equal(same, wp) and not active.any()
    dev = Deviator(
        DeviationSchedule(
            probability=1.0, min_steps=2, max_steps=2, lateral_m=0.5, speed_scale=(0.8, 0.9)
        ),
        8,
        np.random.default_rng(1),
    )
    first, a1 = dev(wp)
    second, a2 = dev(wp)
    assert a1.all() and a2.all()
    torch.testing.assert_close(first, second)  # a deviation holds for its steps
    assert float((first[:, 1]).abs().max()) <= 0.5 and float(first[:, 1].abs().min()) > 0
    assert bool(((first[:, 0] >= 3.2 - 1e-9) & (first[:, 0] <= 3.6 + 1e-9)).all())
    with pytest.raises(ValueError, match='deviator of 8'):
        dev(wp[:3])
