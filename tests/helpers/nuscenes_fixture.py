"""A tiny dataset in the nuScenes layout, written from scratch for importer tests.

`write_nuscenes_fixture(root)` writes `<root>/v1.0-mini/<table>.json` (the ten tables the
importer reads, plus a RADAR_FRONT sensor whose keyframes it must skip) and the data files:
one scene 'scene-0061' of four samples 0.5 s apart, six cameras (32 x 16 JPEG, left and
right halves of known colours per camera and sample), LIDAR_TOP keyframes (.pcd.bin of
known points) and one non-key LIDAR_TOP sweep per sample. The ego drives an arc (8 m/s,
0.1 rad/s) with a little pitch and roll; each camera's sample_data has its own ego pose (at
its own timestamp), as in nuScenes. Three instances: a pedestrian in every sample, a car
from the second sample on (its rows come first in the table), a bus only in the last one.
Calibrations are nuScenes-like (CAM_FRONT's rotation close to [0.5, -0.5, 0.5, -0.5]).

Tests read the tables back with `load_table` (plain JSON, independent of the importer),
break them with `save_table`, and compare with `image_halves_rgb` and `lidar_points`.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

VERSION = 'v1.0-mini'
SCENE_NAME = 'scene-0061'
IMAGE_WIDTH, IMAGE_HEIGHT = 32, 16
NUM_SAMPLES = 4
T0_US = 1532402927647951
SAMPLE_OFFSETS_US = (0, 499_922, 1_000_160, 1_499_870)
# Camera channel -> (translation [m], rotation w x y z, fx [px]): nuScenes-like mounts.
CAMERAS: dict[str, tuple[tuple[float, ...], tuple[float, ...], float]] = {
    'CAM_FRONT': (
        (1.70079118954, 0.0159456324149, 1.51095763913),
        (0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755),
        25.33,
    ),
    'CAM_FRONT_RIGHT': (
        (1.5508477543, -0.493404796419, 1.49574800619),
        (0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485),
        25.41,
    ),
    'CAM_FRONT_LEFT': (
        (1.52387798135, 0.494631336551, 1.50932822144),
        (0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068),
        25.27,
    ),
    'CAM_BACK': (
        (0.0283260309358, 0.00345136761476, 1.57910346144),
        (0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578),
        16.02,
    ),
    'CAM_BACK_LEFT': (
        (1.03569100218, 0.484795032713, 1.59097014818),
        (0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753),
        25.19,
    ),
    'CAM_BACK_RIGHT': (
        (1.0148780988, -0.480568219723, 1.56239545128),
        (0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798),
        25.48,
    ),
}
# Camera firing delay after the sample timestamp [us] (nuScenes: within ~40 ms).
CAMERA_DELAY_US = {
    'CAM_FRONT': 12_000,
    'CAM_FRONT_RIGHT': 20_000,
    'CAM_BACK_RIGHT': 27_000,
    'CAM_BACK': 35_000,
    'CAM_BACK_LEFT': -8_000,
    'CAM_FRONT_LEFT': 4_000,
}
LIDAR_CALIB = (
    (0.985793, 0.0, 1.84019),
    (0.706749235646644, -0.015300993788500868, 0.01739745181256607, -0.7070846669051719),
)
RADAR_CALIB = ((3.412, 0.0, 0.5), (0.9999984769132877, 0.0, 0.0, 0.0017453283658983088))
# Ego motion: an arc from EGO_START (global [m]) at EGO_SPEED_MPS, yawing EGO_YAW_RATE_RPS.
EGO_START = (600.5, 1640.2, 0.0)
EGO_YAW0_RAD, EGO_SPEED_MPS, EGO_YAW_RATE_RPS = 0.4, 8.0, 0.1
EGO_PITCH_RAD, EGO_ROLL_RAD = 0.012, -0.006
# Instances: category, size (w, l, h) as nuScenes stores it, global position at t0 and
# velocity [m/s], yaw [rad], samples annotated.
INSTANCES: dict[str, dict[str, Any]] = {
    'car': {
        'category': 'vehicle.car',
        'size': (1.9, 4.6, 1.7),
        'p0': (612.0, 1650.0, 0.85),
        'v': (-6.0, 2.0, 0.0),
        'yaw': 2.0,
        'samples': (1, 2, 3),
    },
    'ped': {
        'category': 'human.pedestrian.adult',
        'size': (0.6, 0.7, 1.8),
        'p0': (604.0, 1646.0, 0.9),
        'v': (1.0, 0.5, 0.0),
        'yaw': 0.3,
        'samples': (0, 1, 2, 3),
    },
    'bus': {
        'category': 'vehicle.bus.rigid',
        'size': (2.9, 11.0, 3.5),
        'p0': (630.0, 1660.0, 1.75),
        'v': (0.0, 0.0, 0.0),
        'yaw': -1.2,
        'samples': (3,),
    },
}
TABLE_ORDER = ('car', 'ped', 'bus')  # sample_annotation rows: car first, per sample
LIDAR_POINTS_PER_SWEEP = 40


@dataclass(frozen=True)
class NuScenesFixture:
    """Where the fixture is and what it holds."""

    dataroot: Path
    version: str
    scene_name: str
    scene_token: str


def token(*parts: object) -> str:
    """A 32-hex-digit token (nuScenes style) derived from a readable name."""
    return hashlib.md5('/'.join(map(str, parts)).encode()).hexdigest()


def sample_stamp_us(i: int) -> int:
    return T0_US + SAMPLE_OFFSETS_US[i]


def image_halves_rgb(channel: str, sample: int) -> tuple[tuple[int, int, int], ...]:
    """(left half, right half) RGB colours of a camera's image in a sample."""
    k = list(CAMERAS).index(channel)
    left = (40 + 30 * k, 200 - 25 * k, 60 + 20 * sample)
    right = (220 - 15 * sample, 50 + 10 * k, 180 - 20 * k)
    return left, right


