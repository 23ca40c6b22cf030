"""The RL comparison's report: the paper's tables with our numbers beside its, the training
curves and a scene where probing changed the outcome.

    python -m training.rl_report --results reports/rl/results.json --runs-dir runs/compare

Reads `training.compare`'s results.json (and, for the curves, the TensorBoard logs of its
runs under `runs_dir/<name>/seed<s>/tb`) and writes beside results.json:

- `report.md`: Table I (closed-loop metrics of every method), Table III (the action-head /
  probing ablation), Tables IV-V (CR and SR over K and over H), each cell ours as mean ±
  sample std over training seeds (n) with the paper's number beside it. The paper's
  numbers come from its own setting (600 nuScenes-reconstructed scenes, 32k steps, GPU):
  they show what the method claims, not a target these CPU-sized runs can reach. After
  Table I, each method's paired differences to PPO and to IL on the same scenes (ER, CR,
  SR: diff [95 % bootstrap interval over scenes], McNemar's p where defined; compare's
  `vs_ppo` / `vs_il`), which say whether a gap is more than the scenes' noise.
- `curves.png`: mean training episode return per update of each trained method (mean over
  seeds, rolling mean with a rolling-std band, as the paper's Fig. 3). Each method's return
  is in its own reward: `rad`'s holds only event penalties.
- `probing_scene.png`: a test scene where gsdrive and ppo of the same training seed ended
  differently, both re-driven from their checkpoints: the two bird's-eye views, and the six
  cameras of each at the step before the first of them ended.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import tyro

from training.paired_stats import paired_table

log = logging.getLogger('training.rl_report')

# The paper's numbers (gsdrive_paper.tex): Table I (table:close), Table III (table:self),
# Tables IV-V (table:K, table:H; CR and SR in %).
PAPER_TABLE_I = {
    'ppo': {
        'er': 26.76,
        'ds': 10.92,
        'ma': 2.65,
        'lc': 0.60,
        'maj': 1.08,
        'msa': 0.11,
        'cr': 0.39,
    },
    'rad': {
        'er': 49.24,
        'ds': 12.85,
        'ma': 1.68,
        'lc': 2.69,
        'maj': 0.68,
        'msa': 0.11,
        'cr': 0.19,
    },
    'gsdrive': {
        'er': 52.97,
        'ds': 13.98,
        'ma': 1.56,
        'lc': 3.59,
        'maj': 0.52,
        'msa': 0.08,
        'cr': 0.11,
    },
}
PAPER_TABLE_III = {
    'ppo': {'er': 40.21, 'ds': 8.22, 'ma': 2.87, 'maj': 0.74, 'msa': 0.13, 'cr': 0.23},
    'direct_head': {'er': 43.09, 'ds': 9.69, 'ma': 2.23, 'maj': 0.70, 'msa': 0.14, 'cr': 0.20},
    'gsdrive': {'er': 49.08, 'ds': 10.20, 'ma': 2.09, 'maj': 0.66, 'msa': 0.13, 'cr': 0.16},
}
PAPER_K = {
    1: (0.123, 0.782),
    3: (0.078, 0.856),
    5: (0.049, 0.923),
    7: (0.052, 0.921),
    10: (0.050, 0.918),
}  # K -> (CR, SR), H = 6
PAPER_H = {
    1: (0.112, 0.801),
    3: (0.064, 0.887),
    6: (0.049, 0.923),
    10: (0.061, 0.894),
    15: (0.078, 0.862),
}  # H -> (CR, SR), K = 5
TABLE_I_METRICS = ('er', 'ds', 'ma', 'lc', 'maj', 'msa', 'cr', 'sr')
TABLE_III_METRICS = ('er', 'ds', 'ma', 'maj', 'msa', 'cr')
HEADERS = {
    'er': 'ER ↑',
    'ds': 'DS ↑',
    'ma': 'MA ↓',
    'lc': 'LC ↑',
    'maj': 'MAJ ↓',
    'msa': 'MSA ↓',
    'cr': 'CR ↓',
    'sr': 'SR ↑',
}
LABELS = {
    'il': 'IL only (no RL)',
    'ppo': 'PPO (no probing)',
    'ppo_shuffled': 'PPO, shuffled advantages (control)',
    'rad': 'RAD-style (events)',
    'gsdrive': 'GSDrive (PPO + probing)',
    'direct_head': 'direct action head + probing',
    'expert': 'expert (privileged, upper bound)',
}
TRAINED = ('ppo', 'ppo_shuffled', 'rad', 'gsdrive', 'direct_head')


@dataclass(frozen=True)
class Args:
    """Write the RL comparison's report from its results.json."""

    results: Path = Path('reports/rl/results.json')
    sweeps_results: Path | None = None
    """Another compare results.json whose sweeps fill Tables IV-V (None: `results`'s own;
    the sweeps may have run at fewer seeds than the methods)."""
    pair_results: Path | None = None
    """A compare results.json of the headline pair (gsdrive, ppo) with another policy
    config (the `small` image policy): its Table I rows go in a section of their own."""
    runs_dir: Path = Path('runs/compare')
    """Where the compare runs' checkpoints and TensorBoard logs are (curves, the scene)."""
    window: int = 10
    """Rolling window of the curves [updates]."""
    scene: bool = True
    """Re-drive a scene where probing changed the outcome (needs the checkpoints)."""
    device: str = 'cpu'


