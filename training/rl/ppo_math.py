"""The pure maths of GSDrive's RL stage: GAE, the PPO losses, the adaptive KL regulariser and
the probing reward. Torch only: no simulator, no policy.

Equation numbers are those of `paper/gsdrive_paper.tex` in source order (section "RL with
Multi-mode Trajectory Probing"): (16) r_t, (17) r_probe, (18) the ratio eta_t, (19)
L_policy, (20) L_value, (21) S_entropy, (22) the KL approximation, (23) the EMA, (24)
delta_KL, (25) kappa_adaptive, (26) Delta_KL, (27) L_KL, (28) L_RL.

    adv, ret = gae(rewards, values, next_values, terminated, truncated, 0.99, 0.95)  # [T, N]
    logp = pair_log_prob(logits_x, logits_y, action_x, action_y)          # [B]
    loss_pi, stats = ppo_policy_loss(logp, logp_old, adv_mb, clip=0.15)
    loss_v = value_loss(v, v_old, ret_mb, clip=cfg.value_clip)
    ent = pair_entropy(logits_x, logits_y).mean()
    d_ref = kl_to_reference(logits_x, logits_y, ref_x, ref_y, action_x, action_y)
    term = kl.penalty(d_ref)                                 # KLTerm: loss with the graph
    loss = loss_pi + c1 * loss_v - c2 * ent + c3 * term.loss  # eq. (28)
    ...backward, step...; kl.update(d_ref)                   # commit the EMA
    if kl.should_stop(stats.approx_kl): break                # old -> new KL, see below

The choices, and where they leave the paper:

- Action. The action is a pair of categoricals (x anchor, y anchor), sampled independently,
  so log pi(a) = log pi_x(a_x) + log pi_y(a_y): the caller sums the two (`pair_log_prob`)
  before `ppo_policy_loss`, and the pair's entropy is the sum of the two (`pair_entropy`).
  Eq. (21) takes the entropy of pi_theta_old, which has no gradient; the entropy here is
  that of the current pi_theta (what the bonus needs to act).
- GAE (`gae`). Terminated (collision, off-road, route complete) and truncated (the time
  limit) are kept apart: a termination's next value is 0, a truncation bootstraps from the
  value of the episode's real last observation, and both cut the recursion. The caller
  passes that value per step (`next_values[t] = V(s_{t+1})` with s_{t+1} the true next
  observation, also where the env then auto-reset), so nothing depends on what the next row
  holds. Returns are advantages + values (eq. (20)'s Re_t).
- Value loss. Eq. (20) is the plain squared error; here it is halved (so its gradient is
  V - Re; c1 absorbs it) and optionally clipped around the rollout's values (max of the
  clipped and unclipped errors, as in PPO2 / CleanRL).
- KL estimator. Eq. (22) is the k3 estimator rho - 1 - log rho on the rollout's actions,
  rho = pi_theta(a)/pi_theta_old(a): with the sampler pi_theta_old in the denominator it is
  unbiased for D_KL(pi_theta_old || pi_theta) and >= 0 per sample. `ppo_policy_loss`
  reports exactly that as `approx_kl`. The text around eq. (22) says the regulariser keeps
  the policy near the trajectory probe (the IL model), and issue 11 makes the IL policy the
  reference: `kl_to_reference` is eq. (22) with pi_ref as the other distribution and the
  sampler kept in the denominator. The rollout's actions come from pi_theta_old, which
  within an update is pi_theta up to the clip, so rho = pi_ref(a)/pi_theta(a) and the
  estimate is of D_KL(pi_theta || pi_ref) (GRPO's estimator). Putting pi_ref in
  pi_theta_old's slot literally (rho = pi_theta/pi_ref) would estimate no KL on these
  samples (its mean is chi^2 - KL) and grows linearly in pi_theta/pi_ref as the policy
  sharpens away from a flat IL reference, instead of logarithmically. With the actions held
  fixed its gradient, E[(1 - rho) grad log pi_theta], is that of the forward
  D_KL(pi_ref || pi_theta): both are zero only at pi_theta = pi_ref. `categorical_pair_kl`
  is the exact KL, for logging and as the test oracle.
- Adaptive KL (`AdaptiveKL`). kappa_base and D_target are fixed config values (0.5, 0.04,
  the release's), not learnable as the paper says below eq. (25): L_KL >= 0 grows with
  kappa_base, so gradient descent would drive kappa_base to 0 (and D_target up, which
  shrinks Delta_KL), switching the regulariser off. kappa_adaptive (eq. (25)) is a
  function of D_EMA alone, recomputed each step (not compounded), and capped at
  max_factor * kappa_base (the release's 10x). Its 0.8 case (D_EMA < 0.5 D_target) never
  multiplies a nonzero Delta_KL (eq. (26) is 0 there), and eq. (27)'s gate at 0.25
  D_target is likewise inert; both are implemented as written.
- Penalty differentiability. L_KL is added to the PPO loss, so it must carry the current
  minibatch's KL D_t with its graph, while the EMA's history must not. `penalty(d_t)`
  evaluates eq. (23) as D_EMA,t = alpha * D_EMA,t-1 + (1 - alpha) * D_t with D_EMA,t-1 the
  stored float and D_t the tensor, then eqs. (26)-(27) on it: the value is exactly the
  paper's L_KL at step t, and its gradient is dL/dD_t = (1 - alpha) kappa (2 + Delta_KL)
  above 0.5 D_target, else 0. kappa_adaptive and the case are read from the detached
  D_EMA,t (kappa is a coefficient: eq. (27) is "linear and quadratic" in Delta_KL).
  `penalty` leaves the state alone; `update(d_t)` commits the same D_EMA,t. The rejected
  alternative, Delta_KL from the batch D_t with the EMA only choosing kappa, differentiates
  at full strength but changes the value: one noisy minibatch (the release's has 4
  samples) would fire the penalty the EMA exists to smooth. The price of the paper's form
  is a gradient of (1 - alpha) = 0.1 times kappa (2 + Delta): `PPOConfig.kl_coef` (c3)
  scales it. The EMA's step t is one gradient step (minibatch); it starts at `ema_init`
  (0: the policy starts at the reference).
- Early stop. `should_stop(d)` is d > early_stop_factor * D_target on one minibatch's
  KL (the release's 1.5x, as in Stable-Baselines3's target_kl). Give it the old -> new KL
  (`PolicyStats.approx_kl`, eq. (22) literally): it is a trust-region check within one
  update. Given the KL to the IL reference it would end every later update at its first
  minibatch once the policy has moved 0.06 nats from IL, freezing training.
- Probing reward. Eq. (16)'s probe term is max over the K candidates of eq. (17)'s
  discounted H-step base return (`probe_term`), with the sim's `probe` supplying the [N, K]
  returns (H transitions, h = 0..H-1). The probe term credits a_t only if the caller
  computes it after a_t (probing from s_{t+1}, or with a_t as every candidate's first
  step): candidates drawn at s_t alone are a function of the state, which the advantage's
  baseline cancels. That is the caller's job; these functions only combine the numbers.
  The paper gives no w_probe; the default 0.5 is the release's weight on its best-of-K
  term. The release's three-term reward, env + 0.2 x probe + 0.5 x best-of-K (NOTES.md),
  is `variant='release'`, reading its "probe" as the mean over the K candidates (the notes
  do not define it; it is the only other statistic of the candidate set).
- Potential variant (ours, a deviation: `variant='potential'`). Eq. (16) adds
  w_probe Phi(s_{t+1}) to every reward, Phi(s) = max_K of the probe returns from s: a
  state's level (several times the base reward here) enters every reward and the return,
  and its noise (K sampled candidates) every advantage; measured, its value loss and its
  KL to the IL policy stay well above PPO's and it collides more. The potential
  form w_probe (gamma Phi(s_{t+1}) - Phi(s_t)) (`potential_shaping`) keeps what credits
  a_t (Phi(s_{t+1}) still depends on it) and takes out Phi(s_t), which a_t cannot change;
  the sum over an episode telescopes, so the best policy is the base reward's. The
  trainer keeps Phi of the current states: the probe after each step scores s_{t+1} of
  live envs and the new episode's first state of the others, so it costs one extra probe,
  at the very start. At a time limit the final state is not probed (the back end has
  reset): Phi = 0 there, a bias of -gamma Phi(s_T) on truncated transitions only.
  Measured, it beats eq. (16) and is level with PPO without probing; it is not the default.
  The numbers: reports/rl/design_notes.md and reports/rl/long/README.md.
- Time limit inside a probe. `Simulator.probe` ignores the episode's time limit (a
  candidate rolls all H steps unless it terminates), so its returns need nothing here and
  `renormalise_time_limit` is off by default. It is for a back end whose probe stops
  earning at the time limit: there every probe over the last H steps of an episode sums
  fewer rewards, and the shaping drifts down as the limit nears. Then the in-limit steps
  are masked
  (`probe_horizon_mask`: step h counts iff h < steps_left) and the return renormalised to
  the full horizon's discount mass, sum_{h<H} gamma^h / sum_{h<L} gamma^h with L =
  min(H, steps_left) (`probe_horizon_scale`): exact when the per-step reward is constant
  (the survival bonus the shrink mostly removes) and one factor per env, so the max over K
  picks the same candidate. Bootstrapping was the other option, but it needs V at the
  probe's last state, i.e. a render the render-free probe never makes. A candidate that
  terminates still stops earning (a failure, not a time limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch
from torch import Tensor

# --- configs ---------------------------------------------------------------------------------


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _finite(v: float) -> bool:
    return isinstance(v, int | float) and math.isfinite(v)


@dataclass(frozen=True)
class PPOConfig:
    """PPO settings: the release's (NOTES.md) where it gives them, else marked as ours.

    Attributes:
        learning_rate: Adam learning rate (release: 1e-5).
        clip: Surrogate clip epsilon of eq. (19) (release: 0.15).
        gamma: Discount of the episode return in GAE (release: 0.99).
        gae_lambda: GAE lambda (release: 0.95).
        epochs: Passes over each rollout per update (release: 2).
        minibatch_size: Samples per gradient step (release: 4); must divide the rollout.
        ent_coef_start: Entropy coefficient c2 at the start of training (release: 0.3) ...
        ent_coef_end: ... decayed linearly to this at the end (release: 0.1).
        value_coef: Value-loss coefficient c1 (ours: 0.5, CleanRL's; not in the release).
        kl_coef: KL-penalty coefficient c3 (ours: 1.0; kappa_adaptive carries the scale).
        max_grad_norm: Gradient-norm clip (ours: 0.5, CleanRL's).
        value_clip: Value-loss clip around the rollout's values, in return units (ours:
            10.0; None: unclipped). Not tied to `clip` as in CleanRL: our returns are not
            normalised (tens per episode), and a 0.15 clip would hold V within 0.15 of the
            rollout's value per update.
        num_envs: Parallel environments per rollout (the paper: 4).
        num_steps: Steps per environment per rollout (the paper: 8).
        value_warmup_updates: First updates that train only the value head, the policy
            frozen (ours: 50, about 5% of the release's 32k steps at 32 per update), so
            the first policy steps see advantages from a fitted critic.
    """

    learning_rate: float = 1e-5
    clip: float = 0.15
    gamma: float = 0.99
    gae_lambda: float = 0.95
    epochs: int = 2
    minibatch_size: int = 4
    ent_coef_start: float = 0.3
    ent_coef_end: float = 0.1
    value_coef: float = 0.5
    kl_coef: float = 1.0
    max_grad_norm: float = 0.5
    value_clip: float | None = 10.0
    num_envs: int = 4
    num_steps: int = 8
    value_warmup_updates: int = 50

    def __post_init__(self) -> None:
        _require(
            _finite(self.learning_rate) and self.learning_rate > 0,
            f'PPOConfig.learning_rate must be finite and > 0, got {self.learning_rate}',
        )
        _require(
            _finite(self.clip) and 0 < self.clip < 1,
            f'PPOConfig.clip must be in (0, 1), got {self.clip}',
        )
        for name in ('gamma', 'gae_lambda'):
            v = getattr(self, name)
            _require(_finite(v) and 0 <= v <= 1, f'PPOConfig.{name} must be in [0, 1], got {v}')
        for name in ('ent_coef_start', 'ent_coef_end', 'value_coef', 'kl_coef'):
            v = getattr(self, name)
            _require(_finite(v) and v >= 0, f'PPOConfig.{name} must be finite and >= 0, got {v}')
        _require(
            _finite(self.max_grad_norm) and self.max_grad_norm > 0,
            f'PPOConfig.max_grad_norm must be finite and > 0, got {self.max_grad_norm}',
        )
        _require(
            self.value_clip is None or (_finite(self.value_clip) and self.value_clip > 0),
            f'PPOConfig.value_clip must be None or finite and > 0, got {self.value_clip}',
        )
        for name in ('epochs', 'minibatch_size', 'num_envs', 'num_steps'):
            v = getattr(self, name)
            _require(
                isinstance(v, int) and v >= 1, f'PPOConfig.{name} must be an int >= 1, got {v}'
            )
        _require(
            isinstance(self.value_warmup_updates, int) and self.value_warmup_updates >= 0,
            f'PPOConfig.value_warmup_updates must be an int >= 0, got {self.value_warmup_updates}',
        )
        _require(
            self.batch_size % self.minibatch_size == 0,
            f'PPOConfig.minibatch_size ({self.minibatch_size}) must divide the rollout '
            f'of num_envs x num_steps = {self.batch_size} samples',
        )

    @property
    def batch_size(self) -> int:
        """Samples per rollout (num_envs x num_steps)."""
        return self.num_envs * self.num_steps

    @property
    def num_minibatches(self) -> int:
        """Gradient steps per epoch."""
        return self.batch_size // self.minibatch_size

    def ent_coef(self, progress: float) -> float:
        """c2 at training progress in [0, 1] (linear from ent_coef_start to ent_coef_end)."""
        _require(
            _finite(progress) and 0 <= progress <= 1, f'progress must be in [0, 1], got {progress}'
        )
        return self.ent_coef_start + (self.ent_coef_end - self.ent_coef_start) * progress


@dataclass(frozen=True)
class KLConfig:
    """The adaptive KL regulariser (eqs. (23)-(27)); fixed values, see the module docstring.

    Attributes:
        kappa_base: kappa_base of eq. (25) (release: 0.5).
        d_target: D_target of eqs. (24)-(27) [nats] (release: 0.04).
        alpha: EMA weight of the history, alpha_KL of eq. (23) (paper and release: 0.9).
        max_factor: kappa_adaptive is capped at max_factor * kappa_base (release: 10).
        early_stop_factor: `should_stop` fires when a minibatch's KL exceeds this times
            d_target (release: 1.5); None: never.
        ema_init: D_EMA before the first update [nats] (0: the policy starts at the
            reference).
    """

    kappa_base: float = 0.5
    d_target: float = 0.04
    alpha: float = 0.9
    max_factor: float = 10.0
    early_stop_factor: float | None = 1.5
    ema_init: float = 0.0

    def __post_init__(self) -> None:
        for name in ('kappa_base', 'd_target'):
            v = getattr(self, name)
            _require(_finite(v) and v > 0, f'KLConfig.{name} must be finite and > 0, got {v}')
        _require(
            _finite(self.alpha) and 0 <= self.alpha < 1,
            f'KLConfig.alpha must be in [0, 1), got {self.alpha}',
        )
        _require(
            _finite(self.max_factor) and self.max_factor >= 1,
            f'KLConfig.max_factor must be finite and >= 1, got {self.max_factor}',
        )
        _require(
            self.early_stop_factor is None
            or (_finite(self.early_stop_factor) and self.early_stop_factor > 0),
            'KLConfig.early_stop_factor must be None or finite and > 0, got '
            f'{self.early_stop_factor}',
        )
        _require(
            _finite(self.ema_init) and self.ema_init >= 0,
            f'KLConfig.ema_init must be finite and >= 0, got {self.ema_init}',
        )


ProbeVariant = Literal['paper', 'release', 'potential']


@dataclass(frozen=True)
class ProbeRewardConfig:
    """The shaped reward of eq. (16) and the probe settings the sim's `probe` is called with.

    Attributes:
        w_env: Weight of the base reward r_env.
        w_probe: Weight of the max over K of the probe returns (the paper gives no value;
            0.5 is the release's best-of-K weight).
        variant: 'paper': w_env r_env + w_probe max_K (eq. (16), the default); 'release':
            w_env r_env + w_probe_mean mean_K + w_probe max_K (NOTES.md's three terms);
            'potential' (ours, a deviation): w_env r_env + w_probe (gamma Phi(s_{t+1}) -
            Phi(s_t)) with Phi(s) = max_K of the probe returns from s (`potential_shaping`,
            module docstring); gamma is PPO's.
        w_probe_mean: Weight of the mean over K in the 'release' variant (release: 0.2).
        num_candidates: K, candidates per probe (the paper's ablation: 5).
        horizon: H, probe steps (the paper's ablation: 6).
        gamma: Discount gamma^h inside a probe, eq. (17) (release: 0.9).
        renormalise_time_limit: Rescale probes cut by the episode's time limit to the full
            horizon (`probe_horizon_scale`); off: the simulator's probe ignores the limit.
    """

    w_env: float = 1.0
    w_probe: float = 0.5
    variant: ProbeVariant = 'paper'
    w_probe_mean: float = 0.2
    num_candidates: int = 5
    horizon: int = 6
    gamma: float = 0.9
    renormalise_time_limit: bool = False

    def __post_init__(self) -> None:
        for name in ('w_env', 'w_probe', 'w_probe_mean'):
            v = getattr(self, name)
            _require(
                _finite(v) and v >= 0, f'ProbeRewardConfig.{name} must be finite and >= 0, got {v}'
            )
        _require(
            self.variant in ('paper', 'release', 'potential'),
            "ProbeRewardConfig.variant must be 'paper', 'release' or 'potential', got "
            f'{self.variant!r}',
        )
        for name in ('num_candidates', 'horizon'):
            v = getattr(self, name)
            _require(
                isinstance(v, int) and v >= 1,
                f'ProbeRewardConfig.{name} must be an int >= 1, got {v}',
            )
        _require(
            _finite(self.gamma) and 0 <= self.gamma <= 1,
            f'ProbeRewardConfig.gamma must be in [0, 1], got {self.gamma}',
        )


# --- the action pair -------------------------------------------------------------------------


def _check_logits(name: str, logits: Tensor) -> None:
    if logits.ndim != 2 or logits.shape[1] < 1:
        raise ValueError(f'{name} must be [B, A] with A >= 1, got {tuple(logits.shape)}')


def _check_actions(name: str, action: Tensor, logits: Tensor) -> None:
    if action.shape != logits.shape[:1] or action.dtype not in (torch.int64, torch.int32):
        raise ValueError(
            f'{name} must be an integer [B] = [{logits.shape[0]}] tensor, got '
            f'{action.dtype} {tuple(action.shape)}'
        )
    if action.numel() and (int(action.min()) < 0 or int(action.max()) >= logits.shape[1]):
        raise ValueError(f'{name} holds indices outside [0, {logits.shape[1]})')


def pair_log_prob(
    logits_x: Tensor,  # [B, Ax]
    logits_y: Tensor,  # [B, Ay]
    action_x: Tensor,  # [B] int64 anchor index
    action_y: Tensor,  # [B] int64 anchor index
) -> Tensor:  # [B]
    """log pi(a) = log softmax(logits_x)[a_x] + log softmax(logits_y)[a_y] (independent heads)."""
    _check_logits('logits_x', logits_x)
    _check_logits('logits_y', logits_y)
    _check_actions('action_x', action_x, logits_x)
    _check_actions('action_y', action_y, logits_y)
    lx = torch.log_softmax(logits_x, dim=-1).gather(1, action_x.long()[:, None])[:, 0]
    ly = torch.log_softmax(logits_y, dim=-1).gather(1, action_y.long()[:, None])[:, 0]
    return lx + ly


def _entropy(logits: Tensor) -> Tensor:  # [B, A] -> [B]
    logp = torch.log_softmax(logits, dim=-1)
    p = logp.exp()
    return -torch.where(p > 0, p * logp, torch.zeros_like(p)).sum(-1)


def pair_entropy(
    logits_x: Tensor,  # [B, Ax]
    logits_y: Tensor,  # [B, Ay]
) -> Tensor:  # [B] nats
    """Entropy of the pair of independent categoricals: H(pi_x) + H(pi_y) (the joint's).

    Anchors with logit -inf (probability 0) contribute 0.
    """
    _check_logits('logits_x', logits_x)
    _check_logits('logits_y', logits_y)
    if logits_x.shape[0] != logits_y.shape[0]:
        raise ValueError(
            f'logits_x {tuple(logits_x.shape)} and logits_y '
            f'{tuple(logits_y.shape)} differ in batch size'
        )
    return _entropy(logits_x) + _entropy(logits_y)


def categorical_pair_kl(
    logits_x: Tensor,  # [B, Ax]
    logits_y: Tensor,  # [B, Ay]
    ref_logits_x: Tensor,  # [B, Ax]
    ref_logits_y: Tensor,  # [B, Ay]
) -> Tensor:  # [B] nats
    """The exact D_KL(pi || pi_ref) of the pair (the sum of the two heads' KLs).

    Not the paper's estimator (that is `kl_to_reference`): a diagnostic, and its test oracle.
    """
    for name, a, b in (('x', logits_x, ref_logits_x), ('y', logits_y, ref_logits_y)):
        _check_logits(f'logits_{name}', a)
        if a.shape != b.shape:
            raise ValueError(
                f'logits_{name} {tuple(a.shape)} and ref_logits_{name} {tuple(b.shape)} differ'
            )
    out = []
    for a, b in ((logits_x, ref_logits_x), (logits_y, ref_logits_y)):
        logp, logq = torch.log_softmax(a, dim=-1), torch.log_softmax(b, dim=-1)
        p = logp.exp()
        out.append(torch.where(p > 0, p * (logp - logq), torch.zeros_like(p)).sum(-1))
    return out[0] + out[1]


# --- GAE -------------------------------------------------------------------------------------


class Advantages(NamedTuple):
    """GAE advantages and the value targets (returns = advantages + values), [T, N] each."""

    advantages: Tensor
    returns: Tensor


def gae(
    rewards: Tensor,  # [T, N]
    values: Tensor,  # [T, N] V(s_t)
    next_values: Tensor,  # [T, N] V(s_{t+1}), s_{t+1} the true next observation
    terminated: Tensor,  # [T, N] bool
    truncated: Tensor,  # [T, N] bool
    gamma: float,
    lam: float,
) -> Advantages:
    """GAE(lambda) over a rollout of T steps of N envs, terminations and time limits apart.

    Row t is the transition s_t --a_t--> s_{t+1} of each env:

        delta_t = r_t + gamma * (1 - terminated_t) * next_values_t - values_t
        A_t     = delta_t + gamma * lam * (1 - (terminated_t | truncated_t)) * A_{t+1}
        A_T     = 0 (past the rollout: the last row bootstraps through next_values only)

    - terminated_t: s_{t+1} is terminal (collision, off-road, route complete); its value is
      0, whatever next_values_t holds. It wins over truncated_t if both are set.
    - truncated_t: the episode was cut by the time limit at s_{t+1}; the return bootstraps
      from next_values_t, the value of that real last observation (not of the reset
      observation that follows it in the env's output).
    - Either one ends the episode, so A_t does not look into row t + 1 (the next episode).
    - next_values_t = V(s_{t+1}) for every row: values_{t+1} where the episode goes on, the
      final observation's value where it was truncated (the same-step autoreset's
      final_obs), anything finite where terminated. A NEXT_STEP autoreset's dummy step (its
      action ignored) is not a transition and must not be a row.

    Args:
        rewards: r_t, the (shaped) reward of row t.
        values: V(s_t) at collection.
        next_values: V(s_{t+1}), as above.
        terminated, truncated: The row's end flags.
        gamma: Discount in [0, 1].
        lam: GAE lambda in [0, 1].

    Returns:
        Advantages(advantages [T, N], returns [T, N] = advantages + values).
    """
    if rewards.ndim != 2:
        raise ValueError(f'rewards must be [T, N], got {tuple(rewards.shape)}')
    for name, t in (
        ('values', values),
        ('next_values', next_values),
        ('terminated', terminated),
        ('truncated', truncated),
    ):
        if t.shape != rewards.shape:
            raise ValueError(
                f"{name} must have the rewards' shape {tuple(rewards.shape)}, got {tuple(t.shape)}"
            )
    if terminated.dtype != torch.bool or truncated.dtype != torch.bool:
        raise ValueError(
            f'terminated and truncated must be bool, got {terminated.dtype} and {truncated.dtype}'
        )
    if not (_finite(gamma) and 0 <= gamma <= 1 and _finite(lam) and 0 <= lam <= 1):
        raise ValueError(f'gamma and lam must be in [0, 1], got {gamma} and {lam}')
    not_terminal = (~terminated).to(rewards.dtype)
    cont = (~(terminated | truncated)).to(rewards.dtype)
    nv = torch.where(terminated, torch.zeros_like(next_values), next_values)
    deltas = rewards + gamma * not_terminal * nv - values
    running = torch.zeros_like(deltas[0])
    out = []
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = deltas[t] + gamma * lam * cont[t] * running
        out.append(running)
    advantages = torch.stack(out[::-1]) if out else torch.zeros_like(rewards)
    return Advantages(advantages, advantages + values)


# --- PPO losses ------------------------------------------------------------------------------


class PolicyStats(NamedTuple):
    """Detached diagnostics of one `ppo_policy_loss` call (0-dim tensors)."""

    clip_fraction: Tensor
    """Share of samples with |ratio - 1| > clip."""
    approx_kl: Tensor
    """Eq. (22): mean((ratio - 1) - log ratio), the k3 estimate of D_KL(pi_old || pi_new)."""


def k3_kl(
    logp_other: Tensor,  # [B] log pi_other(a)
    logp_sampler: Tensor,  # [B] log pi_sampler(a), a drawn from pi_sampler
) -> Tensor:  # [] nats
    """Eq. (22)'s estimator: mean(rho - 1 - log rho), rho = pi_other(a) / pi_sampler(a).

    Unbiased for D_KL(pi_sampler || pi_other) when a ~ pi_sampler; >= 0 per sample.
    """
    if logp_other.shape != logp_sampler.shape or logp_other.ndim != 1:
        raise ValueError(
            f'logp_other {tuple(logp_other.shape)} and logp_sampler '
            f'{tuple(logp_sampler.shape)} must be the same [B]'
        )
    log_rho = logp_other - logp_sampler
    return (torch.expm1(log_rho) - log_rho).mean()


def ppo_policy_loss(
    logp_new: Tensor,  # [B] log pi_theta(a), summed over the pair, graph
    logp_old: Tensor,  # [B] log pi_theta_old(a) at collection
    advantages: Tensor,  # [B]
    clip: float,
) -> tuple[Tensor, PolicyStats]:
    """The clipped surrogate of eq. (19), as a loss to minimise (mean over samples).

    loss = -mean(min(eta A, clip(eta, 1 - clip, 1 + clip) A)), eta = exp(logp_new - logp_old)
    (eq. (18)). logp is the log-probability of the whole action, i.e. the caller sums the x
    and y heads' log-probabilities (`pair_log_prob`). Advantages are used as given (any
    normalisation is the caller's).
    """
    if not (logp_new.ndim == 1 and logp_new.shape == logp_old.shape == advantages.shape):
        raise ValueError(
            f'logp_new {tuple(logp_new.shape)}, logp_old {tuple(logp_old.shape)} '
            f'and advantages {tuple(advantages.shape)} must be the same [B]'
        )
    if not (_finite(clip) and 0 < clip < 1):
        raise ValueError(f'clip must be in (0, 1), got {clip}')
    log_ratio = logp_new - logp_old.detach()
    ratio = log_ratio.exp()
    adv = advantages.detach()
    surrogate = torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv)
    loss = -surrogate.mean()
    with torch.no_grad():
        clip_fraction = ((ratio - 1).abs() > clip).to(ratio.dtype).mean()
        approx_kl = k3_kl(logp_new, logp_old)
    return loss, PolicyStats(clip_fraction, approx_kl)


def value_loss(
    values_new: Tensor,  # [B] V_theta(s)
    values_old: Tensor,  # [B] V at collection
    returns: Tensor,  # [B] GAE returns
    clip: float | None,
) -> Tensor:  # []
    """0.5 * mean(max((V - Re)^2, (V_clipped - Re)^2)), V_clipped = V_old + clip(V - V_old).

    Eq. (20) with a 0.5 factor (c1 absorbs it) and PPO2's value clipping; clip None:
    0.5 * mean((V - Re)^2).
    """
    if not (values_new.ndim == 1 and values_new.shape == values_old.shape == returns.shape):
        raise ValueError(
            f'values_new {tuple(values_new.shape)}, values_old '
            f'{tuple(values_old.shape)} and returns {tuple(returns.shape)} must '
            'be the same [B]'
        )
    if clip is not None and not (_finite(clip) and clip > 0):
        raise ValueError(f'clip must be None or finite and > 0, got {clip}')
    target = returns.detach()
    err = (values_new - target) ** 2
    if clip is None:
        return 0.5 * err.mean()
    old = values_old.detach()
    clipped = old + (values_new - old).clamp(-clip, clip)
    return 0.5 * torch.max(err, (clipped - target) ** 2).mean()


class ReturnNorm:
    """Value normalisation with PopArt (van Hasselt et al. 2016, "Learning values across
    many orders of magnitude"): the value head predicts (V - mu) / sigma, with mu and sigma
    running (EMA, debiased) estimates of the value targets' mean and standard deviation.

    Each `update` moves (mu, sigma) towards a batch of targets and rescales the head's last
    linear layer, w' = w sigma / sigma', b' = (sigma b + mu - mu') / sigma', so that the
    denormalised outputs mu' + sigma' (w' h + b') equal the old mu + sigma (w h + b) for
    every input: changing the statistics changes no value, only the scale the value loss
    is taken at. Not in the paper (ours, `RLConfig.value_norm`).

    Args:
        beta: EMA weight of the old moments per update (0.99: about 100 updates).
        min_std: Floor of sigma.
    """

    def __init__(self, beta: float = 0.99, min_std: float = 1e-2) -> None:
        _require(_finite(beta) and 0 <= beta < 1, f'ReturnNorm beta must be in [0, 1), got {beta}')
        _require(
            _finite(min_std) and min_std > 0,
            f'ReturnNorm min_std must be finite and > 0, got {min_std}',
        )
        self.beta, self.min_std = float(beta), float(min_std)
        self.first, self.second, self.updates = 0.0, 0.0, 0  # biased EMA moments

    @property
    def mean(self) -> float:
        """The debiased mean (0 before the first update)."""
        return self.first / (1 - self.beta**self.updates) if self.updates else 0.0

    @property
    def std(self) -> float:
        """The debiased standard deviation, at least `min_std` (1 before the first update)."""
        if not self.updates:
            return 1.0
        second = self.second / (1 - self.beta**self.updates)
        return max(math.sqrt(max(second - self.mean**2, 0.0)), self.min_std)

    def normalise(self, x: Tensor) -> Tensor:
        return (x - self.mean) / self.std

    def denormalise(self, x: Tensor) -> Tensor:
        return x * self.std + self.mean

    def update(
        self, batch_mean: float, batch_second_moment: float, last_layer: torch.nn.Linear
    ) -> None:
        """Fold one batch's target moments (E[x], E[x^2]) in and rescale `last_layer` (in
        place, without autograd) so that the denormalised outputs do not change."""
        _require(
            _finite(batch_mean) and _finite(batch_second_moment),
            f'ReturnNorm moments must be finite, got {batch_mean}, {batch_second_moment}',
        )
        old_mean, old_std = self.mean, self.std
        self.updates += 1
        self.first = self.beta * self.first + (1 - self.beta) * batch_mean
        self.second = self.beta * self.second + (1 - self.beta) * batch_second_moment
        mean, std = self.mean, self.std
        with torch.no_grad():
            last_layer.weight.mul_(old_std / std)
            last_layer.bias.mul_(old_std).add_(old_mean - mean).div_(std)

    def state_dict(self) -> dict[str, float | int]:
        return {'first': self.first, 'second': self.second, 'updates': self.updates}

    def load_state_dict(self, state: dict[str, float | int]) -> None:
        self.first, self.second = float(state['first']), float(state['second'])
        self.updates = int(state['updates'])


# --- KL to the IL reference and the adaptive controller -------------------------------------


def kl_to_reference(
    logits_x: Tensor,  # [B, Ax] current policy, with its graph
    logits_y: Tensor,  # [B, Ay]
    ref_logits_x: Tensor,  # [B, Ax] IL reference policy
    ref_logits_y: Tensor,  # [B, Ay]
    action_x: Tensor,  # [B] int64, the rollout's sampled x anchors
    action_y: Tensor,  # [B] int64, the rollout's sampled y anchors
) -> Tensor:  # [] nats, differentiable w.r.t. the current logits
    """Eq. (22) against the IL reference on the rollout's actions: the mean over samples of
    rho - 1 - log rho with rho = pi_ref(a) / pi_theta(a), an estimate of
    D_KL(pi_theta || pi_ref) (module docstring: why the sampler stays in the denominator).

    The reference is treated as a constant (detached).
    """
    for name, a, b in (('x', logits_x, ref_logits_x), ('y', logits_y, ref_logits_y)):
        if a.shape != b.shape:
            raise ValueError(
                f'logits_{name} {tuple(a.shape)} and ref_logits_{name} {tuple(b.shape)} differ'
            )
    logp = pair_log_prob(logits_x, logits_y, action_x, action_y)
    logp_ref = pair_log_prob(ref_logits_x.detach(), ref_logits_y.detach(), action_x, action_y)
    return k3_kl(logp_ref, logp)


def adaptive_kappa(d_ema: float, config: KLConfig) -> float:
    """kappa_adaptive of eq. (25) from D_EMA, capped at max_factor * kappa_base.

    kappa_base (1 + 2 delta) if D_EMA > D_target (delta = (D_EMA - D_target) / D_target,
    eq. (24)); 0.8 kappa_base if D_EMA < 0.5 D_target; kappa_base otherwise.
    """
    if not (_finite(d_ema) and d_ema >= 0):
        raise ValueError(f'd_ema must be finite and >= 0, got {d_ema}')
    base, target = config.kappa_base, config.d_target
    if d_ema > target:
        delta = (d_ema - target) / target
        return min(base * (1 + 2 * delta), config.max_factor * base)
    if d_ema < 0.5 * target:
        return 0.8 * base
    return base


def kl_penalty(
    d_ema: Tensor,  # [] D_EMA, may carry a graph
    kappa: float,
    d_target: float,
) -> Tensor:  # [] L_KL
    """L_KL of eq. (27): kappa (2 Delta + Delta^2 / 2) if D_EMA > 0.25 D_target, else 0,
    with Delta = max(0, D_EMA - 0.5 D_target) (eq. (26)). Differentiable through d_ema."""
    delta = (d_ema - 0.5 * d_target).clamp_min(0.0)
    loss = kappa * (2 * delta + 0.5 * delta**2)
    return torch.where(d_ema.detach() > 0.25 * d_target, loss, torch.zeros_like(loss))


class KLTerm(NamedTuple):
    """One `AdaptiveKL.penalty`: the loss (with the graph) and the floats it was built from."""

    loss: Tensor
    """L_KL [], differentiable w.r.t. the minibatch's KL."""
    d_ema: float
    """D_EMA,t (eq. (23)), detached."""
    kappa: float
    """kappa_adaptive at D_EMA,t (eq. (25))."""


class AdaptiveKL:
    """The paper's adaptive KL controller: an EMA of the KL (the state) and eqs. (24)-(27).

    Per gradient step t with minibatch KL d_t (a 0-dim tensor with its graph):
    `penalty(d_t)` returns L_KL at D_EMA,t = alpha D_EMA,t-1 + (1 - alpha) d_t without
    touching the state; `update(d_t)` (after the optimiser step) commits D_EMA,t and returns
    kappa_adaptive; `should_stop(d)` is the release's early stop. The module docstring says
    how D_EMA and d_t enter and why.
    """

    def __init__(self, config: KLConfig | None = None) -> None:
        self.config = config if config is not None else KLConfig()
        self.d_ema = float(self.config.ema_init)
        self.num_updates = 0

    def ema_next(self, d_batch: Tensor | float) -> Tensor:  # []
        """alpha * D_EMA,t-1 (a constant) + (1 - alpha) * d_batch (keeping its graph)."""
        d = torch.as_tensor(d_batch)
        if d.ndim != 0 or not bool(torch.isfinite(d.detach())):
            raise ValueError(f'd_batch must be a finite scalar, got {d_batch}')
        a = self.config.alpha
        return a * self.d_ema + (1 - a) * d

    @property
    def kappa(self) -> float:
        """kappa_adaptive at the committed D_EMA."""
        return adaptive_kappa(self.d_ema, self.config)

    def penalty(self, d_batch: Tensor | float) -> KLTerm:
        """L_KL (eq. (27)) of this step; the state is not changed (see `update`)."""
        d_ema = self.ema_next(d_batch)
        d_ema_value = float(d_ema.detach())
        kappa = adaptive_kappa(max(d_ema_value, 0.0), self.config)
        return KLTerm(kl_penalty(d_ema, kappa, self.config.d_target), d_ema_value, kappa)

    def update(self, d_batch: Tensor | float) -> float:
        """Commit D_EMA,t (eq. (23)) from this step's KL; returns kappa_adaptive at it."""
        self.d_ema = max(float(self.ema_next(d_batch).detach()), 0.0)
        self.num_updates += 1
        return self.kappa

    def should_stop(self, d_batch: Tensor | float) -> bool:
        """The release's early stop: d_batch > early_stop_factor * D_target.

        Pass the old -> new KL of the minibatch (`PolicyStats.approx_kl`), not the KL to
        the reference (module docstring).
        """
        factor = self.config.early_stop_factor
        return factor is not None and float(d_batch) > factor * self.config.d_target

    def state_dict(self) -> dict[str, float | int]:
        """The controller's state, for checkpoints."""
        return {'d_ema': self.d_ema, 'num_updates': self.num_updates}

    def load_state_dict(self, state: dict[str, float | int]) -> None:
        """Restore `state_dict`'s output."""
        d_ema = float(state['d_ema'])
        if not (math.isfinite(d_ema) and d_ema >= 0):
            raise ValueError(f'd_ema must be finite and >= 0, got {d_ema}')
        self.d_ema = d_ema
        self.num_updates = int(state['num_updates'])


# --- the probing reward ----------------------------------------------------------------------


def _check_candidates(returns_k: Tensor, mask: Tensor | None) -> Tensor:  # [N, K] bool
    if returns_k.ndim != 2 or returns_k.shape[1] < 1:
        raise ValueError(f'returns_k must be [N, K] with K >= 1, got {tuple(returns_k.shape)}')
    if mask is None:
        return torch.ones_like(returns_k, dtype=torch.bool)
    if mask.shape != returns_k.shape or mask.dtype != torch.bool:
        raise ValueError(
            f'mask must be bool {tuple(returns_k.shape)}, got {mask.dtype} {tuple(mask.shape)}'
        )
    return mask


def probe_term(
    returns_k: Tensor,  # [N, K] discounted H-step return of each candidate
    mask: Tensor | None = None,  # [N, K] bool, True = a valid candidate
) -> Tensor:  # [N]
    """max over the valid candidates of their returns (eq. (16)'s term, eq. (17)).

    An env with no valid candidate (e.g. a done env, not probed) gets 0.
    """
    valid = _check_candidates(returns_k, mask)
    best = returns_k.masked_fill(~valid, float('-inf')).amax(dim=1)
    return torch.where(valid.any(dim=1), best, torch.zeros_like(best))


def probe_mean(
    returns_k: Tensor,  # [N, K]
    mask: Tensor | None = None,  # [N, K] bool
) -> Tensor:  # [N]
    """Mean over the valid candidates (the release variant's "probe"); 0 where none is."""
    valid = _check_candidates(returns_k, mask)
    total = torch.where(valid, returns_k, torch.zeros_like(returns_k)).sum(dim=1)
    count = valid.sum(dim=1)
    return torch.where(count > 0, total / count.clamp_min(1), torch.zeros_like(total))


def shaped_reward(
    r_env: Tensor,  # [N]
    probe: Tensor,  # [N] probe term
    w_env: float,
    w_probe: float,
) -> Tensor:  # [N]
    """Eq. (16): w_env * r_env + w_probe * probe."""
    if r_env.shape != probe.shape:
        raise ValueError(f'r_env {tuple(r_env.shape)} and probe {tuple(probe.shape)} differ')
    return w_env * r_env + w_probe * probe


def probe_horizon_mask(
    steps_left: int | Tensor,  # scalar or [N] int
    horizon: int,
) -> Tensor:  # [H] or [N, H] bool
    """Which probe steps h = 0..H-1 lie inside the episode's time limit: h < steps_left.

    steps_left is the number of transitions the episode has left from the probed state
    (time limit minus its step index; the sim's `steps_left`): probe step h is the
    transition from probe state h to h + 1, which still earns iff h < steps_left.
    """
    if not (isinstance(horizon, int) and horizon >= 1):
        raise ValueError(f'horizon must be an int >= 1, got {horizon}')
    left = torch.as_tensor(steps_left)
    if left.ndim > 1 or left.is_floating_point() or left.dtype == torch.bool:
        raise ValueError(
            f'steps_left must be an int or an integer [N] tensor, got '
            f'{left.dtype} {tuple(left.shape)}'
        )
    h = torch.arange(horizon, device=left.device)
    return h < left[..., None]


def probe_horizon_scale(
    mask: Tensor,  # [H] or [N, H] bool, `probe_horizon_mask`
    gamma: float,
) -> Tensor:  # [] or [N] float64
    """The renormaliser of a probe cut by the time limit: sum_h gamma^h / sum_h mask_h gamma^h.

    1 where the whole horizon fits. Every row needs at least one step inside the limit
    (a probe from a state at the limit earns nothing to rescale: the caller skips it).
    """
    if mask.dtype != torch.bool or mask.ndim not in (1, 2) or mask.shape[-1] < 1:
        raise ValueError(f'mask must be bool [H] or [N, H], got {mask.dtype} {tuple(mask.shape)}')
    if not (_finite(gamma) and 0 <= gamma <= 1):
        raise ValueError(f'gamma must be in [0, 1], got {gamma}')
    if not bool(mask[..., 0].all()):
        raise ValueError(
            'every probe needs its first step inside the time limit '
            '(steps_left >= 1); skip probes from states at the limit'
        )
    disc = gamma ** torch.arange(mask.shape[-1], dtype=torch.float64, device=mask.device)
    return disc.sum() / torch.where(mask, disc, torch.zeros_like(disc)).sum(-1)


def probe_reward(
    r_env: Tensor,  # [N]
    returns_k: Tensor,  # [N, K] the sim's probe returns
    config: ProbeRewardConfig,
    mask: Tensor | None = None,  # [N, K] bool valid candidates
    steps_left: Tensor | None = None,  # [N] int, transitions left (time limit)
) -> Tensor:  # [N]
    """The shaped reward of `config.variant` from the base reward and the K probe returns.

    With steps_left given and `config.renormalise_time_limit`, each env's returns are first
    rescaled by `probe_horizon_scale` over `config.horizon` and `config.gamma`. An env at the
    limit (steps_left < 1) cannot have been probed: it must have no valid candidate (its
    probe term is then 0).
    """
    if config.variant == 'potential':
        raise ValueError(
            "ProbeRewardConfig.variant 'potential' needs the previous state's "
            'potential: combine probe_potential and potential_shaping'
        )
    valid = _check_candidates(returns_k, mask)
    returns_k = _renormalised(returns_k, valid, config, steps_left)
    reward = shaped_reward(r_env, probe_term(returns_k, valid), config.w_env, config.w_probe)
    if config.variant == 'release':
        reward = reward + config.w_probe_mean * probe_mean(returns_k, valid)
    return reward


def _renormalised(
    returns_k: Tensor, valid: Tensor, config: ProbeRewardConfig, steps_left: Tensor | None
) -> Tensor:  # [N, K]
    if steps_left is not None and config.renormalise_time_limit:
        if steps_left.shape != returns_k.shape[:1]:
            raise ValueError(
                f'steps_left must be [N] = [{returns_k.shape[0]}], got {tuple(steps_left.shape)}'
            )
        at_limit = steps_left < 1
        if bool((at_limit & valid.any(dim=1)).any()):
            raise ValueError(
                'envs with steps_left < 1 have valid probe candidates: a state '
                'at the time limit cannot be probed (mask them out)'
            )
        scale = probe_horizon_scale(
            probe_horizon_mask(steps_left.clamp_min(1), config.horizon), config.gamma
        )
        returns_k = returns_k * scale.to(returns_k.dtype)[:, None]
    return returns_k


def probe_potential(
    returns_k: Tensor,  # [N, K] the sim's probe returns from N states
    config: ProbeRewardConfig,
    steps_left: Tensor | None = None,  # [N] int, as `probe_reward`'s
) -> Tensor:  # [N]
    """Phi(s) of the 'potential' variant: the probe term (max over K) of each probed state,
    after `probe_reward`'s time-limit renormalisation. Every state must be probeable
    (steps_left >= 1 where given)."""
    valid = _check_candidates(returns_k, None)
    return probe_term(_renormalised(returns_k, valid, config, steps_left), valid)


def potential_shaping(
    phi: Tensor,  # [N] Phi(s_t)
    phi_next: Tensor,  # [N] Phi(s_{t+1}) (ignored where `ended`)
    ended: Tensor,  # [N] bool: the transition ended the episode
    gamma: float,
) -> Tensor:  # [N]
    """The potential-based shaping term gamma Phi(s_{t+1}) - Phi(s_t), with Phi = 0 after
    a transition that ended the episode (Ng, Harada and Russell 1999).

    Over an episode that terminates, sum_t gamma^t F_t = -Phi(s_0): the shaped return
    differs from the base one by a function of the start state, so the best policy is the
    base reward's, while F_t credits a_t with the change in what the K probed futures
    can still earn.
    """
    if not (phi.shape == phi_next.shape == ended.shape and phi.ndim == 1):
        raise ValueError(
            f'phi {tuple(phi.shape)}, phi_next {tuple(phi_next.shape)} and '
            f'ended {tuple(ended.shape)} must be the same [N]'
        )
    if ended.dtype != torch.bool:
        raise ValueError(f'ended must be bool, got {ended.dtype}')
    if not (_finite(gamma) and 0 <= gamma <= 1):
        raise ValueError(f'gamma must be in [0, 1], got {gamma}')
    return torch.where(ended, torch.zeros_like(phi_next), gamma * phi_next) - phi
