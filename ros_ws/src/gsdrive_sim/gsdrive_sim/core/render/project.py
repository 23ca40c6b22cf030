"""Stage 1 of 3: project 3D Gaussians into every camera (EWA splatting) and shade them.

Plain torch ops, batched over cameras, so autograd gives the projection backward for every
backend (the compiled path hands gradients w.r.t. these outputs back to autograd).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from gsdrive_sim.core.gaussians import (
    SH_C0,
    GaussianSet,
    num_sh_coeffs,
    quat_to_rotmat,
    sh_basis,
)
from gsdrive_sim.core.render.config import RasterConfig


class Projection(NamedTuple):
    """Per camera and Gaussian screen-space quantities (camera-major: index c * N + n).

    Attributes:
        means2d: [C, N, 2] projected centre [px] (pixel (i, j) has its centre at i + 0.5).
        conics: [C, N, 3] (a, b, c) of the inverse 2D covariance [[a, b], [b, c]] [1/px^2].
        depths: [C, N] camera depth z of the centre [m].
        opacities: [C, N] peak opacity sigmoid(logit).
        colors: [C, N, 3] RGB from SH, max(sh_eval + 0.5, 0).
        radii: [C, N, 2] half extents (x, y) of the support ellipse [px]; 0 where culled.
        valid: [C, N] bool, False where culled (near/far, opacity < alpha_min, off screen).
        support2: [C, N] r^2 = min(sigma_cutoff^2, 2 ln(opacity / alpha_min)): a pixel at
            Mahalanobis distance d can only be hit if d^2 <= r^2 (no gradient).
    """

    means2d: Tensor  # [C, N, 2]
    conics: Tensor  # [C, N, 3]
    depths: Tensor  # [C, N]
    opacities: Tensor  # [C, N]
    colors: Tensor  # [C, N, 3]
    radii: Tensor  # [C, N, 2]
    valid: Tensor  # [C, N]
    support2: Tensor  # [C, N]


def check_cameras(
    viewmats: Tensor, Ks: Tensor, width: int, height: int, device: torch.device
) -> None:
    """Raise ValueError on badly shaped or placed camera tensors."""
    if viewmats.ndim != 3 or tuple(viewmats.shape[1:]) != (4, 4):
        raise ValueError(f'viewmats must be [C, 4, 4], got {list(viewmats.shape)}')
    if Ks.ndim != 3 or tuple(Ks.shape[1:]) != (3, 3) or Ks.shape[0] != viewmats.shape[0]:
        raise ValueError(
            f'Ks must be [C, 3, 3] with C = {viewmats.shape[0]}, got {list(Ks.shape)}'
        )
    if viewmats.shape[0] == 0:
        raise ValueError('need at least one camera')
    if viewmats.device != device or Ks.device != device:
        raise ValueError(f'cameras on {viewmats.device}/{Ks.device}, Gaussians on {device}')
    if width <= 0 or height <= 0:
        raise ValueError(f'image size must be positive, got {width}x{height}')


def resolve_sh_degree(gaussians: GaussianSet, config: RasterConfig) -> int:
    """The SH degree to evaluate: config.sh_degree, at most the set's degree."""
    if config.sh_degree is None:
        return gaussians.sh_degree
    if config.sh_degree > gaussians.sh_degree:
        raise ValueError(
            f'config.sh_degree={config.sh_degree} but the Gaussians carry only '
            f'degree {gaussians.sh_degree}'
        )
    return config.sh_degree


