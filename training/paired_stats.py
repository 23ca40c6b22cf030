"""Paired comparisons of two methods driven on the same scenes: per-scene differences of SR,
CR and ER with bootstrap intervals over scenes, and McNemar's exact test.

Every closed-loop method drives the same scenes (scene seeds) in each agent mode
(`log_replay`, `reactive`), so two methods compare pair by pair: an episode of one is
matched with the other's episode of the same scene seed and agent mode. A scene's two
modes nearly always end the same way, so they are not two independent samples: over
'all', the unit of resampling is the distinct scene (a cluster of its episodes), and the
sample size is `n_scenes`, not `n_episodes`.

    a = outcomes_from_rows(report['episodes'] rows of one method)   # or Outcomes(...)
    b = outcomes_from_rows(... the reference's rows)
    cmp = paired_comparison(a, b)              # PairedComparison
    cmp.all.sr.diff, cmp.all.sr.lo, cmp.all.sr.hi, cmp.all.sr.mcnemar_p
    cmp.part('reactive').er                    # one agent mode on its own
    cmp.to_dict()                              # {'n_scenes', 'n_episodes', 'sr', 'cr', 'er',
                                               #  'modes': {mode: {...}}, 'n_seeds': {...}}

Definitions, per part ('log_replay', 'reactive': that mode's episodes; 'all': every episode):

- `diff`: the mean over the part's episodes of (method - reference), i.e. the difference
  of the two means (SR, CR: of the rates).
- `[lo, hi]`: percentile bootstrap interval of `diff` at `confidence`: the part's distinct
  scenes are resampled with replacement `n_resamples` times (a seeded generator); each
  resample's statistic is the sum of its episodes' differences over its number of episodes,
  so a scene's episodes always move together and a scene with two modes weighs twice one
  with one (as in `diff`). Within one mode a scene is one episode: the ordinary bootstrap.
- `mcnemar_p` (SR, CR): McNemar's exact test, two-sided: with b the pairs where only the
  method has the event and c those where only the reference does,
  p = min(1, 2 P(X <= min(b, c))), X ~ Binomial(b + c, 1/2) (1 when b + c = 0). In one mode
  a pair is a scene. Over 'all', a scene is discordant by the sign of its summed difference
  over its modes (the exact sign test on scene clusters): a scene is never counted twice,
  and with one mode per scene it is McNemar itself.

Methods trained at several seeds pair their per-scene outcomes averaged over the seeds
(`mean_over_seeds`: a scene's SR is then a fraction). The interval is then over scenes
given those training seeds (the spread between seeds is a separate number), and McNemar,
defined on 0/1 outcomes, is None.

Two saved `training.closed_loop` reports (e.g. two checkpoints on the same val scenes):

    python -m training.paired_stats --method runs/a.json --reference runs/b.json \
        [--method-name policy] [--reference-name policy] [--common] [--out diff.json]

prints the paired table (all, then each mode); `--common` keeps the (scene, mode) pairs
both drove (else they must have driven the same ones).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

MODES = ('log_replay', 'reactive')
METRICS = ('sr', 'cr', 'er')
BINARY_METRICS = ('sr', 'cr')


@dataclass(frozen=True)
class BootstrapConfig:
    """How the intervals are drawn."""

    n_resamples: int = 10_000
    """Bootstrap resamples of the scenes."""
    confidence: float = 0.95
    """Coverage of the percentile interval."""
    seed: int = 0
    """Seed of the resampling generator (`np.random.default_rng`)."""

    def __post_init__(self) -> None:
        if self.n_resamples < 1:
            raise ValueError(f'n_resamples must be >= 1, got {self.n_resamples}')
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f'confidence must be in (0, 1), got {self.confidence}')

    def to_dict(self) -> dict[str, Any]:
        return {'n_resamples': self.n_resamples, 'confidence': self.confidence, 'seed': self.seed}


@dataclass(frozen=True, eq=False)
class Outcomes:
    """One method's episodes, one per (scene seed, agent mode).

    Attributes:
        scene_seed: [E] the episodes' scene seeds.
        mode: [E] their agent modes ('log_replay' or 'reactive').
        sr: [E] success, 0 / 1 (a fraction in [0, 1] when averaged over seeds).
        cr: [E] collided, 0 / 1 (likewise).
        er: [E] episode reward.
        n_seeds: Training seeds averaged into each value (1: one run, SR / CR binary).
    """

    scene_seed: np.ndarray  # [E] int64
    mode: tuple[str, ...]  # [E]
    sr: np.ndarray  # [E] float64
    cr: np.ndarray  # [E] float64
    er: np.ndarray  # [E] float64
    n_seeds: int = 1

    def __post_init__(self) -> None:
        seeds = np.asarray(self.scene_seed)
        if seeds.ndim != 1 or seeds.size == 0:
            raise ValueError(f'scene_seed must be a non-empty [E] array, got shape {seeds.shape}')
        if not np.issubdtype(seeds.dtype, np.integer):
            raise ValueError(f'scene_seed must be integers, got {seeds.dtype}')
        n = seeds.shape[0]
        mode = tuple(str(m) for m in self.mode)
        if len(mode) != n:
            raise ValueError(f'mode has {len(mode)} entries for {n} episodes')
        unknown = sorted(set(mode) - set(MODES))
        if unknown:
            raise ValueError(f'unknown agent modes {unknown}; expected {MODES}')
        if self.n_seeds < 1:
            raise ValueError(f'n_seeds must be >= 1, got {self.n_seeds}')
        values = {}
        for name in METRICS:
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (n,):
                raise ValueError(f'{name} has shape {v.shape}, expected ({n},)')
            if not np.isfinite(v).all():
                raise ValueError(f'{name} has non-finite values')
            values[name] = v
        for name in BINARY_METRICS:
            v = values[name]
            if self.n_seeds == 1 and not np.isin(v, (0.0, 1.0)).all():
                bad = sorted(set(v[~np.isin(v, (0.0, 1.0))].tolist()))[:3]
                raise ValueError(f'{name} must be 0 or 1 for one run, got {bad}')
            if ((v < 0.0) | (v > 1.0)).any():
                raise ValueError(f'{name} must be in [0, 1]')
        keys = list(zip(seeds.tolist(), mode, strict=True))
        if len(set(keys)) != n:
            dup = sorted({k for k in keys if keys.count(k) > 1})[:3]
            raise ValueError(f'more than one episode per (scene seed, mode): {dup}')
        object.__setattr__(self, 'scene_seed', _read_only(seeds.astype(np.int64)))
        object.__setattr__(self, 'mode', mode)
        for name, v in values.items():
            object.__setattr__(self, name, _read_only(v))

    @property
    def num_episodes(self) -> int:
        return int(self.scene_seed.shape[0])

    @property
    def keys(self) -> list[tuple[int, str]]:
        """(scene seed, mode) of each episode, in order."""
        return list(zip(self.scene_seed.tolist(), self.mode, strict=True))

    def take(self, order: Sequence[int]) -> Outcomes:
        """The episodes at indices `order`, in that order."""
        idx = np.asarray(order, dtype=np.int64)
        return Outcomes(
            self.scene_seed[idx],
            tuple(self.mode[i] for i in order),
            self.sr[idx],
            self.cr[idx],
            self.er[idx],
            self.n_seeds,
        )

    def sorted(self) -> Outcomes:
        """The same episodes ordered by (mode, scene seed)."""
        return self.take(
            sorted(range(self.num_episodes), key=lambda i: (self.mode[i], int(self.scene_seed[i])))
        )

    def subset(self, mode: str) -> Outcomes:
        """The episodes of one agent mode (ValueError when there are none)."""
        idx = [i for i, m in enumerate(self.mode) if m == mode]
        if not idx:
            raise ValueError(f'no {mode} episodes')
        return self.take(idx)


def _read_only(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr)
    arr.flags.writeable = False
    return arr


def outcomes_from_rows(rows: Iterable[Mapping[str, Any]]) -> Outcomes:
    """One run's episodes from rows as `training.closed_loop` reports them.

    Args:
        rows: Per episode: 'scene_seed', 'reactive' (bool; or 'mode', a mode name),
            'success', 'collided' (bool) and 'episode_reward' (float).
    Returns:
        The Outcomes, in the rows' order.
    """
    rows = list(rows)
    if not rows:
        raise ValueError('no episodes')
    modes, values = [], {k: [] for k in METRICS}
    for row in rows:
        missing = [
            f for f in ('scene_seed', 'success', 'collided', 'episode_reward') if f not in row
        ]
        if missing or ('mode' not in row and 'reactive' not in row):
            raise ValueError(
                f'an episode row lacks {missing or ["mode / reactive"]} (it has {sorted(row)}): '
                'pairing needs the per-episode metrics of a training.closed_loop report'
            )
        mode = row['mode'] if 'mode' in row else MODES[int(bool(row['reactive']))]
        modes.append(mode)
        for key, field in (('sr', 'success'), ('cr', 'collided'), ('er', 'episode_reward')):
            v = row[field]
            if v is None:
                raise ValueError(f'scene {row["scene_seed"]} ({mode}): {field} is unknown')
            values[key].append(float(v))
    return Outcomes(
        np.asarray([int(r['scene_seed']) for r in rows], dtype=np.int64),
        tuple(modes),
        *(np.asarray(values[k]) for k in METRICS),
    )


def align(method: Outcomes, reference: Outcomes) -> tuple[Outcomes, Outcomes]:
    """Both methods' episodes in the same (mode, scene seed) order.

    Raises ValueError when they did not drive the same (scene seed, mode) pairs.
    """
    a, b = set(method.keys), set(reference.keys)
    if a != b:
        only_a, only_b = sorted(a - b)[:3], sorted(b - a)[:3]
        raise ValueError(
            f'the methods drove different scenes: {len(a - b)} (scene, mode) '
            f'pairs only in the method (e.g. {only_a}), {len(b - a)} only in '
            f'the reference (e.g. {only_b})'
        )
    return method.sorted(), reference.sorted()


def mean_over_seeds(runs: Sequence[Outcomes]) -> Outcomes:
    """Per (scene seed, mode), the mean of several runs' outcomes (training seeds).

    Args:
        runs: One Outcomes per run, all on the same (scene seed, mode) pairs.
    Returns:
        Outcomes in (mode, scene seed) order with n_seeds the runs' total.
    """
    if not runs:
        raise ValueError('no runs to average')
    first = runs[0].sorted()
    aligned = [first] + [align(r, first)[0] for r in runs[1:]]
    weights = np.asarray([r.n_seeds for r in aligned], dtype=np.float64)
    total = float(weights.sum())
    means = [
        sum(w * getattr(r, k) for w, r in zip(weights, aligned, strict=True)) / total
        for k in METRICS
    ]
    means[:2] = [np.clip(m, 0.0, 1.0) for m in means[:2]]  # SR, CR: no rounding out of [0, 1]
    return Outcomes(first.scene_seed, first.mode, *means, n_seeds=int(total))


class McNemar(NamedTuple):
    """An exact two-sided test on discordant pairs.

    Attributes:
        p: The p-value.
        method_only: Pairs (or scenes) where only the method has the event (b).
        reference_only: Pairs (or scenes) where only the reference has it (c).
    """

    p: float
    method_only: int
    reference_only: int


def binomial_two_sided(b: int, c: int) -> float:
    """p = min(1, 2 P(X <= min(b, c))) with X ~ Binomial(b + c, 1/2); 1 when b + c = 0."""
    if b < 0 or c < 0:
        raise ValueError(f'counts must be >= 0, got {b}, {c}')
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(b, c) + 1))
    return min(1.0, 2 * tail / 2**n)  # exact integers, one rounding


def sign_test(diff: np.ndarray) -> McNemar:  # diff: [N]
    """The exact sign test of paired differences: b = #(diff > 0), c = #(diff < 0)."""
    diff = np.asarray(diff, dtype=np.float64)
    b, c = int((diff > 0).sum()), int((diff < 0).sum())
    return McNemar(binomial_two_sided(b, c), b, c)


