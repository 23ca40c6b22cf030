"""Do two independent rollouts from one checkpoint agree on the policy gradient?

    python -m training.rl.grad_cosine --checkpoint runs/ppo/last.pt --seeds 0 1 [--preset cpu]

The control of issue 23 beside the shuffled-advantage run: from the checkpoint's policy,
collect one rollout per seed (each its own back end, scene draws and action samples),
take the gradient of the PPO policy loss at the rollout's own policy (ratio 1, so the
clipped surrogate is -mean(A log pi(a)) with A the normalised GAE advantages) over the
trained parameters except the value head, and report the cosine between the two flat
gradients. Near 0: one rollout's gradient is mostly noise and PPO's steps wander; a
value well above 0 across seed pairs: the rollouts share a direction worth following.
Prints one JSON line: {"cosine": ..., "norms": [...], "samples": ...}.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import torch
import tyro
from torch import Tensor

from gsdrive_msgs_py.core import CameraRig
from gsdrive_policy.core.policy import GSDrivePolicy
from training.rl.ppo import (
    Args,
    PPOTrainer,
    Rollout,
    action_logits,
    flat_observations,
    initial_policy,
    make_backend,
    preset_args,
)
from training.rl.ppo_math import gae, pair_log_prob, ppo_policy_loss


def policy_gradient(trainer: PPOTrainer, rollout: Rollout) -> Tensor:  # [P] flat gradient
    """The gradient of the PPO policy loss on the whole `rollout` at the trainer's policy.

    Over the policy's trainable parameters except the value head; the optimiser is not
    stepped and the gradients are cleared again.
    """
    cfg, rl, policy = trainer.args.ppo, trainer.args.rl, trainer.policy
    adv, _ = gae(
        rollout.rewards,
        rollout.values,
        rollout.next_values,
        rollout.terminated,
        rollout.truncated,
        cfg.gamma,
        cfg.gae_lambda,
    )
    adv = adv.flatten()
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    value_ids = {id(p) for p in policy.value_head.parameters()}
    params = [p for p in policy.parameters() if p.requires_grad and id(p) not in value_ids]
    obs = flat_observations(rollout.observations)
    feats = None if rollout.image_features is None else rollout.image_features.flatten(0, 1)
    out = trainer._forward(policy, obs, policy.encode(obs, feats))
    lx, ly = action_logits(out.logits_x, out.logits_y, rl.logit_scale)
    actions = rollout.actions.flatten(0, 1)
    logp = pair_log_prob(lx, ly, actions[:, 0], actions[:, 1])
    loss, _ = ppo_policy_loss(logp, rollout.log_probs.flatten(), adv.to(logp.device), cfg.clip)
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    return torch.cat(
        [
            (torch.zeros_like(p) if g is None else g).flatten()
            for p, g in zip(params, grads, strict=True)
        ]
    )


def rollout_gradient(
    args: Args, policy: GSDrivePolicy, rig: CameraRig | None, seed: int
) -> Tensor:  # [P]
    """Collect one rollout at `seed` from a copy of `policy` and return its policy gradient."""
    run = dataclasses.replace(args, seed=seed)
    pol = copy.deepcopy(policy)
    backend = make_backend(run, pol.cfg, rig)
    trainer = PPOTrainer(pol, backend, run)
    return policy_gradient(trainer, trainer.collect())


def cosine(a: Tensor, b: Tensor) -> float:
    """Cosine of two flat vectors (0 where either is zero)."""
    x, y = a.double(), b.double()
    den = float(x.norm() * y.norm())
    return 0.0 if den == 0.0 else float((x @ y) / den)


@dataclass(frozen=True)
class CosineArgs:
    """The cosine between two rollouts' policy gradients from one checkpoint."""

    checkpoint: Path
    """A policy checkpoint (IL or PPO)."""
    seeds: tuple[int, int] = (0, 1)
    """The two rollouts' seeds (scene draws, action samples)."""
    preset: str = 'paper'
    """The trainer settings' preset (`training.rl.ppo.PRESETS`): rollout size, probing."""
    ppo_overrides: dict[str, int] = field(default_factory=dict)
    """PPOConfig fields to change (e.g. num_envs, num_steps)."""
    threads: int = 1


def main() -> None:
    opts = tyro.cli(CosineArgs)
    torch.set_num_threads(opts.threads)
    base = preset_args(opts.preset, init=opts.checkpoint, progress=False)
    base = dataclasses.replace(base, ppo=dataclasses.replace(base.ppo, **opts.ppo_overrides))
    policy, rig = initial_policy(base)
    g = [rollout_gradient(base, policy, rig, s) for s in opts.seeds]
    row = {
        'cosine': cosine(*g),
        'norms': [float(x.norm()) for x in g],
        'samples': base.ppo.batch_size,
        'seeds': list(opts.seeds),
    }
    print(json.dumps(row))  # noqa: T201 (CLI output)


if __name__ == '__main__':
    main()
