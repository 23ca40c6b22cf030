"""Observation from the shared core types: resize + K, frames, route resampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core import EGO_FRAME, WORLD_FRAME, Detections, EgoState, Route, nuscenes_rig
from gsdrive_policy.core.agents import AGENT_CATEGORIES, DETECTION_FIELDS, category_index
from gsdrive_policy.core.config import get_config, small_config
from gsdrive_policy.core.observation import (
    detections_in_ego_frame,
    observation_from_core,
    route_in_ego_frame,
)
from gsdrive_policy.core.policy import GSDrivePolicy


def _ego() -> EgoState:
    return EgoState(0, x_m=10.0, y_m=2.0, yaw_rad=math.pi / 2, speed_mps=4.0, yaw_rate_rps=0.1)


def test_route_in_ego_frame() -> None:
    # World route along +y through x = 10; the ego at (10, 2) faces +y: route = ego x axis.
    route = Route(0, np.array([[10.0, -5.0], [10.0, 50.0]]))
    pts = route_in_ego_frame(route, _ego(), 5, 4.0)
    np.testing.assert_allclose(pts, [[0, 0], [4, 0], [8, 0], [12, 0], [16, 0]], atol=1e-9)
    short = route_in_ego_frame(Route(0, np.array([[10.0, 0.0], [10.0, 8.0]])), _ego(), 4, 4.0)
    np.testing.assert_allclose(short[:, 0], [0.0, 4.0, 6.0, 6.0], atol=1e-9)  # ends repeat
    with pytest.raises(ValueError, match='route must be in'):
        route_in_ego_frame(
            Route(0, np.zeros((2, 2)) + [[0, 0], [1, 0]], frame_id=EGO_FRAME), _ego(), 4, 4.0
        )


def test_detections_world_to_ego_and_nearest_first() -> None:
    det = Detections(
        0,
        frame_id=WORLD_FRAME,
        center_m=np.array([[10.0, 30.0, 0.5], [10.0, 7.0, 0.5]]),
        size_m=np.array([[4.5, 1.9, 1.6]] * 2),
        yaw_rad=np.array([math.pi / 2, 0]),
        velocity_mps=np.array([[0.0, 5.0, 0.0], [1.0, 0.0, 0.0]]),
        category=('car', 'parked_car'),
        track_id=np.array([1, 2]),
        score=np.array([1.0, 0.5]),
    )
    rows = detections_in_ego_frame(det, _ego(), max_agents=8)
    f = {name: i for i, name in enumerate(DETECTION_FIELDS)}
    np.testing.assert_allclose(rows[:, f['x_m']], [5.0, 28.0], atol=1e-5)  # nearest first
    np.testing.assert_allclose(rows[:, f['y_m']], [0.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(rows[1, [f['cos_yaw'], f['sin_yaw']]], [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(rows[1, [f['vx_mps'], f['vy_mps']]], [5.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(rows[0, [f['vx_mps'], f['vy_mps']]], [0.0, -1.0], atol=1e-5)
    assert rows[0, f['is_car']] == 1.0  # 'parked_car' is a car
    assert category_index('zeppelin') == len(AGENT_CATEGORIES) - 1
    assert detections_in_ego_frame(det, _ego(), max_agents=1).shape[0] == 1
    assert detections_in_ego_frame(None, _ego(), 8).shape == (0, len(DETECTION_FIELDS))
    with pytest.raises(ValueError, match='detections must be in'):
        detections_in_ego_frame(
            Detections(
                0,
                frame_id='odom',
                center_m=np.zeros((1, 3)),
                size_m=np.ones((1, 3)),
                yaw_rad=[0.0],
                velocity_mps=np.zeros((1, 3)),
                category=('car',),
                track_id=[0],
                score=[1.0],
            ),
            _ego(),
            8,
        )


def test_observation_from_core_resizes_and_scales_k() -> None:
    cfg = small_config()
    rig = nuscenes_rig(448, 256)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (256, 448, 3), dtype=np.uint8) for _ in range(6)]
    route = Route(0, np.array([[10.0, -5.0], [10.0, 80.0]]))
    obs = observation_from_core(images, rig, _ego(), route, None, cfg)
    assert obs.images.shape == (1, 6, 3, 64, 112)
    assert 0.0 <= float(obs.images.min()) and float(obs.images.max()) <= 1.0
    np.testing.assert_allclose(obs.K[0].numpy(), rig.scaled(112, 64).K, rtol=1e-6)
    assert obs.detections.shape == (1, 0, len(DETECTION_FIELDS))
    torch.testing.assert_close(obs.ego, torch.tensor([[4.0, 0.1]]))
    assert obs.route.shape == (1, cfg.fusion.route_points, 2)
    out = GSDrivePolicy(cfg).act(obs)  # runs end to end with no detections
    assert out.trajectories.shape == (1, cfg.flow.num_modes, 6, 2)
    with pytest.raises(ValueError, match='uint8'):
        observation_from_core(
            [im.astype(np.float32) for im in images], rig, _ego(), route, None, cfg
        )
    free = observation_from_core(None, None, _ego(), route, None, get_config('image_free'))
    assert free.images is None
