"""`python -m training.compare --smoke`: two methods x two seeds and a two-point K sweep, the
results.json shape, std over seeds, the report, and resuming."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from training import compare, rl_report
from training.compare import METRICS, Args, seed_stats


def test_seed_stats() -> None:
    s = seed_stats([1.0, 2.0, None, 4.0])
    assert s['mean'] == pytest.approx(7 / 3) and s['seeds'] == [1.0, 2.0, None, 4.0]
    assert s['std'] == pytest.approx(float(np.std([1.0, 2.0, 4.0], ddof=1)))
    assert seed_stats([3.0]) == {'mean': 3.0, 'std': 0.0, 'seeds': [3.0]}
    assert seed_stats([None]) == {'mean': None, 'std': None, 'seeds': [None]}


def test_every_image_policy_is_driven_with_the_il_checkpoints_cameras() -> None:
    """IL and the RL runs of an image config see the same renders: the IL checkpoint's rig
    (224 x 128 for the shipped small policy), not each checkpoint's own (RL rollouts render
    at the policy's 112 x 64 input)."""
    from gsdrive_policy.core.checkpoint import load_checkpoint
    from training.rl.ppo import DEFAULT_INIT

    rig = compare.eval_rig(Args(config='small'))
    assert rig is not None and rig.digest() == load_checkpoint(DEFAULT_INIT).rig.digest()
    assert rig.cameras[0].intrinsics.width == 224
    assert compare.eval_rig(Args(config='image_free')) is None


def test_probe_variant_reaches_the_probing_methods_only() -> None:
    from training.rl.baselines import method_spec

    base = compare.trainer_args(Args(probe_variant='potential'), 0, None)
    assert base.reward.variant == 'potential' and base.reward.w_probe > 0
    ppo = method_spec('ppo', base).args
    assert not ppo.rl.probe and ppo.reward.w_probe == 0.0
    assert method_spec('gsdrive', base).args.reward.variant == 'potential'
    assert compare.trainer_args(Args(), 0, None).reward.variant == 'paper'


def test_trainer_settings_start_from_the_preset() -> None:
    """'paper' keeps the release's rollout; 'cpu' the issue-23 preset, with the options
    given replacing its fields and the rest left as the preset has them."""
    from training.rl.ppo import preset_args

    paper = compare.trainer_args(Args(), 0, None)
    assert (paper.ppo.num_envs, paper.ppo.num_steps, paper.ppo.minibatch_size) == (4, 8, 4)
    assert paper.ppo.value_warmup_updates == 50 and not paper.backend.batched
    cpu_args = Args(
        preset='cpu',
        config='tiny_state_map',
        learning_rate=3e-5,
        ent_coef=0.0,
        logit_scale=8.0,
        hazard_count=50,
        envs_per_scene=8,
        reset_noise=(0.3, 0.05, 0.5),
    )
    cpu = compare.trainer_args(cpu_args, 1, None)
    ref = preset_args('cpu')
    assert (cpu.ppo.num_envs, cpu.ppo.num_steps, cpu.ppo.minibatch_size) == (32, 16, 128)
    assert cpu.ppo.epochs == ref.ppo.epochs == 4 and cpu.ppo.learning_rate == 3e-5
    assert cpu.ppo.ent_coef_start == cpu.ppo.ent_coef_end == 0.0
    assert cpu.rl.critic == 'detached' and cpu.rl.mode_rule == 'spread'
    assert cpu.rl.logit_scale == 8.0 and cpu.seed == 1 and cpu.preset == 'cpu'
    b = cpu.backend
    assert b.batched and b.compile_probe and (b.hazard_count, b.envs_per_scene) == (50, 8)
    assert (b.reset_lateral_noise_m, b.reset_yaw_noise_rad, b.reset_speed_noise_mps) == (
        0.3,
        0.05,
        0.5,
    )
    assert b.max_cached_sims == 200 + 50
    assert (
        compare.trainer_args(Args(preset='cpu'), 0, None).ppo.learning_rate
        == ref.ppo.learning_rate
    )


def test_direct_head_needs_its_own_checkpoint() -> None:
    with pytest.raises(ValueError, match='direct-head-init'):
        compare.make_jobs(Args(methods=('direct_head',), config='small'))


