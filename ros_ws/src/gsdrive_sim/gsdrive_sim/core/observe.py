"""Views of a state as the wire types the node publishes and the policy reads: ego state,
route (with road edges), detections, the render-free observation, route and road edges
ahead, and the rig's camera images. Every view reads a `World` and a `SimState` and changes
neither.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from gsdrive_msgs_py.core import STATIC_TRACK_ID_BASE, CameraRig, Detections, EgoState, Route
from gsdrive_msgs_py.core.geometry import wrap_angle
from gsdrive_msgs_py.core.geometry_torch import polyline_point, world_to_ego
from gsdrive_msgs_py.core.types import AGENT_CATEGORIES, canonical_category
from gsdrive_sim.core.render import RasterConfig, RenderOutput
from gsdrive_sim.core.render_rig import ego_pose, render_rig
from gsdrive_sim.core.route import route_point
from gsdrive_sim.core.scene import GaussianScene
from gsdrive_sim.core.state import SIM_EPOCH_NS, SimState
from gsdrive_sim.core.world import DTYPE, World


class SimObservation(NamedTuple):
    """The render-free part of an observation of one batch element (numpy).

    Attributes:
        detections: [D, 10] rows (x, y, z, length, width, height, yaw, vx, vy, track_id)
            in the ego frame (velocity world-fixed, expressed in ego axes), zero padded:
            the agents and static obstacles of `detections`, nearest first (track ids
            from STATIC_TRACK_ID_BASE up are static obstacles).
        detections_mask: [D] bool, True for a real row.
        ego: [2] (speed [m/s], yaw rate [rad/s]).
        route: [R, 2] route points ahead of the ego, ego frame [m].
        detection_categories: [D] int64 index of each row's category in the contract's
            AGENT_CATEGORIES (0 on padding rows).
        road_edges: [R, 2, 2] the drivable area's edge (left, right) beside each route
            point, ego frame [m] (`road_edges_ahead`).
    """

    detections: np.ndarray
    detections_mask: np.ndarray
    ego: np.ndarray
    route: np.ndarray
    detection_categories: np.ndarray
    road_edges: np.ndarray


class EgoFrameBoxes(NamedTuple):
    """The detected boxes of one batch element in the ego frame (`boxes_ego_frame`)."""

    center_m: np.ndarray  # [N, 3]
    size_m: np.ndarray  # [N, 3]
    yaw_rad: np.ndarray  # [N]
    velocity_xy_mps: np.ndarray  # [N, 2] world-fixed, in ego axes
    category: tuple[str, ...]  # N contract category names
    track_id: np.ndarray  # [N] int64


def stamp_ns(world: World, state: SimState, b: int = 0) -> int:
    """Sim time of element b: SIM_EPOCH_NS + step * dt [ns]."""
    return SIM_EPOCH_NS + int(state.step[b]) * int(round(world.dt_s * 1e9))


def ego_state(world: World, state: SimState, b: int = 0) -> EgoState:
    """The ego of element b (world frame)."""
    x, y = state.ego_xy_m[b].tolist()
    return EgoState(
        stamp_ns(world, state, b),
        x,
        y,
        float(state.ego_yaw_rad[b]),
        float(state.ego_speed_mps[b]),
        float(state.ego_yaw_rate_rps[b]),
    )


def route(world: World, state: SimState, b: int = 0) -> Route:
    """The scenario's route (world frame) with its road edges (`World.route_edges_xy`)."""
    left, right = world.route_edges_xy
    return Route(
        stamp_ns(world, state, b), world.scenario.route_xy, left_edge_xy=left, right_edge_xy=right
    )


