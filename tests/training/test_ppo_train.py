"""The PPO trainer with trajectory probing (`training.rl.ppo`) and its in-process back end.

A tiny image-free policy keeps every run to seconds; the shipped `small` IL policy (images)
drives the probe-credit test, where the candidates must mean something.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from gsdrive_msgs_py.core import nuscenes_rig
from gsdrive_policy.core.checkpoint import load_checkpoint
from gsdrive_policy.core.config import (
    BackboneConfig,
    FlowConfig,
    FusionConfig,
    LogitsConfig,
    LSSConfig,
    get_config,
)
from gsdrive_policy.core.heads import pool_queries
from gsdrive_policy.core.losses import il_loss
from gsdrive_policy.core.observation import Observation, synthetic_observation
from gsdrive_policy.core.policy import GSDrivePolicy
from gsdrive_sim.core.scenario import split_seeds
from tests.training.test_il import TRAIN_ARCS, write_arc
from training.closed_loop import policy_driver
from training.rl.backend import BackendConfig, EpisodeTally, InProcessBackend
from training.rl.cycle import CycleConfig, ILPhase
from training.rl.ppo import (
    DEFAULT_INIT,
    Args,
    PPOTrainer,
    RLConfig,
    action_logits,
    initial_policy,
    sample_actions,
    train,
)
from training.rl.ppo_math import PPOConfig, ProbeRewardConfig


def tiny_policy(seed: int = 0) -> GSDrivePolicy:
    base = get_config('image_free')
    cfg = dataclasses.replace(
        base,
        fusion=FusionConfig(d_model=32, num_heads=2, num_layers=1, num_queries=4),
        flow=FlowConfig(d_model=32, num_layers=1, num_modes=8),
        logits=LogitsConfig(hidden=32),
    )
    return GSDrivePolicy(cfg, seed=seed)


def tiny_image_policy(seed: int = 0) -> GSDrivePolicy:
    """`tiny_policy` with six 48x32 cameras through a tiny backbone and BEV."""
    cfg = dataclasses.replace(
        tiny_policy(seed).cfg,
        name='tiny_images',
        use_images=True,
        image_width=48,
        image_height=32,
        backbone=BackboneConfig(
            stem_channels=8, widths=(8, 8, 16, 16), blocks=(1, 1, 1, 1), neck_channels=16
        ),
        lss=LSSConfig(
            bev_cells=16,
            bev_range_m=32.0,
            bev_channels=4,
            depth_bins=8,
            depth_max_m=34.0,
            bev_token_cells=4,
        ),
    )
    return GSDrivePolicy(cfg, seed=seed)


def tiny_args(out_dir: Path, updates: int = 2, **changes: object) -> Args:
    """4 envs x 8 steps, a 6-step time limit (so episodes truncate and reset in a rollout)."""
    base = Args(
        out_dir=out_dir,
        init=None,
        updates=updates,
        ppo=PPOConfig(value_warmup_updates=1),
        backend=BackendConfig(time_limit_steps=6),
        progress=False,
        checkpoint_every=100,
    )
    return dataclasses.replace(base, **changes)


def params(policy: GSDrivePolicy) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in policy.named_parameters()}


def trainer(args: Args, policy: GSDrivePolicy | None = None) -> PPOTrainer:
    policy = tiny_policy() if policy is None else policy
    backend = InProcessBackend(args.backend, args.ppo.num_envs, policy.cfg, None, args.seed)
    return PPOTrainer(policy, backend, args)


def test_sample_candidates_mode_rule() -> None:
    policy = tiny_policy().eval()
    obs = synthetic_observation(policy.cfg, 3, 2, torch.Generator().manual_seed(1))
    top = policy.sample_candidates(obs, 4, torch.Generator().manual_seed(0))
    w = policy.act(obs).mode_probs
    assert torch.equal(top.modes, w.argmax(-1, keepdim=True).expand(-1, 4))
    sampled = policy.sample_candidates(
        obs, 4, torch.Generator().manual_seed(0), mode_rule='sample'
    )
    assert torch.equal(sampled.cfg_scales, top.cfg_scales)  # the same scale draws
    assert sampled.trajectories.shape == top.trajectories.shape == (3, 4, 6, 2)
    with pytest.raises(ValueError, match='mode_rule'):
        policy.sample_candidates(obs, 4, torch.Generator(), mode_rule='best')


def test_logit_scale_sharpens_sampling_only() -> None:
    lx, ly = torch.tensor([[0.0, 0.1, 0.3]]), torch.tensor([[0.2, 0.0]])
    sx, sy = action_logits(lx, ly, 16.0)
    assert torch.equal(sx.argmax(-1), lx.argmax(-1)) and torch.equal(sx, 16.0 * lx)
    a1 = sample_actions(sx.expand(64, -1), sy.expand(64, -1), torch.Generator().manual_seed(3))
    a2 = sample_actions(sx.expand(64, -1), sy.expand(64, -1), torch.Generator().manual_seed(3))
    assert torch.equal(a1, a2) and a1.shape == (64, 2)
    assert float((a1[:, 0] == 2).float().mean()) > 0.8  # p = 0.96 at scale 16 (0.39 at 1)
    with pytest.raises(ValueError, match='logit_scale'):
        RLConfig(logit_scale=0.0)
    with pytest.raises(ValueError, match='freeze'):
        RLConfig(freeze='heads')
    with pytest.raises(ValueError, match='kl_estimator'):
        RLConfig(kl_estimator='k2')


@pytest.mark.parametrize('estimator', ['k3', 'exact'])
def test_both_kl_estimators_train(tmp_path: Path, estimator: str) -> None:
    """An update with either KL to the reference: the policy moves, the KL it logs is
    finite and >= 0, and two updates from one seed log the same numbers."""
    runs = []
    for k in range(2):
        args = tiny_args(
            tmp_path / f'{estimator}{k}',
            ppo=PPOConfig(value_warmup_updates=0),
            rl=RLConfig(probe=False, kl_estimator=estimator),
        )
        torch.manual_seed(0)
        tr = trainer(args)
        before = params(tr.policy)
        stats = tr.update(tr.collect())
        runs.append(stats.kl_ref)
        assert any(not torch.equal(before[n], p) for n, p in params(tr.policy).items())
    assert math.isfinite(runs[0]) and runs[0] >= 0 and runs[0] == runs[1]


def test_episode_tally_by_hand() -> None:
    """The bookkeeping both back ends share: returns and lengths run per env, an ended
    episode reports them once, a time limit that also terminates counts as terminated."""
    t = EpisodeTally(3)
    for i in range(3):
        t.start(i)
    t.begin()
    assert t.record(0, 1.0, False, False) == (False, False)
    assert t.record(1, 2.0, False, True) == (False, True)
    assert t.record(2, -5.0, True, True) == (True, False)  # terminated wins
    for i in (1, 2):
        t.start(i)
    first = t.result([], [None] * 3, torch.zeros(3, dtype=torch.int64))
    assert first.reward.tolist() == [1.0, 2.0, -5.0]
    assert first.terminated.tolist() == [False, False, True]
    assert first.truncated.tolist() == [False, True, False]
    assert first.episode_length.tolist() == [0, 1, 1]
    assert torch.isnan(first.episode_return[0])
    assert first.episode_return[1:].tolist() == [2.0, -5.0]
    t.begin()
    t.record(0, 0.5, True, False)
    t.record(1, 1.0, False, False)
    t.record(2, 1.0, False, False)
    second = t.result([], [None] * 3, torch.zeros(3, dtype=torch.int64))
    assert second.episode_return[0] == 1.5 and second.episode_length[0] == 2
    assert first.reward.tolist() == [1.0, 2.0, -5.0]  # the first step's result is its own
    assert t.episodes == 5
    saved = t.state_dict()
    other = EpisodeTally(3)
    other.load_state_dict(saved)
    assert (
        other.state_dict()
        == saved
        == {'episode_return': [1.5, 1.0, 1.0], 'episode_length': [2, 1, 1], 'episodes': 5}
    )


def test_backend_observes_as_the_closed_loop_driver() -> None:
    policy = tiny_policy().eval()
    backend = InProcessBackend(BackendConfig(), 2, policy.cfg, None, seed=5)
    observations = backend.reset()
    assert len(set(backend.scene_seeds)) == 2
    assert all(s in split_seeds('train') for s in backend.scene_seeds)
    drive = policy_driver(policy, nuscenes_rig(112, 64))
    for i, obs in enumerate(observations):
        sim = backend._sim(backend.scene_seeds[i])
        out = policy.act(obs)
        mine = sim.waypoint_from_action(torch.stack([out.action_x, out.action_y], 1))
        assert torch.equal(mine, drive(sim, backend.states[i]))
    with pytest.raises(ValueError, match='actions'):
        backend.step(torch.zeros(3, 2, dtype=torch.int64))


def test_rollout_conventions(tmp_path: Path) -> None:
    tr = trainer(tiny_args(tmp_path))
    ro = tr.collect()
    t, n = 8, 4
    assert ro.actions.shape == (t, n, 2) and ro.rewards.shape == (t, n)
    assert len(ro.observations) == t and all(len(row) == n for row in ro.observations)
    done = ro.terminated | ro.truncated
    assert bool(ro.truncated.any())  # the 6-step limit cut episodes inside the rollout
    assert bool((ro.probe_terms[done] == 0).all())  # no probe term on an episode's end
    assert bool((ro.next_values[ro.terminated] == 0).all())
    assert bool((ro.probe_terms[~done] != 0).any())
    # r = w_env r_env + w_probe max_K where the episode goes on, r_env where it ended
    rw = tr.args.reward
    expected = rw.w_env * ro.env_rewards + rw.w_probe * ro.probe_terms
    torch.testing.assert_close(ro.rewards, expected, rtol=1e-5, atol=1e-5)
    # values of the next row are the bootstrap of this row where the episode went on
    cont = ~done[:-1]
    torch.testing.assert_close(ro.next_values[:-1][cont], ro.values[1:][cont])
    assert len(ro.episode_returns) == int(done.sum())


def test_reference_logits_scene_pool_and_timed_sections(tmp_path: Path) -> None:
    args = tiny_args(tmp_path, backend=BackendConfig(time_limit_steps=6, scene_count=3))
    tr = trainer(args)
    ro = tr.collect()
    # The reference's logits, computed for the whole rollout in one batch, are its logits
    # on each row's observations (batching changes only float32 rounding).
    for t in (0, 7):
        ref = tr._forward(tr.reference, Observation.collate(ro.observations[t]))
        torch.testing.assert_close(ro.ref_logits_x[t], ref.logits_x, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(ro.ref_logits_y[t], ref.logits_y, rtol=1e-5, atol=1e-5)
    assert tr.backend.episodes > 4 and set(tr.backend._sims) <= {0, 1, 2}
    tr.update(ro)
    seconds, counts = tr.timer.seconds(), tr.timer.counts()
    for name in (
        'env_step',
        'policy_forward',
        'reference_forward',
        'candidates',
        'probe',
        'ppo_update',
    ):
        assert seconds[name] > 0, name
    live_steps = int((~(ro.terminated | ro.truncated)).any(1).sum())  # probed steps
    assert counts['reference_forward'] == 1 and counts['probe'] == live_steps > 0
    assert counts['ppo_update'] == 1
    for bad in (0, len(split_seeds('train')) + 1):
        with pytest.raises(ValueError, match='scene_count'):
            BackendConfig(scene_count=bad)


@pytest.mark.parametrize('freeze', ['backbone', 'none', 'encoder'])
def test_frozen_parts_keep_their_weights(tmp_path: Path, freeze: str) -> None:
    """By default RL keeps the camera backbone's IL weights and reuses each observation's
    features from collection in the reference and the update; 'none' trains it, 'encoder'
    trains only the heads."""
    args = tiny_args(tmp_path, ppo=PPOConfig(value_warmup_updates=0), rl=RLConfig(freeze=freeze))
    train_backbone = freeze == 'none'
    policy = tiny_image_policy()
    backend = InProcessBackend(args.backend, 4, policy.cfg, nuscenes_rig(48, 32), args.seed)
    tr = PPOTrainer(policy, backend, args)
    before = params(tr.policy)
    ro = tr.collect()
    if train_backbone:
        assert ro.image_features is None
    else:
        assert ro.image_features.shape[:3] == (8, 4, 6)
        for t in (0, 7):  # the features of the observations the actions were taken from
            batch = Observation.collate(ro.observations[t])
            torch.testing.assert_close(
                ro.image_features[t], tr.policy.image_features(batch), rtol=1e-5, atol=1e-6
            )
    for t in (0, 7):  # with or without them, the reference's logits of each row
        ref = tr._forward(tr.reference, Observation.collate(ro.observations[t]))
        torch.testing.assert_close(ro.ref_logits_x[t], ref.logits_x, rtol=1e-5, atol=1e-5)
    tr.update(ro)
    after = params(tr.policy)
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(k.startswith('backbone.') for k in moved) == train_backbone
    for part in ('lss.', 'fusion.', 'flow.'):
        assert any(k.startswith(part) for k in moved) == (freeze != 'encoder'), part
    for part in ('mode_head.', 'action_mlp.', 'value_head.'):
        assert any(k.startswith(part) for k in moved), part
    with pytest.raises(ValueError, match='image_features'):
        batch = Observation.collate(ro.observations[0])
        tr.policy.encode(batch, tr.policy.image_features(batch)[:2])


def test_probing_never_chooses_the_action(tmp_path: Path) -> None:
    with_probe = trainer(tiny_args(tmp_path)).collect()
    without = trainer(tiny_args(tmp_path, rl=RLConfig(probe=False))).collect()
    assert torch.equal(with_probe.actions, without.actions)
    assert torch.equal(with_probe.env_rewards, without.env_rewards)
    assert bool((without.probe_terms == 0).all())
    assert not torch.equal(with_probe.rewards, without.rewards)


def test_short_run_trains_and_writes_a_loadable_checkpoint(tmp_path: Path) -> None:
    before = params(tiny_policy())
    last = train(tiny_args(tmp_path / 'run'), tiny_policy())
    ck = load_checkpoint(last, 'cpu')  # what the policy node does
    assert ck.step == 2 and ck.config.logits.alpha_l == RLConfig().alpha_l
    after = params(ck.policy)
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(k.startswith('value_head.') for k in changed)
    assert any(k.startswith('action_mlp.') for k in changed)  # update 2 moved the policy
    obs = synthetic_observation(ck.config, 1, 2, torch.Generator().manual_seed(0))
    assert ck.policy.act(obs).action_x.shape == (1,)
    assert (tmp_path / 'run' / 'tb').is_dir()


def test_value_warmup_freezes_the_policy(tmp_path: Path) -> None:
    tr = trainer(tiny_args(tmp_path))
    before = params(tr.policy)
    tr.update(tr.collect())
    after = params(tr.policy)
    for k in before:
        assert torch.equal(before[k], after[k]) != k.startswith('value_head.'), k


def test_same_seed_same_parameters(tmp_path: Path) -> None:
    args = tiny_args(tmp_path, ppo=PPOConfig(value_warmup_updates=0))
    runs = []
    for seed in (0, 0, 1):
        tr = trainer(dataclasses.replace(args, seed=seed))
        tr.update(tr.collect())
        runs.append(params(tr.policy))
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])
    assert not all(torch.equal(runs[0][k], runs[2][k]) for k in runs[0])


@pytest.mark.parametrize(
    'variant, value_norm', [('paper', False), ('potential', False), ('paper', True)]
)
def test_resume_is_bit_for_bit(tmp_path: Path, variant: str, value_norm: bool) -> None:
    reward = ProbeRewardConfig(variant=variant)
    rl = RLConfig(value_norm=value_norm)
    first = train(
        tiny_args(tmp_path / 'a', updates=2, schedule_updates=4, reward=reward, rl=rl),
        tiny_policy(),
    )
    resumed = train(tiny_args(tmp_path / 'b', updates=4, resume=first, reward=reward, rl=rl))
    straight = train(tiny_args(tmp_path / 'c', updates=4, reward=reward, rl=rl), tiny_policy())
    b, c = load_checkpoint(resumed, 'cpu'), load_checkpoint(straight, 'cpu')
    assert b.step == c.step == 4
    pb, pc = params(b.policy), params(c.policy)
    assert all(torch.equal(pb[k], pc[k]) for k in pc)
    rb, rc = b.metadata['rl'], c.metadata['rl']
    assert rb['kl'] == rc['kl'] and rb['backend']['scene_seeds'] == rc['backend']['scene_seeds']
    for name in rc['generators']:
        assert torch.equal(rb['generators'][name], rc['generators'][name])
    for sb, sc in zip(rb['backend']['states'], rc['backend']['states'], strict=True):
        assert all(torch.equal(sb[k], sc[k]) for k in sc)
    assert rb['value_norm'] == rc['value_norm'] and (rc['value_norm'] is not None) == value_norm


def test_potential_variant_rewards_are_the_potential_differences(tmp_path: Path) -> None:
    """r_t = r_env + w_probe (gamma Phi(s_{t+1}) - Phi(s_t)), Phi(s_t) the previous step's
    probe of the same env; the trainer starts from a probe of the reset states."""
    args = tiny_args(tmp_path, reward=ProbeRewardConfig(variant='potential'))
    tr = trainer(args)
    ro = tr.collect()
    assert tr.potential is not None and tr.potential.shape == (4,)
    assert bool(torch.isfinite(tr.potential).all())
    live = ~(ro.terminated | ro.truncated)  # [T, N]
    gamma, w = args.ppo.gamma, args.reward.w_probe
    phi_next = ro.probe_terms.double()  # Phi(s_{t+1}) where live, else 0
    checked = 0
    for t in range(1, ro.rewards.shape[0]):
        for i in range(4):
            if bool(live[t - 1, i]):  # Phi(s_t) is the probe of step t - 1
                want = ro.env_rewards[t, i].double() + w * (
                    gamma * phi_next[t, i] - phi_next[t - 1, i]
                )
                assert float(ro.rewards[t, i]) == pytest.approx(float(want), abs=1e-4)
                checked += 1
    assert checked >= 16
    # A state's own level is out of the reward: the shaped minus the base reward averages
    # far below the paper variant's w_probe x max_K (about w_probe x Phi per step).
    paper = trainer(tiny_args(tmp_path)).collect()
    assert torch.equal(paper.actions, ro.actions)  # the same actions, the same states
    assert float((ro.rewards - ro.env_rewards).abs().mean()) < float(
        (paper.rewards - paper.env_rewards).abs().mean()
    )
    # Without probing (PPO) the variant changes nothing: the base reward.
    plain = trainer(tiny_args(tmp_path, reward=args.reward, rl=RLConfig(probe=False))).collect()
    assert torch.equal(plain.rewards, plain.env_rewards) and tr.potential is not None


@pytest.mark.parametrize('variant', ['paper', 'potential'])
def test_probe_term_credits_the_action_taken(variant: str) -> None:
    """From one state, the expert's snapped action earns a higher probe term at s_{t+1}
    than steering hard left off the lane (which does not end the episode at once)."""
    args = Args(
        progress=False,
        ppo=PPOConfig(num_envs=2, minibatch_size=2),
        reward=ProbeRewardConfig(variant=variant),
    )
    policy, rig = initial_policy(args)  # the shipped small IL policy, images at 112 x 64
    assert args.init == DEFAULT_INIT
    backend = InProcessBackend(args.backend, 2, policy.cfg, rig, seed=0)
    backend.reset()
    sim = backend._sim(0)
    state = sim.reset(0)
    for _ in range(3):
        state, _ = sim.step(
            state, sim.waypoint_from_action(sim.nearest_action(sim.expert_waypoint(state)))
        )
    backend.scene_seeds = [0, 0]
    backend.states = [state, state]
    tr = PPOTrainer(policy, backend, args)
    tr.potential = torch.full((2,), 3.0, dtype=torch.float64)  # the same s_t for both envs
    good = sim.nearest_action(sim.expert_waypoint(state))[0]
    bad = torch.tensor([int(good[0]), policy.cfg.grid.num_y - 1])  # full left
    res = backend.step(torch.stack([good, bad]))
    assert not bool((res.terminated | res.truncated).any())
    reward, probe = tr.shaped_reward(res)
    assert float(probe[0]) > float(probe[1]) + 1.0
    assert float(reward[0]) > float(reward[1])


def test_preload_builds_the_pool_it_will_draw_from() -> None:
    """`InProcessBackend.preload`: the pool's first `max_cached_sims` simulators, with their
    Gaussians only when the policy renders; later draws reuse them."""
    pool = list(split_seeds('train')[:3])
    config = BackendConfig(scene_count=3, max_cached_sims=2)
    free = InProcessBackend(config, 2, get_config('image_free'), None, seed=0)
    free.preload()
    assert list(free._sims) == pool[:2]
    assert all(sim._scene is None for sim in free._sims.values())  # no images: no Gaussians
    images = InProcessBackend(config, 2, get_config('small'), nuscenes_rig(48, 32), seed=0)
    images.preload()
    built = dict(images._sims)
    assert list(built) == pool[:2] and all(s._scene is not None for s in built.values())
    for seed in pool[:2]:
        assert images._sim(seed) is built[seed]


# --- the cyclic IL <-> RL loop -------------------------------------------------------------


@pytest.fixture(scope='module')
def expert_episodes(tmp_path_factory) -> Path:
    """Expert arcs as episode MCAPs (test_il's), the IL phases' training split."""
    root = tmp_path_factory.mktemp('expert')
    for i, (v, w) in enumerate(TRAIN_ARCS):
        write_arc(root / f'ep{i}.mcap', v, w)
    return root


@pytest.mark.parametrize(
    'bad',
    [
        {'every': 0},
        {'steps': 0},
        {'batch_size': 0},
        {'learning_rate': 0.0},
        {'learning_rate': math.nan},
        {'grad_clip': -1.0},
        {'w_action': -0.1},
        {'max_episodes': -1},
    ],
)
def test_cycle_config_rejects_bad_values(bad: dict) -> None:
    with pytest.raises(ValueError, match='CycleConfig'):
        CycleConfig(**bad)


def test_cycle_without_episodes_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r'no episode \.mcap \(or sample \.npz\) files'):
        trainer(tiny_args(tmp_path, cycle=CycleConfig(episodes=tmp_path / 'none')))


def test_il_phases_follow_the_schedule_and_train_what_il_trains(
    tmp_path: Path, expert_episodes: Path
) -> None:
    """With every=2 and one warm-up update, phases follow updates 2 and 4 (none after the
    warm-up alone); a phase moves the flow head and never the value head."""
    cycle = CycleConfig(episodes=expert_episodes, every=2, steps=2, batch_size=8)
    tr = trainer(tiny_args(tmp_path, cycle=cycle))
    assert tr.il_phase is not None and tr.il_phase.episode_count == len(TRAIN_ARCS)
    ran = []
    for _ in range(4):
        tr.update(tr.collect())
        before = params(tr.policy)
        losses = tr.imitate()
        after = params(tr.policy)
        changed = {k for k in before if not torch.equal(before[k], after[k])}
        ran.append(losses is not None)
        if losses is None:
            assert not changed
        else:
            assert set(losses) == {'total', 'mode', 'mse', 'velocity', 'action'}
            assert any(k.startswith('flow.') for k in changed)
            assert not any(k.startswith('value_head.') for k in changed)
    assert ran == [False, True, False, True]
    assert tr.timer.counts()['il_phase'] == 2


def test_an_il_phase_pulls_the_trajectories_towards_the_expert(expert_episodes: Path) -> None:
    """30 IL steps from a fresh policy lower the IL loss on a fixed expert batch (same
    flow times and dropout before and after) well below where it started."""
    policy = tiny_policy().eval()
    phase = ILPhase(
        policy,
        CycleConfig(episodes=expert_episodes, steps=30, batch_size=16, learning_rate=1e-3),
        seed=0,
    )
    idx = torch.arange(len(phase.data))

    def loss() -> float:
        obs, gt = phase.data.get(idx)
        with torch.no_grad():
            out = policy.forward_train(obs, gt, torch.Generator().manual_seed(7), phase.labels)
        return float(il_loss(out, phase.loss_config).mse)

    first = loss()
    phase.run()
    assert loss() < 0.7 * first


def test_resume_with_il_phases_is_bit_for_bit(tmp_path: Path, expert_episodes: Path) -> None:
    cycle = CycleConfig(episodes=expert_episodes, every=1, steps=2, batch_size=8)
    first = train(
        tiny_args(tmp_path / 'a', updates=2, schedule_updates=4, cycle=cycle), tiny_policy()
    )
    resumed = train(tiny_args(tmp_path / 'b', updates=4, resume=first, cycle=cycle))
    straight = train(tiny_args(tmp_path / 'c', updates=4, cycle=cycle), tiny_policy())
    b, c = load_checkpoint(resumed, 'cpu'), load_checkpoint(straight, 'cpu')
    pb, pc = params(b.policy), params(c.policy)
    assert all(torch.equal(pb[k], pc[k]) for k in pc)
    cb, cc = b.metadata['rl']['cycle'], c.metadata['rl']['cycle']
    assert torch.equal(cb['generator'], cc['generator'])
    assert cb['optimizer']['state'].keys() == cc['optimizer']['state'].keys()
    # The cycle is part of the run: a checkpoint resumes only with the same setting.
    with pytest.raises(ValueError, match='with the cyclic IL phases'):
        train(tiny_args(tmp_path / 'd', updates=5, resume=straight))
    plain = train(tiny_args(tmp_path / 'e', updates=1), tiny_policy())
    with pytest.raises(ValueError, match='without the cyclic IL phases'):
        train(tiny_args(tmp_path / 'f', updates=2, resume=plain, cycle=cycle))


# --- value normalisation ---------------------------------------------------------------------


def test_value_norm_rescales_the_head_without_changing_a_value(tmp_path: Path) -> None:
    """With rl.value_norm the rollout's values are the denormalised head outputs, and the
    statistics' update before each update's epochs (PopArt) changes the head's scale but
    no value."""
    tr = trainer(tiny_args(tmp_path, rl=RLConfig(value_norm=True)))
    tr.update(tr.collect())  # statistics away from (0, 1)
    norm = tr.value_norm
    assert norm is not None and norm.updates == 1 and norm.std != 1.0
    ro = tr.collect()
    obs = Observation.collate(ro.observations[0])

    def values() -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            head = tr.policy.value_head(pool_queries(tr.policy.encode(obs)))
        return head, norm.denormalise(head)

    head, value = values()
    torch.testing.assert_close(value, ro.values[0])
    returns = ro.values.flatten() + 50.0  # far from the statistics: they must move
    std = norm.std
    targets, old, clip = tr._value_targets(returns, ro.values.flatten())
    head_after, value_after = values()
    assert norm.updates == 2 and norm.std != std
    assert not torch.allclose(head_after, head)
    torch.testing.assert_close(value_after, value, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(norm.denormalise(targets), returns)
    assert clip == pytest.approx(PPOConfig().value_clip / norm.std)


def test_default_init_is_found_from_any_directory(tmp_path: Path) -> None:
    """`python -m training.ppo` outside the repository root: its default `--init` is the
    installed package share's policy, an absolute path (it was relative to the root)."""
    import os
    import subprocess
    import sys

    assert DEFAULT_INIT.is_absolute() and DEFAULT_INIT.is_file(), DEFAULT_INIT
    out = subprocess.run(
        [
            sys.executable,
            '-c',
            'from training.rl.ppo import DEFAULT_INIT; '
            'print(DEFAULT_INIT, DEFAULT_INIT.is_file())',
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, 'OMP_NUM_THREADS': '1'},
    )
    assert out.returncode == 0, out.stderr[-2000:]
    path, found = out.stdout.split()
    assert found == 'True' and Path(path) == DEFAULT_INIT, out.stdout
