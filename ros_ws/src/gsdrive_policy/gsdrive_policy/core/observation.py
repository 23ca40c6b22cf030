"""The policy's observation batch and its conversion from the gsdrive_msgs_py.core types.

The paper's state S_t = (images, agent detections, K, E), plus the ego state and route the
issue adds. Conversion (`observation_from_core`), documented choices:
- images: one [H, W, 3] uint8 RGB array per camera, in the rig's order; each resized
  (bilinear, antialiased) to the config's input size, with its K rescaled to match
  (`CameraRig.scaled`), so the cameras of one rig may differ in size (a pinhole camera
  resampled by sx, sy is the pinhole camera with fx, cx scaled by sx and fy, cy by sy).
  E = the rig's T_ego_camera (optical frame -> ego frame).
- detections: boxes in the ego frame, or in the world frame (then moved into the ego frame
  with the ego pose, yaw and velocity rotated); any other frame is a ValueError. Static
  map obstacles (track ids from STATIC_TRACK_ID_BASE up: the sim's parked cars, cones,
  barriers) are kept only with `FusionConfig.use_static_detections` (configs trained
  before the sim published them never saw any). The `max_agents` nearest (xy distance)
  are kept. None or an empty set gives N = 0.
- ego: (speed_mps, yaw_rate_rps).
- route: the world polyline moved into the ego frame, then resampled at `route_points`
  points spaced `route_spacing_m` along the arc, starting at the polyline point nearest
  to the ego; past the end the last vertex repeats.
- road edges (`FusionConfig.use_road_edges` only): the route's edge polylines
  (`Route.left_edge_xy`, `right_edge_xy`, one point per route vertex) interpolated at the
  same arc lengths as the route points, in the ego frame; a route without edges is a
  ValueError for such a config.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from gsdrive_msgs_py.core import (
    EGO_FRAME,
    WORLD_FRAME,
    CameraRig,
    Detections,
    EgoState,
    Route,
    nuscenes_rig,
)
from gsdrive_msgs_py.core.geometry import polyline_feet
from gsdrive_msgs_py.core.types import agent_detections
from gsdrive_policy.core.agents import DETECTION_DIM, detection_rows
from gsdrive_policy.core.config import PolicyConfig


@dataclass(frozen=True)
class Observation:
    """A batch of policy inputs (tensors on one device).

    Attributes:
        images: [B, C, 3, H, W] RGB in [0, 1], or None (image-free config).
        K: [B, C, 3, 3] intrinsics at H x W, or None.
        T_ego_camera: [B, C, 4, 4] optical frame -> ego frame, or None.
        detections: [B, N, DETECTION_DIM] padded rows (agents.DETECTION_FIELDS), N >= 0.
        detection_mask: [B, N] bool, True = a real detection.
        ego: [B, 2] (speed [m/s], yaw rate [rad/s]).
        route: [B, P, 2] route points in the ego frame [m].
        road_edges: [B, P, 2, 2] the drivable area's edge (left, right) beside each route
            point, ego frame [m], or None (configs without `use_road_edges`).
    """

    images: Tensor | None
    K: Tensor | None
    T_ego_camera: Tensor | None
    detections: Tensor
    detection_mask: Tensor
    ego: Tensor
    route: Tensor
    road_edges: Tensor | None = None

    def __post_init__(self) -> None:
        b = self.ego.shape[0]
        if self.ego.shape != (b, 2):
            raise ValueError(f'ego must be [B, 2], got {list(self.ego.shape)}')
        if self.route.ndim != 3 or self.route.shape[0] != b or self.route.shape[2] != 2:
            raise ValueError(f'route must be [{b}, P, 2], got {list(self.route.shape)}')
        d = self.detections
        if d.ndim != 3 or d.shape[0] != b or d.shape[2] != DETECTION_DIM:
            raise ValueError(f'detections must be [{b}, N, {DETECTION_DIM}], got {list(d.shape)}')
        if self.detection_mask.shape != d.shape[:2] or self.detection_mask.dtype != torch.bool:
            raise ValueError(
                f'detection_mask must be bool {list(d.shape[:2])}, got '
                f'{self.detection_mask.dtype} {list(self.detection_mask.shape)}'
            )
        r = self.road_edges
        if r is not None and tuple(r.shape) != (b, self.route.shape[1], 2, 2):
            raise ValueError(
                f'road_edges must be [{b}, {self.route.shape[1]}, 2, 2], got {list(r.shape)}'
            )
        cams = (self.images, self.K, self.T_ego_camera)
        if any(x is None for x in cams) and not all(x is None for x in cams):
            raise ValueError('images, K and T_ego_camera must be given together')
        if self.images is not None:
            im, c = self.images, self.images.shape[1]
            if im.ndim != 5 or im.shape[0] != b or im.shape[2] != 3:
                raise ValueError(f'images must be [{b}, C, 3, H, W], got {list(im.shape)}')
            if self.K.shape != (b, c, 3, 3):
                raise ValueError(f'K must be [{b}, {c}, 3, 3], got {list(self.K.shape)}')
            if self.T_ego_camera.shape != (b, c, 4, 4):
                raise ValueError(
                    f'T_ego_camera must be [{b}, {c}, 4, 4], got {list(self.T_ego_camera.shape)}'
                )

    @property
    def batch_size(self) -> int:
        return self.ego.shape[0]

    def to(self, device: torch.device | str) -> Observation:
        """The same batch on `device`."""

        def mv(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.to(device)

        return Observation(
            mv(self.images),
            mv(self.K),
            mv(self.T_ego_camera),
            self.detections.to(device),
            self.detection_mask.to(device),
            self.ego.to(device),
            self.route.to(device),
            mv(self.road_edges),
        )

    def repeat_interleave(self, k: int) -> Observation:
        """Each sample repeated k times in a row: batch B -> B k."""

        def rep(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.repeat_interleave(k, dim=0)

        return Observation(
            rep(self.images),
            rep(self.K),
            rep(self.T_ego_camera),
            rep(self.detections),
            rep(self.detection_mask),
            rep(self.ego),
            rep(self.route),
            rep(self.road_edges),
        )

    def select(self, index: Tensor) -> Observation:
        """The sub-batch at `index` ([K] long, on the batch's device), in that order."""

        def take(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.index_select(0, index)

        return Observation(
            take(self.images),
            take(self.K),
            take(self.T_ego_camera),
            take(self.detections),
            take(self.detection_mask),
            take(self.ego),
            take(self.route),
            take(self.road_edges),
        )

    @staticmethod
    def collate(items: Sequence[Observation]) -> Observation:
        """Concatenate batches, padding detections to the largest N."""
        if not items:
            raise ValueError('collate needs at least one observation')
        n = max(o.detections.shape[1] for o in items)
        dets, masks = [], []
        for o in items:
            pad = n - o.detections.shape[1]
            dets.append(F.pad(o.detections, (0, 0, 0, pad)))
            masks.append(F.pad(o.detection_mask, (0, pad), value=False))

        def cat(name: str) -> Tensor | None:
            vals = [getattr(o, name) for o in items]
            if all(v is None for v in vals):
                return None
            if any(v is None for v in vals):
                raise ValueError(f'cannot collate observations with and without {name}')
            return torch.cat(vals)

        return Observation(
            cat('images'),
            cat('K'),
            cat('T_ego_camera'),
            torch.cat(dets),
            torch.cat(masks),
            cat('ego'),
            cat('route'),
            cat('road_edges'),
        )


# Not `geometry.world_to_ego`: the same frame change, but as a matrix product, which rounds
# differently in the last bit; the shipped checkpoints trained on, and recorded episodes
# replay, these observations bit for bit.
def _world_to_ego(ego: EgoState) -> tuple[np.ndarray, np.ndarray]:  # [2, 2], [2]
    c, s = np.cos(ego.yaw_rad), np.sin(ego.yaw_rad)
    R_ego_world = np.array([[c, s], [-s, c]])
    return R_ego_world, np.array([ego.x_m, ego.y_m])


def _route_samples(
    route: Route,
    ego: EgoState,
    num_points: int,
    spacing_m: float,
) -> tuple[np.ndarray, np.ndarray]:  # s [P], cum [N] route arc [m]
    """The arc lengths of the P route samples ahead of the ego and of every vertex."""
    if route.frame_id != WORLD_FRAME:
        raise ValueError(f'route must be in {WORLD_FRAME!r}, got {route.frame_id!r}')
    pts = _to_ego(route.points_xy, ego)  # [N, 2] ego frame
    seg = pts[1:] - pts[:-1]  # [N-1, 2]
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])  # [N]
    # The ego (the origin) on its nearest segment, searched over the whole route: the
    # policy sees one observation, with no previous arc length to follow.
    u, dist2 = polyline_feet(np.zeros((1, 2)), pts[:-1], seg, np.maximum(seg_len**2, 1e-12))
    k = int(np.argmin(dist2[0]))
    s0 = cum[k] + u[0, k] * seg_len[k]
    return np.minimum(s0 + spacing_m * np.arange(num_points), cum[-1]), cum


