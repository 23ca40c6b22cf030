"""The base reward of the paper, term by term, weighted so that driving pays.

r_env = survival + progress + completion + collision (dynamic, static) + off-road +
off-route + route deviation + heading + comfort (acceleration, jerk). Every term is already
multiplied by its weight and signed (bonuses >= 0, penalties <= 0), so
`RewardTerms.total()` is their plain sum. The paper's four (survival, progress along the
expert trajectory, collision, comfort) are kept; the rest are what they need to make the
task well posed (the terms RAD uses: position and heading deviation):

- survival: `survival_bonus` when the step ends safe (no collision, on the road, on the
  route);
- progress: `progress_per_m` x the metres gained along the expert route this step (negative
  when the ego goes back);
- completion: reaching the goal pays `completion_bonus` plus the survival bonus of every
  step left to the time limit, so finishing is always worth at least as much as dawdling
  to the time limit on the same road (a dawdler earns at most that survival, and less
  progress);
- collision_dynamic / collision_static: -`collision_penalty` when the ego box overlaps an
  agent / a static obstacle at any sub-step of the step;
- off_road: -`off_road_penalty` when a footprint corner leaves the drivable area at any
  sub-step;
- off_route: -`off_route_penalty` when the ego ends the step more than
  `max_deviation_m` from the route or facing more than `wrong_way_rad` away from it (the
  episode then ends: a failure, like a collision);
- deviation: -`deviation_penalty_per_m` x max(|lateral offset from the route| -
  `deviation_free_m`, 0): leaving the lane costs a little each step;
- heading: -`heading_penalty_per_rad` x max(|heading error to the route| -
  `heading_free_rad`, 0): facing the wrong way costs;
- comfort_accel: -`accel_penalty_per_mps2` x max(|a| - `comfortable_accel_mps2`, 0), with
  |a| the norm of the step's mean (longitudinal, lateral) acceleration;
- comfort_jerk: -`jerk_penalty_per_mps3` x max(|j| - `comfortable_jerk_mps3`, 0), with
  j = (a_t - a_{t-1}) / dt.

Why these weights (per 0.5 s step; see `bench/closed_loop.py` for the measured ratios on
the validation split): at a typical 10 m/s, progress pays 0.2 x 5 m = 1.0 per step and
survival 0.2, so a car that stands still earns a sixth of what a driving one earns per
step and nothing at the end (16 % of the expert's return over 50 validation scenes and
both agent modes); the first release's +1 survival against 0.1 per m made
standing still worth 87-97 % of the expert's return. Completion's 5 is five steps of
driving: finishing the route is the goal, and without a bonus ending the episode early
would forfeit survival. Failures cost 5 (collision, off-road, off-route) on top of the
progress and survival they forfeit. Lane deviation starts past 1 m (inside a 3.5 m lane)
and costs 0.1 per metre per step, a tenth of driving's pay, so a lane change is cheap but
driving in the wrong lane is not free; heading costs 0.5 per rad past 20 degrees (a car
driving the wrong way loses 1.4 per step, more than progress pays). Comfort terms are as
in the first release (a small push toward smooth driving, not a constraint).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
from torch import Tensor

from gsdrive_msgs_py.core.checks import require_finite


@dataclass(frozen=True)
class RewardConfig:
    """Weights and thresholds of the base reward (see the module docstring); all >= 0."""

    survival_bonus: float = 0.2
    progress_per_m: float = 0.2
    completion_bonus: float = 5.0
    collision_penalty: float = 5.0
    off_road_penalty: float = 5.0
    off_route_penalty: float = 5.0
    max_deviation_m: float = 5.0
    wrong_way_rad: float = 0.5 * math.pi
    deviation_penalty_per_m: float = 0.1
    deviation_free_m: float = 1.0
    heading_penalty_per_rad: float = 0.5
    heading_free_rad: float = 0.35
    accel_penalty_per_mps2: float = 0.05
    comfortable_accel_mps2: float = 2.0
    jerk_penalty_per_mps3: float = 0.02
    comfortable_jerk_mps3: float = 4.0

    def __post_init__(self) -> None:
        require_finite(self, (f.name for f in fields(self)), positive=False)
        if self.max_deviation_m <= 0 or self.wrong_way_rad <= 0:
            raise ValueError('max_deviation_m and wrong_way_rad must be > 0')


REWARD_PARAMETER_PREFIX = 'reward.'
"""The sim node's parameter of RewardConfig field f is `reward.<f>` (a double)."""


