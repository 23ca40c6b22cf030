"""DAgger: drive the policy, label every visited state with the privileged expert, retrain.

    python -m training.dagger --out-dir runs/dagger_image_free --config image_free_map \
        --iterations 4 --steps-per-iteration 1500
    python -m training.dagger ... --init runs/il_small/last.pt --config small_map  # from IL
    # interrupted? the same command resumes (data, checkpoints and scores already made are
    # kept; a training stage resumes from its last partial checkpoint)

Iteration i:
1. **Collect**: every training scene (`--train-scenes` first seeds of 'train', plus
   `--hazard-scenes` of 'hazard_train'), in each agent mode of `--modes`, one episode each,
   from a reset with noise (`--reset-*`: where the log never starts). At every step the
   executed action is, independently per car, the expert's waypoint with probability
   beta_i = beta0 * beta_decay^i and the current policy's greedy anchor otherwise (the
   DAgger mixture; iteration 0 without `--init` has no policy and is the expert alone),
   then pushed by an injected deviation now and then (`--deviation-*`, DART style). Every
   visited state is labelled with the privileged expert's plan from it
   (`gsdrive_sim.core.expert.Expert.plan`: its 6-point, 0.5 s trajectory and anchor pair),
   not with what was driven. The samples go to `data/iter_<i>.npz` (`training.sample_file`,
   which `python -m training.il train --train-episodes <dir>` reads too).
2. **Train**: the policy continues (weights and optimiser; not from scratch) for
   `--steps-per-iteration` IL steps on the aggregate of every iteration's data so far, with
   the IL stage's losses (`training.il.il_step`). Iteration 0 without `--init` builds the
   network with trajectory clusters from its data. `ckpt/iter_<i>.pt`, and `last.pt`.
3. **Validate**: the new policy drives `--val-scenes` validation scenes (greedy, no noise,
   both agent modes) beside constant velocity; `val/iter_<i>.json` holds the scores and the
   paired comparison (`training.paired_stats`), and `scores.json` the table of iterations.

Every setting is chosen on validation; the test split is for the final tables
(`training.closed_loop --split test --count 200`). TensorBoard logs go to `<out-dir>/tb`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from gsdrive_msgs_py.core import CameraRig, check_grid_hash, nuscenes_rig
from gsdrive_policy.core.checkpoint import load_checkpoint, save_checkpoint
from gsdrive_policy.core.clusters import assign_modes, kmeans_trajectories
from gsdrive_policy.core.config import PolicyConfig, get_config
from gsdrive_policy.core.losses import ILLossConfig
from gsdrive_policy.core.observation import Observation, observation_from_core
from gsdrive_policy.core.policy import GSDrivePolicy
from gsdrive_sim.core.drive import constant_velocity_driver
from gsdrive_sim.core.expert import Expert
from gsdrive_sim.core.perturb import DeviationSchedule, Deviator
from gsdrive_sim.core.scenario import cached_scenario, split_seeds
from gsdrive_sim.core.sim import SimConfig, Simulator
from gsdrive_sim.core.state import SimState
from training import closed_loop
from training.data import Sample
from training.il import Batches, il_step, lr_factor
from training.sample_file import load_sample_file, save_samples

log = logging.getLogger('training.dagger')


@dataclass(frozen=True)
class Args:
    """DAgger with the privileged expert (see the module docstring)."""

    out_dir: Path = Path('runs/dagger')
    """Run folder: data/, ckpt/, val/, tb/, scores.json, args.json."""
    config: str = 'image_free_map'
    """Policy config (used when there is no --init): image_free_map, small_map, ..."""
    init: Path | None = None
    """Checkpoint to start from (an IL policy); None: iteration 0 is the expert alone."""
    iterations: int = 4
    beta0: float = 1.0
    """Expert share of the executed actions at iteration 0 (forced to 1 without --init)."""
    beta_decay: float = 0.5
    """beta_i = beta0 * beta_decay^i."""
    train_scenes: int = 600
    """The first seeds of the 'train' split (the pool the iterations drive)."""
    hazard_scenes: int = 0
    """The first seeds of the 'hazard_train' split, added to the pool."""
    modes: tuple[str, ...] = ('log_replay', 'reactive')
    """Agent modes: every scene is driven in each."""
    scenes_per_iteration: int = 0
    """Scenes an iteration drives (0: all); fewer rotate through the list, so successive
    iterations cover every scene."""
    episodes_per_scene: int = 2
    """Episodes per scene and agent mode (one batch of its simulator: other reset noise,
    mixture draws and deviations)."""
    wave: int = 16
    """Scene-modes stepped together (one policy forward for all their episodes)."""
    reset_lateral_noise_m: float = 0.5
    """Std of the lateral start offset of a collected episode [m] (0 in validation)."""
    reset_yaw_noise_rad: float = 0.1
    reset_speed_noise_mps: float = 1.0
    deviation_probability: float = 0.08
    """Chance per step that an injected deviation starts (collection only)."""
    deviation_max_steps: int = 3
    deviation_lateral_m: float = 0.8
    steps_per_iteration: int = 1500
    """IL steps of each iteration's training."""
    batch_size: int = 32
    lr: float = 5e-4
    """Peak learning rate of each iteration (linear warm-up, cosine decay)."""
    warmup_steps: int = 50
    weight_decay: float = 1e-4
    grad_clip: float = 5.0
    checkpoint_every: int = 250
    """Partial checkpoints of a training stage (resume point) every this many steps."""
    val_scenes: int = 50
    """The first seeds of 'val' driven after each iteration (both agent modes)."""
    width: int = 224
    """Rendered camera width for image configs [px] (resized to the policy's input)."""
    height: int = 128
    seed: int = 0
    device: str = 'cpu'
    threads: int = 0
    """torch threads (0: torch's default)."""

    def __post_init__(self) -> None:
        if (
            min(self.iterations, self.steps_per_iteration, self.wave, self.episodes_per_scene) < 1
            or self.scenes_per_iteration < 0
        ):
            raise ValueError(
                'iterations, steps_per_iteration, wave and episodes_per_scene '
                'must be >= 1, scenes_per_iteration >= 0'
            )
        if not (0.0 <= self.beta0 <= 1.0 and 0.0 <= self.beta_decay <= 1.0):
            raise ValueError('beta0 and beta_decay must be in [0, 1]')
        if (
            self.train_scenes < 0
            or self.hazard_scenes < 0
            or self.train_scenes + self.hazard_scenes < 1
        ):
            raise ValueError('drive at least one training scene')
        bad = set(self.modes) - {'log_replay', 'reactive'}
        if bad or not self.modes:
            raise ValueError(f'modes must be log_replay and/or reactive, got {self.modes}')