def _to_ego(
    xy: np.ndarray,  # [N, 2] world [m]
    ego: EgoState,
) -> np.ndarray:  # [N, 2] ego frame [m]
    R, t = _world_to_ego(ego)
    return (xy - t) @ R.T


def _interp_polyline(
    s: np.ndarray,  # [P] arc lengths [m]
    cum: np.ndarray,  # [N] arc length of each vertex [m]
    pts: np.ndarray,  # [N, 2]
) -> np.ndarray:  # [P, 2] float32
    x = np.interp(s, cum, pts[:, 0])
    y = np.interp(s, cum, pts[:, 1])
    return np.stack([x, y], axis=1).astype(np.float32)


def route_in_ego_frame(
    route: Route, ego: EgoState, num_points: int, spacing_m: float
) -> np.ndarray:
    """Resample a world-frame route into `num_points` ego-frame points ahead of the ego.

    Args:
        route: Polyline in the world frame.
        ego: Ego pose (world frame).
        num_points: P.
        spacing_m: Arc spacing [m].

    Returns:
        [P, 2] float32 points (x fwd, y left) [m], the first nearest to the ego.
    """
    s, cum = _route_samples(route, ego, num_points, spacing_m)
    return _interp_polyline(s, cum, _to_ego(route.points_xy, ego))


