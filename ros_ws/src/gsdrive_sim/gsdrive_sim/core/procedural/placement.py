"""Simple, seeded placement of the ego and the actors on a road map's spawn points.

Meant for demos, benchmarks and tests (the driving simulation brings its own scenarios):
the ego goes on a lane with road ahead of it, actors on other spawn points (one ahead of
the ego on its lane when possible), never overlapping each other or the ego.
"""

from __future__ import annotations

import math

import numpy as np

from gsdrive_sim.core.road_map import RoadMap


def pick_ego_spawn(
    road_map: RoadMap,
    rng: np.random.Generator,
    ahead_m: float = 60.0,
    behind_m: float = 40.0,
    approach_junction: bool = False,
) -> int:
    """A spawn point with >= ahead_m of lane (and successors) ahead and >= behind_m behind.

    With approach_junction, prefer points 20-45 m before the end of a lane that leads into
    a junction (when the map has one).
    """
    lengths = np.array([ln.length_m for ln in road_map.lanes])
    ahead = np.empty(len(road_map.spawn_points))
    for k, (lid, s) in enumerate(zip(road_map.spawn_lane_ids, road_map.spawn_s_m, strict=True)):
        lane = road_map.lanes[int(lid)]
        nxt = max((lengths[j] for j in lane.successors), default=0.0)
        ahead[k] = lengths[int(lid)] - s + nxt
    ok = np.flatnonzero((ahead >= ahead_m) & (road_map.spawn_s_m >= behind_m))
    if approach_junction:
        to_end = lengths[road_map.spawn_lane_ids] - road_map.spawn_s_m
        leads_in = np.array(
            [
                any(road_map.lanes[j].in_junction for j in road_map.lanes[int(lid)].successors)
                for lid in road_map.spawn_lane_ids
            ],
            dtype=bool,
        )
        near = np.flatnonzero(leads_in & (to_end > 20.0) & (to_end < 45.0))
        if near.size:
            ok = near
    if ok.size == 0:
        return int(np.argmax(ahead))
    return int(rng.choice(ok))


def place_actors(
    road_map: RoadMap,
    ego_spawn: int,
    sizes: np.ndarray,
    rng: np.random.Generator,
    min_gap_m: float = 2.0,
    ego_clearance_m: float = 6.0,
) -> np.ndarray:  # [A, 4]
    """Poses (x, y, z, yaw) for actors of box sizes [A, 3] on free spawn points.

    The first actor goes 12-25 m ahead of the ego on its lane when that lane is long
    enough; the others on random spawn points. Actors that find no free spot are parked
    far below the ground (z = -100 m) so a caller can hide them.
    """
    sizes = np.asarray(sizes, dtype=np.float64).reshape(-1, 3)
    ego = road_map.spawn_points[ego_spawn]
    placed: list[tuple[float, float, float]] = [(ego[0], ego[1], ego_clearance_m)]
    poses = np.zeros((len(sizes), 4))
    order = rng.permutation(len(road_map.spawn_points))
    lid = int(road_map.spawn_lane_ids[ego_spawn])
    s_ego = float(road_map.spawn_s_m[ego_spawn])
    for i, (length, width, _) in enumerate(sizes):
        radius = 0.5 * math.hypot(length, width)
        candidates: list[tuple[float, float, float]] = []
        if i == 0:
            s = s_ego + float(rng.uniform(12.0, 25.0))
            if s < road_map.lanes[lid].length_m - 3.0:
                candidates.append(road_map.lane_pose_at(lid, s))
        candidates += [tuple(road_map.spawn_points[k]) for k in order]
        for x, y, yaw in candidates:
            if all(math.hypot(x - px, y - py) > radius + pr + min_gap_m for px, py, pr in placed):
                poses[i] = (x, y, 0.0, yaw)
                placed.append((x, y, radius))
                break
        else:
            poses[i] = (0.0, 0.0, -100.0, 0.0)
    return poses
