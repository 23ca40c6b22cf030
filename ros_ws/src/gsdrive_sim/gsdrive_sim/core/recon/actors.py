"""Actor tracks of a reconstruction: each tracked object's box poses and its Gaussians.

A track's Gaussians live in its box frame (the scene's actor convention: origin at the
centre of the box's footprint, x forward, z up) and are placed in every frame by the
detection's pose, so one set of Gaussians is fitted to every view of the object. A track
seen on fewer than `min_pixels` training pixels keeps its template asset (`scene_out`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from gsdrive_sim.core.gaussians import GaussianSet
from gsdrive_sim.core.recon.scene_out import template_actor, track_table
from gsdrive_sim.core.recon.views import ViewSet, actor_mask
from gsdrive_sim.core.scene import quat_multiply, rotmat_to_quat


@dataclass(frozen=True, eq=False)
class ActorTrack:
    """One tracked object over the frames of a ViewSet.

    Attributes:
        track_id: The detections' track id.
        category: Its most frequent category.
        size: (length, width, height) [m], the median box.
        T_world_box: [F, 4, 4] float32 box pose per frame (identity where not seen).
        valid: [F] bool, seen in the frame.
        masks: [F, C, H, W] bool, its projected box per frame and camera.
        template: Its template Gaussians (box frame).
    """

    track_id: int
    category: str
    size: tuple[float, float, float]
    T_world_box: torch.Tensor  # [F, 4, 4]
    valid: torch.Tensor  # [F]
    masks: torch.Tensor  # [F, C, H, W]
    template: GaussianSet

    @property
    def pixels(self) -> int:
        return int(self.masks.sum())


def actor_tracks(views: ViewSet, sh_degree: int = 0) -> list[ActorTrack]:
    """Every track of the views' detections, in ascending track id (the scene's order)."""
    width, height = views.size
    T_ce = np.linalg.inv(np.asarray(views.rig.T_ego_camera))
    K = np.asarray(views.rig.K)
    out = []
    for tid, category, size in track_table(views.detections):
        f_n = views.num_frames
        T = np.tile(np.eye(4), (f_n, 1, 1))
        valid = np.zeros(f_n, bool)
        masks = np.zeros((f_n, len(views.camera_names), height, width), bool)
        for f, det in enumerate(views.detections):
            hit = np.flatnonzero(det.track_id == tid)
            if hit.size == 0:
                continue
            i = int(hit[0])
            c, s = np.cos(det.yaw_rad[i]), np.sin(det.yaw_rad[i])
            T_eb = np.eye(4)
            T_eb[:2, :2] = ((c, -s), (s, c))
            T_eb[:3, 3] = det.center_m[i] - np.array([0.0, 0.0, 0.5 * det.size_m[i, 2]])
            T[f] = views.ego_poses[f].cpu().numpy() @ T_eb
            valid[f] = True
            one = det.__class__(
                det.stamp_ns,
                det.frame_id,
                det.center_m[i : i + 1],
                det.size_m[i : i + 1],
                det.yaw_rad[i : i + 1],
                det.velocity_mps[i : i + 1],
                det.category[i : i + 1],
                det.track_id[i : i + 1],
                det.score[i : i + 1],
            )
            masks[f] = actor_mask(one, T_ce, K, width, height, dilate_px=0)
        node = template_actor(f'track_{tid}', category, size, sh_degree, tid)
        out.append(
            ActorTrack(
                tid,
                category,
                size,
                torch.from_numpy(T).float(),
                torch.from_numpy(valid),
                torch.from_numpy(masks),
                node.gaussians,
            )
        )
    return out


def place(
    gaussians: GaussianSet,
    T_world_box: torch.Tensor,  # [4, 4]
) -> GaussianSet:
    """Box-frame Gaussians in the world (differentiable; SH degree 0 needs no rotation)."""
    if gaussians.sh_degree > 0:
        raise ValueError('actor fitting supports SH degree 0 only')
    R, t = T_world_box[:3, :3].to(gaussians.means), T_world_box[:3, 3].to(gaussians.means)
    q = rotmat_to_quat(R[None]).expand(len(gaussians), 4)
    return GaussianSet(
        gaussians.means @ R.T + t,
        gaussians.log_scales,
        quat_multiply(q, gaussians.quats),
        gaussians.opacity_logits,
        gaussians.sh,
    )
