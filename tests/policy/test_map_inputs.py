"""The map inputs behind config flags: static detections and road edges (issue 22).

Old configs (no flags in their checkpoint) build the network they always had and see the
observation they always saw; the `_map` configs take the road edges into their route
tokens and round-trip through checkpoints.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core import STATIC_TRACK_ID_BASE, Detections, EgoState, Route
from gsdrive_policy.core.checkpoint import (
    config_from_dict,
    config_to_dict,
    load_checkpoint,
    save_checkpoint,
)
from gsdrive_policy.core.config import PolicyConfig, get_config
from gsdrive_policy.core.observation import (
    Observation,
    observation_from_core,
    synthetic_observation,
)
from gsdrive_policy.core.policy import GSDrivePolicy


def _obs(cfg: PolicyConfig, batch: int = 2) -> Observation:
    return synthetic_observation(cfg, batch, 3, torch.Generator().manual_seed(0))


def test_old_configs_keep_their_network_and_flags() -> None:
    for name in ('small', 'image_free', 'paper'):
        f = get_config(name).fusion
        assert not f.use_static_detections and not f.use_road_edges
    old = GSDrivePolicy(get_config('image_free'), seed=0)
    assert old.ego_route.route[0].in_features == 2
    # A checkpoint's config without the keys (written before they existed) loads as False.
    data = config_to_dict(get_config('image_free_map'))
    for key in ('use_static_detections', 'use_road_edges'):
        del data['fusion'][key]
    cfg = config_from_dict(PolicyConfig, data)
    assert not cfg.fusion.use_static_detections and not cfg.fusion.use_road_edges
    # The synthetic observation of an old config is what it was (no edges drawn).
    a, b = _obs(get_config('image_free')), _obs(get_config('image_free_map'))
    assert a.road_edges is None and b.road_edges is not None
    for name in ('detections', 'ego', 'route'):
        assert torch.equal(getattr(a, name), getattr(b, name))


@pytest.mark.parametrize('name', ['image_free_map', 'small_map'])
def test_map_configs_round_trip_through_checkpoints(name: str, tmp_path: Path) -> None:
    cfg = get_config(name)
    assert cfg.fusion.use_static_detections and cfg.fusion.use_road_edges
    assert config_from_dict(PolicyConfig, config_to_dict(cfg)) == cfg
    policy = GSDrivePolicy(cfg, seed=0).eval()
    save_checkpoint(tmp_path / 'map.pt', policy, step=1)
    loaded = load_checkpoint(tmp_path / 'map.pt')
    assert loaded.config == cfg
    obs = _obs(cfg, 1)
    for k, v in policy.state_dict().items():
        assert torch.equal(v, loaded.policy.state_dict()[k])
    if not cfg.use_images:
        out_a, out_b = policy.act(obs), loaded.policy.act(obs)
        assert torch.equal(out_a.logits_x, out_b.logits_x)


def test_road_edges_feed_the_route_tokens() -> None:
    cfg = get_config('image_free_map')
    policy = GSDrivePolicy(cfg, seed=0).eval()
    obs = _obs(cfg)
    base = policy.act(obs)
    moved = Observation(
        obs.images,
        obs.K,
        obs.T_ego_camera,
        obs.detections,
        obs.detection_mask,
        obs.ego,
        obs.route,
        obs.road_edges + 1.0,
    )
    assert not torch.equal(policy.act(moved).logits_x, base.logits_x)
    blind = Observation(
        obs.images, obs.K, obs.T_ego_camera, obs.detections, obs.detection_mask, obs.ego, obs.route
    )
    with pytest.raises(ValueError, match='road_edges'):
        policy.act(blind)
    with pytest.raises(ValueError, match='road_edges'):
        Observation(
            obs.images,
            obs.K,
            obs.T_ego_camera,
            obs.detections,
            obs.detection_mask,
            obs.ego,
            obs.route,
            obs.road_edges[:, :-1],
        )
    both = Observation.collate([obs, obs.repeat_interleave(2)])
    assert both.road_edges.shape == (6, cfg.fusion.route_points, 2, 2)
    # An old config ignores edges it is given.
    old = GSDrivePolicy(get_config('image_free'), seed=0).eval()
    plain = Observation(
        obs.images, obs.K, obs.T_ego_camera, obs.detections, obs.detection_mask, obs.ego, obs.route
    )
    assert torch.equal(old.act(plain).logits_x, old.act(obs).logits_x)


def test_static_rows_follow_the_flag_and_edges_need_them_on_the_route() -> None:
    ego = EgoState(0, 0.0, 0.0, 0.0, 5.0, 0.0)
    pts = np.stack([np.arange(0.0, 80.0), np.zeros(80)], axis=1)
    route = Route(0, pts, left_edge_xy=pts + (0.0, 4.0), right_edge_xy=pts - (0.0, 3.0))
    dets = Detections(
        0,
        center_m=[[5.0, 3.0, 0.7], [9.0, -2.5, 0.3], [20.0, 0.0, 0.8]],
        size_m=[[4.5, 1.9, 1.5], [0.4, 0.4, 0.7], [4.4, 1.8, 1.5]],
        yaw_rad=[0.0, 0.0, 0.0],
        velocity_mps=np.zeros((3, 3)),
        category=('car', 'cone', 'car'),
        track_id=[STATIC_TRACK_ID_BASE, STATIC_TRACK_ID_BASE + 1, 2],
        score=[1.0, 1.0, 1.0],
    )
    old = observation_from_core(None, None, ego, route, dets, get_config('image_free'))
    assert old.detections.shape[1] == 1 and old.detections[0, 0, 0] == 20.0
    new = observation_from_core(None, None, ego, route, dets, get_config('image_free_map'))
    assert new.detections[0, :, 0].tolist() == [5.0, 9.0, 20.0]
    np.testing.assert_allclose(new.road_edges[0, :, 0, 1], 4.0)
    np.testing.assert_allclose(new.road_edges[0, :, 1, 1], -3.0)
    with pytest.raises(ValueError, match='no road edges'):
        observation_from_core(None, None, ego, Route(0, pts), dets, get_config('image_free_map'))
