"""The sim node's episode session: resets that fail leave the episode as it was, and bad
seeds and probe requests get clear errors (no ROS needed)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from gsdrive_msgs_py.core import nuscenes_rig
from gsdrive_sim.core.scenario import make_scenario
from gsdrive_sim.core.session import (
    MAX_PROBE_CANDIDATES,
    MAX_PROBE_HORIZON,
    SimSession,
    SimSessionConfig,
    SimSessionError,
    parse_seed_list,
)


@pytest.fixture
def session() -> SimSession:
    s = SimSession(SimSessionConfig(scenario_seed=3), nuscenes_rig(32, 16))
    s.reset('', 0)
    s.step(np.array([4.0, 0.0]))
    return s


def _mismatched_scene_file(tmp_path: Path) -> Path:
    """A scene whose metadata names scenario 4 but whose actors are scenario 3's."""
    scene = make_scenario(3).build_scene('cpu', 5_000)
    other = make_scenario(4)
    assert other.agent_sizes.shape != make_scenario(3).agent_sizes.shape or not np.allclose(
        other.agent_sizes, make_scenario(3).agent_sizes
    )
    scene = dataclasses.replace(scene, metadata={**scene.metadata, 'seed': 4})
    path = tmp_path / 'mismatch.gsscene'
    scene.save(path)
    return path


def test_a_failed_reset_leaves_the_episode_exactly_as_it_was(
    session: SimSession, tmp_path: Path
) -> None:
    before = (session.sim, session.seed, session.state)
    snap = session.state.map(lambda t: t.clone())
    path = _mismatched_scene_file(tmp_path)
    with pytest.raises(SimSessionError, match='do not match'):
        session.reset(str(path), 5)
    with pytest.raises(SimSessionError, match='not found'):
        session.reset(str(tmp_path / 'missing.gsscene'), 5)
    assert (session.sim, session.seed, session.state) == before
    assert session.state.equal(snap)
    out = session.step(np.array([4.0, 0.0]))  # and it keeps driving the same episode
    assert out.step_index == 2


def test_seeds_outside_the_state_rng_are_refused(session: SimSession) -> None:
    with pytest.raises(SimSessionError, match=r'seed must be in \[0, 2\^63\)'):
        session.reset('', 2**63)
    with pytest.raises(SimSessionError, match='seed'):
        session.reset('', -1)
    assert session.reset('', 2**63 - 1).endswith(f'seed {2**63 - 1}')


def test_probe_requests_are_bounded(session: SimSession) -> None:
    traj = np.tile(np.array([[4.0, 0.0]]) * np.arange(1, 7)[:, None], (3, 1, 1))
    assert session.probe(traj, 6, 0.9).shape == (3,)
    with pytest.raises(SimSessionError, match=f'horizon in \\[1, {MAX_PROBE_HORIZON}\\]'):
        session.probe(traj, MAX_PROBE_HORIZON + 1, 0.9)
    with pytest.raises(SimSessionError, match='horizon'):
        session.probe(traj, 0, 0.9)
    with pytest.raises(SimSessionError, match=f'1 to {MAX_PROBE_CANDIDATES} candidates'):
        session.probe(np.zeros((MAX_PROBE_CANDIDATES + 1, 6, 2)), 6, 0.9)
    with pytest.raises(SimSessionError, match='candidates'):
        session.probe(np.zeros((6, 2)), 6, 0.9)
    while not session.done:  # drive off the road: the episode ends
        session.step(np.array([1.0, 3.0]))
    with pytest.raises(SimSessionError, match='episode has ended'):
        session.probe(traj, 6, 0.9)


def test_running_stamp_is_the_observation_an_action_may_answer(session: SimSession) -> None:
    """What the sim node's action gate is given: the current stamp while an episode runs,
    None before the first reset and after the episode's end."""
    fresh = SimSession(SimSessionConfig(scenario_seed=3), nuscenes_rig(32, 16))
    assert fresh.running_stamp_ns() is None
    assert session.running_stamp_ns() == session.stamp_ns() > 0
    while not session.done:
        session.step(np.array([1.0, 3.0]))
    assert session.running_stamp_ns() is None