def beta(args: Args, iteration: int, has_policy: bool) -> float:
    """The expert's share of the executed actions in an iteration."""
    return args.beta0 * args.beta_decay**iteration if has_policy else 1.0


@dataclass
class _Scene:
    """The episodes of one scene and agent mode being driven (a batch of one simulator)."""

    name: str
    sim: Simulator
    expert: Expert
    state: SimState
    deviator: Deviator
    samples: list[list[Sample]]
    live: np.ndarray  # [E] bool
    visited: list[list[tuple[Simulator, SimState]]]


def _scenes(args: Args, iteration: int) -> list[tuple[int, bool]]:
    """The (scene seed, reactive) pairs an iteration drives: its share of the training
    scenes (`scenes_per_iteration` of them, rotating, so that successive iterations cover
    all), in every agent mode."""
    seeds = list(split_seeds('train'))[: args.train_scenes]
    if args.hazard_scenes:
        seeds += list(split_seeds('hazard_train'))[: args.hazard_scenes]
    k = args.scenes_per_iteration or len(seeds)
    start = (iteration * k) % len(seeds)
    mine = [seeds[(start + i) % len(seeds)] for i in range(min(k, len(seeds)))]
    return [(s, m == 'reactive') for s in mine for m in args.modes]


def _policy_images(
    sim: Simulator,
    state: SimState,
    b: int,
    rig: CameraRig,
    cfg: PolicyConfig,
) -> tuple[list[np.ndarray], dict[str, np.ndarray]]:
    """Element b's images (for the policy) and the same resized to the policy input (for
    the sample: as `training.data` resizes recorded ones)."""
    full = list(sim.render_rgb8(state, rig, b))
    size = (cfg.image_width, cfg.image_height)
    small = {
        c.name: cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        for c, img in zip(rig.cameras, full, strict=True)
    }
    return full, small


