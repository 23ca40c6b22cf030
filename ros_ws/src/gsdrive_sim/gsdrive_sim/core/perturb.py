"""Perturbed starts and injected deviations: states an expert's own log never visits.

A policy trained only on the expert's log never sees a recovery (it drifts and has no
example of steering back). Two ways to show it one, both labelled by the privileged expert
(`gsdrive_sim.core.expert`), which plans from any state:

- a perturbed start (`perturb_start`): the ego moved off its logged start, sideways, turned,
  faster or slower, and ahead of or behind its schedule (`StartPerturbation`, drawn
  uniformly within `PerturbationRanges` by `draw_start_perturbations`);
- injected deviations during data collection (`DeviationSchedule`, DART / ChauffeurNet
  style): now and then, for a few steps, the executed waypoint is pushed sideways or its
  speed scaled; the states that follow are labelled with the expert's recovery.

`SimConfig`'s reset noise (`reset_lateral_noise_m`, `reset_yaw_noise_rad`,
`reset_speed_noise_mps`) is the Gaussian form of the first, drawn from the state's RNG at
every reset. Everything here is off unless asked for: evaluation starts on the log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from gsdrive_msgs_py.core.checks import require_finite
from gsdrive_sim.core.collision import box_features, sat_overlap
from gsdrive_sim.core.route import project_route_segment
from gsdrive_sim.core.sim import Simulator
from gsdrive_sim.core.state import SimState

_DTYPE = torch.float64


class StartPerturbation(NamedTuple):
    """How far each batch element starts from its logged start, each [B].

    Attributes:
        lateral_m: Sideways offset of the rear axle, left positive [m].
        yaw_rad: Heading offset [rad].
        speed_scale: Factor on the logged start speed (1: unchanged).
        time_shift_steps: int64; > 0 puts the ego where its log is that many steps later
            while the world is at step 0 (ahead of schedule); < 0 starts the world that many
            steps late (agents at that log step, the episode clock too) with the ego at its
            logged start (behind schedule).
    """

    lateral_m: Tensor
    yaw_rad: Tensor
    speed_scale: Tensor
    time_shift_steps: Tensor


@dataclass(frozen=True)
class PerturbationRanges:
    """Uniform ranges of `draw_start_perturbations` (the issue's test ranges by default).

    Attributes:
        lateral_m: Largest |lateral offset| [m].
        yaw_rad: Largest |heading offset| [rad].
        speed_scale: (low, high) factor on the start speed.
        time_shift_steps: Largest |time shift| [steps].
    """

    lateral_m: float = 2.0
    yaw_rad: float = 0.3
    speed_scale: tuple[float, float] = (0.5, 1.3)
    time_shift_steps: int = 3

    def __post_init__(self) -> None:
        require_finite(self, ('lateral_m', 'yaw_rad'), positive=False)
        lo, hi = self.speed_scale
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
            raise ValueError(f'speed_scale must be 0 <= low <= high, got {self.speed_scale}')
        if self.lateral_m < 0 or self.yaw_rad < 0 or self.time_shift_steps < 0:
            raise ValueError('lateral_m, yaw_rad and time_shift_steps must be >= 0')


def draw_start_perturbations(
    n: int,
    generator: np.random.Generator,
    ranges: PerturbationRanges = PerturbationRanges(),
    device: torch.device | str = 'cpu',
) -> StartPerturbation:
    """n perturbations drawn uniformly within `ranges` (the time shift an integer)."""
    if n < 1:
        raise ValueError(f'n must be >= 1, got {n}')
    u = generator.uniform(-1.0, 1.0, size=(n, 2))
    lo, hi = ranges.speed_scale
    speed = generator.uniform(lo, hi, size=n)
    k = ranges.time_shift_steps
    shift = generator.integers(-k, k + 1, size=n)

    def t(a: np.ndarray, dtype: torch.dtype = _DTYPE) -> Tensor:
        return torch.as_tensor(a, dtype=dtype, device=device)

    return StartPerturbation(
        t(ranges.lateral_m * u[:, 0]), t(ranges.yaw_rad * u[:, 1]), t(speed), t(shift, torch.int64)
    )


def perturb_start(
    sim: Simulator,
    state: SimState,
    p: StartPerturbation,
    clear_m: float = 0.3,
    headway_s: float = 1.0,
    tries: int = 4,
) -> SimState:
    """A fresh episode's state (step 0, as `reset_batch` returns it) with the ego moved.

    A start must be drivable: where the moved ego (its box grown by `clear_m` on every
    side, and ahead by the distance it covers in `headway_s`) would overlap an agent or a
    static obstacle or leave the drivable area, its lateral and heading offsets are
    halved, up to `tries` times, then dropped, and then its time shift too (a 2 m offset
    toward a parked-car row would otherwise start inside a parked car, a shift ahead of
    schedule inside the car in front). The speed scale is kept.

    Raises:
        ValueError: the state is not at step 0, or the perturbation's length differs.
    """
    b = state.batch_size
    if any(int(t.shape[0]) != b for t in p):
        raise ValueError(
            f'perturbation of {[int(t.shape[0]) for t in p]} elements for a batch of {b}'
        )
    if bool((state.step != 0).any()):
        raise ValueError('perturb_start needs fresh states (step 0)')
    dev = sim.device
    lat = p.lateral_m.to(dev, _DTYPE)
    dyaw = p.yaw_rad.to(dev, _DTYPE)
    shift = p.time_shift_steps.to(dev)
    for k in range(tries + 2):
        new = _moved(sim, state, shift, p.speed_scale, lat, dyaw)
        bad = _start_blocked(sim, new, clear_m, headway_s)
        if not bool(bad.any()):
            break
        if k < tries:
            scale = 0.0 if k == tries - 1 else 0.5
            lat = torch.where(bad, scale * lat, lat)
            dyaw = torch.where(bad, scale * dyaw, dyaw)
        else:
            shift = torch.where(bad, 0, shift)
    return new


def _start_blocked(
    sim: Simulator, state: SimState, clear_m: float, headway_s: float
) -> Tensor:  # [B] bool
    """The ego box of each element, grown by clear_m (and ahead by speed x headway_s),
    overlaps something or leaves the road (the sweep of `Simulator` at one pose)."""
    veh = sim.vehicle
    c, s = torch.cos(state.ego_yaw_rad), torch.sin(state.ego_yaw_rad)
    ahead = state.ego_speed_mps * headway_s  # [B]
    off = veh.box_offset_m + 0.5 * ahead
    cx = state.ego_xy_m[:, 0] + off * c
    cy = state.ego_xy_m[:, 1] + off * s
    hl = (0.5 * (veh.length_m + ahead) + clear_m)[:, None]  # [B, 1]
    hw = 0.5 * veh.width_m + clear_m
    e = (cx[:, None], cy[:, None], c[:, None], s[:, None])  # [B, 1] each
    pose = state.agent_pose
    half = 0.5 * sim.agent_sizes[:, :2]  # [A, 2]
    hit_a = (
        sat_overlap(
            *e,
            hl,
            hw,
            pose[..., 0],
            pose[..., 1],
            torch.cos(pose[..., 2]),
            torch.sin(pose[..., 2]),
            half[:, 0],
            half[:, 1],
        )
        & state.agent_valid
    )
    hit_o = sat_overlap(*e, hl, hw, *box_features(sim.obstacle_boxes).unbind(-1))
    lx = hl * torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=_DTYPE, device=sim.device)  # [B, 4]
    ly = torch.tensor([hw, hw, -hw, -hw], dtype=_DTYPE, device=sim.device)
    px = cx[:, None] + c[:, None] * lx - s[:, None] * ly  # [B, 4]
    py = cy[:, None] + s[:, None] * lx + c[:, None] * ly
    road = sim.raster.lookup_xy(px, py)
    return hit_a.any(1) | hit_o.any(1) | ~road.all(1)


def _moved(
    sim: Simulator, state: SimState, shift: Tensor, speed_scale: Tensor, lat: Tensor, dyaw: Tensor
) -> SimState:
    dev = sim.device
    ahead = shift.clamp_min(0).clamp(max=sim.log_last)
    late = (-shift).clamp_min(0).clamp(max=sim.time_limit_steps - 1)
    e = sim.ego_log[ahead]  # [B, 4] (x, y, yaw, speed)
    yaw0 = e[:, 2]
    xy = e[:, :2] + lat[:, None] * torch.stack([-torch.sin(yaw0), torch.cos(yaw0)], dim=1)
    yaw = yaw0 + dyaw
    speed = (e[:, 3] * speed_scale.to(dev, _DTYPE)).clamp_min(0.0)
    line, window = sim.world.route_line, sim.config.route_window_m
    route_s = project_route_segment(line, xy, sim.ego_route_s[ahead], window)[0]
    steer = torch.zeros_like(speed)
    return state.replace(
        step=late,
        ego_xy_m=xy,
        ego_yaw_rad=yaw,
        ego_speed_mps=speed,
        ego_steer_rad=steer,
        ego_yaw_rate_rps=torch.zeros_like(speed),
        ego_accel_mps2=torch.zeros_like(state.ego_accel_mps2),
        route_s_m=route_s,
        agent_pose=sim.log_pose[late].clone(),
        agent_speed_mps=sim.log_speed[late].clone(),
        agent_s_m=sim.log_s[late].clone(),
        agent_valid=sim.log_valid[late].clone(),
    )


@dataclass(frozen=True)
class DeviationSchedule:
    """Injected deviations during data collection (DART / ChauffeurNet style).

    At every step of an element that is not deviating, a deviation starts with probability
    `probability`; it lasts `min_steps`..`max_steps` steps, during which the executed
    waypoint is moved sideways by a fixed offset drawn uniformly in +-`lateral_m` and its
    length scaled by a factor drawn in `speed_scale`. The labels of those states (and of
    the ones after) are the expert's plan from where the car really is: its recovery.

    Attributes:
        probability: Chance per step that a deviation starts (0: none).
        min_steps, max_steps: Length range of a deviation [steps].
        lateral_m: Largest sideways offset of the waypoint [m].
        speed_scale: (low, high) factor on the waypoint's length.
    """

    probability: float = 0.0
    min_steps: int = 1
    max_steps: int = 3
    lateral_m: float = 0.6
    speed_scale: tuple[float, float] = (0.7, 1.2)

    def __post_init__(self) -> None:
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f'probability must be in [0, 1], got {self.probability}')
        if not 1 <= self.min_steps <= self.max_steps:
            raise ValueError(
                f'need 1 <= min_steps <= max_steps, got {self.min_steps}, {self.max_steps}'
            )
        require_finite(self, ('lateral_m',), positive=False)
        lo, hi = self.speed_scale
        if not (0.0 <= lo <= hi and math.isfinite(hi)):
            raise ValueError(f'speed_scale must be 0 <= low <= high, got {self.speed_scale}')


class Deviator:
    """Applies a `DeviationSchedule` to the waypoints of a batch, step after step.

    Args:
        schedule: When and how much to deviate.
        batch_size: Elements of the batch.
        generator: Its random draws (seeded by the caller).
    """

    def __init__(
        self, schedule: DeviationSchedule, batch_size: int, generator: np.random.Generator
    ) -> None:
        self.schedule = schedule
        self.rng = generator
        self.left = np.zeros(batch_size, dtype=np.int64)  # steps of the current deviation
        self.offset = np.zeros(batch_size)
        self.scale = np.ones(batch_size)

    def __call__(
        self,
        waypoint_xy: Tensor,  # [B, 2] ego frame [m]
    ) -> tuple[Tensor, np.ndarray]:  # [B, 2], [B] bool deviating this step
        """The executed waypoints, and which elements deviate this step."""
        sch, n = self.schedule, self.left.shape[0]
        if waypoint_xy.shape[0] != n:
            raise ValueError(f'waypoints of {waypoint_xy.shape[0]} elements for a deviator of {n}')
        start = (self.left == 0) & (self.rng.random(n) < sch.probability)
        k = int(start.sum())
        if k:
            self.left[start] = self.rng.integers(sch.min_steps, sch.max_steps + 1, size=k)
            self.offset[start] = self.rng.uniform(-sch.lateral_m, sch.lateral_m, size=k)
            self.scale[start] = self.rng.uniform(*sch.speed_scale, size=k)
        active = self.left > 0
        self.left[active] -= 1
        if not active.any():
            return waypoint_xy, active
        dev, dt = waypoint_xy.device, waypoint_xy.dtype
        scale = torch.as_tensor(np.where(active, self.scale, 1.0), dtype=dt, device=dev)
        off = torch.as_tensor(np.where(active, self.offset, 0.0), dtype=dt, device=dev)
        out = waypoint_xy * scale[:, None]
        out = torch.stack([out[:, 0], out[:, 1] + off], dim=1)
        return out, active
