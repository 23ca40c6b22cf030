"""PPO with multi-mode trajectory probing: the RL stage of GSDrive, in one visible loop.

    python -m training.ppo --out-dir runs/ppo_small --updates 200          # from il_small.pt
    python -m training.ppo --out-dir runs/ppo_small --updates 400 --resume runs/ppo_small/last.pt
    python -m training.ppo --backend-kind ros --ros.namespaces /rl0 /rl1 /rl2 /rl3  # sim nodes
    torchrun --nproc_per_node 2 -m training.ppo --distributed --out-dir runs/ppo_ddp  # 2 learners

Per update: collect `num_envs x num_steps` transitions from a `RolloutBackend` (the trainer
does not know which: in-process simulators, or sim nodes over ROS, here or on other hosts of
the DDS domain, as training.rl.ros_backend's docstring shows), compute the shaped reward,
GAE, and run the PPO epochs. The maths is `training.rl.ppo_math`'s; what this module
decides follows, and the measurements behind these choices are in
reports/rl/design_notes.md:

- Probe credit. The probe term of transition t is computed at s_{t+1}, after a_t was
  executed: K candidates are drawn from obs_{t+1} (the observation the next action is
  taken from) and `backend.probe` scores them from the state a_t led to, so a better a_t
  earns a higher term. r_t = w_env r_env_t + w_probe max_K probe(s_{t+1})
  (`ppo_math.probe_reward`). A transition that ends the episode gets no probe term: a
  terminal s_{t+1} earns nothing more, and a truncated one sits at the time limit, where
  nothing can be probed (and its future is the value bootstrap's). The executed action is
  always the one sampled from the policy; probe returns never choose it. With
  `ProbeRewardConfig.variant='potential'` (ours) r_t = w_env r_env_t + w_probe (gamma
  Phi(s_{t+1}) - Phi(s_t)), Phi = that max_K: the trainer keeps Phi of the envs' current
  states (`potential`, in its checkpoint), from one probe of the first states and then the
  probe after every step (of s_{t+1}, or of the new episode's first state where the
  transition ended it, whose own Phi is 0); ppo_math's docstring says why.
- Probe time limit. This sim's probe rolls on to H past the episode's time limit (the sim
  module docstring), so its returns do not shrink near the limit and `ProbeRewardConfig`'s
  renormalisation stays off (its default); `steps_left` is still passed, so a back end
  whose probe stops at the limit only needs `renormalise_time_limit=True`.
- Candidates. `GSDrivePolicy.sample_candidates` at K guidance scales drawn in
  [0, cfg_scale], each run reduced to its top mode (`RLConfig.mode_rule`), from the
  candidate generator: probes draw their own random stream, apart from the action draws.
- Sampling sharpness (a deviation). The paper's anchor logits at tau_s are nearly flat,
  so sampling from them would act almost at random. The action distribution is
  softmax(logit_scale x logits) on both heads, in sampling and in every log-probability,
  entropy and KL of the update (`action_logits`, the one place it is applied); greedy
  inference (the policy node) is unchanged by it. The default scale (16) keeps the sampled
  IL policy close to greedy while leaving entropy to explore with (design_notes.md: the
  sweep over scales, open and closed loop).
- IL -> RL handover. The paper raises the residual ratio (1 - alpha_L) for RL and gives no
  number; NOTES gives alpha_L = 0.8 in IL. Ours: alpha_L = 0.5 in RL (`RLConfig.alpha_l`),
  written into the policy's config (so checkpoints and the policy node use it). The RL
  "action loss" is the PPO objective itself, the IL losses are not used. The KL reference
  is a frozen copy of the policy *after* the handover (same alpha_L), so the regulariser
  starts at 0 (`KLConfig.ema_init`) and measures what RL changed.
- Value warm-up. For `PPOConfig.value_warmup_updates` updates only the value head trains
  (on features computed without a graph); the policy is frozen and collects. The value
  head has its own learning rate (`RLConfig.value_learning_rate`, ours: 1e-3): the IL
  checkpoint's value head is untrained, the returns are tens, and at the release's 1e-5
  Adam's ~lr-sized steps could move its output by about one unit in the warm-up's 800.
- Logit scale and learning rate. The logit scale multiplies every logit change too, so the
  release's 1e-5 moves the sampled policy faster than it would unscaled: the first updates
  clip many samples and the old -> new KL early stop ends some of them early
  (design_notes.md has how many).
- Frozen backbone (a deviation; `RLConfig.freeze`: 'none' trains it too). RL trains
  everything after the camera backbone (the lift-splat BEV, the fusion, the flow head, the
  action, mode and value heads); the ResNet keeps its IL weights. The paper does not say
  which parts RL updates. Ours, because: its BatchNorm already stays in eval mode (below);
  a 4M-parameter perception net is the part least served by 32-sample policy gradients;
  and the backbone is most of the cost (design_notes.md: the timings). Each step's
  features are computed once in collection and kept in the rollout.
  The frozen reference's logits and every PPO minibatch start from them, instead of
  running the backbone again (the reference's backbone is the same frozen IL one). The
  image-free config has no backbone, so this changes nothing there.
- Cyclic IL <-> RL (`Args.cycle`, off by default): after every `cycle.every` updates past
  the warm-up, `cycle.steps` IL gradient steps on the training split's expert episodes
  (training.rl.cycle has the schedule and the reasons).
- Value normalisation (`RLConfig.value_norm`, off by default): PopArt (ppo_math.ReturnNorm).
  Values in the rollout, GAE and the checkpoint's logs are in return units; the value loss
  is taken on the standardised scale.
- Eval mode. The network stays in eval mode in collection and update (BatchNorm uses the IL
  running statistics; nothing in the policy draws from the global RNG).
- Advantages are normalised over the whole rollout (32 samples), not per minibatch of 4.
- Randomness: three torch Generators (actions, candidates, minibatch order) and the back
  end's numpy Generator, all seeded from `Args.seed` and saved in every checkpoint with the
  optimiser, the KL controller, the reference policy and the back end's states: `--resume`
  continues bit-for-bit (training.rl.checkpointing writes and reads them).
- Data-parallel learners (`--distributed`, under torchrun; training.rl.distributed has the
  helpers). Each rank collects `num_envs x num_steps` of its own: its back end and
  generators are seeded `rank_seed(seed, rank)` (rank 0 keeps `seed`), and each rank has
  its own sim nodes with the ROS back end (`ros.namespaces` holds world_size x num_envs
  namespaces, rank r takes the r-th block). The policy is broadcast from rank 0 when the
  trainer is built; gradients are averaged by hand (one all-reduce after each backward,
  before clipping) rather than by DistributedDataParallel, because the warm-up trains the
  value head alone through `encode` + `value_head` (not the module's forward) and the
  collection and the frozen reference run outside any backward; the reference is a copy of
  the broadcast policy, so it is the same everywhere and needs no traffic. Each rank's loss
  is its own minibatch's (the KL penalty too, at its own d_t); the all-reduced minibatch KL
  to the reference updates the KL controller's EMA, and the all-reduced approx_kl decides
  the early stop, so every rank stops at the same gradient step; a non-finite loss on any
  rank stops all of them. Advantages are normalised with the global mean and std of all
  ranks' rollouts (the single-process rule over the whole, larger, batch). The minibatch
  count follows from the settings, which `distributed.check_same` checks agree. The logged
  update stats are means over the ranks; the rollout charts are rank 0's. Rank 0 alone
  writes TensorBoard and the checkpoint (a complete single-process checkpoint: weights,
  optimiser, KL controller, reference, and rank 0's generators and back end); rank r > 0
  writes its generators and back-end state to `<checkpoint>.rank<r>.pt` beside it.
  `--resume` on the same world size: every rank reads the checkpoint, ranks > 0 then their
  own file (the out dir must be visible to every rank: a shared file system).
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import torch
from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from torch import Tensor
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from gsdrive_msgs_py.core import CameraRig, nuscenes_rig
from gsdrive_policy.core.checkpoint import load_checkpoint
from gsdrive_policy.core.config import PolicyConfig, get_config
from gsdrive_policy.core.heads import pool_queries
from gsdrive_policy.core.observation import Observation
from gsdrive_policy.core.policy import GSDrivePolicy, PolicyOutput
from training.rl import checkpointing, distributed
from training.rl.backend import (
    BackendConfig,
    BatchedInProcessBackend,
    InProcessBackend,
    RolloutBackend,
    StepResult,
)
from training.rl.cycle import CycleConfig, ILPhase
from training.rl.diagnostics import ScalarLog, candidate_diversity, rollout_diagnostics
from training.rl.ppo_math import (
    AdaptiveKL,
    KLConfig,
    PPOConfig,
    ProbeRewardConfig,
    ReturnNorm,
    categorical_pair_kl,
    gae,
    kl_to_reference,
    pair_entropy,
    pair_log_prob,
    potential_shaping,
    ppo_policy_loss,
    probe_potential,
    probe_reward,
    value_loss,
)
from training.rl.ros_backend import RosBackend, RosBackendConfig
from training.rl.timing import SectionTimer

log = logging.getLogger(__name__)


def shipped_policy(name: str = 'il_small.pt') -> Path:
    """A policy that ships with gsdrive_policy, as an absolute path (so `--init` works from
    any directory): the installed package share's (what policy_node loads), else the
    checkout's `ros_ws/src/gsdrive_policy/models/`."""
    try:
        share = Path(get_package_share_directory('gsdrive_policy'))
    except (PackageNotFoundError, ValueError):
        share = Path(__file__).resolve().parents[2] / 'ros_ws' / 'src' / 'gsdrive_policy'
    return share / 'models' / name