# --- tables ----------------------------------------------------------------------------------


def fmt(stats: dict[str, Any] | None, key: str) -> str:
    """'mean ± std (n)' of a results.json cell ('-' where unknown)."""
    if stats is None or stats.get('mean') is None:
        return '-'
    digits = 3 if key in ('msa', 'cr', 'sr') else 2
    n = len([v for v in stats['seeds'] if v is not None])
    return f'{stats["mean"]:.{digits}f} ± {stats["std"]:.{digits}f} ({n})'


def _paper(value: float | None, key: str) -> str:
    if value is None:
        return '-'
    return f'{value:.{3 if key in ("msa", "cr", "sr") else 2}f}'


def table_i(methods: dict[str, Any]) -> list[str]:
    rows = [
        '| method | ' + ' | '.join(HEADERS[k] for k in TABLE_I_METRICS) + ' |',
        '|' + '---|' * (len(TABLE_I_METRICS) + 1),
    ]
    for name in ('il', 'ppo', 'ppo_shuffled', 'rad', 'gsdrive', 'direct_head', 'expert'):
        if name in methods:
            rows.append(
                f'| {LABELS[name]}, ours | '
                + ' | '.join(fmt(methods[name].get(k), k) for k in TABLE_I_METRICS)
                + ' |'
            )
        if name in PAPER_TABLE_I:
            rows.append(
                f'| {LABELS[name]}, paper | '
                + ' | '.join(_paper(PAPER_TABLE_I[name].get(k), k) for k in TABLE_I_METRICS)
                + ' |'
            )
    return rows


def paired_section(methods: dict[str, Any]) -> list[str]:
    """Each method's paired differences to PPO, to its shuffled-advantage control and to IL
    (compare's `vs_ppo`, `vs_ppo_shuffled`, `vs_il`); empty when results.json has none."""
    lines = []
    for key, ref in (('vs_ppo', 'ppo'), ('vs_ppo_shuffled', 'ppo_shuffled'), ('vs_il', 'il')):
        against = {LABELS.get(n, n): methods[n][key] for n in LABELS if key in methods.get(n, {})}
        if against:
            lines += [
                f'Against {LABELS[ref]} (method - {ref}):\n',
                paired_table(against, ref).rstrip('\n'),
                '',
            ]
    if lines:
        lines.insert(
            0,
            'Paired with PPO and IL on the same scenes: each difference of the '
            'per-scene outcomes (means over seeds) with its 95 % bootstrap '
            "interval over scenes (a scene's agent modes resampled together), "
            "McNemar's exact p where both are single runs.\n",
        )
    return lines


