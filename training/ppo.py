"""PPO with multi-mode trajectory probing (the RL stage): `python -m training.ppo --help`.

    python -m training.ppo --out-dir runs/ppo_small --updates 200
    python -m training.ppo --out-dir runs/ppo_small --updates 400 --resume runs/ppo_small/last.pt
    python -m training.ppo --init None --config image_free --out-dir runs/ppo_state

The trainer is `training.rl.ppo` (its docstring says what it decides and why).
"""

from __future__ import annotations

import logging
import os

import tyro

from training.rl.ppo import Args, train


def main() -> None:
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    last = train(tyro.cli(Args))
    if int(os.environ.get('RANK', '0')) == 0:  # under torchrun: one line, not one per rank
        print(last)  # noqa: T201 (CLI output)


if __name__ == '__main__':
    main()