def collect(
    args: Args,
    iteration: int,
    policy: GSDrivePolicy | None,
    cfg: PolicyConfig,
    rig: CameraRig | None,
    progress: bool = True,
    visited: list[tuple[Simulator, SimState]] | None = None,
) -> list[Sample]:
    """Drive the iteration's training scenes in every agent mode with the mixture (E
    episodes each, batched in the scene's simulator); label every visited state.
    AnchorGridMismatch when `cfg`'s anchor grid is not the simulator's.

    Args:
        visited: When given, (simulator, one-element state) of every sample is appended, in
            the order of the returned samples (for checking the labels).
    """
    b_mix = beta(args, iteration, policy is not None)
    sim_cfg = SimConfig(
        reset_lateral_noise_m=args.reset_lateral_noise_m,
        reset_yaw_noise_rad=args.reset_yaw_noise_rad,
        reset_speed_noise_mps=args.reset_speed_noise_mps,
    )
    check_grid_hash(cfg.grid.hash, sim_cfg.anchor_grid, f'policy config {cfg.name!r}')
    rng = np.random.default_rng([args.seed, iteration, 7])
    schedule = DeviationSchedule(
        args.deviation_probability, 1, args.deviation_max_steps, args.deviation_lateral_m
    )
    device = torch.device(args.device)
    n_ep = args.episodes_per_scene
    jobs = _scenes(args, iteration)
    intr = (
        {c.name: c.intrinsics.scaled(cfg.image_width, cfg.image_height) for c in rig.cameras}
        if cfg.use_images and rig is not None
        else {}
    )
    out: list[Sample] = []
    bar = tqdm(
        total=len(jobs),
        desc=f'collect {iteration} (beta {b_mix:.2f})',
        disable=not progress,
        dynamic_ncols=True,
    )
    for w0 in range(0, len(jobs), args.wave):
        scenes = []
        for seed, reactive in jobs[w0 : w0 + args.wave]:
            sim = Simulator(
                cached_scenario(seed),
                dataclasses.replace(sim_cfg, reactive_agents=reactive),
                device,
            )
            mode = 'reactive' if reactive else 'log_replay'
            resets = [int(x) for x in rng.integers(2**31, size=n_ep)]
            scenes.append(
                _Scene(
                    f'dagger/iter_{iteration}/{seed}/{mode}',
                    sim,
                    Expert(sim),
                    sim.reset_batch(resets),
                    Deviator(schedule, n_ep, np.random.default_rng(resets)),
                    [[] for _ in range(n_ep)],
                    np.ones(n_ep, dtype=bool),
                    [[] for _ in range(n_ep)],
                )
            )
        while any(sc.live.any() for sc in scenes):
            active = [sc for sc in scenes if sc.live.any()]
            obs, images = [], []
            for sc in active:
                sim, st = sc.sim, sc.state
                seen = []  # per live episode: its small images and its wire-type inputs
                for e in np.flatnonzero(sc.live):
                    full, small = (
                        _policy_images(sim, st, int(e), rig, cfg) if cfg.use_images else (None, {})
                    )
                    inputs = (
                        sim.ego_state(st, int(e)),
                        sim.route(st, int(e)),
                        sim.detections(st, int(e)),
                    )
                    seen.append((small, inputs))
                    if policy is not None and b_mix < 1.0:
                        ego, route, dets = inputs
                        obs.append(observation_from_core(full, rig, ego, route, dets, cfg, device))
                images.append(seen)
            actions = None
            if obs:
                with torch.no_grad():
                    o = policy.act(Observation.collate(obs))
                actions = torch.stack([o.action_x, o.action_y], dim=1).cpu().numpy()
            row = 0
            for sc, seen in zip(active, images, strict=True):
                sim, st = sc.sim, sc.state
                plan = sc.expert.plan(st)
                wp = plan.waypoint_xy.clone()
                for k, e in enumerate(np.flatnonzero(sc.live)):
                    e = int(e)
                    small, (ego, route, dets) = seen[k]
                    if visited is not None:
                        sc.visited[e].append((sim, st.select(e)))
                    sc.samples[e].append(
                        Sample(
                            f'{sc.name}/{e}',
                            ego.stamp_ns,
                            small,
                            intr,
                            rig,
                            dets,
                            ego,
                            route,
                            plan.trajectory_xy[e].cpu().numpy().astype(np.float32),
                            (int(plan.action_xy[e, 0]), int(plan.action_xy[e, 1])),
                        )
                    )
                    if actions is not None:
                        if rng.random() >= b_mix:
                            wp[e] = sim.waypoint_from_action(actions[row : row + 1])[0]
                        row += 1
                wp, _ = sc.deviator(wp)
                sc.state, res = sim.step(st, wp)
                ended = (res.terminated | res.truncated).cpu().numpy() & sc.live
                for e in np.flatnonzero(ended):
                    out.extend(sc.samples[int(e)])
                    if visited is not None:
                        visited.extend(sc.visited[int(e)])
                sc.live &= ~ended
                if not sc.live.any():
                    bar.update(1)
    bar.close()
    return out