def project(
    gaussians: GaussianSet,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    config: RasterConfig,
) -> Projection:
    """Project and shade N Gaussians in C cameras.

    Args:
        gaussians: N Gaussians in the world frame.
        viewmats: [C, 4, 4] world -> camera optical frame (T_cam_world).
        Ks: [C, 3, 3] pinhole intrinsics.
        width, height: Image size [px].
        config: Rasterizer options (near/far, eps2d, sigma_cutoff, alpha_min, SH degree).

    Returns:
        The Projection (culled entries have valid False and radii 0; their other values are
        finite but meaningless).
    """
    check_cameras(viewmats, Ks, width, height, gaussians.device)
    means = gaussians.means  # [N, 3]
    dtype = means.dtype
    viewmats = viewmats.to(dtype)
    Ks = Ks.to(dtype)
    R = viewmats[:, :3, :3]  # [C, 3, 3]
    t = viewmats[:, :3, 3]  # [C, 3]
    p_cam = torch.einsum('cij,nj->cni', R, means) + t[:, None, :]  # [C, N, 3]
    x, y, z = p_cam.unbind(-1)
    in_range = (z > config.near_m) & (z < config.far_m)
    z_safe = torch.where(in_range, z, torch.ones_like(z))
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]  # [C, 1]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    inv_z = 1.0 / z_safe
    u = x * inv_z
    v = y * inv_z
    means2d = torch.stack([fx * u + cx, fy * v + cy], dim=-1)  # [C, N, 2]

    # EWA: Sigma2d = J W Sigma W^T J^T = A A^T with A = J R_cam M, M = R_g diag(s).
    if config.clamp_jacobian:
        tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
        u = torch.minimum(
            torch.maximum(u, -(cx / fx + 0.3 * tan_x)), (width - cx) / fx + 0.3 * tan_x
        )
        v = torch.minimum(
            torch.maximum(v, -(cy / fy + 0.3 * tan_y)), (height - cy) / fy + 0.3 * tan_y
        )
    M = quat_to_rotmat(gaussians.quats) * gaussians.log_scales.exp()[:, None, :]  # [N, 3, 3]
    B = torch.einsum('cij,njk->cnik', R, M)  # [C, N, 3, 3]
    a0 = (fx * inv_z)[..., None] * (B[:, :, 0] - u[..., None] * B[:, :, 2])  # [C, N, 3]
    a1 = (fy * inv_z)[..., None] * (B[:, :, 1] - v[..., None] * B[:, :, 2])
    sxx = (a0 * a0).sum(-1) + config.eps2d
    sxy = (a0 * a1).sum(-1)
    syy = (a1 * a1).sum(-1) + config.eps2d
    det = sxx * syy - sxy * sxy
    det_ok = det > 1e-12
    inv_det = 1.0 / torch.where(det_ok, det, torch.ones_like(det))
    conics = torch.stack([syy * inv_det, -sxy * inv_det, sxx * inv_det], dim=-1)  # [C, N, 3]

    opac = torch.sigmoid(gaussians.opacity_logits)  # [N]
    # Support: d^2 <= min(sigma_cutoff^2, 2 ln(opacity / alpha_min)) (alpha >= alpha_min).
    with torch.no_grad():
        r2 = torch.clamp(2.0 * torch.log(opac / config.alpha_min), max=config.sigma_cutoff**2)
        rx = torch.sqrt(torch.clamp(r2 * sxx, min=0.0)) * 1.001 + 1e-3  # [C, N]
        ry = torch.sqrt(torch.clamp(r2 * syy, min=0.0)) * 1.001 + 1e-3
        mx, my = means2d[..., 0], means2d[..., 1]
        valid = (
            in_range
            & det_ok
            & (r2 > 0.0)
            & (mx + rx > 0.0)
            & (mx - rx < width)
            & (my + ry > 0.0)
            & (my - ry < height)
        )
        radii = torch.where(valid[..., None], torch.stack([rx, ry], dim=-1), 0.0)

    colors = shade(gaussians, viewmats, config)
    C = viewmats.shape[0]
    return Projection(
        means2d, conics, z, opac[None].expand(C, -1), colors, radii, valid, r2[None].expand(C, -1)
    )


def shade(gaussians: GaussianSet, viewmats: Tensor, config: RasterConfig) -> Tensor:
    """Per camera RGB of every Gaussian: max(SH(direction from the camera centre) + 0.5, 0).

    Args:
        gaussians: N Gaussians.
        viewmats: [C, 4, 4] world -> camera.
        config: Its sh_degree picks the degree (None: all of the set's).

    Returns:
        [C, N, 3] colours (an expanded view for degree 0, which is view independent).
    """
    degree = resolve_sh_degree(gaussians, config)
    viewmats = viewmats.to(gaussians.means.dtype)
    C = viewmats.shape[0]
    if degree == 0:
        rgb = SH_C0 * gaussians.sh[:, 0, :] + 0.5  # [N, 3]
        return torch.clamp(rgb, min=0.0)[None].expand(C, -1, -1)
    R, t = viewmats[:, :3, :3], viewmats[:, :3, 3]
    campos = -torch.einsum('cji,cj->ci', R, t)  # [C, 3]
    dirs = gaussians.means[None] - campos[:, None, :]  # [C, N, 3]
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    basis = sh_basis(dirs, degree)  # [C, N, S]
    sh = gaussians.sh[:, : num_sh_coeffs(degree), :]  # [N, S, 3]
    return torch.clamp(torch.einsum('cns,nsk->cnk', basis, sh) + 0.5, min=0.0)


def shade_pairs(
    gaussians: GaussianSet, viewmats: Tensor, cam: Tensor, idx: Tensor, config: RasterConfig
) -> Tensor:  # -> [V, 3]
    """RGB of Gaussian idx[v] seen from camera cam[v] (only the visible pairs).

    Args:
        gaussians: N Gaussians.
        viewmats: [C, 4, 4] world -> camera.
        cam: [V] int64 camera of each pair.
        idx: [V] int64 Gaussian of each pair.
        config: Its sh_degree picks the degree.

    Returns:
        [V, 3] max(SH + 0.5, 0), differentiable w.r.t. sh (and means for degree > 0).
    """
    degree = resolve_sh_degree(gaussians, config)
    if degree == 0:
        return torch.clamp(SH_C0 * gaussians.sh[idx, 0, :] + 0.5, min=0.0)
    viewmats = viewmats.to(gaussians.means.dtype)
    R, t = viewmats[:, :3, :3], viewmats[:, :3, 3]
    campos = -torch.einsum('cji,cj->ci', R, t)  # [C, 3]
    dirs = gaussians.means[idx] - campos[cam]  # [V, 3]
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    basis = sh_basis(dirs, degree)  # [V, S]
    sh = gaussians.sh[idx, : num_sh_coeffs(degree), :]  # [V, S, 3]
    return torch.clamp(torch.einsum('vs,vsk->vk', basis, sh) + 0.5, min=0.0)
