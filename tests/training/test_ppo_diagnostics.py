"""Issue 23's per-update diagnostics, presets, controls and candidate diversity.

The diagnostics are computed on a hand-made rollout and checked against hand-computed
values; the presets' settings round-trip through a checkpoint; the shuffled-advantage
control permutes the advantages and nothing else; the gradient-cosine tool is 1 for a
rollout with itself; candidates of K > 1 differ.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from gsdrive_policy.core.checkpoint import load_checkpoint
from gsdrive_policy.core.config import get_config
from gsdrive_policy.core.observation import synthetic_observation
from gsdrive_policy.core.policy import GSDrivePolicy
from training.rl.backend import BackendConfig
from training.rl.diagnostics import (
    ScalarLog,
    candidate_diversity,
    explained_variance,
    probe_stats,
    rollout_diagnostics,
)
from training.rl.grad_cosine import cosine, policy_gradient
from training.rl.ppo import (
    PRESETS,
    Args,
    PPOTrainer,
    args_from_dict,
    args_to_dict,
    make_backend,
    preset_args,
    train,
)
from training.rl.ppo_math import PPOConfig


def t64(*rows: object) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float64)


def test_diagnostics_on_a_hand_made_rollout() -> None:
    # T = 2 steps, N = 2 envs, K = 2 candidates; env 1 terminates at step 0.
    returns_k = t64([[1.0, 3.0], [2.0, 2.0]], [[0.0, 4.0], [5.0, 1.0]])  # [T, N, K]
    terminated = torch.tensor([[False, True], [False, False]])
    truncated = torch.zeros(2, 2, dtype=torch.bool)
    next_values = t64([1.0, 0.0], [2.0, 3.0])
    ro = SimpleNamespace(
        values=t64([1.0, 2.0], [3.0, 4.0]),
        probe_returns=returns_k,
        terminated=terminated,
        truncated=truncated,
        next_values=next_values,
        episode_returns=[4.0, 6.0],
        candidate_diversity=t64([2.0, 0.0], [4.0, 6.0]),
    )
    ret = t64([2.0, 2.0], [3.0, 6.0])
    adv = ret - ro.values
    d = rollout_diagnostics(ro, adv, ret)
    # explained variance: Var(R) = 2.6875, Var(R - V) = Var([1, 0, 0, 2]) = 0.6875.
    assert d['charts/explained_variance'] == pytest.approx(1 - 0.6875 / 2.6875)
    assert d['charts/return_mean'] == 5.0 and d['charts/episodes'] == 2.0
    assert d['charts/gae_return_mean'] == pytest.approx(3.25)
    # live transitions: (0, 0), (1, 0), (1, 1): max_K = 3, 4, 5.
    assert d['probe/term_mean'] == pytest.approx(4.0)
    assert d['probe/term_std'] == pytest.approx(math.sqrt(2 / 3))
    assert d['probe/var_across_actions'] == pytest.approx(2 / 3)
    # within-probe variances of [1, 3], [0, 4], [5, 1]: 1, 4, 4.
    assert d['probe/var_across_candidates'] == pytest.approx(3.0)
    # terms 3, 4, 5 against V(s') 1, 2, 3: perfectly correlated.
    assert d['probe/corr_next_value'] == pytest.approx(1.0)
    assert d['probe/candidate_diversity_m'] == pytest.approx(3.0)


def test_diagnostics_edge_cases() -> None:
    assert math.isnan(explained_variance(t64(1.0, 2.0), t64(3.0, 3.0)))
    assert explained_variance(t64(1.0, 2.0), t64(1.0, 2.0)) == 1.0
    none_live = probe_stats(
        torch.zeros(1, 2, 3, dtype=torch.float64),
        torch.zeros(1, 2, dtype=torch.bool),
        torch.zeros(1, 2),
    )
    assert all(math.isnan(v) for v in none_live.values())
    with pytest.raises(ValueError, match='probe_stats'):
        probe_stats(torch.zeros(2, 3), torch.zeros(2, dtype=torch.bool), torch.zeros(2))


def test_candidate_diversity_by_hand() -> None:
    traj = torch.zeros(1, 3, 6, 2)
    traj[0, 1, -1] = torch.tensor([3.0, 4.0])  # 5 m from the first
    traj[0, 2, -1] = torch.tensor([0.0, 4.0])  # 4 m from the first, 3 m from the second
    assert candidate_diversity(traj).tolist() == pytest.approx([(5 + 4 + 3) / 3])
    assert candidate_diversity(traj[:, :1]).tolist() == [0.0]


@pytest.mark.parametrize(
    'rule, noise', [('top', 0.0), ('spread', 0.0), ('spread', 0.3), ('top', 0.3)]
)
def test_candidates_differ_for_k_above_one(rule: str, noise: float) -> None:
    cfg = get_config('tiny_state')
    policy = GSDrivePolicy(cfg, seed=0).eval()
    torch.nn.init.normal_(policy.flow.out.weight, std=0.05)  # a flow that moves the modes
    obs = synthetic_observation(cfg, 3, 4, torch.Generator().manual_seed(0))
    cand = policy.sample_candidates(
        obs, 5, torch.Generator().manual_seed(1), (0.0, 2.0), mode_rule=rule, start_noise_m=noise
    )
    div = candidate_diversity(cand.trajectories)
    assert div.shape == (3,) and bool((div > 0).all())
    if rule == 'spread':  # K different modes
        assert all(len(set(row)) == 5 for row in cand.modes.tolist())
    one = policy.sample_candidates(obs, 1, torch.Generator().manual_seed(1))
    assert candidate_diversity(one.trajectories).tolist() == [0.0, 0.0, 0.0]


def test_spread_candidates_are_more_diverse_than_top() -> None:
    cfg = get_config('tiny_state')
    policy = GSDrivePolicy(cfg, seed=0).eval()
    obs = synthetic_observation(cfg, 4, 4, torch.Generator().manual_seed(0))

    def div(rule: str, noise: float = 0.0) -> float:
        c = policy.sample_candidates(
            obs,
            5,
            torch.Generator().manual_seed(1),
            (0.0, 2.0),
            mode_rule=rule,
            start_noise_m=noise,
        )
        return float(candidate_diversity(c.trajectories).mean())

    # An untrained flow leaves every run at its centre: 'top' K times one centre.
    assert div('top') == pytest.approx(0.0, abs=1e-5)
    assert div('spread') > 1.0 and div('top', 0.3) > 0.1


def test_scalar_log_resumes(tmp_path: Path) -> None:
    path = tmp_path / 'scalars.json'
    log = ScalarLog(path)
    for u in (1, 2, 3):
        log.add(u, {'charts/x': u, 'probe/y': math.nan})
    log.write()
    again = ScalarLog(path, start=2)
    again.add(3, {'charts/x': 30.0})
    again.write()
    data = json.loads(path.read_text())['scalars']
    assert data['charts/x'] == [[1, 1.0], [2, 2.0], [3, 30.0]]
    assert data['probe/y'] == [[1, None], [2, None]]


@pytest.mark.parametrize('name', sorted(PRESETS))
def test_presets_round_trip_through_a_checkpoint(tmp_path: Path, name: str) -> None:
    args = preset_args(
        name,
        out_dir=tmp_path / name,
        updates=1,
        progress=False,
        init=None,
        config='tiny_state',
        checkpoint_every=1,
    )
    assert args.preset == name
    assert args_from_dict(Args, json.loads(json.dumps(args_to_dict(args)))) == args
    small = dataclasses.replace(
        args,
        ppo=dataclasses.replace(
            args.ppo, num_envs=2, num_steps=4, minibatch_size=4, value_warmup_updates=0
        ),
        backend=dataclasses.replace(
            args.backend, compile_probe=False, scene_count=2, max_cached_sims=2, time_limit_steps=5
        ),
    )
    last = train(small)
    saved = load_checkpoint(last).metadata['settings']
    assert args_from_dict(Args, saved) == small
    scalars = json.loads((small.out_dir / 'scalars.json').read_text())['scalars']
    for key in (
        'losses/entropy',
        'charts/kl_ref',
        'charts/kappa',
        'charts/clip_fraction',
        'charts/approx_kl',
        'charts/explained_variance',
        'losses/value_loss',
        'charts/grad_norm',
        'charts/return_mean',
        'probe/term_mean',
        'probe/term_std',
        'probe/var_across_actions',
        'probe/var_across_candidates',
        'probe/corr_next_value',
        'probe/candidate_diversity_m',
    ):
        assert [e[0] for e in scalars[key]] == [1], key


def test_cpu_preset_settings() -> None:
    cpu, paper = preset_args('cpu'), preset_args('paper')
    assert 256 <= cpu.ppo.batch_size <= 512 and 64 <= cpu.ppo.minibatch_size <= 128
    assert cpu.ppo.epochs == 4 and cpu.rl.critic == 'detached' and cpu.backend.batched
    assert (paper.ppo.num_envs, paper.ppo.num_steps, paper.ppo.minibatch_size) == (4, 8, 4)
    assert paper.rl.critic == 'shared' and not paper.backend.batched
    with pytest.raises(ValueError, match='unknown preset'):
        preset_args('gpu')


def _trainer(tmp_path: Path, **rl: object) -> PPOTrainer:
    args = Args(
        out_dir=tmp_path,
        init=None,
        progress=False,
        config='tiny_state',
        ppo=PPOConfig(num_envs=2, num_steps=4, value_warmup_updates=0),
        backend=BackendConfig(scene_count=2, time_limit_steps=5, batched=True),
    )
    args = dataclasses.replace(args, rl=dataclasses.replace(args.rl, **rl))
    policy = GSDrivePolicy(get_config('tiny_state'), seed=0)
    return PPOTrainer(policy, make_backend(args, policy.cfg, None), args)


def test_detached_critic_leaves_the_encoder_to_the_policy_terms(tmp_path: Path) -> None:
    tr = _trainer(tmp_path, critic='detached', probe=False)
    ro = tr.collect()
    obs = ro.observations[0]
    fused = tr.policy.encode(obs)
    from gsdrive_policy.core.heads import pool_queries

    v = tr.policy.value_head(pool_queries(fused.detach())).sum()
    v.backward()
    assert tr.policy.fusion.layers[0].ffn[0].weight.grad is None
    tr.update(ro)  # runs with the detached value head


def test_shuffled_advantages_permute_and_still_train(tmp_path: Path) -> None:
    a, b = _trainer(tmp_path / 'a'), _trainer(tmp_path / 'b', shuffle_advantages=True)
    ra, rb = a.collect(), b.collect()
    assert torch.equal(ra.actions, rb.actions)  # the same rollout, other credit
    sa, sb = a.update(ra), b.update(rb)
    assert sa.policy_loss != sb.policy_loss and math.isfinite(sb.policy_loss)


def test_gradient_cosine_of_a_rollout_with_itself_is_one(tmp_path: Path) -> None:
    tr = _trainer(tmp_path, probe=False)
    ro = tr.collect()
    g = policy_gradient(tr, ro)
    assert g.ndim == 1 and float(g.norm()) > 0
    assert cosine(g, g) == pytest.approx(1.0)
    other = _trainer(tmp_path / 'o', probe=False)
    other.backend = make_backend(dataclasses.replace(other.args, seed=5), other.policy.cfg, None)
    c = cosine(g, policy_gradient(other, other.collect()))
    assert -1.0 <= c <= 1.0