def reward_parameter_args(config: RewardConfig) -> list[str]:
    """`--ros-args` words that give a sim node `config` (every field, as a double).

    Args:
        config: The base reward.

    Returns:
        ['-p', 'reward.<field>:=<value>', ...] for every field, each value written with a
        decimal point so that ROS reads a double.
    """
    words = []
    for f in fields(config):
        text = repr(float(getattr(config, f.name)))
        mantissa, e, exponent = text.partition('e')
        if '.' not in mantissa:
            text = f'{mantissa}.0{e}{exponent}'
        words += ['-p', f'{REWARD_PARAMETER_PREFIX}{f.name}:={text}']
    return words


class RewardTerms(NamedTuple):
    """Weighted reward terms, each [B] float64 (see the module docstring)."""

    survival: Tensor
    progress: Tensor
    completion: Tensor
    collision_dynamic: Tensor
    collision_static: Tensor
    off_road: Tensor
    off_route: Tensor
    deviation: Tensor
    heading: Tensor
    comfort_accel: Tensor
    comfort_jerk: Tensor

    def total(self) -> Tensor:  # [B]
        out = self.survival
        for term in self[1:]:
            out = out + term
        return out

    def masked(self, keep: Tensor) -> RewardTerms:
        """Terms with the elements where `keep` [B] is False set to 0."""
        return RewardTerms(*(torch.where(keep, t, 0.0) for t in self))


class RouteEvents(NamedTuple):
    """Where the ego is relative to the route at the end of a step, each [B].

    Attributes:
        lateral_m: Signed lateral offset from the route (left positive) [m].
        heading_error_rad: Ego heading minus the route's, wrapped to [-pi, pi].
        route_complete: bool, the goal was reached.
        steps_left: float, steps from the new state to the time limit (>= 0).
    """

    lateral_m: Tensor
    heading_error_rad: Tensor
    route_complete: Tensor
    steps_left: Tensor


def off_route(route: RouteEvents, config: RewardConfig) -> tuple[Tensor, Tensor]:
    """(deviated, wrong_way) [B] bool: too far from the route, or facing away from it."""
    return (
        route.lateral_m.abs() > config.max_deviation_m,
        route.heading_error_rad.abs() > config.wrong_way_rad,
    )


def base_reward(
    progress_m: Tensor,  # [B] metres gained along the route
    collided_dynamic: Tensor,  # [B] bool
    collided_static: Tensor,  # [B] bool
    off_road: Tensor,  # [B] bool
    route: RouteEvents,
    accel_mps2: Tensor,  # [B, 2] (longitudinal, lateral) of this step
    prev_accel_mps2: Tensor,  # [B, 2] of the previous step
    dt_s: float,
    config: RewardConfig,
) -> tuple[RewardTerms, Tensor]:
    """The weighted terms and the jerk norm [B] [m/s^3] of one step."""
    dtype = progress_m.dtype
    deviated, wrong_way = off_route(route, config)
    gone = deviated | wrong_way
    safe = ~(collided_dynamic | collided_static | off_road | gone)
    a = torch.linalg.vector_norm(accel_mps2, dim=-1)
    jerk = torch.linalg.vector_norm(accel_mps2 - prev_accel_mps2, dim=-1) / dt_s
    zero = torch.zeros_like(progress_m)
    done_well = route.route_complete & safe
    terms = RewardTerms(
        survival=safe.to(dtype) * config.survival_bonus,
        progress=progress_m * config.progress_per_m,
        completion=done_well.to(dtype)
        * (config.completion_bonus + config.survival_bonus * route.steps_left),
        collision_dynamic=collided_dynamic.to(dtype) * -config.collision_penalty,
        collision_static=collided_static.to(dtype) * -config.collision_penalty,
        off_road=off_road.to(dtype) * -config.off_road_penalty,
        off_route=gone.to(dtype) * -config.off_route_penalty,
        deviation=-config.deviation_penalty_per_m
        * torch.maximum(route.lateral_m.abs() - config.deviation_free_m, zero),
        heading=-config.heading_penalty_per_rad
        * torch.maximum(route.heading_error_rad.abs() - config.heading_free_rad, zero),
        comfort_accel=-config.accel_penalty_per_mps2
        * torch.maximum(a - config.comfortable_accel_mps2, zero),
        comfort_jerk=-config.jerk_penalty_per_mps3
        * torch.maximum(jerk - config.comfortable_jerk_mps3, zero),
    )
    return terms, jerk
