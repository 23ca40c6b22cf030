"""The joint IDM run of a procedural draw and its safety pass (`gsdrive_sim.core.scenario`).

Everyone, ego included, is simulated on their paths with the IDM of
`gsdrive_sim.core.agents` at the step rate; the ego's run, comfort-limited, is the expert.
`settle` then checks the expert's boxes (with a clearance, between the steps too) against
every agent, removes the first one the expert would touch and runs again, until no agent
is touched; it also derives the expert log, its goal and the off-road check.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from gsdrive_msgs_py.core.geometry import arc_length
from gsdrive_sim.core.agents import (
    IdmParams,
    Paths,
    find_leaders,
    idm_step,
    make_paths,
    path_boxes,
    path_pose,
    polyline_curvature,
)
from gsdrive_sim.core.collision import RasterMap, boxes_overlap
from gsdrive_sim.core.lane_paths import chain_polyline, lane_chain, lane_change_path
from gsdrive_sim.core.procedural.placement import place_actors
from gsdrive_sim.core.road_map import RoadMap
from gsdrive_sim.core.scenario_config import ScenarioConfig

# Positions per step at which the safety pass looks for contacts with the expert.
_SAFETY_SUBSTEPS = 5


def simulate_joint(
    paths: Paths,
    s0: np.ndarray,
    v0: np.ndarray,
    active: np.ndarray,
    steps: int,
    idm: IdmParams,
    dt_s: float,
    ego_decel_mps2: float,
    ego_jerk_mps3: float,
    ego_speed_mps: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Everyone on their paths for `steps` steps: s, speed [steps + 1, N], valid.

    The last row is the expert: its IDM acceleration over each step is clamped to
    [-ego_decel, IDM max accel] and to within ego_jerk x dt of its previous step's, and it
    then moves at that constant acceleration (no reversing). With `ego_speed_mps` the last
    row instead holds that speed whatever is ahead (a constant-velocity driver, which the
    agents still react to).
    """
    s = torch.as_tensor(s0, dtype=torch.float64)[None]
    v = torch.as_tensor(v0, dtype=torch.float64)[None]
    valid = torch.as_tensor(active, dtype=torch.bool)[None]
    out_s, out_v, out_ok = [s[0]], [v[0]], [valid[0]]
    a_prev = 0.0
    for step in range(steps):
        boxes = path_boxes(paths, s)
        lead = find_leaders(paths, s, valid, boxes, v, valid, idm)
        s_old, v_old = s, v
        s, v, valid = idm_step(paths, s, v, valid, lead, idm, dt_s)
        if ego_speed_mps is not None:
            s, v = s.clone(), v.clone()
            s[0, -1] = s_old[0, -1] + ego_speed_mps * dt_s
            v[0, -1] = ego_speed_mps
            out_s.append(s[0])
            out_v.append(v[0])
            out_ok.append(valid[0])
            continue
        a = float(v[0, -1] - v_old[0, -1]) / dt_s
        lo, hi = -ego_decel_mps2, idm.max_accel_mps2
        if step > 0:
            jump = ego_jerk_mps3 * dt_s
            lo, hi = max(lo, a_prev - jump), min(hi, a_prev + jump)
        a = min(max(a, lo), hi)
        ve0 = float(v_old[0, -1])
        ve1 = ve0 + a * dt_s
        if ve1 < 0.0:  # stops within the step: no reversing
            ds_e = 0.5 * ve0 * ve0 / max(-a, 1e-9)
            ve1 = 0.0
        else:
            ds_e = 0.5 * (ve0 + ve1) * dt_s
        a_prev = (ve1 - ve0) / dt_s
        s = s.clone()
        v = v.clone()
        s[0, -1] = s_old[0, -1] + ds_e
        v[0, -1] = ve1
        out_s.append(s[0])
        out_v.append(v[0])
        out_ok.append(valid[0])
    return (torch.stack(out_s).numpy(), torch.stack(out_v).numpy(), torch.stack(out_ok).numpy())


class DrawnAgents(NamedTuple):
    """The agents of a draw before the joint run (lists of A)."""

    paths: list[np.ndarray]
    s0: list[float]
    desired_speed_mps: list[float]
    initial_speed_mps: list[float]
    active: list[bool]


