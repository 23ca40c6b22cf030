"""Scenarios: determinism, cheap generation, disjoint splits, the road map without
Gaussians, an expert that drives its whole log cleanly, reactive agents that yield."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from _sim_helpers import SMALL_STREET, scenario

from gsdrive_sim.core.procedural import build_street
from gsdrive_sim.core.scenario import (
    SPLITS,
    ScenarioConfig,
    make_scenario,
    split_of,
    split_seeds,
    street_road_map,
)
from gsdrive_sim.core.sim import SimConfig, Simulator


def test_deterministic_from_the_seed_and_cheap(monkeypatch: pytest.MonkeyPatch) -> None:
    import gsdrive_sim.core.scenario as scenario_module

    def no_gaussians(*args: object, **kwargs: object) -> None:
        raise AssertionError('make_scenario must not build the Gaussian street')

    # Cheap because it plans the road map only: building the Gaussians would fail here.
    monkeypatch.setattr(scenario_module, 'build_street', no_gaussians)
    a = make_scenario(21, ScenarioConfig(street=SMALL_STREET))
    b = make_scenario(21, ScenarioConfig(street=SMALL_STREET))
    for name in ('log_pose', 'log_speed_mps', 'log_valid', 'ego_log', 'route_xy', 'agent_sizes'):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.goal_s_m == b.goal_s_m and a.time_limit_steps == b.time_limit_steps
    c = make_scenario(22, ScenarioConfig(street=SMALL_STREET))
    assert not np.array_equal(a.ego_log[:3], c.ego_log[:3])
    assert a.log_steps >= a.time_limit_steps + a.config.log_padding_steps


def test_splits_are_disjoint_and_sized_like_the_paper() -> None:
    train, test = set(split_seeds('train')), set(split_seeds('test'))
    val = set(split_seeds('val'))
    assert len(train) == 600 and len(test) == 200 and len(val) == 200
    assert not train & test and not train & val and not val & test
    assert split_of(0) == 'train' and split_of(10_000) == 'test' and split_of(5000) is None
    assert split_of(20_000) == 'val'
    assert set(SPLITS) == {'train', 'val', 'test', 'hazard_train', 'hazard_val', 'hazard_test'}
    with pytest.raises(ValueError, match='split'):
        split_seeds('dev')


def test_road_map_and_actor_sizes_match_the_built_scene() -> None:
    road_map, sizes, cats = street_road_map(4, SMALL_STREET)
    scene = build_street(4, dataclasses.replace(SMALL_STREET, n_gaussians=5_000))
    np.testing.assert_allclose(sizes, scene.actor_sizes().numpy())
    assert cats == tuple(a.category for a in scene.actors)
    np.testing.assert_allclose(road_map.obstacles, scene.road_map.obstacles)
    assert len(road_map.lanes) == len(scene.road_map.lanes)
    assert scene.num_actors == scenario(4).num_agents


@pytest.mark.parametrize('seed', [0, 4, 10_003])
def test_expert_drives_its_whole_log_without_collision_or_off_road(seed: int) -> None:
    sc = scenario(seed)
    sim = Simulator(sc, SimConfig())
    state = sim.reset(0)
    steps = 0
    while not bool(state.done[0]):
        state, out = sim.step(state, sim.expert_waypoint(state))
        steps += 1
        info = out.info
        assert not bool(info.collided_dynamic[0]), f'step {steps}: hit an agent'
        assert not bool(info.collided_static[0]), f'step {steps}: hit an obstacle'
        assert not bool(info.off_road[0]), f'step {steps}: off road'
    assert bool(out.info.route_complete[0]) or bool(out.info.time_limit[0])
    assert steps >= min(sc.expert_steps, 10)
    assert float(torch.as_tensor(sc.log_speed_mps).max()) > 1.0  # agents move


def test_reactive_agents_yield_to_a_stopped_ego() -> None:
    # Seed 2: in the log a car behind the ego runs into it when the ego stops.
    stop = torch.zeros(1, 2, dtype=torch.float64)
    hits = {}
    for reactive in (False, True):
        sim = Simulator(scenario(2, reactive), SimConfig())
        state, hit = sim.reset(0), False
        while not bool(state.done[0]):
            state, out = sim.step(state, stop)
            hit |= bool(out.info.collided_dynamic[0])
        hits[reactive] = hit
    assert hits == {False: True, True: False}


def test_config_validates() -> None:
    with pytest.raises(ValueError, match='lane_change_prob'):
        ScenarioConfig(lane_change_prob=2.0)
    with pytest.raises(ValueError, match='seed'):
        make_scenario(-1)
