"""Count the policy's FLOPs per env-step of RL, per config (issue 23's `tiny` beside `small`).

    python bench/policy_flops.py --out reports/bench/policy_flops.json [--configs small tiny]

torch's `FlopCounterMode` (attention's fused fast path off, so its matmuls are counted)
on a batch of 16 synthetic observations with 12 detections, divided by 16:
- `act`: the rollout forward (guidance scale 1: the conditional branch only);
- `candidates`: K = 5 probe candidates from the encoded observation, guidance scales in
  [0, 2] (both CFG branches), as the trainer draws them;
- `reference`: the frozen reference's forward (as `act`);
- `train_sample`: forward + backward of one sample of a PPO minibatch (action logits and
  value);
- `per_env_step.<epochs>`: act + candidates + reference + epochs x train_sample, the
  network's arithmetic per collected transition at 2 epochs (the `paper` preset) and 4
  (`cpu`). Counts are deterministic (no timing), so the load of the machine does not enter.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from gsdrive_policy.core.config import get_config
from gsdrive_policy.core.observation import synthetic_observation
from gsdrive_policy.core.policy import GSDrivePolicy

B, K = 16, 5


def count(fn) -> float:
    with FlopCounterMode(display=False) as c:
        fn()
    return c.get_total_flops() / B / 1e9


def config_flops(name: str) -> dict:
    cfg = get_config(name)
    policy = GSDrivePolicy(cfg, seed=0).eval()
    obs = synthetic_observation(cfg, B, 12, torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        act = count(lambda: policy(obs, None, 1.0))
        fused = policy.encode(obs)
        cand = count(lambda: policy.sample_candidates(obs, K, g, (0.0, 2.0), fused=fused))

    def train_step() -> None:
        out = policy(obs, None, 1.0)
        loss = (
            out.logits_x.logsumexp(-1).sum()
            + out.logits_y.logsumexp(-1).sum()
            + out.value.square().sum()
        )
        loss.backward()

    train = count(train_step)
    return {
        'config': name,
        'parameters': policy.num_parameters(),
        'gflop': {
            'act': round(act, 4),
            'candidates': round(cand, 4),
            'reference': round(act, 4),
            'train_sample': round(train, 4),
        },
        'per_env_step_gflop': {str(e): round(2 * act + cand + e * train, 4) for e in (2, 4)},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, required=True)
    parser.add_argument(
        '--configs',
        nargs='+',
        default=['small', 'image_free', 'tiny', 'tiny_state', 'tiny_map', 'tiny_state_map'],
    )
    opts = parser.parse_args()
    torch.backends.mha.set_fastpath_enabled(False)
    out = {'batch': B, 'num_candidates': K, 'configs': {n: config_flops(n) for n in opts.configs}}
    opts.out.parent.mkdir(parents=True, exist_ok=True)
    opts.out.write_text(json.dumps(out, indent=2) + '\n')
    print(json.dumps(out, indent=2))  # noqa: T201 (bench output)


if __name__ == '__main__':
    main()
