"""The torch twins of `gsdrive_msgs_py.core.geometry` for the hot paths (the simulator's step
and probe, the batched observations, the renderer's poses): the same names, the same
conventions, tensors with leading batch dims. Kept apart so that the contract's numpy
users (codecs, the MCAP reader and writer) never import torch.

Frames: the ego frame is x forward, y left, origin at the rear axle; `yaw` is the ego's
heading in the world frame [rad]. Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def wrap_angle(
    angle_rad: Tensor,  # [...]
) -> Tensor:  # [...] in [-pi, pi)
    """Angles wrapped to [-pi, pi) (the numpy twin uses atan2 and keeps +pi: they agree to
    1e-15 elsewhere)."""
    return torch.remainder(angle_rad + math.pi, 2.0 * math.pi) - math.pi


def world_to_ego(
    points_xy: Tensor,  # [B, ..., 2] world [m]
    ego_xy: Tensor,  # [B, 2]
    ego_yaw: Tensor,  # [B]
) -> Tensor:  # [B, ..., 2] ego frame
    """Express world points in the ego frame of each batch element."""
    extra = points_xy.ndim - 2
    shape = (ego_xy.shape[0],) + (1,) * extra
    c, s = torch.cos(ego_yaw).reshape(shape), torch.sin(ego_yaw).reshape(shape)
    dx = points_xy[..., 0] - ego_xy[:, 0].reshape(shape)
    dy = points_xy[..., 1] - ego_xy[:, 1].reshape(shape)
    return torch.stack([c * dx + s * dy, -s * dx + c * dy], dim=-1)


def ego_to_world(
    points_xy: Tensor,  # [B, ..., 2] ego frame [m]
    ego_xy: Tensor,  # [B, 2]
    ego_yaw: Tensor,  # [B]
) -> Tensor:  # [B, ..., 2] world
    """Express ego-frame points in the world frame."""
    extra = points_xy.ndim - 2
    shape = (ego_xy.shape[0],) + (1,) * extra
    c, s = torch.cos(ego_yaw).reshape(shape), torch.sin(ego_yaw).reshape(shape)
    px, py = points_xy[..., 0], points_xy[..., 1]
    return torch.stack(
        [
            ego_xy[:, 0].reshape(shape) + c * px - s * py,
            ego_xy[:, 1].reshape(shape) + s * px + c * py,
        ],
        dim=-1,
    )


def project_to_polyline(
    xy: Tensor,  # [B, 2]
    start: Tensor,  # [S, 2] segment starts
    seg: Tensor,  # [S, 2] segment vectors
    len2: Tensor,  # [S] squared segment lengths (> 0)
    seg_len: Tensor,  # [S] segment lengths
    seg_s: Tensor,  # [S] arc length of each segment's start
    prev_s: Tensor | None = None,  # [B] arc length of the last projection
    back_m: float = math.inf,
    ahead_m: float = math.inf,
) -> tuple[Tensor, Tensor]:  # s [B] [m], segment [B] int64
    """Arc length of each point's nearest foot on a polyline (`geometry.project_to_polyline`'s
    twin), searching, with `prev_s`, only the segments that start within
    [prev_s - back_m - 1, prev_s + ahead_m], so a route that passes near itself does not make
    the arc length jump."""
    rel = xy[:, None, :] - start  # [B, S, 2]
    u = ((rel * seg).sum(-1) / len2).clamp(0.0, 1.0)  # [B, S]
    e = rel - u[..., None] * seg
    dist2 = (e * e).sum(-1)
    if prev_s is not None:
        prev = prev_s[:, None]
        outside = (seg_s < prev - back_m - 1.0) | (seg_s > prev + ahead_m)
        dist2 = torch.where(outside, math.inf, dist2)
    best = dist2.argmin(1, keepdim=True)  # [B, 1]
    u_b = torch.gather(u, 1, best)[:, 0]
    best = best[:, 0]
    return seg_s[best] + u_b * seg_len[best], best


def segment_at(
    s: Tensor,  # [...] arc length [m]
    knots_s: Tensor,  # [P] arc length of each vertex (increasing)
) -> Tensor:  # [...] int64 in [0, P - 2]
    """The index of the polyline segment each arc length lies on (the first or last one
    beyond the ends)."""
    return (torch.searchsorted(knots_s, s.contiguous(), right=True) - 1).clamp(
        0, knots_s.shape[0] - 2
    )


def polyline_point(
    s: Tensor,  # [...] arc length [m]
    knots_s: Tensor,  # [P] arc length of each vertex (increasing)
    values: Tensor,  # [P, ...] what to interpolate (points, edge pairs)
) -> Tensor:  # [..., ...] values at s (clamped to the ends)
    """Linear interpolation of per-vertex values at arc lengths s."""
    k = segment_at(s, knots_s)
    u = ((s - knots_s[k]) / (knots_s[k + 1] - knots_s[k])).clamp(0.0, 1.0)
    u = u.reshape(*u.shape, *([1] * (values.ndim - 1)))
    return values[k] + u * (values[k + 1] - values[k])


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:  # [N, 4] x [N, 4] -> [N, 4]
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def rotmat_to_quat(R: Tensor) -> Tensor:  # [N, 3, 3] -> [N, 4]
    """Rotation matrices -> unit (w, x, y, z) quaternions with w >= 0 (the best-conditioned
    branch)."""
    m = R
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    cand = torch.stack(
        [
            torch.stack(
                [
                    1 + m00 + m11 + m22,
                    m[:, 2, 1] - m[:, 1, 2],
                    m[:, 0, 2] - m[:, 2, 0],
                    m[:, 1, 0] - m[:, 0, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[:, 2, 1] - m[:, 1, 2],
                    1 + m00 - m11 - m22,
                    m[:, 0, 1] + m[:, 1, 0],
                    m[:, 0, 2] + m[:, 2, 0],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[:, 0, 2] - m[:, 2, 0],
                    m[:, 0, 1] + m[:, 1, 0],
                    1 - m00 + m11 - m22,
                    m[:, 1, 2] + m[:, 2, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[:, 1, 0] - m[:, 0, 1],
                    m[:, 0, 2] + m[:, 2, 0],
                    m[:, 1, 2] + m[:, 2, 1],
                    1 - m00 - m11 + m22,
                ],
                -1,
            ),
        ],
        dim=1,
    )  # [N, 4 branches, 4]
    diag = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1
    )  # [N, 4]
    best = diag.argmax(-1)
    q = cand[torch.arange(R.shape[0], device=R.device), best]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(q[:, :1] < 0, -q, q)


def quat_to_rotmat(quats: Tensor) -> Tensor:  # [..., 4] -> [..., 3, 3]
    """Rotation matrices of (w, x, y, z) quaternions (normalised here)."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)
