"""Convert one nuScenes scene into an episode MCAP on the project's standard topics.

    python -m training.import_nuscenes --dataroot /data/nuscenes --version v1.0-mini \
        --scene scene-0061 --out data/nuscenes/scene-0061.mcap

The tables are read by `training.nuscenes_tables` (own reader of the documented schema;
why not the devkit is said there); the file is written by `RosEpisodeWriter`, so it reads
back with `EpisodeReader` like any sim or live episode. Every reference and file of the
scene is resolved and checked before anything is written, and the episode goes to a
temporary file beside `--out` that is renamed at the end (deleted on any error), so a
failed run leaves no half file and does not touch an existing `--out`.

What goes where:
- Frames: the scene's keyframes (samples, 2 Hz: the stack's 0.5 s step); the non-key
  sweeps are not used. Header stamps are the nuScenes timestamps (us since the epoch) in ns.
- Cameras: CAM_FRONT -> front, CAM_FRONT_LEFT -> front_left, ... CAM_BACK_RIGHT ->
  back_right. Each frame's six images are stamped at the sample timestamp (nuScenes
  cameras fire within ~40 ms of it, as the sweep passes each camera; the largest offset
  in the scene is recorded in sim_config). Images are decoded to RGB uint8 (optionally
  resized to `--width x --height`, K scaled to match); nuScenes images are already
  undistorted, so the pinhole K of calibrated_sensor.camera_intrinsic is exact.
  T_ego_camera is calibrated_sensor (translation, rotation w x y z): nuScenes camera
  frames are optical frames (x right, y down, z forward), as ours.
- Ego and world: nuScenes' ego frame is the rear axle centre, x forward, y left, z up, as
  ours. The world ('map') frame is nuScenes' global frame shifted by the first keyframe's
  ego position in x and y (z kept): world = global - world_offset_global_m, recorded in
  sim_config. EgoState x, y, z, yaw come from the ego_pose of each sample's LIDAR_TOP
  keyframe (pitch and roll, < 1-2 degrees, are dropped: EgoState is planar). Speed is the
  finite difference of keyframe positions projected on the heading, and yaw rate that of
  the yaw: central differences (i-1, i+1) inside the scene, one-sided at its ends, 0 for a
  single-sample scene.
- Detections: the sample's annotations in the ego frame of that sample, through the full
  ego pose (with pitch and roll, so boxes sit where the LiDAR points are). nuScenes' size
  is (width, length, height), ours (length, width, height). Velocity is the devkit's
  `box_velocity` (centre difference over prev/next annotations, one-sided at a track's
  ends, unknown beyond 1.5 s or 3 s gaps) expressed in ego axes (the world velocity
  rotated, not relative to the ego, as the simulator publishes it); unknown -> 0.
  Categories follow `CATEGORY_MAP` (the policy's class names); track ids are 1, 2, ... per
  instance token in order of first appearance; score 1.
- LiDAR: LIDAR_TOP keyframe .pcd.bin (float32 x, y, z, intensity, ring), x y z moved into
  the ego frame with its calibrated_sensor, on `Topics.lidar` (frame base_link).
- Route: the scene's keyframe ego path in the world frame, latched with the rig at the
  first stamp.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import tyro

from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID
from gsdrive_msgs_py.core.geometry import quat_wxyz_to_rotmat, wrap_angle
from gsdrive_msgs_py.core.mcap_io import EpisodeInfo
from gsdrive_msgs_py.core.rig import (
    CAMERA_NAMES,
    Camera,
    CameraIntrinsics,
    CameraRig,
    optical_frame_id,
)
from gsdrive_msgs_py.core.types import Detections, EgoState, Route
from gsdrive_msgs_py.ros.episode_writer import RosEpisodeWriter
from training.nuscenes_tables import NuScenesError, NuScenesTables

log = logging.getLogger('training.import_nuscenes')

# nuScenes camera channel -> rig camera name (CAMERA_NAMES order).
CAMERA_CHANNELS: dict[str, str] = {
    'CAM_FRONT': 'front',
    'CAM_FRONT_LEFT': 'front_left',
    'CAM_FRONT_RIGHT': 'front_right',
    'CAM_BACK': 'back',
    'CAM_BACK_LEFT': 'back_left',
    'CAM_BACK_RIGHT': 'back_right',
}
LIDAR_CHANNEL = 'LIDAR_TOP'
LIDAR_FLOATS_PER_POINT = 5  # x, y, z, intensity, ring

# nuScenes category -> the policy's class names (gsdrive_policy AGENT_CATEGORIES: car,
# truck, bus, pedestrian, bicycle, motorcycle, barrier, cone, other). Exact names first,
# then prefixes; anything else keeps its last dotted token ('vehicle.trailer' -> 'trailer',
# 'animal' -> 'animal'), which the policy counts as 'other'.
CATEGORY_MAP: dict[str, str] = {
    'vehicle.car': 'car',
    'vehicle.emergency.police': 'car',
    'vehicle.truck': 'truck',
    'vehicle.construction': 'truck',
    'vehicle.emergency.ambulance': 'truck',
    'vehicle.bicycle': 'bicycle',
    'vehicle.motorcycle': 'motorcycle',
    'movable_object.barrier': 'barrier',
    'movable_object.trafficcone': 'cone',
}
CATEGORY_PREFIXES: tuple[tuple[str, str], ...] = (
    ('vehicle.bus.', 'bus'),
    ('human.pedestrian.', 'pedestrian'),
)
# The devkit's box_velocity limits: a one-sided difference over more than this is
# unknown; a centred one may span twice as much.
MAX_VELOCITY_GAP_S = 1.5


@dataclass(frozen=True)
class Args:
    """Convert one nuScenes scene into an episode MCAP."""

    dataroot: Path
    """nuScenes folder holding `<version>/` (the tables) and `samples/`, `sweeps/`."""
    out: Path
    """Output .mcap (written to a temporary file beside it and renamed at the end)."""
    version: str = 'v1.0-mini'
    """Table folder, e.g. v1.0-mini, v1.0-trainval."""
    scene: str = 'scene-0061'
    """scene.name of the scene to convert."""
    width: int | None = None
    """Resize every image to this width [px] (with --height; None: keep the file size)."""
    height: int | None = None
    """Resize every image to this height [px] (with --width)."""

    def __post_init__(self) -> None:
        if (self.width is None) != (self.height is None):
            raise ValueError(
                f'give both --width and --height or neither, got {self.width} x {self.height}'
            )
        if self.width is not None and (self.width <= 0 or self.height <= 0):
            raise ValueError(f'image size must be positive, got {self.width} x {self.height}')


@dataclass(frozen=True, eq=False)
class KeyFrame:
    """One sample of the scene, resolved and checked (files not read yet).

    Attributes:
        sample_token: The sample.
        stamp_ns: Sample timestamp [ns].
        ego: Ego state in the world frame.
        detections: Annotations in the ego frame.
        images: Rig camera name -> (image file, sample_data token).
        lidar: (LIDAR_TOP .pcd.bin file, sample_data token).
    """

    sample_token: str
    stamp_ns: int
    ego: EgoState
    detections: Detections
    images: dict[str, tuple[Path, str]]
    lidar: tuple[Path, str]


@dataclass(frozen=True, eq=False)
class ScenePlan:
    """A scene ready to write: every reference followed, every file found.

    Attributes:
        scene: The scene record.
        frames: Keyframes in time order.
        rig: The camera rig at the output image size.
        source_sizes: Rig camera name -> (width, height) of its image files [px].
        T_ego_lidar: [4, 4] LIDAR_TOP pose in the ego frame.
        world_offset_global_m: [3] global position of the world origin (z = 0).
        route: The ego path in the world frame (None for a single-sample scene).
        sim_config: What goes into the episode metadata's sim_config.
    """

    scene: dict[str, Any]
    frames: tuple[KeyFrame, ...]
    rig: CameraRig
    source_sizes: dict[str, tuple[int, int]]
    T_ego_lidar: np.ndarray  # [4, 4]
    world_offset_global_m: np.ndarray  # [3]
    route: Route | None
    sim_config: dict[str, Any]


class ImportResult(NamedTuple):
    """What `import_scene` wrote."""

    path: Path
    frames: int
    detections: int
    points: int


def nuscenes_category(name: str) -> str:
    """Project class name of a nuScenes category ('vehicle.bus.rigid' -> 'bus').

    Args:
        name: nuScenes category.name.

    Returns:
        The class name (`CATEGORY_MAP`, then `CATEGORY_PREFIXES`, else the last dotted token).
    """
    if name in CATEGORY_MAP:
        return CATEGORY_MAP[name]
    for prefix, out in CATEGORY_PREFIXES:
        if name.startswith(prefix):
            return out
    return name.rsplit('.', 1)[-1]


def pose_matrix(table: str, row: dict[str, Any]) -> np.ndarray:  # [4, 4]
    """T of a record's `translation` [m] and `rotation` (w, x, y, z quaternion).

    Args:
        table: Table of the record (named in errors).
        row: An ego_pose, calibrated_sensor or sample_annotation record.

    Returns:
        [4, 4] pose (p_parent = R @ p + t).

    Raises:
        NuScenesError: Not 3 finite translation values or not a non-zero quaternion.
    """
    t = np.asarray(row['translation'], dtype=np.float64)
    q = np.asarray(row['rotation'], dtype=np.float64)
    if t.shape != (3,) or not np.isfinite(t).all():
        raise NuScenesError(
            f'{table}.translation = {row["translation"]!r} (in {table} '
            f'{row["token"]!r}) is not 3 finite numbers'
        )
    if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-6:
        raise NuScenesError(
            f'{table}.rotation = {row["rotation"]!r} (in {table} '
            f'{row["token"]!r}) is not a w, x, y, z quaternion'
        )
    T = np.eye(4)
    T[:3, :3] = quat_wxyz_to_rotmat(*q)
    T[:3, 3] = t
    return T


def ego_motion(
    stamps_ns: np.ndarray,  # [N]
    xy_m: np.ndarray,  # [N, 2]
    yaw_rad: np.ndarray,  # [N]
) -> tuple[np.ndarray, np.ndarray]:
    """Speed and yaw rate of a pose sequence by finite differences.

    Central differences (i-1, i+1) inside, one-sided at the ends; zeros for one pose.

    Args:
        stamps_ns: [N] strictly increasing stamps [ns].
        xy_m: [N, 2] positions [m].
        yaw_rad: [N] headings [rad].

    Returns:
        ([N] signed speed along the heading [m/s], [N] yaw rate [rad/s]).
    """
    n = len(stamps_ns)
    speed, yaw_rate = np.zeros(n), np.zeros(n)
    for i in range(n if n > 1 else 0):
        a, b = max(i - 1, 0), min(i + 1, n - 1)
        dt_s = (int(stamps_ns[b]) - int(stamps_ns[a])) * 1e-9
        d = xy_m[b] - xy_m[a]
        speed[i] = (d[0] * math.cos(yaw_rad[i]) + d[1] * math.sin(yaw_rad[i])) / dt_s
        dyaw = yaw_rad[b] - yaw_rad[a]
        yaw_rate[i] = float(wrap_angle(dyaw)) / dt_s
    return speed, yaw_rate


def box_velocity_global(tables: NuScenesTables, annotation: dict[str, Any]) -> np.ndarray:  # [3]
    """Velocity of an annotated box in the global frame, as the devkit's box_velocity.

    Args:
        tables: The dataset.
        annotation: A sample_annotation record.

    Returns:
        [3] velocity [m/s]; zeros when unknown (a single annotation, or too long a gap).
    """
    prev = tables.optional_ref('sample_annotation', annotation, 'prev', 'sample_annotation')
    nxt = tables.optional_ref('sample_annotation', annotation, 'next', 'sample_annotation')
    if prev is None and nxt is None:
        return np.zeros(3)
    first, last = prev or annotation, nxt or annotation
    t_first = tables.ref('sample_annotation', first, 'sample_token', 'sample')['timestamp']
    t_last = tables.ref('sample_annotation', last, 'sample_token', 'sample')['timestamp']
    dt_s = (t_last - t_first) * 1e-6
    max_gap_s = MAX_VELOCITY_GAP_S * (2 if prev is not None and nxt is not None else 1)
    if not 0 < dt_s <= max_gap_s:
        return np.zeros(3)
    return (
        pose_matrix('sample_annotation', last)[:3, 3]
        - pose_matrix('sample_annotation', first)[:3, 3]
    ) / dt_s


def detections_in_ego(
    tables: NuScenesTables,
    annotations: list[dict[str, Any]],
    T_global_ego: np.ndarray,  # [4, 4]
    stamp_ns: int,
    track_ids: dict[str, int],
) -> Detections:
    """The annotations of one sample as Detections in that sample's ego frame.

    Args:
        tables: The dataset.
        annotations: sample_annotation records of the sample.
        T_global_ego: [4, 4] full ego pose at the sample.
        stamp_ns: Stamp of the detections [ns].
        track_ids: instance token -> track id; new instances are added (next id).

    Returns:
        Boxes: centre and yaw in the ego frame, size (length, width, height), velocity in
        ego axes, category per `nuscenes_category`, score 1.
    """
    R_ego_global = T_global_ego[:3, :3].T
    t_global_ego = T_global_ego[:3, 3]
    rows = []
    for ann in annotations:
        instance = tables.ref('sample_annotation', ann, 'instance_token', 'instance')
        category = nuscenes_category(tables.category_name(ann))
        T_box = pose_matrix('sample_annotation', ann)
        size = np.asarray(ann['size'], dtype=np.float64)
        if size.shape != (3,) or not np.isfinite(size).all() or (size < 0).any():
            raise NuScenesError(
                f'sample_annotation.size = {ann["size"]!r} (in '
                f'sample_annotation {ann["token"]!r}) is not 3 sizes >= 0'
            )
        R_rel = R_ego_global @ T_box[:3, :3]
        track = track_ids.setdefault(instance['token'], len(track_ids) + 1)
        rows.append(
            (
                R_ego_global @ (T_box[:3, 3] - t_global_ego),
                (size[1], size[0], size[2]),  # (w, l, h) -> (l, w, h)
                math.atan2(R_rel[1, 0], R_rel[0, 0]),
                R_ego_global @ box_velocity_global(tables, ann),
                category,
                track,
            )
        )
    n = len(rows)
    return Detections(
        stamp_ns,
        center_m=np.array([r[0] for r in rows]).reshape(n, 3),
        size_m=np.array([r[1] for r in rows]).reshape(n, 3),
        yaw_rad=np.array([r[2] for r in rows]),
        velocity_mps=np.array([r[3] for r in rows]).reshape(n, 3),
        category=tuple(r[4] for r in rows),
        track_id=np.array([r[5] for r in rows], dtype=np.uint32),
        score=np.ones(n, dtype=np.float32),
    )


def _camera(tables: NuScenesTables, name: str, sample_data: dict[str, Any]) -> Camera:
    calib = tables.calibrated_sensor(sample_data)
    try:
        intr = CameraIntrinsics.from_K(
            np.asarray(calib['camera_intrinsic'], dtype=np.float64),
            int(sample_data['width']),
            int(sample_data['height']),
        )
    except (ValueError, TypeError) as exc:
        raise NuScenesError(
            f'calibrated_sensor.camera_intrinsic (in calibrated_sensor '
            f'{calib["token"]!r}, for sample_data {sample_data["token"]!r} '
            f'{sample_data["width"]}x{sample_data["height"]}) is not a '
            f'pinhole K: {exc}'
        ) from exc
    return Camera(name, optical_frame_id(name), intr, pose_matrix('calibrated_sensor', calib))


def _same_calibration(channel: str, first: dict[str, Any], row: dict[str, Any]) -> None:
    keys = ('calibrated_sensor_token', 'width', 'height')
    if any(first[k] != row[k] for k in keys):
        raise NuScenesError(
            f'sample_data.calibrated_sensor_token/width/height of {channel} change within '
            f'the scene: {[first[k] for k in keys]} (sample_data {first["token"]!r}) vs '
            f'{[row[k] for k in keys]} (sample_data {row["token"]!r})'
        )


def plan_scene(
    tables: NuScenesTables, scene_name: str, image_size: tuple[int, int] | None = None
) -> ScenePlan:
    """Resolve and check everything one scene needs, reading no data file.

    Args:
        tables: The dataset.
        scene_name: scene.name, e.g. 'scene-0061'.
        image_size: (width, height) to resize every image to [px]; None keeps the files'.

    Returns:
        The plan `write_episode` writes.

    Raises:
        NuScenesError: A broken reference, a missing file, a sample without a keyframe of
            every camera and LIDAR_TOP, non-increasing timestamps, or a calibration that
            changes within the scene.
    """
    scene = tables.scene_by_name(scene_name)
    log_row = tables.ref('scene', scene, 'log_token', 'log')
    samples = tables.scene_samples(scene)
    first_data: dict[str, dict[str, Any]] = {}
    per_sample, max_cam_offset_us = [], 0
    for sample in samples:
        data = tables.keyframe_data(sample)
        for channel in (*CAMERA_CHANNELS, LIDAR_CHANNEL):
            if channel not in data:
                raise NuScenesError(
                    f'sample_data.sample_token = {sample["token"]!r}: the '
                    f'sample has no {channel} keyframe'
                )
            row = data[channel]
            _same_calibration(channel, first_data.setdefault(channel, row), row)
        max_cam_offset_us = max(
            max_cam_offset_us,
            *(abs(data[c]['timestamp'] - sample['timestamp']) for c in CAMERA_CHANNELS),
        )
        per_sample.append((sample, data))
    stamps_ns = np.array([int(s['timestamp']) * 1000 for s in samples], dtype=np.int64)
    if (np.diff(stamps_ns) <= 0).any():
        k = int(np.flatnonzero(np.diff(stamps_ns) <= 0)[0])
        raise NuScenesError(
            f'sample.timestamp does not increase along scene {scene_name!r}: '
            f'sample {samples[k]["token"]!r} {samples[k]["timestamp"]} then '
            f'{samples[k + 1]["token"]!r} {samples[k + 1]["timestamp"]}'
        )

    poses = [
        pose_matrix('ego_pose', tables.ego_pose(data[LIDAR_CHANNEL])) for _, data in per_sample
    ]
    offset = np.array([poses[0][0, 3], poses[0][1, 3], 0.0])
    xy = np.array([T[:2, 3] - offset[:2] for T in poses])
    yaw = np.array([math.atan2(T[1, 0], T[0, 0]) for T in poses])
    speed, yaw_rate = ego_motion(stamps_ns, xy, yaw)

    channel_of = {name: channel for channel, name in CAMERA_CHANNELS.items()}
    source_rig = CameraRig(
        tuple(_camera(tables, name, first_data[channel_of[name]]) for name in CAMERA_NAMES)
    )
    rig = source_rig.scaled(*image_size) if image_size is not None else source_rig
    lidar_calib = tables.calibrated_sensor(first_data[LIDAR_CHANNEL])

    track_ids: dict[str, int] = {}
    frames = []
    for i, (sample, data) in enumerate(per_sample):
        stamp = int(stamps_ns[i])
        ego = EgoState(
            stamp,
            float(xy[i, 0]),
            float(xy[i, 1]),
            float(yaw[i]),
            float(speed[i]),
            float(yaw_rate[i]),
            z_m=float(poses[i][2, 3]),
        )
        frames.append(
            KeyFrame(
                sample['token'],
                stamp,
                ego,
                detections_in_ego(tables, tables.annotations(sample), poses[i], stamp, track_ids),
                {
                    n: (tables.file_path(data[c]), data[c]['token'])
                    for c, n in CAMERA_CHANNELS.items()
                },
                (tables.file_path(data[LIDAR_CHANNEL]), data[LIDAR_CHANNEL]['token']),
            )
        )
    route = Route(int(stamps_ns[0]), xy) if len(xy) >= 2 else None
    sim_config = {
        'nuscenes_version': tables.version,
        'scene_token': scene['token'],
        'scene_name': scene['name'],
        'log_token': log_row['token'],
        'location': log_row['location'],
        'world_offset_global_m': [float(v) for v in offset],
        'world_frame': 'nuScenes global minus world_offset_global_m (x, y; z kept)',
        'frames': 'keyframes',
        'image_stamp': 'sample timestamp',
        'max_camera_offset_s': max_cam_offset_us * 1e-6,
        'tracks': len(track_ids),
    }
    return ScenePlan(
        scene,
        tuple(frames),
        rig,
        {c.name: (c.intrinsics.width, c.intrinsics.height) for c in source_rig.cameras},
        pose_matrix('calibrated_sensor', lidar_calib),
        offset,
        route,
        sim_config,
    )


def load_image(
    path: Path, token: str, size: tuple[int, int], out_size: tuple[int, int]
) -> np.ndarray:  # [H, W, 3] uint8 RGB
    """Decode a camera file to RGB, checked against its sample_data size, resized.

    Args:
        path: Image file.
        token: Its sample_data token (named in errors).
        size: (width, height) the sample_data record states [px].
        out_size: (width, height) wanted [px].

    Returns:
        [H, W, 3] uint8 RGB at out_size.

    Raises:
        NuScenesError: Undecodable file or another size than its record says.
    """
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise NuScenesError(
            f'sample_data.filename of sample_data {token!r}: cannot decode image {path}'
        )
    if (bgr.shape[1], bgr.shape[0]) != tuple(size):
        raise NuScenesError(
            f'sample_data.width/height = {size[0]}x{size[1]} (in sample_data '
            f'{token!r}) but {path} is {bgr.shape[1]}x{bgr.shape[0]}'
        )
    if tuple(out_size) != tuple(size):
        bgr = cv2.resize(bgr, tuple(out_size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_lidar_ego(
    path: Path,
    token: str,
    T_ego_lidar: np.ndarray,  # [4, 4]
) -> np.ndarray:  # [P, 3] float32
    """Read a .pcd.bin sweep and move its points into the ego frame.

    Args:
        path: LIDAR_TOP .pcd.bin (float32 x, y, z, intensity, ring per point).
        token: Its sample_data token (named in errors).
        T_ego_lidar: [4, 4] sensor pose in the ego frame (calibrated_sensor).

    Returns:
        [P, 3] float32 x, y, z [m] in the ego frame (non-finite points dropped).

    Raises:
        NuScenesError: The file is not a whole number of 5-float points.
    """
    raw = np.fromfile(path, dtype='<f4')
    if raw.size % LIDAR_FLOATS_PER_POINT:
        raise NuScenesError(
            f'sample_data.filename of sample_data {token!r}: {path} holds '
            f'{raw.size} float32, not whole {LIDAR_FLOATS_PER_POINT}-float '
            f'points'
        )
    xyz = raw.reshape(-1, LIDAR_FLOATS_PER_POINT)[:, :3].astype(np.float64)
    ok = np.isfinite(xyz).all(axis=1)
    if not ok.all():
        log.warning('%s: %d non-finite points dropped', path, int((~ok).sum()))
    return (xyz[ok] @ T_ego_lidar[:3, :3].T + T_ego_lidar[:3, 3]).astype(np.float32)


def write_episode(plan: ScenePlan, out: Path, info: EpisodeInfo) -> ImportResult:
    """Write a planned scene to `out` atomically (temporary file, then rename).

    Args:
        plan: From `plan_scene`.
        out: Output .mcap.
        info: Episode metadata.

    Returns:
        What was written.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f'.{out.name}.{os.getpid()}.partial')
    n_det = n_pts = 0
    done = False
    try:
        with RosEpisodeWriter(tmp, info) as writer:
            writer.write_static(plan.rig, plan.route, plan.frames[0].stamp_ns)
            for frame in plan.frames:
                images = {}
                for cam in plan.rig.cameras:
                    path, token = frame.images[cam.name]
                    images[cam.name] = load_image(
                        path,
                        token,
                        plan.source_sizes[cam.name],
                        (cam.intrinsics.width, cam.intrinsics.height),
                    )
                points = load_lidar_ego(*frame.lidar, plan.T_ego_lidar)
                writer.write_observation(
                    frame.stamp_ns, plan.rig, images, frame.ego, frame.detections
                )
                writer.write_points(frame.stamp_ns, points)
                n_det += len(frame.detections)
                n_pts += len(points)
        os.replace(tmp, out)
        done = True
    finally:
        if not done:
            tmp.unlink(missing_ok=True)
    return ImportResult(out, len(plan.frames), n_det, n_pts)