def table_iii(methods: dict[str, Any]) -> list[str]:
    rows = [
        '| direct head | residual head | probing | | '
        + ' | '.join(HEADERS[k] for k in TABLE_III_METRICS)
        + ' |',
        '|' + '---|' * (len(TABLE_III_METRICS) + 4),
    ]
    marks = {'ppo': ('', '✓', ''), 'direct_head': ('✓', '', '✓'), 'gsdrive': ('', '✓', '✓')}
    for name, (d, r, p) in marks.items():
        for who, cells in (
            ('ours', [fmt(methods.get(name, {}).get(k), k) for k in TABLE_III_METRICS]),
            ('paper', [_paper(PAPER_TABLE_III[name].get(k), k) for k in TABLE_III_METRICS]),
        ):
            rows.append(f'| {d} | {r} | {p} | {who} | ' + ' | '.join(cells) + ' |')
    return rows


def sweep_table(
    axis: str,
    points: dict[str, Any],
    paper: dict[int, tuple[float, float]],
) -> list[str]:
    values = sorted(int(v) for v in points) if points else sorted(paper)
    rows = [
        f'| {axis} | ' + ' | '.join(str(v) for v in values) + ' |',
        '|' + '---|' * (len(values) + 1),
    ]
    for i, key in enumerate(('cr', 'sr')):
        rows.append(
            f'| {HEADERS[key]}, ours | '
            + ' | '.join(fmt(points.get(str(v), {}).get(key), key) for v in values)
            + ' |'
        )
        rows.append(
            f'| {HEADERS[key]}, paper | '
            + ' | '.join(_paper(paper[v][i], key) if v in paper else '-' for v in values)
            + ' |'
        )
    return rows


# --- curves ----------------------------------------------------------------------------------


def episode_returns(tb_dir: Path) -> dict[int, float]:
    """update -> mean training episode return of the episodes that ended in that update."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tb_dir), size_guidance={'scalars': 0})
    acc.Reload()
    if 'charts/episode_return' not in acc.Tags().get('scalars', []):
        return {}
    per: dict[int, list[float]] = {}
    for ev in acc.Scalars('charts/episode_return'):
        per.setdefault(int(ev.step), []).append(float(ev.value))
    return {step: float(np.mean(v)) for step, v in sorted(per.items())}


def rolling(x: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Trailing rolling mean and std (population) of a 1-D series (NaN-free)."""
    mean = np.empty_like(x)
    std = np.empty_like(x)
    for i in range(x.shape[0]):
        part = x[max(0, i - window + 1) : i + 1]
        mean[i], std[i] = part.mean(), part.std()
    return mean, std


def method_curve(
    runs_dir: Path, name: str, seeds: Sequence[int]
) -> tuple[np.ndarray, np.ndarray] | None:
    """(updates, mean over seeds of each update's mean episode return), None if no logs."""
    series = []
    for seed in seeds:
        tb = runs_dir / name / f'seed{seed}' / 'tb'
        if tb.is_dir():
            r = episode_returns(tb)
            if r:
                series.append(r)
    if not series:
        return None
    steps = sorted(set.intersection(*(set(s) for s in series)))
    if not steps:
        return None
    return np.asarray(steps), np.asarray([np.mean([s[t] for s in series]) for t in steps])


def plot_curves(
    curves: dict[str, tuple[np.ndarray, np.ndarray]], window: int, out: Path, title: str
) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    for name, (steps, values) in curves.items():
        mean, std = rolling(values, window)
        (line,) = ax.plot(steps, mean, label=LABELS.get(name, name), linewidth=1.6)
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    ax.set_xlabel('PPO update (4 envs x 8 steps each)')
    ax.set_ylabel('training episode return (own reward)')
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


# --- a scene where probing changed the outcome -----------------------------------------------


def outcome_rows(
    run: dict[str, Any], scenes: Sequence[int], modes: Sequence[str]
) -> dict[tuple[int, str], str]:
    """(scene, mode) -> outcome of one run's evaluation (compare's episode order)."""
    keys = [(s, m) for m in modes for s in scenes]
    return dict(zip(keys, run['outcomes'], strict=True))