def test_smoke_two_methods_two_seeds_and_a_sweep(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out, runs = tmp_path / 'rl', tmp_path / 'runs'
    cmd = [
        sys.executable,
        '-m',
        'training.compare',
        '--smoke',
        '--out',
        str(out),
        '--runs-dir',
        str(runs),
        '--methods',
        'ppo',
        'gsdrive',
        '--seeds',
        '0',
        '1',
        '--sweep',
        'K',
        '--sweep-k',
        '1',
        '5',
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    report = json.loads((out / 'results.json').read_text())
    assert set(report['methods']) == {'ppo', 'gsdrive'}
    assert report['meta']['config'] == 'image_free' and report['meta']['smoke']
    assert len(report['meta']['scenes']) == 2
    spread = []
    for name, stats in report['methods'].items():
        assert set(stats) - {'vs_ppo', 'vs_il'} == set(METRICS), name
        assert report['runs'][name]['seeds'] == [0, 1]
        for key in METRICS:
            s = stats[key]
            assert set(s) == {'mean', 'std', 'seeds'} and len(s['seeds']) == 2
            per_seed = json.loads((out / 'runs' / name / 'seed1.json').read_text())
            assert s['seeds'][1] == per_seed['metrics'][key]
            if s['mean'] is not None:
                assert s['mean'] == pytest.approx(float(np.mean(s['seeds'])))
                assert s['std'] == pytest.approx(float(np.std(s['seeds'], ddof=1)))
                spread.append(s['std'])
    assert max(spread) > 0  # two seeds, two different fresh policies
    # Paired with PPO on the same scenes: per-scene outcomes averaged over the two seeds.
    assert 'vs_ppo' not in report['methods']['ppo'] and 'vs_il' not in report['methods']['ppo']
    vs = report['methods']['gsdrive']['vs_ppo']
    assert (vs['n_scenes'], vs['n_episodes']) == (2, 2) and set(vs['modes']) == {'log_replay'}
    assert vs['n_seeds'] == {'method': 2, 'reference': 2}
    for key in ('sr', 'cr', 'er'):
        assert vs[key]['lo'] <= vs[key]['diff'] <= vs[key]['hi']
        assert vs[key]['diff'] == pytest.approx(
            report['methods']['gsdrive'][key]['mean'] - report['methods']['ppo'][key]['mean']
        )
    assert vs['sr']['mcnemar_p'] is None  # seed means are not 0 / 1
    per_seed = json.loads((out / 'runs' / 'ppo' / 'seed0.json').read_text())
    assert [(e['scene_seed'], e['reactive']) for e in per_seed['per_episode']] == [
        (s, False) for s in report['meta']['scenes']
    ]
    # The sweep: K = 5 is gsdrive's run (the default point), K = 1 its own.
    assert set(report['sweeps']) == {'K'} and set(report['sweeps']['K']) == {'1', '5'}
    assert report['sweeps']['K']['5'] == report['methods']['gsdrive']
    assert set(report['sweeps']['K']['1']) == set(METRICS) | {'vs_ppo'}
    assert (out / 'runs' / 'gsdrive_K1_H6' / 'seed0.json').exists()
    assert report['runs']['ppo']['config']['trainer']['seed'] == '0'
    assert not list(runs.glob('*/*/update_*.pt'))  # only last.pt is kept
    md = (out / 'results.md').read_text()
    assert '| ppo | 2 |' in md and ' ± ' in md and 'K sweep' in md and 'image_free' in md
    assert '## Paired with ppo' in md and '| gsdrive | 2 | 2 |' in md and '| K = 1 |' in md
    # Resuming: every run has its result file, so nothing trains or drives again.
    monkeypatch.setattr(compare, 'run_job', lambda *a: pytest.fail('ran a finished job'))
    again = compare.run(
        Args(
            out=out,
            runs_dir=runs,
            methods=('ppo', 'gsdrive'),
            seeds=(0, 1),
            sweep=('K',),
            sweep_k=(1, 5),
            smoke=True,
        )
    )
    assert again['methods'] == report['methods'] and again['sweeps'] == report['sweeps']
    assert math.isfinite(again['meta']['wall_s'])
    # The report: the paper's tables with ours beside, and a re-driven scene.
    md_path = rl_report.write_report(
        rl_report.Args(results=out / 'results.json', runs_dir=runs, scene=False)
    )
    text = md_path.read_text()
    ours = rl_report.fmt(report['methods']['gsdrive']['cr'], 'cr')
    assert '52.97' in text and '| 1 | 5 |' in text.replace('| K | ', '| ')
    assert f'| {rl_report.LABELS["gsdrive"]}, ours |' in text and ours in text
    assert 'Table IV' in text and 'Table V:' not in text  # the smoke run swept K only
    assert f'| {rl_report.LABELS["gsdrive"]} | 2 | 2 |' in text and 'method - ppo' in text
    # Sweeps from another results.json (they may have run at fewer seeds).
    only = {**report, 'sweeps': {'H': report['sweeps']['K']}}
    (tmp_path / 'other').mkdir()
    (tmp_path / 'other' / 'results.json').write_text(json.dumps(only))
    text = rl_report.write_report(
        rl_report.Args(
            results=out / 'results.json',
            runs_dir=runs,
            scene=False,
            sweeps_results=tmp_path / 'other' / 'results.json',
        )
    ).read_text()
    assert 'Table V:' in text and 'Table IV' not in text and 'other/results.json' in text
    info = rl_report.scene_figure(
        runs, report['meta']['scenes'][0], 'log_replay', 0, tmp_path / 'scene.png'
    )
    assert set(info['outcomes']) == {'gsdrive', 'ppo'}
    img = cv2.imread(str(tmp_path / 'scene.png'))
    assert img is not None and img.shape[1] > 2 * 224 and img.std() > 10


def test_report_curves_from_tensorboard_logs(tmp_path: Path) -> None:
    from torch.utils.tensorboard import SummaryWriter

    for seed, offset in ((0, 0.0), (1, 2.0)):
        tb = SummaryWriter(str(tmp_path / 'gsdrive' / f'seed{seed}' / 'tb'))
        for step in range(1, 6):
            for ret in (step + offset, step + offset + 1.0):  # two episodes per update
                tb.add_scalar('charts/episode_return', ret, step)
        tb.close()
    steps, values = rl_report.method_curve(tmp_path, 'gsdrive', [0, 1])
    assert steps.tolist() == [1, 2, 3, 4, 5]
    # per update: the mean of each seed's episodes (step + 0.5, step + 2.5), then of seeds
    np.testing.assert_allclose(values, np.arange(1, 6) + 1.5)
    mean, std = rl_report.rolling(np.array([1.0, 3.0, 5.0, 7.0]), 2)
    np.testing.assert_allclose(mean, [1.0, 2.0, 4.0, 6.0])
    np.testing.assert_allclose(std, [0.0, 1.0, 1.0, 1.0])
    assert rl_report.method_curve(tmp_path, 'ppo', [0]) is None
    rl_report.plot_curves({'gsdrive': (steps, values)}, 2, tmp_path / 'c.png', 'title')
    assert cv2.imread(str(tmp_path / 'c.png')) is not None


def test_every_method_is_paired_with_the_shuffled_advantage_control() -> None:
    """The control a method must beat: PPO with its advantages shuffled (and PPO, and IL)."""
    from training.paired_stats import BootstrapConfig, Outcomes

    seeds = np.arange(6)
    modes = ('log_replay',) * 6

    def runs(sr: list[int]) -> Outcomes:
        return Outcomes(seeds, modes, np.asarray(sr, float), np.zeros(6), np.zeros(6))

    outcomes = {
        'gsdrive': runs([1, 1, 1, 1, 0, 1]),
        'ppo': runs([1, 1, 0, 1, 0, 1]),
        'ppo_shuffled': runs([1, 0, 0, 1, 0, 0]),
        'il': None,
    }
    cfg = BootstrapConfig(n_resamples=500)
    mine = compare.paired_entries('gsdrive', outcomes, cfg)
    assert set(mine) == {'vs_ppo', 'vs_ppo_shuffled'}  # IL did not run
    assert mine['vs_ppo_shuffled']['sr']['diff'] == pytest.approx(3 / 6)
    assert mine['vs_ppo']['sr']['diff'] == pytest.approx(1 / 6)
    assert set(compare.paired_entries('ppo_shuffled', outcomes, cfg)) == {'vs_ppo'}


def test_smoke_at_the_cpu_preset_trains_on_hazard_scenes(tmp_path: Path) -> None:
    """The cpu preset's batched back end, hazard_train scenes in the pool, scene groups,
    and the hazard_val evaluation: one smoke run end to end, its settings in the report."""
    report = compare.run(
        Args(
            out=tmp_path / 'rl',
            runs_dir=tmp_path / 'runs',
            smoke=True,
            preset='cpu',
            config='tiny_state',
            methods=('ppo_shuffled',),
            seeds=(0,),
            scene_count=2,
            hazard_count=2,
            envs_per_scene=2,
            eval_split='hazard_val',
            learning_rate=3e-5,
        )
    )
    meta = report['meta']
    assert meta['preset'] == 'cpu' and meta['learning_rate'] == 3e-5
    assert meta['training_scenes'] == {'train': 2, 'hazard_train': 2}
    assert meta['critic'] == 'detached' and meta['eval_split'] == 'hazard_val'
    assert meta['scenes'] == [40000, 40001]
    trainer = report['runs']['ppo_shuffled']['config']['trainer']
    for field in (
        "'batched': True",
        "'hazard_count': 2",
        "'envs_per_scene': 2",
        "'compile_probe': False",
    ):
        assert field in trainer['backend'], field
    assert "'shuffle_advantages': True" in trainer['rl']
    assert set(report['methods']['ppo_shuffled']) == set(METRICS)
