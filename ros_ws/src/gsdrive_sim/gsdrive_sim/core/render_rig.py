"""Render a Gaussian scene through the camera rig mounted on the ego pose.

The sky is not made of Gaussians: pixels the scene leaves uncovered (weight 1 - alpha) get
a vertical sky gradient computed from each pixel ray's elevation (zenith blue to a pale
horizon, and a dim ground tone below the horizon), replacing the config's flat background.
Pass `sky=False` to keep `RasterConfig.background` instead.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from gsdrive_msgs_py.core.rig import CameraRig
from gsdrive_sim.core.render import RasterConfig, RenderOutput, rasterize
from gsdrive_sim.core.scene import GaussianScene

SKY_ZENITH_RGB = (0.40, 0.58, 0.84)
SKY_HORIZON_RGB = (0.80, 0.85, 0.90)
GROUND_HAZE_RGB = (0.42, 0.43, 0.41)


def ego_pose(
    x_m: float, y_m: float, yaw_rad: float, z_m: float = 0.0, dtype: torch.dtype = torch.float64
) -> torch.Tensor:  # [4, 4]
    """T_world_ego of an ego at (x, y, z) with heading yaw on flat ground."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return torch.tensor(
        [[c, -s, 0.0, x_m], [s, c, 0.0, y_m], [0.0, 0.0, 1.0, z_m], [0.0, 0.0, 0.0, 1.0]],
        dtype=dtype,
    )


def rig_viewmats(T_world_ego: torch.Tensor, rig: CameraRig) -> torch.Tensor:  # [C, 4, 4]
    """World -> optical-frame matrices: inverse(T_world_ego @ T_ego_camera) per camera.

    Args:
        T_world_ego: [4, 4] ego pose in the world.
        rig: Camera rig (extrinsics T_ego_camera [C, 4, 4]).

    Returns:
        [C, 4, 4] T_camera_world in the dtype and device of T_world_ego.
    """
    if tuple(T_world_ego.shape) != (4, 4):
        raise ValueError(f'T_world_ego must be [4, 4], got {list(T_world_ego.shape)}')
    T_ec = torch.from_numpy(np.asarray(rig.T_ego_camera)).to(T_world_ego)
    T_wc = T_world_ego[None] @ T_ec  # [C, 4, 4]
    R, t = T_wc[:, :3, :3], T_wc[:, :3, 3:]
    Rt = R.transpose(1, 2)
    bottom = torch.zeros_like(T_wc[:, 3:, :])
    bottom[:, 0, 3] = 1.0
    return torch.cat([torch.cat([Rt, -Rt @ t], dim=2), bottom], dim=1)


def sky_image(
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
) -> torch.Tensor:  # [C, H, W, 3]
    """Sky gradient by pixel-ray elevation for cameras viewmats [C, 4, 4], Ks [C, 3, 3]."""
    dev, dt = viewmats.device, viewmats.dtype
    v, u = torch.meshgrid(
        torch.arange(height, device=dev, dtype=dt) + 0.5,
        torch.arange(width, device=dev, dtype=dt) + 0.5,
        indexing='ij',
    )
    pix = torch.stack([u, v, torch.ones_like(u)], -1)  # [H, W, 3]
    rays_cam = torch.einsum('cij,hwj->chwi', torch.linalg.inv(Ks.to(dt)), pix)
    R_wc = viewmats[:, :3, :3].transpose(1, 2)  # camera -> world
    rays = torch.einsum('cij,chwj->chwi', R_wc, rays_cam)
    elev = rays[..., 2] / rays.norm(dim=-1)  # sin(elevation) [C, H, W]
    zen = torch.tensor(SKY_ZENITH_RGB, device=dev, dtype=dt)
    hor = torch.tensor(SKY_HORIZON_RGB, device=dev, dtype=dt)
    gnd = torch.tensor(GROUND_HAZE_RGB, device=dev, dtype=dt)
    up = elev.clamp(0.0, 1.0).pow(0.6)[..., None]
    down = (-elev).clamp(0.0, 0.05)[..., None] / 0.05
    sky = hor + (zen - hor) * up
    return sky + (gnd - sky) * down


