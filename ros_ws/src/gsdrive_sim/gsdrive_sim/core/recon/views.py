"""Training views of a reconstruction: the logged cameras of an episode as tensors.

An episode MCAP (the sim's, a recording of a real car, the nuScenes importer's) becomes a
`ViewSet`: per frame the six images, each camera's T_camera_world and intrinsics, a mask of
the static background (pixels inside the projected actor boxes are excluded) and a sparse
depth map from the frame's LiDAR / depth points. Frames are split into training and
held-out frames by index (`holdout_every`).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from gsdrive_msgs_py.core.episode import EpisodeReader, Frame
from gsdrive_msgs_py.core.mcap_io import EpisodeInfo
from gsdrive_msgs_py.core.rig import CameraRig
from gsdrive_msgs_py.core.types import Detections, agent_detections
from gsdrive_sim.core.render_rig import rig_viewmats, sky_image

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class ViewSet:
    """F frames of C cameras, all the same size.

    Attributes:
        images: [F, C, H, W, 3] float32 RGB in [0, 1].
        viewmats: [F, C, 4, 4] float32 T_camera_world (optical frame).
        Ks: [F, C, 3, 3] float32 intrinsics.
        masks: [F, C, H, W] bool, True on static background (outside every actor box).
        depth: [F, C, H, W] float32 LiDAR depth along the optical axis [m], 0 = none.
        sky: [F, C, H, W, 3] float32 sky colour of each pixel ray (`render_rig.sky_image`).
        points_world: [P, 3] float32 every frame's points in the world frame.
        ego_poses: [F, 4, 4] float64 T_world_ego.
        detections: The frame's actor boxes (ego frame), one per frame.
        camera_names: C names in rig order.
        rig: The camera rig of the first frame.
        info: The episode's metadata, when it has any.
        stamps_ns: F frame stamps.
    """

    images: torch.Tensor  # [F, C, H, W, 3]
    viewmats: torch.Tensor  # [F, C, 4, 4]
    Ks: torch.Tensor  # [F, C, 3, 3]
    masks: torch.Tensor  # [F, C, H, W]
    depth: torch.Tensor  # [F, C, H, W]
    sky: torch.Tensor  # [F, C, H, W, 3]
    points_world: torch.Tensor  # [P, 3]
    ego_poses: torch.Tensor  # [F, 4, 4]
    detections: tuple[Detections, ...]
    camera_names: tuple[str, ...]
    rig: CameraRig
    info: EpisodeInfo | None
    stamps_ns: tuple[int, ...]

    @property
    def num_frames(self) -> int:
        return self.images.shape[0]

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) [px]."""
        return self.images.shape[3], self.images.shape[2]

    def subset(self, frames: list[int] | torch.Tensor) -> ViewSet:
        """The same views restricted to some frames (points kept whole)."""
        idx = torch.as_tensor(frames, dtype=torch.long)
        pick = idx.tolist()
        return ViewSet(
            self.images[idx],
            self.viewmats[idx],
            self.Ks[idx],
            self.masks[idx],
            self.depth[idx],
            self.sky[idx],
            self.points_world,
            self.ego_poses[idx],
            tuple(self.detections[i] for i in pick),
            self.camera_names,
            self.rig,
            self.info,
            tuple(self.stamps_ns[i] for i in pick),
        )

    def to(self, device: torch.device | str) -> ViewSet:
        d = torch.device(device)
        return ViewSet(
            self.images.to(d),
            self.viewmats.to(d),
            self.Ks.to(d),
            self.masks.to(d),
            self.depth.to(d),
            self.sky.to(d),
            self.points_world.to(d),
            self.ego_poses,
            self.detections,
            self.camera_names,
            self.rig,
            self.info,
            self.stamps_ns,
        )