DEFAULT_INIT = shipped_policy()
# The checkpoint's names, where callers have always imported them (training.rl.checkpointing).
CHECKPOINT_KIND = checkpointing.CHECKPOINT_KIND
RANK_STATE_KIND = checkpointing.RANK_STATE_KIND
args_to_dict = checkpointing.args_to_dict
args_from_dict = checkpointing.args_from_dict
# UpdateStats fields logged under losses/ (the rest go to charts/).
LOSS_NAMES = ('policy_loss', 'value_loss', 'entropy', 'kl_penalty')
# RLConfig.freeze -> the policy's modules that keep their IL weights in RL.
FREEZE = {
    'none': (),
    'backbone': ('backbone',),
    'encoder': ('backbone', 'lss', 'agents', 'ego_route', 'fusion', 'flow'),
}


@dataclass(frozen=True)
class RLConfig:
    """What the trainer adds to the PPO maths (module docstring: the reasons).

    Attributes:
        logit_scale: The action distribution is softmax(logit_scale x logits) (a deviation;
            reports/rl/design_notes.md has the sweep behind the default 16).
        alpha_l: alpha_L of the logit mix in RL (IL: 0.8); the residual ratio is 1 - alpha_L.
        cfg_scale: Guidance scale of the policy's forward pass in rollouts and updates
            (None: the config's, 1.0; NOTES: 1.0 in rollouts).
        ode_steps: ODE steps of the forward pass and the candidates (None: the config's).
        candidate_scale_max: Candidates' guidance scales are drawn in [0, this] (None: the
            config's cfg_scale).
        mode_rule: How a candidate run becomes one trajectory: 'top' mode or 'sample'd.
        probe: Compute the probe term (False: PPO without probing, w_probe is ignored).
        value_learning_rate: Adam learning rate of the value head (ours; None: the PPO
            learning rate). The IL checkpoint's value head is untrained and the returns are
            tens per episode; at the release's 1e-5 Adam moves each weight about 1e-5 per
            step, so the warm-up's 800 steps could not fit them.
        freeze: What keeps its IL weights in RL (module docstring). 'backbone' (ours): the
            camera backbone, whose features are then reused from collection (no effect on
            an image-free config); 'none': nothing; 'encoder': everything that makes the
            fused queries and the trajectories (backbone, lift-splat, agent and ego/route
            encoders, fusion, flow head), so RL trains only the mode, residual action and
            value heads.
        value_norm: PopArt value normalisation (`ppo_math.ReturnNorm`; ours, off by
            default): the value head predicts the returns standardised by running
            statistics, rescaled so that no value changes when they move; the value loss
            (and its clip, converted to the same units) is taken on that scale.
        critic: 'shared' (the default, the release's): the value loss trains the value
            head and, through the pooled fused queries, the policy's encoder; 'detached'
            (the `cpu` preset): the value head reads the fused queries detached, so its
            loss (13-186 in reports/rl/long) trains only the value head, and the encoder
            moves only for the policy terms.
        shuffle_advantages: The control run of issue 23 (`ppo_shuffled`): the normalised
            advantages are permuted within each rollout before the epochs, so each action
            is credited with another transition's advantage; a trainer that learns from its
            advantages beats this one, a trainer that only drifts (KL, entropy, the value
            loss through a shared encoder) matches it. Value targets stay in place.
        candidate_scale_min: Candidates' guidance scales are drawn in [this,
            candidate_scale_max] (0: the unconditional flow at the low end).
        candidate_start_noise_m: Standard deviation of the noise added to the cluster
            centres each candidate run starts from [m] (0: the centres,
            `GSDrivePolicy.sample_candidates`).
        kl_estimator: The KL to the IL reference in the adaptive penalty: 'k3' (eq. (22) on
            the rollout's actions, `ppo_math.kl_to_reference`; the paper's) or 'exact' (the
            exact D_KL(pi_theta || pi_ref) of the anchor pair, `ppo_math.categorical_pair_kl`;
            ours). k3's gradient in log pi_theta(a) is 1 - pi_ref(a) / pi_theta(a): once the
            policy has moved off an action the reference favours it grows without bound
            (grad norms of 1e6 in the cpu pilot, reports/rl/cpu); the exact KL's gradient is
            bounded by the log ratio.
        compile_policy: Run the policy's encode + forward pass (collection, the reference's
            logits, every minibatch's forward and backward) and the probe's candidates
            under torch.compile (`PPOTrainer.policy_pass`, `sample_candidates`; ours, the
            `cpu` preset's): the tiny configs' small matmuls and elementwise ops are fused,
            the update ~1.3x faster (reports/rl/tiny.md); each batch shape compiles once (~1-2
            min in all on 2 cores, then cached on disk). Equal to the eager passes to float
            rounding, not bit for bit.
    """

    logit_scale: float = 16.0
    alpha_l: float = 0.5
    cfg_scale: float | None = None
    ode_steps: int | None = None
    candidate_scale_max: float | None = None
    mode_rule: Literal['top', 'sample', 'spread'] = 'top'
    probe: bool = True
    value_learning_rate: float | None = 1e-3
    freeze: Literal['none', 'backbone', 'encoder'] = 'backbone'
    value_norm: bool = False
    critic: Literal['shared', 'detached'] = 'shared'
    shuffle_advantages: bool = False
    candidate_scale_min: float = 0.0
    candidate_start_noise_m: float = 0.0
    kl_estimator: Literal['k3', 'exact'] = 'k3'
    compile_policy: bool = False

    def __post_init__(self) -> None:
        if self.kl_estimator not in ('k3', 'exact'):
            raise ValueError(
                f"RLConfig.kl_estimator must be 'k3' or 'exact', got {self.kl_estimator!r}"
            )
        if self.critic not in ('shared', 'detached'):
            raise ValueError(
                f"RLConfig.critic must be 'shared' or 'detached', got {self.critic!r}"
            )
        if not (math.isfinite(self.candidate_start_noise_m) and self.candidate_start_noise_m >= 0):
            raise ValueError(
                f'RLConfig.candidate_start_noise_m must be finite and >= 0, got '
                f'{self.candidate_start_noise_m}'
            )
        if not math.isfinite(self.candidate_scale_min):
            raise ValueError(
                f'RLConfig.candidate_scale_min must be finite, got {self.candidate_scale_min}'
            )
        if self.value_learning_rate is not None and not (
            math.isfinite(self.value_learning_rate) and self.value_learning_rate > 0
        ):
            raise ValueError(
                f'RLConfig.value_learning_rate must be None or finite and > 0, '
                f'got {self.value_learning_rate}'
            )
        if not (math.isfinite(self.logit_scale) and self.logit_scale > 0):
            raise ValueError(
                f'RLConfig.logit_scale must be finite and > 0, got {self.logit_scale}'
            )
        if not (math.isfinite(self.alpha_l) and 0 <= self.alpha_l <= 1):
            raise ValueError(f'RLConfig.alpha_l must be in [0, 1], got {self.alpha_l}')
        if self.ode_steps is not None and self.ode_steps < 1:
            raise ValueError(f'RLConfig.ode_steps must be >= 1, got {self.ode_steps}')
        if self.freeze not in FREEZE:
            raise ValueError(
                f'RLConfig.freeze must be one of {sorted(FREEZE)}, got {self.freeze!r}'
            )
        if self.mode_rule not in ('top', 'sample', 'spread'):
            raise ValueError(
                f"RLConfig.mode_rule must be 'top', 'sample' or 'spread', got {self.mode_rule!r}"
            )


