"""The paper's comparison: every method x training seed, trained and driven on the test split.

    python -m training.compare --out reports/rl --updates 200 --seeds 0 1 2     # everything
    python -m training.compare --methods ppo gsdrive --config small --seeds 0  # headline pair
    python -m training.compare --methods --sweep K H                           # sweeps only
    python -m training.compare --smoke --out /tmp/rl --methods ppo gsdrive     # seconds

For each trained method (`training.rl.baselines`: `ppo`, `ppo_shuffled` (the shuffled-
advantage control), `rad`, `gsdrive`, `direct_head`)
and seed: train with `training.rl.ppo.train` (on the train split's first `scene_count`
scenes), then drive the first `test_count` scenes of the test split (`--eval-split val`
drives the validation split instead, where settings are chosen; both agent modes by
default, one episode each, greedy) with
`training.closed_loop.evaluate_methods` through `policy_driver`. `il` is the initial policy
without RL (the IL checkpoint: `init`, by default the shipped `il_small.pt` for `small`;
the image-free one is `reports/rl/init/il_image_free.pt`, and without an `init` the
image-free config starts from the seed's fresh random init, so there "il" means "no
training"), `expert` the
sim's rule-based expert (the upper bound). Both are evaluated, not trained; deterministic
ones (an IL checkpoint, the expert) are driven once and count one seed.

Outputs under `out`:

- `results.json`: `methods.<name>.<metric>.{mean, std, seeds}` for the metrics `er ds ma
  lc maj msa cr sr` (per-seed values are means over the test episodes; `std` is the sample
  standard deviation over seeds, ddof = 1, and 0 for one seed; `seeds` lists the per-seed
  values in `runs.<name>.seeds` order), `sweeps.K.<k>` / `sweeps.H.<h>` the same for
  gsdrive at K = k (H = 6) / H = h (K = 5), `runs.<name>` each run's config and wall times,
  and `meta` (config, updates, scenes, RAD's gaps, the bootstrap's settings);
- beside the metrics, every method and sweep point paired with PPO, its shuffled-advantage
  control and IL on the same scenes (`training.paired_stats`): `methods.<name>.vs_ppo` /
  `vs_ppo_shuffled` / `vs_il` hold `sr`, `cr`,
  `er` as `{mean, ref_mean, diff, lo, hi, mcnemar_p, ...}` (diff = the method's minus
  ppo's / il's, [lo, hi] its 95 % bootstrap interval resampling scenes) over all episodes,
  with `n_scenes` and `n_episodes`, and the same per agent mode under `modes.<mode>`. A
  method of several seeds pairs each scene's outcome averaged over its seeds (its SR then
  a fraction, so `mcnemar_p` is None): the interval is over scenes given those seeds,
  the seed spread is `std`. Absent where PPO / IL did not run, and for runs whose result
  file predates per-episode outcomes (`per_episode`);
- `results.md`: the methods x metrics table (mean +- std, seeds, config), the paired
  differences to PPO and to IL, and the sweeps' ER / CR / SR;
- `runs/<name>/seed<s>.json`: one run's result, with each episode's scene, mode, SR, CR
  and ER (`per_episode`). Resumable: a run whose file exists is
  skipped; a run whose training checkpoint (`runs_dir/<name>/seed<s>/last.pt`) is complete
  is only evaluated, and an incomplete one resumes (`ppo.Args.resume`).

MSA is the paper's heading-based steering angle (`msa_motion_rad`), not the yaw-rate proxy.
The test split is never used to choose anything here.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import tyro

from gsdrive_msgs_py.core import CameraRig, nuscenes_rig
from gsdrive_policy.core.checkpoint import load_checkpoint
from gsdrive_policy.core.config import get_config
from gsdrive_policy.core.policy import GSDrivePolicy
from gsdrive_sim.core.drive import Driver, expert_driver
from gsdrive_sim.core.scenario import split_seeds
from gsdrive_sim.core.sim import SimConfig
from training.closed_loop import evaluate_methods, json_default, policy_driver, summarise
from training.paired_stats import (
    BootstrapConfig,
    Outcomes,
    mean_over_seeds,
    outcomes_from_rows,
    paired_comparison,
    paired_table,
)
from training.rl import ppo
from training.rl.baselines import (
    RAD_GAPS,
    MethodSpec,
    check_init,
    method_spec,
    sweep_point,
)
from training.rl.cycle import CycleConfig

log = logging.getLogger('training.compare')

# results.json metric names -> `driving_metrics.aggregate` keys, in the table's order.
METRICS = {
    'er': 'episode_reward',
    'ds': 'mean_speed_mps',
    'ma': 'max_abs_accel_mps2',
    'lc': 'lane_changes',
    'maj': 'max_abs_jerk_mps3',
    'msa': 'msa_motion_rad',
    'cr': 'collision_rate',
    'sr': 'success_rate',
}
HEADERS = {
    'er': 'ER',
    'ds': 'DS [m/s]',
    'ma': 'MA [m/s^2]',
    'lc': 'LC',
    'maj': 'MAJ [m/s^3]',
    'msa': 'MSA [rad]',
    'cr': 'CR',
    'sr': 'SR',
}
ALL_METHODS = ('il', 'ppo', 'ppo_shuffled', 'rad', 'gsdrive', 'direct_head', 'expert')
SWEEP_METRICS = ('er', 'cr', 'sr')
# Paired references: results.json key -> method.
# The controls a method must beat: PPO, its shuffled-advantage control (the same updates
# with the advantages permuted: what moves without the learning signal) and the IL start.
PAIRED_REFERENCES = {'vs_ppo': 'ppo', 'vs_ppo_shuffled': 'ppo_shuffled', 'vs_il': 'il'}
# `per_episode` fields of a run's result (`paired_stats.outcomes_from_rows` reads them).
EPISODE_FIELDS = ('success', 'collided', 'episode_reward')
Method = Literal['il', 'ppo', 'ppo_shuffled', 'rad', 'gsdrive', 'direct_head', 'expert']
Mode = Literal['log_replay', 'reactive']


@dataclass(frozen=True)
class Args:
    """Train and evaluate the paper's methods (and the K / H sweeps) over seeds."""

    out: Path = Path('reports/rl')
    """results.json, results.md and one JSON per run (`runs/`) go here."""
    runs_dir: Path = Path('runs/compare')
    """Training checkpoints and TensorBoard logs (`<name>/seed<s>/`)."""
    methods: tuple[Method, ...] = ALL_METHODS
    """Methods to run (none: only the sweeps)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds (each trains its own policy; the test scenes are the same)."""
    updates: int = 200
    """PPO updates per run."""
    config: Literal[
        'image_free',
        'small',
        'image_free_map',
        'small_map',
        'tiny',
        'tiny_state',
        'tiny_map',
        'tiny_state_map',
    ] = 'image_free'
    """Policy config (without --init, every config but `small` starts from a fresh policy;
    `small` from the shipped IL checkpoint)."""
    init: Path | None = None
    """Initial (IL) checkpoint of the residual-head methods (None: a fresh policy for
    image_free, `ppo.DEFAULT_INIT` for small)."""
    direct_head_init: Path | None = None
    """Initial checkpoint of `direct_head` (an IL run with the direct head; required when
    `init` is a checkpoint, else a fresh policy)."""
    sweep: tuple[Literal['K', 'H'], ...] = ()
    """Sweeps to run: K (at H = the default 6) and / or H (at K = the default 5)."""
    sweep_k: tuple[int, ...] = (1, 3, 5, 7, 10)
    sweep_h: tuple[int, ...] = (1, 3, 6, 10, 15)
    test_count: int = 20
    """The first this many scenes of the evaluation split."""
    eval_split: Literal['val', 'test', 'hazard_val', 'hazard_test'] = 'test'
    """Where the runs are driven: 'val' (or 'hazard_val') to choose settings (reports
    elsewhere), 'test' (or 'hazard_test': the hazard family) only for the final tables."""
    scene_count: int | None = 200
    """Training scenes: the train split's first this many seeds (None: all 600; the IL
    checkpoints saw 0-199). Every scene's simulator is kept (`max_cached_sims`)."""
    hazard_count: int = 0
    """The 'hazard_train' split's first this many seeds join the training scenes
    (`BackendConfig.hazard_count`)."""
    modes: tuple[Mode, ...] = ('log_replay', 'reactive')
    """Agent modes of the evaluation (one episode per scene and mode)."""
    preset: Literal['paper', 'cpu'] = 'paper'
    """The trainer settings every method starts from (`training.rl.ppo.PRESETS`): 'paper'
    (4 envs x 8 steps, the release's knobs) or 'cpu' (issue 23: 32 x 16, minibatches of
    128, 4 epochs, a detached critic, candidates spread over modes, the batched back end).
    The options below that are None keep the preset's value."""
    num_envs: int | None = None
    """Rollout envs per update (None: the preset's; the paper: 4)."""
    num_steps: int | None = None
    """Steps per env per update (None: the preset's; the paper: 8)."""
    value_warmup_updates: int | None = None
    """Value-only updates first (None: the preset's; paper 50, cpu 10)."""
    learning_rate: float | None = None
    """PPO learning rate (None: the preset's, the release's 1e-5). Choose on val."""
    kl_coef: float | None = None
    """Coefficient of the adaptive KL penalty (None: the preset's, 1.0). Choose on val."""
    ent_coef: float | None = None
    """A constant entropy weight (None: the preset's schedule). Choose on val."""
    logit_scale: float | None = None
    """Anchor-logit scale of the sampled actions (None: the preset's 16; the exploration
    temperature is its inverse). Choose on val."""
    freeze: Literal['none', 'backbone', 'encoder'] | None = None
    """What keeps its IL weights in RL (None: the preset's, 'backbone'). Choose on val."""
    kl_estimator: Literal['k3', 'exact'] | None = None
    """The KL to the IL policy in the penalty (`RLConfig.kl_estimator`; None: the preset's,
    'k3', the paper's). Choose on val."""
    alpha_l: float | None = None
    """alpha_L of the logit mix in RL (None: the preset's, 0.5; IL: 0.8). Choose on val."""
    envs_per_scene: int | None = None
    """Envs that share a scene (`BackendConfig.envs_per_scene`; None: the preset's)."""
    reset_noise: tuple[float, float, float] | None = None
    """Training resets' (lateral m, heading rad, speed m/s) noise stds (None: the
    preset's; evaluation always starts on the log)."""
    probe_variant: Literal['paper', 'release', 'potential'] = 'paper'
    """The probing methods' shaped reward (`ProbeRewardConfig.variant`): eq. (16), the
    release's three terms, or our potential-based form. Choose on val."""
    value_norm: bool = False
    """PopArt value normalisation for every trained method (`RLConfig.value_norm`)."""
    cycle_episodes: Path | None = None
    """The cyclic IL <-> RL loop for every trained method: IL phases on these training
    episode MCAPs between PPO updates (`training.rl.cycle`, its default schedule; None: PPO
    alone)."""
    time_limit_steps: int | None = None
    """Training episodes' time limit (None: each scenario's); evaluation uses the scenario's."""
    compile_probe: bool = False
    """Compile the probe (30-90 s once per process and horizon, then ~3x faster). The 'cpu'
    preset compiles it anyway (except in `smoke`), and its step and policy passes too
    (`BackendConfig.compile_step`, `RLConfig.compile_policy`)."""
    checkpoint_every: int = 50
    """Write the trainer's `last.pt` every this many updates (the resume point)."""
    keep_checkpoints: bool = False
    """Keep the trainer's `update_<n>.pt` files (default: removed once a run is trained;
    `last.pt` stays, ~20 MB per run)."""
    smoke: bool = False
    """Tiny: 1 update of 2 envs x 2 steps (no warm-up), 2 test scenes, log replay only."""
    device: str = 'cpu'
    threads: int = 1
    """torch threads (0: torch's default)."""
    progress: bool = False
    """tqdm bars of training."""
    bootstrap: BootstrapConfig = BootstrapConfig()
    """Resamples, confidence and seed of the paired intervals against PPO and IL."""

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ValueError('give at least one seed')
        if self.updates < 1 or self.test_count < 1:
            raise ValueError(
                f'updates ({self.updates}) and test_count ({self.test_count}) must be >= 1'
            )
        if not self.methods and not self.sweep:
            raise ValueError('nothing to run: give methods or a sweep')

    def resolved(self) -> Args:
        """These settings with `smoke`'s overrides applied."""
        if not self.smoke:
            return self
        return dataclasses.replace(
            self,
            updates=1,
            num_envs=2,
            num_steps=2,
            value_warmup_updates=0,
            test_count=min(self.test_count, 2),
            modes=('log_replay',),
            checkpoint_every=2,
        )