def split_frames(num_frames: int, holdout_every: int) -> tuple[list[int], list[int]]:
    """(training, held-out) frame indices: every `holdout_every`-th frame from frame
    `holdout_every // 2` is held out (0: none)."""
    if holdout_every < 0:
        raise ValueError(f'holdout_every must be >= 0, got {holdout_every}')
    held = [] if holdout_every == 0 else list(range(holdout_every // 2, num_frames, holdout_every))
    train = [i for i in range(num_frames) if i not in set(held)]
    if not train:
        raise ValueError(
            f'{num_frames} frames leave none for training at holdout_every {holdout_every}'
        )
    return train, held


def box_corners_ego(det: Detections, samples: int = 5) -> np.ndarray:  # [N, S^3, 3]
    """Points on a grid through each detection box (centre, size l w h, yaw), ego frame."""
    g = np.linspace(-0.5, 0.5, samples)
    grid = np.stack(np.meshgrid(g, g, g, indexing='ij'), -1).reshape(-1, 3)  # [S^3, 3]
    local = grid[None] * det.size_m[:, None, :]  # [N, S^3, 3]
    c, s = np.cos(det.yaw_rad)[:, None], np.sin(det.yaw_rad)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], -1) + det.center_m[:, None, :]


def actor_mask(
    det: Detections,
    T_camera_ego: np.ndarray,  # [C, 4, 4]
    K: np.ndarray,  # [C, 3, 3]
    width: int,
    height: int,
    dilate_px: int = 2,
    near_m: float = 0.1,
) -> np.ndarray:  # [C, H, W] bool, True inside an actor
    """Pixels covered by the projected detection boxes (the convex hull of each box's grid
    points in front of the camera), dilated by `dilate_px`."""
    out = np.zeros((T_camera_ego.shape[0], height, width), np.uint8)
    if len(det) == 0:
        return out.astype(bool)
    pts = box_corners_ego(det).reshape(-1, 3)
    n_per = pts.shape[0] // len(det)
    for c in range(T_camera_ego.shape[0]):
        p = pts @ T_camera_ego[c, :3, :3].T + T_camera_ego[c, :3, 3]
        for i in range(len(det)):
            q = p[i * n_per : (i + 1) * n_per]
            q = q[q[:, 2] > near_m]
            if len(q) < 3:
                continue
            uv = q @ K[c].T
            uv = uv[:, :2] / uv[:, 2:3]
            if (
                uv[:, 0].max() < 0
                or uv[:, 0].min() > width
                or uv[:, 1].max() < 0
                or uv[:, 1].min() > height
            ):
                continue
            uv = np.clip(uv, -4 * width, 5 * width)
            hull = cv2.convexHull(np.round(uv - 0.5).astype(np.int32))
            cv2.fillConvexPoly(out[c], hull, 1)
    if dilate_px:
        k = np.ones((2 * dilate_px + 1, 2 * dilate_px + 1), np.uint8)
        out = np.stack([cv2.dilate(m, k) for m in out])
    return out.astype(bool)


def sparse_depth(
    points_ego: np.ndarray,
    T_camera_ego: np.ndarray,  # [P, 3], [C, 4, 4]
    K: np.ndarray,
    width: int,
    height: int,
    near_m: float = 0.1,
) -> np.ndarray:  # [C, H, W] float32, 0 = no point
    """The nearest point's optical-axis depth at each pixel a point projects into."""
    out = np.zeros((T_camera_ego.shape[0], height, width), np.float32)
    for c in range(T_camera_ego.shape[0]):
        p = points_ego @ T_camera_ego[c, :3, :3].T + T_camera_ego[c, :3, 3]
        p = p[p[:, 2] > near_m]
        uv = p @ K[c].T
        u = np.floor(uv[:, 0] / uv[:, 2]).astype(np.int64)
        v = np.floor(uv[:, 1] / uv[:, 2]).astype(np.int64)
        ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        u, v, z = u[ok], v[ok], p[ok, 2].astype(np.float32)
        order = np.argsort(-z)  # far first: the nearest write wins
        out[c, v[order], u[order]] = z[order]
    return out


