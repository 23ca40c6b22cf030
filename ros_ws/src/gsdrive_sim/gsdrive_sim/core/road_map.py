"""The road map of a scene: what the driving simulation needs besides pixels.

A `RoadMap` holds, in the world frame ('map', z up, metres):

- the drivable area as a union of simple polygons (the carriageway between the kerbs,
  parking strips and junction boxes included), with a raster of it for fast point queries
  over arrays or tensors on any device;
- lane centrelines as polylines in the driving direction, with lane ids, widths, left and
  right neighbours (same direction only) and successor / predecessor ids (connectivity
  through junctions);
- static obstacles as oriented boxes (parked cars, cones, barriers, ...);
- spawn points on lanes (x, y, yaw, lane id, arc length).

Everything is numpy float64 (exact geometry); `is_drivable` also takes torch tensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

# Columns of `RoadMap.obstacles`.
OBSTACLE_COLUMNS: tuple[str, ...] = ('x', 'y', 'z', 'length', 'width', 'height', 'yaw')


@dataclass(frozen=True, eq=False)
class Lane:
    """One lane: its centreline in the driving direction and its topology.

    Attributes:
        lane_id: Unique id within the map (>= 0).
        road_id: Id of the road (or junction) the lane belongs to.
        centreline: [P, 2] points (x, y) [m] in the driving direction, P >= 2.
        width_m: Lane width [m].
        left_id: Neighbour lane to the left with the same direction (-1: none).
        right_id: Neighbour lane to the right with the same direction (-1: none).
        successors: Lanes that continue this one (at its end).
        predecessors: Lanes that lead into this one.
        in_junction: True for connector lanes inside a junction box.
        speed_limit_mps: Legal speed [m/s].
    """

    lane_id: int
    road_id: int
    centreline: np.ndarray = field(repr=False)  # [P, 2]
    width_m: float
    left_id: int = -1
    right_id: int = -1
    successors: tuple[int, ...] = ()
    predecessors: tuple[int, ...] = ()
    in_junction: bool = False
    speed_limit_mps: float = 13.9

    def __post_init__(self) -> None:
        c = np.asarray(self.centreline, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2:
            raise ValueError(
                f'lane {self.lane_id}: centreline must be [P >= 2, 2], got {list(c.shape)}'
            )
        if not np.isfinite(c).all():
            raise ValueError(f'lane {self.lane_id}: centreline has NaN/inf')
        if not self.width_m > 0.0:
            raise ValueError(f'lane {self.lane_id}: width_m must be > 0, got {self.width_m}')
        c = c.copy()
        c.setflags(write=False)
        object.__setattr__(self, 'centreline', c)
        object.__setattr__(self, 'successors', tuple(int(v) for v in self.successors))
        object.__setattr__(self, 'predecessors', tuple(int(v) for v in self.predecessors))

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.centreline, axis=0), axis=1).sum())

    def headings(self) -> np.ndarray:  # [P]
        """Heading [rad] at every centreline point (of the segment that starts there)."""
        d = np.diff(self.centreline, axis=0)
        yaw = np.arctan2(d[:, 1], d[:, 0])
        return np.concatenate([yaw, yaw[-1:]])

    def polygon(self) -> np.ndarray:  # [2P, 2]
        """The lane's area: centreline offset by +-width/2 (left edge, then right edge back)."""
        c = self.centreline
        n = polyline_normals(c)
        half = 0.5 * self.width_m
        return np.concatenate([c + half * n, (c - half * n)[::-1]])

    def to_json(self) -> dict:
        return {
            'lane_id': self.lane_id,
            'road_id': self.road_id,
            'width_m': self.width_m,
            'left_id': self.left_id,
            'right_id': self.right_id,
            'successors': list(self.successors),
            'predecessors': list(self.predecessors),
            'in_junction': self.in_junction,
            'speed_limit_mps': self.speed_limit_mps,
        }


