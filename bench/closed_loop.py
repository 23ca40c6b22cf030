"""Is the closed loop well posed? The reference drivers on the validation split.

    python bench/closed_loop.py --out artifacts/bench/closed_loop.json [--count 50]

Render-free: the rule-based expert (continuous waypoints), the expert snapped to its
nearest anchor pair of the default grid (the best a policy of this action space can do by
imitating it), the same on the authors' release grid with the release's dead-beat
controller (the fidelity row), constant-velocity lane keeping and standing still, each on
the first `count` validation scenes in both agent modes (log replay and reactive). The JSON
has, over both modes:

- `expert_sr`, `snapped_expert_sr`: success rates (route completed, no collision, no
  off-road, no time-out);
- `expert_comfortable_fraction`, `snapped_expert_comfortable_fraction`: episodes within
  nuPlan's comfort thresholds;
- `stop_return_ratio`: standing still's mean return over the expert's, averaged over the
  two agent modes (each mode's ratio is there too);
- per method and mode, every metric of `training.driving_metrics.aggregate`;
- `hazard_expert_sr`, `hazard_cv_sr`: the privileged planner's (`gsdrive_sim.core.expert`,
  the expert that plans from any state) and constant velocity's success rates on the first
  `hazard_count` hazard validation scenes (`gsdrive_sim.core.hazard`), both agent modes
  (the family promises >= 0.98 and <= 0.5), `hazard_log_expert_sr` the log expert's, and
  `hazard_sr_by_kind` per hazard kind;
- `perturbed_expert_sr`: the planner's success rate from perturbed starts
  (`gsdrive_sim.core.perturb.draw_start_perturbations`: lateral up to 2 m, heading up to
  0.3 rad, speed -50 % to +30 %, up to 3 steps ahead of or behind the log; starts that would
  overlap something are shrunk), `perturbed_draws` per validation scene and agent mode, and
  `perturbed_outcomes` (counts per outcome).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gsdrive_msgs_py.core import RELEASE_ANCHOR_GRID
from gsdrive_sim.core.drive import planner_driver, run_episodes, snapped_driver
from gsdrive_sim.core.dynamics import DynamicsConfig
from gsdrive_sim.core.perturb import draw_start_perturbations
from gsdrive_sim.core.scenario import cached_scenario, split_seeds
from gsdrive_sim.core.sim import SimConfig, Simulator
from training.closed_loop import REFERENCE_DRIVERS, evaluate_methods, markdown_table, summarise


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, required=True)
    parser.add_argument('--count', type=int, default=50, help='validation scenes')
    parser.add_argument('--split', default='val')
    parser.add_argument('--hazard-count', type=int, default=50, help='hazard_val scenes')
    parser.add_argument(
        '--perturbed-draws',
        type=int,
        default=2,
        help='perturbed starts per validation scene and agent mode',
    )
    args = parser.parse_args()
    seeds = list(split_seeds(args.split))[: args.count]
    t0 = time.perf_counter()
    config = SimConfig()
    results = evaluate_methods(REFERENCE_DRIVERS, seeds, (False, True), config, progress=True)
    release = dataclasses.replace(
        config, anchor_grid=RELEASE_ANCHOR_GRID, dynamics=DynamicsConfig(controller='position')
    )
    results += evaluate_methods(
        {'snapped_expert_release': snapped_driver}, seeds, (False, True), release, progress=True
    )
    summary = summarise(results)
    hazard_seeds = list(split_seeds('hazard_val'))[: args.hazard_count]
    hazard = evaluate_methods(
        {m: REFERENCE_DRIVERS[m] for m in ('planner', 'expert', 'constant_velocity')},
        hazard_seeds,
        (False, True),
        config,
        progress=True,
    )
    hazard_summary = summarise(hazard)
    by_kind: dict = {}
    for r in hazard:
        kind = cached_scenario(r.scene_seed).hazard
        by_kind.setdefault(r.method, {}).setdefault(kind, []).append(bool(r.metrics.success))

    perturbed: dict[str, int] = {}
    for seed in tqdm(seeds, desc='perturbed starts'):
        for reactive in (False, True):
            sim = Simulator(
                cached_scenario(seed), dataclasses.replace(config, reactive_agents=reactive)
            )
            draws = draw_start_perturbations(
                args.perturbed_draws, np.random.default_rng([seed, int(reactive)])
            )
            for trace in run_episodes(
                sim, planner_driver, range(args.perturbed_draws), start=draws
            ):
                perturbed[trace.outcome] = perturbed.get(trace.outcome, 0) + 1

    def mean_return(method: str, reactive: bool) -> float:
        return float(
            np.mean(
                [
                    r.trace.episode_return
                    for r in results
                    if r.method == method and r.reactive == reactive
                ]
            )
        )

    ratios = {
        ('reactive' if r else 'log_replay'): mean_return('stop', r) / mean_return('expert', r)
        for r in (False, True)
    }
    out = {
        'split': args.split,
        'scenes': len(seeds),
        'modes': ['log_replay', 'reactive'],
        'grid_hash': config.anchor_grid.hash,
        'expert_sr': summary['expert']['all']['success_rate'],
        'snapped_expert_sr': summary['snapped_expert']['all']['success_rate'],
        'expert_comfortable_fraction': summary['expert']['all']['comfortable_fraction'],
        'snapped_expert_comfortable_fraction': summary['snapped_expert']['all'][
            'comfortable_fraction'
        ],
        'stop_return_ratio': float(np.mean(list(ratios.values()))),
        'stop_return_ratio_by_mode': ratios,
        'release_grid_snapped_expert_sr': summary['snapped_expert_release']['all']['success_rate'],
        'release_grid_snapped_expert_comfortable_fraction': summary['snapped_expert_release'][
            'all'
        ]['comfortable_fraction'],
        'mean_return': {
            m: {mode: mean_return(m, mode == 'reactive') for mode in ('log_replay', 'reactive')}
            for m in summary
        },
        'hazard_scenes': len(hazard_seeds),
        'hazard_expert_sr': hazard_summary['planner']['all']['success_rate'],
        'hazard_log_expert_sr': hazard_summary['expert']['all']['success_rate'],
        'hazard_cv_sr': hazard_summary['constant_velocity']['all']['success_rate'],
        'hazard_sr_by_kind': {
            m: {k: float(np.mean(v)) for k, v in kinds.items()} for m, kinds in by_kind.items()
        },
        'perturbed_expert_sr': perturbed.get('route_complete', 0) / sum(perturbed.values()),
        'perturbed_draws': args.perturbed_draws,
        'perturbed_outcomes': perturbed,
        'planner_sr': summary['planner']['all']['success_rate'],
        'wall_s': round(time.perf_counter() - t0, 1),
        'summary': summary,
        'hazard_summary': hazard_summary,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + '\n')
    print(markdown_table(summary))  # noqa: T201 (benchmark output)
    print(
        json.dumps(
            {
                k: v
                for k, v in out.items()  # noqa: T201
                if k not in ('summary', 'hazard_summary', 'mean_return')
            },
            indent=1,
        )
    )


if __name__ == '__main__':
    main()
