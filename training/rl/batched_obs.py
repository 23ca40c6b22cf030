"""Policy observations of a batch of simulator states, built as tensors (no wire types).

    inputs = SceneInputs(sim, policy_config)       # once per simulator (scenario)
    obs = inputs.observation(state)                # Observation [B] of SimState [B]

The tensor twin of what `training.closed_loop.policy_driver` and `InProcessBackend` do per
env: `observation_from_core(images, rig, sim.ego_state(s), sim.route(s), sim.detections(s),
cfg)`. The same Observation to float tolerance (tests/training/test_batched_acting.py),
with two differences in form only:

- detections are padded to `FusionConfig.max_agents` rows for every state (padding rows
  zero and masked), where `observation_from_core` gives each observation its own N and
  `Observation.collate` pads to the batch's largest; the network ignores masked rows;
- everything is computed in float64 torch from the state's tensors and cast to float32 at
  the end, where the per-env path goes through Python floats and numpy; the two agree to
  float32 rounding. Nearest-first order ties (two boxes at the same distance to 1e-16 m)
  may come out in another order.

Per state b, the pieces of the per-env path and their twins here:
- ego: (speed, yaw rate);
- detections: the valid agents within `SimConfig.detection_range_m` (category from the
  scenario), then, for configs with `use_static_detections`, the static obstacles within
  range; rows `agents.detection_rows` (score 1, velocity 0 for obstacles), nearest first
  (a stable sort on the xy distance), the first `max_agents`;
- route: the route polyline in the ego frame resampled from the foot of the ego on its
  nearest segment (`observation.route_in_ego_frame`), road edges interpolated at the same
  arc lengths (`road_edges_in_ego_frame`).
Images stay per env (one render per env); `camera_tensors` turns the renders into the
Observation's image fields as `observation_from_core` does.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from gsdrive_msgs_py.core import CameraRig
from gsdrive_msgs_py.core.types import canonical_category
from gsdrive_policy.core.agents import DETECTION_DIM, category_index
from gsdrive_policy.core.config import PolicyConfig
from gsdrive_policy.core.observation import Observation
from gsdrive_sim.core.dynamics import world_to_ego
from gsdrive_sim.core.sim import Simulator
from gsdrive_sim.core.state import SimState

_F64 = torch.float64


def _one_hot(names: tuple[str, ...] | list[str], device: torch.device) -> Tensor:  # [N, C]
    idx = torch.tensor(
        [category_index(canonical_category(n)) for n in names], dtype=torch.long, device=device
    )
    return F.one_hot(idx, DETECTION_DIM - 11).to(_F64).reshape(len(names), DETECTION_DIM - 11)


def _interp(
    s: Tensor,  # [B, P] arc lengths [m]
    cum: Tensor,  # [R] arc length of each vertex [m]
    pts: Tensor,  # [R, ...] values at the vertices
) -> Tensor:  # [B, P, ...] (np.interp on each trailing coordinate)
    k = (torch.searchsorted(cum, s.contiguous(), right=True) - 1).clamp(0, cum.shape[0] - 2)
    span = (cum[k + 1] - cum[k]).clamp_min(1e-12)
    u = ((s - cum[k]) / span).clamp(0.0, 1.0)
    u = u.reshape(u.shape + (1,) * (pts.ndim - 1))
    return pts[k] + u * (pts[k + 1] - pts[k])


class SceneInputs:
    """The per-scenario tensors of the observation builder (made once per simulator).

    Args:
        sim: The scenario's simulator.
        config: The policy config the observations are for.
    """

    def __init__(self, sim: Simulator, config: PolicyConfig) -> None:
        self.sim = sim
        self.config = config
        dev = sim.device
        scen = sim.scenario
        self.range_m = float(sim.config.detection_range_m)
        sizes = torch.as_tensor(
            np.asarray(scen.agent_sizes, dtype=np.float64), device=dev
        ).reshape(-1, 3)  # [A, 3]
        self.agent_size = sizes
        self.agent_cat = _one_hot(list(scen.agent_categories), dev)  # [A, C]
        obs = np.array(scen.road_map.obstacles, dtype=np.float64).reshape(-1, 7)  # [O, 7]
        use_static = config.fusion.use_static_detections and obs.shape[0] > 0
        self.use_static = use_static
        if use_static:
            o = torch.as_tensor(obs, device=dev)
            self.obstacle_xy = o[:, :2]  # [O, 2] world
            self.obstacle_z = o[:, 2] + 0.5 * o[:, 5]  # [O]
            self.obstacle_size = o[:, 3:6]  # [O, 3]
            self.obstacle_yaw = o[:, 6]  # [O] world
            self.obstacle_cat = _one_hot(list(scen.road_map.obstacle_categories), dev)
        route = np.asarray(scen.route_xy, dtype=np.float64)  # [R, 2]
        self.route_xy = torch.as_tensor(route, device=dev)
        seg = np.diff(route, axis=0)
        self.route_a = self.route_xy[:-1]  # [R - 1, 2]
        self.route_d = torch.as_tensor(seg, device=dev)  # [R - 1, 2]
        seg_len = np.linalg.norm(seg, axis=1)
        self.route_len = torch.as_tensor(seg_len, device=dev)
        self.route_len2 = torch.as_tensor(np.maximum(seg_len**2, 1e-12), device=dev)
        self.route_cum = torch.as_tensor(
            np.concatenate([[0.0], np.cumsum(seg_len)]), device=dev
        )  # [R]
        self.edges = None
        if config.fusion.use_road_edges:
            left, right = sim.route_edges_xy
            self.edges = torch.as_tensor(
                np.stack([left, right], axis=1), dtype=_F64, device=dev
            )  # [R, 2, 2] (left, right) x (x, y)
        f = config.fusion
        self.offsets = f.route_spacing_m * torch.arange(
            f.route_points, dtype=_F64, device=dev
        )  # [P]

    def _detections(self, state: SimState) -> tuple[Tensor, Tensor]:  # [B, N, D], [B, N]
        b = state.batch_size
        dev = state.device
        ego_xy, ego_yaw = state.ego_xy_m.to(_F64), state.ego_yaw_rad.to(_F64)
        pose = state.agent_pose.to(_F64)  # [B, A, 3]
        rel = world_to_ego(pose[..., :2], ego_xy, ego_yaw)  # [B, A, 2]
        dist = rel.norm(dim=-1)  # [B, A]
        yaw = pose[..., 2] - ego_yaw[:, None]
        v = state.agent_speed_mps.to(_F64)
        a = rel.shape[1]
        rows = torch.zeros(b, a, DETECTION_DIM, dtype=_F64, device=dev)
        rows[..., 0:2] = rel
        rows[..., 2] = 0.5 * self.agent_size[:, 2]
        rows[..., 3:6] = self.agent_size
        rows[..., 6] = torch.cos(yaw)
        rows[..., 7] = torch.sin(yaw)
        rows[..., 8] = v * torch.cos(yaw)
        rows[..., 9] = v * torch.sin(yaw)
        rows[..., 10] = 1.0
        rows[..., 11:] = self.agent_cat
        valid = state.agent_valid & (dist <= self.range_m)
        if self.use_static:
            o_rel = world_to_ego(self.obstacle_xy.expand(b, -1, -1), ego_xy, ego_yaw)
            o_dist = o_rel.norm(dim=-1)  # [B, O]
            o_yaw = self.obstacle_yaw[None] - ego_yaw[:, None]
            o = torch.zeros(b, o_rel.shape[1], DETECTION_DIM, dtype=_F64, device=dev)
            o[..., 0:2] = o_rel
            o[..., 2] = self.obstacle_z
            o[..., 3:6] = self.obstacle_size
            o[..., 6] = torch.cos(o_yaw)
            o[..., 7] = torch.sin(o_yaw)
            o[..., 10] = 1.0
            o[..., 11:] = self.obstacle_cat
            rows = torch.cat([rows, o], dim=1)
            dist = torch.cat([dist, o_dist], dim=1)
            valid = torch.cat([valid, o_dist <= self.range_m], dim=1)
        n = self.config.fusion.max_agents
        key = torch.where(valid, dist, torch.full_like(dist, float('inf')))
        order = key.argsort(dim=1, stable=True)[:, :n]  # [B, <= n]
        rows = rows.gather(1, order[..., None].expand(-1, -1, DETECTION_DIM))
        mask = valid.gather(1, order)
        rows = rows * mask[..., None]
        pad = n - rows.shape[1]
        if pad > 0:
            rows = F.pad(rows, (0, 0, 0, pad))
            mask = F.pad(mask, (0, pad), value=False)
        return rows.float(), mask

    def _route(self, state: SimState) -> tuple[Tensor, Tensor | None]:  # [B, P, 2], edges
        ego_xy, ego_yaw = state.ego_xy_m.to(_F64), state.ego_yaw_rad.to(_F64)
        # The foot of the ego on every segment, the nearest one's arc length.
        rel = ego_xy[:, None] - self.route_a[None]  # [B, R - 1, 2]
        u = ((rel * self.route_d).sum(-1) / self.route_len2).clamp(0.0, 1.0)  # [B, R - 1]
        foot = self.route_a[None] + u[..., None] * self.route_d
        k = (foot - ego_xy[:, None]).norm(dim=-1).argmin(dim=1)  # [B]
        s0 = self.route_cum[k] + u.gather(1, k[:, None])[:, 0] * self.route_len[k]
        s = torch.minimum(s0[:, None] + self.offsets, self.route_cum[-1])  # [B, P]
        route = world_to_ego(_interp(s, self.route_cum, self.route_xy), ego_xy, ego_yaw)
        edges = None
        if self.edges is not None:
            world = _interp(s, self.route_cum, self.edges)  # [B, P, 2, 2]
            b, p = s.shape
            edges = world_to_ego(world.reshape(b, 2 * p, 2), ego_xy, ego_yaw)
            edges = edges.reshape(b, p, 2, 2).float()
        return route.float(), edges

    def observation(
        self, state: SimState, cameras: tuple[Tensor, Tensor, Tensor] | None = None
    ) -> Observation:
        """The policy's Observation of every element of `state` ([B]).

        Args:
            state: B states of this simulator.
            cameras: (images [B, C, 3, H, W], K [B, C, 3, 3], T_ego_camera [B, C, 4, 4])
                for an image config (`camera_tensors`), else None.
        """
        if self.config.use_images and cameras is None:
            raise ValueError(f'config {self.config.name!r} needs the cameras')
        det, mask = self._detections(state)
        route, edges = self._route(state)
        ego = torch.stack([state.ego_speed_mps, state.ego_yaw_rate_rps], dim=1).float()
        im, K, T = (None, None, None) if cameras is None else cameras
        return Observation(im, K, T, det, mask, ego, route, edges)


def camera_tensors(
    frames: list[np.ndarray],  # B arrays [C, H, W, 3] uint8
    rig: CameraRig,
    config: PolicyConfig,
    device: torch.device | str = 'cpu',
) -> tuple[Tensor, Tensor, Tensor]:
    """The image fields of B observations from B rig renders (`Simulator.render_rgb8`).

    Returns:
        images [B, C, 3, H, W] in [0, 1] at the config's size (resized, bilinear and
        antialiased, only where the render differs), K [B, C, 3, 3] and T_ego_camera
        [B, C, 4, 4] of the rig scaled to it.
    """
    size = (config.image_height, config.image_width)
    x = torch.from_numpy(np.ascontiguousarray(np.stack(frames)))  # [B, C, H, W, 3]
    x = x.to(device=device).permute(0, 1, 4, 2, 3).float() / 255.0  # [B, C, 3, H, W]
    if tuple(x.shape[-2:]) != size:
        b, c = x.shape[:2]
        x = (
            F.interpolate(
                x.flatten(0, 1), size=size, mode='bilinear', antialias=True, align_corners=False
            )
            .clamp(0.0, 1.0)
            .view(b, c, 3, *size)
        )
    scaled = rig.scaled(config.image_width, config.image_height)
    b = x.shape[0]
    K = torch.tensor(scaled.K, dtype=torch.float32, device=device).expand(b, -1, -1, -1)
    T = torch.tensor(scaled.T_ego_camera, dtype=torch.float32, device=device).expand(b, -1, -1, -1)
    return x, K.contiguous(), T.contiguous()
