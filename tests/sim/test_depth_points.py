"""Depth points: a rig render's depth back-projected into the ego frame (the pseudo-LiDAR
the scenario recorder writes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core import nuscenes_rig
from gsdrive_msgs_py.core.episode import EpisodeReader
from gsdrive_sim.core.render import RenderOutput
from gsdrive_sim.core.render_rig import depth_points


def test_constant_depth_plane_back_projects_onto_each_cameras_ray() -> None:
    rig = nuscenes_rig(32, 16)
    c, h, w = len(rig), 16, 32
    alpha = torch.ones(c, h, w)
    alpha[:, :8] = 0.5  # the upper half is "sky": below min_alpha
    depth = 10.0 * alpha  # expected depth is alpha-weighted: the surface is at 10 m
    out = RenderOutput(torch.zeros(c, h, w, 3), depth, alpha)
    pts = depth_points(out, rig, stride=4, min_alpha=0.9).double().numpy()
    per_cam = (8 // 4) * (32 // 4)
    assert pts.shape == (c * per_cam, 3)
    for i, cam in enumerate(rig.cameras):
        p = pts[i * per_cam : (i + 1) * per_cam]
        T_ce = np.linalg.inv(cam.T_ego_camera)
        p_cam = p @ T_ce[:3, :3].T + T_ce[:3, 3]
        assert np.allclose(p_cam[:, 2], 10.0, atol=1e-5)
        uv = p_cam @ cam.intrinsics.K.T
        u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        assert np.allclose(np.unique(np.round(u, 4)), np.arange(2, 32, 4) + 0.5)
        assert np.allclose(np.unique(np.round(v, 4)), [10.5, 14.5])
    far = depth_points(out, rig, stride=4, max_range_m=5.0)
    assert far.shape == (0, 3)
    with pytest.raises(ValueError, match='stride'):
        depth_points(out, rig, stride=0)
    with pytest.raises(ValueError, match='cameras'):
        depth_points(RenderOutput(out.color[:2], depth[:2], alpha[:2]), rig)


def test_recorded_scenario_points_lie_on_the_scene(tmp_path: Path) -> None:
    from gsdrive_sim.core.sim import SimConfig
    from gsdrive_sim.ros.record_scenario import record_scenario

    path = tmp_path / 'sim.mcap'
    record_scenario(
        0, path, 64, 32, sim_config=SimConfig(scene_n_gaussians=5_000), max_steps=2, lidar_stride=2
    )
    frames = list(EpisodeReader(path))
    assert len(frames) == 3
    for f in frames:
        assert f.points is not None and f.points.shape[0] > 500
        # The road at z = 0 is the lowest surface, and a good share of what the cameras see
        # (3DGS expected depth sits up to ~0.3 m off a flat road at grazing angles: the
        # Gaussians' centres, not the ray's hit, are blended).
        z = f.points[:, 2]
        assert z.min() > -0.3 and (np.abs(z) < 0.5).mean() > 0.08, (z.min(), z)
        assert np.linalg.norm(f.points[:, :2], axis=1).max() <= 80.0 + 3.0
    none = tmp_path / 'none.mcap'
    record_scenario(
        0, none, 64, 32, sim_config=SimConfig(scene_n_gaussians=5_000), max_steps=1, lidar_stride=0
    )
    assert all(f.points is None for f in EpisodeReader(none))