def _agents_ego_frame(world: World, state: SimState, b: int) -> tuple[np.ndarray, ...]:
    pose = state.agent_pose[b : b + 1]  # [1, A, 3]
    rel = (
        world_to_ego(pose[..., :2], state.ego_xy_m[b : b + 1], state.ego_yaw_rad[b : b + 1])[0]
        .cpu()
        .numpy()
    )  # [A, 2]
    yaw_w = pose[0, :, 2].cpu().numpy()
    yaw = wrap_angle(yaw_w - float(state.ego_yaw_rad[b]))
    v = state.agent_speed_mps[b].cpu().numpy()
    vel = np.stack([v * np.cos(yaw), v * np.sin(yaw)], axis=1)
    ok = state.agent_valid[b].cpu().numpy() & (
        np.linalg.norm(rel, axis=1) <= world.config.detection_range_m
    )
    return rel, yaw, vel, ok


def boxes_ego_frame(world: World, state: SimState, b: int) -> EgoFrameBoxes:
    """Every detected box of element b: the valid agents within range (track id = agent
    index + 1), then the static obstacles within range (track id = STATIC_TRACK_ID_BASE +
    obstacle index, velocity 0), in the ego frame."""
    rel, yaw, vel, ok = _agents_ego_frame(world, state, b)
    idx = np.flatnonzero(ok)
    scen = world.scenario
    sizes = scen.agent_sizes
    obs = scen.road_map.obstacles  # [O, 7]
    o_rel = world_to_ego(
        torch.tensor(obs[None, :, :2], dtype=DTYPE, device=world.device),
        state.ego_xy_m[b : b + 1],
        state.ego_yaw_rad[b : b + 1],
    )[0]
    o_rel = o_rel.cpu().numpy().reshape(-1, 2)  # [O, 2]
    o_idx = np.flatnonzero(np.linalg.norm(o_rel, axis=1) <= world.config.detection_range_m)
    o_yaw = obs[o_idx, 6] - float(state.ego_yaw_rad[b])
    cats, o_cats = scen.agent_categories, scen.road_map.obstacle_categories
    return EgoFrameBoxes(
        center_m=np.concatenate(
            [
                np.concatenate([rel[idx], 0.5 * sizes[idx, 2:3]], axis=1),
                np.concatenate([o_rel[o_idx], obs[o_idx, 2:3] + 0.5 * obs[o_idx, 5:6]], axis=1),
            ]
        ).reshape(-1, 3),
        size_m=np.concatenate([sizes[idx], obs[o_idx, 3:6]]).reshape(-1, 3),
        yaw_rad=np.concatenate([yaw[idx], wrap_angle(o_yaw)]),
        velocity_xy_mps=np.concatenate([vel[idx], np.zeros((len(o_idx), 2))]),
        category=tuple(canonical_category(cats[i]) for i in idx)
        + tuple(canonical_category(o_cats[i]) for i in o_idx),
        track_id=np.concatenate([idx + 1, STATIC_TRACK_ID_BASE + o_idx]).astype(np.int64),
    )


def detections(world: World, state: SimState, b: int = 0) -> Detections:
    """Valid agents and static obstacles (parked cars, cones, barriers, ...) within
    `detection_range_m`, in the ego frame, named as nuScenes labels them (the contract's
    `canonical_category`: a parked car is a 'car' with velocity 0, a bin 'other').
    Track ids: agent index + 1, and STATIC_TRACK_ID_BASE + obstacle index."""
    boxes = boxes_ego_frame(world, state, b)
    n = len(boxes.category)
    return Detections(
        stamp_ns(world, state, b),
        center_m=boxes.center_m,
        size_m=boxes.size_m,
        yaw_rad=boxes.yaw_rad,
        velocity_mps=np.concatenate([boxes.velocity_xy_mps, np.zeros((n, 1))], axis=1),
        category=boxes.category,
        track_id=boxes.track_id.astype(np.uint32),
        score=np.ones(n, dtype=np.float32),
    )


def _route_ahead_s(world: World, state: SimState) -> Tensor:  # [B, R] route arc length [m]
    cfg = world.config
    return state.route_s_m[:, None] + cfg.route_spacing_m * torch.arange(
        1, cfg.route_points + 1, dtype=DTYPE, device=world.device
    )


