"""The base reward of the paper, term by term.

r_env = survival + progress + collision (dynamic, static) + off-road + comfort (acceleration,
jerk), every term already multiplied by its weight and signed (bonuses >= 0, penalties
<= 0), so `RewardTerms.total()` is their plain sum:

- survival: `survival_bonus` when the step ends with no collision and on the road;
- progress: `progress_per_m` x the metres gained along the expert route this step (negative
  when the ego goes back);
- collision_dynamic / collision_static: -`collision_penalty` when the ego box overlaps an
  agent / a static obstacle at the end of the step;
- off_road: -`off_road_penalty` when a footprint corner leaves the drivable area;
- comfort_accel: -`accel_penalty_per_mps2` x max(|a| - `comfortable_accel_mps2`, 0), with
  |a| the norm of the step's mean (longitudinal, lateral) acceleration;
- comfort_jerk: -`jerk_penalty_per_mps3` x max(|j| - `comfortable_jerk_mps3`, 0), with
  j = (a_t - a_{t-1}) / dt.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
from torch import Tensor

from gsdrive_msgs_py.core.checks import require_finite


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the base reward (see the module docstring); all >= 0."""

    survival_bonus: float = 1.0
    progress_per_m: float = 0.1
    collision_penalty: float = 5.0
    off_road_penalty: float = 5.0
    accel_penalty_per_mps2: float = 0.05
    comfortable_accel_mps2: float = 2.0
    jerk_penalty_per_mps3: float = 0.02
    comfortable_jerk_mps3: float = 4.0

    def __post_init__(self) -> None:
        require_finite(self, (f.name for f in fields(self)), positive=False)


class RewardTerms(NamedTuple):
    """Weighted reward terms, each [B] float64 (see the module docstring)."""

    survival: Tensor
    progress: Tensor
    collision_dynamic: Tensor
    collision_static: Tensor
    off_road: Tensor
    comfort_accel: Tensor
    comfort_jerk: Tensor

    def total(self) -> Tensor:  # [B]
        return (self.survival + self.progress + self.collision_dynamic + self.collision_static
                + self.off_road + self.comfort_accel + self.comfort_jerk)

    def masked(self, keep: Tensor) -> RewardTerms:
        """Terms with the elements where `keep` [B] is False set to 0."""
        return RewardTerms(*(torch.where(keep, t, 0.0) for t in self))


def base_reward(progress_m: Tensor,  # [B] metres gained along the route
                collided_dynamic: Tensor,  # [B] bool
                collided_static: Tensor,  # [B] bool
                off_road: Tensor,  # [B] bool
                accel_mps2: Tensor,  # [B, 2] (longitudinal, lateral) of this step
                prev_accel_mps2: Tensor,  # [B, 2] of the previous step
                dt_s: float, config: RewardConfig) -> tuple[RewardTerms, Tensor]:
    """The weighted terms and the jerk norm [B] [m/s^3] of one step."""
    dtype = progress_m.dtype
    safe = ~(collided_dynamic | collided_static | off_road)
    a = torch.linalg.vector_norm(accel_mps2, dim=-1)
    jerk = torch.linalg.vector_norm(accel_mps2 - prev_accel_mps2, dim=-1) / dt_s
    zero = torch.zeros_like(progress_m)
    terms = RewardTerms(
        survival=safe.to(dtype) * config.survival_bonus,
        progress=progress_m * config.progress_per_m,
        collision_dynamic=collided_dynamic.to(dtype) * -config.collision_penalty,
        collision_static=collided_static.to(dtype) * -config.collision_penalty,
        off_road=off_road.to(dtype) * -config.off_road_penalty,
        comfort_accel=-config.accel_penalty_per_mps2
        * torch.maximum(a - config.comfortable_accel_mps2, zero),
        comfort_jerk=-config.jerk_penalty_per_mps3
        * torch.maximum(jerk - config.comfortable_jerk_mps3, zero),
    )
    return terms, jerk
