"""Imitation learning of the GSDrive policy from episode MCAPs, and its open-loop evaluation.

    python -m training.il train --train-episodes data/episodes/train --config small \
        --steps 3000 --out-dir runs/il_small
    python -m training.il train ... --resume runs/il_small/last.pt      # continue
    python -m training.il evaluate --checkpoint runs/il_small/last.pt \
        --train-episodes data/episodes/train --test-episodes data/episodes/test \
        --out reports/il_open_loop.json

`train` computes the trajectory clusters (k-means, seeded) from the training split, saves
them inside every checkpoint, and logs losses to TensorBoard under `<out_dir>/tb`.
`evaluate` reports minADE / minFDE over modes and ADE / FDE of the top mode on held-out
episodes, for the model and two baselines measured in the same run: constant velocity and
a single-mode MLP regressor fitted on the training split.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from gsdrive_msgs_py.core.episode import EpisodeReadError
from gsdrive_policy.core.checkpoint import load_checkpoint, save_checkpoint
from gsdrive_policy.core.clusters import assign_modes, kmeans_trajectories
from gsdrive_policy.core.config import PolicyConfig, get_config
from gsdrive_policy.core.losses import ILLoss, ILLossConfig, il_loss
from gsdrive_policy.core.observation import Observation, observation_from_core
from gsdrive_policy.core.policy import GSDrivePolicy
from training.data import DatasetConfig, Sample, load_samples
from training.metrics import MLPRegressor, constant_velocity, mlp_features, open_loop_metrics

log = logging.getLogger('training.il')


@dataclass(frozen=True)
class Train:
    """Train (or resume) a policy by imitation."""

    train_episodes: Path
    """Directory of training episode .mcap files (and/or sample .npz files: DAgger's)."""
    out_dir: Path = Path('runs/il')
    """Checkpoints (`last.pt`, `step_<n>.pt`) and TensorBoard logs (`tb/`) go here."""
    config: str = 'small'
    """Policy config: small, paper, image_free, or small_map / image_free_map (static
    obstacles and road edges: episodes that recorded `route/left_edge` and
    `route/right_edge`)."""
    action_head: Literal['residual', 'direct'] = 'residual'
    """The config's action head: 'residual' (the method) or 'direct' (the paper's ablation:
    logits from an MLP alone; RL's `direct_head` method starts from such a checkpoint)."""
    steps: int = 2000
    """Optimiser steps in total (a resumed run continues up to this)."""
    batch_size: int = 8
    lr: float = 3e-4
    """Peak learning rate (linear warm-up, then cosine decay to 5% of it)."""
    warmup_steps: int = 50
    weight_decay: float = 1e-4
    grad_clip: float = 5.0
    """Gradient norm clip."""
    seed: int = 0
    """Seeds clusters, batches, flow times and condition dropout."""
    log_every: int = 20
    checkpoint_every: int = 500
    resume: Path | None = None
    """Checkpoint to continue from (weights, optimiser, step)."""
    max_episodes: int = 0
    """Use at most this many training episodes (0: all)."""
    skip_damaged: bool = False
    """Skip truncated or corrupt episode files (a warning names each) instead of stopping."""
    device: str = 'cpu'
    threads: int = 0
    """torch threads (0: torch's default)."""


@dataclass(frozen=True)
class Evaluate:
    """Open-loop metrics of a checkpoint and both baselines on held-out episodes."""

    checkpoint: Path
    train_episodes: Path
    """Training split (fits the MLP baseline in this run)."""
    test_episodes: Path
    """Held-out episodes."""
    out: Path = Path('reports/il_open_loop.json')
    """Metrics JSON; a Markdown table is written beside it (.md)."""
    cfg_scale: float = 0.0
    """Guidance scale at inference (0: the checkpoint config's)."""
    ode_steps: int = 0
    """Flow ODE steps at inference (0: the checkpoint config's)."""
    mlp_steps: int = 1500
    seed: int = 0
    batch_size: int = 32
    max_episodes: int = 0
    device: str = 'cpu'


def episode_files(root: Path, limit: int = 0) -> list[Path]:
    """The episode .mcap and sample .npz files under `root`, sorted (at most `limit` when
    > 0)."""
    files = sorted([*root.glob('*.mcap'), *root.glob('*.npz')]) if root.is_dir() else [root]
    files = [f for f in files if f.is_file()]
    if not files:
        raise FileNotFoundError(f'no episode .mcap (or sample .npz) files in {root}')
    return files[:limit] if limit > 0 else files


def dataset_config(cfg: PolicyConfig) -> DatasetConfig:
    if not cfg.use_images:
        return DatasetConfig(image_width=0, image_height=0, spec=cfg.spec, grid=cfg.grid)
    return DatasetConfig(
        image_width=cfg.image_width, image_height=cfg.image_height, spec=cfg.spec, grid=cfg.grid
    )


def observation(sample: Sample, cfg: PolicyConfig, device: torch.device) -> Observation:
    """The policy input of one sample (B = 1)."""
    images = rig = None
    if cfg.use_images:
        if sample.rig is None:
            raise ValueError(f'{sample.episode}: no camera rig recorded; cannot use images')
        rig = sample.rig.scaled(cfg.image_width, cfg.image_height)
        images = [sample.images[c.name] for c in rig.cameras]
    return observation_from_core(
        images, rig, sample.ego, sample.route, sample.detections, cfg, device
    )


class Batches:
    """Observations and targets of a sample list, batched on demand.

    A state policy's observations are built once. A camera policy's are built per batch
    from the samples' uint8 images: held as float tensors they took ~0.5 MB a sample (26 GB
    for a 50k-sample DAgger dataset), as uint8 a quarter of that at the recorded size and
    ~130 kB at the policy's; building them costs a few ms a sample beside a step's
    forward and backward pass."""

    def __init__(
        self,
        samples: list[Sample],
        cfg: PolicyConfig,
        device: torch.device,
        lazy: bool | None = None,
    ) -> None:
        """`lazy`: build observations per batch (None: for camera configs)."""
        if not samples:
            raise ValueError('no samples (episodes too short for the trajectory horizon?)')
        self.cfg, self.device = cfg, device
        self.lazy = cfg.use_images if lazy is None else lazy
        self.samples = samples if self.lazy else None
        self.obs = None if self.lazy else [observation(s, cfg, device) for s in samples]
        self.gt = torch.from_numpy(np.stack([s.future_xy for s in samples])).to(device)
        self.speed = torch.tensor(
            [s.ego.speed_mps for s in samples], dtype=torch.float32, device=device
        )

    def __len__(self) -> int:
        return self.gt.shape[0]

    def item(self, i: int) -> Observation:
        """Sample i's observation (B = 1)."""
        if self.lazy:
            return observation(self.samples[i], self.cfg, self.device)
        return self.obs[i]

    def get(self, idx: torch.Tensor) -> tuple[Observation, torch.Tensor]:
        return Observation.collate([self.item(i) for i in idx.tolist()]), self.gt[idx]


def train(args: Train) -> Path:
    """Run IL; returns the path of the last checkpoint."""
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(args.seed)
    start_step, optimizer_state = 0, None
    if args.resume is not None:
        ck = load_checkpoint(args.resume, device)
        policy, cfg, start_step, optimizer_state = ck.policy, ck.config, ck.step, ck.optimizer
        if cfg.name != args.config or cfg.logits.action_head != args.action_head:
            raise ValueError(
                f'{args.resume} holds config {cfg.name!r} with the '
                f'{cfg.logits.action_head} head, not {args.config!r} with the '
                f'{args.action_head} head'
            )
        policy.train()
    else:
        cfg = get_config(args.config)
        cfg = dataclasses.replace(
            cfg, logits=dataclasses.replace(cfg.logits, action_head=args.action_head)
        )
    files = episode_files(args.train_episodes, args.max_episodes)
    samples = load_samples(files, dataset_config(cfg), args.skip_damaged)
    data = Batches(samples, cfg, device)
    rig = next((s.rig for s in samples if s.rig is not None), None)
    if args.resume is None:
        clusters = kmeans_trajectories(data.gt.cpu(), cfg.flow.num_modes, gen)
        policy = GSDrivePolicy(cfg, clusters.centers).to(device)
        log.info(
            'clusters: %s trajectories per mode, inertia %.3f m^2',
            clusters.counts.tolist(),
            float(clusters.inertia),
        )
    opt = torch.optim.AdamW(policy.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    if optimizer_state is not None:
        opt.load_state_dict(optimizer_state)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, args.warmup_steps, args.steps), last_epoch=-1
    )
    for group in opt.param_groups:  # resume at the right point of the schedule
        group['lr'] = args.lr * lr_factor(start_step, args.warmup_steps, args.steps)
    sched.last_epoch = start_step
    labels = assign_modes(data.gt, policy.centers)
    loss_cfg = ILLossConfig()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    tb = SummaryWriter(str(args.out_dir / 'tb'))
    meta = {
        'args': {k: str(v) for k, v in asdict(args).items()},
        'episodes': len(files),
        'samples': len(data),
    }
    last = args.out_dir / 'last.pt'
    t0 = time.monotonic()
    bar = tqdm(
        range(start_step, args.steps),
        initial=start_step,
        total=args.steps,
        desc=f'IL {cfg.name}',
        dynamic_ncols=True,
    )
    params = list(policy.parameters())
    for step in bar:
        loss, grad = il_step(
            policy, data, labels, gen, args.batch_size, loss_cfg, opt, params, args.grad_clip
        )
        sched.step()
        if not math.isfinite(float(loss.total)):
            raise FloatingPointError(f'IL loss became {float(loss.total)} at step {step}')
        if step % args.log_every == 0 or step == args.steps - 1:
            for name, value in loss._asdict().items():
                tb.add_scalar(f'losses/{name}', float(value), step)
            tb.add_scalar('charts/grad_norm', float(grad), step)
            tb.add_scalar('charts/lr', opt.param_groups[0]['lr'], step)
            tb.add_scalar(
                'charts/samples_per_s',
                (step - start_step + 1) * args.batch_size / (time.monotonic() - t0),
                step,
            )
            bar.set_postfix(loss=f'{float(loss.total):.3f}', mse=f'{float(loss.mse):.3f}')
        if (step + 1) % args.checkpoint_every == 0 or step == args.steps - 1:
            meta['loss'] = {k: float(v) for k, v in loss._asdict().items()}
            meta['wall_s'] = time.monotonic() - t0
            save_checkpoint(last, policy, step + 1, rig, opt.state_dict(), meta)
            if (step + 1) % args.checkpoint_every == 0:
                save_checkpoint(
                    args.out_dir / f'step_{step + 1}.pt', policy, step + 1, rig, None, meta
                )
    tb.close()
    if not last.exists():  # a resume that had nothing left to do
        save_checkpoint(last, policy, start_step, rig, opt.state_dict(), meta)
    return last