def ordinary_agents(
    config: ScenarioConfig,
    road_map: RoadMap,
    spawn: int,
    sizes: np.ndarray,
    rng: np.random.Generator,
) -> DrawnAgents:
    """The street's actors on free spawn points, each on its lanes (some change lanes)."""
    n_agents = sizes.shape[0]
    poses = place_actors(road_map, spawn, sizes, rng, min_gap_m=3.0, ego_clearance_m=9.0)
    plain = np.array([not ln.in_junction for ln in road_map.lanes])
    lane_ids = np.flatnonzero(plain)
    agent_paths, agent_s0, agent_v0, agent_v_init, active = [], [], [], [], []
    for i in range(n_agents):
        x, y, z, yaw = poses[i]
        if z < -50.0:
            agent_paths.append(np.array([[1e6 + 100.0 * i, 0.0], [1e6 + 100.0 * i + 1.0, 0.0]]))
            agent_s0.append(0.0)
            agent_v0.append(1.0)
            agent_v_init.append(0.0)
            active.append(False)
            continue
        lid, s_lane, _, _ = road_map.project_to_lanes(np.array([[x, y]]), lane_ids)
        lane, s_lane = int(lid[0]), float(s_lane[0])
        ln = road_map.lanes[lane]
        neighbours = [k for k in (ln.left_id, ln.right_id) if k >= 0]
        s_start = s_lane + float(rng.uniform(8.0, 40.0))
        s_len = float(rng.uniform(30.0, 45.0))
        if (
            neighbours
            and rng.random() < config.lane_change_prob
            and s_start + s_len < ln.length_m - 5.0
        ):
            target = neighbours[int(rng.integers(len(neighbours)))]
            path = lane_change_path(road_map, lane, target, s_start, s_len, rng, s_lane + 250.0)
        else:
            path = chain_polyline(road_map, lane_chain(road_map, lane, s_lane + 250.0, rng))
        agent_paths.append(path)
        agent_s0.append(s_lane)
        v_des = ln.speed_limit_mps * rng.uniform(*config.agent_speed_factor)
        agent_v0.append(v_des)
        agent_v_init.append(v_des * rng.uniform(*config.initial_speed_factor))
        active.append(True)
    return DrawnAgents(agent_paths, agent_s0, agent_v0, agent_v_init, active)


