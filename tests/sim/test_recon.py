"""3DGS reconstruction from episode MCAPs: views, initialisation, optimisation with
densification, the lifelong update, and reconstructed scenes driving the sim session."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core import Detections, nuscenes_rig
from gsdrive_sim.core.gaussians import GaussianSet
from gsdrive_sim.core.recon.init import init_gaussians, knn_distance, voxel_downsample
from gsdrive_sim.core.recon.optimize import ReconConfig, Reconstruction
from gsdrive_sim.core.recon.update import unexplained_points, update_init
from gsdrive_sim.core.recon.views import (
    actor_mask,
    load_views,
    sparse_depth,
    split_frames,
)
from gsdrive_sim.core.scenario import cached_scenario
from gsdrive_sim.core.scene import GaussianScene
from gsdrive_sim.core.sim import SimConfig
from gsdrive_sim.ros.record_scenario import record_scenario

SEED = 0
SIM = SimConfig(scene_n_gaussians=5_000)


@pytest.fixture(scope='module')
def episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp('recon') / 'drive_a.mcap'
    record_scenario(SEED, path, 64, 32, sim_config=SIM, max_steps=8, lidar_stride=2)
    return path


def test_split_frames() -> None:
    assert split_frames(9, 4) == ([0, 1, 3, 4, 5, 7, 8], [2, 6])
    assert split_frames(3, 0) == ([0, 1, 2], [])
    with pytest.raises(ValueError, match='none for training'):
        split_frames(1, 1)
    with pytest.raises(ValueError, match='>= 0'):
        split_frames(4, -1)


def test_voxel_downsample_and_knn_distance() -> None:
    pts = torch.tensor([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.5, 0.2, 0.2]])
    out = voxel_downsample(pts, 1.0)
    assert torch.allclose(
        out.sort(0).values, torch.tensor([[0.2, 0.2, 0.2], [1.5, 0.2, 0.2]]).sort(0).values
    )
    grid = torch.stack(torch.meshgrid(*[torch.arange(4.0)] * 3, indexing='ij'), -1)
    d = knn_distance(grid.reshape(-1, 3), k=3, block=7)
    assert torch.allclose(d, torch.ones_like(d))  # every point has 3 neighbours at 1 m
    with pytest.raises(ValueError, match='voxel_m'):
        voxel_downsample(pts, 0.0)


def test_sparse_depth_and_actor_mask_by_hand() -> None:
    rig = nuscenes_rig(32, 16)
    T_ce = np.linalg.inv(rig.T_ego_camera)
    K = rig.K
    cam = rig.cameras[0]  # front: 1.7 m ahead of the rear axle, 1.51 m up
    x0 = cam.T_ego_camera[0, 3]
    pts = np.array([[x0 + 10.0, 0.0, 1.51], [x0 + 20.0, 0.0, 1.51]])  # one pixel, two depths
    depth = sparse_depth(pts, T_ce, K, 32, 16)
    assert depth[0, 8, 16] == pytest.approx(10.0) and (depth[0] > 0).sum() == 1
    assert (depth[3] == 0).all()  # the back camera sees neither
    det = Detections(
        0,
        center_m=[[x0 + 10.0, 0.0, 1.51]],
        size_m=[[4.0, 2.0, 1.6]],
        yaw_rad=[0.0],
        velocity_mps=[[0, 0, 0]],
        category=['car'],
        track_id=[1],
        score=[1.0],
    )
    mask = actor_mask(det, T_ce, K, 32, 16, dilate_px=0)
    # The box spans +-1 m laterally at 8-12 m: about f * 1 / 10 = 2 px either side.
    f = K[0, 0, 0]
    assert mask[0, 8, 16] and mask[0, 8, 16 + int(f / 12.0) - 1]
    assert not mask[0, 8, 16 + int(f / 8.0) + 2] and not mask[0, 0, 0]
    assert not mask[3].any()
    assert not actor_mask(Detections(0), T_ce, K, 32, 16).any()


def test_views_of_a_recorded_episode(episode: Path) -> None:
    views = load_views(episode)
    assert views.num_frames == 9 and views.size == (64, 32)
    assert views.images.shape == (9, 6, 32, 64, 3) and 0.0 <= views.images.min()
    assert views.points_world.shape[0] > 1000 and (views.depth > 0).any()
    assert views.masks.float().mean() > 0.5
    # The logged images are the sim's renders: the true scene renders them back.
    truth = cached_scenario(SEED).build_scene(n_gaussians=5_000).background
    rec = Reconstruction(views, truth, ReconConfig(iterations=1))
    ev = rec.evaluate(views.subset([0, 4]))
    assert ev['psnr_db'] > 40.0, ev


def test_fit_improves_and_densification_keeps_the_optimiser_aligned(episode: Path) -> None:
    views = load_views(episode)
    train = views.subset(split_frames(views.num_frames, 4)[0])
    init = init_gaussians(
        train, voxel_m=0.2, max_points=4000, generator=torch.Generator().manual_seed(0)
    )
    assert 1000 < len(init) <= 4000
    cfg = ReconConfig(
        iterations=60, densify_from=20, densify_every=20, densify_until=40, grad_threshold=0.0
    )  # every seen Gaussian densifies
    rec = Reconstruction(train, init, cfg, torch.Generator().manual_seed(0))
    before = rec.evaluate(train)['psnr_db']
    counts = []
    for _ in range(cfg.iterations):
        counts.append(rec.step().num_gaussians)
    assert counts[18] == len(init) and counts[19] > len(init)  # densified at step 20
    after = rec.evaluate(train)['psnr_db']
    assert after > before + 3.0, (before, after)
    n = rec.num_gaussians
    for group in rec.optimizer.param_groups:
        param = group['params'][0]
        assert param.shape[0] == n and rec.params[group['name']] is param
        state = rec.optimizer.state[param]
        assert state['exp_avg'].shape == param.shape == state['exp_avg_sq'].shape


def _one_gaussian_recon(episode: Path, scales_m: list[float]) -> Reconstruction:
    views = load_views(episode, max_frames=2)
    n = len(scales_m)
    g = GaussianSet.from_rgb(
        torch.tensor([[5.0, 0.0, 1.0]] * n),
        torch.tensor(scales_m)[:, None].expand(n, 3).contiguous(),
        torch.tensor([[1.0, 0, 0, 0]] * n),
        torch.full((n,), 0.5),
        torch.full((n, 3), 0.5),
    )
    return Reconstruction(
        views, g, ReconConfig(iterations=10, percent_dense=0.01), torch.Generator().manual_seed(0)
    )


def test_clone_small_split_large_prune_transparent(episode: Path) -> None:
    rec = _one_gaussian_recon(episode, [0.01, 5.0, 0.01])
    dense = 0.01 * rec.extent_m
    assert 0.01 < dense < 5.0
    rec._grad_sum[:] = torch.tensor([1.0, 1.0, 0.0])
    rec._grad_count[:] = 1.0
    with torch.no_grad():
        rec.params['opacity_logits'][2] = -10.0  # opacity 4.5e-5: pruned
    rec.densify_and_prune(prune_large=False)
    scales = rec.params['log_scales'].detach().exp()[:, 0]
    # kept: the small one; new: its clone and the large one's two halves (scale / 1.6).
    assert rec.num_gaussians == 4
    assert torch.allclose(scales, torch.tensor([0.01, 0.01, 5.0 / 1.6, 5.0 / 1.6]))
    assert rec._grad_sum.shape == (4,) and float(rec._grad_sum.sum()) == 0.0


def test_config_errors() -> None:
    with pytest.raises(ValueError, match='lambda_ssim'):
        ReconConfig(lambda_ssim=1.5)
    with pytest.raises(ValueError, match='iterations'):
        ReconConfig(iterations=0)
    with pytest.raises(ValueError, match='lr_means'):
        ReconConfig(lr_means=float('nan'))


def red_box(
    centre: tuple[float, float],
    size_m: float = 2.0,
    step_m: float = 0.2,
) -> GaussianSet:
    """A red cube's surface, standing on the ground at `centre` (world)."""
    g = torch.arange(0.0, size_m + 1e-6, step_m) - size_m / 2
    pts = []
    for a in g:
        for b in g:
            for face in (
                (a, b, -size_m / 2),
                (a, b, size_m / 2),
                (a, -size_m / 2, b),
                (a, size_m / 2, b),
                (-size_m / 2, a, b),
                (size_m / 2, a, b),
            ):
                pts.append(face)
    p = torch.tensor(pts) + torch.tensor([centre[0], centre[1], size_m / 2])
    n = p.shape[0]
    return GaussianSet.from_rgb(
        p,
        torch.full((n, 3), 0.6 * step_m),
        torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        torch.full((n,), 0.95),
        torch.tensor([[0.9, 0.05, 0.05]] * n),
    )


