"""A scaled-down IL run: train, resume and evaluate open-loop, on small arc episodes."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core import TRAJECTORY_SPEC, EgoState, Route, nuscenes_rig
from gsdrive_msgs_py.core.mcap_io import EpisodeInfo
from gsdrive_msgs_py.ros.episode_writer import RosEpisodeWriter
from gsdrive_policy.core.checkpoint import load_checkpoint
from training.il import Evaluate, Train, evaluate, train
from training.metrics import constant_velocity, open_loop_metrics

T0, DT = 1_000_000_000, 500_000_000


# Constant-speed, constant-yaw-rate arcs (speed [m/s], yaw rate [rad/s]). The test arcs turn
# hard, so their futures bend far from straight ahead, and lie inside the training arcs' range
# of speed and yaw rate, both of which the MLP baseline is given. Every curved training arc
# has its mirror image, so only a fit that uses the turn direction can predict the bend.
TRAIN_ARCS = [
    (6, 0.0),
    (9, 0.4),
    (9, -0.4),
    (4, 0.4),
    (4, -0.4),
    (7, 0.2),
    (7, -0.2),
    (5, 0.2),
    (5, -0.2),
]
TEST_ARCS = [(7, 0.3), (6, -0.3)]


def arc_xy(speed: float, yaw_rate: float, t_s: np.ndarray) -> np.ndarray:  # [T] -> [T, 2]
    """Points of an arc that starts at the origin heading +x, at times `t_s` [m]."""
    if abs(yaw_rate) < 1e-9:
        return np.stack([speed * t_s, np.zeros_like(t_s)], axis=-1)
    r = speed / yaw_rate
    return np.stack([r * np.sin(yaw_rate * t_s), r * (1 - np.cos(yaw_rate * t_s))], axis=-1)


def write_arc(path: Path, speed: float, yaw_rate: float, ticks: int = 16) -> None:
    rig = nuscenes_rig(32, 16)
    with RosEpisodeWriter(path, EpisodeInfo(source='test')) as w:
        w.write_static(rig, Route(T0, np.array([[0.0, 0.0], [200.0, 0.0]])), T0)
        for k in range(ticks):
            t = 0.5 * k
            x, y = arc_xy(speed, yaw_rate, np.array([t]))[0]
            yaw = yaw_rate * t
            imgs = {c: np.zeros((16, 32, 3), dtype=np.uint8) for c in rig.names}
            w.write_observation(
                T0 + k * DT,
                rig,
                imgs,
                EgoState(T0 + k * DT, float(x), float(y), yaw, speed, yaw_rate),
                None,
            )


@pytest.fixture(scope='module')
def episodes(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp('episodes')
    (root / 'train').mkdir()
    (root / 'test').mkdir()
    for i, (v, w) in enumerate(TRAIN_ARCS):
        write_arc(root / 'train' / f'ep{i}.mcap', v, w)
    for i, (v, w) in enumerate(TEST_ARCS):
        write_arc(root / 'test' / f'ep{i}.mcap', v, w)
    return root / 'train', root / 'test'


@pytest.fixture
def one_thread() -> Iterator[None]:
    """One torch thread for the test: its ops are tiny, and on a loaded shared CPU two
    OpenMP threads made it 60-220 s instead of ~9 s, near pytest's 300 s timeout."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def test_train_resume_evaluate(episodes, tmp_path: Path, monkeypatch, one_thread) -> None:
    import training.il as il

    train_dir, test_dir = episodes
    mse = []
    orig = il.il_loss

    def spy(out, cfg):
        loss = orig(out, cfg)
        mse.append(float(loss.mse + loss.velocity))
        return loss

    monkeypatch.setattr(il, 'il_loss', spy)
    args = Train(
        train_episodes=train_dir,
        out_dir=tmp_path / 'run',
        config='image_free',
        steps=36,
        batch_size=8,
        lr=2e-3,
        warmup_steps=2,
        log_every=6,
        checkpoint_every=18,
        seed=1,
    )
    last = train(args)
    # The pipeline learns: the trajectory loss (MSE + OT velocity) drops well below its start
    # (to 0.09-0.17 of it over seeds 1-8, with AVX-512 and AVX2 kernels; 0.16 for seed 1).
    assert np.mean(mse[-6:]) < 0.5 * np.mean(mse[:3]), mse
    ck = load_checkpoint(last)
    assert ck.step == 36 and ck.config.name == 'image_free'
    assert (tmp_path / 'run' / 'step_18.pt').exists()
    assert any((tmp_path / 'run' / 'tb').iterdir())
    # Clusters come from the training futures, not the default fan.
    from gsdrive_policy.core.clusters import default_centers

    assert not torch.allclose(ck.policy.centers, default_centers(ck.config.flow.num_modes))
    n_before = len(mse)
    resumed = train(Train(**{**args.__dict__, 'steps': 40, 'resume': last}))
    assert len(mse) - n_before == 4, 'a resume runs only the remaining steps'
    ck2 = load_checkpoint(resumed)
    assert ck2.step == 40 and math.isfinite(ck2.metadata['loss']['total'])
    with pytest.raises(ValueError, match="holds config 'image_free'"):
        train(Train(**{**args.__dict__, 'config': 'small', 'resume': last}))
    with pytest.raises(ValueError, match='residual head, not .* direct head'):
        train(Train(**{**args.__dict__, 'action_head': 'direct', 'resume': last}))
    direct = train(
        Train(
            **{
                **args.__dict__,
                'action_head': 'direct',
                'steps': 2,
                'out_dir': tmp_path / 'direct',
            }
        )
    )
    assert load_checkpoint(direct).config.logits.action_head == 'direct'
    out = tmp_path / 'report' / 'il.json'
    result = evaluate(
        Evaluate(
            checkpoint=resumed,
            train_episodes=train_dir,
            test_episodes=test_dir,
            out=out,
            mlp_steps=300,
        )
    )
    assert set(result['methods']) == {'model', 'constant_velocity', 'mlp_regressor'}
    saved = json.loads(out.read_text())
    assert saved['config'] == 'image_free' and saved['checkpoint_step'] == 40
    for m in saved['methods'].values():
        assert m['samples'] == 2 * (16 - 6) and all(math.isfinite(v) for v in m.values())
    # Constant velocity is exact geometry: on an arc its error at t is the distance from
    # (v t, 0) to the arc, the same for every frame, so its ADE is known in closed form
    # (3.64 m on TEST_ARCS).
    t_s = TRAJECTORY_SPEC.times_s()
    cv_ade = np.mean(
        [
            np.linalg.norm(arc_xy(v, w, t_s) - arc_xy(v, 0.0, t_s), axis=-1).mean()
            for v, w in TEST_ARCS
        ]
    )
    cv = saved['methods']['constant_velocity']
    assert (
        cv['top_ade_m'] == pytest.approx(cv_ade, rel=1e-4) and cv['min_ade_m'] == cv['top_ade_m']
    )
    # The MLP can learn the bend that constant velocity cannot represent; a fit blind to the
    # turn direction would predict no lateral offset and score >= 3.5 m. At a fixed lr on 90
    # samples its held-out ADE swings from step to step (by up to 0.47 m) and with the CPU's
    # matrix kernels: over seeds 0-9 x stopping steps 200-400, with AVX-512 and AVX2 MKL
    # kernels, it stayed in 0.62-1.74 m (1.21 m here), a margin of 1.9-3.0 m over constant
    # velocity. Asking for 1 m leaves 0.9 m of headroom below the worst of those.
    mlp_ade = saved['methods']['mlp_regressor']['top_ade_m']
    assert mlp_ade < cv['top_ade_m'] - 1.0, (mlp_ade, cv['top_ade_m'])
    assert '| model |' in out.with_suffix('.md').read_text()
    with pytest.raises(FileNotFoundError, match='no episode'):
        train(Train(train_episodes=tmp_path / 'empty', out_dir=tmp_path / 'x'))


