"""The shared definitions: camera rig, anchor grid, trajectory spec."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gsdrive_msgs_py.core import (
    ANCHOR_GRIDS,
    CAMERA_NAMES,
    DEFAULT_ANCHOR_GRID,
    RELEASE_ANCHOR_GRID,
    TRAJECTORY_SPEC,
    AnchorGrid,
    AnchorGridMismatch,
    CameraIntrinsics,
    CameraRig,
    TrajectorySpec,
    check_grid_hash,
    nuscenes_rig,
)


def test_nuscenes_rig_layout() -> None:
    rig = nuscenes_rig()
    assert rig.names == CAMERA_NAMES
    assert all(c.intrinsics.width == 448 and c.intrinsics.height == 256 for c in rig.cameras)
    assert len({c.frame_id for c in rig.cameras}) == 6
    # Optical z (viewing direction) in the ego frame, per camera.
    view = {c.name: c.T_ego_camera[:3, 2] for c in rig.cameras}
    np.testing.assert_allclose(view['front'], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(view['back'], [-1, 0, 0], atol=1e-12)
    assert view['front_left'][1] > 0.5 and view['front_right'][1] < -0.5
    assert view['back_left'][0] < 0 and view['back_left'][1] > 0
    # Image x (right) of the front camera points to ego -y, image y (down) to ego -z.
    np.testing.assert_allclose(rig['front'].T_ego_camera[:3, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(rig['front'].T_ego_camera[:3, 1], [0, 0, -1], atol=1e-12)
    # Wide back camera: shorter focal length.
    assert rig['back'].intrinsics.fx < rig['front'].intrinsics.fx
    assert rig.K.shape == (6, 3, 3) and rig.T_ego_camera.shape == (6, 4, 4)


def test_point_projects_into_the_camera_that_faces_it() -> None:
    rig = nuscenes_rig()
    p_ego = np.array([20.0, 0.0, 1.0, 1.0])  # 20 m ahead
    cam = rig['front']
    p_cam = np.linalg.inv(cam.T_ego_camera) @ p_ego
    uv = cam.intrinsics.K @ (p_cam[:3] / p_cam[2])
    assert p_cam[2] > 0
    assert abs(uv[0] - 224) < 1e-6 and uv[1] > 128  # centred, slightly below the horizon


def test_intrinsics_scale_and_validation() -> None:
    intr = CameraIntrinsics.from_hfov(448, 256, math.radians(70))
    half = intr.scaled(224, 128)
    assert half.fx == pytest.approx(intr.fx / 2) and half.cx == 112 and half.cy == 64
    assert CameraIntrinsics.from_K(intr.K, 448, 256) == intr
    with pytest.raises(ValueError, match='positive'):
        CameraIntrinsics(0, 10, 1, 1, 0, 0)
    with pytest.raises(ValueError, match='finite'):
        CameraIntrinsics(10, 10, float('nan'), 1, 0, 0)
    with pytest.raises(ValueError, match='skew'):
        CameraIntrinsics.from_K(np.array([[1, 0.5, 0], [0, 1, 0], [0, 0, 1.0]]), 4, 4)


def test_rig_yaml_round_trip_and_digest(tmp_path) -> None:
    rig = nuscenes_rig()
    path = tmp_path / 'calib.yaml'
    rig.save_yaml(path)
    back = CameraRig.load_yaml(path)
    assert back == rig
    assert back.digest() == rig.digest()
    assert rig.scaled(224, 128).digest() != rig.digest()
    (tmp_path / 'bad.yaml').write_text('cameras: [{name: front}]')
    with pytest.raises(ValueError, match='malformed camera rig'):
        CameraRig.load_yaml(tmp_path / 'bad.yaml')
    (tmp_path / 'list.yaml').write_text('- 1\n- 2\n')
    with pytest.raises(ValueError, match='not a mapping'):
        CameraRig.load_yaml(tmp_path / 'list.yaml')


def test_rig_rejects_bad_extrinsics_and_duplicates() -> None:
    rig = nuscenes_rig()
    cam = rig['front']
    bad = np.array(cam.T_ego_camera)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match='orthonormal'):
        type(cam)(cam.name, cam.frame_id, cam.intrinsics, bad)
    with pytest.raises(ValueError, match='unique'):
        CameraRig((cam, cam))
    with pytest.raises(KeyError, match='no camera'):
        rig['roof']


def test_default_grid_can_drive_straight_and_hold_any_speed() -> None:
    g = DEFAULT_ANCHOR_GRID
    assert (g.num_x, g.num_y) == (121, 61)
    assert g.spacing_x_m == pytest.approx(0.1) and g.spacing_y_m == pytest.approx(0.1)
    # Straight ahead (y = 0) and standing still (x = 0) are anchors, not rounding errors.
    assert np.abs(g.anchors_y).min() < 1e-12 and np.abs(g.anchors_x).min() < 1e-12
    # Holding any speed from 0 to the vehicle's 22 m/s: the waypoint v dt is within half
    # a spacing (0.05 m, i.e. 0.1 m/s of mean speed) of an anchor.
    speeds = np.linspace(0.0, 22.0, 441)
    ix, iy = g.nearest(speeds * 0.5, np.zeros_like(speeds))
    assert np.abs(g.anchors_x[ix] - speeds * 0.5).max() <= 0.05 + 1e-9
    assert (g.anchors_y[iy] == 0.0).all()
    assert g.waypoint(120, 0) == (pytest.approx(11.0), pytest.approx(-3.0))
    with pytest.raises(ValueError, match='outside'):
        g.waypoint(121, 0)
    with pytest.raises(ValueError, match='NaN'):
        g.nearest(np.array([np.nan]), np.array([0.0]))


def test_release_grid_is_the_papers_and_cannot_drive_straight() -> None:
    g = RELEASE_ANCHOR_GRID
    assert (g.num_x, g.num_y) == (9, 9)
    assert g.anchors_x[0] == pytest.approx(-0.65) and g.anchors_x[-1] == pytest.approx(10.1)
    assert g.anchors_y[0] == pytest.approx(-4.2) and g.anchors_y[-1] == pytest.approx(3.5)
    assert g.hash != DEFAULT_ANCHOR_GRID.hash and ANCHOR_GRIDS['release'] == g
    # The defect the default grid fixes: the nearest lateral anchor to 0 is 0.35 m off.
    assert np.abs(g.anchors_y).min() == pytest.approx(0.35)
    ix, iy = g.nearest(np.array([5.0, 10.0]), np.array([0.0, 3.4]))
    assert g.anchors_x[ix].tolist() == pytest.approx([4.725, 10.1])
    assert g.anchors_y[iy].tolist() == pytest.approx([-0.35, 3.5])


def test_anchor_grid_hash_detects_any_change() -> None:
    g = DEFAULT_ANCHOR_GRID
    assert g.hash == AnchorGrid().hash and len(g.hash) == 16
    others = [AnchorGrid(num_x=11), AnchorGrid(y_min_m=-4.0), AnchorGrid(x_max_m=10.0)]
    assert len({g.hash, *(o.hash for o in others)}) == 4
    assert AnchorGrid.from_dict(g.to_dict()) == g
    check_grid_hash(g.hash, g, 'x')
    with pytest.raises(AnchorGridMismatch, match='expected'):
        check_grid_hash(others[0].hash, g, 'checkpoint')
    with pytest.raises(ValueError, match='increasing'):
        AnchorGrid(x_min_m=1.0, x_max_m=0.0)
    with pytest.raises(ValueError, match='malformed'):
        AnchorGrid.from_dict({'num_x': 3})


def test_trajectory_spec() -> None:
    assert (TRAJECTORY_SPEC.num_points, TRAJECTORY_SPEC.dt_s) == (6, 0.5)
    assert TRAJECTORY_SPEC.horizon_s == 3.0
    np.testing.assert_allclose(TRAJECTORY_SPEC.times_s(), [0.5, 1, 1.5, 2, 2.5, 3])
    with pytest.raises(ValueError):
        TrajectorySpec(num_points=0)
    with pytest.raises(ValueError):
        TrajectorySpec(dt_s=float('inf'))


def test_require_finite_names_the_class_and_the_bound() -> None:
    from dataclasses import dataclass

    from gsdrive_msgs_py.core.checks import require_finite

    @dataclass
    class Limits:
        a: float = 1.0
        b: float = 0.0

    require_finite(Limits(), ('a', 'b'), positive=False)
    with pytest.raises(ValueError, match=r'Limits\.b must be finite and > 0, got 0\.0'):
        require_finite(Limits(), ('a', 'b'), positive=True)
    with pytest.raises(ValueError, match=r'Limits\.a must be finite and >= 0, got nan'):
        require_finite(Limits(a=float('nan')), ('a',), positive=False)
