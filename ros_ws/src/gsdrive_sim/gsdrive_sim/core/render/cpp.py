"""Compiled CPU backend: a small C++ torch extension built on first use and cached.

The extension (csrc/raster.cpp) runs all three stages: the projection of the visible
(camera, Gaussian) pairs only (`project_compact`), tile binning (one depth radix sort +
counting-sort scatter, so every tile list is front to back) and compositing with OpenMP over
tiles and SIMD over 16-pixel tile rows, AVX-512 where the CPU has it and AVX2 (+FMA)
otherwise. Its backward runs the compositing in reverse per pixel (`render_bwd`, gradients
w.r.t. 2D means, conics, colours, opacities, depths), then the projection backward
(`project_bwd`) to means, log-scales, quaternions and opacity logits; with gradients the SH
colours of the visible pairs are evaluated in torch so autograd covers them.

Build: torch.utils.cpp_extension.load with ninja into $GSDRIVE_CACHE_DIR (default
~/.cache/gsdrive)/render/<hash of sources, flags and torch version>. Set
GSDRIVE_RENDER_DISABLE_CPP=1 to pretend no compiler exists.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import threading
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor

from gsdrive_sim.core.gaussians import GaussianSet
from gsdrive_sim.core.render.config import RasterConfig, RenderOutput
from gsdrive_sim.core.render.project import Projection, resolve_sh_degree, shade_pairs

_log = logging.getLogger(__name__)

CSRC = Path(__file__).resolve().parent / 'csrc'
SOURCES = ('raster.cpp', 'raster_body.inc', 'simd_avx2.inc', 'simd_avx512.inc')
CFLAGS = ('-O3', '-fopenmp', '-ffp-contract=off', '-fno-math-errno', '-std=c++17')
LDFLAGS = ('-fopenmp',)

_lock = threading.Lock()
_module: ModuleType | None = None
_error: str | None = None


class CompilerUnavailableError(RuntimeError):
    """The compiled rasterizer cannot be built or loaded here."""


def cache_dir() -> Path:
    """Where the extension is built: $GSDRIVE_CACHE_DIR or ~/.cache/gsdrive, then render/."""
    root = os.environ.get('GSDRIVE_CACHE_DIR') or Path.home() / '.cache' / 'gsdrive'
    return Path(root) / 'render'


def source_hash() -> str:
    """Hash of the C++ sources, their folder, flags and torch version (the cache key).

    The folder is part of the key because the build files name the sources by path: two
    checkouts sharing one build folder would rebuild each other's extension every time.
    """
    h = hashlib.sha256(str(CSRC.resolve()).encode())
    for name in SOURCES:
        h.update((CSRC / name).read_bytes())
    h.update(' '.join(CFLAGS + LDFLAGS).encode())
    h.update(torch.__version__.encode())
    return h.hexdigest()[:16]


def _build() -> ModuleType:
    if os.environ.get('GSDRIVE_RENDER_DISABLE_CPP'):
        raise CompilerUnavailableError('disabled by GSDRIVE_RENDER_DISABLE_CPP')
    compiler = (os.environ.get('CXX') or 'c++').split()[0]
    if shutil.which(compiler) is None:
        raise CompilerUnavailableError(
            f'no C++ compiler ({compiler!r} not on PATH): install g++ (e.g. apt-get install '
            'g++) or use backend="torch"'
        )
    if shutil.which('ninja') is None:
        raise CompilerUnavailableError(
            'ninja is not on PATH: install ninja-build or use backend="torch"'
        )
    from torch.utils import cpp_extension  # noqa: PLC0415 (slow import, only when building)

    key = source_hash()
    build_dir = cache_dir() / key
    _log.info('loading the compiled rasterizer from %s (building on first use)', build_dir)
    try:
        build_dir.mkdir(parents=True, exist_ok=True)
        module = cpp_extension.load(
            name=f'gsdrive_raster_{key}',
            sources=[str(CSRC / 'raster.cpp')],
            extra_cflags=list(CFLAGS),
            extra_ldflags=list(LDFLAGS),
            extra_include_paths=[str(CSRC)],
            build_directory=str(build_dir),
            verbose=False,
        )
    except (RuntimeError, OSError, ImportError, subprocess.CalledProcessError) as exc:
        raise CompilerUnavailableError(
            f'building the C++ rasterizer in {build_dir} failed: {exc}'
        ) from exc
    if not module.has_avx2():
        raise CompilerUnavailableError('this CPU lacks AVX2/FMA, which the compiled path needs')
    return module


def load_extension() -> ModuleType:
    """The compiled module (built on first call); raises CompilerUnavailableError."""
    global _module, _error
    with _lock:
        if _module is not None:
            return _module
        if _error is not None:
            raise CompilerUnavailableError(_error)
        try:
            _module = _build()
        except CompilerUnavailableError as exc:
            _error = str(exc)
            raise
        return _module


def is_available() -> bool:
    """True when the extension builds and loads on this machine."""
    try:
        load_extension()
    except CompilerUnavailableError:
        return False
    return True


def build_error() -> str | None:
    """Why the extension is unavailable (None if it loaded or was never tried)."""
    return _error


def cpu_has_avx512() -> bool:
    """True when the CPU runs the AVX-512 kernels (needs the extension)."""
    return bool(load_extension().has_avx512())


def _simd_bits(simd: str) -> int:
    if simd == 'avx2':
        return 256
    if simd == 'avx512':
        return 512
    if simd == 'best':
        return 512 if cpu_has_avx512() else 256
    raise ValueError(f'simd must be best, avx2 or avx512, got {simd!r}')


def pack_splats(proj: Projection) -> Tensor:  # -> [C, N, 16] float32
    """(mx, my, a, b, c, opacity, r, g, b, z, rx, ry, r^2, 0, 0, 0): the compiled layout."""
    dtype = proj.means2d.dtype
    pad = torch.zeros(*proj.depths.shape, 3, dtype=dtype, device=proj.depths.device)
    packed = torch.cat(
        [
            proj.means2d,
            proj.conics,
            proj.opacities[..., None],
            proj.colors,
            proj.depths[..., None],
            proj.radii.to(dtype),
            proj.support2.to(dtype)[..., None],
            pad,
        ],
        dim=-1,
    )
    return packed.to(torch.float32).contiguous()


class _Composite(torch.autograd.Function):
    """Binning + compositing of packed splats [M, 16]; backward in C++ to the packed splats.

    Camera c owns rows cam_rows[c]..cam_rows[c + 1] of `packed`.
    """

    @staticmethod
    def forward(
        ctx,
        packed: Tensor,
        cam_rows: Tensor,
        n_cams: int,
        width: int,
        height: int,
        config: RasterConfig,
        simd_bits: int,
    ) -> tuple[Tensor, Tensor, Tensor]:
        ext = load_extension()
        cut = (
            list(config.background),
            config.alpha_max,
            config.alpha_min,
            -0.5 * config.sigma_cutoff**2,
            config.transmittance_min,
        )
        offsets, ids = ext.bin_splats(packed, cam_rows, width, height)
        color, depth, alpha, t_final, n_contrib = ext.render_fwd(
            packed, offsets, ids, n_cams, width, height, *cut, simd_bits
        )
        ctx.save_for_backward(packed, offsets, ids, t_final, n_contrib)
        ctx.meta = (n_cams, width, height, cut, simd_bits)
        return color, depth, alpha

    @staticmethod
    def backward(
        ctx, g_color: Tensor | None, g_depth: Tensor | None, g_alpha: Tensor | None
    ) -> tuple[Tensor | None, ...]:
        packed, offsets, ids, t_final, n_contrib = ctx.saved_tensors
        n_cams, width, height, cut, simd_bits = ctx.meta

        def prep(g: Tensor | None, *shape: int) -> Tensor:
            if g is None:
                return torch.zeros(n_cams, height, width, *shape, dtype=torch.float32)
            return g.to(torch.float32).contiguous()

        grad = load_extension().render_bwd(
            packed,
            offsets,
            ids,
            t_final,
            n_contrib,
            prep(g_color, 3),
            prep(g_depth),
            prep(g_alpha),
            n_cams,
            width,
            height,
            *cut,
            simd_bits,
        )
        return grad, None, None, None, None, None, None


def rasterize_projected(
    proj: Projection, width: int, height: int, config: RasterConfig, simd: str = 'best'
) -> RenderOutput:
    """Bin and composite a Projection with the compiled kernels.

    Args:
        proj: Output of `project` (CPU tensors; computed in float32 here).
        width, height: Image size [px].
        config: Cutoffs and background.
        simd: 'best' (AVX-512 if the CPU has it), 'avx512' or 'avx2'.

    Returns:
        The RenderOutput in the Projection's dtype.
    """
    if proj.means2d.device.type != 'cpu':
        raise ValueError(f'the compiled backend needs CPU tensors, got {proj.means2d.device}')
    bits = _simd_bits(simd)
    packed = pack_splats(proj)
    C, N = packed.shape[:2]
    cam_rows = torch.arange(C + 1, dtype=torch.int64) * N
    color, depth, alpha = _Composite.apply(
        packed.reshape(C * N, -1), cam_rows, C, width, height, config, bits
    )
    dtype = proj.means2d.dtype
    return RenderOutput(color.to(dtype), depth.to(dtype), alpha.to(dtype))


class _Project(torch.autograd.Function):
    """C++ projection of the visible splats; backward in C++ to means, scales, quats, opacity.

    Returns packed [V, 16] (colour columns 0: the caller adds torch SH colours, so autograd
    covers the view-dependent part), cam_rows [C + 1] and flat [V] (c * N + n). No gradient
    flows to the cameras.
    """

    @staticmethod
    def forward(
        ctx,
        means: Tensor,
        log_scales: Tensor,
        quats: Tensor,
        logits: Tensor,
        viewmats: Tensor,
        Ks: Tensor,
        width: int,
        height: int,
        config: RasterConfig,
    ) -> tuple[Tensor, Tensor, Tensor]:
        opts = (
            width,
            height,
            config.near_m,
            config.far_m,
            config.eps2d,
            config.alpha_min,
            config.sigma_cutoff,
            config.clamp_jacobian,
        )
        empty_sh = torch.zeros(means.shape[0], 1, 3)
        packed, cam_rows, flat = load_extension().project_compact(
            means, log_scales, quats, logits, empty_sh, viewmats, Ks, *opts, 0, False
        )
        ctx.save_for_backward(means, log_scales, quats, logits, viewmats, Ks, flat)
        ctx.opts = opts
        ctx.mark_non_differentiable(cam_rows, flat)
        return packed, cam_rows, flat

    @staticmethod
    def backward(ctx, grad_packed: Tensor, *_: Tensor | None) -> tuple[Tensor | None, ...]:
        means, log_scales, quats, logits, viewmats, Ks, flat = ctx.saved_tensors
        grad_packed = grad_packed.to(torch.float32).contiguous()
        g_means, g_ls, g_q, g_logit = load_extension().project_bwd(
            means, log_scales, quats, logits, viewmats, Ks, flat, grad_packed, *ctx.opts
        )
        return g_means, g_ls, g_q, g_logit, None, None, None, None, None


def _render_no_grad(
    f32: list[Tensor],
    cams: list[Tensor],
    width: int,
    height: int,
    config: RasterConfig,
    degree: int,
    simd_bits: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """Forward only: project just the visible splats, bin, composite (all in C++)."""
    ext = load_extension()
    with torch.no_grad():
        packed, cam_rows, _ = ext.project_compact(
            *(t.detach() for t in f32),
            *cams,
            width,
            height,
            config.near_m,
            config.far_m,
            config.eps2d,
            config.alpha_min,
            config.sigma_cutoff,
            config.clamp_jacobian,
            degree,
            True,
        )
        offsets, ids = ext.bin_splats(packed, cam_rows, width, height)
        color, depth, alpha, _, _ = ext.render_fwd(
            packed,
            offsets,
            ids,
            cams[0].shape[0],
            width,
            height,
            list(config.background),
            config.alpha_max,
            config.alpha_min,
            -0.5 * config.sigma_cutoff**2,
            config.transmittance_min,
            simd_bits,
        )
    return color, depth, alpha


def rasterize_gaussians(
    gaussians: GaussianSet,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    config: RasterConfig,
    simd: str = 'best',
) -> RenderOutput:
    """Render with the compiled path (projection, binning, compositing and their backward).

    Only visible (camera, Gaussian) pairs are materialised. Without gradients the SH colours
    are evaluated in C++ too; with gradients they are evaluated in torch for the visible
    pairs and the rest of the projection backward runs in C++.

    Args:
        gaussians: N Gaussians on the CPU (computed in float32).
        viewmats: [C, 4, 4] world -> camera optical frame (no gradient flows to it).
        Ks: [C, 3, 3] intrinsics (no gradient).
        width, height: Image size [px].
        config: Rasterizer options.
        simd: 'best', 'avx512' or 'avx2'.

    Returns:
        The RenderOutput in the Gaussians' dtype.
    """
    if gaussians.device.type != 'cpu':
        raise ValueError(f'the compiled backend needs CPU tensors, got {gaussians.device}')
    bits = _simd_bits(simd)
    degree = resolve_sh_degree(gaussians, config)
    f32 = [t.to(torch.float32).contiguous() for t in gaussians.tensors()]
    cams = [m.detach().to(torch.float32).contiguous() for m in (viewmats, Ks)]
    C, N = cams[0].shape[0], len(gaussians)
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in gaussians.tensors())
    if needs_grad:
        geom, cam_rows, flat = _Project.apply(*f32[:4], *cams, width, height, config)
        flat = flat.long()
        rgb = shade_pairs(GaussianSet(*f32), cams[0], flat // N, flat % N, config)
        packed = torch.cat([geom[:, :6], rgb, geom[:, 9:]], dim=1).contiguous()
        color, depth, alpha = _Composite.apply(packed, cam_rows, C, width, height, config, bits)
    else:
        color, depth, alpha = _render_no_grad(f32, cams, width, height, config, degree, bits)
    dtype = gaussians.means.dtype
    return RenderOutput(color.to(dtype), depth.to(dtype), alpha.to(dtype))
