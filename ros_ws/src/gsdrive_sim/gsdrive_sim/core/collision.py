"""Geometric collisions: oriented boxes by the separating-axis theorem, and off-road.

Boxes are footprints [..., 5] = (cx, cy, length, width, yaw) in one plane frame. Two
convex boxes are disjoint iff one of the four edge normals separates their projections;
touching counts as a collision. `boxes_overlap_reference` is the slow twin (exact polygon
intersection of the corner sets) the tests compare against.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from gsdrive_sim.core.road_map import box_corners, points_in_polygon


def box_corners_torch(
    box: Tensor,  # [..., 5]
) -> Tensor:  # [..., 4, 2] counter-clockwise
    """Corners of oriented boxes (front-left, rear-left, rear-right, front-right)."""
    c, s = torch.cos(box[..., 4]), torch.sin(box[..., 4])
    hl, hw = 0.5 * box[..., 2], 0.5 * box[..., 3]
    sx = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=box.dtype, device=box.device)
    sy = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=box.dtype, device=box.device)
    lx = hl[..., None] * sx  # [..., 4]
    ly = hw[..., None] * sy
    x = box[..., 0, None] + c[..., None] * lx - s[..., None] * ly
    y = box[..., 1, None] + s[..., None] * lx + c[..., None] * ly
    return torch.stack([x, y], dim=-1)


def boxes_overlap(
    a: Tensor,  # [..., 5]
    b: Tensor,  # [..., 5] (broadcast against a)
) -> Tensor:  # [...] bool
    """Separating-axis test of oriented boxes (broadcasting over leading dims)."""
    return sat_overlap(
        a[..., 0],
        a[..., 1],
        torch.cos(a[..., 4]),
        torch.sin(a[..., 4]),
        0.5 * a[..., 2],
        0.5 * a[..., 3],
        b[..., 0],
        b[..., 1],
        torch.cos(b[..., 4]),
        torch.sin(b[..., 4]),
        0.5 * b[..., 2],
        0.5 * b[..., 3],
    )


def box_features(
    box: Tensor,  # [..., 5]
) -> Tensor:  # [..., 6] (cx, cy, cos yaw, sin yaw, half length, half width)
    """What `sat_overlap` needs of a box, for boxes tested many times (precompute once)."""
    return torch.stack(
        [
            box[..., 0],
            box[..., 1],
            torch.cos(box[..., 4]),
            torch.sin(box[..., 4]),
            0.5 * box[..., 2],
            0.5 * box[..., 3],
        ],
        dim=-1,
    )


def sat_overlap(
    ax: Tensor,
    ay: Tensor,
    ca: Tensor,
    sa: Tensor,
    hla: Tensor | float,
    hwa: Tensor | float,
    bx: Tensor,
    by: Tensor,
    cb: Tensor,
    sb: Tensor,
    hlb: Tensor | float,
    hwb: Tensor | float,
) -> Tensor:  # [...] bool
    """Separating-axis test on box parts: centres, cos/sin of the yaws, half extents.

    Every argument broadcasts against the others (half extents may be plain floats).
    """
    dx, dy = bx - ax, by - ay
    # |cos| and |sin| of the relative yaw give every cross-projection of the box axes.
    cr = (ca * cb + sa * sb).abs()  # |ea1 . eb1| = |ea2 . eb2|
    sr = (sa * cb - ca * sb).abs()  # |ea1 . eb2| = |ea2 . eb1|
    pa1 = (dx * ca + dy * sa).abs()  # centre offset on a's length axis
    pa2 = (dy * ca - dx * sa).abs()
    pb1 = (dx * cb + dy * sb).abs()
    pb2 = (dy * cb - dx * sb).abs()
    sep = (
        (pa1 > hla + hlb * cr + hwb * sr)
        | (pa2 > hwa + hlb * sr + hwb * cr)
        | (pb1 > hlb + hla * cr + hwa * sr)
        | (pb2 > hwb + hla * sr + hwa * cr)
    )
    return ~sep


def boxes_overlap_reference(
    a: np.ndarray,  # [5]
    b: np.ndarray,  # [5]
) -> bool:
    """Slow twin: do the two box polygons intersect (edge crossing or containment)?"""
    pa = box_corners(
        np.asarray(a[None, :2]), np.asarray([a[2]]), np.asarray([a[3]]), np.asarray([a[4]])
    )[0]
    pb = box_corners(
        np.asarray(b[None, :2]), np.asarray([b[2]]), np.asarray([b[3]]), np.asarray([b[4]])
    )[0]

    def cross(o: np.ndarray, p: np.ndarray, q: np.ndarray) -> float:
        return float((p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0]))

    def on_segment(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> bool:
        return min(p[0], q[0]) <= r[0] <= max(p[0], q[0]) and min(p[1], q[1]) <= r[1] <= max(
            p[1], q[1]
        )

    def segments_intersect(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray) -> bool:
        d1, d2 = cross(q1, q2, p1), cross(q1, q2, p2)
        d3, d4 = cross(p1, p2, q1), cross(p1, p2, q2)
        if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 and d2 and d3 and d4:
            return True
        return (
            (d1 == 0 and on_segment(q1, q2, p1))
            or (d2 == 0 and on_segment(q1, q2, p2))
            or (d3 == 0 and on_segment(p1, p2, q1))
            or (d4 == 0 and on_segment(p1, p2, q2))
        )

    for i in range(4):
        for j in range(4):
            if segments_intersect(pa[i], pa[(i + 1) % 4], pb[j], pb[(j + 1) % 4]):
                return True
    return bool(points_in_polygon(pa[:1], pb)[0] or points_in_polygon(pb[:1], pa)[0])


class RasterMap:
    """The drivable raster as a tensor on a device, for batched footprint lookups.

    Args:
        grid: [H, W] bool raster (see `RoadMap.drivable_raster`).
        origin: (x0, y0) of cell (0, 0) [m].
        resolution_m: Cell size [m].
        device: Device of the tensor copy.
    """

    def __init__(
        self,
        grid: np.ndarray,
        origin: tuple[float, float],
        resolution_m: float,
        device: torch.device | str,
    ) -> None:
        self.grid = torch.from_numpy(np.ascontiguousarray(grid)).to(device)
        self.height, self.width = int(grid.shape[0]), int(grid.shape[1])
        self.x0, self.y0 = float(origin[0]), float(origin[1])
        self.inv_res = 1.0 / float(resolution_m)
        # The same numbers as 0-d tensors for `lookup_xy`: a compiled step then reads them
        # as data, so one graph serves every map (Python floats would be baked in).
        self._x0, self._y0, self._inv_res = (
            torch.tensor(v, dtype=torch.float64, device=device)
            for v in (self.x0, self.y0, self.inv_res)
        )
        # The grid with a border of non-drivable cells: a cell index clamped to [-1, size]
        # then lands off the raster exactly when the point is, with no separate bounds test.
        padded = torch.zeros(self.height + 2, self.width + 2, dtype=torch.bool, device=device)
        padded[1:-1, 1:-1] = self.grid
        self._padded = padded

    def lookup_xy(
        self,
        x: Tensor,  # [...] world [m]
        y: Tensor,  # [...] (same shape)
    ) -> Tensor:  # [...] bool
        """Drivable? (coordinates apart); points off the raster are not."""
        h, w = self._padded.shape  # height + 2, width + 2
        c = torch.floor((x - self._x0) * self._inv_res).long().clamp(-1, w - 2) + 1
        r = torch.floor((y - self._y0) * self._inv_res).long().clamp(-1, h - 2) + 1
        return self._padded[r, c]

    def lookup(
        self,
        xy: Tensor,  # [..., 2] world [m]
    ) -> Tensor:  # [...] bool
        """Drivable? Points off the raster are not."""
        return self.lookup_xy(xy[..., 0], xy[..., 1])

    def off_road(
        self,
        box: Tensor,  # [..., 5]
    ) -> Tensor:  # [...] bool
        """True when any footprint corner leaves the drivable area."""
        return ~self.lookup(box_corners_torch(box)).all(dim=-1)