@dataclass(frozen=True)
class Job:
    """One run: a method (or sweep point) at one seed (None: a deterministic evaluation).

    Attributes:
        name: The run's name (a results.json key).
        seed: Training seed (None: evaluated once).
        build: The method's spec from gsdrive's trainer settings (None: not trained).
    """

    name: str
    seed: int | None
    build: Callable[[ppo.Args], MethodSpec] | None = None

    @property
    def tag(self) -> str:
        return 'seed_all' if self.seed is None else f'seed{self.seed}'


# --- settings --------------------------------------------------------------------------------


def trainer_args(args: Args, seed: int, init: Path | None) -> ppo.Args:
    """gsdrive's trainer settings at `seed`: the preset with `args`' options (the methods
    change them: `baselines`)."""
    base = ppo.preset_args(args.preset)

    def given(**opts: Any) -> dict[str, Any]:
        return {k: v for k, v in opts.items() if v is not None}

    num_envs = args.num_envs or base.ppo.num_envs
    num_steps = args.num_steps or base.ppo.num_steps
    ent = (
        {}
        if args.ent_coef is None
        else {'ent_coef_start': args.ent_coef, 'ent_coef_end': args.ent_coef}
    )
    cfg = dataclasses.replace(
        base.ppo,
        num_envs=num_envs,
        num_steps=num_steps,
        minibatch_size=math.gcd(base.ppo.minibatch_size, num_envs * num_steps),
        **given(
            value_warmup_updates=args.value_warmup_updates,
            learning_rate=args.learning_rate,
            kl_coef=args.kl_coef,
        ),
        **ent,
    )
    rl = dataclasses.replace(
        base.rl,
        value_norm=args.value_norm,
        compile_policy=base.rl.compile_policy and not args.smoke,
        **given(
            freeze=args.freeze,
            alpha_l=args.alpha_l,
            logit_scale=args.logit_scale,
            kl_estimator=args.kl_estimator,
        ),
    )
    noise = (
        {}
        if args.reset_noise is None
        else dict(
            zip(
                ('reset_lateral_noise_m', 'reset_yaw_noise_rad', 'reset_speed_noise_mps'),
                args.reset_noise,
                strict=True,
            )
        )
    )
    count = args.scene_count or len(split_seeds('train'))
    backend = dataclasses.replace(
        base.backend,
        time_limit_steps=args.time_limit_steps,
        compile_probe=args.compile_probe or (base.backend.compile_probe and not args.smoke),
        compile_step=base.backend.compile_step and not args.smoke,
        scene_count=args.scene_count,
        hazard_count=args.hazard_count,
        max_cached_sims=count + args.hazard_count,
        **given(envs_per_scene=args.envs_per_scene),
        **noise,
    )
    return dataclasses.replace(
        base,
        init=init,
        config=args.config,
        updates=args.updates,
        seed=seed,
        ppo=cfg,
        rl=rl,
        reward=dataclasses.replace(base.reward, variant=args.probe_variant),
        cycle=CycleConfig(episodes=args.cycle_episodes),
        backend=backend,
        checkpoint_every=args.checkpoint_every,
        device=args.device,
        threads=args.threads,
        progress=args.progress,
    )