def _new_policy(
    cfg: PolicyConfig, samples: Sequence[Sample], gen: torch.Generator, device: torch.device
) -> GSDrivePolicy:
    gt = torch.from_numpy(np.stack([s.future_xy for s in samples]))
    clusters = kmeans_trajectories(gt, cfg.flow.num_modes, gen)
    return GSDrivePolicy(cfg, clusters.centers).to(device)


def train_stage(
    args: Args,
    iteration: int,
    data: Batches,
    policy: GSDrivePolicy,
    optimizer_state: dict | None,
    rig: CameraRig | None,
    tb: SummaryWriter,
    start_step: int = 0,
) -> tuple[GSDrivePolicy, dict]:
    """`steps_per_iteration` IL steps on the aggregate (resuming at `start_step`)."""
    # Deterministic in (seed, iteration, start step): a resumed stage draws anew from where
    # it stopped (the same run uninterrupted draws other batches from there on).
    gen = torch.Generator().manual_seed((args.seed * 1000 + iteration) * 100_003 + start_step)
    opt = torch.optim.AdamW(policy.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    if optimizer_state is not None:
        opt.load_state_dict(optimizer_state)
    total = args.steps_per_iteration
    for group in opt.param_groups:
        group['lr'] = args.lr * lr_factor(start_step, args.warmup_steps, total)
    labels = assign_modes(data.gt, policy.centers)
    params = list(policy.parameters())
    loss_cfg = ILLossConfig()
    policy.train()
    partial = args.out_dir / 'ckpt' / f'iter_{iteration}.partial.pt'
    global_step = iteration * total
    bar = tqdm(
        range(start_step, total),
        initial=start_step,
        total=total,
        desc=f'train {iteration}',
        dynamic_ncols=True,
    )
    for step in bar:
        for group in opt.param_groups:
            group['lr'] = args.lr * lr_factor(step, args.warmup_steps, total)
        loss, grad = il_step(
            policy, data, labels, gen, args.batch_size, loss_cfg, opt, params, args.grad_clip
        )
        total_loss = float(loss.total.detach())
        if not math.isfinite(total_loss):
            raise FloatingPointError(
                f'IL loss became {total_loss} at iteration {iteration} step {step}'
            )
        if step % 20 == 0 or step == total - 1:
            for name, value in loss._asdict().items():
                tb.add_scalar(f'losses/{name}', float(value), global_step + step)
            tb.add_scalar('charts/grad_norm', float(grad), global_step + step)
            tb.add_scalar('charts/lr', opt.param_groups[0]['lr'], global_step + step)
            bar.set_postfix(loss=f'{total_loss:.3f}', mse=f'{float(loss.mse):.3f}')
        if (step + 1) % args.checkpoint_every == 0 and step + 1 < total:
            save_checkpoint(
                partial,
                policy,
                step + 1,
                rig,
                opt.state_dict(),
                {'iteration': iteration, 'stage_step': step + 1},
            )
    policy.eval()
    partial.unlink(missing_ok=True)
    return policy, opt.state_dict()


def validate(args: Args, policy: GSDrivePolicy, rig: CameraRig | None) -> dict:
    """Greedy closed loop on the first `val_scenes` val seeds, both agent modes, beside
    constant velocity (paired)."""
    seeds = list(split_seeds('val'))[: args.val_scenes]
    drivers = {
        'policy': closed_loop.policy_driver(policy, rig),
        'constant_velocity': constant_velocity_driver,
    }
    results = closed_loop.evaluate_methods(
        drivers, seeds, (False, True), SimConfig(), device=args.device, progress=True
    )
    summary = closed_loop.summarise(results)
    paired = closed_loop.paired_report(results, 'constant_velocity')
    outcomes: dict[str, int] = {}
    for r in results:
        if r.method == 'policy':
            outcomes[r.trace.outcome] = outcomes.get(r.trace.outcome, 0) + 1
    return {
        'summary': summary,
        'paired': paired,
        'policy_outcomes': outcomes,
        'episodes': [
            {
                'method': r.method,
                'scene_seed': r.scene_seed,
                'reactive': r.reactive,
                'outcome': r.trace.outcome,
                'steps': int(r.trace.reward.shape[0]),
                **r.metrics.to_dict(),  # as training.closed_loop's rows: paired_stats reads them
            }
            for r in results
        ],
    }


def _val_row(iteration: int, val: dict, wall: dict) -> dict:
    agg = val['summary']['policy']['all']
    n = sum(val['policy_outcomes'].values())
    o = val['policy_outcomes']
    return {
        'iteration': iteration,
        'sr': agg['success_rate'],
        'cr': agg['collision_rate'],
        'er': agg['episode_reward'],
        'off_road': (o.get('off_road', 0) + o.get('deviated', 0) + o.get('wrong_way', 0))
        / max(n, 1),
        'static_collision': o.get('collided_static', 0) / max(n, 1),
        'cv_sr': val['summary']['constant_velocity']['all']['success_rate'],
        **{f'wall_{k}_s': round(v, 1) for k, v in wall.items()},
    }


def run(args: Args) -> dict:
    """All iterations (resuming whatever an earlier run of the same folder finished)."""
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    out = args.out_dir
    for sub in ('data', 'ckpt', 'val'):
        (out / sub).mkdir(parents=True, exist_ok=True)
    args_json = out / 'args.json'
    mine = {k: str(v) for k, v in asdict(args).items()}
    if args_json.exists():
        old = json.loads(args_json.read_text())
        diff = {
            k
            for k in mine
            if k not in ('iterations', 'threads', 'device') and old.get(k) != mine[k]
        }
        if diff:
            raise ValueError(
                f'{out} holds a run with other settings ({sorted(diff)}); use another --out-dir'
            )
    args_json.write_text(json.dumps(mine, indent=1) + '\n')
    tb = SummaryWriter(str(out / 'tb'))
    policy: GSDrivePolicy | None = None
    opt_state = None
    rig: CameraRig | None = None
    if args.init is not None:
        ck = load_checkpoint(args.init, device)
        policy, cfg, opt_state, rig = ck.policy, ck.config, None, ck.rig
        policy.eval()
    else:
        cfg = get_config(args.config)
    if cfg.use_images:
        rig = (rig or nuscenes_rig()).scaled(args.width, args.height)
    scores_path = out / 'scores.json'
    scores = json.loads(scores_path.read_text()) if scores_path.exists() else []
    data: list[Sample] = []
    for it in range(args.iterations):
        wall: dict[str, float] = {}
        ck_path = out / 'ckpt' / f'iter_{it}.pt'
        data_path = out / 'data' / f'iter_{it}.npz'
        if data_path.exists():
            new = load_sample_file(data_path)
        else:
            t0 = time.monotonic()
            new = collect(args, it, policy, cfg, rig)
            save_samples(data_path, new)
            wall['collect'] = time.monotonic() - t0
            log.info('iteration %d: %d samples collected in %.0f s', it, len(new), wall['collect'])
        data.extend(new)
        tb.add_scalar('data/samples', len(data), it)
        if ck_path.exists():
            ck = load_checkpoint(ck_path, device)
            policy, opt_state = ck.policy, ck.optimizer
            policy.eval()
        else:
            t0 = time.monotonic()
            batches = Batches(data, cfg, device)
            start = 0
            partial = out / 'ckpt' / f'iter_{it}.partial.pt'
            if partial.exists():
                ck = load_checkpoint(partial, device)
                policy, opt_state, start = ck.policy, ck.optimizer, ck.step
            elif policy is None:
                gen = torch.Generator().manual_seed(args.seed)
                policy = _new_policy(cfg, data, gen, device)
            policy, opt_state = train_stage(args, it, batches, policy, opt_state, rig, tb, start)
            meta = {'iteration': it, 'samples': len(data), 'beta': beta(args, it, True)}
            save_checkpoint(
                ck_path, policy, (it + 1) * args.steps_per_iteration, rig, opt_state, meta
            )
            save_checkpoint(
                out / 'last.pt', policy, (it + 1) * args.steps_per_iteration, rig, opt_state, meta
            )
            wall['train'] = time.monotonic() - t0
        val_path = out / 'val' / f'iter_{it}.json'
        if not val_path.exists():
            t0 = time.monotonic()
            val = validate(args, policy, rig)
            wall['val'] = time.monotonic() - t0
            val_path.write_text(json.dumps(val, indent=1, default=closed_loop.json_default) + '\n')
            row = _val_row(it, val, wall)
            row['samples'] = len(data)
            scores = [r for r in scores if r['iteration'] != it] + [row]
            scores_path.write_text(json.dumps(scores, indent=1) + '\n')
            for key in ('sr', 'cr', 'er', 'off_road'):
                tb.add_scalar(f'val/{key}', row[key], it)
            log.info(
                'iteration %d val: SR %.3f CR %.3f off-road %.3f (CV SR %.3f)',
                it,
                row['sr'],
                row['cr'],
                row['off_road'],
                row['cv_sr'],
            )
    tb.close()
    return {'scores': scores, 'last': str(out / 'last.pt')}


def main() -> None:
    logging.basicConfig(level=logging.INFO, format='%(message)s')
    res = run(tyro.cli(Args))
    for row in res['scores']:
        print(json.dumps(row))  # noqa: T201 (CLI output)


if __name__ == '__main__':
    main()
