"""Reconstruct a Gaussian scene from an episode MCAP, or update one with a new drive.

    python -m training.reconstruct fit --episode drive_a.mcap --out scene_a.npz
    python -m training.reconstruct update --scene scene_a.npz --episode drive_b.mcap \
        --out scene_b.npz
    ros2 run gsdrive_sim sim_node --ros-args -p scene_file:=scene_a.npz

`fit` initialises Gaussians from the episode's LiDAR / depth points and optimises them
through the project's rasterizer (`gsdrive_sim.core.recon`: L1 + SSIM + depth, densify and
prune), with the tracked objects seen on enough pixels fitted in their box frames;
`update` starts from an existing scene, seeds Gaussians where the new drive sees
geometry the scene does not explain, and optimises on the new drive (keeping the scene's
actors, road map and scenario). A scene of a procedural episode keeps its seed (the sim
draws that scenario); any other episode's scene carries a scenario built from its log
(`gsdrive_sim.core.log_scenario`), so it drives the sim node the same way. Every
`--holdout-every`-th frame is held out and scored (PSNR, SSIM against the logged images,
actor pixels excluded; and against the true scene for procedural episodes). A progress bar
shows the losses, TensorBoard gets `losses/*`, `charts/*` and `eval/*` under `--logdir`,
and a JSON report lands beside the scene (`<out>.json`).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from gsdrive_msgs_py.core.episode import EpisodeReader
from gsdrive_sim.core.gaussians import GaussianSet
from gsdrive_sim.core.log_scenario import attach_log_scenario, scenario_from_frames
from gsdrive_sim.core.recon.actors import actor_tracks
from gsdrive_sim.core.recon.init import init_gaussians
from gsdrive_sim.core.recon.optimize import (
    ReconConfig,
    Reconstruction,
    render_frame,
)
from gsdrive_sim.core.recon.optimize import evaluate_views as evaluate
from gsdrive_sim.core.recon.scene_out import procedural_seed, reconstructed_scene
from gsdrive_sim.core.recon.update import update_init
from gsdrive_sim.core.recon.views import ViewSet, load_views, split_frames
from gsdrive_sim.core.render import RasterConfig
from gsdrive_sim.core.scene import GaussianScene

log = logging.getLogger('training.reconstruct')


@dataclass(frozen=True)
class Common:
    """Options of both commands."""

    episode: Path
    """The episode MCAP to fit (its first episode)."""
    out: Path
    """The scene file to write (.npz; the report goes to <out>.json)."""
    recon: ReconConfig = field(default_factory=ReconConfig)
    """Optimisation settings."""
    holdout_every: int = 4
    """Hold out every n-th frame for evaluation (0: none)."""
    frame_every: int = 1
    """Use every n-th frame of the episode."""
    max_frames: int | None = None
    """Use at most this many frames."""
    voxel_m: float = 0.15
    """Voxel edge of the point initialisation [m]."""
    max_points: int = 60_000
    """Most Gaussians the initialisation makes."""
    fit_actors: bool = True
    """Fit the tracked objects seen on enough pixels (else they keep template assets)."""
    eval_every: int = 500
    """Steps between held-out evaluations (0: only at the end)."""
    seed: int = 0
    """Seed of the frame order, the initialisation subset and the splits."""
    threads: int = 0
    """torch threads (0: torch's default)."""
    backend: str = 'auto'
    """Rasterizer backend."""
    device: str = 'cpu'
    """Torch device."""
    logdir: Path | None = None
    """TensorBoard folder (default: <out without suffix>_tb)."""


@dataclass(frozen=True)
class Fit(Common):
    """Reconstruct a scene from one episode."""


@dataclass(frozen=True, kw_only=True)
class Update(Common):
    """Refine an existing scene with a new episode of the same place."""

    scene: Path
    """The existing scene file."""
    rel_margin: float = 0.1
    """A new point is unexplained when it lies this fraction in front of the scene."""


@torch.no_grad()
def heldout_figure(
    gaussians: GaussianSet,
    views: ViewSet,
    frame: int,
    raster: RasterConfig,
    backend: str,
    path: Path,
    caption: str = '',
    label: str = '',
) -> None:
    """A PNG of one frame of `views`: the logged cameras above, the reconstruction below
    (`label` names the frame, `caption` the reconstruction)."""
    import cv2
    import numpy as np

    from gsdrive_sim.core.render_rig import to_rgb8
    from training.visualize import camera_grid

    color, _ = render_frame(gaussians, views, frame, raster, backend)
    logged = to_rgb8(views.images[frame])
    top = camera_grid(logged, views.camera_names, f'logged, {label or f"frame {frame}"}')
    bottom = camera_grid(to_rgb8(color), views.camera_names, f'reconstructed {caption}')
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate([top, bottom], 0))


def true_background(views: ViewSet, device: torch.device) -> GaussianSet | None:
    """The static Gaussians of the procedural scene an episode was recorded from."""
    seed = procedural_seed(views.info)
    if seed is None:
        return None
    from gsdrive_sim.core.scenario import cached_scenario

    return cached_scenario(seed).build_scene(device).background