def views_from_frames(
    frames: list[Frame],
    rig: CameraRig | None = None,
    info: EpisodeInfo | None = None,
    mask_actors: bool = True,
) -> ViewSet:
    """Tensors of a list of episode frames (each needs ego odometry and a rig).

    Args:
        frames: Frames with every rig camera, an ego state and (optionally) points.
        rig: The rig (default: the first frame's, with its intrinsics).
        info: Episode metadata to carry along.
        mask_actors: Exclude pixels inside projected detection boxes from the background.

    Static map obstacles among the detections (the sim's parked cars and cones,
    `agent_detections`) are background, as they were before the sim published them: only
    the other tracks are masked out and become actors.
    """
    if not frames:
        raise ValueError('no frames to reconstruct from')
    frames = [dataclasses.replace(f, detections=agent_detections(f.detections)) for f in frames]
    rig = rig or frames[0].rig or (info.rig if info is not None else None)
    if rig is None:
        raise ValueError('the episode has no camera rig (topic camera/rig) and none was given')
    names = rig.names
    sizes = {(c.intrinsics.width, c.intrinsics.height) for c in rig.cameras}
    if len(sizes) != 1:
        raise ValueError(f'rig cameras have different image sizes {sorted(sizes)}')
    width, height = sizes.pop()
    images, viewmats, Ks, masks, depth, poses, points = [], [], [], [], [], [], []
    T_ce = np.linalg.inv(np.asarray(rig.T_ego_camera))  # [C, 4, 4]
    K = np.asarray(rig.K)
    for k, f in enumerate(frames):
        if f.ego is None:
            raise ValueError(
                f'frame {k} (stamp {f.stamp_ns}) has no ego odometry: the '
                'reconstruction needs a pose per frame'
            )
        missing = [n for n in names if n not in f.images]
        if missing:
            raise ValueError(f'frame {k} (stamp {f.stamp_ns}) misses cameras {missing}')
        for n in names:
            if f.images[n].shape != (height, width, 3):
                raise ValueError(
                    f'frame {k} camera {n}: image {list(f.images[n].shape)}, '
                    f'the rig says {[height, width, 3]}'
                )
        T_we = f.ego.T_world_ego
        poses.append(T_we)
        viewmats.append(rig_viewmats(torch.from_numpy(T_we), rig))
        Ks.append(K)
        images.append(np.stack([f.images[n] for n in names]))
        m = (
            ~actor_mask(f.detections, T_ce, K, width, height)
            if mask_actors
            else np.ones((len(names), height, width), bool)
        )
        masks.append(m)
        if f.points is not None and len(f.points):
            depth.append(sparse_depth(f.points.astype(np.float64), T_ce, K, width, height))
            points.append(f.points.astype(np.float64) @ T_we[:3, :3].T + T_we[:3, 3])
        else:
            depth.append(np.zeros((len(names), height, width), np.float32))
    vm = torch.stack(viewmats)  # [F, C, 4, 4] float64
    Kt = torch.from_numpy(np.stack(Ks))
    sky = torch.stack([sky_image(v, k, width, height) for v, k in zip(vm, Kt, strict=True)])
    pts = torch.from_numpy(np.concatenate(points)).float() if points else torch.zeros(0, 3)
    return ViewSet(
        images=torch.from_numpy(np.stack(images)).float() / 255.0,
        viewmats=vm.float(),
        Ks=Kt.float(),
        masks=torch.from_numpy(np.stack(masks)),
        depth=torch.from_numpy(np.stack(depth)),
        sky=sky.float(),
        points_world=pts,
        ego_poses=torch.from_numpy(np.stack(poses)),
        detections=tuple(f.detections for f in frames),
        camera_names=names,
        rig=rig,
        info=info,
        stamps_ns=tuple(f.stamp_ns for f in frames),
    )


def load_views(
    path: str | Path, every: int = 1, max_frames: int | None = None, mask_actors: bool = True
) -> ViewSet:
    """The views of an episode MCAP (its first episode), every `every`-th frame."""
    if every < 1:
        raise ValueError(f'every must be >= 1, got {every}')
    reader = EpisodeReader(path)
    frames: list[Frame] = []
    for i, f in enumerate(reader):
        if f.episode_index > 0:
            log.warning('%s holds several episodes; reconstructing from the first', path)
            break
        if i % every == 0:
            frames.append(f)
        if max_frames is not None and len(frames) >= max_frames:
            break
    if not frames:
        raise ValueError(f'{path}: no complete frame (six cameras) to reconstruct from')
    return views_from_frames(frames, info=reader.info, mask_actors=mask_actors)
