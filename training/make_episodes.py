"""Record expert episodes of procedural scenarios to MCAP, one file per scenario seed.

    python -m training.make_episodes --split train --count 100 --out data/episodes/train
    python -m training.make_episodes --split test --count 30 --out data/episodes/test

Seeds come from the scenario splits (`gsdrive_sim.core.scenario.split_seeds`: train
[0, 600), val [20000, 20200), test [10000, 10200), and the hazard scenes' hazard_train
[30000, 30600), hazard_val [40000, 40200), hazard_test [50000, 50200)), so the splits never
share a scene.
Files that already exist are kept (rerunning resumes), and a summary JSON lists every
episode's steps, outcome and wall time.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from gsdrive_sim.core.scenario import split_seeds
from gsdrive_sim.core.sim import SimConfig
from gsdrive_sim.ros.record_scenario import record_scenario

log = logging.getLogger('training.make_episodes')


@dataclass(frozen=True)
class Args:
    """Record the expert episodes of a split."""

    out: Path
    """Directory for `seed_<n>.mcap` files and `episodes.json`."""
    split: Literal['train', 'val', 'test', 'hazard_train', 'hazard_val', 'hazard_test'] = 'train'
    """Scenario split (the hazard splits: `gsdrive_sim.core.hazard`)."""
    count: int = 100
    """Number of scenarios, the first seeds of the split."""
    width: int = 224
    """Camera image width [px] (the policy resizes; 448 is the sim node default)."""
    height: int = 128
    n_gaussians: int | None = None
    """Scene Gaussian budget (None: the scenario config's)."""
    backend: str = 'auto'
    device: str = 'cpu'


def make_episodes(args: Args) -> list[dict]:
    seeds = list(split_seeds(args.split))[: args.count]
    if len(seeds) < args.count:
        raise ValueError(f'split {args.split!r} has only {len(seeds)} seeds')
    args.out.mkdir(parents=True, exist_ok=True)
    summary_path = args.out / 'episodes.json'
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    for seed in seeds:
        path = args.out / f'seed_{seed}.mcap'
        if path.exists() and str(seed) in summary:
            continue
        res = record_scenario(
            seed,
            path,
            args.width,
            args.height,
            sim_config=SimConfig(scene_n_gaussians=args.n_gaussians),
            device=args.device,
            backend=args.backend,
        )
        summary[str(seed)] = {
            'file': path.name,
            'steps': res.steps,
            'outcome': res.outcome,
            'wall_s': round(res.wall_s, 2),
        }
        summary_path.write_text(json.dumps(summary, indent=1) + '\n')
        log.info('seed %d: %d steps, %s, %.1f s', seed, res.steps, res.outcome, res.wall_s)
    return [summary[str(s)] for s in seeds]


def main() -> None:
    logging.basicConfig(level=logging.INFO, format='%(message)s')
    episodes = make_episodes(tyro.cli(Args))
    total = sum(e['wall_s'] for e in episodes)
    log.info(
        '%d episodes, %d steps, %.0f s of recording',
        len(episodes),
        sum(e['steps'] for e in episodes),
        total,
    )


if __name__ == '__main__':
    main()