def road_edges_in_ego_frame(
    route: Route, ego: EgoState, num_points: int, spacing_m: float
) -> np.ndarray:
    """The route's road edges beside the `route_in_ego_frame` points, in the ego frame.

    Edge point i belongs to route vertex i, so each edge is interpolated at the route
    samples' arc lengths along the route (not along the edge itself).

    Args:
        route: Polyline in the world frame, with its edges.
        ego: Ego pose (world frame).
        num_points: P.
        spacing_m: Arc spacing [m].

    Returns:
        [P, 2, 2] float32 (left, right) x (x fwd, y left) [m].

    Raises:
        ValueError: the route carries no edges.
    """
    if not route.has_edges:
        raise ValueError(
            'the route carries no road edges (a config with use_road_edges '
            "needs them: the sim's route, or the route with its edge topics)"
        )
    s, cum = _route_samples(route, ego, num_points, spacing_m)
    return np.stack(
        [
            _interp_polyline(s, cum, _to_ego(route.left_edge_xy, ego)),
            _interp_polyline(s, cum, _to_ego(route.right_edge_xy, ego)),
        ],
        axis=1,
    )


def detections_in_ego_frame(
    detections: Detections | None, ego: EgoState, max_agents: int, static: bool = True
) -> np.ndarray:
    """Detection rows (agents.DETECTION_FIELDS) in the ego frame, nearest first.

    Args:
        detections: Boxes in the ego or the world frame, or None.
        ego: Ego pose (used for world-frame boxes).
        max_agents: Rows kept at most.
        static: Keep the static map obstacles (track ids from STATIC_TRACK_ID_BASE up);
            False drops them before the nearest are chosen.

    Returns:
        [N, DETECTION_DIM] float32, N <= max_agents.
    """
    if detections is not None and not static:
        detections = agent_detections(detections)
    if detections is None or len(detections) == 0:
        return np.zeros((0, DETECTION_DIM), dtype=np.float32)
    center, vel, yaw = (
        detections.center_m.copy(),
        detections.velocity_mps.copy(),
        detections.yaw_rad.copy(),
    )
    if detections.frame_id == WORLD_FRAME:
        R, t = _world_to_ego(ego)
        center[:, :2] = (center[:, :2] - t) @ R.T
        center[:, 2] -= ego.z_m
        vel[:, :2] = vel[:, :2] @ R.T
        yaw = yaw - ego.yaw_rad
    elif detections.frame_id != EGO_FRAME:
        raise ValueError(
            f'detections must be in {EGO_FRAME!r} or {WORLD_FRAME!r}, got {detections.frame_id!r}'
        )
    rows = detection_rows(
        center, detections.size_m, yaw, vel, detections.score, detections.category
    )
    order = np.argsort(np.linalg.norm(center[:, :2], axis=1), kind='stable')[:max_agents]
    return rows[order]