def init_for(args: Args, spec: MethodSpec) -> Path | None:
    """The checkpoint `spec` starts from (None: a fresh policy)."""
    fresh = args.init is None and args.config != 'small'
    if spec.action_head == 'direct':
        if args.direct_head_init is None and not fresh:
            raise ValueError(
                'direct_head starts from an IL checkpoint with the direct head: '
                'give --direct-head-init (a residual checkpoint is no ablation)'
            )
        return args.direct_head_init
    if args.init is None and not fresh:
        return ppo.DEFAULT_INIT
    return args.init


def make_jobs(args: Args) -> tuple[list[Job], dict[str, dict[int, str]]]:
    """Every run, and the sweeps' points: {'K': {k: run name}, 'H': {h: run name}}."""
    jobs: list[Job] = []
    seen: set[str] = set()

    def add(name: str, build: Callable[[ppo.Args], MethodSpec] | None, per_seed: bool) -> None:
        if name in seen:
            return
        seen.add(name)
        for seed in args.seeds if per_seed else (None,):
            jobs.append(Job(name, seed, build))

    fresh = args.init is None and args.config != 'small'
    base = trainer_args(args, args.seeds[0], None)
    for name in args.methods:
        if name == 'expert':
            add(name, None, False)
        elif name == 'il':
            add(name, None, fresh)
        else:
            build = functools.partial(method_spec, name)
            init_for(args, build(base))  # refuse a missing direct-head checkpoint up front
            add(name, build, True)
    sweeps: dict[str, dict[int, str]] = {}
    for axis in args.sweep:
        points = {}
        for v in args.sweep_k if axis == 'K' else args.sweep_h:
            build = (
                functools.partial(sweep_point, num_candidates=v)
                if axis == 'K'
                else functools.partial(sweep_point, horizon=v)
            )
            points[v] = name = build(base).name
            add(name, build, True)
        sweeps[axis] = points
    return jobs, sweeps


