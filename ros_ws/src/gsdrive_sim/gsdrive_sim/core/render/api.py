"""`rasterize`: the one entry point the simulator and the scene tools call."""

from __future__ import annotations

import logging

import torch
from torch import Tensor

from gsdrive_sim.core.gaussians import GaussianSet
from gsdrive_sim.core.render import cpp as _cpp
from gsdrive_sim.core.render import gsplat_backend as _gsplat
from gsdrive_sim.core.render.binning import bin_tiles
from gsdrive_sim.core.render.composite import composite
from gsdrive_sim.core.render.config import DEFAULT_CONFIG, RasterConfig, RenderOutput
from gsdrive_sim.core.render.project import check_cameras, project

_log = logging.getLogger(__name__)

BACKENDS = ('auto', 'cpp', 'cpp_avx2', 'torch', 'gsplat')
_warned_fallback = False


def available_backends(device: torch.device | str = 'cpu') -> tuple[str, ...]:
    """Backends that can render on `device` here (compiling the C++ path if needed)."""
    device = torch.device(device)
    if device.type != 'cpu':
        return ('gsplat', 'torch') if _gsplat.is_available() else ('torch',)
    out = []
    if _cpp.is_available():
        out += ['cpp', 'cpp_avx2'] if _cpp.cpu_has_avx512() else ['cpp_avx2']
    return tuple(out + ['torch'])


def resolve_backend(backend: str, device: torch.device) -> str:
    """The concrete backend `rasterize` uses for `backend` on `device`."""
    global _warned_fallback
    if backend not in BACKENDS:
        raise ValueError(f'unknown backend {backend!r}; choose one of {BACKENDS}')
    if backend != 'auto':
        return backend
    if device.type != 'cpu':
        return 'gsplat' if _gsplat.is_available() else 'torch'
    if _cpp.is_available():
        return 'cpp'
    if not _warned_fallback:
        _log.warning(
            'compiled rasterizer unavailable (%s); falling back to the slow torch backend',
            _cpp.build_error(),
        )
        _warned_fallback = True
    return 'torch'


def rasterize(
    gaussians: GaussianSet,
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    config: RasterConfig = DEFAULT_CONFIG,
    backend: str = 'auto',
) -> RenderOutput:
    """Render N Gaussians into C cameras (colour, expected depth, alpha).

    Args:
        gaussians: N Gaussians in the world frame (any device; gradients flow to all five
            tensors).
        viewmats: [C, 4, 4] world -> camera optical frame (T_cam_world; z forward, x right,
            y down).
        Ks: [C, 3, 3] pinhole intrinsics (pixel centres at integer + 0.5).
        width, height: Image size [px].
        config: Cutoffs, background, near/far, SH degree (see RasterConfig).
        backend: 'auto' (cpp on CPU, gsplat or torch on CUDA), 'cpp' (compiled CPU path,
            AVX-512 where the CPU has it, else AVX2), 'cpp_avx2', 'torch' (vectorised
            torch, any device) or 'gsplat' (CUDA, only if gsplat is installed).

    Returns:
        RenderOutput(color [C, H, W, 3], depth [C, H, W], alpha [C, H, W]) in the dtype of
        the Gaussians (the compiled path computes in float32). Gradients reach every
        GaussianSet tensor in all backends; only the torch backend also differentiates
        w.r.t. viewmats and Ks.
    """
    device = gaussians.device
    check_cameras(viewmats, Ks, width, height, device)
    name = resolve_backend(backend, device)
    if name == 'gsplat':
        return _gsplat.rasterize_gsplat(gaussians, viewmats, Ks, width, height, config)
    if name == 'torch':
        proj = project(gaussians, viewmats, Ks, width, height, config)
        bins = bin_tiles(proj, width, height, config.tile_size)
        return composite(proj, bins, width, height, config)
    if device.type != 'cpu':
        raise ValueError(f'backend {name!r} renders CPU tensors only, got {device}')
    return _cpp.rasterize_gaussians(
        gaussians,
        viewmats,
        Ks,
        width,
        height,
        config,
        simd='avx2' if name == 'cpp_avx2' else 'best',
    )
