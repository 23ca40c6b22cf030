"""Vehicle paths on a road map's lanes: lane chains through successors, lane changes.

Shared by the scenario generator (`gsdrive_sim.core.scenario`) and its hazard scenes
(`gsdrive_sim.core.hazard`). Every path is a polyline [P, 2] in the world frame at ~1 m
spacing with no repeated points (what `agents.make_paths` takes).
"""

from __future__ import annotations

import numpy as np

from gsdrive_msgs_py.core.geometry import arc_length
from gsdrive_sim.core.procedural.layout import resample
from gsdrive_sim.core.road_map import RoadMap


def lane_chain(
    road_map: RoadMap, first: int, min_length_m: float, rng: np.random.Generator
) -> list[int]:
    """Lanes from `first` through random successors until min_length_m (at most 12)."""
    chain, total = [first], road_map.lanes[first].length_m
    while total < min_length_m and len(chain) < 12:
        succ = road_map.lanes[chain[-1]].successors
        if not succ:
            break
        nxt = int(succ[int(rng.integers(len(succ)))])
        chain.append(nxt)
        total += road_map.lanes[nxt].length_m
    return chain


def join_polylines(pieces: list[np.ndarray], spacing_m: float = 1.0) -> np.ndarray:
    """Polylines end to end (a shared joint point kept once), resampled at spacing_m."""
    pts = [pieces[0]]
    for p in pieces[1:]:
        pts.append(p[1:] if np.linalg.norm(p[0] - pts[-1][-1]) < 1e-6 else p)
    out = resample(np.concatenate(pts), spacing_m)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(out, axis=0), axis=1) > 1e-6])
    return out[keep]


def chain_polyline(road_map: RoadMap, chain: list[int]) -> np.ndarray:  # [P, 2]
    """The centrelines of a lane chain joined into one path."""
    return join_polylines([np.asarray(road_map.lanes[k].centreline) for k in chain])


def lane_change_path(
    road_map: RoadMap,
    lane: int,
    target: int,
    s_start: float,
    s_len: float,
    rng: np.random.Generator,
    min_length_m: float,
) -> np.ndarray:  # [P, 2]
    """Lane `lane` until s_start, a smooth blend into `target` over s_len, then target's
    successors (random, until min_length_m)."""
    src = resample(np.asarray(road_map.lanes[lane].centreline), 1.0)
    dst = np.asarray(road_map.lanes[target].centreline)
    ls = arc_length(src)
    ld = arc_length(dst)
    scale = ld[-1] / ls[-1]
    s_end = s_start + s_len
    part = ls <= s_end
    w = np.clip((ls[part] - s_start) / s_len, 0.0, 1.0)
    w = w * w * (3.0 - 2.0 * w)
    sd = ls[part] * scale
    pd = np.stack([np.interp(sd, ld, dst[:, 0]), np.interp(sd, ld, dst[:, 1])], axis=1)
    blend = (1.0 - w)[:, None] * src[part] + w[:, None] * pd
    rest = ld > s_end * scale
    tail = [dst[rest]] if rest.any() else []
    chain = lane_chain(road_map, target, min_length_m, rng)[1:]
    pieces = [blend] + tail + [np.asarray(road_map.lanes[k].centreline) for k in chain]
    return join_polylines(pieces)
