"""The methods of the paper's comparison, each as what it changes in the GSDrive trainer.

    spec = method_spec('rad', Args(init=None, config='image_free'))
    policy_cfg = spec.policy_config(get_config('image_free'))
    train(spec.args, GSDrivePolicy(policy_cfg))   # in-process, or `backend_kind='ros'`

Issue 11 ("The comparison the paper makes") names the methods; each is GSDrive's trainer
(`training.rl.ppo`) with the fewest changes that make it that method, so the comparison
measures the one thing each changes:

- `gsdrive` (PPO + probing): the trainer's defaults, r_t = w_env r_env + w_probe max_K
  probe (eq. (16); K = 5, H = 6, the paper's ablation choice).
- `ppo` (PPO without probing, issue 11: "w_probe = 0"): `RLConfig.probe = False` (no
  candidates are drawn, no probe runs) and `ProbeRewardConfig.w_probe = 0` (the config
  says what the reward is). Everything else, the base reward included, is gsdrive's.
- `ppo_shuffled` (the control of issue 23, beside every PPO comparison): `ppo` with its
  normalised advantages permuted within each rollout (`RLConfig.shuffle_advantages`), so
  what it learns comes from everything but the credit of the advantages (the KL and
  entropy terms, the critic); PPO that learns from its advantages beats it.
- `rad` (a RAD-style baseline; NOTES.md "Other anchors": "its rewards are dynamic
  collision, static collision, position deviation and heading deviation, and any of these
  events ends the episode"): no probing (as `ppo`) and the sim's base reward reduced to
  those four events (`rad_reward_config`): each event costs `penalty` (NOTES gives no
  magnitudes: one unit each, RAD's form), every bonus and every dense term is zero
  (survival, progress, completion, lane deviation, heading, comfort). Position deviation
  is the sim's `deviated` event (|lateral offset from the expert route| >
  `max_deviation_m`) and heading deviation its `wrong_way` event (|heading error| >
  `wrong_way_rad`); the sim terminates the episode on both, and on both collisions, so
  "any event ends the episode" holds. What the sim cannot express (`RAD_GAPS`): off-road
  always terminates (here it is costed as a static collision, the same penalty), the two
  collisions share one weight and so do the two deviations (RAD's are equal anyway), and
  the deviation is measured from the expert *path*, not from the expert's pose at the same
  time, so a stopped ego never deviates: with only penalties, standing still earns 0, the
  most there is, and only the KL to the initial policy keeps it driving.
- `direct_head` (the paper's direct action head ablation): the policy's
  `LogitsConfig.action_head = 'direct'`: logits = MLP(pooled fused queries), no
  trajectory-constructed logits and no alpha_L mix (`GSDrivePolicy._heads`). Probing and
  the reward are gsdrive's (the flow head still draws the candidates). It needs an IL
  checkpoint trained with the direct head (a residual one's MLP was trained as a residual):
  `check_init` refuses the mismatch.
- The K / H sweeps (`sweep_point`): gsdrive with `num_candidates` / `horizon` changed
  (Tables III-IV: K in {1, 3, 5, 7, 10} at H = 6, H in {1, 3, 6, 10, 15} at K = 5).

`il` (the initial policy, no RL) and `expert` (the sim's rule-based expert) are evaluated,
not trained: they have no spec here (`training.compare`).

A changed base reward (RAD's) goes to both back ends' configs: `BackendConfig.reward` (the
in-process simulators) and `RosBackendConfig.reward` (the `reward.<field>` parameters of
the sim nodes the ROS back end starts), so every method runs on either back end.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, NamedTuple

from gsdrive_policy.core.config import PolicyConfig
from gsdrive_sim.core.reward import RewardConfig
from training.rl.ppo import Args

TRAINED_METHODS = ('ppo', 'ppo_shuffled', 'rad', 'gsdrive', 'direct_head')
ActionHead = Literal['residual', 'direct']

# What RAD's reward needs that the sim's RewardConfig cannot express (module docstring).
RAD_GAPS = (
    'off-road always terminates the episode (not a RAD event): costed as a static collision',
    'one weight for both collisions (collision_penalty) and one for both deviations '
    '(off_route_penalty): RAD weights them equally, so nothing is lost',
    'position deviation is the lateral offset from the expert path, not the distance to the '
    "expert's pose at the same time: a stopped ego never deviates",
    'route completion always terminates the episode (success, not a RAD event; its bonus is '
    'set to 0)',
)


class MethodSpec(NamedTuple):
    """One trained method: the trainer's settings and what the trainer cannot carry.

    Attributes:
        name: Method name (a results.json key).
        args: The trainer's `Args` (a changed sim reward in `backend.reward` and
            `ros.reward`).
        action_head: The policy's `LogitsConfig.action_head`.
    """

    name: str
    args: Args
    action_head: ActionHead = 'residual'

    def policy_config(self, cfg: PolicyConfig) -> PolicyConfig:
        """`cfg` with this method's action head."""
        if cfg.logits.action_head == self.action_head:
            return cfg
        return dataclasses.replace(
            cfg, logits=dataclasses.replace(cfg.logits, action_head=self.action_head)
        )

    @property
    def sim_reward(self) -> RewardConfig | None:
        """The sim's base reward when the method changes it (None: the default)."""
        reward = self.args.backend.reward
        return None if reward == RewardConfig() else reward