# --- one run ---------------------------------------------------------------------------------


def eval_rig(args: Args) -> CameraRig | None:
    """The cameras every method of an image config is driven with: the rig of the initial
    (IL) checkpoint, the one its training episodes were rendered with (`small`: 224 x 128;
    each policy resizes to its input). The RL checkpoints hold the rig their rollouts were
    rendered with (the policy's input size), so a checkpoint's own rig would drive IL and
    RL on different images. None for an image-free config."""
    cfg = get_config(args.config)
    if not cfg.use_images:
        return None
    init = args.init or ppo.DEFAULT_INIT
    rig = _checkpoint_rig(init) if init.exists() else None
    return rig if rig is not None else nuscenes_rig(cfg.image_width, cfg.image_height)


@functools.cache
def _checkpoint_rig(path: Path) -> CameraRig | None:
    """A checkpoint's rig, read once per process (every run's evaluation asks for it)."""
    return load_checkpoint(path).rig


def train_run(args: Args, job: Job) -> tuple[Path, dict[str, Any]]:
    """Train `job` (or resume it, or find it done); its last checkpoint and training info."""
    if job.build is None or job.seed is None:
        raise ValueError(f'{job.name} is not a trained method')
    init = init_for(args, job.build(trainer_args(args, job.seed, None)))
    out_dir = args.runs_dir / job.name / job.tag
    spec = job.build(dataclasses.replace(trainer_args(args, job.seed, init), out_dir=out_dir))
    last = out_dir / 'last.pt'
    info: dict[str, Any] = {
        'init': None if init is None else str(init),
        'action_head': spec.action_head,
        'sim_reward': None if spec.sim_reward is None else dataclasses.asdict(spec.sim_reward),
        'trainer': {k: str(v) for k, v in dataclasses.asdict(spec.args).items()},
    }
    done = last.exists() and load_checkpoint(last).step >= args.updates
    t0 = time.perf_counter()
    if not done:
        if init is None:
            policy = GSDrivePolicy(spec.policy_config(get_config(args.config)), seed=job.seed)
        else:
            ck = load_checkpoint(init, args.device)
            check_init(spec, ck.config.logits.action_head)
            policy = ck.policy
        train_args = spec.args
        if last.exists():
            train_args = dataclasses.replace(train_args, resume=last)
            log.info('%s %s: resuming %s', job.name, job.tag, last)
        ppo.train(train_args, policy.to(args.device))
        if not args.keep_checkpoints:
            for path in out_dir.glob('update_*.pt'):
                path.unlink()
    info['train_wall_s'] = round(time.perf_counter() - t0, 2)
    info['trained_now'] = not done
    return last, info