def il_step(
    policy: GSDrivePolicy,
    data: Batches,
    labels: torch.Tensor,
    generator: torch.Generator,
    batch_size: int,
    loss_config: ILLossConfig,
    optimizer: torch.optim.Optimizer,
    params: list[torch.nn.Parameter],
    grad_clip: float,
    before_clip: Callable[[], None] | None = None,
) -> tuple[ILLoss, torch.Tensor]:
    """One IL gradient step on a batch drawn from `data` with `generator` (the IL stage's,
    and the cyclic loop's IL phases'). `before_clip` runs between backward and the clip
    (data-parallel: the gradient average). Returns the loss terms and the gradient norm."""
    idx = torch.randperm(len(data), generator=generator)[:batch_size]
    obs, gt = data.get(idx)
    out = policy.forward_train(obs, gt, generator, labels[idx.to(labels.device)])
    loss = il_loss(out, loss_config)
    optimizer.zero_grad(set_to_none=True)
    loss.total.backward()
    if before_clip is not None:
        before_clip()
    grad = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    optimizer.step()
    return loss, grad


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up over `warmup` steps, then cosine decay to 0.05 at `total`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * progress))


def fit_mlp(data: Batches, steps: int, seed: int, max_agents: int = 8) -> MLPRegressor:
    """The single-mode MLP baseline, trained with MSE on the training split.

    The learning rate decays to zero (cosine), so the result is a converged fit rather than
    one step of a fixed-rate wobble (which side of a close call it lands on would depend
    on the stopping step and the CPU's matrix kernels).
    """
    feats = torch.cat(
        [
            mlp_features(o.ego, o.route, o.detections, o.detection_mask, max_agents)
            for o in map(data.item, range(len(data)))
        ]
    )
    gen = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        mlp = MLPRegressor(feats.shape[1]).to(feats.device)
    opt = torch.optim.Adam(mlp.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(steps, 1))
    for _ in range(steps):
        idx = torch.randperm(len(data), generator=gen)[:64].to(feats.device)
        loss = (mlp(feats[idx])[:, 0] - data.gt[idx]).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    return mlp.eval()


