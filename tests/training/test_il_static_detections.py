"""An episode recorded with static obstacles gives the IL reader the in-process observation."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from gsdrive_msgs_py.core import STATIC_TRACK_ID_BASE
from gsdrive_policy.core.config import PolicyConfig, get_config
from gsdrive_policy.core.observation import observation_from_core
from gsdrive_sim.core.procedural import StreetConfig
from gsdrive_sim.core.scenario import ScenarioConfig, cached_scenario
from gsdrive_sim.core.sim import SimConfig, Simulator
from gsdrive_sim.ros.record_scenario import record_scenario
from training.data import DatasetConfig, episode_samples

SEED = 3  # parked cars, a barrier and cones within range of the start


def _static_only(cfg: PolicyConfig) -> PolicyConfig:
    """`cfg` seeing static detections but no road edges (episodes do not record them)."""
    return dataclasses.replace(cfg, fusion=dataclasses.replace(
        cfg.fusion, use_static_detections=True, use_road_edges=False))


def test_il_samples_see_the_static_detections_as_in_process(tmp_path: Path) -> None:
    path = tmp_path / 'ep.mcap'
    street = ScenarioConfig(street=StreetConfig(n_gaussians=8_000))
    record_scenario(SEED, path, 64, 32, scenario_config=street,
                    sim_config=SimConfig(scene_n_gaussians=5_000), max_steps=8,
                    lidar_stride=0)
    sample = episode_samples(path, DatasetConfig(image_width=0, image_height=0))[0]
    sim = Simulator(cached_scenario(SEED, street))
    state = sim.reset(0)
    n_static = int((sample.detections.track_id >= STATIC_TRACK_ID_BASE).sum())
    assert n_static >= 10
    old = get_config('image_free')
    for cfg in (old, _static_only(old)):
        recorded = observation_from_core(None, None, sample.ego, sample.route,
                                         sample.detections, cfg)
        live = observation_from_core(None, None, sim.ego_state(state), sim.route(state),
                                     sim.detections(state), cfg)
        assert torch.equal(recorded.detections, live.detections)
        assert torch.equal(recorded.route, live.route)
        assert recorded.detections.shape[1] == len(sample.detections) - (
            0 if cfg.fusion.use_static_detections else n_static)
    # The recorded route has no edges yet (no edge topics in episodes): a road-edge
    # config says so instead of training blind.
    assert not sample.route.has_edges
    with pytest.raises(ValueError, match='no road edges'):
        observation_from_core(None, None, sample.ego, sample.route, sample.detections,
                              get_config('image_free_map'))
