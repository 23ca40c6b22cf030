"""Are the hazard scenes solvable, and hard for a myopic driver? SR per hazard kind.

    python -m training.hazard_check --split hazard_val --count 200 \
        --out artifacts/hazard/hazard_val.json

Drives every seed of a hazard split (`gsdrive_sim.core.hazard`) with each driver in both
agent modes (log replay and reactive IDM agents), render-free, one episode per scene and
mode, and reports the success rate (the episode ended by completing the route: no
collision, no off-road, no time-out) per driver, agent mode and hazard kind, the outcome
counts, and the scenario generation time. The family's promise is expert SR >= 0.98 and
constant-velocity SR <= 0.5.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import tyro

from gsdrive_sim.core import drive
from gsdrive_sim.core.drive import Driver, constant_velocity_driver, expert_driver, run_episodes
from gsdrive_sim.core.hazard import HAZARD_KINDS
from gsdrive_sim.core.scenario import ScenarioConfig, cached_scenario, split_seeds
from gsdrive_sim.core.sim import SimConfig, Simulator

# The drivers the check runs by default (the planner when drive.py has one).
DEFAULT_DRIVERS: dict[str, Driver] = {
    'expert': expert_driver,
    'constant_velocity': constant_velocity_driver,
}
if hasattr(drive, 'planner_driver'):
    DEFAULT_DRIVERS['planner'] = drive.planner_driver

MODES = ('log_replay', 'reactive')


def hazard_check(
    seeds: Sequence[int],
    drivers: dict[str, Driver] | None = None,
    modes: Sequence[str] = MODES,
    sim_config: SimConfig | None = None,
    scenario_config: ScenarioConfig | None = None,
) -> dict:
    """Success rates of drivers on hazard scenes, per agent mode and hazard kind.

    Args:
        seeds: Scenario seeds (hazard seeds; an ordinary seed counts under kind 'none').
        drivers: Name -> driver (default `DEFAULT_DRIVERS`).
        modes: Agent modes, 'log_replay' and / or 'reactive'.
        sim_config: Simulator options (the agent mode is set per mode).
        scenario_config: How scenarios are drawn.

    Returns:
        {'sr': {driver: {mode | 'all': {kind | 'all': SR}}}, 'n': the same layout with
        episode counts, 'outcomes': {driver: {mode: {outcome: count}}}, 'kinds': {seed:
        kind}, 'failures': {driver: {mode: [seed, ...]}}, 'generation_s': mean scenario
        generation time, 'wall_s'}.
    """
    drivers = DEFAULT_DRIVERS if drivers is None else drivers
    sim_config = sim_config or SimConfig()
    scenario_config = scenario_config or ScenarioConfig()
    bad = set(modes) - set(MODES)
    if bad:
        raise ValueError(f'unknown modes {sorted(bad)}; choose from {MODES}')
    t0 = time.perf_counter()
    gen_s = 0.0
    wins: dict = {d: {m: Counter() for m in modes} for d in drivers}
    runs: dict = {d: {m: Counter() for m in modes} for d in drivers}
    outcomes: dict = {d: {m: Counter() for m in modes} for d in drivers}
    failures: dict = {d: {m: [] for m in modes} for d in drivers}
    kinds: dict[int, str] = {}
    for seed in seeds:
        t1 = time.perf_counter()
        scenario = cached_scenario(int(seed), scenario_config)
        gen_s += time.perf_counter() - t1
        kind = scenario.hazard or 'none'
        kinds[int(seed)] = kind
        for mode in modes:
            sim = Simulator(
                scenario, dataclasses.replace(sim_config, reactive_agents=mode == 'reactive')
            )
            for name, driver in drivers.items():
                trace = run_episodes(sim, driver)[0]
                ok = trace.outcome == 'route_complete'
                runs[name][mode][kind] += 1
                wins[name][mode][kind] += int(ok)
                outcomes[name][mode][trace.outcome] += 1
                if not ok:
                    failures[name][mode].append(int(seed))
    present = [k for k in (*HAZARD_KINDS, 'none') if k in kinds.values()]

    def table(counter_of: dict, rate: bool) -> dict:
        out: dict = {}
        for name in drivers:
            per: dict = {}
            for mode in (*modes, 'all'):
                ms = modes if mode == 'all' else (mode,)
                n = {k: sum(runs[name][m][k] for m in ms) for k in present}
                w = {k: sum(counter_of[name][m][k] for m in ms) for k in present}
                n_all, w_all = sum(n.values()), sum(w.values())
                if rate:
                    per[mode] = {
                        **{k: w[k] / n[k] for k in present if n[k]},
                        'all': w_all / n_all if n_all else None,
                    }
                else:
                    per[mode] = {**n, 'all': n_all}
            out[name] = per
        return out

    return {
        'sr': table(wins, True),
        'n': table(runs, False),
        'outcomes': {d: {m: dict(c) for m, c in v.items()} for d, v in outcomes.items()},
        'failures': failures,
        'kinds': kinds,
        'generation_s': gen_s / max(len(seeds), 1),
        'wall_s': time.perf_counter() - t0,
    }


def markdown(report: dict) -> str:
    """Driver x mode rows, SR per hazard kind."""
    kinds = [k for k in (*HAZARD_KINDS, 'none') if k in set(report['kinds'].values())]
    rows = ['| driver | mode | ' + ' | '.join(kinds) + ' | all |', '|' + '---|' * (len(kinds) + 3)]
    for name, per in report['sr'].items():
        for mode, sr in per.items():
            cells = [f'{sr[k]:.2f}' if k in sr else '-' for k in kinds]
            rows.append(f'| {name} | {mode} | ' + ' | '.join(cells) + f' | {sr["all"]:.2f} |')
    return '\n'.join(rows) + '\n'


@dataclass(frozen=True)
class Args:
    """Drive a hazard split with the reference drivers and report SR per hazard kind."""

    out: Path
    """JSON report (a Markdown table beside it, same name, .md)."""
    split: str = 'hazard_val'
    """Scenes: 'hazard_val' to tune, 'hazard_test' for final tables."""
    count: int = 200
    """The first `count` seeds of the split."""
    modes: tuple[str, ...] = MODES
    """Agent modes to run."""
    drivers: tuple[str, ...] = tuple(DEFAULT_DRIVERS)
    """Drivers to run (of `DEFAULT_DRIVERS`)."""


def main() -> None:
    args = tyro.cli(Args)
    unknown = set(args.drivers) - set(DEFAULT_DRIVERS)
    if unknown:
        raise ValueError(
            f'unknown drivers {sorted(unknown)}; choose from {sorted(DEFAULT_DRIVERS)}'
        )
    seeds = list(split_seeds(args.split))[: args.count]
    report = hazard_check(seeds, {d: DEFAULT_DRIVERS[d] for d in args.drivers}, args.modes)
    report = {'split': args.split, 'scenes': len(seeds), **report}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + '\n')
    md = markdown(report)
    args.out.with_suffix('.md').write_text(
        f'Hazard check, {args.split}, {len(seeds)} scenes, {report["wall_s"]:.0f} s\n\n' + md
    )
    print(md)  # noqa: T201 (command-line output)


if __name__ == '__main__':
    main()
