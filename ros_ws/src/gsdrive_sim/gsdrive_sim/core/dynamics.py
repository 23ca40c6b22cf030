"""Ego vehicle dynamics: a kinematic bicycle with limits, and the waypoint controller.

The action of a step is the waypoint the ego should reach dt (0.5 s) later, in the ego
frame at the start of the step (rear-axle midpoint, x forward, y left). The controller
plans once per step:

- curvature: the circle through the ego that is tangent to its heading and passes through
  the waypoint, kappa = 2 y / (x^2 + y^2), i.e. a mean steering angle delta_m = atan(L kappa)
  over the step; since the steering ramps from its current angle delta_0 at the rate limit
  r, the commanded angle delta* is the one whose ramp-then-hold profile has that mean over
  dt (lag compensation, closed form: Delta - Delta |Delta| / (2 r dt) = delta_m - delta_0,
  saturating at |Delta| = r dt), clipped to the steering limit;
- distance: the signed arc length of that circle to the waypoint, s* = sign(x) d a / sin a
  with d = |waypoint|, a = atan2(y, |x|). The waypoint names the step's mean velocity
  v* = s* / dt, and the default `speed` controller reaches it by the end of the step:
  a* = (v* - v0) / dt, clipped to [-max_decel, max_accel]. That is first-order speed
  tracking (the waypoint-speed PID of TCP / TransFuser, with its gain set so the target is
  met in one step): at a steady speed the ego lands on the waypoint, and a waypoint off by
  e metres changes the speed by e / dt and the acceleration by e / dt^2 (0.4 m/s^2 for a
  5 cm anchor rounding). The `position` controller of the first release instead covers s*
  exactly with a* = 2 (s* - v0 dt) / dt^2; its end speed 2 s* / dt - v0 mirrors v0 around
  s* / dt, an undamped speed oscillation under any rounding of s* (a 1.34 m anchor spacing
  made it swing between the +3 / -8 m/s^2 limits). It stays available for fidelity runs.

It then integrates the bicycle over `substeps` sub-steps of dt / substeps: the speed ramps
at a* (clamped at the speed limits, and at 0 when the target is ahead so that braking never
turns into reversing), the steering ramps toward delta* at most at the steer-rate limit,
and each sub-step moves along the arc of its mean curvature (exact for constant curvature:
chord = arc * sinc(dpsi / 2) along the mid heading). The next step re-plans from the pose
reached, so tracking is closed-loop at the step rate. Everything is batched over a leading
dim and vectorised over the sub-steps (a fixed number of torch ops whatever `substeps`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from gsdrive_msgs_py.core.checks import require_finite

# The frame changes live in the contract's geometry (re-exported here for old callers).
from gsdrive_msgs_py.core.geometry_torch import ego_to_world, world_to_ego  # noqa: F401


@dataclass(frozen=True)
class VehicleParams:
    """Geometry and limits of the ego vehicle.

    Attributes:
        wheelbase_m: Rear to front axle [m].
        length_m, width_m, height_m: Box size [m].
        rear_overhang_m: Rear axle to the rear bumper [m] (places the box on the ego frame).
        max_steer_rad: Front-wheel steering limit [rad].
        max_steer_rate_rps: Steering rate limit [rad/s].
        max_accel_mps2: Throttle limit [m/s^2].
        max_decel_mps2: Braking limit (positive) [m/s^2].
        max_speed_mps: Forward speed limit [m/s].
        max_reverse_speed_mps: Reverse speed limit (positive) [m/s].
    """

    wheelbase_m: float = 2.8
    length_m: float = 4.7
    width_m: float = 1.9
    height_m: float = 1.6
    rear_overhang_m: float = 0.95
    max_steer_rad: float = 0.55
    max_steer_rate_rps: float = 0.9
    max_accel_mps2: float = 3.0
    max_decel_mps2: float = 8.0
    max_speed_mps: float = 22.0
    max_reverse_speed_mps: float = 3.0

    def __post_init__(self) -> None:
        require_finite(
            self,
            (
                'wheelbase_m',
                'length_m',
                'width_m',
                'height_m',
                'max_steer_rad',
                'max_steer_rate_rps',
                'max_accel_mps2',
                'max_decel_mps2',
                'max_speed_mps',
            ),
            positive=True,
        )
        if not 0 <= self.rear_overhang_m < self.length_m:
            raise ValueError(
                f'rear_overhang_m must be in [0, length_m), got {self.rear_overhang_m}'
            )
        if not self.max_steer_rad < 0.5 * math.pi:
            raise ValueError(f'max_steer_rad must be < pi/2, got {self.max_steer_rad}')
        if not (math.isfinite(self.max_reverse_speed_mps) and self.max_reverse_speed_mps >= 0):
            raise ValueError(
                f'max_reverse_speed_mps must be >= 0, got {self.max_reverse_speed_mps}'
            )

    @property
    def box_offset_m(self) -> float:
        """Rear axle to the centre of the box footprint, along x [m]."""
        return 0.5 * self.length_m - self.rear_overhang_m


@dataclass(frozen=True)
class DynamicsConfig:
    """Integration of one step.

    Attributes:
        dt_s: Step length [s] (the waypoint is this far ahead in time).
        substeps: Integration sub-steps per step (collisions and off-road are also tested
            at every sub-step, so none can tunnel through a step).
        controller: 'speed' (the waypoint is the step's mean velocity, reached by the end
            of the step) or 'position' (cover the waypoint's arc exactly: the release's
            dead-beat controller, kept for fidelity runs); see the module docstring.
    """

    dt_s: float = 0.5
    substeps: int = 10
    controller: str = 'speed'

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f'dt_s must be > 0, got {self.dt_s}')
        if not 1 <= self.substeps <= 1000:
            raise ValueError(f'substeps must be in 1..1000, got {self.substeps}')
        if self.controller not in ('speed', 'position'):
            raise ValueError(f"controller must be 'speed' or 'position', got {self.controller!r}")


class EgoKinematics(NamedTuple):
    """Ego motion state (world frame), each [B]."""

    x_m: Tensor
    y_m: Tensor
    yaw_rad: Tensor
    speed_mps: Tensor
    steer_rad: Tensor


class StepDynamics(NamedTuple):
    """Result of integrating one step.

    Attributes:
        state: The ego at the end of the step.
        yaw_rate_rps: [B] yaw rate at the end of the step.
        accel_mps2: [B, 2] mean (longitudinal, lateral) acceleration over the step.
        commanded_accel_mps2: [B] a* after clipping.
        target_steer_rad: [B] delta* after clipping.
        substep_xy_m: [B, S, 2] rear-axle positions at the end of each sub-step (the last
            is the state's).
        substep_yaw_rad: [B, S] headings at the end of each sub-step.
    """

    state: EgoKinematics
    yaw_rate_rps: Tensor
    accel_mps2: Tensor
    commanded_accel_mps2: Tensor
    target_steer_rad: Tensor
    substep_xy_m: Tensor
    substep_yaw_rad: Tensor


def plan_to_waypoint(
    waypoint_xy: Tensor,  # [B, 2] ego frame [m]
) -> tuple[Tensor, Tensor]:  # ([B] curvature [1/m], [B] arc [m])
    """Curvature and signed arc length of the circle from the ego to a waypoint."""
    x, y = waypoint_xy.unbind(1)
    d2 = x * x + y * y
    d = torch.sqrt(d2)
    kappa = torch.where(d2 > 1e-12, 2.0 * y / d2.clamp_min(1e-12), 0.0)
    a = torch.atan2(y, x.abs())
    sin_a = torch.sin(a)
    big = sin_a.abs() > 1e-9
    ratio = torch.where(big, a / torch.where(big, sin_a, 1.0), 1.0)
    # sign(x) * d is exact, so negating d where x < 0 is the same number.
    return kappa, torch.where(x < 0, -d, d) * ratio


@functools.lru_cache(maxsize=32)
def _substep_times(
    n: int, h: float, steer_rate: float, dtype: torch.dtype, device: torch.device
) -> tuple[Tensor, Tensor, Tensor]:
    """Sub-step times t [S + 1] and the steering ramp +-(rate x t) (shared, never mutated).

    Made outside inference mode, so a first call from a probe caches ordinary tensors.
    """
    with torch.inference_mode(False):
        t = torch.arange(n + 1, dtype=dtype, device=device) * h
        ramp = steer_rate * t
        return t, ramp, -ramp


def bicycle_step(
    ego: EgoKinematics,
    waypoint_xy: Tensor,  # [B, 2] ego frame [m]
    params: VehicleParams,
    config: DynamicsConfig,
) -> StepDynamics:
    """Track a waypoint for one step (see the module docstring)."""
    dt, n = config.dt_s, config.substeps
    h = dt / n
    L = params.wheelbase_m
    v0, d0 = ego.speed_mps, ego.steer_rad
    kappa, arc = plan_to_waypoint(waypoint_xy)
    steer_m = torch.atan(L * kappa).clamp(-params.max_steer_rad, params.max_steer_rad)
    rt = params.max_steer_rate_rps * dt
    want = steer_m - d0
    mag = want.abs()
    delta = torch.where(
        mag < 0.5 * rt, rt * (1.0 - torch.sqrt((1.0 - 2.0 * mag / rt).clamp_min(0.0))), rt
    )
    steer_t = (d0 + torch.sign(want) * delta).clamp(-params.max_steer_rad, params.max_steer_rad)
    if config.controller == 'speed':
        accel = (arc / dt - v0) / dt
    else:
        accel = 2.0 * (arc - v0 * dt) / (dt * dt)
    accel = accel.clamp(-params.max_decel_mps2, params.max_accel_mps2)
    # A compiled graph computes them in place (the cache is Python state it cannot trace).
    times = _substep_times.__wrapped__ if torch.compiler.is_compiling() else _substep_times
    t, ramp, neg_ramp = times(n, h, params.max_steer_rate_rps, v0.dtype, v0.device)  # [S + 1] each
    ahead = arc >= 0
    lo = torch.where(ahead & (v0 >= 0), 0.0, -params.max_reverse_speed_mps).to(v0)
    hi = torch.where(~ahead & (v0 <= 0), 0.0, params.max_speed_mps).to(v0)
    v = torch.minimum(
        torch.maximum(v0[:, None] + accel[:, None] * t, lo[:, None]), hi[:, None]
    )  # [B, S + 1]
    delta = d0[:, None] + torch.minimum(torch.maximum((steer_t - d0)[:, None], neg_ramp), ramp)
    v_mid = 0.5 * (v[:, 1:] + v[:, :-1])  # [B, S]
    dist = v_mid * h  # [B, S] signed arc per sub-step
    curv = torch.tan(0.5 * (delta[:, 1:] + delta[:, :-1])) / L  # [B, S]
    dpsi = dist * curv
    psi_end = ego.yaw_rad[:, None] + torch.cumsum(dpsi, dim=1)  # [B, S]
    psi_mid = psi_end - 0.5 * dpsi
    chord = dist * torch.sinc(dpsi / (2.0 * math.pi))
    xs = ego.x_m[:, None] + torch.cumsum(chord * torch.cos(psi_mid), dim=1)  # [B, S]
    ys = ego.y_m[:, None] + torch.cumsum(chord * torch.sin(psi_mid), dim=1)
    v_end, d_end = v[:, -1], delta[:, -1]
    yaw_rate = v_end * torch.tan(d_end) / L
    a_lat = (v_mid * v_mid * curv).mean(1)
    a_long = (v_end - v0) / dt
    return StepDynamics(
        EgoKinematics(xs[:, -1], ys[:, -1], psi_end[:, -1], v_end, d_end),
        yaw_rate,
        torch.stack([a_long, a_lat], dim=1),
        accel,
        steer_t,
        torch.stack([xs, ys], dim=-1),
        psi_end,
    )


def ego_box(
    xy: Tensor,  # [..., 2] rear axle [m]
    yaw: Tensor,  # [...]
    params: VehicleParams,
) -> Tensor:  # [..., 5] (cx, cy, length, width, yaw)
    """The ego's oriented footprint box from its rear-axle pose."""
    off = params.box_offset_m
    cx = xy[..., 0] + off * torch.cos(yaw)
    cy = xy[..., 1] + off * torch.sin(yaw)
    return torch.stack(
        [cx, cy, torch.full_like(cx, params.length_m), torch.full_like(cx, params.width_m), yaw],
        dim=-1,
    )