@dataclass(frozen=True, eq=False)
class RoadMap:
    """Drivable area, lanes, static obstacles and spawn points of one scene.

    Attributes:
        drivable_polygons: Simple polygons [V_i, 2] whose union is the drivable area.
        lanes: Lanes, `lanes[i].lane_id == i`.
        obstacles: [O, 7] oriented boxes (x, y, z, length, width, height, yaw): centre of the
            footprint (x, y), z of the bottom face [m], sizes [m], yaw [rad].
        obstacle_categories: O category names ('parked_car', 'cone', 'barrier', ...).
        spawn_points: [S, 3] (x, y, yaw) on lane centrelines, clear of obstacles.
        spawn_lane_ids: [S] lane of each spawn point.
        spawn_s_m: [S] arc length of each spawn point along its lane [m].
        raster_resolution_m: Cell size of the drivable raster [m].
    """

    drivable_polygons: tuple[np.ndarray, ...]
    lanes: tuple[Lane, ...]
    obstacles: np.ndarray = field(repr=False)  # [O, 7]
    obstacle_categories: tuple[str, ...]
    spawn_points: np.ndarray = field(repr=False)  # [S, 3]
    spawn_lane_ids: np.ndarray = field(repr=False)  # [S]
    spawn_s_m: np.ndarray = field(repr=False)  # [S]
    raster_resolution_m: float = 0.1
    _raster: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        polys = []
        for i, p in enumerate(self.drivable_polygons):
            p = np.asarray(p, dtype=np.float64)
            if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3 or not np.isfinite(p).all():
                raise ValueError(
                    f'drivable polygon {i} must be finite [V >= 3, 2], got {list(p.shape)}'
                )
            polys.append(_frozen(p))
        if not polys:
            raise ValueError('a road map needs at least one drivable polygon')
        object.__setattr__(self, 'drivable_polygons', tuple(polys))
        object.__setattr__(self, 'lanes', tuple(self.lanes))
        for i, lane in enumerate(self.lanes):
            if lane.lane_id != i:
                raise ValueError(f'lanes[{i}] has lane_id {lane.lane_id}; ids must be 0..L-1')
            for j in (lane.left_id, lane.right_id, *lane.successors, *lane.predecessors):
                if not -1 <= j < len(self.lanes) or (j == -1 and j in lane.successors):
                    raise ValueError(f'lane {i} refers to unknown lane {j}')
        obs = np.asarray(self.obstacles, dtype=np.float64).reshape(-1, len(OBSTACLE_COLUMNS))
        if len(self.obstacle_categories) != obs.shape[0]:
            raise ValueError(
                f'{obs.shape[0]} obstacles but {len(self.obstacle_categories)} categories'
            )
        object.__setattr__(self, 'obstacles', _frozen(obs))
        object.__setattr__(self, 'obstacle_categories', tuple(self.obstacle_categories))
        spawn = np.asarray(self.spawn_points, dtype=np.float64).reshape(-1, 3)
        ids = np.asarray(self.spawn_lane_ids, dtype=np.int64).reshape(-1)
        s = np.asarray(self.spawn_s_m, dtype=np.float64).reshape(-1)
        if not spawn.shape[0] == ids.shape[0] == s.shape[0]:
            raise ValueError(
                f'spawn arrays disagree: {spawn.shape[0]} points, {ids.shape[0]} '
                f'lane ids, {s.shape[0]} arc lengths'
            )
        if ids.size and (ids.min() < 0 or ids.max() >= len(self.lanes)):
            raise ValueError(f'spawn lane ids outside 0..{len(self.lanes) - 1}')
        object.__setattr__(self, 'spawn_points', _frozen(spawn))
        object.__setattr__(self, 'spawn_lane_ids', _frozen(ids))
        object.__setattr__(self, 'spawn_s_m', _frozen(s))
        if not self.raster_resolution_m > 0.0:
            raise ValueError(f'raster_resolution_m must be > 0, got {self.raster_resolution_m}')

    # --- drivable area ------------------------------------------------------------------

    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the drivable area [m]."""
        pts = np.concatenate(self.drivable_polygons)
        return (
            float(pts[:, 0].min()),
            float(pts[:, 1].min()),
            float(pts[:, 0].max()),
            float(pts[:, 1].max()),
        )

    def drivable_raster(self) -> tuple[np.ndarray, tuple[float, float], float]:
        """The drivable raster: (grid [H, W] bool, (x0, y0), resolution [m]).

        Cell (r, c) covers x in [x0 + c * res, x0 + (c + 1) * res) and likewise y with r; it is
        drivable when its centre lies inside a polygon (boundary accuracy ~ res / 2). Built
        once per map (cv2.fillPoly) and cached.
        """
        if 'grid' not in self._raster:
            res = self.raster_resolution_m
            x_min, y_min, x_max, y_max = self.bounds()
            x0, y0 = x_min - 2 * res, y_min - 2 * res
            w = int(math.ceil((x_max - x0) / res)) + 3
            h = int(math.ceil((y_max - y0) / res)) + 3
            grid = np.zeros((h, w), dtype=np.uint8)
            shift = 4  # sub-pixel bits of cv2.fillPoly
            for p in self.drivable_polygons:  # one call per polygon: their union (one call
                # fills even-odd, leaving holes where polygons overlap)
                poly = np.round(((p - (x0, y0)) / res - 0.5) * (1 << shift)).astype(np.int32)
                cv2.fillPoly(grid, [poly], 1, lineType=cv2.LINE_8, shift=shift)
            grid = grid.astype(bool)
            self._raster.update(grid=grid, origin=(x0, y0))
        return self._raster['grid'], self._raster['origin'], self.raster_resolution_m

    def is_drivable(self, xy: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Raster lookup: is each point in the drivable area? Points off the raster are not.

        Args:
            xy: [..., 2] points (x, y) [m], numpy or torch (any device; for hot loops on an
                accelerator keep `drivable_raster()` there and call `raster_lookup`).

        Returns:
            [...] bool of the same kind as `xy`.
        """
        grid, origin, res = self.drivable_raster()
        if isinstance(xy, torch.Tensor):
            return raster_lookup(torch.from_numpy(grid).to(xy.device), origin, res, xy)
        return raster_lookup(grid, origin, res, np.asarray(xy, dtype=np.float64))

    def is_drivable_exact(self, xy: np.ndarray) -> np.ndarray:
        """Exact polygon test (crossing number) of [..., 2] points; slow twin of the raster."""
        xy = np.asarray(xy, dtype=np.float64)
        flat = xy.reshape(-1, 2)
        inside = np.zeros(flat.shape[0], dtype=bool)
        for poly in self.drivable_polygons:
            inside |= points_in_polygon(flat, poly)
        return inside.reshape(xy.shape[:-1])

    def edge_offsets(
        self,
        polyline: np.ndarray,  # [N, 2] world [m]
        max_offset_m: float = 12.0,
    ) -> np.ndarray:  # [N, 2] (left, right) [m], in [0, max_offset_m]
        """How far the drivable area reaches beside each vertex of a polyline (a route).

        From each vertex, points are marched outwards along the polyline's left and right
        unit normals (`polyline_normals`) in steps of the raster resolution; a side's offset
        is the last step whose points, the vertex included, are all drivable (the raster,
        as off-road is tested), so the boundary lies within one step beyond it. A vertex
        off the drivable area reads 0 on both sides; a side drivable all the way reads
        `max_offset_m` (a junction box, an open square).

        Args:
            polyline: [N >= 2, 2] vertices (x, y) [m].
            max_offset_m: Widest offset searched [m].

        Returns:
            [N, 2] float64 offsets (left, right) [m].
        """
        c = np.asarray(polyline, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2:
            raise ValueError(f'polyline must be [N >= 2, 2], got {list(c.shape)}')
        if not max_offset_m > 0.0:
            raise ValueError(f'max_offset_m must be > 0, got {max_offset_m}')
        res = self.raster_resolution_m
        steps = res * np.arange(int(math.floor(max_offset_m / res)) + 1)  # [K], 0 first
        n = polyline_normals(c)  # [N, 2]
        out = np.zeros((c.shape[0], 2))
        for j, sign in enumerate((1.0, -1.0)):
            pts = c[:, None, :] + sign * steps[None, :, None] * n[:, None, :]  # [N, K, 2]
            ok = np.cumprod(self.is_drivable(pts), axis=1).astype(bool)  # drivable so far
            last = ok.sum(1) - 1  # [N] index of the last all-drivable step (-1: none)
            out[:, j] = np.where(last >= 0, steps[np.maximum(last, 0)], 0.0)
        return np.minimum(out, max_offset_m)

    # --- lanes --------------------------------------------------------------------------

    def project_to_lanes(
        self,
        xy: np.ndarray,
        lane_ids: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nearest lane centreline point of each query point.

        Args:
            xy: [N, 2] points [m].
            lane_ids: Lanes to consider (default all).

        Returns:
            (lane_id [N], s_m [N] arc length of the foot point, lateral_m [N] signed offset,
            positive to the lane's left, heading_rad [N] of the centreline at the foot point).
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        ids = np.arange(len(self.lanes)) if lane_ids is None else np.asarray(lane_ids)
        a_all, d_all, s0_all, lid_all = [], [], [], []
        for i in ids:
            c = self.lanes[int(i)].centreline
            d = np.diff(c, axis=0)
            seg = np.linalg.norm(d, axis=1)
            a_all.append(c[:-1])
            d_all.append(d)
            s0_all.append(np.concatenate([[0.0], np.cumsum(seg)[:-1]]))
            lid_all.append(np.full(len(d), int(i)))
        a, d = np.concatenate(a_all), np.concatenate(d_all)  # [M, 2]
        s0, lid = np.concatenate(s0_all), np.concatenate(lid_all)
        len2 = np.maximum((d * d).sum(1), 1e-12)
        rel = xy[:, None, :] - a[None]  # [N, M, 2]
        t = np.clip((rel * d[None]).sum(-1) / len2, 0.0, 1.0)  # [N, M]
        foot = a[None] + t[..., None] * d[None]
        dist2 = ((xy[:, None, :] - foot) ** 2).sum(-1)
        best = dist2.argmin(1)  # [N]
        rows = np.arange(xy.shape[0])
        db = d[best]
        cross = db[:, 0] * rel[rows, best, 1] - db[:, 1] * rel[rows, best, 0]
        lateral = np.sign(cross) * np.sqrt(dist2[rows, best])
        s = s0[best] + t[rows, best] * np.sqrt(len2[best])
        return lid[best], s, lateral, np.arctan2(db[:, 1], db[:, 0])

    def lane_pose_at(self, lane_id: int, s_m: float) -> tuple[float, float, float]:
        """(x, y, yaw) on a lane's centreline at arc length s (clamped to the lane)."""
        c = self.lanes[lane_id].centreline
        seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        s = float(np.clip(s_m, 0.0, cum[-1]))
        k = int(np.clip(np.searchsorted(cum, s, side='right') - 1, 0, len(seg) - 1))
        t = (s - cum[k]) / max(seg[k], 1e-12)
        p = c[k] + t * (c[k + 1] - c[k])
        yaw = math.atan2(c[k + 1, 1] - c[k, 1], c[k + 1, 0] - c[k, 0])
        return float(p[0]), float(p[1]), yaw

    # --- obstacles ----------------------------------------------------------------------

    def obstacle_corners(self) -> np.ndarray:  # [O, 4, 2]
        """Footprint corners of every obstacle box (counter-clockwise)."""
        return box_corners(
            self.obstacles[:, 0:2],
            self.obstacles[:, 3],
            self.obstacles[:, 4],
            self.obstacles[:, 6],
        )


# --- geometry helpers (numpy) ---------------------------------------------------------------


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


def raster_lookup(
    grid: np.ndarray | torch.Tensor,
    origin: tuple[float, float],
    resolution_m: float,
    xy: np.ndarray | torch.Tensor,
) -> np.ndarray | torch.Tensor:
    """Look [..., 2] points up in a [H, W] bool raster (see `RoadMap.drivable_raster`)."""
    h, w = grid.shape
    if isinstance(xy, torch.Tensor):
        c = torch.floor((xy[..., 0] - origin[0]) / resolution_m).long()
        r = torch.floor((xy[..., 1] - origin[1]) / resolution_m).long()
        ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        return grid[r.clamp(0, h - 1), c.clamp(0, w - 1)] & ok
    c = np.floor((xy[..., 0] - origin[0]) / resolution_m).astype(np.int64)
    r = np.floor((xy[..., 1] - origin[1]) / resolution_m).astype(np.int64)
    ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)
    return grid[np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)] & ok


def points_in_polygon(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Crossing-number test of [N, 2] points against a simple polygon [V, 2] -> [N] bool."""
    x, y = xy[:, 0:1], xy[:, 1:2]  # [N, 1]
    x1, y1 = poly[:, 0][None], poly[:, 1][None]  # [1, V]
    x2, y2 = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    straddle = (y1 > y) != (y2 > y)
    with np.errstate(divide='ignore', invalid='ignore'):
        x_cross = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
    return ((straddle & (x < x_cross)).sum(1) % 2) == 1


def polyline_normals(c: np.ndarray) -> np.ndarray:  # [P, 2] -> [P, 2]
    """Unit left normals of a polyline (tangents averaged at interior vertices)."""
    d = np.diff(c, axis=0)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    t = np.concatenate([d[:1], d[:-1] + d[1:], d[-1:]])
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def box_corners(
    xy: np.ndarray, length: np.ndarray, width: np.ndarray, yaw: np.ndarray
) -> np.ndarray:  # [O, 4, 2]
    """Corners of oriented rectangles (centre xy [O, 2], sizes [O], yaw [O])."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = 0.5 * np.asarray(length), 0.5 * np.asarray(width)
    local = np.stack(
        [
            np.stack([hl, hw], -1),
            np.stack([-hl, hw], -1),
            np.stack([-hl, -hw], -1),
            np.stack([hl, -hw], -1),
        ],
        axis=1,
    )  # [O, 4, 2]
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], axis=1)  # [O, 2, 2]
    return np.einsum('oij,okj->oki', rot, local) + np.asarray(xy)[:, None, :]
