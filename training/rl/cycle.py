"""The cyclic IL <-> RL loop: imitation phases between PPO updates (`ppo.Args.cycle`).

The paper closes GSDrive with "a cyclic hybrid IL-RL training loop, where IL supplies
structured future priors and RL provides interactive feedback"; it gives no schedule. Ours:
after every `CycleConfig.every` PPO updates (once the value warm-up is over), `steps`
gradient steps of the IL loss (`il_loss`, the IL stage's: focal mode loss, flow-matching
MSE and velocity, and the anchor CE at `w_action`) on expert samples of the training
split's episode MCAPs, the same files and sample builder as `training.il`. Off by default
(`episodes` None): the methods table's runs are PPO alone.

Why: PPO trains the flow head only through the anchor logits built from its trajectories,
and on validation RL moves the trajectories away from the expert futures (top-mode ADE
0.45 -> 0.74 m with probing, reports/rl). GSDrive's probe candidates are those
trajectories, so the probe term scores worse futures the longer RL runs; the IL phases hold
them (and, through the CE, the actions) near the demonstrations.

Details:
- What trains: every parameter RL trains (`RLConfig.freeze` holds), minus the value head
  (no IL term reaches it), with an Adam of its own (`learning_rate`, constant): the PPO
  optimiser's moments belong to the policy-gradient objective.
- The network stays in eval mode, as in collection and update (BatchNorm keeps the IL
  running statistics), and the logits use the RL alpha_L (the policy's config after the
  handover).
- Randomness: one torch Generator (sample order, flow times, condition dropout), seeded
  from the run's seed and saved with the optimiser in the trainer's checkpoint, so
  `--resume` stays bit-for-bit.
- Data-parallel: each rank draws its own batch (its generator is seeded from its rank
  seed) and the gradients are averaged over the ranks before the clip, as in the update.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from gsdrive_msgs_py.core.checks import require_finite
from gsdrive_policy.core.clusters import assign_modes
from gsdrive_policy.core.losses import ILLossConfig
from gsdrive_policy.core.policy import GSDrivePolicy
from training.data import load_samples
from training.il import Batches, dataset_config, episode_files, il_step
from training.rl import distributed

# Keeps the IL phase's stream apart from the trainer's three (seeded seed * 3 + 0..2).
SEED_OFFSET = 1_000_003


@dataclass(frozen=True)
class CycleConfig:
    """Imitation phases between PPO updates (module docstring).

    Attributes:
        episodes: Directory of the training split's episode MCAPs (None: no IL phases).
        every: An IL phase after every this many PPO updates (past the value warm-up).
        steps: IL gradient steps per phase.
        batch_size: Expert samples per IL step.
        learning_rate: Adam learning rate of the IL phases (constant).
        w_action: Weight of the anchor CE in the phases' IL loss (the IL stage: 0.3).
        grad_clip: Gradient norm clip of an IL step (the IL stage's 5).
        max_episodes: Use at most this many episode files (0: all).
    """

    episodes: Path | None = None
    every: int = 10
    steps: int = 10
    batch_size: int = 32
    learning_rate: float = 1e-4
    w_action: float = 0.3
    grad_clip: float = 5.0
    max_episodes: int = 0

    def __post_init__(self) -> None:
        if self.every < 1 or self.steps < 1 or self.batch_size < 1 or self.max_episodes < 0:
            raise ValueError(
                f'CycleConfig needs every, steps, batch_size >= 1 and '
                f'max_episodes >= 0, got {self.every}, {self.steps}, '
                f'{self.batch_size}, {self.max_episodes}'
            )
        require_finite(self, ('learning_rate', 'grad_clip'), positive=True)
        require_finite(self, ('w_action',), positive=False)

    @property
    def enabled(self) -> bool:
        return self.episodes is not None


class ILPhase:
    """The expert samples, the optimiser and the generator of the IL phases.

    Args:
        policy: The policy RL trains (its trainable parameters are already chosen).
        config: The phases' settings (`config.episodes` must be set).
        seed: The run's (rank's) seed.
    """

    def __init__(self, policy: GSDrivePolicy, config: CycleConfig, seed: int) -> None:
        if config.episodes is None:
            raise ValueError('CycleConfig.episodes is None: no IL phases to run')
        self.policy, self.config = policy, config
        device = next(policy.parameters()).device
        files = episode_files(Path(config.episodes), config.max_episodes)
        self.data = Batches(load_samples(files, dataset_config(policy.cfg)), policy.cfg, device)
        self.labels = assign_modes(self.data.gt, policy.centers)
        self.params = [
            p
            for name, p in policy.named_parameters()
            if p.requires_grad and not name.startswith('value_head.')
        ]
        self.optimizer = torch.optim.Adam(self.params, lr=config.learning_rate, fused=True)
        self.loss_config = ILLossConfig(w_action=config.w_action)
        self.generator = torch.Generator().manual_seed(seed * 3 + SEED_OFFSET)
        self.episode_count = len(files)

    def due(self, updates_done: int, warmup_updates: int) -> bool:
        """Whether an IL phase follows the `updates_done`-th PPO update."""
        return updates_done > warmup_updates and updates_done % self.config.every == 0

    def run(self) -> dict[str, float]:
        """One phase: `steps` IL gradient steps. Returns the mean of each loss term."""
        sums: dict[str, float] = {}
        world = distributed.info().world_size
        average = None if world == 1 else (lambda: distributed.average_gradients(self.params))
        for _ in range(self.config.steps):
            loss, _ = il_step(
                self.policy,
                self.data,
                self.labels,
                self.generator,
                self.config.batch_size,
                self.loss_config,
                self.optimizer,
                self.params,
                self.config.grad_clip,
                average,
            )
            terms = {name: float(value.detach()) for name, value in loss._asdict().items()}
            if not math.isfinite(terms['total']):
                raise FloatingPointError(f'IL phase loss became {terms["total"]}')
            for name, value in terms.items():
                sums[name] = sums.get(name, 0.0) + value
        return {name: value / self.config.steps for name, value in sums.items()}

    def state_dict(self) -> dict[str, Any]:
        return {'optimizer': self.optimizer.state_dict(), 'generator': self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state['optimizer'])
        self.generator.set_state(state['generator'])