@pytest.mark.parametrize('seed', [10000, 10003])
def test_braking_for_stale_actions_keeps_to_the_lane(seed: int) -> None:
    """Realtime's stop for lack of actions follows the lane: on 10000 (a curve) and 10003
    (a junction turn) braking from the first step on stops without leaving the road or
    touching a parked car, and the first stop waypoint curves the way the route does."""
    s = SimSession(SimSessionConfig(scenario_seed=seed), nuscenes_rig(32, 16))
    s.reset('', 0)
    v0 = s.ego_state().speed_mps
    wp = s.braking_waypoint()
    # The speed controller ends the step at the arc's mean speed: 1.5 m/s slower.
    assert np.hypot(*wp) == pytest.approx((v0 - 1.5) * 0.5, rel=0.02)
    import torch

    lane = s.sim.lane_keeping_waypoint(s.state, torch.tensor([5.0], dtype=torch.float64))
    assert np.sign(wp[1]) == np.sign(float(lane[0, 1])) or abs(float(lane[0, 1])) < 1e-3
    for _ in range(int(v0 / 1.5) + 2):
        out = s.step(s.braking_waypoint())
        assert not (out.off_road or out.collided_static or out.deviated), out
        if out.terminated or out.truncated:
            break
    assert not out.terminated and s.ego_state().speed_mps < 0.05
    assert np.allclose(s.braking_waypoint(), 0.0)


def test_resets_reuse_the_simulators_of_recent_scenes() -> None:
    """A reset to a procedural scene met in the last `max_cached_scenes` reuses its
    simulator (Gaussians, renderer); older ones are built again. The episode is the same."""
    s = SimSession(SimSessionConfig(scenario_seed=3, max_cached_scenes=2), nuscenes_rig(32, 16))
    s.reset('3', 1)
    first_sim, first_frame = s.sim, s.render()
    s.reset('4', 1)
    s.reset('3', 1)
    assert s.sim is first_sim
    assert all(np.array_equal(first_frame[c], s.render()[c]) for c in first_frame)
    s.reset('4', 2)
    s.reset('5', 0)  # evicts 3, the least recently used
    s.reset('3', 1)
    assert s.sim is not first_sim
    with pytest.raises(ValueError, match='max_cached_scenes'):
        SimSessionConfig(max_cached_scenes=0)


def test_seed_lists_parse_and_bad_ones_say_how_to_write_them() -> None:
    assert parse_seed_list('') == ()
    assert parse_seed_list('7') == (7,)
    assert parse_seed_list('3-5, 9,4') == (3, 4, 5, 9)  # order kept, repeats dropped
    for bad, match in (
        ('a', 'bad scene seed'),
        ('3-', 'bad scene seed'),
        ('-2', 'bad scene'),
        ('5-3', 'runs backwards'),
        ('1.5', 'bad scene seed'),
    ):
        with pytest.raises(ValueError, match=match):
            parse_seed_list(bad)


def test_preload_config_is_checked() -> None:
    with pytest.raises(ValueError, match='more than max_cached_scenes'):
        SimSessionConfig(max_cached_scenes=2, preload_scenes=(1, 2, 3))
    with pytest.raises(ValueError, match='procedural seeds'):
        SimSessionConfig(preload_scenes=(-1,))
    SimSessionConfig(max_cached_scenes=2, preload_scenes=(1, 2, 1))  # two scenes


def test_preloaded_scenes_serve_resets_without_a_build() -> None:
    """A preloaded scene's reset uses the simulator (and Gaussians) built at start-up."""
    s = SimSession(
        SimSessionConfig(preload_scenes=(3, 5), max_cached_scenes=2), nuscenes_rig(32, 16)
    )
    assert s.preload() >= 0.0
    assert not s.ready  # no episode yet
    built = dict(s._sims)
    assert sorted(built) == [3, 5]
    assert all(sim._scene is not None for sim in built.values())
    s.reset('5', 0)
    assert s.sim is built[5]
    s.reset('3', 1)
    assert s.sim is built[3]
    s.reset('4', 0)  # not preloaded: built now, and the least recently used (5) evicted
    assert s.sim is not built[5] and sorted(s._sims) == [3, 4]