def evaluate(args: Evaluate) -> dict:
    """Metrics JSON of the model and both baselines on the held-out episodes."""
    device = torch.device(args.device)
    ck = load_checkpoint(args.checkpoint, device)
    cfg = ck.config
    dcfg = dataset_config(cfg)
    test = Batches(
        load_samples(episode_files(args.test_episodes, args.max_episodes), dcfg), cfg, device
    )
    train_data = Batches(
        load_samples(episode_files(args.train_episodes, args.max_episodes), dcfg), cfg, device
    )
    mlp = fit_mlp(train_data, args.mlp_steps, args.seed)
    preds: dict[str, list] = {'model': [], 'constant_velocity': [], 'mlp_regressor': []}
    probs: dict[str, list] = {k: [] for k in preds}
    with torch.no_grad():
        for start in range(0, len(test), args.batch_size):
            idx = torch.arange(start, min(start + args.batch_size, len(test)))
            obs, _ = test.get(idx)
            out = ck.policy.act(
                obs, cfg_scale=args.cfg_scale or None, ode_steps=args.ode_steps or None
            )
            preds['model'].append(out.trajectories.float())
            probs['model'].append(out.mode_probs.float())
            preds['constant_velocity'].append(constant_velocity(test.speed[idx]))
            preds['mlp_regressor'].append(
                mlp(mlp_features(obs.ego, obs.route, obs.detections, obs.detection_mask))
            )
    result = {
        'config': cfg.name,
        'checkpoint': str(args.checkpoint),
        'checkpoint_step': ck.step,
        'cfg_scale': args.cfg_scale or cfg.flow.cfg_scale,
        'ode_steps': args.ode_steps or cfg.flow.ode_steps,
        'seed': args.seed,
        'test_episodes': str(args.test_episodes),
        'methods': {},
    }
    for name, chunks in preds.items():
        pred = torch.cat(chunks)
        p = torch.cat(probs[name]) if probs[name] else torch.ones(pred.shape[:2])
        result['methods'][name] = open_loop_metrics(pred, p, test.gt.float())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + '\n')
    args.out.with_suffix('.md').write_text(markdown_table(result))
    return result