def import_scene(args: Args) -> ImportResult:
    """Convert the scene `args` names into an episode MCAP.

    Args:
        args: Dataset, scene, output and image size.

    Returns:
        What was written.

    Raises:
        NuScenesError: The dataset is incomplete or inconsistent (nothing is written).
    """
    tables = NuScenesTables(args.dataroot, args.version)
    size = (args.width, args.height) if args.width is not None else None
    plan = plan_scene(tables, args.scene, size)
    info = EpisodeInfo(
        source='nuscenes',
        scene_id=f'nuscenes:{plan.scene["name"]}',
        seed=-1,
        rig=plan.rig,
        anchor_grid=DEFAULT_ANCHOR_GRID,
        sim_config=plan.sim_config,
    )
    result = write_episode(plan, args.out, info)
    log.info(
        '%s: %s (%s) -> %s: %d frames, %d boxes, %d points',
        args.version,
        args.scene,
        plan.scene['token'],
        result.path,
        result.frames,
        result.detections,
        result.points,
    )
    return result


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: `python -m training.import_nuscenes --dataroot D --out ep.mcap`.

    Args:
        argv: Arguments (None: sys.argv).
    """
    logging.basicConfig(level=logging.INFO, format='%(message)s')
    args = tyro.cli(Args, args=argv)
    try:
        import_scene(args)
    except NuScenesError as exc:
        raise SystemExit(f'import_nuscenes: {exc}') from exc


if __name__ == '__main__':
    main()
