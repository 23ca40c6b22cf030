"""An episode recorded with static obstacles and road edges gives the IL reader the
in-process observation, and a `_map` policy trains on it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core import STATIC_TRACK_ID_BASE, Route, Topics
from gsdrive_msgs_py.core.episode import summary_topics
from gsdrive_policy.core.checkpoint import load_checkpoint
from gsdrive_policy.core.config import PolicyConfig, get_config
from gsdrive_policy.core.observation import observation_from_core
from gsdrive_sim.core.procedural import StreetConfig
from gsdrive_sim.core.scenario import ScenarioConfig, cached_scenario
from gsdrive_sim.core.sim import SimConfig, Simulator
from gsdrive_sim.ros.record_scenario import record_scenario
from training.data import DatasetConfig, episode_samples
from training.il import Train, train

SEED = 3  # parked cars, a barrier and cones within range of the start
STEPS = 8
STREET = ScenarioConfig(street=StreetConfig(n_gaussians=8_000))


def _static_only(cfg: PolicyConfig) -> PolicyConfig:
    """`cfg` seeing static detections but no road edges."""
    return dataclasses.replace(
        cfg,
        fusion=dataclasses.replace(cfg.fusion, use_static_detections=True, use_road_edges=False),
    )


@pytest.fixture(scope='module')
def episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp('episodes') / 'ep.mcap'
    record_scenario(
        SEED,
        path,
        64,
        32,
        scenario_config=STREET,
        sim_config=SimConfig(scene_n_gaussians=5_000),
        max_steps=STEPS,
        lidar_stride=0,
    )
    return path


def test_il_samples_see_the_static_detections_and_edges_as_in_process(episode: Path) -> None:
    t = Topics()
    assert {t.route_left_edge, t.route_right_edge} <= summary_topics(episode)
    sample = episode_samples(episode, DatasetConfig(image_width=0, image_height=0))[0]
    sim = Simulator(cached_scenario(SEED, STREET))
    state = sim.reset(0)
    n_static = int((sample.detections.track_id >= STATIC_TRACK_ID_BASE).sum())
    assert n_static >= 10
    # The recorded route is the sim's, with its road edges.
    assert sample.route == sim.route(state) and sample.route.has_edges
    np.testing.assert_array_equal(sample.route.left_edge_xy, sim.route(state).left_edge_xy)
    old = get_config('image_free')
    for cfg in (old, _static_only(old), get_config('image_free_map')):
        recorded = observation_from_core(
            None, None, sample.ego, sample.route, sample.detections, cfg
        )
        live = observation_from_core(
            None, None, sim.ego_state(state), sim.route(state), sim.detections(state), cfg
        )
        assert torch.equal(recorded.detections, live.detections)
        assert torch.equal(recorded.route, live.route)
        assert recorded.detections.shape[1] == len(sample.detections) - (
            0 if cfg.fusion.use_static_detections else n_static
        )
        if cfg.fusion.use_road_edges:
            assert torch.equal(recorded.road_edges, live.road_edges)
        else:
            assert recorded.road_edges is None
    # A route without edges (an episode recorded before the edge topics): a road-edge
    # config says so instead of training blind.
    with pytest.raises(ValueError, match='no road edges'):
        observation_from_core(
            None,
            None,
            sample.ego,
            Route(sample.route.stamp_ns, sample.route.points_xy),
            sample.detections,
            get_config('image_free_map'),
        )


def test_a_map_policy_trains_on_recorded_episodes(episode: Path, tmp_path: Path) -> None:
    """`python -m training.il train --config image_free_map` on freshly recorded episodes
    (two, as k-means wants a sample per trajectory cluster: 16)."""
    root = tmp_path / 'episodes'
    root.mkdir()
    (root / 'ep0.mcap').symlink_to(episode)
    record_scenario(
        SEED,
        root / 'ep1.mcap',
        64,
        32,
        scenario_config=STREET,
        sim_config=SimConfig(scene_n_gaussians=5_000),
        max_steps=None,
        lidar_stride=0,
        reset_seed=1,
    )
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        last = train(
            Train(
                train_episodes=root,
                out_dir=tmp_path / 'run',
                config='image_free_map',
                steps=2,
                batch_size=4,
                warmup_steps=1,
                log_every=1,
                checkpoint_every=100,
            )
        )
    finally:
        torch.set_num_threads(torch_threads)
    ck = load_checkpoint(last)
    assert ck.step == 2 and ck.config.name == 'image_free_map'
    assert ck.config.fusion.use_road_edges and np.isfinite(ck.metadata['loss']['total'])