def markdown_table(result: dict) -> str:
    rows = [
        f'Open-loop, held-out episodes ({result["test_episodes"]}), config '
        f'`{result["config"]}`, checkpoint step {result["checkpoint_step"]}, CFG scale '
        f'{result["cfg_scale"]}, {result["ode_steps"]} ODE steps.',
        '',
        '| method | minADE [m] | minFDE [m] | top-mode ADE [m] | top-mode FDE [m] | samples |',
        '|---|---|---|---|---|---|',
    ]
    for name, m in result['methods'].items():
        rows.append(
            f'| {name} | {m["min_ade_m"]:.3f} | {m["min_fde_m"]:.3f} | '
            f'{m["top_ade_m"]:.3f} | {m["top_fde_m"]:.3f} | {m["samples"]} |'
        )
    return '\n'.join(rows) + '\n'


def main() -> None:
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    cmd = tyro.cli(
        Annotated[Train, tyro.conf.subcommand('train')]
        | Annotated[Evaluate, tyro.conf.subcommand('evaluate')]
    )
    try:
        if isinstance(cmd, Train):
            print(train(cmd))  # noqa: T201 (CLI output)
        else:
            print(json.dumps(evaluate(cmd)['methods'], indent=2))  # noqa: T201 (CLI output)
    except EpisodeReadError as exc:  # a damaged file: its name and the way out, no traceback
        log.error('%s', exc)
        raise SystemExit(2) from None


if __name__ == '__main__':
    main()
