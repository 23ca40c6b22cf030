"""PPO with multi-mode trajectory probing (the RL stage): `python -m training.ppo --help`.

    python -m training.ppo --out-dir runs/ppo_small --updates 200
    python -m training.ppo --out-dir runs/ppo_small --updates 400 --resume runs/ppo_small/last.pt
    python -m training.ppo --init None --config image_free --out-dir runs/ppo_state
    python -m training.ppo --preset cpu --init runs/dagger/policy.pt --out-dir runs/ppo_cpu

`--preset` (first, 'paper' by default) picks the defaults the other flags change
(`training.rl.ppo.PRESETS`: 'paper' = the paper's 4 x 8 rollout, 'cpu' = issue 23's).

The trainer is `training.rl.ppo` (its docstring says what it decides and why).
"""

from __future__ import annotations

import argparse
import logging
import os

import tyro

from training.rl.ppo import PRESETS, Args, preset_args, train


def main() -> None:
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument('--preset', choices=sorted(PRESETS), default='paper')
    known, rest = pre.parse_known_args()
    last = train(tyro.cli(Args, default=preset_args(known.preset), args=rest))
    if int(os.environ.get('RANK', '0')) == 0:  # under torchrun: one line, not one per rank
        print(last)  # noqa: T201 (CLI output)


if __name__ == '__main__':
    main()
