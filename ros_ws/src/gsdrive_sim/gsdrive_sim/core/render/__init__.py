"""Differentiable 3D Gaussian Splatting rasterizer: project -> bin tiles -> composite.

    from gsdrive_sim.core.render import RasterConfig, rasterize
    out = rasterize(gaussians, viewmats, Ks, width, height, RasterConfig(), backend='auto')
    out.color  # [C, H, W, 3], out.depth [C, H, W] (alpha-weighted z), out.alpha [C, H, W]

Backends (`available_backends()` lists what runs here):
- 'cpp': the compiled CPU path (csrc/, built on first use into ~/.cache/gsdrive/render),
  AVX-512 kernels when the CPU has them, else AVX2; 'cpp_avx2' forces AVX2.
- 'torch': vectorised torch, any device (the reference for bench-size scenes).
- 'gsplat': CUDA through gsplat, only when it is installed.
'auto' picks cpp on CPU (torch with a logged warning when it cannot be built) and gsplat or
torch on CUDA. Every backend applies the same cutoffs (see `config`), and all are tested
against the slow per-pixel twin `reference.rasterize_reference`. The stages `project`,
`bin_tiles` and `composite` are the torch implementations, exported for tools and tests.
"""

from gsdrive_sim.core.render.api import available_backends, rasterize, resolve_backend
from gsdrive_sim.core.render.binning import TileBins, bin_tiles
from gsdrive_sim.core.render.composite import composite
from gsdrive_sim.core.render.config import DEFAULT_CONFIG, RasterConfig, RenderOutput
from gsdrive_sim.core.render.project import Projection, project
from gsdrive_sim.core.render.reference import rasterize_reference

__all__ = [
    'DEFAULT_CONFIG',
    'Projection',
    'RasterConfig',
    'RenderOutput',
    'TileBins',
    'available_backends',
    'bin_tiles',
    'composite',
    'project',
    'rasterize',
    'rasterize_reference',
    'resolve_backend',
]