def observation_from_core(
    images: Sequence[np.ndarray] | None,
    rig: CameraRig | None,
    ego: EgoState,
    route: Route,
    detections: Detections | None,
    cfg: PolicyConfig,
    device: torch.device | str = 'cpu',
) -> Observation:
    """One observation (B = 1) from the shared core types.

    Args:
        images: C arrays [H, W, 3] uint8 RGB in rig order (None for the image-free config).
        rig: The rig the images were taken with (None for the image-free config).
        ego: Ego state (pose, speed, yaw rate).
        route: Route polyline (world frame).
        detections: Agent boxes, or None.
        cfg: Policy config (input size, max_agents, route sampling).
        device: Device of the returned tensors.

    Returns:
        Observation with B = 1.
    """
    im = K = T = None
    if cfg.use_images:
        if images is None or rig is None:
            raise ValueError(f'config {cfg.name!r} needs images and a rig')
        if len(images) != len(rig) or len(images) != cfg.num_cameras:
            raise ValueError(
                f'got {len(images)} images for a {len(rig)}-camera rig; config '
                f'{cfg.name!r} expects {cfg.num_cameras}'
            )
        size = (cfg.image_height, cfg.image_width)
        frames = []
        for cam, img in zip(rig.cameras, images, strict=True):
            arr = np.asarray(img)
            if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
                raise ValueError(
                    f'camera {cam.name!r}: image must be uint8 [H, W, 3], '
                    f'got {arr.dtype} {list(arr.shape)}'
                )
            if arr.shape[:2] != (cam.intrinsics.height, cam.intrinsics.width):
                raise ValueError(
                    f'camera {cam.name!r}: image {arr.shape[1]}x{arr.shape[0]} '
                    f'but intrinsics {cam.intrinsics.width}x'
                    f'{cam.intrinsics.height}'
                )
            x = torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1)  # [3, h, w]
            x = x.to(device=device, dtype=torch.float32) / 255.0
            if x.shape[-2:] != size:  # per camera: the rig's cameras may differ in size
                x = (
                    F.interpolate(
                        x.unsqueeze(0),
                        size=size,
                        mode='bilinear',
                        antialias=True,
                        align_corners=False,
                    )
                    .squeeze(0)
                    .clamp(0.0, 1.0)
                )
            frames.append(x)
        scaled = rig.scaled(cfg.image_width, cfg.image_height)
        im = torch.stack(frames).unsqueeze(0)  # [1, C, 3, H, W]
        K = torch.tensor(scaled.K, dtype=torch.float32, device=device).unsqueeze(0)
        T = torch.tensor(scaled.T_ego_camera, dtype=torch.float32, device=device).unsqueeze(0)
    fusion = cfg.fusion
    rows = detections_in_ego_frame(
        detections, ego, fusion.max_agents, fusion.use_static_detections
    )
    det = torch.from_numpy(rows).to(device).unsqueeze(0)  # [1, N, D]
    mask = torch.ones(det.shape[:2], dtype=torch.bool, device=device)
    ego_t = torch.tensor([[ego.speed_mps, ego.yaw_rate_rps]], dtype=torch.float32, device=device)
    r = route_in_ego_frame(route, ego, fusion.route_points, fusion.route_spacing_m)
    route_t = torch.from_numpy(r).to(device).unsqueeze(0)
    edges_t = None
    if fusion.use_road_edges:
        e = road_edges_in_ego_frame(route, ego, fusion.route_points, fusion.route_spacing_m)
        edges_t = torch.from_numpy(e).to(device).unsqueeze(0)  # [1, P, 2, 2]
    return Observation(im, K, T, det, mask, ego_t, route_t, edges_t)


def synthetic_observation(
    cfg: PolicyConfig, batch: int, num_agents: int, generator: torch.Generator
) -> Observation:
    """A random but well-formed observation batch for `cfg` (tests, reference outputs).

    Deterministic in the generator's seed: images uniform in [0, 1] on the nuScenes rig at
    the config's size, detections ~ N(0, 10 m), speed in [0, 10) m/s, a gently bent route
    (and, for `use_road_edges` configs, edges 3-5 m either side of it, drawn after
    everything else so the other fields do not depend on the flag).
    """
    g = generator
    im = K = T = None
    if cfg.use_images:
        rig = nuscenes_rig(cfg.image_width, cfg.image_height)
        im = torch.rand(batch, cfg.num_cameras, 3, cfg.image_height, cfg.image_width, generator=g)
        K = torch.tensor(rig.K, dtype=torch.float32).expand(batch, -1, -1, -1).clone()
        T = torch.tensor(rig.T_ego_camera, dtype=torch.float32).expand(batch, -1, -1, -1).clone()
    det = torch.randn(batch, num_agents, DETECTION_DIM, generator=g) * 10.0
    mask = torch.ones(batch, num_agents, dtype=torch.bool)
    ego = torch.stack(
        [torch.rand(batch, generator=g) * 10.0, torch.randn(batch, generator=g) * 0.1], dim=1
    )
    steps = torch.arange(cfg.fusion.route_points, dtype=torch.float32) * 4.0
    route = torch.stack(
        [steps.expand(batch, -1), torch.randn(batch, 1, generator=g) * steps * 0.05], dim=-1
    )
    edges = None
    if cfg.fusion.use_road_edges:
        width = 3.0 + 2.0 * torch.rand(batch, 1, 2, generator=g)  # [B, 1, 2] (left, right)
        edges = torch.stack(
            [
                route + width[..., :1] * torch.tensor([0.0, 1.0]),
                route - width[..., 1:] * torch.tensor([0.0, 1.0]),
            ],
            dim=2,
        )
    return Observation(im, K, T, det, mask, ego, route, edges)