def lidar_points(sample: int, key: bool = True) -> np.ndarray:  # [P, 5] float32
    """x, y, z, intensity, ring of a LIDAR_TOP sweep (sensor frame)."""
    rng = np.random.default_rng(100 * sample + (0 if key else 1))
    pts = np.zeros((LIDAR_POINTS_PER_SWEEP, 5), dtype=np.float32)
    pts[:, :2] = rng.uniform(-30.0, 30.0, (LIDAR_POINTS_PER_SWEEP, 2))
    pts[:, 2] = rng.uniform(-2.0, 1.0, LIDAR_POINTS_PER_SWEEP)
    pts[:, 3] = rng.uniform(0.0, 100.0, LIDAR_POINTS_PER_SWEEP)
    pts[:, 4] = rng.integers(0, 32, LIDAR_POINTS_PER_SWEEP)
    return pts


def quat_from_ypr(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> list[float]:
    """w, x, y, z of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


def ego_pose_at(t_us: int) -> tuple[list[float], list[float]]:
    """Global (translation, rotation w x y z) of the ego at a timestamp."""
    t = (t_us - T0_US) * 1e-6
    yaw = EGO_YAW0_RAD + EGO_YAW_RATE_RPS * t
    r = EGO_SPEED_MPS / EGO_YAW_RATE_RPS
    x = EGO_START[0] + r * (math.sin(yaw) - math.sin(EGO_YAW0_RAD))
    y = EGO_START[1] - r * (math.cos(yaw) - math.cos(EGO_YAW0_RAD))
    return [x, y, EGO_START[2]], quat_from_ypr(yaw, EGO_PITCH_RAD, EGO_ROLL_RAD)


def table_path(dataroot: Path, name: str, version: str = VERSION) -> Path:
    return Path(dataroot) / version / f'{name}.json'


def load_table(dataroot: Path, name: str, version: str = VERSION) -> list[dict[str, Any]]:
    """The records of one table, as JSON."""
    return json.loads(table_path(dataroot, name, version).read_text())


def save_table(
    dataroot: Path, name: str, rows: list[dict[str, Any]], version: str = VERSION
) -> None:
    table_path(dataroot, name, version).write_text(json.dumps(rows, indent=1))


def _write_jpeg(path: Path, left: tuple[int, ...], right: tuple[int, ...]) -> None:
    rgb = np.zeros((IMAGE_HEIGHT, IMAGE_WIDTH, 3), dtype=np.uint8)
    rgb[:, : IMAGE_WIDTH // 2] = left
    rgb[:, IMAGE_WIDTH // 2 :] = right
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(
        str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 98]
    ):
        raise OSError(f'cannot write {path}')


def _link(rows: list[dict[str, Any]]) -> None:
    for a, b in zip(rows, rows[1:], strict=False):
        a['next'], b['prev'] = b['token'], a['token']


def write_nuscenes_fixture(root: Path, version: str = VERSION) -> NuScenesFixture:
    """Write the dataset under `root` (the dataroot).

    Args:
        root: Dataroot to create.
        version: Table folder name.

    Returns:
        The fixture's paths and names.
    """
    root = Path(root)
    (root / version).mkdir(parents=True, exist_ok=True)
    log_token, scene_token = token('log'), token('scene', SCENE_NAME)
    samples = [
        {
            'token': token('sample', i),
            'timestamp': sample_stamp_us(i),
            'prev': '',
            'next': '',
            'scene_token': scene_token,
        }
        for i in range(NUM_SAMPLES)
    ]
    _link(samples)
    sensors, calibs = [], []
    calib_of: dict[str, tuple] = {
        ch: (t, q, [[fx, 0.0, 16.3 - 0.1 * k], [0.0, fx, 8.7 + 0.05 * k], [0.0, 0.0, 1.0]])
        for k, (ch, (t, q, fx)) in enumerate(CAMERAS.items())
    }
    calib_of['LIDAR_TOP'] = (*LIDAR_CALIB, [])
    calib_of['RADAR_FRONT'] = (*RADAR_CALIB, [])
    for ch, (t, q, K) in calib_of.items():
        modality = 'camera' if ch.startswith('CAM') else ch.split('_')[0].lower()
        sensors.append({'token': token('sensor', ch), 'channel': ch, 'modality': modality})
        calibs.append(
            {
                'token': token('calib', ch),
                'sensor_token': token('sensor', ch),
                'translation': list(t),
                'rotation': list(q),
                'camera_intrinsic': K,
            }
        )

    sample_data, ego_poses = [], []
    chains: dict[str, list[dict[str, Any]]] = {}

    def add_data(ch: str, i: int, t_us: int, key: bool) -> dict[str, Any]:
        folder = 'samples' if key else 'sweeps'
        cam = ch.startswith('CAM')
        ext = 'jpg' if cam else ('pcd.bin' if ch == 'LIDAR_TOP' else 'pcd')
        name = f'{folder}/{ch}/n015-2018-07-24-11-22-45+0800__{ch}__{t_us}.{ext}'
        pose_token = token('ego_pose', ch, t_us)
        translation, rotation = ego_pose_at(t_us)
        ego_poses.append(
            {
                'token': pose_token,
                'timestamp': t_us,
                'translation': translation,
                'rotation': rotation,
            }
        )
        row = {
            'token': token('sample_data', ch, i, key),
            'sample_token': samples[i]['token'],
            'ego_pose_token': pose_token,
            'calibrated_sensor_token': token('calib', ch),
            'timestamp': t_us,
            'fileformat': ext.split('.')[0],
            'is_key_frame': key,
            'height': IMAGE_HEIGHT if cam else 0,
            'width': IMAGE_WIDTH if cam else 0,
            'filename': name,
            'prev': '',
            'next': '',
        }
        sample_data.append(row)
        chains.setdefault(ch, []).append(row)
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if cam:
            _write_jpeg(path, *image_halves_rgb(ch, i))
        elif ch == 'LIDAR_TOP':
            lidar_points(i, key).astype('<f4').tofile(path)
        return row

    for i in range(NUM_SAMPLES):
        t_us = sample_stamp_us(i)
        if i > 0:  # a non-key sweep between samples belongs to the next sample
            add_data('LIDAR_TOP', i, t_us - 250_000, key=False)
        add_data('LIDAR_TOP', i, t_us, key=True)
        add_data('RADAR_FRONT', i, t_us + 3_000, key=True)
        for ch in CAMERAS:
            add_data(ch, i, t_us + CAMERA_DELAY_US[ch], key=True)
    for rows in chains.values():
        _link(sorted(rows, key=lambda r: r['timestamp']))

    categories = [
        {'token': token('category', c), 'name': c, 'description': c}
        for c in sorted({v['category'] for v in INSTANCES.values()})
    ]
    anns: dict[str, list[dict[str, Any]]] = {}
    for name, spec in INSTANCES.items():
        for i in spec['samples']:
            t = SAMPLE_OFFSETS_US[i] * 1e-6
            anns.setdefault(name, []).append(
                {
                    'token': token('ann', name, i),
                    'sample_token': samples[i]['token'],
                    'instance_token': token('instance', name),
                    'visibility_token': '4',
                    'attribute_tokens': [],
                    'translation': [p + v * t for p, v in zip(spec['p0'], spec['v'], strict=True)],
                    'size': list(spec['size']),
                    'rotation': quat_from_ypr(spec['yaw']),
                    'prev': '',
                    'next': '',
                    'num_lidar_pts': 12,
                    'num_radar_pts': 1,
                }
            )
        _link(anns[name])
    annotations = [
        a
        for i in range(NUM_SAMPLES)
        for name in TABLE_ORDER
        for a in anns[name]
        if a['sample_token'] == samples[i]['token']
    ]
    instances = [
        {
            'token': token('instance', name),
            'category_token': token('category', spec['category']),
            'nbr_annotations': len(anns[name]),
            'first_annotation_token': anns[name][0]['token'],
            'last_annotation_token': anns[name][-1]['token'],
        }
        for name, spec in INSTANCES.items()
    ]
    tables = {
        'log': [
            {
                'token': log_token,
                'logfile': 'n015-2018-07-24-11-22-45+0800',
                'vehicle': 'n015',
                'date_captured': '2018-07-24',
                'location': 'singapore-onenorth',
            }
        ],
        'scene': [
            {
                'token': scene_token,
                'log_token': log_token,
                'nbr_samples': NUM_SAMPLES,
                'first_sample_token': samples[0]['token'],
                'last_sample_token': samples[-1]['token'],
                'name': SCENE_NAME,
                'description': 'Arc left, pedestrian, oncoming car',
            }
        ],
        'sample': samples,
        'sample_data': sample_data,
        'sensor': sensors,
        'calibrated_sensor': calibs,
        'ego_pose': ego_poses,
        'sample_annotation': annotations,
        'instance': instances,
        'category': categories,
    }
    for name, rows in tables.items():
        save_table(root, name, rows, version)
    return NuScenesFixture(root, version, SCENE_NAME, scene_token)
