"""nuScenes scene -> episode MCAP, on a generated nuScenes-layout fixture.

Expected values come from the fixture's JSON tables and constants, with scipy's Rotation
as the quaternion oracle (not the importer's own geometry); the episode is read back
with `EpisodeReader`, as training reads it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, optical_frame_id
from gsdrive_msgs_py.core.episode import EpisodeReader, Frame
from tests.helpers import nuscenes_fixture as nf
from training.import_nuscenes import (
    CAMERA_CHANNELS,
    Args,
    ego_motion,
    import_scene,
    main,
    nuscenes_category,
)
from training.nuscenes_tables import NuScenesError, NuScenesTables


def _rot(q_wxyz: list[float]) -> Rotation:
    w, x, y, z = q_wxyz
    return Rotation.from_quat([x, y, z, w])


def _by_token(rows: list[dict]) -> dict[str, dict]:
    return {r['token']: r for r in rows}


def _keyframe(root: Path, sample: int, channel: str) -> dict:
    calib = {c['token']: c for c in nf.load_table(root, 'calibrated_sensor')}
    sensor = _by_token(nf.load_table(root, 'sensor'))
    sample_token = nf.token('sample', sample)
    rows = [
        r
        for r in nf.load_table(root, 'sample_data')
        if r['sample_token'] == sample_token
        and r['is_key_frame']
        and sensor[calib[r['calibrated_sensor_token']]['sensor_token']]['channel'] == channel
    ]
    assert len(rows) == 1
    return rows[0]


def _lidar_ego_pose(root: Path, sample: int) -> dict:
    return _by_token(nf.load_table(root, 'ego_pose'))[
        _keyframe(root, sample, 'LIDAR_TOP')['ego_pose_token']
    ]


def _calib(root: Path, channel: str) -> dict:
    return next(
        c
        for c in nf.load_table(root, 'calibrated_sensor')
        if c['sensor_token'] == nf.token('sensor', channel)
    )


@pytest.fixture(scope='module')
def converted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Frame], EpisodeReader]:
    root = tmp_path_factory.mktemp('nuscenes')
    fx = nf.write_nuscenes_fixture(root / 'data')
    out = root / 'out' / 'ep.mcap'
    result = import_scene(
        Args(dataroot=fx.dataroot, out=out, version=fx.version, scene=fx.scene_name)
    )
    assert result.path == out and result.frames == nf.NUM_SAMPLES
    reader = EpisodeReader(out)
    return fx.dataroot, list(reader), reader


def test_one_frame_per_sample_with_every_camera_image(converted) -> None:
    root, frames, reader = converted
    assert [f.stamp_ns for f in frames] == [
        nf.sample_stamp_us(i) * 1000 for i in range(nf.NUM_SAMPLES)
    ]
    assert reader.frames_dropped == 0 and {f.episode_index for f in frames} == {0}
    half = nf.IMAGE_WIDTH // 2
    for i, frame in enumerate(frames):
        assert set(frame.images) == set(CAMERA_CHANNELS.values())
        for channel, name in CAMERA_CHANNELS.items():
            img = frame.images[name]
            assert img.shape == (nf.IMAGE_HEIGHT, nf.IMAGE_WIDTH, 3) and img.dtype == np.uint8
            left, right = nf.image_halves_rgb(channel, i)  # RGB: a BGR mix-up is far off
            np.testing.assert_allclose(img[:, :half].reshape(-1, 3).mean(0), left, atol=4)
            np.testing.assert_allclose(img[:, half:].reshape(-1, 3).mean(0), right, atol=4)


def test_rig_and_intrinsics_equal_the_calibration(converted) -> None:
    root, frames, reader = converted
    rig = frames[0].rig
    assert rig is not None and rig.names == reader.info.rig.names
    for cam, meta in zip(rig.cameras, reader.info.rig.cameras, strict=True):
        assert cam.intrinsics == meta.intrinsics  # the latched topic and the metadata agree
        np.testing.assert_allclose(cam.T_ego_camera, meta.T_ego_camera, atol=1e-12)
    assert rig.names == ('front', 'front_left', 'front_right', 'back', 'back_left', 'back_right')
    for channel, name in CAMERA_CHANNELS.items():
        calib, cam = _calib(root, channel), rig[name]
        assert cam.frame_id == optical_frame_id(name)
        T = np.eye(4)
        T[:3, :3] = _rot(calib['rotation']).as_matrix()
        T[:3, 3] = calib['translation']
        np.testing.assert_allclose(cam.T_ego_camera, T, atol=1e-9)
        np.testing.assert_allclose(cam.intrinsics.K, calib['camera_intrinsic'], atol=1e-9)
        assert (cam.intrinsics.width, cam.intrinsics.height) == (nf.IMAGE_WIDTH, nf.IMAGE_HEIGHT)
        for frame in frames:
            np.testing.assert_allclose(frame.intrinsics[name].K, calib['camera_intrinsic'])
    # nuScenes' optical frames are ours: CAM_FRONT looks along ego +x.
    np.testing.assert_allclose(rig['front'].T_ego_camera[:3, 2], [1, 0, 0], atol=0.01)


def test_ego_poses_in_the_offset_world_frame(converted) -> None:
    root, frames, reader = converted
    first = _lidar_ego_pose(root, 0)['translation']
    config = reader.info.sim_config
    assert config['world_offset_global_m'] == [first[0], first[1], 0.0]
    xy = []
    for i, frame in enumerate(frames):
        pose = _lidar_ego_pose(root, i)  # the LIDAR_TOP keyframe's, not a camera's
        ego = frame.ego
        assert ego is not None and ego.stamp_ns == frame.stamp_ns
        assert ego.x_m == pytest.approx(pose['translation'][0] - first[0], abs=1e-9)
        assert ego.y_m == pytest.approx(pose['translation'][1] - first[1], abs=1e-9)
        assert ego.z_m == pytest.approx(pose['translation'][2], abs=1e-9)
        assert ego.yaw_rad == pytest.approx(_rot(pose['rotation']).as_euler('ZYX')[0], abs=1e-9)
        xy.append((ego.x_m, ego.y_m))
    np.testing.assert_allclose(frames[0].route.points_xy, xy, atol=1e-9)
    # Central difference at sample 1, one-sided at sample 0, along the heading.
    t = [nf.SAMPLE_OFFSETS_US[i] * 1e-6 for i in range(3)]  # (epoch seconds lose us)
    p = np.array(xy)

    def heading(i: int) -> np.ndarray:
        return np.array([math.cos(frames[i].ego.yaw_rad), math.sin(frames[i].ego.yaw_rad)])

    assert frames[1].ego.speed_mps == pytest.approx(
        (p[2] - p[0]) @ heading(1) / (t[2] - t[0]), abs=1e-9
    )
    assert frames[0].ego.speed_mps == pytest.approx(
        (p[1] - p[0]) @ heading(0) / (t[1] - t[0]), abs=1e-9
    )
    yaw = [frames[i].ego.yaw_rad for i in range(3)]
    assert frames[1].ego.yaw_rate_rps == pytest.approx((yaw[2] - yaw[0]) / (t[2] - t[0]), abs=1e-9)
    for frame in frames:  # the fixture's arc: 8 m/s, 0.1 rad/s
        assert frame.ego.speed_mps == pytest.approx(nf.EGO_SPEED_MPS, abs=0.01)
        assert frame.ego.yaw_rate_rps == pytest.approx(nf.EGO_YAW_RATE_RPS, abs=1e-6)


def test_detections_in_the_ego_frame_with_stable_track_ids(converted) -> None:
    root, frames, _ = converted
    anns = _by_token(nf.load_table(root, 'sample_annotation'))
    pose = _lidar_ego_pose(root, 2)
    R_e, t_e = _rot(pose['rotation']), np.array(pose['translation'])
    car = anns[nf.token('ann', 'car', 2)]
    det = frames[2].detections
    assert det.frame_id == 'base_link' and det.stamp_ns == frames[2].stamp_ns
    k = det.category.index('car')
    np.testing.assert_allclose(
        det.center_m[k], R_e.inv().apply(np.array(car['translation']) - t_e), atol=1e-9
    )
    np.testing.assert_allclose(det.size_m[k], [4.6, 1.9, 1.7])  # (w, l, h) -> (l, w, h)
    yaw = (R_e.inv() * _rot(car['rotation'])).as_euler('ZYX')[0]
    assert det.yaw_rad[k] == pytest.approx(yaw, abs=1e-9)
    np.testing.assert_allclose(
        det.velocity_mps[k], R_e.inv().apply(nf.INSTANCES['car']['v']), atol=1e-6
    )
    assert det.score[k] == 1.0
    # Track ids by first appearance: the pedestrian (sample 0) before the car (sample 1)
    # though the car's rows come first in the table; the bus last.
    ids = {'pedestrian': 1, 'car': 2, 'bus': 3}
    for i, frame in enumerate(frames):
        present = [name for name in nf.TABLE_ORDER if i in nf.INSTANCES[name]['samples']]
        cats = {'car': 'car', 'ped': 'pedestrian', 'bus': 'bus'}
        assert sorted(frame.detections.category) == sorted(cats[n] for n in present)
        for cat, tid in zip(frame.detections.category, frame.detections.track_id, strict=True):
            assert tid == ids[cat]
    last = frames[3].detections
    np.testing.assert_allclose(last.velocity_mps[last.category.index('bus')], 0.0)  # unknown
    np.testing.assert_allclose(last.size_m[last.category.index('pedestrian')], [0.7, 0.6, 1.8])
    ped0 = frames[0].detections  # no prev annotation: one-sided difference
    R0 = _rot(_lidar_ego_pose(root, 0)['rotation'])
    np.testing.assert_allclose(
        ped0.velocity_mps[0], R0.inv().apply(nf.INSTANCES['ped']['v']), atol=1e-6
    )


def test_lidar_points_in_the_ego_frame(converted) -> None:
    root, frames, _ = converted
    calib = _calib(root, 'LIDAR_TOP')
    R, t = _rot(calib['rotation']), np.array(calib['translation'])
    for i, frame in enumerate(frames):
        pts = nf.lidar_points(i, key=True)[:, :3].astype(np.float64)
        assert frame.points is not None and frame.points.dtype == np.float32
        np.testing.assert_allclose(frame.points, R.apply(pts) + t, atol=1e-4)


def test_episode_metadata(converted) -> None:
    root, _, reader = converted
    info = reader.info
    assert info.source == 'nuscenes' and info.scene_id == 'nuscenes:scene-0061'
    assert info.anchor_grid == DEFAULT_ANCHOR_GRID
    assert info.sim_config['nuscenes_version'] == nf.VERSION
    assert info.sim_config['scene_token'] == nf.token('scene', nf.SCENE_NAME)
    assert info.sim_config['max_camera_offset_s'] == pytest.approx(0.035)


@pytest.mark.parametrize(
    ('name', 'expected'),
    [
        ('vehicle.car', 'car'),
        ('vehicle.truck', 'truck'),
        ('vehicle.bus.bendy', 'bus'),
        ('vehicle.bus.rigid', 'bus'),
        ('human.pedestrian.adult', 'pedestrian'),
        ('human.pedestrian.police_officer', 'pedestrian'),
        ('vehicle.bicycle', 'bicycle'),
        ('vehicle.motorcycle', 'motorcycle'),
        ('movable_object.trafficcone', 'cone'),
        ('vehicle.trailer', 'trailer'),
        ('animal', 'animal'),
    ],
)
def test_category_map(name: str, expected: str) -> None:
    assert nuscenes_category(name) == expected


def test_ego_motion_by_hand() -> None:
    stamps = np.array([0, 1_000_000_000, 2_000_000_000])
    xy = np.array([[0.0, 0.0], [0.0, 1.0], [0.0, 3.0]])  # along +y, heading +y
    speed, rate = ego_motion(stamps, xy, np.array([math.pi / 2, math.pi / 2, math.pi / 2]))
    np.testing.assert_allclose(speed, [1.0, 1.5, 2.0], atol=1e-12)
    np.testing.assert_allclose(rate, 0.0, atol=1e-12)
    speed, _ = ego_motion(stamps, xy, np.full(3, -math.pi / 2))  # reversing
    np.testing.assert_allclose(speed, [-1.0, -1.5, -2.0], atol=1e-12)
    _, rate = ego_motion(stamps, xy, np.array([math.pi - 0.1, math.pi, -math.pi + 0.1]))
    np.testing.assert_allclose(rate, [0.1, 0.1, 0.1], atol=1e-12)  # wraps through +-pi
    speed, rate = ego_motion(stamps[:1], xy[:1], np.zeros(1))
    assert speed.tolist() == [0.0] and rate.tolist() == [0.0]


# Errors: each names table, field, token (and path), and nothing is written.


@pytest.fixture
def dataset(tmp_path: Path) -> nf.NuScenesFixture:
    return nf.write_nuscenes_fixture(tmp_path / 'data')


def _convert(fx: nf.NuScenesFixture, out: Path) -> None:
    import_scene(Args(dataroot=fx.dataroot, out=out, version=fx.version, scene=fx.scene_name))


def _out_dir_listing(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.iterdir()) if out.parent.exists() else []


def test_missing_table_file(dataset: nf.NuScenesFixture, tmp_path: Path) -> None:
    path = nf.table_path(dataset.dataroot, 'instance')
    path.unlink()
    out = tmp_path / 'out' / 'ep.mcap'
    with pytest.raises(NuScenesError, match="table 'instance' is missing") as err:
        _convert(dataset, out)
    assert str(path) in str(err.value)
    assert _out_dir_listing(out) == []


def test_missing_image_file(dataset: nf.NuScenesFixture, tmp_path: Path) -> None:
    row = _keyframe(dataset.dataroot, 2, 'CAM_BACK')
    (dataset.dataroot / row['filename']).unlink()
    out = tmp_path / 'out' / 'ep.mcap'
    with pytest.raises(NuScenesError) as err:
        _convert(dataset, out)
    msg = str(err.value)
    assert 'sample_data.filename' in msg and row['token'] in msg
    assert str(dataset.dataroot / row['filename']) in msg
    assert _out_dir_listing(out) == []


@pytest.mark.parametrize(
    ('table', 'field', 'pick'),
    [
        ('sample', 'scene_token', lambda r: r['token'] == nf.token('sample', 1)),
        (
            'sample_data',
            'calibrated_sensor_token',
            lambda r: r['token'] == nf.token('sample_data', 'LIDAR_TOP', 2, True),
        ),
        ('sample_annotation', 'instance_token', lambda r: r['token'] == nf.token('ann', 'car', 3)),
        ('instance', 'category_token', lambda r: r['token'] == nf.token('instance', 'ped')),
        ('sample_annotation', 'next', lambda r: r['token'] == nf.token('ann', 'ped', 1)),
    ],
)
def test_broken_token(
    dataset: nf.NuScenesFixture, tmp_path: Path, table: str, field: str, pick
) -> None:
    rows = nf.load_table(dataset.dataroot, table)
    hits = [r for r in rows if pick(r)]
    assert len(hits) == 1
    hits[0][field] = 'f' * 32
    nf.save_table(dataset.dataroot, table, rows)
    out = tmp_path / 'out' / 'ep.mcap'
    with pytest.raises(NuScenesError) as err:
        _convert(dataset, out)
    msg = str(err.value)
    assert f'{table}.{field}' in msg and 'f' * 32 in msg and hits[0]['token'] in msg
    assert _out_dir_listing(out) == []


def test_row_without_a_field_is_named(dataset: nf.NuScenesFixture) -> None:
    rows = nf.load_table(dataset.dataroot, 'ego_pose')
    del rows[3]['rotation']
    nf.save_table(dataset.dataroot, 'ego_pose', rows)
    with pytest.raises(
        NuScenesError, match=f"ego_pose token '{rows[3]['token']}' has no field.s. rotation"
    ):
        NuScenesTables(dataset.dataroot, dataset.version)


@pytest.mark.parametrize('damage', ['jpeg', 'lidar'])
def test_failure_while_writing_leaves_no_partial_file(
    dataset: nf.NuScenesFixture, tmp_path: Path, damage: str
) -> None:
    """The last sample's file is damaged (found only when read, frames already written)."""
    channel = 'CAM_FRONT' if damage == 'jpeg' else 'LIDAR_TOP'
    row = _keyframe(dataset.dataroot, nf.NUM_SAMPLES - 1, channel)
    path = dataset.dataroot / row['filename']
    path.write_bytes(b'not a jpeg' if damage == 'jpeg' else path.read_bytes()[:-4])
    out = tmp_path / 'out' / 'ep.mcap'
    out.parent.mkdir()
    out.write_bytes(b'an older episode')
    with pytest.raises(NuScenesError) as err:
        _convert(dataset, out)
    assert row['token'] in str(err.value) and str(path) in str(err.value)
    assert _out_dir_listing(out) == ['ep.mcap']
    assert out.read_bytes() == b'an older episode'


def test_cli_main_with_resize(dataset: nf.NuScenesFixture, tmp_path: Path) -> None:
    out = tmp_path / 'ep.mcap'
    main(
        [
            '--dataroot',
            str(dataset.dataroot),
            '--version',
            dataset.version,
            '--scene',
            dataset.scene_name,
            '--out',
            str(out),
            '--width',
            '16',
            '--height',
            '8',
        ]
    )
    frames = list(EpisodeReader(out))
    assert len(frames) == nf.NUM_SAMPLES
    assert frames[0].images['back'].shape == (8, 16, 3)
    K = np.asarray(_calib(dataset.dataroot, 'CAM_BACK')['camera_intrinsic'])
    np.testing.assert_allclose(
        frames[0].rig['back'].intrinsics.K, np.diag([0.5, 0.5, 1.0]) @ K, atol=1e-9
    )
    with pytest.raises(SystemExit, match="scene.name 'scene-9999'"):
        main(
            [
                '--dataroot',
                str(dataset.dataroot),
                '--scene',
                'scene-9999',
                '--out',
                str(tmp_path / 'x.mcap'),
            ]
        )
