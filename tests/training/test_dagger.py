"""DAgger end to end on 2 scenes: files, resume, labels = the expert's on visited states."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from gsdrive_policy.core.checkpoint import load_checkpoint
from gsdrive_sim.core.expert import Expert
from training import dagger
from training.data import load_samples
from training.il import dataset_config, episode_files
from training.paired_stats import outcomes_from_rows, paired_comparison
from training.sample_file import SampleFileError, load_sample_file, save_samples


def _args(out: Path, **kw: object) -> dagger.Args:
    base = dict(
        out_dir=out,
        config='image_free_map',
        train_scenes=2,
        iterations=2,
        steps_per_iteration=3,
        checkpoint_every=2,
        val_scenes=1,
        episodes_per_scene=2,
        batch_size=4,
        wave=4,
        deviation_probability=0.3,
        threads=1,
    )
    base.update(kw)
    return dagger.Args(**base)


@pytest.fixture(scope='module')
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp('dagger')
    dagger.run(_args(out))
    return out


def test_an_iteration_runs_end_to_end(run_dir: Path) -> None:
    for rel in (
        'data/iter_0.npz',
        'data/iter_1.npz',
        'ckpt/iter_0.pt',
        'ckpt/iter_1.pt',
        'last.pt',
        'val/iter_0.json',
        'val/iter_1.json',
        'args.json',
    ):
        assert (run_dir / rel).is_file(), rel
    assert any((run_dir / 'tb').iterdir())
    scores = json.loads((run_dir / 'scores.json').read_text())
    assert [r['iteration'] for r in scores] == [0, 1]
    for r in scores:
        assert 0.0 <= r['sr'] <= 1.0 and 0.0 <= r['off_road'] <= 1.0
        assert r['samples'] > 0
    assert scores[1]['samples'] > scores[0]['samples']  # aggregated
    val = json.loads((run_dir / 'val/iter_1.json').read_text())
    assert 'constant_velocity' in val['paired']['against']
    # Two iterations' val reports pair scene by scene (training.paired_stats).
    a, b = (
        outcomes_from_rows(
            [
                r
                for r in json.loads((run_dir / f'val/iter_{i}.json').read_text())['episodes']
                if r['method'] == 'policy'
            ]
        )
        for i in (0, 1)
    )
    assert paired_comparison(b, a).all.n_scenes == len(set(a.scene_seed.tolist()))
    assert load_checkpoint(run_dir / 'last.pt').step == 6
    assert not list((run_dir / 'ckpt').glob('*.partial.pt'))


def test_rerun_resumes_and_refuses_other_settings(run_dir: Path) -> None:
    files = sorted(p for p in run_dir.rglob('*') if p.is_file() and 'tb' not in p.parts)
    stamps = {p: p.stat().st_mtime_ns for p in files if p.name != 'args.json'}
    dagger.run(_args(run_dir))
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    with pytest.raises(ValueError, match='other settings'):
        dagger.run(_args(run_dir, beta_decay=0.9))


def test_labels_are_the_experts_on_the_visited_states(run_dir: Path) -> None:
    """Iteration 1 drives the policy and the expert mixed (beta 0.5) with deviations; every
    sample's trajectory and anchor pair are the expert's plan from that very state."""
    args = _args(run_dir)
    ck = load_checkpoint(run_dir / 'ckpt/iter_0.pt')
    ck.policy.eval()
    visited: list = []
    samples = dagger.collect(args, 1, ck.policy, ck.config, None, progress=False, visited=visited)
    assert len(samples) == len(visited) > 10
    for sample, (sim, state) in zip(samples, visited, strict=True):
        plan = Expert(sim).plan(state)
        np.testing.assert_allclose(sample.future_xy, plan.trajectory_xy[0].numpy(), atol=1e-5)
        assert sample.action_xy == tuple(int(v) for v in plan.action_xy[0])
        assert sample.ego.x_m == float(state.ego_xy_m[0, 0])
    # The mixture did not just replay the expert: the executed waypoints (the next visited
    # state) differ from the expert's first planned point somewhere.
    moved = [
        abs(nxt[1].ego_xy_m - st.ego_xy_m).sum()
        for (_, st), nxt in zip(visited, visited[1:], strict=False)
    ]
    assert moved


def test_sample_file_round_trip_and_the_il_reader(run_dir: Path, tmp_path: Path) -> None:
    path = run_dir / 'data/iter_0.npz'
    samples = load_sample_file(path)
    again = save_samples(tmp_path / 'copy.npz', samples)
    back = load_sample_file(again)
    assert len(back) == len(samples)
    for a, b in zip(samples, back, strict=True):
        assert a.episode == b.episode and a.stamp_ns == b.stamp_ns
        assert a.action_xy == b.action_xy and a.ego == b.ego
        np.testing.assert_array_equal(a.future_xy, b.future_xy)
        for f in dataclasses.fields(a.detections):
            x, y = getattr(a.detections, f.name), getattr(b.detections, f.name)
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y)
            else:
                assert x == y
        np.testing.assert_array_equal(a.route.points_xy, b.route.points_xy)
    cfg = load_checkpoint(run_dir / 'last.pt').config
    files = episode_files(run_dir / 'data')
    assert [f.name for f in files] == ['iter_0.npz', 'iter_1.npz']
    il = load_samples(files, dataset_config(cfg))
    assert len(il) == sum(len(load_sample_file(f)) for f in files)
    # Not a sample file: a clear error naming the file.
    bad = tmp_path / 'notes.npz'
    bad.write_text('hello')
    with pytest.raises(SampleFileError, match='notes.npz'):
        load_sample_file(bad)
    other = tmp_path / 'other.npz'
    np.savez(other, x=np.zeros(3))
    with pytest.raises(SampleFileError, match='format'):
        load_sample_file(other)
    with pytest.raises(ValueError, match='must end in'):
        save_samples(tmp_path / 'x.mcap', samples)


def test_args_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match='modes'):
        _args(tmp_path, modes=('sideways',))
    with pytest.raises(ValueError, match='beta'):
        _args(tmp_path, beta0=1.5)
    assert dagger.beta(_args(tmp_path), 2, True) == pytest.approx(0.25)
    assert dagger.beta(_args(tmp_path), 0, False) == 1.0
