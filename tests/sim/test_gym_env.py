"""The gymnasium env: the checker in both observation modes, spaces, an episode, vector env."""

from __future__ import annotations

import numpy as np
import pytest
from _sim_helpers import SMALL as CFG
from gymnasium.utils.env_checker import check_env

from gsdrive_sim.core.gym_env import GSDriveEnv, make_vector_env
from gsdrive_sim.core.sim import SimConfig


def test_check_env_state_mode() -> None:
    env = GSDriveEnv(seeds=[3], scenario_config=CFG, observation_mode='state')
    check_env(env, skip_render_check=True)


def test_check_env_camera_mode_and_render() -> None:
    env = GSDriveEnv(
        seeds=[3],
        scenario_config=CFG,
        image_size=(64, 32),
        sim_config=SimConfig(scene_n_gaussians=5_000),
        render_mode='rgb_array',
    )
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs['images'].shape == (6, 32, 64, 3) and obs['images'].dtype == np.uint8
    assert info['scenario_seed'] == 3
    frame = env.render()
    assert frame.shape == (64, 192, 3)


def test_episode_runs_to_an_end_and_reports_terms() -> None:
    env = GSDriveEnv(seeds=[3], scenario_config=CFG, observation_mode='state')
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    grid = env.sim_config.anchor_grid
    ix, iy = grid.nearest(np.array(8.0), np.array(0.0))
    action = np.array([int(ix), int(iy)])
    for _ in range(200):
        obs, reward, terminated, truncated, info = env.step(action)
        assert np.isfinite(reward)
        terms = sum(v for k, v in info.items() if k.startswith('reward/'))
        assert terms == pytest.approx(reward)
        if terminated or truncated:
            break
    assert terminated or truncated
    with pytest.raises(ValueError, match='action'):
        env.step(np.array([grid.num_x, 0]))


def test_vector_env_steps_a_batch_of_scenes() -> None:
    envs = make_vector_env(
        2, seeds=[3, 4], scenario_config=CFG, observation_mode='state', cache_size=2
    )
    obs, infos = envs.reset(seed=5)
    assert obs['ego'].shape == (2, 2)
    obs, rewards, term, trunc, infos = envs.step(np.array([[6, 4], [6, 4]]))
    assert rewards.shape == (2,) and term.shape == (2,)
    envs.close()
