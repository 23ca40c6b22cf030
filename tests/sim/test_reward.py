"""Base reward terms on hand-computed cases, and the orderings the reward must keep on real
scenarios: driving beats standing still, finishing beats dawdling, leaving the lane or
facing the wrong way costs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _sim_helpers import scenario

from gsdrive_sim.core.drive import (
    expert_driver,
    run_episodes,
    scaled_expert_driver,
    stop_driver,
)
from gsdrive_sim.core.reward import RewardConfig, RouteEvents, base_reward
from gsdrive_sim.core.sim import SimConfig, Simulator


def _t(*v: float) -> torch.Tensor:
    return torch.tensor(v, dtype=torch.float64)


def _b(*v: bool) -> torch.Tensor:
    return torch.tensor(v, dtype=torch.bool)


def _route(
    lateral: list[float], heading: list[float], complete: list[bool], left: list[float]
) -> RouteEvents:
    return RouteEvents(_t(*lateral), _t(*heading), _b(*complete), _t(*left))


def test_terms_by_hand() -> None:
    cfg = RewardConfig(
        survival_bonus=1.0,
        progress_per_m=0.1,
        completion_bonus=2.0,
        collision_penalty=5.0,
        off_road_penalty=3.0,
        off_route_penalty=4.0,
        max_deviation_m=5.0,
        wrong_way_rad=1.5,
        deviation_penalty_per_m=0.5,
        deviation_free_m=1.0,
        heading_penalty_per_rad=2.0,
        heading_free_rad=0.25,
        accel_penalty_per_mps2=0.5,
        comfortable_accel_mps2=2.0,
        jerk_penalty_per_mps3=0.25,
        comfortable_jerk_mps3=4.0,
    )
    accel = torch.tensor(
        [[0.0, 0.0], [3.0, 4.0], [0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0]],
        dtype=torch.float64,
    )
    prev = torch.tensor(
        [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [-2.0, 0.0], [0.0, 0.0], [0.0, 0.0]],
        dtype=torch.float64,
    )
    route = _route(
        [0.5, 0.0, -2.0, 0.0, 6.0, 0.0],
        [0.0, 0.0, 0.75, 0.0, 0.0, 3.0],
        [True, True, False, False, False, False],
        [4.0, 4.0, 3.0, 0.0, 1.0, 1.0],
    )
    terms, jerk = base_reward(
        _t(5.0, 2.0, -1.0, 0.0, 1.0, 1.0),
        _b(False, True, False, False, False, False),
        _b(False, False, True, False, False, False),
        _b(False, False, False, True, False, False),
        route,
        accel,
        prev,
        0.5,
        cfg,
    )
    # Element 4 is 6 m off the route (> 5: off_route), element 5 faces backwards (> 1.5).
    assert terms.survival.tolist() == [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert terms.progress.tolist() == pytest.approx([0.5, 0.2, -0.1, 0.0, 0.1, 0.1])
    # Completion only when safe: bonus 2 + survival 1 x 4 steps left; element 1 collided.
    assert terms.completion.tolist() == [6.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert terms.collision_dynamic.tolist() == [0.0, -5.0, 0.0, 0.0, 0.0, 0.0]
    assert terms.collision_static.tolist() == [0.0, 0.0, -5.0, 0.0, 0.0, 0.0]
    assert terms.off_road.tolist() == [0.0, 0.0, 0.0, -3.0, 0.0, 0.0]
    assert terms.off_route.tolist() == [0.0, 0.0, 0.0, 0.0, -4.0, -4.0]
    # |lateral| - 1 m at 0.5 per m; |heading| - 0.25 rad at 2 per rad.
    assert terms.deviation.tolist() == pytest.approx([0.0, 0.0, -0.5, 0.0, -2.5, 0.0])
    assert terms.heading.tolist() == pytest.approx([0.0, 0.0, -1.0, 0.0, 0.0, -5.5])
    # |a| = 5 -> 0.5 * (5 - 2); jerk |(3, 4)| / 0.5 = 10 -> 0.25 * (10 - 4).
    assert terms.comfort_accel.tolist() == pytest.approx([0.0, -1.5, 0.0, 0.0, 0.0, 0.0])
    assert jerk.tolist() == pytest.approx([0.0, 10.0, 0.0, 6.0, 0.0, 0.0])
    assert terms.comfort_jerk.tolist() == pytest.approx([0.0, -1.5, 0.0, -0.5, 0.0, 0.0])
    total = terms.total()
    assert total.tolist() == pytest.approx([7.5, -7.8, -6.6, -3.5, -6.4, -9.4])
    masked = terms.masked(_b(True, False, True, True, True, True))
    assert masked.total().tolist() == pytest.approx([7.5, 0.0, -6.6, -3.5, -6.4, -9.4])


def test_config_validates() -> None:
    with pytest.raises(ValueError, match='collision_penalty'):
        RewardConfig(collision_penalty=-1.0)
    with pytest.raises(ValueError, match='progress_per_m'):
        RewardConfig(progress_per_m=float('nan'))
    with pytest.raises(ValueError, match='max_deviation_m'):
        RewardConfig(max_deviation_m=0.0)


# Validation seeds, both agent modes: the orderings must hold on scenes nobody tuned on.
SEEDS = (20_000, 20_001, 20_002, 20_003)


@pytest.mark.parametrize('reactive', [False, True], ids=['log', 'reactive'])
def test_standing_still_earns_at_most_a_quarter_of_the_expert(reactive: bool) -> None:
    ratios = []
    for seed in SEEDS:
        sim = Simulator(scenario(seed, reactive), SimConfig())
        expert = run_episodes(sim, expert_driver)[0]
        stop = run_episodes(sim, stop_driver)[0]
        assert expert.outcome == 'route_complete'
        if reactive:  # reactive agents stop behind it; replayed ones may run into it
            assert stop.outcome == 'time_limit'
        ratios.append(stop.episode_return / expert.episode_return)
    # The weights give ~0.2 per stopped step against ~1.2 per driving step plus the
    # completion bonus: the ratio is about 0.15-0.2, the bound the issue sets is 0.25.
    assert float(np.mean(ratios)) <= 0.25, ratios
    assert max(ratios) < 0.3, ratios


def test_completing_the_route_is_never_worth_less_than_dawdling() -> None:
    for seed in SEEDS:
        sim = Simulator(scenario(seed), SimConfig())
        done = run_episodes(sim, expert_driver)[0]
        assert done.outcome == 'route_complete'
        # Slow enough to reach the time limit short of the goal: survival on every step.
        for factor in (0.5, 0.7):
            slow = run_episodes(sim, scaled_expert_driver(factor))[0]
            if slow.outcome == 'time_limit':
                assert done.episode_return > slow.episode_return, (seed, factor)
    # By construction: the bonus pays every survival step left, so finishing at step t
    # earns at least what surviving to the limit would have.
    cfg = RewardConfig()
    left = torch.arange(0, 30, dtype=torch.float64)
    finish, _ = base_reward(
        torch.zeros(30),
        *([torch.zeros(30, dtype=torch.bool)] * 3),
        RouteEvents(torch.zeros(30), torch.zeros(30), torch.ones(30, dtype=torch.bool), left),
        torch.zeros(30, 2),
        torch.zeros(30, 2),
        0.5,
        cfg,
    )
    assert bool((finish.total() >= cfg.survival_bonus * (left + 1)).all())


def test_leaving_the_lane_and_facing_the_wrong_way_cost() -> None:
    sim = Simulator(scenario(SEEDS[0]), SimConfig())
    state = sim.reset_batch([0, 0, 0])
    # Element 1 starts 2 m to the left of the route, element 2 turned by 120 degrees.
    shift = 2.0 * torch.stack([-torch.sin(state.ego_yaw_rad[1]), torch.cos(state.ego_yaw_rad[1])])
    xy = state.ego_xy_m.clone()
    xy[1] += shift
    yaw = state.ego_yaw_rad.clone()
    yaw[2] += 2.0 * math.pi / 3.0
    state = state.replace(ego_xy_m=xy, ego_yaw_rad=yaw)
    wp = torch.tensor([[4.0, 0.0]] * 3, dtype=torch.float64)
    _, out = sim.step(state, wp)
    assert float(out.terms.deviation[0]) == 0.0 and float(out.terms.heading[0]) == 0.0
    assert float(out.terms.deviation[1]) < 0.0  # out of its lane: pays every step
    assert float(out.info.lateral_offset_m[1]) == pytest.approx(2.0, abs=0.3)
    assert bool(out.info.wrong_way[2]) and bool(out.terminated[2])  # facing away: ends
    assert float(out.terms.heading[2]) < 0.0 and float(out.terms.off_route[2]) < 0.0
    assert float(out.reward[1]) < float(out.reward[0])
    assert float(out.reward[2]) < float(out.reward[1])