def test_update_renders_an_obstacle_added_in_the_new_drive(
    episode: Path,
    tmp_path: Path,
) -> None:
    from training.reconstruct import evaluate

    scenario = cached_scenario(SEED)
    truth = scenario.build_scene(n_gaussians=5_000)
    x, y, yaw = scenario.ego_log[0, :3]
    ahead = (
        x + 14.0 * math.cos(yaw) - 2.0 * math.sin(yaw),
        y + 14.0 * math.sin(yaw) + 2.0 * math.cos(yaw),
    )
    edited = GaussianScene(
        GaussianSet.cat([truth.background, red_box(ahead)]),
        truth.actors,
        truth.road_map,
        truth.metadata,
    )
    drive_b = tmp_path / 'drive_b.mcap'
    record_scenario(
        SEED,
        drive_b,
        64,
        32,
        sim_config=SIM,
        max_steps=8,
        lidar_stride=2,
        scene=edited,
        reset_seed=1,
    )
    views_a, views_b = load_views(episode), load_views(drive_b)
    gen = torch.Generator().manual_seed(0)
    cfg = ReconConfig(iterations=150, densify_until=100)
    rec_a = Reconstruction(views_a, init_gaussians(views_a, 0.2, 4000, generator=gen), cfg, gen)
    for _ in range(cfg.iterations):
        rec_a.step()
    scene_a = rec_a.gaussians()
    train_b, held_b = split_frames(views_b.num_frames, 4)
    tb, hb = views_b.subset(train_b), views_b.subset(held_b)
    new_pts = unexplained_points(scene_a, tb)

    def on_box(p: torch.Tensor) -> torch.Tensor:  # within the 2 m cube, with 0.5 m margin
        return (p[:, :2] - torch.tensor(ahead)).abs().max(1).values < 1.5

    # B's points on the box are flagged far more often than its other points (a scene
    # fitted in 150 steps explains most, not all, of the street within 10 %).
    box_rate = on_box(new_pts).sum() / on_box(tb.points_world).sum()
    other_rate = (~on_box(new_pts)).sum() / (~on_box(tb.points_world)).sum()
    assert on_box(tb.points_world).sum() > 50
    assert box_rate > 0.6 and other_rate < 0.25 * box_rate, (box_rate, other_rate)
    init_b, added = update_init(scene_a, tb, generator=gen)
    assert added > 0 and len(init_b) == len(scene_a) + added
    rec_b = Reconstruction(tb, init_b, ReconConfig(iterations=100, densify_until=60), gen)
    for _ in range(100):
        rec_b.step()
    raster = rec_b.raster
    stale = evaluate(scene_a, hb, raster, 'auto')['psnr_db']
    updated = evaluate(rec_b.gaussians(), hb, raster, 'auto')['psnr_db']
    # The box covers a few % of B's held-out pixels at up to 0.8 error each; the margin is
    # well inside what it costs the stale scene.
    assert updated > stale + 1.0, (stale, updated)


