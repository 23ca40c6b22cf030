"""Per-update diagnostics of the RL stage: does PPO learn, and what does the probe add?

    diag = rollout_diagnostics(rollout, advantages, returns)   # dict of floats
    log = ScalarLog(out_dir / 'scalars.json'); log.add(update, {**stats, **diag}); log.write()

Pure functions of a rollout's tensors (tests/training/test_ppo_diagnostics.py computes
them on a hand-made rollout). What each says (issue 23):

- `charts/explained_variance`: 1 - Var(R - V) / Var(R) over the rollout, with R the GAE
  returns and V the values the rollout was collected with: 1 a perfect critic, 0 one no
  better than the mean, < 0 worse (advantages then are mostly the critic's error).
- `charts/return_mean`: the mean undiscounted return of the episodes that ended in the
  rollout (NaN where none did); `charts/gae_return_mean` the mean GAE return target.
- `probe/term_mean`, `probe/term_std`: the probe term (max over K of the probe returns)
  over the live transitions.
- `probe/var_across_actions`: the variance of that term over the rollout's live
  transitions, each the state one sampled action led to: the spread that can credit one
  action over another. `probe/var_across_candidates`: the variance of the K returns within
  one probe, averaged over the transitions: the spread the max over K chooses from. A
  probe whose candidates are near-duplicates has the second near 0, and its max is then a
  noisy second value estimate, not a choice.
- `probe/corr_next_value`: Pearson correlation of the probe term with V(s_{t+1}) over the
  live transitions: near 1, the probe tells the critic nothing new.
- `probe/candidate_diversity_m`: mean pairwise distance of the K candidates' endpoints [m]
  (`candidate_diversity`), averaged over the probes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch
from torch import Tensor


def candidate_diversity(
    trajectories: Tensor,  # [B, K, T, 2] candidates [m]
) -> Tensor:  # [B] mean pairwise endpoint distance [m]
    """Mean distance between the endpoints of every pair of a probe's K candidates (0 for
    K = 1)."""
    if trajectories.ndim != 4 or trajectories.shape[-1] != 2:
        raise ValueError(f'trajectories must be [B, K, T, 2], got {list(trajectories.shape)}')
    b, k = trajectories.shape[:2]
    if k < 2:
        return trajectories.new_zeros(b)
    end = trajectories[:, :, -1].double()  # [B, K, 2]
    d = torch.cdist(end, end)  # [B, K, K]
    return (d.sum((1, 2)) / (k * (k - 1))).to(trajectories.dtype)


def explained_variance(values: Tensor, returns: Tensor) -> float:
    """1 - Var(returns - values) / Var(returns) over all elements (NaN when Var = 0)."""
    v, r = values.double().flatten(), returns.double().flatten()
    var = float(r.var(unbiased=False))
    if var == 0.0 or r.numel() < 2:
        return math.nan
    return 1.0 - float((r - v).var(unbiased=False)) / var


def pearson(x: Tensor, y: Tensor) -> float:
    """Pearson correlation of two equal-sized tensors (NaN if either is constant)."""
    a, b = x.double().flatten(), y.double().flatten()
    if a.numel() != b.numel():
        raise ValueError(f'pearson needs equal sizes, got {a.numel()} and {b.numel()}')
    a, b = a - a.mean(), b - b.mean()
    den = float(a.norm() * b.norm())
    return math.nan if den == 0.0 else float((a * b).sum()) / den


def probe_stats(
    returns_k: Tensor,  # [T, N, K] probe returns of each transition
    live: Tensor,  # [T, N] bool, transitions that got a probe term
    next_values: Tensor,  # [T, N] V(s_{t+1})
) -> dict[str, float]:
    """The probe's diagnostics (module docstring) over the live transitions."""
    if returns_k.ndim != 3 or live.shape != returns_k.shape[:2] or next_values.shape != live.shape:
        raise ValueError(
            f'probe_stats needs [T, N, K], [T, N], [T, N]; got '
            f'{list(returns_k.shape)}, {list(live.shape)}, '
            f'{list(next_values.shape)}'
        )
    nan = math.nan
    r = returns_k.double()[live]  # [L, K]
    if r.shape[0] == 0:
        return {
            'term_mean': nan,
            'term_std': nan,
            'var_across_actions': nan,
            'var_across_candidates': nan,
            'corr_next_value': nan,
        }
    term = r.amax(1)  # [L]
    k = r.shape[1]
    return {
        'term_mean': float(term.mean()),
        'term_std': float(term.std(unbiased=False)),
        'var_across_actions': float(term.var(unbiased=False)),
        'var_across_candidates': float(r.var(1, unbiased=False).mean()) if k > 1 else 0.0,
        'corr_next_value': pearson(term, next_values.double()[live]),
    }


def rollout_diagnostics(
    rollout: Any,
    advantages: Tensor,
    returns: Tensor,
) -> dict[str, float]:
    """Namespaced scalars of one rollout (module docstring).

    Args:
        rollout: A `training.rl.ppo.Rollout` (any object with its fields).
        advantages: [T, N] GAE advantages of it.
        returns: [T, N] GAE returns (advantages + values).
    """
    out = {
        'charts/explained_variance': explained_variance(rollout.values, returns),
        'charts/gae_return_mean': float(returns.double().mean()),
        'charts/advantage_std': float(advantages.double().std(unbiased=False)),
        'charts/return_mean': (
            sum(rollout.episode_returns) / len(rollout.episode_returns)
            if rollout.episode_returns
            else math.nan
        ),
        'charts/episodes': float(len(rollout.episode_returns)),
    }
    if rollout.probe_returns is not None:
        live = ~(rollout.terminated | rollout.truncated)
        for key, value in probe_stats(
            rollout.probe_returns, live.cpu(), rollout.next_values.cpu()
        ).items():
            out[f'probe/{key}'] = value
    if rollout.candidate_diversity is not None:
        out['probe/candidate_diversity_m'] = float(rollout.candidate_diversity.double().mean())
    return out


class ScalarLog:
    """Every update's scalars, kept as {name: [[update, value], ...]} in one JSON file.

    Args:
        path: The `scalars.json` (read back when it exists, so a resumed run appends to it;
            entries past the update it resumes from are dropped).
        start: The update the run starts from.
    """

    def __init__(self, path: Path, start: int = 0) -> None:
        self.path = path
        self.scalars: dict[str, list[list[float]]] = {}
        if path.exists():
            saved = json.loads(path.read_text())['scalars']
            self.scalars = {k: [e for e in v if e[0] <= start] for k, v in saved.items()}

    def add(self, update: int, values: dict[str, float]) -> None:
        """The scalars of `update` (NaN is written as null)."""
        for name, value in values.items():
            v = float(value)
            self.scalars.setdefault(name, []).append([update, v if math.isfinite(v) else None])

    def write(self) -> None:
        tmp = self.path.with_name(self.path.name + '.tmp')
        tmp.write_text(json.dumps({'scalars': self.scalars}) + '\n')
        tmp.replace(self.path)
