"""Benchmark the 3DGS reconstruction on a procedural episode: quality against time.

    python bench/recon.py --out artifacts/bench/recon.json [--seed 20000] [--minutes 10]

Records the expert episode of a procedural scenario (six cameras at 224x128 with the
pseudo-LiDAR depth points), holds out every 4th frame, and fits the rest for `--minutes`
of wall time (or `--iterations` steps, whichever ends first), scoring the held-out frames
every `--eval-every-s` seconds: PSNR / SSIM against the logged images (actor pixels
excluded) and against the true scene's background. Then one iteration is profiled: the
rasterizer's forward + backward, the loss (L1 + SSIM + depth, forward + backward), the
Adam step and a densification call (amortised over `densify_every` steps), as shares of
their sum (medians). The default seed is
a validation scenario (settings were chosen on train seeds; none on test).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch
from pytorch_msssim import ssim as ms_ssim

from gsdrive_sim.core.recon.init import init_gaussians
from gsdrive_sim.core.recon.optimize import ReconConfig, Reconstruction
from gsdrive_sim.core.recon.views import load_views, split_frames
from gsdrive_sim.core.render import rasterize
from gsdrive_sim.ros.record_scenario import record_scenario
from training.reconstruct import evaluate, heldout_figure, true_background

GOALS = {'psnr_heldout_db': ('>=', 28.0), 'minutes': ('<=', 10.0)}
EVAL_RESERVE_S = 30.0  # kept for the final held-out evaluation


def median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, required=True)
    parser.add_argument('--seed', type=int, default=20000)
    parser.add_argument('--width', type=int, default=224)
    parser.add_argument('--height', type=int, default=128)
    parser.add_argument('--minutes', type=float, default=10.0)
    parser.add_argument('--iterations', type=int, default=100_000)
    parser.add_argument('--eval-every-s', type=float, default=60.0)
    parser.add_argument('--holdout-every', type=int, default=4)
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--repeats', type=int, default=15)
    parser.add_argument('--backend', default='auto')
    parser.add_argument('--device', default='cpu')
    parser.add_argument(
        '--png',
        type=Path,
        default=None,
        help='write a held-out frame, logged above reconstructed, here',
    )
    parser.add_argument(
        '--episode', type=Path, default=None, help='fit this episode instead of recording one'
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    with tempfile.TemporaryDirectory() as tmp:
        episode = args.episode or Path(tmp) / 'episode.mcap'
        if args.episode is None:
            record_scenario(
                args.seed, episode, args.width, args.height, device=device, backend=args.backend
            )
        views = load_views(episode)
    train_idx, held_idx = split_frames(views.num_frames, args.holdout_every)
    train, held = views.subset(train_idx).to(device), views.subset(held_idx).to(device)
    truth = true_background(views, device)
    gen = torch.Generator().manual_seed(0)
    # The schedule (densification until 60 %, the means' learning-rate decay) is laid out
    # over the steps that fit the budget, estimated from 20 steps after 5 of warm-up, with
    # the Gaussian count expected after densification (2.5x: measured on train seeds).
    t_start = time.perf_counter()
    init = init_gaussians(train, generator=gen).to(device)
    probe = Reconstruction(
        train,
        init,
        ReconConfig(iterations=25, densify_from=10**6),
        torch.Generator().manual_seed(1),
        args.backend,
    )
    for _ in range(5):
        probe.step()
    t0 = time.perf_counter()
    for _ in range(20):
        probe.step()
    per_step_s = (time.perf_counter() - t0) / 20
    budget_s = args.minutes * 60 - (time.perf_counter() - t_start)
    iterations = max(1, min(args.iterations, int(budget_s / (per_step_s * 1.6))))
    config = ReconConfig(iterations=iterations, densify_until=int(0.6 * iterations))
    recon = Reconstruction(train, init, config, gen, args.backend)
    history = []
    next_eval = time.perf_counter() + args.eval_every_s
    t_fit = time.perf_counter()
    for it in range(1, iterations + 1):
        recon.step()
        if time.perf_counter() >= next_eval and it < iterations:
            ev = evaluate(recon.gaussians(), held, recon.raster, args.backend, truth)
            history.append({'step': it, 'minutes': (time.perf_counter() - t_start) / 60, **ev})
            print(history[-1], flush=True)
            next_eval = time.perf_counter() + args.eval_every_s
        if time.perf_counter() - t_start > args.minutes * 60 - EVAL_RESERVE_S:
            break  # the final evaluation must fit the budget too
    fit_s = time.perf_counter() - t_fit
    minutes = (time.perf_counter() - t_start) / 60
    final = evaluate(recon.gaussians(), held, recon.raster, args.backend, truth)
    history.append({'step': recon.step_count, 'minutes': minutes, **final})

    if args.png is not None:
        k = held.num_frames // 2
        heldout_figure(
            recon.gaussians(),
            held,
            k,
            recon.raster,
            args.backend,
            args.png,
            f'after {minutes:.1f} min (PSNR {final["psnr_db"]:.2f} dB)',
            f'held-out frame {held_idx[k]} of scenario {args.seed}',
        )

    # One iteration, by stage (the trained state: its Gaussian count).
    width, height = train.size
    f = 0
    g = recon._live()

    def raster_fb() -> None:
        out = rasterize(
            g, train.viewmats[f], train.Ks[f], width, height, recon.raster, args.backend
        )
        (out.color.sum() + out.depth.sum() * 1e-3).backward()
        recon.optimizer.zero_grad(set_to_none=True)

    pred = train.images[f].clone().requires_grad_(True)
    target = train.images[(f + 1) % train.num_frames]

    def loss_fb() -> None:
        p = pred.permute(0, 3, 1, 2)
        loss = 0.8 * (pred - target).abs().mean() + 0.2 * (
            1 - ms_ssim(p, target.permute(0, 3, 1, 2), data_range=1.0, size_average=True)
        )
        loss.backward()
        pred.grad = None

    def adam() -> None:
        for p in recon.params.values():
            p.grad = torch.zeros_like(p)
        recon.optimizer.step()
        recon.optimizer.zero_grad(set_to_none=True)

    stages = {
        'rasterizer': median_ms(raster_fb, args.repeats),
        'loss': median_ms(loss_fb, args.repeats),
        'optimizer': median_ms(adam, args.repeats),
    }
    densify_call_ms = median_ms(lambda: recon.densify_and_prune(prune_large=False), 1)
    stages['densify'] = densify_call_ms / config.densify_every  # one call per densify_every
    total = sum(stages.values())
    result = {
        'seed': args.seed,
        'image_size': [width, height],
        'frames': views.num_frames,
        'train_frames': train_idx,
        'heldout_frames': held_idx,
        'psnr_heldout_db': final['psnr_db'],
        'ssim_heldout': final['ssim'],
        'psnr_truth_db': final.get('psnr_truth_db'),
        'ssim_truth': final.get('ssim_truth'),
        'minutes': minutes,
        'fit_minutes': fit_s / 60,
        'iterations': recon.step_count,
        'ms_per_iteration': fit_s * 1000 / recon.step_count,
        'n_gaussians': recon.num_gaussians,
        'init_gaussians': len(init),
        'stage_ms': stages,
        'stage_share': {k: v / total for k, v in stages.items()},
        'densify_call_ms': densify_call_ms,
        'history': history,
        'config': dataclasses.asdict(config),
        'threads': args.threads,
        'backend': args.backend,
        'device': str(device),
    }
    result['goals'] = {
        k: {
            'goal': f'{op} {v}',
            'value': result[k],
            'met': result[k] >= v if op == '>=' else result[k] <= v,
        }
        for k, (op, v) in GOALS.items()
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(
        json.dumps(
            {
                k: result[k]
                for k in (
                    'psnr_heldout_db',
                    'ssim_heldout',
                    'psnr_truth_db',
                    'minutes',
                    'iterations',
                    'n_gaussians',
                    'stage_share',
                )
            },
            indent=1,
        )
    )


if __name__ == '__main__':
    main()