def test_cli_fit_and_update_write_scenes_the_sim_session_drives(
    episode: Path, tmp_path: Path
) -> None:
    from gsdrive_sim.core.session import SimSession, SimSessionConfig
    from training.reconstruct import main

    out = tmp_path / 'scene_a.npz'
    main(
        [
            'fit',
            '--episode',
            str(episode),
            '--out',
            str(out),
            '--recon.iterations',
            '20',
            '--max-points',
            '2000',
            '--eval-every',
            '10',
            '--threads',
            '1',
        ]
    )
    report = json.loads(out.with_suffix('.json').read_text())
    assert report['heldout_frames'] == [2, 6] and report['n_gaussians'] > 1000
    assert isinstance(report['fitted_actors'], list)
    assert {'psnr_db', 'ssim', 'psnr_truth_db', 'ssim_truth'} <= set(report['heldout'])
    assert [h['step'] for h in report['history']] == [10, 20]
    assert any((tmp_path / 'scene_a_tb').iterdir())  # TensorBoard events
    assert Path(report['figure']).stat().st_size > 1000  # logged vs reconstructed PNG
    scene = GaussianScene.load(out)
    assert scene.metadata['seed'] == SEED and scene.road_map is not None
    assert scene.num_actors == cached_scenario(SEED).num_agents
    session = SimSession(SimSessionConfig(), nuscenes_rig(32, 16))
    session.reset(str(out), 0)
    result = session.step(np.array([4.0, 0.0]))
    assert np.isfinite(result.reward)
    updated = tmp_path / 'scene_b.npz'
    main(
        [
            'update',
            '--scene',
            str(out),
            '--episode',
            str(episode),
            '--out',
            str(updated),
            '--recon.iterations',
            '5',
            '--eval-every',
            '0',
            '--threads',
            '1',
        ]
    )
    scene_b = GaussianScene.load(updated)
    assert (
        scene_b.metadata['updated_with'] == str(episode) and scene_b.num_actors == scene.num_actors
    )
    with pytest.raises(ValueError, match='missing.npz does not exist'):
        main(
            [
                'update',
                '--scene',
                str(tmp_path / 'missing.npz'),
                '--episode',
                str(episode),
                '--out',
                str(updated),
                '--recon.iterations',
                '1',
            ]
        )


