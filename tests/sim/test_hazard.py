"""Hazard scenes: their splits, determinism in the seed, every kind, the hazard agent kept,
the street rebuilt from its street seed, and solvability (the expert completes them, a
constant-velocity driver does not)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _sim_helpers import SMALL, SMALL_STREET

from gsdrive_sim.core import drive
from gsdrive_sim.core.drive import constant_velocity_driver, expert_driver
from gsdrive_sim.core.hazard import (
    HAZARD_KINDS,
    HAZARD_SPLITS,
    HazardConfig,
    hazard_kind,
    polyline_crossing,
    street_seed,
)
from gsdrive_sim.core.scenario import (
    SPLITS,
    cached_scenario,
    make_scenario,
    split_of,
    split_seeds,
)
from training.hazard_check import hazard_check

# One validation seed per kind (HAZARD_KINDS[seed % 4]).
VAL = tuple(range(40_000, 40_004))


def test_hazard_splits_are_their_own() -> None:
    assert set(HAZARD_SPLITS) <= set(SPLITS)
    ordinary = set().union(*(split_seeds(s) for s in ('train', 'val', 'test')))
    seen: set[int] = set()
    for name, (lo, hi) in HAZARD_SPLITS.items():
        seeds = set(split_seeds(name))
        assert not seeds & ordinary and not seeds & seen
        seen |= seeds
        assert split_of(lo) == name == split_of(hi - 1) and split_of(hi) != name
    assert len(split_seeds('hazard_train')) == 600 and len(split_seeds('hazard_val')) == 200
    assert len(split_seeds('hazard_test')) == 200
    assert [hazard_kind(s) for s in VAL] == list(HAZARD_KINDS)
    assert hazard_kind(0) is None and hazard_kind(20_000) is None
    # The sim node's scenario_seed parameter is an int in [0, 2^31 - 1].
    assert max(hi for _, hi in HAZARD_SPLITS.values()) < 2**31 - 1


def test_hazard_scene_is_deterministic_in_its_seed() -> None:
    a = make_scenario(VAL[0], SMALL)
    b = make_scenario(VAL[0], SMALL)
    for name in (
        'log_pose',
        'log_speed_mps',
        'log_valid',
        'log_s_m',
        'ego_log',
        'route_xy',
        'agent_sizes',
        'agent_desired_speed_mps',
    ):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert all(np.array_equal(p, q) for p, q in zip(a.agent_paths, b.agent_paths, strict=True))
    assert (a.goal_s_m, a.time_limit_steps, a.hazard, a.street_seed, a.config) == (
        b.goal_s_m,
        b.time_limit_steps,
        b.hazard,
        b.street_seed,
        b.config,
    )
    c = make_scenario(VAL[0] + 4, SMALL)  # the same kind, another scene
    assert c.hazard == a.hazard and not np.array_equal(a.ego_log[:3], c.ego_log[:3])


def test_a_seed_whose_first_streets_fit_nothing_takes_a_later_street() -> None:
    """hazard_train 30100 (a cut-in): none of the first `street_attempts` streets has room for
    the hazard, so later ones are tried (it used to raise, mid-way through an RL run)."""
    first = {street_seed(30100, a) for a in range(HazardConfig().street_attempts)}
    s = make_scenario(30100)
    assert s.hazard == 'cut_in'
    assert s.street_seed not in first


@pytest.mark.parametrize('seed', VAL)
def test_every_kind_has_its_hazard_agent(seed: int) -> None:
    sc = cached_scenario(seed, SMALL)
    kind = HAZARD_KINDS[seed % 4]
    assert sc.hazard == kind and sc.split == 'hazard_val'
    # Kept by the safety pass (it may leave the map later, at the end of its path).
    assert 0 not in sc.removed_agents and sc.log_valid[:10, 0].all()
    path = sc.agent_paths[0]
    # Actor 0 meets the ego's route: on it ahead (stopped, slow), merging into it, crossing it.
    if kind in ('stopped_vehicle', 'slow_leader'):
        np.testing.assert_allclose(path, sc.route_xy)
        assert sc.log_s_m[0, 0] > sc.route_start_s_m
        assert sc.log_speed_mps[: sc.time_limit_steps, 0].max() < sc.ego_desired_speed_mps
    elif kind == 'cut_in':
        last = int(np.flatnonzero(sc.log_valid[:, 0])[-1])
        d0 = np.linalg.norm(sc.route_xy - sc.log_pose[0, 0, :2], axis=1).min()
        d1 = np.linalg.norm(sc.route_xy - sc.log_pose[last, 0, :2], axis=1).min()
        assert d0 > 2.0 and d1 < 0.5  # from the neighbour lane into the ego's
    else:
        assert polyline_crossing(sc.route_xy, path) is not None
    if kind == 'stopped_vehicle':
        assert sc.log_speed_mps[0, 0] == 0.0


def test_the_street_is_rebuilt_from_the_street_seed() -> None:
    # Seed 40000's first street has no lane to cut in from: its street is a later draw.
    sc = cached_scenario(VAL[0], SMALL)
    assert sc.street_seed is not None and sc.street_seed != sc.seed
    assert sc.config.street.layout in ('straight', 'curve')
    scene = sc.build_scene(n_gaussians=5_000)  # raises if the actors do not match
    np.testing.assert_allclose(scene.road_map.obstacles, sc.road_map.obstacles)
    assert len(scene.road_map.lanes) == len(sc.road_map.lanes)


def test_hazard_config_validates() -> None:
    with pytest.raises(ValueError, match='street_attempts'):
        HazardConfig(street_attempts=0)
    with pytest.raises(ValueError, match='slow_gap_m'):
        HazardConfig(slow_gap_m=(5.0, 1.0))
    with pytest.raises(ValueError, match='n_actors'):
        make_scenario(
            VAL[0],
            dataclasses.replace(SMALL, street=dataclasses.replace(SMALL_STREET, n_actors=0)),
        )


def test_hazards_are_solvable_and_hard_for_constant_velocity() -> None:
    drivers = {'expert': expert_driver, 'constant_velocity': constant_velocity_driver}
    if hasattr(drive, 'planner_driver'):
        drivers['planner'] = drive.planner_driver
    report = hazard_check(VAL, drivers, scenario_config=SMALL)
    sr = report['sr']
    for mode in ('log_replay', 'reactive'):
        assert sr['expert'][mode]['all'] == 1.0, report['failures']['expert']
        assert sr['constant_velocity'][mode]['all'] <= 0.25, report['outcomes']
        if 'planner' in sr:
            assert sr['planner'][mode]['all'] == 1.0, report['failures']['planner']
    assert set(report['kinds'].values()) == set(HAZARD_KINDS)
    assert report['n']['expert']['all']['all'] == 2 * len(VAL)