def render_rig(
    scene: GaussianScene,
    actor_poses: torch.Tensor | None,
    T_world_ego: torch.Tensor,
    rig: CameraRig,
    config: RasterConfig | None = None,
    backend: str = 'auto',
    device: torch.device | str = 'cpu',
    visible: torch.Tensor | None = None,
    sky: bool = True,
) -> RenderOutput:
    """Render every rig camera from the ego pose.

    Args:
        scene: Gaussian scene (moved to `device` if it is elsewhere).
        actor_poses: [A, 4, 4] or [A, 4] (x, y, z, yaw) actor poses in the world (None when
            the scene has no actors).
        T_world_ego: [4, 4] ego pose in the world.
        rig: Camera rig; every camera must have the same image size.
        config: Rasterizer options (default RasterConfig()).
        backend: Rasterizer backend ('auto', 'cpp', 'cpp_avx2', 'torch', 'gsplat').
        device: Device to render on.
        visible: [A] bool actor visibility (default all shown).
        sky: Replace the flat background with the sky gradient.

    Returns:
        RenderOutput with color [C, H, W, 3], depth [C, H, W], alpha [C, H, W], cameras in
        rig order.
    """
    config = RasterConfig() if config is None else config
    sizes = {(c.intrinsics.width, c.intrinsics.height) for c in rig.cameras}
    if len(sizes) != 1:
        raise ValueError(f'rig cameras have different image sizes {sorted(sizes)}')
    width, height = sizes.pop()
    device = torch.device(device)
    if scene.device != device:
        scene = scene.to(device)
    gaussians = scene.compose(
        None if actor_poses is None else actor_poses.to(device),
        None if visible is None else visible.to(device),
    )
    dtype = gaussians.means.dtype
    viewmats = rig_viewmats(T_world_ego.to(device=device, dtype=torch.float64), rig)
    Ks = torch.from_numpy(np.asarray(rig.K)).to(device=device, dtype=dtype)
    out = rasterize(gaussians, viewmats.to(dtype), Ks, width, height, config, backend)
    if not sky:
        return out
    bg = config.background_tensor(device, out.color.dtype)
    sky_rgb = sky_image(viewmats, Ks.to(torch.float64), width, height).to(out.color.dtype)
    color = out.color + (1.0 - out.alpha)[..., None] * (sky_rgb - bg)
    return RenderOutput(color, out.depth, out.alpha)


def to_rgb8(color: torch.Tensor) -> np.ndarray:  # [..., 3] float -> [..., 3] uint8
    """Rendered colour in [0, 1] as 8-bit RGB (what the node publishes and episodes hold)."""
    return (color.clamp(0.0, 1.0) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()


def depth_points(
    out: RenderOutput,
    rig: CameraRig,
    stride: int = 4,
    min_alpha: float = 0.95,
    max_range_m: float = 80.0,
) -> torch.Tensor:  # [P, 3] ego frame
    """Back-project a rig render's depth into points in the ego frame (a pseudo-LiDAR).

    Pixels on a `stride` grid whose accumulated alpha is at least `min_alpha` (a surface,
    not the sky) give the point at their expected surface depth (depth / alpha) along
    their ray, kept when within `max_range_m` of the camera.

    Args:
        out: A render of `rig` (depth [C, H, W], alpha [C, H, W]).
        rig: The rig it was rendered through (intrinsics and T_ego_camera).
        stride: Pixel step of the sampling grid (>= 1).
        min_alpha: Alpha a pixel needs to count as a surface, in (0, 1].
        max_range_m: Farthest depth kept [m].

    Returns:
        [P, 3] float32 points in the ego frame, cameras in rig order.
    """
    if stride < 1 or not 0.0 < min_alpha <= 1.0 or max_range_m <= 0.0:
        raise ValueError(
            f'need stride >= 1, min_alpha in (0, 1], max_range_m > 0; got '
            f'{stride}, {min_alpha}, {max_range_m}'
        )
    c, h, w = out.depth.shape
    if c != len(rig):
        raise ValueError(f'render has {c} cameras, the rig {len(rig)}')
    dev = out.depth.device
    v, u = torch.meshgrid(
        torch.arange(stride // 2, h, stride, device=dev),
        torch.arange(stride // 2, w, stride, device=dev),
        indexing='ij',
    )
    alpha = out.alpha[:, v, u].double()  # [C, h', w']
    z = out.depth[:, v, u].double() / alpha.clamp_min(1e-6)
    pix = torch.stack([u + 0.5, v + 0.5, torch.ones_like(u, dtype=torch.float64)], -1)
    K_inv = torch.linalg.inv(torch.from_numpy(np.asarray(rig.K)).to(dev, torch.float64))
    rays = torch.einsum('cij,hwj->chwi', K_inv, pix.double())  # z = 1 in the optical frame
    p_cam = rays * z[..., None]
    T = torch.from_numpy(np.asarray(rig.T_ego_camera)).to(dev, torch.float64)
    p_ego = torch.einsum('cij,chwj->chwi', T[:, :3, :3], p_cam) + T[:, None, None, :3, 3]
    keep = (alpha >= min_alpha) & (z > 0) & (z <= max_range_m)
    return p_ego[keep].float()
