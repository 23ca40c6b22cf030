"""Small rotation helpers shared by the codecs and the MCAP writer (numpy only)."""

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
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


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