def route_ahead(world: World, state: SimState) -> Tensor:  # [B, R, 2] ego frame [m]
    """Route points ahead of the ego (spacing and count from the config)."""
    return world_to_ego(
        route_point(world.route_line, _route_ahead_s(world, state)),
        state.ego_xy_m,
        state.ego_yaw_rad,
    )


def road_edges_ahead(world: World, state: SimState) -> Tensor:  # [B, R, 2, 2] ego [m]
    """The road edges (left, right) beside each `route_ahead` point: the edge points of
    `World.route_edges_xy` interpolated at the same arc lengths, in the ego frame."""
    s = _route_ahead_s(world, state)  # [B, R]
    edges = polyline_point(s, world.route_line.s, world.route_edges)  # [B, R, 2, 2]
    b, r = s.shape
    ego = world_to_ego(edges.reshape(b, 2 * r, 2), state.ego_xy_m, state.ego_yaw_rad)
    return ego.reshape(b, r, 2, 2)


def observation(world: World, state: SimState, b: int = 0) -> SimObservation:
    """The render-free observation of element b (see `SimObservation`)."""
    boxes = boxes_ego_frame(world, state, b)
    d = world.config.max_detections
    order = np.argsort(np.linalg.norm(boxes.center_m[:, :2], axis=1), kind='stable')[:d]
    rows = np.zeros((d, 10), dtype=np.float32)
    n = len(order)
    rows[:n, 0:3] = boxes.center_m[order]
    rows[:n, 3:6] = boxes.size_m[order]
    rows[:n, 6] = boxes.yaw_rad[order]
    rows[:n, 7:9] = boxes.velocity_xy_mps[order]
    rows[:n, 9] = boxes.track_id[order]
    mask = np.zeros(d, dtype=bool)
    mask[:n] = True
    cats = np.zeros(d, dtype=np.int64)
    cats[:n] = [AGENT_CATEGORIES.index(boxes.category[i]) for i in order]
    ego = np.array(
        [float(state.ego_speed_mps[b]), float(state.ego_yaw_rate_rps[b])], dtype=np.float32
    )
    one = state.select(b)
    ahead = route_ahead(world, one)[0].cpu().numpy().astype(np.float32)
    edges = road_edges_ahead(world, one)[0].cpu().numpy().astype(np.float32)
    return SimObservation(rows, mask, ego, ahead, cats, edges)


def check_scene(world: World, scene: GaussianScene) -> None:
    """Raise ValueError unless the scene's actors match the scenario's agents (the same
    count and box sizes)."""
    sizes = scene.actor_sizes().numpy()
    want = world.scenario.agent_sizes
    if sizes.shape != want.shape or not np.allclose(sizes, want):
        raise ValueError(
            f'scene actors {sizes.tolist()} do not match the scenario agents {want.tolist()}'
        )


def render(
    world: World,
    scene: GaussianScene,
    state: SimState,
    rig: CameraRig,
    b: int = 0,
    backend: str = 'auto',
    config: RasterConfig | None = None,
) -> RenderOutput:
    """The rig's cameras from the ego of element b (hidden agents are not drawn)."""
    if not 0 <= b < state.batch_size:
        raise ValueError(f'batch index {b} outside batch of {state.batch_size}')
    pose = state.agent_pose[b]
    poses = torch.stack(
        [pose[:, 0], pose[:, 1], torch.zeros_like(pose[:, 0]), pose[:, 2]], dim=1
    )  # [A, 4]
    T = ego_pose(
        float(state.ego_xy_m[b, 0]), float(state.ego_xy_m[b, 1]), float(state.ego_yaw_rad[b])
    )
    return render_rig(
        scene,
        poses if scene.num_actors else None,
        T,
        rig,
        config,
        backend,
        world.device,
        state.agent_valid[b].clone(),
    )
