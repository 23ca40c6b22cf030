"""The slow, obvious reference twin of the rasterizer: the test oracle for tiny scenes.

Each Gaussian is projected on its own with explicit 3x3 matrices; each pixel then walks
every Gaussian that covers it, in ascending depth, through a literal Python compositing loop
with the cutoffs of RasterConfig. No tiles, no sorting tricks, no vectorised transmittance.
Differentiable by autograd (use float64 for gradient checks). Cost grows as C * H * W * N:
keep it to a few cameras of ~32 x 24 pixels and a handful of Gaussians.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gsdrive_sim.core.gaussians import GaussianSet, num_sh_coeffs, quat_to_rotmat
from gsdrive_sim.core.render.config import DEFAULT_CONFIG, RasterConfig, RenderOutput
from gsdrive_sim.core.render.project import check_cameras, resolve_sh_degree, sh_basis


def _project_one(
    mean: Tensor,
    log_scale: Tensor,
    quat: Tensor,
    opacity_logit: Tensor,
    sh: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    degree: int,
    config: RasterConfig,
) -> dict[str, Tensor] | None:
    """Screen-space Gaussian of one 3D Gaussian in one camera, None if culled."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    p = R @ mean + t
    z = p[2]
    if not config.near_m < float(z.detach()) < config.far_m:
        return None
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u, v = p[0] / z, p[1] / z
    mean2d = torch.stack([fx * u + cx, fy * v + cy])
    if config.clamp_jacobian:
        lim_x = 0.3 * 0.5 * width / fx
        lim_y = 0.3 * 0.5 * height / fy
        u = torch.clamp(u, float(-(cx / fx + lim_x)), float((width - cx) / fx + lim_x))
        v = torch.clamp(v, float(-(cy / fy + lim_y)), float((height - cy) / fy + lim_y))
    zero = torch.zeros((), dtype=mean.dtype, device=mean.device)
    J = torch.stack(
        [torch.stack([fx / z, zero, -fx * u / z]), torch.stack([zero, fy / z, -fy * v / z])]
    )  # [2, 3]
    Rg = quat_to_rotmat(quat[None])[0]
    cov3d = Rg @ torch.diag(torch.exp(2.0 * log_scale)) @ Rg.T
    blur = config.eps2d * torch.eye(2, dtype=mean.dtype, device=mean.device)
    cov2d = J @ R @ cov3d @ R.T @ J.T + blur
    if float(torch.linalg.det(cov2d.detach())) <= 1e-12:
        return None
    conic = torch.linalg.inv(cov2d)
    campos = -R.T @ t
    direction = (mean - campos) / torch.linalg.norm(mean - campos)
    rgb = sh_basis(direction[None], degree)[0] @ sh[: num_sh_coeffs(degree)] + 0.5
    return {
        'mean2d': mean2d,
        'conic': conic,
        'depth': z,
        'opacity': torch.sigmoid(opacity_logit),
        'rgb': torch.clamp(rgb, min=0.0),
    }


def rasterize_reference(
    gaussians: GaussianSet,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    config: RasterConfig = DEFAULT_CONFIG,
) -> RenderOutput:
    """Render like `rasterize`, one pixel and one Gaussian at a time.

    Args:
        gaussians: N Gaussians (tiny N).
        viewmats: [C, 4, 4] world -> camera optical frame.
        Ks: [C, 3, 3] intrinsics.
        width, height: Image size [px] (tiny).
        config: The same cutoffs as the fast paths.

    Returns:
        RenderOutput(color [C, H, W, 3], depth [C, H, W], alpha [C, H, W]).
    """
    check_cameras(viewmats, Ks, width, height, gaussians.device)
    dtype, dev = gaussians.means.dtype, gaussians.device
    degree = resolve_sh_degree(gaussians, config)
    bg = config.background_tensor(gaussians.device, dtype)
    power_min = -0.5 * config.sigma_cutoff**2
    colors, depths, alphas = [], [], []
    for c in range(viewmats.shape[0]):
        viewmat, K = viewmats[c].to(dtype), Ks[c].to(dtype)
        splats = []
        for n in range(len(gaussians)):
            s = _project_one(
                gaussians.means[n],
                gaussians.log_scales[n],
                gaussians.quats[n],
                gaussians.opacity_logits[n],
                gaussians.sh[n],
                viewmat,
                K,
                width,
                height,
                degree,
                config,
            )
            if s is not None:
                splats.append(s)
        # Front to back; Python's sort is stable, so equal depths keep the index order.
        splats.sort(key=lambda s: float(s['depth'].detach()))
        for j in range(height):
            for i in range(width):
                pixel = torch.tensor([i + 0.5, j + 0.5], dtype=dtype, device=dev)
                color = torch.zeros(3, dtype=dtype, device=dev)
                depth = torch.zeros((), dtype=dtype, device=dev)
                T = torch.ones((), dtype=dtype, device=dev)
                for s in splats:
                    d = pixel - s['mean2d']
                    power = -0.5 * (d @ s['conic'] @ d)
                    if not power_min <= float(power.detach()) <= 0.0:
                        continue
                    alpha = torch.clamp(s['opacity'] * torch.exp(power), max=config.alpha_max)
                    if float(alpha.detach()) < config.alpha_min:
                        continue
                    next_T = T * (1.0 - alpha)
                    if float(next_T.detach()) < config.transmittance_min:
                        break
                    color = color + alpha * T * s['rgb']
                    depth = depth + alpha * T * s['depth']
                    T = next_T
                colors.append(color + T * bg)
                depths.append(depth)
                alphas.append(1.0 - T)
    C = viewmats.shape[0]
    return RenderOutput(
        torch.stack(colors).reshape(C, height, width, 3),
        torch.stack(depths).reshape(C, height, width),
        torch.stack(alphas).reshape(C, height, width),
    )