def test_metrics_on_a_hand_case() -> None:
    gt = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]])
    pred = torch.tensor([[[[1.0, 1.0], [2.0, 1.0]], [[1.0, 0.0], [2.0, 2.0]]]])
    m = open_loop_metrics(pred, torch.tensor([[0.9, 0.1]]), gt)
    assert m['min_ade_m'] == pytest.approx(1.0) and m['min_fde_m'] == pytest.approx(1.0)
    assert m['top_ade_m'] == pytest.approx(1.0) and m['top_fde_m'] == pytest.approx(1.0)
    m = open_loop_metrics(pred, torch.tensor([[0.1, 0.9]]), gt)
    assert m['top_fde_m'] == pytest.approx(2.0)
    cv = constant_velocity(torch.tensor([4.0]))
    assert cv.shape == (1, 1, 6, 2) and cv[0, 0, -1, 0] == pytest.approx(12.0)
    with pytest.raises(ValueError, match='shapes do not fit'):
        open_loop_metrics(pred, torch.ones(1, 3), gt)


def test_lr_schedule() -> None:
    from training.il import lr_factor

    assert lr_factor(0, 10, 100) == pytest.approx(0.1)
    assert lr_factor(9, 10, 100) == pytest.approx(1.0)
    assert lr_factor(10, 10, 100) == pytest.approx(1.0)
    assert lr_factor(100, 10, 100) == pytest.approx(0.05)
    assert lr_factor(55, 10, 100) == pytest.approx(0.05 + 0.95 * 0.5)


