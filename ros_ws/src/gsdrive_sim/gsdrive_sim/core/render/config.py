"""Options and outputs shared by every rasterizer backend.

The cutoffs below are the contract that makes every backend render the same image (the
3DGS reference rasterizer's rules, with the support made per-pixel so it does not depend on
tiles). For a pixel centre p and a projected Gaussian (mean m, conic Q = Sigma2d^-1):

    power = -0.5 * (p - m)^T Q (p - m)
    alpha = min(alpha_max, opacity * exp(power))

The Gaussian contributes to the pixel iff power <= 0, power >= -0.5 * sigma_cutoff^2 (it
lies within `sigma_cutoff` standard deviations) and alpha >= alpha_min. Contributions are
composited front to back (ascending camera depth z); with T the transmittance before a
Gaussian, if T * (1 - alpha) < transmittance_min the pixel stops there and that Gaussian is
not composited (the 3DGS rule). Otherwise colour += alpha * T * rgb, depth += alpha * T * z,
T *= 1 - alpha. Pixel (i, j) has its centre at (i + 0.5, j + 0.5) in the K convention.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch


@dataclass(frozen=True)
class RasterConfig:
    """Rasterizer options (identical meaning in every backend).

    Attributes:
        near_m: Gaussians whose camera depth z is below this are culled [m].
        far_m: Gaussians whose camera depth z is above this are culled [m].
        background: RGB composited behind the Gaussians with weight (1 - alpha).
        eps2d: Variance added to the 2D covariance diagonal (3DGS low-pass blur) [px^2].
        alpha_max: Clamp of a single Gaussian's alpha.
        alpha_min: Contributions with alpha below this are skipped (1/255).
        transmittance_min: A pixel stops when its transmittance would fall below this.
        sigma_cutoff: Support of a Gaussian in standard deviations (3 sigma).
        tile_size: Tile edge [px] for binning (16: the SIMD width of the compiled path).
        sh_degree: SH degree to evaluate (None: every coefficient of the set).
        clamp_jacobian: Clamp x/z and y/z in the EWA Jacobian to 1.3x the field of view.
    """

    near_m: float = 0.05
    far_m: float = 1000.0
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    eps2d: float = 0.3
    alpha_max: float = 0.99
    alpha_min: float = 1.0 / 255.0
    transmittance_min: float = 1e-4
    sigma_cutoff: float = 3.0
    tile_size: int = 16
    sh_degree: int | None = None
    clamp_jacobian: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.near_m < self.far_m or not math.isfinite(self.far_m):
            raise ValueError(f'need 0 < near_m < far_m < inf, got {self.near_m}, {self.far_m}')
        object.__setattr__(self, 'background', tuple(float(v) for v in self.background))
        if len(self.background) != 3:
            raise ValueError(f'background must be 3 floats, got {self.background}')
        if self.eps2d < 0.0:
            raise ValueError(f'eps2d must be >= 0, got {self.eps2d}')
        if not 0.0 < self.alpha_min < self.alpha_max < 1.0:
            raise ValueError(
                f'need 0 < alpha_min < alpha_max < 1, got {self.alpha_min}, {self.alpha_max}'
            )
        if not 0.0 < self.transmittance_min < 1.0:
            raise ValueError(f'transmittance_min must be in (0, 1), got {self.transmittance_min}')
        if self.sigma_cutoff <= 0.0:
            raise ValueError(f'sigma_cutoff must be > 0, got {self.sigma_cutoff}')
        if self.tile_size != 16:
            raise ValueError(f'tile_size must be 16 (the compiled SIMD row), got {self.tile_size}')
        if self.sh_degree is not None and not 0 <= self.sh_degree <= 3:
            raise ValueError(f'sh_degree must be None or in 0..3, got {self.sh_degree}')

    def background_tensor(self, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        """The background colour as a [3] tensor."""
        return torch.tensor(self.background, device=device, dtype=dtype)


DEFAULT_CONFIG = RasterConfig()


class RenderOutput(NamedTuple):
    """What a backend renders for C cameras.

    Attributes:
        color: [C, H, W, 3] composited RGB, background weighted by (1 - alpha). In [0, 1]
            when every Gaussian colour is (SH colours are clamped at 0 only, as in 3DGS).
        depth: [C, H, W] expected depth sum(w_i * z_i) with w_i = alpha_i * T_i [m]; NOT
            normalised by alpha (divide by alpha for the depth of the visible surface).
        alpha: [C, H, W] accumulated opacity 1 - T_final.
    """

    color: torch.Tensor  # [C, H, W, 3]
    depth: torch.Tensor  # [C, H, W]
    alpha: torch.Tensor  # [C, H, W]