def initial_driver(args: Args, seed: int | None) -> tuple[Driver, dict[str, Any]]:
    """`il`: the initial policy, greedy (the IL checkpoint, or seed's fresh policy)."""
    if seed is not None:
        policy = GSDrivePolicy(get_config(args.config), seed=seed).to(args.device).eval()
        return policy_driver(policy, eval_rig(args)), {'init': None}
    init = args.init or ppo.DEFAULT_INIT
    ck = load_checkpoint(init, args.device)
    return policy_driver(ck.policy, eval_rig(args)), {'init': str(init)}


def run_job(args: Args, job: Job, scenes: Sequence[int]) -> dict[str, Any]:
    """Train (if a trained method) and evaluate one run; its result."""
    info: dict[str, Any] = {}
    if job.name == 'expert':
        driver: Driver = expert_driver
    elif job.name == 'il':
        driver, info = initial_driver(args, job.seed)
    else:
        last, info = train_run(args, job)
        ck = load_checkpoint(last, args.device)
        driver = policy_driver(ck.policy, eval_rig(args))
        info['checkpoint'] = str(last)
        info['updates'] = ck.step
    t0 = time.perf_counter()
    results = evaluate_methods(
        {job.name: driver},
        scenes,
        [m == 'reactive' for m in args.modes],
        SimConfig(),
        device=args.device,
    )
    agg = summarise(results)[job.name]['all']
    info['eval_wall_s'] = round(time.perf_counter() - t0, 2)
    return {
        'name': job.name,
        'seed': job.seed,
        'metrics': {k: agg.get(key) for k, key in METRICS.items()},
        'aggregate': agg,
        'episodes': len(results),
        'outcomes': [r.trace.outcome for r in results],
        'per_episode': [
            {
                'scene_seed': r.scene_seed,
                'reactive': r.reactive,
                **{k: getattr(r.metrics, k) for k in EPISODE_FIELDS},
            }
            for r in results
        ],
        **info,
    }


