"""Gaussian primitives for procedural content: flat surface patches, strokes and blobs.

Surfaces are tiled with flat Gaussians (thin along the surface normal) on a regular grid,
each with a standard deviation of about 0.55x the grid step so that neighbours overlap into
a closed surface. Everything here is numpy float32/float64 and vectorised; colours are
activated RGB in [0, 1] and opacities in (0, 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from gsdrive_msgs_py.core.geometry import quat_multiply, rotmat_to_quat
from gsdrive_sim.core.gaussians import GaussianSet
from gsdrive_sim.core.procedural.layout import arc_length, sample_at

THIN_M = 0.01  # standard deviation along the normal of a flat Gaussian [m]
OVERLAP = 0.55  # standard deviation / grid step of surface tiles


@dataclass
class GaussianBuffer:
    """Accumulates Gaussians as activated values (numpy), then builds a GaussianSet."""

    means: list[np.ndarray] = field(default_factory=list)
    scales: list[np.ndarray] = field(default_factory=list)
    quats: list[np.ndarray] = field(default_factory=list)
    opacity: list[np.ndarray] = field(default_factory=list)
    rgb: list[np.ndarray] = field(default_factory=list)

    def add(
        self,
        means: np.ndarray,
        scales: np.ndarray,
        quats: np.ndarray,
        opacity: np.ndarray | float,
        rgb: np.ndarray,
    ) -> None:
        """Append n Gaussians; scales [n, 3] or [3], quats [n, 4] or [4], rgb [n, 3] or [3]."""
        means = np.asarray(means, dtype=np.float64).reshape(-1, 3)
        n = means.shape[0]
        if n == 0:
            return
        self.means.append(means)
        self.scales.append(np.broadcast_to(np.asarray(scales, np.float64), (n, 3)))
        self.quats.append(np.broadcast_to(np.asarray(quats, np.float64), (n, 4)))
        self.opacity.append(np.broadcast_to(np.asarray(opacity, np.float64), (n,)))
        self.rgb.append(np.broadcast_to(np.asarray(rgb, np.float64), (n, 3)))

    def extend(self, other: GaussianBuffer) -> None:
        for name in ('means', 'scales', 'quats', 'opacity', 'rgb'):
            getattr(self, name).extend(getattr(other, name))

    def __len__(self) -> int:
        return sum(m.shape[0] for m in self.means)

    def arrays(self) -> tuple[np.ndarray, ...]:
        if not self.means:
            return (
                np.zeros((0, 3)),
                np.ones((0, 3)),
                np.zeros((0, 4)),
                np.zeros(0),
                np.zeros((0, 3)),
            )
        return tuple(
            np.concatenate(getattr(self, k))
            for k in ('means', 'scales', 'quats', 'opacity', 'rgb')
        )

    def transformed(self, R: np.ndarray, t: np.ndarray) -> GaussianBuffer:
        """A copy moved by the rigid transform p -> R @ p + t (R [3, 3], t [3])."""
        m, s, q, o, c = self.arrays()
        out = GaussianBuffer()
        out.add(m @ R.T + t, s, quat_multiply(rotmat_to_quat(R[None])[0], q), o, c)
        return out

    def to_gaussian_set(
        self,
        sh_degree: int = 0,
        device: torch.device | str = 'cpu',
        dtype: torch.dtype = torch.float32,
    ) -> GaussianSet:
        m, s, q, o, c = self.arrays()
        q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=dtype)

        return GaussianSet.from_rgb(
            t(m),
            t(np.maximum(s, 1e-5)),
            t(q),
            t(np.clip(o, 1e-4, 1 - 1e-4)),
            t(np.clip(c, 0.0, 1.0)),
            sh_degree,
        )


# --- quaternions (numpy, w x y z) ----------------------------------------------------------


def frame_quats(u: np.ndarray, v: np.ndarray) -> np.ndarray:  # [N, 3] x [N, 3] -> [N, 4]
    """Quaternions of frames whose x axis is u and y axis is (v orthogonalised to u)."""
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    v = v - (v * u).sum(-1, keepdims=True) * u
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return rotmat_to_quat(np.stack([u, v, np.cross(u, v)], axis=-1))


def yaw_quats(yaw: np.ndarray) -> np.ndarray:  # [N] -> [N, 4]
    yaw = np.asarray(yaw, dtype=np.float64)
    z = np.zeros_like(yaw)
    return np.stack([np.cos(0.5 * yaw), z, z, np.sin(0.5 * yaw)], axis=-1)


def jitter_rgb(rng: np.random.Generator, rgb: np.ndarray, amount: float) -> np.ndarray:
    """Per-Gaussian brightness noise (shared across channels) plus a little chroma noise."""
    rgb = np.asarray(rgb, dtype=np.float64)
    n = rgb.shape[0]
    return (
        rgb * (1.0 + amount * rng.standard_normal((n, 1)))
        + 0.25 * amount * rng.standard_normal((n, 3)) * rgb
    )


# --- surface tiling ------------------------------------------------------------------------


def grid_1d(lo: float, hi: float, step: float) -> np.ndarray:
    """Cell centres of [lo, hi] split into round((hi - lo) / step) >= 1 equal cells."""
    n = max(1, int(round((hi - lo) / step)))
    return lo + (np.arange(n) + 0.5) * (hi - lo) / n


def quad_patch(
    origin: np.ndarray,
    axis_u: np.ndarray,
    axis_v: np.ndarray,
    size_u: float,
    size_v: float,
    step: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Tile a planar rectangle origin + a*u + b*v (a in [0, size_u], b in [0, size_v]).

    Returns:
        (means [n, 3], scales [n, 3], quats [n, 4], a [n], b [n]) with (a, b) the in-plane
        coordinates of each tile centre [m].
    """
    u = np.asarray(axis_u, np.float64) / np.linalg.norm(axis_u)
    v = np.asarray(axis_v, np.float64) / np.linalg.norm(axis_v)
    a = grid_1d(0.0, size_u, step)
    b = grid_1d(0.0, size_v, step)
    A, B = np.meshgrid(a, b, indexing='ij')
    A, B = A.reshape(-1), B.reshape(-1)
    means = np.asarray(origin, np.float64) + A[:, None] * u + B[:, None] * v
    du, dv = size_u / len(a), size_v / len(b)
    scales = np.array([OVERLAP * du, OVERLAP * dv, THIN_M])
    quats = frame_quats(u[None], v[None])
    return means, np.broadcast_to(scales, (len(A), 3)), np.broadcast_to(quats, (len(A), 4)), A, B