def run(args: Fit | Update) -> dict:
    """Fit or update; write the scene and its JSON report; return the report."""
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(args.seed)
    views = load_views(args.episode, args.frame_every, args.max_frames)
    log_scenario = None
    if isinstance(args, Fit) and procedural_seed(views.info) is None:
        # Built first: a log the sim cannot drive fails before the optimisation, not after.
        frames = [f for f in EpisodeReader(args.episode) if f.episode_index == 0]
        log_scenario = scenario_from_frames(frames)
    train_idx, held_idx = split_frames(views.num_frames, args.holdout_every)
    train = views.subset(train_idx).to(device)
    held = views.subset(held_idx).to(device) if held_idx else None
    report: dict = {
        'command': type(args).__name__.lower(),
        'episode': str(args.episode),
        'frames': views.num_frames,
        'train_frames': train_idx,
        'heldout_frames': held_idx,
        'image_size': list(views.size),
        'config': json.loads(json.dumps(asdict(args), default=str)),
    }
    existing: GaussianScene | None = None
    if isinstance(args, Update):
        existing = GaussianScene.load(args.scene, device)
        init, added = update_init(
            existing.background,
            train,
            args.rel_margin,
            args.voxel_m,
            args.max_points,
            args.backend,
            gen,
        )
        report['gaussians_added'] = added
        report['scene'] = str(args.scene)
    else:
        init = init_gaussians(
            train, args.voxel_m, args.max_points, sh_degree=args.recon.sh_degree, generator=gen
        ).to(device)
    report['init_gaussians'] = len(init)
    tracks = (
        actor_tracks(train, args.recon.sh_degree) if args.fit_actors and existing is None else None
    )
    recon = Reconstruction(train, init, args.recon, gen, args.backend, actors=tracks)
    report['fitted_actors'] = [a.track_id for a in recon.fitted]
    truth = true_background(views, device) if held is not None else None
    logdir = args.logdir or args.out.with_name(args.out.stem + '_tb')
    writer = SummaryWriter(str(logdir))
    before = None
    if held is not None:
        before = evaluate(
            init if existing is None else existing.background,
            held,
            recon.raster,
            args.backend,
            truth,
        )
        report['heldout_before'] = before
    history = []
    t_opt = time.perf_counter()
    bar = tqdm(
        range(1, args.recon.iterations + 1), desc=report['command'], unit='it', mininterval=2.0
    )
    for it in bar:
        s = recon.step()
        bar.set_postfix(loss=f'{s.loss:.4f}', n=s.num_gaussians)
        writer.add_scalar('losses/total', s.loss, it)
        writer.add_scalar('losses/l1', s.l1, it)
        writer.add_scalar('losses/ssim', s.ssim, it)
        writer.add_scalar('losses/depth', s.depth, it)
        writer.add_scalar('charts/num_gaussians', s.num_gaussians, it)
        if (
            held is not None
            and args.eval_every
            and it % args.eval_every == 0
            and it < args.recon.iterations
        ):
            ev = evaluate(recon.gaussians(), held, recon.raster, args.backend, truth)
            history.append({'step': it, 'minutes': (time.perf_counter() - t_opt) / 60, **ev})
            for k, v in ev.items():
                writer.add_scalar(f'eval/{k}', v, it)
    optimise_s = time.perf_counter() - t_opt
    g = recon.gaussians()
    if held is not None:
        final = evaluate(g, held, recon.raster, args.backend, truth)
        history.append({'step': args.recon.iterations, 'minutes': optimise_s / 60, **final})
        for k, v in final.items():
            writer.add_scalar(f'eval/{k}', v, args.recon.iterations)
        report['heldout'] = final
        figure = args.out.with_name(args.out.stem + '_heldout.png')
        k = held.num_frames // 2
        heldout_figure(
            g,
            held,
            k,
            recon.raster,
            args.backend,
            figure,
            f'(PSNR {final["psnr_db"]:.2f} dB)',
            f'held-out frame {held_idx[k]}',
        )
        report['figure'] = str(figure)
    writer.close()
    report.update(
        history=history,
        n_gaussians=len(g),
        optimise_minutes=optimise_s / 60,
        minutes=(time.perf_counter() - t0) / 60,
    )
    meta = {'source_episode': str(args.episode), 'iterations': args.recon.iterations}
    if existing is not None:
        scene = GaussianScene(
            g.to('cpu'),
            existing.actors,
            existing.road_map,
            {**existing.metadata, 'updated_with': str(args.episode)},
        )
    else:
        scene = reconstructed_scene(g, views.info, views.detections, meta, recon.actor_gaussians())
        if log_scenario is not None:
            scene = attach_log_scenario(scene, log_scenario)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    scene.save(args.out)
    args.out.with_suffix('.json').write_text(json.dumps(report, indent=1))
    log.info(
        '%s: %d Gaussians, %.1f min%s',
        args.out,
        len(g),
        report['minutes'],
        '' if held is None else f', held-out PSNR {report["heldout"]["psnr_db"]:.2f} dB',
    )
    return report


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.INFO, format='%(message)s')
    args = tyro.extras.subcommand_cli_from_dict(
        {'fit': Fit, 'update': Update},
        args=argv,
        description='Reconstruct Gaussian scenes from episode MCAPs.',
    )
    run(args)


if __name__ == '__main__':
    main()