def changed_scene(out_dir: Path, report: dict[str, Any]) -> tuple[int, str, int, str, str] | None:
    """(scene, mode, seed, gsdrive outcome, ppo outcome) of the first test episode where
    gsdrive completed and ppo of the same seed failed (else any where they differ)."""
    meta = report['meta']
    scenes, modes = meta['scenes'], meta['modes']
    found = None
    for seed in report['runs'].get('gsdrive', {}).get('seeds', []):
        paths = [out_dir / 'runs' / n / f'seed{seed}.json' for n in ('gsdrive', 'ppo')]
        if not all(p.exists() for p in paths):
            continue
        g, p = (outcome_rows(json.loads(x.read_text()), scenes, modes) for x in paths)
        for key in g:
            if g[key] != p[key]:
                cand = (key[0], key[1], seed, g[key], p[key])
                if g[key] == 'route_complete':
                    return cand
                found = found or cand
    return found


def scene_figure(
    runs_dir: Path, scene: int, mode: str, seed: int, out: Path, device: str = 'cpu'
) -> dict[str, Any]:
    """Re-drive `scene` with gsdrive's and ppo's checkpoints of `seed`; write the figure."""
    import dataclasses

    from gsdrive_msgs_py.core import nuscenes_rig
    from gsdrive_policy.core.checkpoint import load_checkpoint
    from gsdrive_sim.core.drive import run_episodes
    from gsdrive_sim.core.scenario import cached_scenario
    from gsdrive_sim.core.sim import SimConfig, Simulator
    from training import visualize as vis
    from training.closed_loop import policy_driver

    scenario = cached_scenario(scene)
    sim = Simulator(
        scenario, dataclasses.replace(SimConfig(), reactive_agents=mode == 'reactive'), device
    )
    traces, states = {}, {}
    for name in ('gsdrive', 'ppo'):
        ck = load_checkpoint(runs_dir / name / f'seed{seed}' / 'last.pt', device)
        rig = (
            None
            if not ck.config.use_images
            else (ck.rig or nuscenes_rig(ck.config.image_width, ck.config.image_height))
        )
        driver = policy_driver(ck.policy, rig)
        seen: list = []

        def recording(s: Simulator, state: Any, driver: Any = driver, seen: list = seen) -> Any:
            seen.append(state)
            return driver(s, state)

        traces[name] = run_episodes(sim, recording)[0]
        states[name] = seen
    first_end = min(len(states[n]) for n in states)
    moment = max(first_end - 2, 0)
    view_rig = nuscenes_rig(224, 128)
    panels = []
    for name in ('gsdrive', 'ppo'):
        title = vis.trace_title(scenario, traces[name], LABELS[name]) + f'  |  seed {seed}'
        bev = vis.bev_from_trace(scenario, traces[name], title)
        images = sim.render_rgb8(states[name][moment], view_rig)
        cams = vis.camera_grid(
            list(images), caption=f'{LABELS[name]}: cameras at step {moment} ({mode})'
        )
        width = max(bev.shape[1], cams.shape[1])
        panels.append(np.vstack([_pad(bev, width), _pad(cams, width)]))
    height = max(p.shape[0] for p in panels)
    figure = np.hstack([_pad(p, p.shape[1], height) for p in panels])
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), figure)
    return {
        'scene': scene,
        'mode': mode,
        'seed': seed,
        'moment_step': moment,
        'outcomes': {n: traces[n].outcome for n in traces},
        'returns': {n: round(float(traces[n].episode_return), 2) for n in traces},
    }


def _pad(img: np.ndarray, width: int, height: int | None = None) -> np.ndarray:
    h = img.shape[0] if height is None else height
    out = np.full((h, width, 3), 255, dtype=np.uint8)
    out[: img.shape[0], : img.shape[1]] = img
    return out


# --- the report ------------------------------------------------------------------------------