def test_a_damaged_file_stops_training_with_one_line_naming_skip_damaged(tmp_path: Path) -> None:
    """`python -m training.il train` on a folder with a truncated file: exit code 2 and the
    file, the damage and `--skip-damaged` in one error line (no traceback)."""
    import os
    import subprocess
    import sys

    folder = tmp_path / 'episodes'
    folder.mkdir()
    write_arc(folder / 'a.mcap', 6.0, 0.0)
    write_arc(folder / 'b.mcap', 6.0, 0.1)
    bad = folder / 'b.mcap'
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    out = subprocess.run(
        [
            sys.executable,
            '-m',
            'training.il',
            'train',
            '--train-episodes',
            str(folder),
            '--config',
            'image_free',
            '--steps',
            '1',
            '--out-dir',
            str(tmp_path / 'run'),
        ],
        capture_output=True,
        text=True,
        timeout=240,
        env={**os.environ, 'OMP_NUM_THREADS': '1'},
    )
    assert out.returncode == 2, out.stderr[-2000:]
    assert 'Traceback' not in out.stderr, out.stderr[-2000:]
    assert 'b.mcap' in out.stderr and '--skip-damaged' in out.stderr, out.stderr[-2000:]


def test_camera_batches_are_built_per_batch_as_the_eager_ones(episodes) -> None:
    """A camera config keeps the samples' uint8 images and builds each batch's observations
    when asked (a DAgger dataset held as float tensors did not fit in memory); the batches
    are the eager ones, tensor for tensor."""
    from gsdrive_policy.core.config import get_config
    from training.data import load_samples
    from training.il import Batches, dataset_config, episode_files

    cfg = get_config('tiny')
    samples = load_samples(episode_files(episodes[0]), dataset_config(cfg))
    lazy = Batches(samples, cfg, torch.device('cpu'))
    eager = Batches(samples, cfg, torch.device('cpu'), lazy=False)
    assert lazy.lazy and lazy.obs is None and not eager.lazy and len(lazy) == len(eager)
    assert all(img.dtype == np.uint8 for s in lazy.samples for img in s.images.values())
    idx = torch.tensor([3, 0, len(samples) - 1, 3])
    (a, gt_a), (b, gt_b) = lazy.get(idx), eager.get(idx)
    torch.testing.assert_close(gt_a, gt_b, rtol=0, atol=0)
    for name in ('images', 'K', 'T_ego_camera', 'ego', 'route', 'detections', 'detection_mask'):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            torch.testing.assert_close(x, y, rtol=0, atol=0, msg=name)