# --- aggregation -----------------------------------------------------------------------------


def seed_stats(values: Sequence[float | None]) -> dict[str, Any]:
    """{mean, std, seeds} of per-seed values (None: unknown there, left out of mean / std).

    std is the sample standard deviation (ddof = 1) over the known values, 0 for one.
    """
    known = np.asarray([v for v in values if v is not None], dtype=np.float64)
    mean = float(known.mean()) if known.size else None
    std = float(known.std(ddof=1)) if known.size > 1 else (0.0 if known.size else None)
    return {'mean': mean, 'std': std, 'seeds': list(values)}


def aggregate_runs(runs: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """metric -> seed_stats over one method's runs."""
    return {k: seed_stats([r['metrics'][k] for r in runs]) for k in METRICS}


def run_outcomes(runs: Sequence[dict[str, Any]]) -> Outcomes | None:
    """One method's per-scene outcomes, averaged over its runs (seeds); None when a run's
    result file has no `per_episode` (written before they were kept)."""
    if not all('per_episode' in r for r in runs):
        return None
    return mean_over_seeds([outcomes_from_rows(r['per_episode']) for r in runs])


def paired_entries(
    name: str, outcomes: dict[str, Outcomes | None], config: BootstrapConfig
) -> dict[str, Any]:
    """{'vs_ppo': ..., 'vs_ppo_shuffled': ..., 'vs_il': ...}: `name` paired with each
    reference that ran (and is
    not `name`), as `PairedComparison.to_dict()`."""
    mine = outcomes.get(name)
    out: dict[str, Any] = {}
    if mine is None:
        return out
    for key, ref in PAIRED_REFERENCES.items():
        theirs = outcomes.get(ref)
        if ref != name and theirs is not None:
            out[key] = paired_comparison(mine, theirs, config).to_dict()
    return out


def method_stats(
    name: str,
    by_name: dict[str, list[dict[str, Any]]],
    outcomes: dict[str, Outcomes | None],
    config: BootstrapConfig,
) -> dict[str, Any]:
    """metric -> seed_stats over the runs of `name`, and its paired entries."""
    return {**aggregate_runs(by_name[name]), **paired_entries(name, outcomes, config)}


def _cell(stats: dict[str, Any], key: str) -> str:
    s = stats[key]
    if s['mean'] is None:
        return '-'
    fmt = '{:.3f}' if key == 'msa' else '{:.2f}'
    return f'{fmt.format(s["mean"])} ± {fmt.format(s["std"])}'


def markdown(report: dict[str, Any]) -> str:
    """The methods x metrics table and the sweeps' tables."""
    meta = report['meta']
    lines = [
        f'# RL comparison ({meta["config"]} config)\n',
        f'{meta.get("eval_split", "test").capitalize()} split, first '
        f'{len(meta["scenes"])} scenes x {len(meta["modes"])} agent '
        f'mode(s) ({", ".join(meta["modes"])}), one greedy episode each; '
        f'{meta["updates"]} PPO updates of {meta["num_envs"]} envs x {meta["num_steps"]} '
        f'steps per run; mean ± sample std over training seeds (n).'
        + (' SMOKE RUN: numbers mean nothing.' if meta['smoke'] else '')
        + '\n',
        '| method | n | ' + ' | '.join(HEADERS[k] for k in METRICS) + ' |',
        '|' + '---|' * (len(METRICS) + 2),
    ]
    for name, stats in report['methods'].items():
        n = len(report['runs'][name]['seeds'])
        lines.append(f'| {name} | {n} | ' + ' | '.join(_cell(stats, k) for k in METRICS) + ' |')
    for key, ref in PAIRED_REFERENCES.items():
        against = {name: stats[key] for name, stats in report['methods'].items() if key in stats}
        against.update(
            {
                f'{axis} = {v}': stats[key]
                for axis, points in report['sweeps'].items()
                for v, stats in points.items()
                if key in stats
            }
        )
        if against:
            lines += [
                f'\n## Paired with {ref} on the same scenes\n',
                f'Differences to {ref} of the per-scene outcomes (means over seeds) '
                f"with their 95 % bootstrap interval over scenes (a scene's agent modes "
                f"resampled together); McNemar's exact p where both are single runs.\n",
                paired_table(against, ref).rstrip('\n'),
            ]
    for axis, points in report['sweeps'].items():
        other = 'H = 6' if axis == 'K' else 'K = 5'
        lines += [
            f'\n## {axis} sweep (gsdrive, {other})\n',
            f'| {axis} | n | ' + ' | '.join(HEADERS[k] for k in SWEEP_METRICS) + ' |',
            '|' + '---|' * (len(SWEEP_METRICS) + 2),
        ]
        for v, stats in points.items():
            n = len(stats['er']['seeds'])
            lines.append(
                f'| {v} | {n} | ' + ' | '.join(_cell(stats, k) for k in SWEEP_METRICS) + ' |'
            )
    lines += ['\nRAD-style baseline: what the sim cannot express (`baselines.RAD_GAPS`):\n']
    lines += [f'- {gap}' for gap in meta['rad_gaps']]
    return '\n'.join(lines) + '\n'


# --- the command -----------------------------------------------------------------------------


def run(args: Args) -> dict[str, Any]:
    """Every job (skipping those with a result file), then results.json and results.md."""
    args = args.resolved()
    if args.threads:
        torch.set_num_threads(args.threads)
    scenes = list(split_seeds(args.eval_split))[: args.test_count]
    jobs, sweeps = make_jobs(args)
    t0 = time.perf_counter()
    by_name: dict[str, list[dict[str, Any]]] = {}
    for job in jobs:
        path = args.out / 'runs' / job.name / f'{job.tag}.json'
        if path.exists():
            result = json.loads(path.read_text())
            log.info('%s %s: done (%s)', job.name, job.tag, path)
        else:
            log.info('%s %s: running', job.name, job.tag)
            result = run_job(args, job, scenes)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(result, indent=1, default=json_default) + '\n')
        by_name.setdefault(job.name, []).append(result)
    outcomes = {name: run_outcomes(runs) for name, runs in by_name.items()}
    trainer = trainer_args(args, args.seeds[0], args.init)
    for name, o in outcomes.items():
        if o is None:
            log.warning(
                '%s: a result file has no per-episode outcomes; no paired '
                'differences (remove runs/%s/*.json to re-evaluate)',
                name,
                name,
            )
    report: dict[str, Any] = {
        'meta': {
            'config': args.config,
            'updates': args.updates,
            'seeds': list(args.seeds),
            'preset': args.preset,
            'learning_rate': trainer.ppo.learning_rate,
            'kl_coef': trainer.ppo.kl_coef,
            'ent_coef': [trainer.ppo.ent_coef_start, trainer.ppo.ent_coef_end],
            'logit_scale': trainer.rl.logit_scale,
            'kl_estimator': trainer.rl.kl_estimator,
            'freeze': trainer.rl.freeze,
            'alpha_l': trainer.rl.alpha_l,
            'critic': trainer.rl.critic,
            'probe_variant': args.probe_variant,
            'value_norm': args.value_norm,
            'cycle': (
                None
                if args.cycle_episodes is None
                else dataclasses.asdict(CycleConfig(episodes=args.cycle_episodes))
            ),
            'num_envs': trainer.ppo.num_envs,
            'num_steps': trainer.ppo.num_steps,
            'training_scenes': {'train': args.scene_count, 'hazard_train': args.hazard_count},
            'eval_split': args.eval_split,
            'scenes': scenes,
            'modes': list(args.modes),
            'smoke': args.smoke,
            'init': None if args.init is None else str(args.init),
            'metrics': METRICS,
            'std': 'sample std over seeds (ddof=1); 0 for one seed',
            'rad_gaps': list(RAD_GAPS),
            'bootstrap': args.bootstrap.to_dict(),
            'wall_s': round(time.perf_counter() - t0, 1),
        },
        'methods': {
            name: method_stats(name, by_name, outcomes, args.bootstrap) for name in args.methods
        },
        'sweeps': {
            axis: {
                str(v): method_stats(name, by_name, outcomes, args.bootstrap)
                for v, name in points.items()
            }
            for axis, points in sweeps.items()
        },
        'runs': {
            name: {
                'seeds': [r['seed'] for r in runs],
                'config': {
                    k: v
                    for k, v in runs[0].items()
                    if k in ('init', 'action_head', 'sim_reward', 'trainer')
                },
                'train_wall_s': [r.get('train_wall_s') for r in runs],
                'eval_wall_s': [r['eval_wall_s'] for r in runs],
            }
            for name, runs in by_name.items()
        },
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / 'results.json').write_text(
        json.dumps(report, indent=1, default=json_default) + '\n'
    )
    (args.out / 'results.md').write_text(markdown(report))
    return report


def main() -> None:
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    report = run(tyro.cli(Args))
    print(markdown(report))  # noqa: T201 (CLI output)


if __name__ == '__main__':
    main()