def mcnemar_exact(
    method: np.ndarray,  # [N] 0 / 1
    reference: np.ndarray,  # [N] 0 / 1
) -> McNemar:
    """McNemar's exact test of two paired binary outcomes (one pair per index)."""
    a, r = np.asarray(method, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    if a.shape != r.shape or a.ndim != 1:
        raise ValueError(f'paired outcomes must be two [N] arrays, got {a.shape}, {r.shape}')
    if a.size == 0:
        raise ValueError('no pairs')
    for name, v in (('method', a), ('reference', r)):
        if not np.isin(v, (0.0, 1.0)).all():
            raise ValueError(
                f'McNemar needs binary outcomes; {name} has values other than 0 and 1'
            )
    return sign_test(a - r)


class Interval(NamedTuple):
    """A point estimate and its percentile bootstrap interval."""

    diff: float
    lo: float
    hi: float


def _cluster_sums(
    diff: np.ndarray, clusters: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:  # [C], [C]
    """Per cluster: the sum of its differences and its number of elements."""
    if clusters is None:
        return diff, np.ones_like(diff)
    clusters = np.asarray(clusters)
    if clusters.shape != diff.shape:
        raise ValueError(f'clusters has shape {clusters.shape}, diff {diff.shape}')
    _, inverse = np.unique(clusters, return_inverse=True)
    c = int(inverse.max()) + 1
    return (
        np.bincount(inverse, weights=diff, minlength=c),
        np.bincount(inverse, minlength=c).astype(np.float64),
    )


def _resample(
    num_clusters: int, config: BootstrapConfig, rng: np.random.Generator
) -> np.ndarray:  # [R, C] int64
    return rng.integers(0, num_clusters, size=(config.n_resamples, num_clusters))


def _interval(
    sums: np.ndarray,  # [C]
    counts: np.ndarray,  # [C]
    idx: np.ndarray,  # [R, C]
    confidence: float,
) -> Interval:
    stats = sums[idx].sum(axis=1) / counts[idx].sum(axis=1)  # [R]
    alpha = 1.0 - confidence
    lo, hi = np.quantile(stats, [alpha / 2, 1 - alpha / 2])
    return Interval(float(sums.sum() / counts.sum()), float(lo), float(hi))


def bootstrap_interval(
    diff: np.ndarray,  # [N]
    clusters: np.ndarray | None = None,  # [N]
    config: BootstrapConfig | None = None,
    rng: np.random.Generator | None = None,
) -> Interval:
    """The mean of `diff` and its percentile bootstrap interval, resampling clusters.

    Args:
        diff: [N] paired differences.
        clusters: [N] cluster id of each (the scene seed); None: each its own cluster.
        config: Resamples and confidence (its seed is used when `rng` is None).
        rng: The generator to draw from (default: `np.random.default_rng(config.seed)`).
    Returns:
        Interval(mean, lo, hi); each resample's statistic is the sum of its clusters'
        differences over their number of elements.
    """
    config = config or BootstrapConfig()
    diff = np.asarray(diff, dtype=np.float64)
    if diff.ndim != 1 or diff.size == 0:
        raise ValueError(f'diff must be a non-empty [N] array, got shape {diff.shape}')
    if not np.isfinite(diff).all():
        raise ValueError('diff has non-finite values')
    sums, counts = _cluster_sums(diff, clusters)
    rng = rng if rng is not None else np.random.default_rng(config.seed)
    return _interval(sums, counts, _resample(sums.shape[0], config, rng), config.confidence)


class MetricDiff(NamedTuple):
    """One metric of a paired comparison.

    Attributes:
        mean: The method's mean.
        ref_mean: The reference's mean.
        diff: mean - ref_mean (the mean of the paired differences).
        lo, hi: The bootstrap interval of diff.
        mcnemar_p: McNemar's exact p (SR, CR of single runs; else None).
        method_only, reference_only: Its discordant pairs (None with mcnemar_p None).
    """

    mean: float
    ref_mean: float
    diff: float
    lo: float
    hi: float
    mcnemar_p: float | None = None
    method_only: int | None = None
    reference_only: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return self._asdict()


class PartComparison(NamedTuple):
    """The comparison over one part: an agent mode, or 'all' (scene-clustered)."""

    part: str
    n_scenes: int
    n_episodes: int
    sr: MetricDiff
    cr: MetricDiff
    er: MetricDiff

    def to_dict(self) -> dict[str, Any]:
        return {
            'n_scenes': self.n_scenes,
            'n_episodes': self.n_episodes,
            **{k: getattr(self, k).to_dict() for k in METRICS},
        }


class PairedComparison(NamedTuple):
    """A method against a reference on the same scenes.

    Attributes:
        all: Every episode, resampled by scene.
        modes: Each agent mode present on its own (in `MODES` order).
        n_seeds: Training seeds averaged into (the method's, the reference's) outcomes.
        config: How the intervals were drawn.
    """

    all: PartComparison
    modes: tuple[PartComparison, ...]
    n_seeds: tuple[int, int]
    config: BootstrapConfig

    def part(self, name: str) -> PartComparison:
        """'all' or an agent mode."""
        if name == 'all':
            return self.all
        for p in self.modes:
            if p.part == name:
                return p
        raise ValueError(f'no part {name!r}; have {["all"] + [p.part for p in self.modes]}')

    def to_dict(self) -> dict[str, Any]:
        """{'n_scenes', 'n_episodes', 'sr', 'cr', 'er' (over all), 'modes': {mode: the same},
        'n_seeds': {'method', 'reference'}}."""
        return {
            **self.all.to_dict(),
            'modes': {p.part: p.to_dict() for p in self.modes},
            'n_seeds': {'method': self.n_seeds[0], 'reference': self.n_seeds[1]},
        }


def _compare_part(
    part: str, a: Outcomes, b: Outcomes, config: BootstrapConfig, rng: np.random.Generator
) -> PartComparison:
    """One part of aligned outcomes (same order): intervals on shared resamples."""
    scene = a.scene_seed
    n_scenes = int(np.unique(scene).size)
    idx = None
    metrics = {}
    binary = a.n_seeds == 1 and b.n_seeds == 1
    for name in METRICS:
        x, y = getattr(a, name), getattr(b, name)
        sums, counts = _cluster_sums(x - y, scene)
        if idx is None:
            idx = _resample(sums.shape[0], config, rng)
        iv = _interval(sums, counts, idx, config.confidence)
        test = None
        if binary and name in BINARY_METRICS:
            test = sign_test(sums) if part == 'all' else mcnemar_exact(x, y)
        metrics[name] = MetricDiff(
            float(x.mean()),
            float(y.mean()),
            iv.diff,
            iv.lo,
            iv.hi,
            *(test if test is not None else (None, None, None)),
        )
    return PartComparison(part, n_scenes, a.num_episodes, **metrics)


def paired_comparison(
    method: Outcomes, reference: Outcomes, config: BootstrapConfig | None = None
) -> PairedComparison:
    """A method against a reference on the same (scene seed, mode) episodes.

    Args:
        method, reference: Their outcomes (any order; matched by scene seed and mode).
        config: Resamples, confidence and seed.
    Returns:
        The comparison over 'all' (resampling scenes) and over each agent mode present.
    """
    config = config or BootstrapConfig()
    a, b = align(method, reference)
    children = np.random.SeedSequence(config.seed).spawn(len(MODES) + 1)
    modes = tuple(
        _compare_part(m, a.subset(m), b.subset(m), config, np.random.default_rng(children[i]))
        for i, m in enumerate(MODES)
        if m in a.mode
    )
    everything = _compare_part('all', a, b, config, np.random.default_rng(children[-1]))
    return PairedComparison(everything, modes, (a.n_seeds, b.n_seeds), config)


def format_interval(d: MetricDiff | Mapping[str, Any], digits: int = 2) -> str:
    """'[+0.12, +0.25]': a difference's interval, signed."""
    lo, hi = (d.lo, d.hi) if isinstance(d, MetricDiff) else (d['lo'], d['hi'])
    return f'[{lo:+.{digits}f}, {hi:+.{digits}f}]'


def format_diff(d: MetricDiff | Mapping[str, Any], digits: int = 2, p_value: bool = True) -> str:
    """'+0.18 [+0.12, +0.25] (p 0.003)': the difference, its interval and McNemar's p."""
    diff = d.diff if isinstance(d, MetricDiff) else d['diff']
    p = d.mcnemar_p if isinstance(d, MetricDiff) else d.get('mcnemar_p')
    text = f'{diff:+.{digits}f} {format_interval(d, digits)}'
    if p_value and p is not None:
        text += f' (p {p:.3g})'
    return text


def paired_table(
    against: Mapping[str, Mapping[str, Any]], reference: str, part: str = 'all', digits: int = 2
) -> str:
    """A Markdown table of methods' paired differences to `reference`.

    Args:
        against: {method: `PairedComparison.to_dict()`} against `reference`.
        reference: Its name (the header).
        part: 'all' or an agent mode (methods without that mode are left out).
        digits: Decimals of the differences.
    Returns:
        Rows: method, scenes, episodes, then ER, CR and SR as diff [95 % interval], with
        McNemar's p of CR and SR in parentheses where defined.
    """
    rows = [
        f'| method - {reference} | scenes | episodes | ER diff | CR diff (p) | SR diff (p) |',
        '|' + '---|' * 6,
    ]
    for name, cmp in against.items():
        c = cmp if part == 'all' else cmp['modes'].get(part)
        if c is None:
            continue
        cells = [format_diff(c[k], digits) for k in ('er', 'cr', 'sr')]
        rows.append(
            f'| {name} | {c["n_scenes"]} | {c["n_episodes"]} | ' + ' | '.join(cells) + ' |'
        )
    return '\n'.join(rows) + '\n'


# ---- two saved reports ------------------------------------------------------------------


@dataclass(frozen=True)
class CompareReports:
    """Pair one method of a closed-loop report with one of another, scene by scene."""

    method: Path
    """The `training.closed_loop` JSON of the method."""
    reference: Path
    """The JSON of the reference (may be the same file, with another name)."""
    method_name: str = 'policy'
    """The method's rows in `method` (its `episodes[].method`)."""
    reference_name: str = 'policy'
    """The reference's rows in `reference`."""
    common: bool = False
    """Keep only the (scene seed, mode) pairs both drove."""
    out: Path | None = None
    """Also write the comparison (`PairedComparison.to_dict()`) here."""
    bootstrap: BootstrapConfig = BootstrapConfig()


def report_outcomes(path: Path, method: str) -> Outcomes:
    """One method's episodes of a saved `training.closed_loop` report."""
    report = json.loads(Path(path).read_text())
    rows = [r for r in report.get('episodes', []) if r.get('method') == method]
    if not rows:
        names = sorted({r.get('method') for r in report.get('episodes', [])})
        raise ValueError(f'{path}: no episodes of method {method!r} (it has {names})')
    return outcomes_from_rows(rows)


def _keep(o: Outcomes, keys: set[tuple[int, str]]) -> Outcomes:
    idx = [i for i, key in enumerate(o.keys) if key in keys]
    if not idx:
        raise ValueError('the two reports share no (scene, mode) pair')
    return o.take(idx)


def compare_reports(args: CompareReports) -> dict[str, Any]:
    a = report_outcomes(args.method, args.method_name)
    b = report_outcomes(args.reference, args.reference_name)
    if args.common:
        keys = set(a.keys) & set(b.keys)
        a, b = _keep(a, keys), _keep(b, keys)
    return paired_comparison(a, b, args.bootstrap).to_dict()


def main() -> None:
    import tyro

    args = tyro.cli(CompareReports)
    cmp = compare_reports(args)
    name = f'{args.method.stem}:{args.method_name}'
    ref = f'{args.reference.stem}:{args.reference_name}'
    for part in ('all', *cmp['modes']):
        print(f'{part}:\n\n' + paired_table({name: cmp}, ref, part))  # noqa: T201 (CLI)
    if args.out is not None:
        args.out.write_text(json.dumps(cmp, indent=1) + '\n')


if __name__ == '__main__':
    main()
