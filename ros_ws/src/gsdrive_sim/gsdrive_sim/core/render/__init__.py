"""Differentiable 3D Gaussian Splatting rasterizer: project -> bin tiles -> composite.

`rasterize` is the entry point; the three stages (`project`, `bin_tiles`, `composite`) and
the slow reference twin (`rasterize_reference`) are exported for tests and tools.
"""

from gsdrive_sim.core.render.api import available_backends, rasterize, resolve_backend
from gsdrive_sim.core.render.binning import TileBins, bin_tiles
from gsdrive_sim.core.render.composite import composite
from gsdrive_sim.core.render.config import RasterConfig, RenderOutput
from gsdrive_sim.core.render.project import Projection, project

__all__ = [
    'Projection', 'RasterConfig', 'RenderOutput', 'TileBins', 'available_backends',
    'bin_tiles', 'composite', 'project', 'rasterize', 'resolve_backend',
]