def write_report(args: Args) -> Path:
    report = json.loads(args.results.read_text())
    out_dir = args.results.parent
    meta, methods, sweeps = report['meta'], report['methods'], report.get('sweeps', {})
    if args.sweeps_results is not None:
        sweeps = json.loads(args.sweeps_results.read_text()).get('sweeps', {})
    seeds = meta['seeds']
    lines = [
        f"# RL comparison: our numbers beside the paper's ({meta['config']} config)\n",
        f'{meta.get("eval_split", "test").capitalize()} split: the first '
        f'{len(meta["scenes"])} scenes x {len(meta["modes"])} agent modes '
        f'({", ".join(meta["modes"])}), one greedy episode each; {meta["updates"]} PPO '
        f'updates of {meta["num_envs"]} envs x {meta["num_steps"]} steps per run; cells '
        f"are mean ± sample std over training seeds (n seeds). The paper's numbers come "
        f'from its setting (600 reconstructed nuScenes scenes, 32k steps): they are what '
        f'the method claims, not a target of these CPU-sized runs. Every number is in '
        f'[`results.json`](results.json) (`python -m training.compare` wrote it).\n',
        '## Table I: closed-loop metrics\n',
        *table_i(methods),
        '',
        *paired_section(methods),
        '## Table III: action head and probing rewards\n',
        *table_iii(methods),
        '',
    ]
    if args.pair_results is not None:
        pair = json.loads(args.pair_results.read_text())
        rel = (
            args.pair_results.relative_to(out_dir)
            if args.pair_results.is_relative_to(out_dir)
            else args.pair_results
        )
        pm = pair['meta']
        lines += [
            f'## The headline pair with the `{pm["config"]}` policy (cameras)\n',
            f'From [`{rel}`]({rel}): {pm["updates"]} updates per run, seeds '
            f'{pm["seeds"]}, {pm.get("eval_split", "test")} split, the first '
            f'{len(pm["scenes"])} scenes x {len(pm["modes"])} agent modes.\n',
            *table_i(pair['methods']),
            '',
            *paired_section(pair['methods']),
        ]
    if sweeps and args.sweeps_results is not None:
        lines += [
            f'Tables IV-V: from [{args.sweeps_results.parent.name}/'
            f'{args.sweeps_results.name}]({args.sweeps_results.parent.name}/'
            f'{args.sweeps_results.name}) (the n in each cell is its seeds).\n'
        ]
    if 'K' in sweeps:
        lines += [
            '## Table IV: CR and SR over K (H = 6)\n',
            *sweep_table('K', sweeps['K'], PAPER_K),
            '',
        ]
    if 'H' in sweeps:
        lines += [
            '## Table V: CR and SR over H (K = 5)\n',
            *sweep_table('H', sweeps['H'], PAPER_H),
            '',
        ]
    curves = {}
    for name in TRAINED:
        if name in report['runs']:
            c = method_curve(args.runs_dir, name, report['runs'][name]['seeds'])
            if c is not None:
                curves[name] = c
    if curves:
        plot_curves(
            curves,
            args.window,
            out_dir / 'curves.png',
            f'{meta["config"]}: mean episode return per update, mean over seeds '
            f'{seeds}, rolling {args.window} (band: rolling std)',
        )
        lines += [
            '## Training curves\n',
            '![training curves](curves.png)\n',
            "Each method's training episode return in its own reward (`rad`: event "
            "penalties only; the others: the sim's base reward), mean over seeds, "
            f'rolling mean over {args.window} updates with a rolling-std band.\n',
        ]
    if args.scene:
        found = changed_scene(out_dir, report)
        if found is not None:
            scene, mode, seed, g, p = found
            info = scene_figure(
                args.runs_dir, scene, mode, seed, out_dir / 'probing_scene.png', args.device
            )
            (out_dir / 'probing_scene.json').write_text(json.dumps(info, indent=1) + '\n')
            lines += [
                '## A scene where probing changed the outcome\n',
                f'Scene {scene} ({mode}), training seed {seed}: gsdrive {g}, ppo {p} in '
                f'the evaluation; re-driven from the checkpoints: '
                f'{info["outcomes"]} (returns {info["returns"]}). Left gsdrive, right '
                f'ppo; the cameras at step {info["moment_step"]}, just before the first '
                f'of the two episodes ended.\n',
                '![scene](probing_scene.png)\n',
            ]
        else:
            lines += [
                '## A scene where probing changed the outcome\n',
                'None: gsdrive and ppo ended every test episode the same way.\n',
            ]
    path = out_dir / 'report.md'
    path.write_text('\n'.join(lines) + '\n')
    return path


def main() -> None:
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    print(write_report(tyro.cli(Args)))  # noqa: T201 (CLI output)


if __name__ == '__main__':
    main()
