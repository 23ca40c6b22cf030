"""Paired comparisons on the same scenes: McNemar by hand, bootstrap intervals, clustering by
scene, the errors, and closed_loop's `paired` report."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from training.paired_stats import (
    BootstrapConfig,
    Outcomes,
    binomial_two_sided,
    bootstrap_interval,
    format_diff,
    mcnemar_exact,
    mean_over_seeds,
    outcomes_from_rows,
    paired_comparison,
)

FAST = BootstrapConfig(n_resamples=2_000)


def _outcomes(
    seeds: list[int],
    modes: list[str],
    sr: list[float],
    cr: list[float] | None = None,
    er: list[float] | None = None,
    n_seeds: int = 1,
) -> Outcomes:
    n = len(seeds)
    return Outcomes(
        np.asarray(seeds),
        tuple(modes),
        np.asarray(sr, dtype=float),
        np.zeros(n) if cr is None else np.asarray(cr, dtype=float),
        np.zeros(n) if er is None else np.asarray(er, dtype=float),
        n_seeds,
    )


def test_mcnemar_by_hand() -> None:
    # b = 1 pair where only the method succeeds, c = 6 where only the reference does, and
    # 5 concordant: p = 2 P(X <= 1 | n = 7, 1/2) = 2 (1 + 7) / 128 = 0.125.
    method = np.array([1] + [0] * 6 + [1, 1, 1, 0, 0])
    reference = np.array([0] + [1] * 6 + [1, 1, 1, 0, 0])
    test = mcnemar_exact(method, reference)
    assert test.p == pytest.approx(0.125) and (test.method_only, test.reference_only) == (1, 6)
    assert binomial_two_sided(0, 0) == 1.0  # no discordant pair
    assert binomial_two_sided(3, 3) == 1.0  # capped
    assert binomial_two_sided(0, 5) == pytest.approx(2 / 32)
    assert binomial_two_sided(2, 8) == pytest.approx(2 * (1 + 10 + 45) / 1024)
    # Large counts stay exact (no 2**n float overflow).
    assert 0.0 < binomial_two_sided(400, 700) < 1e-10
    with pytest.raises(ValueError, match='binary'):
        mcnemar_exact(np.array([0.5, 1.0]), np.array([0.0, 1.0]))


def test_bootstrap_of_a_constant_difference_is_that_constant() -> None:
    seeds = list(range(10)) * 2
    modes = ['log_replay'] * 10 + ['reactive'] * 10
    a = _outcomes(seeds, modes, [1.0] * 20, er=[3.0 + i for i in range(20)])
    b = _outcomes(seeds, modes, [1.0] * 20, er=[0.5 + i for i in range(20)])
    cmp = paired_comparison(a, b, FAST)
    for part in ('all', 'log_replay', 'reactive'):
        er = cmp.part(part).er
        assert (er.diff, er.lo, er.hi) == pytest.approx((2.5, 2.5, 2.5))
        sr = cmp.part(part).sr
        assert (sr.diff, sr.lo, sr.hi, sr.mcnemar_p) == (0.0, 0.0, 0.0, 1.0)
    assert bootstrap_interval(np.full(7, -0.25)) == pytest.approx((-0.25, -0.25, -0.25))


def test_a_scenes_two_modes_are_resampled_as_one() -> None:
    """Both modes of every scene end the same way: clustering by scene gives the interval
    of the 20 scenes, resampling the 40 episodes one by one a narrower one (x 1/sqrt(2))."""
    rng = np.random.default_rng(3)
    n = 20
    per_scene = rng.choice([-1.0, 0.0, 1.0], size=n)  # method - reference SR per scene
    a_sr = (per_scene > 0).astype(float)
    b_sr = (per_scene < 0).astype(float)
    seeds = list(range(100, 100 + n)) * 2
    modes = ['log_replay'] * n + ['reactive'] * n
    a = _outcomes(seeds, modes, np.tile(a_sr, 2).tolist())
    b = _outcomes(seeds, modes, np.tile(b_sr, 2).tolist())
    cmp = paired_comparison(a, b)
    assert (cmp.all.n_scenes, cmp.all.n_episodes) == (n, 2 * n)
    assert [(p.part, p.n_scenes, p.n_episodes) for p in cmp.modes] == [
        ('log_replay', n, n),
        ('reactive', n, n),
    ]
    diff_2n = np.tile(per_scene, 2)
    scenes_2n = np.asarray(seeds)
    clustered = bootstrap_interval(diff_2n, scenes_2n)
    assert clustered == pytest.approx(bootstrap_interval(per_scene))  # the same draws
    flat = bootstrap_interval(diff_2n)
    width_c, width_f = clustered.hi - clustered.lo, flat.hi - flat.lo
    assert width_f < 0.85 * width_c
    assert cmp.all.sr.hi - cmp.all.sr.lo == pytest.approx(width_c, abs=0.05)
    assert cmp.all.sr.diff == pytest.approx(per_scene.mean())
    # McNemar over 'all' counts each scene once (its pairs in one mode are the scenes).
    assert cmp.all.sr.mcnemar_p == pytest.approx(cmp.part('reactive').sr.mcnemar_p)
    assert cmp.all.sr.method_only == int((per_scene > 0).sum())


def test_all_mcnemar_is_the_sign_test_on_scenes() -> None:
    # Scene 1: the method wins in both modes; scene 2: it wins in one mode and loses in the
    # other (summed difference 0, not discordant); scene 3: it loses in log replay only.
    seeds = [1, 2, 3, 1, 2, 3]
    modes = ['log_replay'] * 3 + ['reactive'] * 3
    a = _outcomes(seeds, modes, [1, 1, 0, 1, 0, 1])
    b = _outcomes(seeds, modes, [0, 0, 1, 0, 1, 1])
    cmp = paired_comparison(a, b, FAST)
    assert (cmp.all.sr.method_only, cmp.all.sr.reference_only) == (1, 1)
    lr = cmp.part('log_replay').sr
    assert (lr.method_only, lr.reference_only) == (2, 1)
    assert lr.mcnemar_p == pytest.approx(1.0)


def test_pairs_match_by_scene_and_mode_in_any_order() -> None:
    a = _outcomes([5, 6, 7], ['reactive'] * 3, [1, 0, 1], er=[1.0, 2.0, 3.0])
    b = _outcomes([7, 5, 6], ['reactive'] * 3, [1, 1, 0], er=[3.0, 0.0, 2.0])
    cmp = paired_comparison(a, b, FAST)
    assert [p.part for p in cmp.modes] == ['reactive']
    assert cmp.all.sr.diff == pytest.approx(0.0) and cmp.all.er.diff == pytest.approx(1 / 3)
    assert (cmp.all.sr.method_only, cmp.all.sr.reference_only) == (0, 0)
    d = cmp.to_dict()
    json.dumps(d)
    assert set(d) == {'n_scenes', 'n_episodes', 'sr', 'cr', 'er', 'modes', 'n_seeds'}
    assert set(d['modes']) == {'reactive'} and d['n_seeds'] == {'method': 1, 'reference': 1}
    assert set(d['sr']) >= {'diff', 'lo', 'hi', 'mcnemar_p'}
    assert d['er']['mcnemar_p'] is None
    assert format_diff(cmp.all.sr).startswith('+0.00 [')
    again = paired_comparison(a, b, FAST)
    assert again == cmp  # seeded: the same intervals
    with pytest.raises(ValueError, match='no part'):
        cmp.part('log_replay')


def test_errors() -> None:
    a = _outcomes([1, 2], ['log_replay'] * 2, [1, 0])
    with pytest.raises(ValueError, match='different scenes'):
        paired_comparison(a, _outcomes([1, 3], ['log_replay'] * 2, [1, 0]))
    with pytest.raises(ValueError, match='different scenes'):
        paired_comparison(a, _outcomes([1, 2], ['log_replay', 'reactive'], [1, 0]))
    with pytest.raises(ValueError, match='non-empty'):
        _outcomes([], [], [])
    with pytest.raises(ValueError, match='no episodes'):
        outcomes_from_rows([])
    with pytest.raises(ValueError, match='0 or 1'):
        _outcomes([1, 2], ['log_replay'] * 2, [1, 0.5])
    with pytest.raises(ValueError, match='0 or 1'):
        _outcomes([1, 2], ['log_replay'] * 2, [1, 0], cr=[2, 0])
    with pytest.raises(ValueError, match='more than one episode'):
        _outcomes([1, 1], ['log_replay'] * 2, [1, 0])
    with pytest.raises(ValueError, match='unknown agent modes'):
        _outcomes([1], ['replay'], [1])
    with pytest.raises(ValueError, match='non-finite'):
        _outcomes([1], ['reactive'], [1], er=[math.nan])
    with pytest.raises(ValueError, match='unknown'):
        outcomes_from_rows(
            [
                {
                    'scene_seed': 1,
                    'reactive': False,
                    'success': None,
                    'collided': False,
                    'episode_reward': 1.0,
                }
            ]
        )
    with pytest.raises(ValueError, match='n_resamples'):
        BootstrapConfig(n_resamples=0)
    with pytest.raises(ValueError, match='confidence'):
        BootstrapConfig(confidence=1.0)


def test_seed_means_pair_without_mcnemar() -> None:
    seeds, modes = [1, 2, 3], ['log_replay'] * 3
    runs = [
        _outcomes(seeds, modes, [1, 0, 1], er=[1.0, 2.0, 3.0]),
        _outcomes([3, 1, 2], modes, [0, 1, 1], er=[5.0, 3.0, 2.0]),
    ]
    mean = mean_over_seeds(runs)
    assert mean.n_seeds == 2 and mean.scene_seed.tolist() == [1, 2, 3]
    np.testing.assert_allclose(mean.sr, [1.0, 0.5, 0.5])
    np.testing.assert_allclose(mean.er, [2.0, 2.0, 4.0])
    ref = _outcomes(seeds, modes, [0, 0, 1])
    cmp = paired_comparison(mean, ref, FAST)
    assert cmp.all.sr.diff == pytest.approx(1 / 3) and cmp.all.sr.mcnemar_p is None
    assert cmp.n_seeds == (2, 1)
    with pytest.raises(ValueError, match='different scenes'):
        mean_over_seeds([runs[0], _outcomes([1, 2, 4], modes, [1, 0, 1])])


def test_rows_as_closed_loop_reports_them() -> None:
    rows = [
        {'scene_seed': 9, 'reactive': r, 'success': s, 'collided': not s, 'episode_reward': 2.0}
        for r, s in ((False, True), (True, False))
    ]
    o = outcomes_from_rows(rows)
    assert o.keys == [(9, 'log_replay'), (9, 'reactive')]
    assert o.sr.tolist() == [1.0, 0.0] and o.cr.tolist() == [0.0, 1.0]
    # Rows with outcomes only (an early DAgger val report) name what pairing needs.
    with pytest.raises(ValueError, match=r"lacks \['success', 'collided', 'episode_reward'\]"):
        outcomes_from_rows([{'scene_seed': 9, 'reactive': False, 'outcome': 'route_complete'}])
    with pytest.raises(ValueError, match='mode / reactive'):
        outcomes_from_rows([{k: v for k, v in rows[0].items() if k != 'reactive'}])


def test_closed_loop_writes_paired(tmp_path: Path) -> None:
    from training.closed_loop import Args, run

    out = tmp_path / 'cl.json'
    report = run(
        Args(
            out=out,
            split='val',
            count=2,
            methods=('expert', 'constant_velocity', 'stop'),
            bootstrap=BootstrapConfig(n_resamples=500),
        )
    )
    saved = json.loads(out.read_text())
    assert {'meta', 'summary', 'episodes', 'paired'} <= set(saved)
    paired = saved['paired']
    assert paired['reference'] == 'constant_velocity' and paired['bootstrap']['n_resamples'] == 500
    assert set(paired['against']) == {'constant_velocity'}  # no policy ran
    vs = paired['against']['constant_velocity']
    assert set(vs) == {'expert', 'stop'}
    for cmp in vs.values():
        assert (cmp['n_scenes'], cmp['n_episodes']) == (2, 4)
        assert set(cmp['modes']) == {'log_replay', 'reactive'}
        for part in (cmp, *cmp['modes'].values()):
            for k in ('sr', 'cr', 'er'):
                assert part[k]['lo'] <= part[k]['diff'] <= part[k]['hi']
            assert part['sr']['mcnemar_p'] is not None and part['er']['mcnemar_p'] is None
    summary = report['summary']
    assert vs['expert']['sr']['diff'] == pytest.approx(
        summary['expert']['all']['success_rate']
        - summary['constant_velocity']['all']['success_rate']
    )
    md = out.with_suffix('.md').read_text()
    assert 'SR [diff vs constant_velocity]' in md and '(ref)' in md
    assert '| method - constant_velocity | scenes |' in md
    # Another reference; one that did not run is refused.
    again = run(
        Args(
            out=out,
            split='val',
            count=1,
            methods=('stop', 'expert'),
            modes=('log_replay',),
            bootstrap=BootstrapConfig(n_resamples=100),
        )
    )
    assert again['paired']['reference'] == 'stop'
    assert set(again['paired']['against']['stop']['expert']['modes']) == {'log_replay'}
    with pytest.raises(ValueError, match='reference'):
        run(Args(out=out, count=1, methods=('stop',), reference='constant_velocity'))


def _report(path: Path, method: str, rows: list[tuple[int, bool, bool]]) -> Path:
    """A closed_loop-style report: (scene seed, reactive, success) per episode."""
    eps = [
        {
            'method': method,
            'scene_seed': s,
            'reactive': r,
            'success': ok,
            'collided': not ok,
            'episode_reward': 10.0 * ok,
        }
        for s, r, ok in rows
    ]
    path.write_text(json.dumps({'episodes': eps}))
    return path


def test_two_saved_reports_pair_on_their_common_scenes(tmp_path: Path) -> None:
    from training.paired_stats import CompareReports, compare_reports

    # The method drove scenes 1-8, the reference 1-6 (one mode): 6 common pairs, the method
    # wins 3 (scenes 1-3), loses none; scenes 7 and 8 are the method's alone.
    a = _report(tmp_path / 'a.json', 'policy', [(s, False, True) for s in range(1, 9)])
    b = _report(tmp_path / 'b.json', 'policy', [(s, False, s > 3) for s in range(1, 7)])
    with pytest.raises(ValueError, match='different scenes'):
        compare_reports(CompareReports(a, b, bootstrap=FAST))
    cmp = compare_reports(CompareReports(a, b, common=True, bootstrap=FAST))
    assert (cmp['n_scenes'], cmp['n_episodes']) == (6, 6)
    assert cmp['sr']['diff'] == pytest.approx(0.5) and cmp['cr']['diff'] == pytest.approx(-0.5)
    assert cmp['sr']['mcnemar_p'] == pytest.approx(0.25)  # b = 3, c = 0: 2 / 8
    with pytest.raises(ValueError, match=r"no episodes of method 'planner' \(it has \['policy'\]"):
        compare_reports(CompareReports(a, b, method_name='planner'))