def test_a_nuscenes_scene_reconstructs_and_drives_the_sim_session(tmp_path: Path) -> None:
    from gsdrive_sim.core.session import SimSession, SimSessionConfig
    from tests.helpers import nuscenes_fixture as nf
    from training.import_nuscenes import Args, import_scene
    from training.reconstruct import main

    fx = nf.write_nuscenes_fixture(tmp_path / 'data')
    ep = tmp_path / 'nusc.mcap'
    import_scene(Args(dataroot=fx.dataroot, out=ep, version=fx.version, scene=fx.scene_name))
    out = tmp_path / 'nusc_scene.npz'
    main(
        [
            'fit',
            '--episode',
            str(ep),
            '--out',
            str(out),
            '--recon.iterations',
            '10',
            '--holdout-every',
            '0',
            '--voxel-m',
            '0.5',
            '--threads',
            '1',
        ]
    )
    scene = GaussianScene.load(out)
    assert 'log_scenario' in scene.metadata and scene.road_map is not None
    assert scene.num_actors == 3  # the fixture's pedestrian, car and bus
    session = SimSession(SimSessionConfig(), nuscenes_rig(32, 16))
    session.reset(str(out), 0)
    for _ in range(2):
        result = session.step(np.array([4.0, 0.0]))
    assert np.isfinite(result.reward)


def test_actor_tracks_follow_the_agents_and_fitting_beats_the_template(episode: Path) -> None:
    from gsdrive_sim.core.recon.actors import actor_tracks
    from gsdrive_sim.core.recon.optimize import psnr

    views = load_views(episode)
    tracks = actor_tracks(views)
    assert [a.track_id for a in tracks] == sorted(a.track_id for a in tracks) and tracks
    log_pose = cached_scenario(SEED).log_pose  # [T + 1, A, 3]: the agents' boxes
    for a in tracks:
        for f in a.valid.nonzero().flatten().tolist():
            x, y, yaw = log_pose[f, a.track_id - 1]
            T = a.T_world_box[f].double()
            assert abs(T[0, 3] - x) < 1e-3 and abs(T[1, 3] - y) < 1e-3 and abs(T[2, 3]) < 1e-3
            assert abs(math.atan2(T[1, 0], T[0, 0]) - yaw) < 1e-4
    big = max(tracks, key=lambda a: a.pixels)
    assert big.pixels > 100
    gen = torch.Generator().manual_seed(0)
    init = init_gaussians(views, 0.2, 4000, generator=gen)
    rec = Reconstruction(
        views,
        init,
        ReconConfig(iterations=120, min_actor_pixels=100, densify_until=0),
        gen,
        actors=[big],
    )
    assert [a.track_id for a in rec.fitted] == [big.track_id]

    def actor_psnr() -> float:
        out = []
        for f in big.valid.nonzero().flatten().tolist():
            with torch.no_grad():
                color, _ = rec.render(views, f, rec._with_actors(rec.gaussians(), f, True))
            if big.masks[f].any():
                out.append(psnr(color, views.images[f], big.masks[f]))
        return sum(out) / len(out)

    template = actor_psnr()
    for _ in range(rec.config.iterations):
        rec.step()
    fitted = actor_psnr()
    assert fitted > template + 2.0, (template, fitted)
    g = rec.actor_gaussians()[big.track_id]
    assert len(g) == len(big.template)  # actors are fitted, not densified