def contacts(
    paths: Paths,
    s: np.ndarray,  # [T + 1, N] arc lengths, the ego last
    valid: np.ndarray,  # [T + 1, N] bool
    horizon: int,
    clearance_m: float,
) -> np.ndarray:  # [horizon, N - 1] bool
    """Which agents the ego's box (grown by clearance_m on every side) touches at each of
    the first `horizon` steps.

    Contacts are looked for between the steps too (the simulator tests collisions at every
    sub-step): positions along the paths at `_SAFETY_SUBSTEPS` per step.
    """
    n_agents = s.shape[1] - 1
    s_h = torch.as_tensor(s[:horizon])
    frac = torch.arange(_SAFETY_SUBSTEPS, dtype=torch.float64) / _SAFETY_SUBSTEPS
    s_sub = s_h[:-1, None] + frac[None, :, None] * (s_h[1:] - s_h[:-1])[:, None]
    s_sub = torch.cat([s_sub.reshape(-1, s.shape[1]), s_h[-1:]])  # [(H - 1) S + 1, N]
    sub = path_boxes(paths, s_sub)
    ego_box = sub[:, -1].clone()
    ego_box[:, 2:4] += 2.0 * clearance_m
    ok_sub = torch.as_tensor(valid[:horizon, :-1])
    ok_sub = torch.cat(
        [(ok_sub[:-1] & ok_sub[1:]).repeat_interleave(_SAFETY_SUBSTEPS, 0), ok_sub[-1:]]
    )
    hits_sub = (boxes_overlap(ego_box[:, None], sub[:, :-1]) & ok_sub).numpy()
    hits = np.zeros((horizon, n_agents), dtype=bool)  # [horizon, A]: by step
    np.logical_or.at(hits, np.arange(hits_sub.shape[0]) // _SAFETY_SUBSTEPS, hits_sub)
    return hits


def settle(
    config: ScenarioConfig,
    raster: RasterMap,
    sizes: np.ndarray,
    agents: DrawnAgents,
    route: np.ndarray,
    route_s0: float,
    ego_v0: float,
    ego_init_v: float,
    total_steps: int,
    dt: float,
    protected: tuple[int, ...] = (),
) -> dict | None:
    """The joint IDM run, the safety pass (None if it would remove a protected agent), the
    expert log, its goal and the off-road check."""
    veh = config.vehicle
    n_agents = sizes.shape[0]
    agent_paths = agents.paths
    polylines = agent_paths + [route]
    all_sizes = np.concatenate([sizes, [[veh.length_m, veh.width_m, veh.height_m]]])
    offsets = np.concatenate([np.zeros(n_agents), [veh.box_offset_m]])
    v_des_all = np.array(agents.desired_speed_mps + [ego_v0])
    paths = make_paths(polylines, all_sizes, v_des_all, offsets)
    s0 = np.array(agents.s0 + [route_s0])
    v_init = np.array(agents.initial_speed_mps + [ego_init_v])
    active = np.array(agents.active + [True])
    removed: list[int] = []
    clear = config.expert_clearance_m
    route_len = float(paths.length_m[-1])
    while True:
        s, v, valid = simulate_joint(
            paths,
            s0,
            v_init,
            active,
            total_steps,
            config.idm,
            dt,
            config.expert_max_decel_mps2,
            config.expert_max_jerk_mps3,
        )
        reach = np.flatnonzero(s[:, -1] >= route_len - 15.0 - veh.box_offset_m)
        expert_steps = max(1, int(min(config.max_expert_steps, reach[0] if reach.size else 10**9)))
        horizon = expert_steps + config.time_limit_slack_steps + 1
        boxes = path_boxes(paths, torch.as_tensor(s)).numpy()  # [T + 1, N, 5]
        hits = contacts(paths, s, valid, horizon, clear)
        if not hits.any():
            break
        first = np.where(hits.any(0), hits.argmax(0), 10**9)  # earliest contact
        worst = int(first.argmin())
        if worst in protected:
            return None
        active[worst] = False
        removed.append(worst)
    # Expert log, goal, off-road check.
    e_s = s[:, -1]
    xy, yaw = path_pose(paths, torch.as_tensor(s).T[None])  # [1, N, T + 1, ...]
    xy, yaw = xy[0].transpose(0, 1).numpy(), yaw[0].T.numpy()  # [T + 1, N, 2], [T + 1, N]
    off = raster.off_road(torch.as_tensor(boxes[: expert_steps + 1, -1])).numpy()
    # Curves tighter than the steering allows (with a margin) count as leaving the road.
    kappa_max = 0.8 * math.tan(veh.max_steer_rad) / veh.wheelbase_m
    route_kappa = polyline_curvature(np.asarray(route))
    driven = np.arange(len(route)) <= e_s[min(expert_steps + 1, len(e_s) - 1)] + 5.0
    off = off.astype(bool)
    if (route_kappa[driven] > kappa_max).any():
        off = off | True
    pose = np.concatenate([boxes[:, :-1, :2], boxes[:, :-1, 4:5]], axis=-1)
    pose[~valid[:, :-1]] = (1e6, 0.0, 0.0)
    kappa0 = signed_curvature(np.asarray(route), route_s0)
    return {
        'agent_paths': agent_paths,
        'agent_v0': np.array(agents.desired_speed_mps),
        's': s,
        'v': v,
        'valid': valid,
        'pose': pose,
        'ego_log': np.concatenate([xy[:, -1], yaw[:, -1:], v[:, -1:]], axis=1),
        'steer0': float(
            np.clip(math.atan(veh.wheelbase_m * kappa0), -veh.max_steer_rad, veh.max_steer_rad)
        ),
        'ego_v0': ego_v0,
        'route': route,
        'goal_s': float(e_s[expert_steps]) - 0.5,
        'expert_steps': expert_steps,
        'removed': removed,
        'off_road_steps': int(off.sum()),
        'paths': paths,
        's0': s0,
        'v_init': v_init,
        'active': active,
    }


def signed_curvature(route: np.ndarray, s_m: float, window_m: float = 4.0) -> float:
    """Heading change per metre of a polyline over +-window / 2 around arc length s."""
    s = arc_length(route)
    d = np.diff(route, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    mid = 0.5 * (s[1:] + s[:-1])
    lo, hi = max(s_m - 0.5 * window_m, mid[0]), min(s_m + 0.5 * window_m, mid[-1])
    if hi <= lo:
        return 0.0
    return float((np.interp(hi, mid, yaw) - np.interp(lo, mid, yaw)) / (hi - lo))