@dataclass(frozen=True)
class Args:
    """Train (or resume) the policy with PPO and trajectory probing."""

    out_dir: Path = Path('runs/ppo')
    """Checkpoints (`last.pt`, `update_<n>.pt`), TensorBoard logs (`tb/`) and the per-update
    scalars (`scalars.json`) go here."""
    preset: str = 'paper'
    """The preset these settings started from (`PRESETS`: 'paper' or 'cpu'; a record, the
    settings themselves are the fields)."""
    init: Path | None = DEFAULT_INIT
    """IL checkpoint to start from (None: a freshly initialised `config` policy)."""
    config: str = 'small'
    """Policy config when `init` is None (`gsdrive_policy.core.config.CONFIGS`)."""
    updates: int = 100
    """PPO updates in total (a resumed run continues up to this)."""
    schedule_updates: int | None = None
    """Length of the entropy schedule in updates (None: `updates`). A run that will be
    resumed past `updates` sets it to the final total, so that its first part equals the
    first part of one straight run."""
    seed: int = 0
    """Seeds the action, candidate and minibatch generators and the scene draws."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    kl: KLConfig = field(default_factory=KLConfig)
    reward: ProbeRewardConfig = field(default_factory=ProbeRewardConfig)
    rl: RLConfig = field(default_factory=RLConfig)
    cycle: CycleConfig = field(default_factory=CycleConfig)
    """The cyclic IL <-> RL loop: IL phases between updates (training.rl.cycle; off unless
    `cycle.episodes` names the training split's episodes)."""
    backend: BackendConfig = field(default_factory=BackendConfig)
    backend_kind: Literal['inprocess', 'ros'] = 'inprocess'
    """Where rollouts run: 'inprocess' simulators (`backend`) or sim nodes over ROS
    (`ros`; training.rl.ros_backend: nodes on other hosts of the DDS domain)."""
    ros: RosBackendConfig = field(default_factory=RosBackendConfig)
    """The sim nodes of `backend_kind='ros'` (their number must be `ppo.num_envs`; with
    `distributed`, world_size x `ppo.num_envs`: rank r drives the r-th block)."""
    checkpoint_every: int = 10
    """Write `last.pt` every this many updates (and `update_<n>.pt`)."""
    resume: Path | None = None
    """A `last.pt` of this trainer to continue from, bit-for-bit."""
    device: str = 'cpu'
    threads: int = 0
    """torch threads (0: torch's default)."""
    progress: bool = True
    """Show a tqdm bar."""
    distributed: bool = False
    """Data-parallel learners, one per process torchrun starts (`torchrun --nproc_per_node
    N -m training.ppo --distributed ...`): gloo on CPU, nccl on CUDA (a `device` of 'cuda'
    becomes cuda:<LOCAL_RANK>). Launched by torchrun with WORLD_SIZE > 1 and without this
    flag, the run refuses to start (N copies would write one out dir)."""

    def __post_init__(self) -> None:
        if self.schedule_updates is not None and self.schedule_updates < 1:
            raise ValueError(f'schedule_updates must be >= 1, got {self.schedule_updates}')
        if self.updates < 1 or self.checkpoint_every < 1:
            raise ValueError(
                f'updates ({self.updates}) and checkpoint_every '
                f'({self.checkpoint_every}) must be >= 1'
            )


# --- the action distribution -----------------------------------------------------------------


def action_logits(
    logits_x: Tensor,  # [B, Ax] the policy's final anchor logits
    logits_y: Tensor,  # [B, Ay]
    logit_scale: float,
) -> tuple[Tensor, Tensor]:  # [B, Ax], [B, Ay]
    """The logits of the sampled action distribution: logit_scale x the policy's logits.

    The one place the sharpness deviation is applied (module docstring); argmax unchanged.
    """
    return logit_scale * logits_x, logit_scale * logits_y


def sample_actions(
    logits_x: Tensor,  # [B, Ax] (already scaled)
    logits_y: Tensor,  # [B, Ay]
    generator: torch.Generator,
) -> Tensor:  # [B, 2] int64 anchor (x, y)
    """One draw per head and row from softmax(logits), with `generator`."""
    out = []
    for logits in (logits_x, logits_y):
        p = logits.softmax(-1).to(generator.device)
        out.append(torch.multinomial(p, 1, generator=generator)[:, 0].to(logits.device))
    return torch.stack(out, dim=1)


def policy_pass(
    policy: GSDrivePolicy,
    batch: Observation,
    feats: Tensor | None,
    cfg_scale: float | None,
    ode_steps: int | None,
) -> tuple[Tensor, PolicyOutput]:
    """`policy`'s fused queries of `batch` (`feats`: its frozen backbone's features, or
    None) and its greedy forward pass on them: what PPO computes per step and minibatch."""
    fused = policy.encode(batch, feats)
    return fused, policy(batch, None, cfg_scale, ode_steps, fused)


def as_batch(observations: list[Observation] | Observation) -> Observation:
    """N observations as one batch: a list collated, a batched back end's batch as it is."""
    if isinstance(observations, Observation):
        return observations
    return Observation.collate(observations)


def flat_observations(rows: list[list[Observation]] | list[Observation]) -> Observation:
    """A rollout's T x N observations as one batch of T N, row t N + i = step t, env i."""
    return Observation.collate(
        [o for row in rows for o in ([row] if isinstance(row, Observation) else row)]
    )


# --- the rollout -----------------------------------------------------------------------------


class Rollout(NamedTuple):
    """One update's transitions, row t = step t, column i = env i ([T, N, ...] each)."""

    observations: list[list[Observation]] | list[Observation]
    """T lists of N observations (B = 1), the ones each action was taken from; T batches of
    N from a batched back end."""
    actions: Tensor  # [T, N, 2] int64
    log_probs: Tensor  # [T, N] log pi_old(a) of the scaled distribution
    values: Tensor  # [T, N]
    ref_logits_x: Tensor  # [T, N, Ax] the reference's (unscaled) logits
    ref_logits_y: Tensor  # [T, N, Ay]
    rewards: Tensor  # [T, N] shaped reward r_t
    env_rewards: Tensor  # [T, N] base reward r_env
    probe_terms: Tensor  # [T, N] max over K (0 where not probed)
    next_values: Tensor  # [T, N] V(s_{t+1}) (final observation where truncated)
    terminated: Tensor  # [T, N] bool
    truncated: Tensor  # [T, N] bool
    episode_returns: list[float]
    episode_lengths: list[int]
    image_features: Tensor | None = None
    """[T, N, C, F, Hf, Wf] the frozen backbone's features of `observations` (None: the
    backbone trains, or the config has none)."""
    probe_returns: Tensor | None = None
    """[T, N, K] the K candidates' probe returns behind `probe_terms` (None: no probing)."""
    candidate_diversity: Tensor | None = None
    """[T, N] mean pairwise endpoint distance of each probe's K candidates [m]."""


class UpdateStats(NamedTuple):
    """Means over the update's gradient steps (floats)."""

    policy_loss: float
    value_loss: float
    entropy: float
    kl_ref: float
    approx_kl: float
    clip_fraction: float
    kl_penalty: float
    kappa: float
    d_ema: float
    grad_norm: float
    gradient_steps: int
    early_stopped: bool


class PPOTrainer:
    """The policy, its frozen reference, the optimiser, the KL controller and the RNGs.

    Args:
        policy: The policy to train (its config's alpha_L is set to `rl.alpha_l`).
        backend: Where the rollouts come from.
        args: The run's settings.
        reference: The frozen KL reference (default: a copy of `policy` after the handover).
    """

    def __init__(
        self,
        policy: GSDrivePolicy,
        backend: RolloutBackend,
        args: Args,
        reference: GSDrivePolicy | None = None,
    ) -> None:
        if backend.num_envs != args.ppo.num_envs:
            raise ValueError(
                f'backend has {backend.num_envs} envs, ppo.num_envs is {args.ppo.num_envs}'
            )
        self.args = args
        self.policy = handover(policy, args.rl).eval()
        self.dist = distributed.info()
        if self.dist.world_size > 1:  # data-parallel: rank 0's weights, the same settings
            cfg = args.ppo
            distributed.check_same(
                ('num_envs', 'num_steps', 'minibatch_size', 'epochs', 'value_warmup_updates'),
                (
                    cfg.num_envs,
                    cfg.num_steps,
                    cfg.minibatch_size,
                    cfg.epochs,
                    cfg.value_warmup_updates,
                ),
                next(self.policy.parameters()).device,
            )
            distributed.broadcast_module(self.policy)
        self.reference = (
            copy.deepcopy(self.policy) if reference is None else handover(reference, args.rl)
        ).eval()
        for p in self.reference.parameters():
            p.requires_grad_(False)
        self.backend = backend
        self.device = next(self.policy.parameters()).device
        for name in FREEZE[args.rl.freeze]:
            module = getattr(self.policy, name)
            if module is not None:
                module.requires_grad_(False)
        self.frozen_backbone = (
            self.policy.backbone is not None and 'backbone' in FREEZE[args.rl.freeze]
        )
        """The backbone keeps its IL weights; its features are computed once per observation
        (`_image_features`) and reused by the reference and the update."""
        self.il_phase = ILPhase(self.policy, args.cycle, args.seed) if args.cycle.enabled else None
        """The cyclic loop's IL phases (None: PPO alone)."""
        self.value_norm = ReturnNorm() if args.rl.value_norm else None
        """The value targets' running statistics (None: raw returns)."""
        value_ids = {id(p) for p in self.policy.value_head.parameters()}
        lr = args.ppo.learning_rate
        # fused: one kernel over all parameters, the same update up to rounding and faster
        # (reports/rl/design_notes.md).
        self.optimizer = torch.optim.Adam(
            [
                {
                    'params': [
                        p
                        for p in self.policy.parameters()
                        if id(p) not in value_ids and p.requires_grad
                    ],
                    'lr': lr,
                },
                {
                    'params': list(self.policy.value_head.parameters()),
                    'lr': args.rl.value_learning_rate or lr,
                },
            ],
            fused=True,
        )
        self.kl = AdaptiveKL(args.kl)
        self.generators = {
            name: torch.Generator().manual_seed(args.seed * 3 + i)
            for i, name in enumerate(('actions', 'candidates', 'minibatches'))
        }
        self.update_index = 0
        self.obs: list[Observation] | None = None
        self.potential: Tensor | None = None
        """[N] float64 Phi of the envs' current states (`ProbeRewardConfig.variant`
        'potential'; None before the first probe)."""
        self._last_probe: tuple[Tensor, Tensor] | None = None
        """The last probe's [N, K] returns and [N] candidate diversity (diagnostics)."""
        self.policy_pass = (
            torch.compile(policy_pass, dynamic=False) if args.rl.compile_policy else policy_pass
        )
        """`policy_pass`, or it under torch.compile (`RLConfig.compile_policy`)."""
        self.sample_candidates = (
            torch.compile(self.policy.sample_candidates, dynamic=False)
            if args.rl.compile_policy
            else self.policy.sample_candidates
        )
        """The probe's candidates (`GSDrivePolicy.sample_candidates`, compiled likewise)."""
        self.timer = SectionTimer()
        """Wall time per part of collection and update (training.rl.timing); the back end
        times its renders into it too."""
        backend.timer = self.timer

    # --- collection -----------------------------------------------------------------------

    @torch.no_grad()
    def _image_features(self, batch: Observation) -> Tensor | None:
        """The frozen backbone's features of `batch` (None when the backbone trains or the
        config has none: `encode` then runs it itself)."""
        return self.policy.image_features(batch) if self.frozen_backbone else None

    def _forward(
        self, policy: GSDrivePolicy, batch: Observation, fused: Tensor | None = None
    ) -> Any:
        rl = self.args.rl
        return policy(batch, None, rl.cfg_scale, rl.ode_steps, fused)

    def _encoded_forward(
        self, policy: GSDrivePolicy, batch: Observation, feats: Tensor | None
    ) -> tuple[Tensor, Any]:
        """`policy`'s fused queries of `batch` and its forward pass on them, through
        `policy_pass` (compiled with `RLConfig.compile_policy`)."""
        rl = self.args.rl
        return self.policy_pass(policy, batch, feats, rl.cfg_scale, rl.ode_steps)

    def _probe_returns(
        self, batch: Observation, fused: Tensor | None = None
    ) -> Tensor:  # [N, K] float64
        """K candidates per env drawn from `batch` (the N current observations, `fused` their
        encoding when known), probed from the back end's current states."""
        rl, rw = self.args.rl, self.args.reward
        hi = (
            self.policy.cfg.flow.cfg_scale
            if rl.candidate_scale_max is None
            else rl.candidate_scale_max
        )
        with self.timer('candidates'):
            cand = self.sample_candidates(
                batch,
                rw.num_candidates,
                self.generators['candidates'],
                (rl.candidate_scale_min, hi),
                rl.ode_steps,
                rl.mode_rule,
                fused,
                rl.candidate_start_noise_m,
            )
        with self.timer('probe'):
            returns = self.backend.probe(cand.trajectories, rw.horizon, rw.gamma)
        self._last_probe = (returns, candidate_diversity(cand.trajectories).cpu())
        return returns

    @torch.no_grad()
    def shaped_reward(
        self, res: StepResult, batch: Observation | None = None, fused: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:  # [N], [N] f64
        """r_t of the transitions `res` reports, and their probe terms (max over K).

        The probe runs from the back end's current states, the ones the actions led to
        (s_{t+1}), with candidates drawn from `res.observations` (`batch`: them collated,
        `fused`: the policy's encoding of them, when the caller has them); transitions that
        ended the episode get no probe term (module docstring).
        """
        rl, rw = self.args.rl, self.args.reward
        n, k = res.reward.shape[0], rw.num_candidates
        live = ~(res.terminated | res.truncated)
        if rl.probe and batch is None:
            batch, fused = as_batch(res.observations), None
        if rw.variant == 'potential' and rl.probe:
            if self.potential is None:
                raise RuntimeError(
                    "variant 'potential' needs Phi of the states the actions "
                    'were taken in: `collect` probes them first'
                )
            # Every env: s_{t+1} where live, the new episode's first state where it ended.
            phi_next = probe_potential(self._probe_returns(batch, fused), rw, res.steps_left)
            shaping = potential_shaping(self.potential, phi_next, ~live, self.args.ppo.gamma)
            self.potential = phi_next
            return (
                rw.w_env * res.reward + rw.w_probe * shaping,
                torch.where(live, phi_next, torch.zeros_like(phi_next)),
            )
        if rl.probe and bool(live.any()):
            returns_k = self._probe_returns(batch, fused)
        else:
            returns_k = torch.zeros(n, k, dtype=torch.float64)
            rw = dataclasses.replace(rw, w_probe=0.0, w_probe_mean=0.0, variant='paper')
        mask = live[:, None].expand(n, k).contiguous()
        reward = probe_reward(
            res.reward, returns_k, rw, mask, torch.where(live, res.steps_left, 0)
        )
        best = torch.where(live, returns_k.amax(1), torch.zeros_like(res.reward))
        return reward, best

    @torch.no_grad()
    def collect(self) -> Rollout:
        """`num_steps` steps of every env with the current policy (sampled actions).

        Per step the policy encodes the new observations once, for its forward pass (the
        next action and V(s_{t+1})) and the probe's candidates; the frozen reference's
        logits are computed after the last step, for the whole rollout in one batch.
        """
        cfg, rl, timer = self.args.ppo, self.args.rl, self.timer
        if self.obs is None:
            with timer('env_step'):
                self.obs = self.backend.reset()
        n = cfg.num_envs
        rows: dict[str, list] = {
            key: []
            for key in (
                'obs',
                'actions',
                'logp',
                'values',
                'rewards',
                'r_env',
                'probe',
                'next_values',
                'terminated',
                'truncated',
                'probe_returns',
                'diversity',
            )
        }
        ep_returns: list[float] = []
        ep_lengths: list[int] = []
        obs = self.obs
        features: list[Tensor | None] = []
        with timer('policy_forward'):
            batch = as_batch(obs)
            feats = self._image_features(batch)
            fused, out = self._encoded_forward(self.policy, batch, feats)
        if self.args.reward.variant == 'potential' and rl.probe and self.potential is None:
            self.potential = probe_potential(
                self._probe_returns(batch, fused), self.args.reward, self.backend.steps_left()
            )
        for _ in range(cfg.num_steps):
            lx, ly = action_logits(out.logits_x, out.logits_y, rl.logit_scale)
            actions = sample_actions(lx, ly, self.generators['actions'])
            logp = pair_log_prob(lx, ly, actions[:, 0], actions[:, 1])
            with timer('env_step'):
                res = self.backend.step(actions.cpu())
            done = res.terminated | res.truncated
            with timer('policy_forward'):
                batch = as_batch(res.observations)
                next_feats = self._image_features(batch)
                fused, next_out = self._encoded_forward(self.policy, batch, next_feats)
                next_values = self._value(next_out.value)
                trunc = res.truncated.nonzero()[:, 0].tolist()
                if trunc:
                    finals = [res.final_observations[i] for i in trunc]
                    next_values[trunc] = self._value(
                        self._forward(self.policy, Observation.collate(finals)).value
                    )
                next_values[res.terminated.to(next_values.device)] = 0.0
            self._last_probe = None
            reward, best = self.shaped_reward(res, batch, fused)
            if self._last_probe is not None:
                rows['probe_returns'].append(self._last_probe[0])
                rows['diversity'].append(self._last_probe[1])
            for key, value in (
                ('obs', obs),
                ('actions', actions),
                ('logp', logp),
                ('values', self._value(out.value)),
                ('rewards', reward),
                ('r_env', res.reward),
                ('probe', best),
                ('next_values', next_values),
                ('terminated', res.terminated),
                ('truncated', res.truncated),
            ):
                rows[key].append(value)
            features.append(feats)
            for i in done.nonzero()[:, 0].tolist():
                ep_returns.append(float(res.episode_return[i]))
                ep_lengths.append(int(res.episode_length[i]))
            obs, out, feats = res.observations, next_out, next_feats
        self.obs = obs
        t = cfg.num_steps
        image_features = None if features[0] is None else torch.stack(features)
        with timer('reference_forward'):
            flat = flat_observations(rows['obs'])
            _, ref = self._encoded_forward(
                self.reference,
                flat,
                None if image_features is None else image_features.flatten(0, 1),
            )

        def stack(key: str, dtype: torch.dtype | None = None) -> Tensor:
            v = torch.stack([v.to(self.device) for v in rows[key]])
            return v if dtype is None else v.to(dtype)

        return Rollout(
            rows['obs'],
            stack('actions'),
            stack('logp'),
            stack('values'),
            ref.logits_x.view(t, n, -1),
            ref.logits_y.view(t, n, -1),
            stack('rewards', torch.float32),
            stack('r_env', torch.float32),
            stack('probe', torch.float32),
            stack('next_values'),
            stack('terminated'),
            stack('truncated'),
            ep_returns,
            ep_lengths,
            image_features,
            self._stacked(rows['probe_returns'], t),
            self._stacked(rows['diversity'], t),
        )

    @staticmethod
    def _stacked(items: list[Tensor], t: int) -> Tensor | None:
        """[T, ...] of one tensor a step, or None unless every step has one."""
        return torch.stack(items) if len(items) == t and t > 0 else None

    def _value(self, head_output: Tensor) -> Tensor:
        """V(s) from the value head's output (denormalised with `value_norm`)."""
        if self.value_norm is None:
            return head_output.clone()
        return self.value_norm.denormalise(head_output)

    def _value_targets(
        self,
        returns: Tensor,
        values_old: Tensor,
    ) -> tuple[Tensor, Tensor, float | None]:
        """The value loss's returns, old values and clip, on the value head's scale.

        With `value_norm`, this rollout's returns (every rank's) update the statistics
        first, which rescales the head (PopArt) without changing any value.
        """
        clip = self.args.ppo.value_clip
        norm = self.value_norm
        if norm is None:
            return returns, values_old, clip
        moments = torch.stack([returns.mean(), (returns**2).mean()]).double()
        first, second = distributed.all_mean(moments).tolist()
        norm.update(first, second, self.policy.value_head.mlp[-1])
        return (
            norm.normalise(returns),
            norm.normalise(values_old),
            None if clip is None else clip / norm.std,
        )

    # --- the update -----------------------------------------------------------------------

    def progress(self) -> float:
        """Training progress in [0, 1] (the entropy schedule's)."""
        total = self.args.schedule_updates or self.args.updates
        return min(1.0, self.update_index / max(1, total - 1))

    def update(self, ro: Rollout) -> UpdateStats:
        """The PPO epochs on one rollout (value head only during the warm-up)."""
        with self.timer('ppo_update'):
            return self._update(ro)

    def imitate(self) -> dict[str, float] | None:
        """The cyclic loop's IL phase, when one is due after the updates done so far.

        Returns:
            The phase's mean IL loss terms, or None (no phase now, or no cycle).
        """
        phase = self.il_phase
        if phase is None or not phase.due(self.update_index, self.args.ppo.value_warmup_updates):
            return None
        with self.timer('il_phase'):
            return phase.run()

    def _update(self, ro: Rollout) -> UpdateStats:
        cfg, rl = self.args.ppo, self.args.rl
        adv, ret = gae(
            ro.rewards,
            ro.values,
            ro.next_values,
            ro.terminated,
            ro.truncated,
            cfg.gamma,
            cfg.gae_lambda,
        )
        batched = isinstance(ro.observations[0], Observation)
        flat_obs = (
            flat_observations(ro.observations)
            if batched
            else [o for row in ro.observations for o in row]
        )
        adv, ret = adv.flatten(), ret.flatten()
        adv_n = distributed.normalise(adv, 1e-8)  # over every rank's rollout
        if rl.shuffle_advantages:  # the control: each action gets another's advantage
            perm = torch.randperm(adv_n.shape[0], generator=self.generators['minibatches'])
            adv_n = adv_n[perm.to(adv_n.device)]
        actions = ro.actions.flatten(0, 1)
        logp_old, v_old = ro.log_probs.flatten(), ro.values.flatten()
        v_target, v_old_t, v_clip = self._value_targets(ret, v_old)
        ref_x, ref_y = ro.ref_logits_x.flatten(0, 1), ro.ref_logits_y.flatten(0, 1)
        feats = None if ro.image_features is None else ro.image_features.flatten(0, 1)
        warmup = self.update_index < cfg.value_warmup_updates
        c2 = cfg.ent_coef(self.progress())
        params = (
            list(self.policy.value_head.parameters())
            if warmup
            else [p for p in self.policy.parameters() if p.requires_grad]
        )
        sums: dict[str, float] = {}
        steps, stopped = 0, False
        for _ in range(cfg.epochs):
            order = torch.randperm(cfg.batch_size, generator=self.generators['minibatches'])
            for start in range(0, cfg.batch_size, cfg.minibatch_size):
                idx = order[start : start + cfg.minibatch_size]
                obs = (
                    flat_obs.select(idx.to(self.device))
                    if batched
                    else Observation.collate([flat_obs[i] for i in idx.tolist()])
                )
                idx = idx.to(self.device)
                f = None if feats is None else feats[idx]
                stats: dict[str, Tensor | float] = {}
                if warmup:
                    with torch.no_grad():
                        fused = self.policy.encode(obs, f)
                    v = self.policy.value_head(pool_queries(fused))
                    loss = cfg.value_coef * value_loss(v, v_old_t[idx], v_target[idx], v_clip)
                    stats['value_loss'] = loss.detach() / max(cfg.value_coef, 1e-12)
                else:
                    fused, out = self._encoded_forward(self.policy, obs, f)
                    value = (
                        out.value
                        if rl.critic == 'shared'
                        else self.policy.value_head(pool_queries(fused.detach()))
                    )
                    lx, ly = action_logits(out.logits_x, out.logits_y, rl.logit_scale)
                    rx, ry = action_logits(ref_x[idx], ref_y[idx], rl.logit_scale)
                    ax, ay = actions[idx, 0], actions[idx, 1]
                    logp = pair_log_prob(lx, ly, ax, ay)
                    loss_pi, pstats = ppo_policy_loss(logp, logp_old[idx], adv_n[idx], cfg.clip)
                    loss_v = value_loss(value, v_old_t[idx], v_target[idx], v_clip)
                    ent = pair_entropy(lx, ly).mean()
                    d_ref = (
                        kl_to_reference(lx, ly, rx, ry, ax, ay)
                        if rl.kl_estimator == 'k3'
                        else categorical_pair_kl(lx, ly, rx.detach(), ry.detach()).mean()
                    )
                    term = self.kl.penalty(d_ref)
                    loss = loss_pi + cfg.value_coef * loss_v - c2 * ent + cfg.kl_coef * term.loss
                    stats.update(
                        policy_loss=loss_pi.detach(),
                        value_loss=loss_v.detach(),
                        entropy=ent.detach(),
                        kl_ref=d_ref.detach(),
                        approx_kl=pstats.approx_kl,
                        clip_fraction=pstats.clip_fraction,
                        kl_penalty=term.loss.detach(),
                    )
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if self.dist.world_size > 1:  # data-parallel: the ranks' mean gradient and
                    distributed.average_gradients(params)  # the scalars all ranks act on
                    stats.update(self._agreed(loss, stats))
                grad = torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                self.optimizer.step()
                stats['grad_norm'] = grad
                if not warmup:
                    self.kl.update(stats['kl_ref'])
                for key, value in stats.items():
                    sums[key] = sums.get(key, 0.0) + float(value)
                steps += 1
                loss_value = float(stats.get('loss', loss.detach()))
                if not math.isfinite(loss_value):
                    raise FloatingPointError(
                        f'PPO loss became {loss_value} at update {self.update_index}'
                    )
                if not warmup and self.kl.should_stop(stats['approx_kl']):
                    stopped = True
                    break
            if stopped:
                break
        self.update_index += 1
        mean = {key: value / steps for key, value in sums.items()}
        if self.dist.world_size > 1:  # the ranks' means (the same keys and steps on all)
            keys = sorted(mean)
            agreed = distributed.all_mean(
                torch.tensor([mean[k] for k in keys], dtype=torch.float64, device=self.device)
            )
            mean = dict(zip(keys, agreed.tolist(), strict=True))
        return UpdateStats(
            mean.get('policy_loss', 0.0),
            mean.get('value_loss', 0.0),
            mean.get('entropy', 0.0),
            mean.get('kl_ref', 0.0),
            mean.get('approx_kl', 0.0),
            mean.get('clip_fraction', 0.0),
            mean.get('kl_penalty', 0.0),
            self.kl.kappa,
            self.kl.d_ema,
            mean.get('grad_norm', 0.0),
            steps,
            stopped,
        )

    def _agreed(self, loss: Tensor, stats: dict[str, Tensor | float]) -> dict[str, Tensor]:
        """The minibatch scalars every rank acts on, as their means over the ranks: the KL
        to the reference (the controller's EMA), approx_kl (the early stop) and the loss
        (a non-finite one on any rank stops every rank)."""
        names = [k for k in ('kl_ref', 'approx_kl') if k in stats]
        local = torch.stack(
            [loss.detach().float()] + [torch.as_tensor(stats[k]).detach().float() for k in names]
        )
        agreed = distributed.all_mean(local.to(self.device))
        return dict(zip(['loss', *names], agreed.unbind(), strict=True))

    # --- checkpoints (training.rl.checkpointing) -----------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything but the policy's weights (those are the checkpoint's own)."""
        return checkpointing.trainer_state(self)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict`'s output (the policy and optimiser are loaded apart)."""
        checkpointing.load_trainer_state(self, state)

    def save(self, path: Path, rig: CameraRig | None, metadata: dict | None = None) -> None:
        """A policy checkpoint (`load_checkpoint` / the policy node read it) that also holds
        the optimiser and, in `metadata['rl']`, the trainer's state.

        Data-parallel: rank 0 writes it, rank r > 0 its `rank_state_dict` to
        `distributed.rank_path(path, r)`; every rank returns once all are written.
        """
        checkpointing.save(self, path, rig, metadata)

    def rank_state_dict(self) -> dict[str, Any]:
        """What only this rank has: its generators and back end (the rest is rank 0's)."""
        return checkpointing.rank_state(self)

    def load_rank_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `rank_state_dict`'s output, after `load_state_dict` of rank 0's state."""
        checkpointing.load_rank_state(self, state)


def update_scalars(trainer: PPOTrainer, rollout: Rollout, stats: UpdateStats) -> dict[str, float]:
    """One update's namespaced scalars: its `UpdateStats` (losses/ and charts/), the
    rollout's rewards and `diagnostics.rollout_diagnostics` (explained variance, returns,
    the probe's statistics)."""
    cfg = trainer.args.ppo
    values: dict[str, float] = {}
    for name, value in stats._asdict().items():
        space = 'losses' if name in LOSS_NAMES else 'charts'
        values[f'{space}/{name}'] = float(value)
    values['charts/reward_mean'] = float(rollout.rewards.mean())
    values['charts/env_reward_mean'] = float(rollout.env_rewards.mean())
    adv, ret = gae(
        rollout.rewards,
        rollout.values,
        rollout.next_values,
        rollout.terminated,
        rollout.truncated,
        cfg.gamma,
        cfg.gae_lambda,
    )
    values.update(rollout_diagnostics(rollout, adv, ret))
    if 'probe/term_mean' not in values:
        values['probe/term_mean'] = float(rollout.probe_terms.mean())
    return values


# --- presets ---------------------------------------------------------------------------------


def paper_preset() -> Args:
    """The paper's rollout (4 envs x 8 steps, minibatches of 4, 2 epochs) and the release's
    PPO settings (NOTES.md): the defaults of every config, kept for fidelity."""
    return Args(preset='paper')


def cpu_preset() -> Args:
    """PPO that can learn at CPU scale (issue 23), from the `tiny_state_map` config.

    Why each setting (reports/rl/val/README.md and reports/rl/long/README.md: with the
    paper's 32 samples an update, many samples clip, most updates stop early, and no variant
    leaves its IL start):
    - 512 samples an update (32 envs x 16 steps, one batched policy forward for the 32:
      `BackendConfig.batched`), advantages normalised over those 512, minibatches of 128,
      4 epochs: 16 Adam steps an update as the paper's rollout takes, each on 32x the data.
    - The critic does not train the encoder (`RLConfig.critic='detached'`): the value loss
      (reports/rl/long/README.md) otherwise dominates the shared encoder's gradient.
    - Candidates from different modes with noisy starts (`mode_rule='spread'`, 0.3 m) at
      guidance scales in [0, 2]: the paper's "K diverse trajectory candidates", not one
      mode at K scales.
    - Envs in groups of 8 sharing a scene (`BackendConfig.envs_per_scene`: 4 simulator
      calls a step for the 32 instead of up to 32; +14 % env-steps/s with the tiny state
      policy, measured here), their episodes started apart by the DAgger collection's reset
      noise (0.5 m, 0.1 rad, 1 m/s; evaluation starts on the log).
    - Value warm-up 10 updates (5,120 samples; the paper preset's 50 x 32 = 1,600).
    - Entropy weight 0.01 (constant), KL coefficient 1.0, logit scale 16 (the exploration
      temperature is 1 / 16): placeholders to be chosen on val (issue 23 item 7); the
      paper's 0.3 -> 0.1 entropy weight pushed the policy away from IL every step.
    - The policy's passes and the simulator's step under torch.compile
      (`RLConfig.compile_policy`, `BackendConfig.compile_step`): a minibatch's forward
      and backward 1.5x faster on this CPU (the update ~1.3x), a step of 16 envs 4x
      (reports/rl/tiny.md#throughput-session-16).
    """
    return Args(
        preset='cpu',
        config='tiny_state_map',
        init=None,
        ppo=PPOConfig(
            num_envs=32,
            num_steps=16,
            minibatch_size=128,
            epochs=4,
            ent_coef_start=0.01,
            ent_coef_end=0.01,
            value_warmup_updates=10,
        ),
        rl=RLConfig(
            critic='detached',
            mode_rule='spread',
            candidate_start_noise_m=0.3,
            candidate_scale_max=2.0,
            logit_scale=16.0,
            compile_policy=True,
        ),
        backend=BackendConfig(
            batched=True,
            compile_probe=True,
            compile_step=True,
            scene_count=200,
            max_cached_sims=200,
            envs_per_scene=8,
            reset_lateral_noise_m=0.5,
            reset_yaw_noise_rad=0.1,
            reset_speed_noise_mps=1.0,
        ),
    )


PRESETS = {'paper': paper_preset, 'cpu': cpu_preset}


def preset_args(name: str, **changes: Any) -> Args:
    """The named preset's settings (`PRESETS`), with `changes` replacing fields."""
    try:
        base = PRESETS[name]()
    except KeyError:
        raise ValueError(f'unknown preset {name!r}; choose from {sorted(PRESETS)}') from None
    return dataclasses.replace(base, **changes)


def handover(policy: GSDrivePolicy, rl: RLConfig) -> GSDrivePolicy:
    """The IL -> RL handover: alpha_L of the logit mix set to the RL value (in place)."""
    cfg = policy.cfg
    policy.cfg = dataclasses.replace(
        cfg, logits=dataclasses.replace(cfg.logits, alpha_l=rl.alpha_l)
    )
    return policy


def resume_trainer(
    path: Path,
    args: Args,
    backend: RolloutBackend | None = None,
) -> tuple[PPOTrainer, CameraRig | None]:
    """A trainer restored from `PPOTrainer.save`'s checkpoint, and the rig it was run with.

    Args:
        path: The checkpoint.
        args: The run's settings (those of the saved run, up to `updates`).
        backend: The environments (default: an `InProcessBackend` of `args.backend`); their
            states are replaced by the checkpoint's.
    """
    ck = checkpointing.read_checkpoint(path, args.device)
    if backend is None:
        backend = make_backend(args, ck.config, ck.rig)
    trainer = PPOTrainer(ck.policy, backend, args, copy.deepcopy(ck.policy))
    checkpointing.restore(trainer, ck, path)
    return trainer, ck.rig


# --- the run ---------------------------------------------------------------------------------


def make_backend(args: Args, policy_config: PolicyConfig, rig: CameraRig | None) -> RolloutBackend:
    """The back end `args.backend_kind` names."""
    if args.backend_kind == 'ros':
        return RosBackend(args.ros, policy_config, args.seed, args.device)
    cls = BatchedInProcessBackend if args.backend.batched else InProcessBackend
    return cls(args.backend, args.ppo.num_envs, policy_config, rig, args.seed, args.device)


def initial_policy(args: Args) -> tuple[GSDrivePolicy, CameraRig | None]:
    """The policy to start from (the IL checkpoint, or a fresh one) and its rig."""
    if args.init is not None:
        ck = load_checkpoint(args.init, args.device)
        policy, rig = ck.policy, ck.rig
    else:
        policy, rig = GSDrivePolicy(get_config(args.config), seed=args.seed), None
    policy = policy.to(args.device)
    cfg = policy.cfg
    if not cfg.use_images:
        return policy, None
    rig = (
        nuscenes_rig(cfg.image_width, cfg.image_height)
        if rig is None
        else rig.scaled(cfg.image_width, cfg.image_height)
    )
    return policy, rig


def train(
    args: Args, policy: GSDrivePolicy | None = None, backend: RolloutBackend | None = None
) -> Path:
    """Run PPO; returns the path of the last checkpoint.

    Args:
        args: The run's settings (`args.distributed`: this process is one of the learners
            torchrun started, or of the process group that already exists).
        policy: The policy to start from (default: `initial_policy(args)`); ignored when
            resuming. Data-parallel: rank 0's is broadcast.
        backend: The environments (default: `make_backend`'s, closed at the end); a given
            one is used as it is (seed it with `distributed.rank_seed`).
    """
    if not args.distributed:
        if distributed.launched_by_torchrun():
            raise ValueError(
                'launched by torchrun with WORLD_SIZE > 1 but without '
                '--distributed: every process would train alone into one out dir'
            )
        return _train(args, policy, backend)
    with distributed.process_group(args.device) as place:
        return _train(rank_args(args, place), policy, backend)


def rank_args(args: Args, place: distributed.DistInfo) -> Args:
    """Rank `place.rank`'s settings: its seed (`distributed.rank_seed`), its device
    (`distributed.rank_device`) and, for the ROS back end, its block of `num_envs`
    namespaces (`ros.namespaces` lists world_size x num_envs of them)."""
    changes: dict[str, Any] = {
        'seed': distributed.rank_seed(args.seed, place.rank),
        'device': distributed.rank_device(args.device, place.local_rank),
    }
    if args.backend_kind == 'ros':
        names, n = args.ros.namespaces, args.ppo.num_envs
        if len(names) != place.world_size * n:
            raise ValueError(
                f'ros.namespaces must hold world_size x num_envs = '
                f'{place.world_size} x {n} namespaces, got {len(names)}'
            )
        block = names[place.rank * n : (place.rank + 1) * n]
        changes['ros'] = dataclasses.replace(args.ros, namespaces=block)
    return dataclasses.replace(args, **changes)


def _train(args: Args, policy: GSDrivePolicy | None, backend: RolloutBackend | None) -> Path:
    """`train`'s loop, on this rank's settings (`rank_args`)."""
    owned = backend is None
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.resume is not None:
        trainer, rig = resume_trainer(args.resume, args, backend)
    else:
        rig = None
        if policy is None:
            policy, rig = initial_policy(args)
        elif policy.cfg.use_images:
            rig = nuscenes_rig(policy.cfg.image_width, policy.cfg.image_height)
        if backend is None:
            backend = make_backend(args, policy.cfg, rig)
        trainer = PPOTrainer(policy, backend, args)
    lead = trainer.dist.rank == 0  # data-parallel: rank 0 alone logs and shows progress
    try:
        args.out_dir.mkdir(parents=True, exist_ok=True)
        tb = SummaryWriter(str(args.out_dir / 'tb')) if lead else None
        meta = {
            'args': {k: str(v) for k, v in dataclasses.asdict(args).items()},
            'settings': args_to_dict(args),
        }
        last = args.out_dir / 'last.pt'
        t0 = time.monotonic()
        start = trainer.update_index
        scalars = ScalarLog(args.out_dir / 'scalars.json', start) if lead else None
        bar = tqdm(
            range(start, args.updates),
            initial=start,
            total=args.updates,
            desc=f'PPO {trainer.policy.cfg.name}',
            dynamic_ncols=True,
            disable=not (args.progress and lead),
        )
        for update in bar:
            t_collect = time.monotonic()
            rollout = trainer.collect()
            t_update = time.monotonic()
            stats = trainer.update(rollout)
            imitation = trainer.imitate()
            t_end = time.monotonic()
            step = update + 1
            if tb is not None:
                values = update_scalars(trainer, rollout, stats)
                values['charts/collect_s'] = t_update - t_collect
                values['charts/update_s'] = t_end - t_update
                values['charts/env_steps_per_s'] = args.ppo.batch_size / max(
                    t_end - t_collect, 1e-9
                )
                for name, value in (imitation or {}).items():
                    values[f'il_phase/{name}'] = value
                for name, value in values.items():
                    tb.add_scalar(name, value, step)
                scalars.add(step, values)
                scalars.write()
                for ret, length in zip(
                    rollout.episode_returns, rollout.episode_lengths, strict=True
                ):
                    tb.add_scalar('charts/episode_return', ret, step)
                    tb.add_scalar('charts/episode_length', length, step)
                bar.set_postfix(
                    r=f'{float(rollout.rewards.mean()):.2f}',
                    kl=f'{stats.kl_ref:.3f}',
                    v=f'{stats.value_loss:.2f}',
                )
            if step % args.checkpoint_every == 0 or step == args.updates:
                meta['wall_s'] = time.monotonic() - t0
                trainer.save(last, rig, meta)
                if step % args.checkpoint_every == 0:
                    trainer.save(args.out_dir / f'update_{step}.pt', rig, meta)
        if tb is not None:
            tb.close()
        if not last.exists():  # a resume with nothing left to do
            trainer.save(last, rig, meta)
    finally:
        close = getattr(trainer.backend, 'close', None)
        if owned and close is not None:
            close()  # the sim nodes a ROS back end started
    return last
