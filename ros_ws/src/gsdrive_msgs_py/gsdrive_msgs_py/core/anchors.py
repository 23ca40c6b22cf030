"""The anchor grid of the action space and the trajectory spec.

The policy's action is a pair of categorical choices, one longitudinal anchor (x, forward)
and one lateral anchor (y, left), that together name the next waypoint 0.5 s ahead in the
ego frame. Sim, policy, checkpoints and actions all carry the grid's hash, so a policy
trained on one grid can never silently drive a simulator that reads another.

The default grid (`DEFAULT_ANCHOR_GRID`) is 121 x 61 anchors, 0.1 m apart on both axes:
x in [-1, 11] m (reverse at 2 m/s to the vehicle's 22 m/s) and y in [-3, 3] m, so driving
straight (y = 0) and stopping (x = 0) are anchors. The sim's controller turns the waypoint
into the step's mean velocity, so an x anchor is a speed (0.2 m/s apart) and rounding to
the nearest one changes the acceleration by at most 0.4 m/s^2; a y anchor changes the
lateral acceleration by at most 2 x 0.05 / dt^2 = 0.4 m/s^2 at any speed. Measured on the
validation split (`bench/closed_loop.py`), the rule expert snapped to its nearest anchor
pair is then as successful and as comfortable as the continuous one. The paper's count
(9 x 9: the authors' release, `RELEASE_ANCHOR_GRID`, x in [-0.65, 10.1], y in [-4.2, 3.5])
has no y = 0 anchor and x anchors 1.34 m (2.7 m/s) apart; the snapped expert on it is
neither (it stays available, with its own hash, for fidelity runs).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class TrajectorySpec:
    """Shape of every trajectory in the stack.

    Attributes:
        num_points: Future points per trajectory (the first is dt_s ahead).
        dt_s: Time between consecutive points [s]; also the policy step.
    """

    num_points: int = 6
    dt_s: float = 0.5

    def __post_init__(self) -> None:
        if self.num_points < 1:
            raise ValueError(f'num_points must be >= 1, got {self.num_points}')
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f'dt_s must be positive, got {self.dt_s}')

    @property
    def horizon_s(self) -> float:
        return self.num_points * self.dt_s

    def times_s(self) -> np.ndarray:  # [num_points]
        return self.dt_s * np.arange(1, self.num_points + 1, dtype=np.float64)


TRAJECTORY_SPEC = TrajectorySpec()


@dataclass(frozen=True)
class AnchorGrid:
    """Uniformly spaced anchors on each axis of the next-waypoint space (ego frame).

    Attributes:
        x_min_m, x_max_m: Longitudinal range [m] (forward positive).
        num_x: Number of longitudinal anchors.
        y_min_m, y_max_m: Lateral range [m] (left positive).
        num_y: Number of lateral anchors.
    """

    x_min_m: float = -1.0
    x_max_m: float = 11.0
    num_x: int = 121
    y_min_m: float = -3.0
    y_max_m: float = 3.0
    num_y: int = 61

    def __post_init__(self) -> None:
        for lo, hi, n, axis in (
            (self.x_min_m, self.x_max_m, self.num_x, 'x'),
            (self.y_min_m, self.y_max_m, self.num_y, 'y'),
        ):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(
                    f'anchor grid {axis} range must be finite and increasing: [{lo}, {hi}]'
                )
            if n < 2:
                raise ValueError(f'anchor grid needs >= 2 anchors on {axis}, got {n}')

    @property
    def anchors_x(self) -> np.ndarray:  # [num_x]
        return np.linspace(self.x_min_m, self.x_max_m, self.num_x)

    @property
    def anchors_y(self) -> np.ndarray:  # [num_y]
        return np.linspace(self.y_min_m, self.y_max_m, self.num_y)

    @property
    def spacing_x_m(self) -> float:
        return (self.x_max_m - self.x_min_m) / (self.num_x - 1)

    @property
    def spacing_y_m(self) -> float:
        return (self.y_max_m - self.y_min_m) / (self.num_y - 1)

    @functools.cached_property
    def hash(self) -> str:
        """Stable 16-hex-digit hash of the grid definition (computed once per grid: every
        policy step that meets a simulator checks it)."""
        canon = json.dumps(
            {k: (round(v, 9) if isinstance(v, float) else v) for k, v in asdict(self).items()},
            sort_keys=True,
        )
        return hashlib.sha256(canon.encode()).hexdigest()[:16]

    def waypoint(self, index_x: int, index_y: int) -> tuple[float, float]:
        """The waypoint (x, y) [m] that a pair of anchor indices names."""
        wp = self.waypoints(np.array([[index_x, index_y]]))
        return float(wp[0, 0]), float(wp[0, 1])

    def check_indices(self, index_x: int, index_y: int) -> None:
        self.check_index_array(np.array([[index_x, index_y]]))

    def check_index_array(self, index_xy: np.ndarray) -> None:  # [..., 2] int
        """Raise ValueError unless every pair (x, y) of `index_xy` is on the grid."""
        idx = np.asarray(index_xy)
        if idx.size and (
            idx.shape[-1] != 2
            or idx.dtype.kind not in 'iu'
            or idx[..., 0].min() < 0
            or idx[..., 0].max() >= self.num_x
            or idx[..., 1].min() < 0
            or idx[..., 1].max() >= self.num_y
        ):
            raise ValueError(
                f'anchor indices {idx.tolist()} outside the {self.num_x}x{self.num_y} grid'
            )

    def waypoints(self, index_xy: np.ndarray) -> np.ndarray:  # [..., 2] int -> [..., 2] m
        """The waypoints (x, y) [m] that anchor index pairs name (checked): the one index ->
        metre mapping (`anchors_torch.anchor_waypoints` is its torch twin)."""
        idx = np.asarray(index_xy)
        self.check_index_array(idx)
        return np.stack([self.anchors_x[idx[..., 0]], self.anchors_y[idx[..., 1]]], axis=-1)

    def nearest(self, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the anchors nearest to waypoints (any matching shapes; the edge anchor
        outside the grid's box): the one metre -> index mapping
        (`anchors_torch.nearest_anchors` is its torch twin)."""
        x_m, y_m = np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64)
        if not (np.isfinite(x_m).all() and np.isfinite(y_m).all()):
            raise ValueError('waypoints contain NaN/inf')
        ix = np.abs(x_m[..., None] - self.anchors_x).argmin(-1)
        iy = np.abs(y_m[..., None] - self.anchors_y).argmin(-1)
        return ix, iy

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> AnchorGrid:
        try:
            return cls(
                float(data['x_min_m']),
                float(data['x_max_m']),
                int(data['num_x']),
                float(data['y_min_m']),
                float(data['y_max_m']),
                int(data['num_y']),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f'malformed anchor grid description: missing or bad {exc}') from exc


DEFAULT_ANCHOR_GRID = AnchorGrid()
RELEASE_ANCHOR_GRID = AnchorGrid(
    x_min_m=-0.65, x_max_m=10.1, num_x=9, y_min_m=-4.2, y_max_m=3.5, num_y=9
)
ANCHOR_GRIDS = {'default': DEFAULT_ANCHOR_GRID, 'release': RELEASE_ANCHOR_GRID}


class AnchorGridMismatch(ValueError):
    """An action, checkpoint or message refers to another anchor grid than the receiver's."""


def check_grid_hash(received: str, expected: AnchorGrid, what: str) -> None:
    """Raise AnchorGridMismatch when `received` is not the hash of `expected`."""
    if received != expected.hash:
        raise AnchorGridMismatch(
            f'{what} uses anchor grid {received!r}, expected {expected.hash!r} '
            f'({expected.num_x}x{expected.num_y})'
        )