def vertical_ribbon(
    poly: np.ndarray,
    z0: float,
    z1: float,
    step_s: float,
    step_z: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Tile the vertical surface above a 2D polyline from z0 to z1.

    Returns:
        (means [n, 3], scales [n, 3], quats [n, 4], s [n] arc length, z [n]).
    """
    length = float(arc_length(poly)[-1])
    s = grid_1d(0.0, length, step_s)
    z = grid_1d(z0, z1, step_z)
    p, t = sample_at(poly, s)
    S, Z = np.meshgrid(np.arange(len(s)), z, indexing='ij')
    S, Z = S.reshape(-1), Z.reshape(-1)
    means = np.concatenate([p[S], Z[:, None]], axis=1)
    u = np.concatenate([t[S], np.zeros((len(S), 1))], axis=1)
    up = np.broadcast_to([0.0, 0.0, 1.0], u.shape)
    ds, dz = length / len(s), (z1 - z0) / len(z)
    scales = np.broadcast_to([OVERLAP * ds, OVERLAP * dz, THIN_M], (len(S), 3))
    return means, scales, frame_quats(u, up), s[S], Z


def horizontal_ribbon(
    poly: np.ndarray,
    d0: float,
    d1: float,
    z: float,
    step_s: float,
    step_d: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Tile the horizontal strip between offsets d0 < d1 (left of the polyline) at height z.

    Returns:
        (means [n, 3], scales [n, 3], quats [n, 4], s [n] arc length, d [n] offset).
    """
    length = float(arc_length(poly)[-1])
    s = grid_1d(0.0, length, step_s)
    d = grid_1d(d0, d1, step_d)
    p, t = sample_at(poly, s)
    nrm = np.stack([-t[:, 1], t[:, 0]], axis=1)
    S, D = np.meshgrid(np.arange(len(s)), d, indexing='ij')
    S, D = S.reshape(-1), D.reshape(-1)
    xy = p[S] + D[:, None] * nrm[S]
    means = np.concatenate([xy, np.full((len(S), 1), z)], axis=1)
    yaw = np.arctan2(t[S, 1], t[S, 0])
    ds, dd = length / len(s), (d1 - d0) / len(d)
    scales = np.broadcast_to([OVERLAP * ds * 1.1, OVERLAP * dd, THIN_M], (len(S), 3))
    return means, scales, yaw_quats(yaw), s[S], D


def box_shell(
    size: tuple[float, float, float],
    step: float,
    faces: str = 'xXyYzZ',
) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Tile faces of an axis-aligned box [0, l] x [0, w] x [0, h] (a corner at the origin).

    Args:
        size: (l, w, h) [m].
        step: Grid step [m].
        faces: Which faces: x/X = back/front (x = 0 / l), y/Y = right/left, z/Z = bottom/top.

    Returns:
        Per face: (face letter, means, scales, quats, a, b) with (a, b) in-face coordinates:
        x/X faces (y, z), y/Y faces (x, z), z/Z faces (x, y).
    """
    length, w, h = size
    ex, ey, ez = np.eye(3)
    spec = {
        'x': ((0, 0, 0), ey, ez, w, h),
        'X': ((length, 0, 0), ey, ez, w, h),
        'y': ((0, 0, 0), ex, ez, length, h),
        'Y': ((0, w, 0), ex, ez, length, h),
        'z': ((0, 0, 0), ex, ey, length, w),
        'Z': ((0, 0, h), ex, ey, length, w),
    }
    out = []
    for f in faces:
        o, u, v, su, sv = spec[f]
        m, s, q, a, b = quad_patch(np.array(o, np.float64), u, v, su, sv, step)
        out.append((f, m, s, q, a, b))
    return out


def blob(
    rng: np.random.Generator, centre: np.ndarray, radii: np.ndarray, n: int, size_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n roughly isotropic Gaussians filling an ellipsoid, denser near its surface.

    Returns:
        (means [n, 3], scales [n, 3], quats [n, 4]); `offsets` of each mean relative to
        centre divided by radii have norm <= 1.
    """
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.55, 1.0, (n, 1)) ** 0.5
    means = np.asarray(centre) + d * r * np.asarray(radii)
    scales = size_m * rng.uniform(0.7, 1.3, (n, 3))
    q = rng.standard_normal((n, 4))
    return means, scales, q / np.linalg.norm(q, axis=1, keepdims=True)