def rad_reward_config(
    penalty: float = 1.0, max_deviation_m: float | None = None, wrong_way_rad: float | None = None
) -> RewardConfig:
    """RAD's four event rewards as the sim's base reward (module docstring).

    Args:
        penalty: Cost of each event (dynamic / static collision, position / heading
            deviation; off-road counts as a static collision).
        max_deviation_m: Position deviation threshold [m] (None: the sim's, 5 m, also
            the evaluation's failure threshold).
        wrong_way_rad: Heading deviation threshold [rad] (None: the sim's, pi / 2).

    Returns:
        The RewardConfig: -penalty per event, every other term 0.
    """
    if not (math.isfinite(penalty) and penalty > 0):
        raise ValueError(f'penalty must be finite and > 0, got {penalty}')
    base = RewardConfig()
    return RewardConfig(
        survival_bonus=0.0,
        progress_per_m=0.0,
        completion_bonus=0.0,
        collision_penalty=penalty,
        off_road_penalty=penalty,
        off_route_penalty=penalty,
        max_deviation_m=base.max_deviation_m if max_deviation_m is None else max_deviation_m,
        wrong_way_rad=base.wrong_way_rad if wrong_way_rad is None else wrong_way_rad,
        deviation_penalty_per_m=0.0,
        heading_penalty_per_rad=0.0,
        accel_penalty_per_mps2=0.0,
        jerk_penalty_per_mps3=0.0,
    )


def _no_probe(args: Args) -> Args:
    return dataclasses.replace(
        args,
        rl=dataclasses.replace(args.rl, probe=False),
        reward=dataclasses.replace(args.reward, w_probe=0.0),
    )


def gsdrive(base: Args) -> MethodSpec:
    """PPO + multi-mode trajectory probing: `base` unchanged (the trainer's defaults)."""
    return MethodSpec('gsdrive', base)


def ppo(base: Args) -> MethodSpec:
    """PPO without probing: `rl.probe = False`, `reward.w_probe = 0` (issue 11)."""
    return MethodSpec('ppo', _no_probe(base))


def ppo_shuffled(base: Args) -> MethodSpec:
    """The control: `ppo` with its advantages permuted within each rollout."""
    args = _no_probe(base)
    return MethodSpec(
        'ppo_shuffled',
        dataclasses.replace(args, rl=dataclasses.replace(args.rl, shuffle_advantages=True)),
    )


def rad(base: Args, reward: RewardConfig | None = None) -> MethodSpec:
    """RAD-style: no probing, the base reward reduced to RAD's four events (NOTES.md).

    Args:
        base: The gsdrive settings.
        reward: The event reward (default: `rad_reward_config()`).
    """
    reward = rad_reward_config() if reward is None else reward
    args = _no_probe(base)
    return MethodSpec(
        'rad',
        dataclasses.replace(
            args,
            backend=dataclasses.replace(args.backend, reward=reward),
            ros=dataclasses.replace(args.ros, reward=reward),
        ),
    )


def direct_head(base: Args) -> MethodSpec:
    """The direct action head ablation: `base` with `logits.action_head = 'direct'`."""
    return MethodSpec('direct_head', base, action_head='direct')


METHODS = {
    'gsdrive': gsdrive,
    'ppo': ppo,
    'ppo_shuffled': ppo_shuffled,
    'rad': rad,
    'direct_head': direct_head,
}


def method_spec(name: str, base: Args) -> MethodSpec:
    """The spec of trained method `name` (one of `TRAINED_METHODS`) from gsdrive's `base`."""
    try:
        return METHODS[name](base)
    except KeyError:
        raise ValueError(
            f'unknown trained method {name!r}; choose from {list(TRAINED_METHODS)}'
        ) from None


def sweep_point(
    base: Args, num_candidates: int | None = None, horizon: int | None = None
) -> MethodSpec:
    """gsdrive with K and / or H changed (Tables III-IV); named `gsdrive` at `base`'s K, H.

    Args:
        base: The gsdrive settings.
        num_candidates: K (None: `base`'s).
        horizon: H (None: `base`'s).
    """
    rw = base.reward
    k = rw.num_candidates if num_candidates is None else num_candidates
    h = rw.horizon if horizon is None else horizon
    if (k, h) == (rw.num_candidates, rw.horizon):
        return gsdrive(base)
    args = dataclasses.replace(base, reward=dataclasses.replace(rw, num_candidates=k, horizon=h))
    return MethodSpec(f'gsdrive_K{k}_H{h}', args)


def check_init(spec: MethodSpec, init_action_head: str | None) -> None:
    """Refuse to start `spec` from a checkpoint trained with another action head.

    Args:
        spec: The method.
        init_action_head: The initial checkpoint's `logits.action_head` (None: a fresh
            policy, built with the method's head).
    """
    if init_action_head is not None and init_action_head != spec.action_head:
        raise ValueError(
            f'{spec.name} needs an initial policy with the {spec.action_head!r} '
            f'action head, the checkpoint has {init_action_head!r} (train one '
            f"with the IL CLI and logits.action_head='{spec.action_head}')"
        )
