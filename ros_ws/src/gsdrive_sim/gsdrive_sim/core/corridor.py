"""The drivable corridor of a logged drive: polygons covering everything within a half
width of some polylines (the route and the ego's path), traced from a raster. A log
scenario's drivable area (`log_scenario.log_road_map`)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

# Largest corridor raster (cells; 2 km x 0.3 km at 0.1 m): its distance transform is float32.
_MAX_CORRIDOR_CELLS = 64_000_000


def corridor_polygons(
    polylines: Sequence[np.ndarray], half_width_m: float, resolution_m: float = 0.1
) -> list[np.ndarray]:
    """Simple, disjoint polygons [V_i, 2] covering the points within `half_width_m` of any
    of the polylines [P_j, 2] (round ends and joins), traced from a raster of
    `resolution_m` cells (accurate to about one cell); enclosed holes are filled."""
    pts = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polylines])
    res = float(resolution_m)
    margin = half_width_m + 3.0 * res
    x0, y0 = pts.min(0) - margin
    x1, y1 = pts.max(0) + margin
    w = int(math.ceil((x1 - x0) / res)) + 1
    h = int(math.ceil((y1 - y0) / res)) + 1
    if w * h > _MAX_CORRIDOR_CELLS:
        raise ValueError(
            f'the corridor raster would be {w} x {h} cells of {res} m (more '
            f'than {_MAX_CORRIDOR_CELLS}): cut the log into shorter episodes or '
            'use a coarser corridor_resolution_m'
        )
    lines = np.ones((h, w), dtype=np.uint8)  # 0 on the polylines
    shift = 4
    for p in polylines:
        p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
        pix = np.round(((p - (x0, y0)) / res - 0.5) * (1 << shift)).astype(np.int32)
        if len(pix) == 1:
            pix = np.concatenate([pix, pix])
        cv2.polylines(lines, [pix], False, 0, thickness=1, lineType=cv2.LINE_8, shift=shift)
    dist = cv2.distanceTransform(lines, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)  # [px]
    inside = (dist <= half_width_m / res + 0.5).astype(np.uint8)
    contours, _ = cv2.findContours(inside, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for cnt in contours:
        cnt = cv2.approxPolyDP(cnt, 1.0, True)[:, 0, :].astype(np.float64)  # [V, 2] (col, row)
        if len(cnt) < 3:
            continue
        out.append(np.stack([x0 + (cnt[:, 0] + 0.5) * res, y0 + (cnt[:, 1] + 0.5) * res], 1))
    if not out:
        raise ValueError('the corridor around the route has no area')
    return out
