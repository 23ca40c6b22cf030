"""Optional CUDA backend through gsplat (used only when `import gsplat` works).

gsplat's own cutoffs differ slightly from RasterConfig's (its alpha clamp is 0.999 and its
support is a 3-sigma circle per tile), so this path is close to, not equal to, the others.
Render mode 'RGB+D' gives the same un-normalised expected depth as the other backends.
Untested here (no CUDA machine); never installed by this project.
"""

from __future__ import annotations

import importlib.util

import torch
from torch import Tensor

from gsdrive_sim.core.gaussians import GaussianSet
from gsdrive_sim.core.render.config import RasterConfig, RenderOutput
from gsdrive_sim.core.render.project import resolve_sh_degree


def is_available() -> bool:
    """True when gsplat is importable and CUDA is present."""
    return torch.cuda.is_available() and importlib.util.find_spec('gsplat') is not None


def rasterize_gsplat(
    gaussians: GaussianSet,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    config: RasterConfig,
) -> RenderOutput:
    """Render with gsplat.rasterization (CUDA tensors)."""
    if gaussians.device.type != 'cuda':
        raise ValueError(f'the gsplat backend needs CUDA tensors, got {gaussians.device}')
    import gsplat  # noqa: PLC0415 (optional dependency)

    degree = resolve_sh_degree(gaussians, config)
    C = viewmats.shape[0]
    bg = config.background_tensor(gaussians.device, gaussians.means.dtype)
    img, alpha, _ = gsplat.rasterization(
        gaussians.means,
        gaussians.quats,
        gaussians.log_scales.exp(),
        torch.sigmoid(gaussians.opacity_logits),
        gaussians.sh[:, : (degree + 1) ** 2],
        viewmats,
        Ks,
        width,
        height,
        near_plane=config.near_m,
        far_plane=config.far_m,
        eps2d=config.eps2d,
        sh_degree=degree,
        render_mode='RGB+D',
        tile_size=config.tile_size,
        backgrounds=torch.cat([bg, bg.new_zeros(1)])[None].expand(C, 4),
        packed=False,
    )
    return RenderOutput(img[..., :3], img[..., 3], alpha[..., 0])
