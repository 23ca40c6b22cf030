"""The small geometry every package shares (numpy): angle wrapping, frame changes between
the world and the ego frame, polyline arc length and projection, quaternions.

The torch twins of the hot paths (the simulator's step and probe) are
`gsdrive_msgs_py.core.geometry_torch`, with the same names; this module never imports
torch, so the codecs and the MCAP reader stay light.

Frames: the ego frame is x forward, y left, origin at the rear axle; `yaw` is the ego's
heading in the world frame [rad]. Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import math

import numpy as np


def rotmat_to_quat_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    """[3, 3] rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd)."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
    sign = -1.0 if q[0] < 0 else 1.0
    return tuple(float(sign * v) for v in q)  # type: ignore[return-value]


def quat_wxyz_to_rotmat(w: float, x: float, y: float, z: float) -> np.ndarray:  # [3, 3]
    """Unit quaternion (normalised here) -> rotation matrix."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f'invalid quaternion ({w}, {x}, {y}, {z})')
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_to_quat_wxyz(yaw_rad: float) -> tuple[float, float, float, float]:
    return (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad))


def quat_wxyz_to_yaw(w: float, x: float, y: float, z: float) -> float:
    """Yaw of a quaternion [rad]; it need not be unit (the form is scale-free).

    Raises:
        ValueError: A zero or non-finite quaternion (no rotation to read).
    """
    n2 = w * w + x * x + y * y + z * z
    if not math.isfinite(n2) or n2 < 1e-18:
        raise ValueError(f'invalid quaternion ({w}, {x}, {y}, {z})')
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # [..., 4] x [..., 4]
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:  # [N, 3, 3] -> [N, 4]
    """Rotation matrices to unit quaternions (the best-conditioned branch per row; the sign
    is the branch's, unlike `rotmat_to_quat_wxyz` and the torch twin, which keep w >= 0)."""
    m = R
    diag = np.stack(
        [
            1 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2],
            1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
            1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
            1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2],
        ],
        -1,
    )
    cand = np.stack(
        [
            np.stack(
                [
                    diag[:, 0],
                    m[:, 2, 1] - m[:, 1, 2],
                    m[:, 0, 2] - m[:, 2, 0],
                    m[:, 1, 0] - m[:, 0, 1],
                ],
                -1,
            ),
            np.stack(
                [
                    m[:, 2, 1] - m[:, 1, 2],
                    diag[:, 1],
                    m[:, 0, 1] + m[:, 1, 0],
                    m[:, 0, 2] + m[:, 2, 0],
                ],
                -1,
            ),
            np.stack(
                [
                    m[:, 0, 2] - m[:, 2, 0],
                    m[:, 0, 1] + m[:, 1, 0],
                    diag[:, 2],
                    m[:, 1, 2] + m[:, 2, 1],
                ],
                -1,
            ),
            np.stack(
                [
                    m[:, 1, 0] - m[:, 0, 1],
                    m[:, 0, 2] + m[:, 2, 0],
                    m[:, 1, 2] + m[:, 2, 1],
                    diag[:, 3],
                ],
                -1,
            ),
        ],
        axis=1,
    )
    q = cand[np.arange(R.shape[0]), diag.argmax(-1)]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# --- angles, frames ---------------------------------------------------------------------


def wrap_angle(angle_rad: np.ndarray | float) -> np.ndarray:  # [...] -> [...] in [-pi, pi]
    """Angles wrapped to [-pi, pi] through atan2 (exact for any finite angle; the torch twin
    uses the cheaper remainder, [-pi, pi), and agrees to 1e-15 off the boundary)."""
    return np.arctan2(np.sin(angle_rad), np.cos(angle_rad))


def world_to_ego(
    points_xy: np.ndarray,  # [..., 2] world [m]
    ego_xy: np.ndarray | tuple[float, float],  # [2]
    ego_yaw_rad: float,
) -> np.ndarray:  # [..., 2] ego frame [m]
    """World points in the ego frame of one ego pose."""
    c, s = np.cos(ego_yaw_rad), np.sin(ego_yaw_rad)
    d = np.asarray(points_xy, dtype=np.float64) - np.asarray(ego_xy, dtype=np.float64)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def ego_to_world(
    points_xy: np.ndarray,  # [..., 2] ego frame [m]
    ego_xy: np.ndarray | tuple[float, float],  # [2]
    ego_yaw_rad: float,
) -> np.ndarray:  # [..., 2] world [m]
    """Ego-frame points of one ego pose in the world frame."""
    c, s = np.cos(ego_yaw_rad), np.sin(ego_yaw_rad)
    p = np.asarray(points_xy, dtype=np.float64)
    o = np.asarray(ego_xy, dtype=np.float64)
    return np.stack(
        [o[0] + c * p[..., 0] - s * p[..., 1], o[1] + s * p[..., 0] + c * p[..., 1]], axis=-1
    )


# --- polylines --------------------------------------------------------------------------


def arc_length(points_xy: np.ndarray) -> np.ndarray:  # [P, 2] -> [P] [m]
    """Arc length of every vertex of a polyline (0 at the first)."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points_xy, axis=0), axis=1))])


def polyline_feet(
    xy: np.ndarray,  # [N, 2]
    start: np.ndarray,  # [S, 2] segment starts
    seg: np.ndarray,  # [S, 2] segment vectors
    len2: np.ndarray,  # [S] squared segment lengths (> 0)
) -> tuple[np.ndarray, np.ndarray]:  # u [N, S] in [0, 1], dist2 [N, S]
    """Every point's foot on every segment: its fraction along the segment and the squared
    distance to it."""
    rel = xy[:, None, :] - start[None]  # [N, S, 2]
    u = np.clip((rel * seg[None]).sum(-1) / len2, 0.0, 1.0)
    e = rel - u[..., None] * seg[None]
    return u, (e * e).sum(-1)


def project_to_polyline(
    xy: np.ndarray,  # [N, 2]
    start: np.ndarray,  # [S, 2] segment starts
    seg: np.ndarray,  # [S, 2] segment vectors
    len2: np.ndarray,  # [S] squared segment lengths (> 0)
    seg_len: np.ndarray,  # [S] segment lengths
    seg_s: np.ndarray,  # [S] arc length of each segment's start
    prev_s: np.ndarray | None = None,  # [N] the last projections' s
    back_m: float = math.inf,
    ahead_m: float = math.inf,
) -> tuple[np.ndarray, np.ndarray]:  # s [N] [m], segment [N] int
    """Arc length of each point's nearest foot on a polyline, searching, with `prev_s`,
    only the segments that start within [prev_s - back_m - 1, prev_s + ahead_m], so a
    route that passes near itself does not make the arc length jump (the simulator's
    projection of the ego on its route; the torch twin has the same arguments)."""
    u, dist2 = polyline_feet(xy, start, seg, len2)
    if prev_s is not None:
        prev = np.asarray(prev_s, dtype=np.float64)[:, None]
        outside = (seg_s < prev - back_m - 1.0) | (seg_s > prev + ahead_m)
        dist2 = np.where(outside, np.inf, dist2)
    best = np.argmin(dist2, axis=1)  # [N]
    return seg_s[best] + u[np.arange(len(best)), best] * seg_len[best], best
