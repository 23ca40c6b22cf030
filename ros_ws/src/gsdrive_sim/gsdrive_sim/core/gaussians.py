"""A set of 3D Gaussians: the primitive of every scene and of every rasterizer backend.

Parameters are stored the way 3DGS optimises them: log scales, unit quaternions
(w, x, y, z), opacity logits and spherical-harmonic colour coefficients. The activations
(`scales`, `opacities`, `rotation_matrices`) are derived, never stored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from gsdrive_msgs_py.core.geometry_torch import quat_to_rotmat  # noqa: F401 (re-exported)

SH_C0 = 0.28209479177387814  # Y_0^0: colour = SH_C0 * sh[:, 0] + 0.5
SH_C1 = 0.4886025119029199
SH_C2 = (
    1.0925484305920792,
    -1.0925484305920792,
    0.31539156525252005,
    -1.0925484305920792,
    0.5462742152960396,
)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def sh_basis(dirs: torch.Tensor, degree: int) -> torch.Tensor:  # [..., 3] -> [..., S]
    """Real SH basis of unit directions, degree 0..3, in the 3DGS ordering and signs."""
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            SH_C2[0] * x * y,
            SH_C2[1] * y * z,
            SH_C2[2] * (2 * zz - xx - yy),
            SH_C2[3] * x * z,
            SH_C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            SH_C3[0] * y * (3 * xx - yy),
            SH_C3[1] * x * y * z,
            SH_C3[2] * y * (4 * zz - xx - yy),
            SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            SH_C3[4] * x * (4 * zz - xx - yy),
            SH_C3[5] * z * (xx - yy),
            SH_C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(out, dim=-1)


def num_sh_coeffs(degree: int) -> int:
    """Coefficients per colour channel for SH up to `degree` (0..3)."""
    if not 0 <= degree <= 3:
        raise ValueError(f'SH degree must be in 0..3, got {degree}')
    return (degree + 1) ** 2


def sh_degree_of(num_coeffs: int) -> int:
    degree = math.isqrt(num_coeffs) - 1
    if (degree + 1) ** 2 != num_coeffs or not 0 <= degree <= 3:
        raise ValueError(f'{num_coeffs} SH coefficients is not (degree + 1)^2 for degree 0..3')
    return degree


@dataclass(frozen=True)
class GaussianSet:
    """N Gaussians in one frame (world for the background, box frame for an actor).

    Attributes:
        means: [N, 3] centres [m].
        log_scales: [N, 3] log of the per-axis standard deviations [log m].
        quats: [N, 4] rotations as (w, x, y, z); normalised on use.
        opacity_logits: [N] logit of the peak opacity.
        sh: [N, S, 3] SH colour coefficients, S = (degree + 1)^2; colour of degree 0 is
            SH_C0 * sh[:, 0] + 0.5 (the 3DGS convention).
    """

    means: torch.Tensor  # [N, 3]
    log_scales: torch.Tensor  # [N, 3]
    quats: torch.Tensor  # [N, 4]
    opacity_logits: torch.Tensor  # [N]
    sh: torch.Tensor  # [N, S, 3]

    def __post_init__(self) -> None:
        n = self.means.shape[0] if self.means.ndim == 2 else -1
        expected = {'means': (n, 3), 'log_scales': (n, 3), 'quats': (n, 4), 'opacity_logits': (n,)}
        for name, shape in expected.items():
            t = getattr(self, name)
            if tuple(t.shape) != shape:
                raise ValueError(
                    f'GaussianSet.{name} must have shape {list(shape)}, got {list(t.shape)}'
                )
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ValueError(
                f'GaussianSet.sh must have shape [N, S, 3], got {list(self.sh.shape)}'
            )
        sh_degree_of(self.sh.shape[1])
        devices = {t.device for t in self.tensors()}
        if len(devices) != 1:
            raise ValueError(f'GaussianSet tensors live on several devices: {devices}')

    def tensors(self) -> tuple[torch.Tensor, ...]:
        return (self.means, self.log_scales, self.quats, self.opacity_logits, self.sh)

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def sh_degree(self) -> int:
        return sh_degree_of(self.sh.shape[1])

    @property
    def scales(self) -> torch.Tensor:  # [N, 3]
        return self.log_scales.exp()

    @property
    def opacities(self) -> torch.Tensor:  # [N]
        return torch.sigmoid(self.opacity_logits)

    def rotation_matrices(self) -> torch.Tensor:  # [N, 3, 3]
        return quat_to_rotmat(self.quats)

    def to(self, device: torch.device | str) -> GaussianSet:
        return GaussianSet(*(t.to(device) for t in self.tensors()))

    def detach(self) -> GaussianSet:
        return GaussianSet(*(t.detach() for t in self.tensors()))

    @staticmethod
    def cat(sets: list[GaussianSet]) -> GaussianSet:
        """Concatenate sets (their SH degrees must agree)."""
        if not sets:
            raise ValueError('GaussianSet.cat needs at least one set')
        parts = zip(*(s.tensors() for s in sets), strict=True)
        return GaussianSet(*(torch.cat(p, dim=0) for p in parts))

    @staticmethod
    def from_rgb(
        means: torch.Tensor,
        scales: torch.Tensor,
        quats: torch.Tensor,
        opacities: torch.Tensor,
        rgb: torch.Tensor,
        sh_degree: int = 0,
    ) -> GaussianSet:
        """Build from activated values: scales [N, 3] m, opacities [N] in (0, 1), rgb [N, 3]."""
        sh = torch.zeros(
            means.shape[0], num_sh_coeffs(sh_degree), 3, dtype=means.dtype, device=means.device
        )
        sh[:, 0] = (rgb - 0.5) / SH_C0
        op = opacities.clamp(1e-6, 1 - 1e-6)
        return GaussianSet(means, scales.log(), quats, torch.log(op / (1 - op)), sh)
