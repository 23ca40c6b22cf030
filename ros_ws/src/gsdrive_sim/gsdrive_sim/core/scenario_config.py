"""How procedural scenarios are drawn (`ScenarioConfig`), and the seeds of each split.

Seeds split like the paper's 600/200 scenes: `SPLITS['train']` = [0, 600),
`SPLITS['test']` = [10000, 10200), plus `SPLITS['val']` = [20000, 20200), where every
setting (inference, reward weights, training knobs) is chosen; test is for final tables.
The hazard family (`gsdrive_sim.core.hazard`) has its own: `SPLITS['hazard_train']` =
[30000, 30600), `'hazard_val'` = [40000, 40200), `'hazard_test'` = [50000, 50200).
`gsdrive_sim.core.scenario` re-exports every name here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from gsdrive_sim.core.agents import IdmParams
from gsdrive_sim.core.dynamics import VehicleParams
from gsdrive_sim.core.hazard import HAZARD_SPLITS
from gsdrive_sim.core.procedural import StreetConfig

SPLITS: dict[str, tuple[int, int]] = {
    'train': (0, 600),
    'val': (20_000, 20_200),
    'test': (10_000, 10_200),
    **HAZARD_SPLITS,
}


def split_seeds(split: str) -> range:
    """The scenario seeds of a split ('train', 'val', 'test' or a hazard split)."""
    if split not in SPLITS:
        raise ValueError(f'unknown split {split!r}; choose one of {sorted(SPLITS)}')
    lo, hi = SPLITS[split]
    return range(lo, hi)


def split_of(seed: int) -> str | None:
    """The split a seed belongs to, or None."""
    for name, (lo, hi) in SPLITS.items():
        if lo <= seed < hi:
            return name
    return None


@dataclass(frozen=True)
class ScenarioConfig:
    """How scenarios are drawn.

    Attributes:
        street: Procedural street options (its `n_actors` vehicles become the agents; its
            `n_gaussians` only matters for `Scenario.build_scene`).
        max_expert_steps: Longest expert log [steps of TRAJECTORY_SPEC.dt_s].
        time_limit_slack_steps: Steps the ego gets beyond the expert's log.
        log_padding_steps: Extra logged steps past the time limit, so probes near the end
            still see agents move (covers probe horizons up to this).
        lane_change_prob: Probability that an agent with a neighbour lane changes lanes.
        reactive_agents: Agents follow IDM reacting to the ego instead of replaying the log
            (a `SimConfig` may override it).
        ego_speed_factor: Range of the expert's desired speed as a fraction of the limit.
        agent_speed_factor: Same for the agents.
        initial_speed_factor: Range of initial speeds as a fraction of the desired speed.
        expert_clearance_m: Clearance the expert keeps to every agent box [m].
        expert_max_decel_mps2: Hardest braking of the expert (positive) [m/s^2]; nuPlan's
            comfort bound is 4.05, the margin is for the anchor rounding of a policy.
        expert_max_jerk_mps3: Largest change of the expert's acceleration per second at the
            step rate [m/s^3] (nuPlan's bound: 4.13).
        route_attempts: Draws of ego spawn and route before giving up on staying on road.
        min_route_ahead_m: Route length wanted ahead of the ego [m].
        idm: IDM settings shared by the expert and the agents.
        vehicle: The ego vehicle.
    """

    street: StreetConfig = field(default_factory=lambda: StreetConfig(n_gaussians=50_000))
    max_expert_steps: int = 40
    time_limit_slack_steps: int = 10
    log_padding_steps: int = 16
    lane_change_prob: float = 0.35
    reactive_agents: bool = False
    ego_speed_factor: tuple[float, float] = (0.7, 0.95)
    agent_speed_factor: tuple[float, float] = (0.5, 0.95)
    initial_speed_factor: tuple[float, float] = (0.4, 0.9)
    expert_clearance_m: float = 0.35
    expert_max_decel_mps2: float = 3.0
    expert_max_jerk_mps3: float = 2.0
    route_attempts: int = 6
    min_route_ahead_m: float = 150.0
    idm: IdmParams = field(default_factory=IdmParams)
    vehicle: VehicleParams = field(default_factory=VehicleParams)

    def __post_init__(self) -> None:
        if not 1 <= self.max_expert_steps <= 10_000:
            raise ValueError(f'max_expert_steps must be in 1..10000, got {self.max_expert_steps}')
        if self.time_limit_slack_steps < 0 or self.log_padding_steps < 0:
            raise ValueError('time_limit_slack_steps and log_padding_steps must be >= 0')
        if not 0.0 <= self.lane_change_prob <= 1.0:
            raise ValueError(f'lane_change_prob must be in [0, 1], got {self.lane_change_prob}')
        for name in ('ego_speed_factor', 'agent_speed_factor', 'initial_speed_factor'):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi <= 1.5:
                raise ValueError(f'{name} must be 0 <= lo <= hi <= 1.5, got {(lo, hi)}')
        if not (self.expert_max_decel_mps2 > 0 and self.expert_max_jerk_mps3 > 0):
            raise ValueError('expert_max_decel_mps2 and expert_max_jerk_mps3 must be > 0')
        if self.expert_clearance_m < 0 or self.route_attempts < 1:
            raise ValueError('expert_clearance_m must be >= 0 and route_attempts >= 1')
