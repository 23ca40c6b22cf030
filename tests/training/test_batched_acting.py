"""Batched acting (issue 23): one policy forward for all in-process envs, the same as per env.

`BatchedInProcessBackend` steps and probes each scene's envs in one simulator call and builds
the N observations as one tensor batch (`training.rl.batched_obs`); these tests hold it to
`InProcessBackend` (one `Simulator` call and one `observation_from_core` per env): the same
observations to float tolerance, the same rewards, flags and probe returns, and the same
trainer rollouts.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from gsdrive_msgs_py.core import nuscenes_rig
from gsdrive_policy.core.config import get_config
from gsdrive_policy.core.observation import Observation
from gsdrive_policy.core.policy import GSDrivePolicy
from gsdrive_sim.core.state import SimState
from training.rl.backend import BackendConfig, BatchedInProcessBackend, InProcessBackend
from training.rl.ppo import Args, PPOTrainer, as_batch, make_backend, policy_pass
from training.rl.ppo_math import PPOConfig

N = 6


def assert_same_observation(a: Observation, b: Observation) -> None:
    """Equal to float tolerance; detections compared on their real (unmasked) rows."""
    for name in ('ego', 'route', 'road_edges', 'images', 'K', 'T_ego_camera'):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            torch.testing.assert_close(x, y, atol=2e-5, rtol=1e-5, msg=name)
    assert a.detection_mask.sum(1).tolist() == b.detection_mask.sum(1).tolist()
    for i in range(a.batch_size):
        torch.testing.assert_close(
            a.detections[i][a.detection_mask[i]],
            b.detections[i][b.detection_mask[i]],
            atol=2e-5,
            rtol=1e-5,
        )


def pair(
    config: str,
    scene_count: int = 3,
    rig: object = None,
) -> tuple[InProcessBackend, BatchedInProcessBackend]:
    cfg = BackendConfig(scene_count=scene_count, time_limit_steps=5)
    pc = get_config(config)
    return (
        InProcessBackend(cfg, N, pc, rig, seed=3),
        BatchedInProcessBackend(cfg, N, pc, rig, seed=3),
    )


@pytest.mark.parametrize('config', ['tiny_state', 'tiny_state_map', 'image_free_map'])
def test_batched_acting_equals_per_env_acting(config: str) -> None:
    per_env, batched = pair(config)
    policy = GSDrivePolicy(get_config(config), seed=0).eval()
    oa, ob = as_batch(per_env.reset()), batched.reset()
    assert isinstance(ob, Observation) and ob.batch_size == N
    g = torch.Generator().manual_seed(0)
    resets = 0
    for _ in range(8):
        assert_same_observation(oa, ob)
        pa, pb = policy.act(oa), policy.act(ob)  # one forward for all N envs
        torch.testing.assert_close(pa.logits_x, pb.logits_x, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(pa.value, pb.value, atol=1e-4, rtol=1e-4)
        actions = torch.stack(
            [torch.randint(40, 80, (N,), generator=g), torch.randint(20, 40, (N,), generator=g)],
            dim=1,
        )
        ra, rb = per_env.step(actions), batched.step(actions)
        torch.testing.assert_close(ra.reward, rb.reward)
        for key in ('terminated', 'truncated', 'steps_left', 'episode_length'):
            assert torch.equal(getattr(ra, key), getattr(rb, key)), key
        for fa, fb in zip(ra.final_observations, rb.final_observations, strict=True):
            assert (fa is None) == (fb is None)
            if fa is not None:
                assert_same_observation(fa, fb)
        resets += int((ra.terminated | ra.truncated).sum())
        oa, ob = as_batch(ra.observations), rb.observations
    assert resets > 0  # the auto-resets were compared too
    assert per_env.scene_seeds == batched.scene_seeds
    assert len(set(batched.scene_seeds)) < N  # some envs share a scene: one batched call
    cand = torch.randn(N, 4, 6, 2, generator=g) + torch.tensor([4.0, 0.0])
    torch.testing.assert_close(per_env.probe(cand, 4, 0.9), batched.probe(cand, 4, 0.9))


def test_batched_observations_with_cameras() -> None:
    cfg = dataclasses.replace(get_config('tiny'), image_width=48, image_height=32)
    rig = nuscenes_rig(48, 32)
    a = InProcessBackend(BackendConfig(scene_count=2), 3, cfg, rig, seed=1)
    b = BatchedInProcessBackend(BackendConfig(scene_count=2), 3, cfg, rig, seed=1)
    assert_same_observation(as_batch(a.reset()), b.reset())


def tiny_state_args(tmp_path: Path, ppo: PPOConfig, backend: BackendConfig) -> Args:
    """A fresh `tiny_state` policy's trainer settings (no checkpoint, no progress bar)."""
    return Args(
        out_dir=tmp_path, init=None, progress=False, config='tiny_state', ppo=ppo, backend=backend
    )


def test_trainer_rollouts_match(tmp_path: Path) -> None:
    args = tiny_state_args(
        tmp_path,
        PPOConfig(num_envs=4, num_steps=4, value_warmup_updates=0),
        BackendConfig(scene_count=2, time_limit_steps=5),
    )
    rollouts = []
    for batched in (False, True):
        run = dataclasses.replace(args, backend=dataclasses.replace(args.backend, batched=batched))
        policy = GSDrivePolicy(get_config('tiny_state'), seed=0)
        backend = make_backend(run, policy.cfg, None)
        assert isinstance(backend, BatchedInProcessBackend) == batched
        trainer = PPOTrainer(policy, backend, run)
        rollouts.append(trainer.collect())
        trainer.update(rollouts[-1])  # minibatches from the batched rows too
    a, b = rollouts
    assert torch.equal(a.actions, b.actions)
    for key in ('log_probs', 'values', 'rewards', 'probe_terms', 'next_values'):
        torch.testing.assert_close(getattr(a, key), getattr(b, key), atol=1e-4, rtol=1e-4)


def test_the_trainer_with_compiled_policy_passes_matches_the_eager_one(tmp_path: Path) -> None:
    # RLConfig.compile_policy: collection (actions, log-probs, values, the probe's
    # candidates and rewards), the reference's logits and an update, against eager.
    args = tiny_state_args(
        tmp_path,
        PPOConfig(num_envs=4, num_steps=3, minibatch_size=6, value_warmup_updates=0),
        BackendConfig(scene_count=2, time_limit_steps=5, batched=True),
    )
    results = []
    for compiled in (False, True):
        run = dataclasses.replace(args, rl=dataclasses.replace(args.rl, compile_policy=compiled))
        policy = GSDrivePolicy(get_config('tiny_state'), seed=0)
        trainer = PPOTrainer(policy, make_backend(run, policy.cfg, None), run)
        assert (trainer.policy_pass is policy_pass) != compiled
        rollout = trainer.collect()
        results.append((rollout, trainer.update(rollout)))
    (a, stats_a), (b, stats_b) = results
    assert torch.equal(a.actions, b.actions)
    for key in ('log_probs', 'values', 'rewards', 'probe_terms', 'ref_logits_x'):
        torch.testing.assert_close(getattr(a, key), getattr(b, key), atol=1e-4, rtol=1e-4)
    assert stats_a.gradient_steps == stats_b.gradient_steps
    for key in ('policy_loss', 'value_loss', 'kl_ref', 'grad_norm'):
        assert getattr(stats_a, key) == pytest.approx(getattr(stats_b, key), rel=1e-3, abs=1e-5)


def test_a_steps_group_states_serve_its_observations_and_probe(monkeypatch) -> None:
    # After a step in which no episode ended, the next step, the observations and the
    # probe reuse the step's group states instead of concatenating the per-env states.
    cfg = BackendConfig(scene_count=2, time_limit_steps=20, envs_per_scene=3)
    backend = BatchedInProcessBackend(cfg, N, get_config('tiny_state'), seed=1)
    backend.reset()
    act = torch.tensor([[60, 30]] * N)
    backend.step(act)
    cats: list[int] = []
    real_cat = SimState.cat

    def counted_cat(states):
        cats.append(len(states))
        return real_cat(states)

    monkeypatch.setattr(SimState, 'cat', staticmethod(counted_cat))
    res = backend.step(act)
    assert not bool((res.terminated | res.truncated).any())
    backend.observation_batch()
    backend.probe(torch.zeros(N, 2, 4, 2), 2, 0.9)
    backend.step(act)
    assert cats == []
    monkeypatch.undo()
    # The reused states are the per-env states: observations equal a fresh concatenation.
    fresh = BatchedInProcessBackend(cfg, N, get_config('tiny_state'), seed=1)
    fresh.load_state_dict(backend.state_dict())
    assert_same_observation(backend.observation_batch(), fresh.observation_batch())


def test_scene_groups_share_a_scene_and_draw_uniformly() -> None:
    """envs_per_scene G: a group's G episode starts go to one scene (own reset seeds), and
    both back ends give the same groups for a seed; an env id outside a group of G fails."""
    cfg = BackendConfig(scene_count=4, time_limit_steps=3, envs_per_scene=3)
    pc = get_config('tiny_state')
    per_env, batched = (
        InProcessBackend(cfg, N, pc, seed=5),
        BatchedInProcessBackend(cfg, N, pc, seed=5),
    )
    for be in (per_env, batched):
        be.reset()
        assert be.scene_seeds[0] == be.scene_seeds[1] == be.scene_seeds[2]
        assert be.scene_seeds[3] == be.scene_seeds[4] == be.scene_seeds[5]
        assert len(set(be.reset_seeds)) == N
    starts: dict[int, int] = {}
    for _ in range(9):  # time limit 3: every env restarts every 3 steps
        actions = torch.tensor([[60, 30]] * N)
        ra, rb = per_env.step(actions), batched.step(actions)
        torch.testing.assert_close(ra.reward, rb.reward)
        assert per_env.scene_seeds == batched.scene_seeds
        for s in per_env.scene_seeds:
            starts[s] = starts.get(s, 0) + 1
    assert len(starts) > 2  # groups moved on to other scenes
    assert len(set(batched.scene_seeds)) <= 2 * 2  # at most two scenes a group at once
    with pytest.raises(ValueError, match='envs_per_scene'):
        BackendConfig(envs_per_scene=0)


def test_reset_noise_starts_a_scenes_episodes_apart() -> None:
    cfg = BackendConfig(scene_count=1, envs_per_scene=N, reset_lateral_noise_m=0.5)
    be = BatchedInProcessBackend(cfg, N, get_config('tiny_state'), seed=0)
    obs = be.reset()
    assert len(set(be.scene_seeds)) == 1
    xy = torch.stack([be.states[i].ego_xy_m[0] for i in range(N)])
    assert float(xy[:, 0].std() + xy[:, 1].std()) > 0.05  # apart, on one scene
    quiet = BatchedInProcessBackend(
        dataclasses.replace(cfg, reset_lateral_noise_m=0.0), N, get_config('tiny_state'), seed=0
    )
    quiet.reset()
    q = torch.stack([quiet.states[i].ego_xy_m[0] for i in range(N)])
    assert torch.equal(q, q[:1].expand_as(q))
    assert obs.batch_size == N


def test_hazard_scenes_join_the_pool() -> None:
    from gsdrive_sim.core.scenario import split_seeds
    from training.rl.backend import scene_pool

    pool = scene_pool('train', 3, 'X', hazard_count=2).tolist()
    assert pool == list(split_seeds('train')[:3]) + list(split_seeds('hazard_train')[:2])
    assert scene_pool('train', 3, 'X').tolist() == list(split_seeds('train')[:3])
    with pytest.raises(ValueError, match='hazard_count'):
        scene_pool('train', 3, 'X', hazard_count=-1)
    with pytest.raises(ValueError, match='hazard_count'):
        scene_pool('hazard_train', 3, 'X', hazard_count=1)


def test_group_state_round_trips_a_checkpoint() -> None:
    cfg = BackendConfig(scene_count=5, time_limit_steps=2, envs_per_scene=2)
    pc = get_config('tiny_state')
    a = BatchedInProcessBackend(cfg, 4, pc, seed=1)
    a.reset()
    a.step(torch.tensor([[60, 30]] * 4))
    saved = a.state_dict()
    b = BatchedInProcessBackend(cfg, 4, pc, seed=99)
    b.load_state_dict(saved)
    for _ in range(4):
        act = torch.tensor([[60, 30]] * 4)
        a.step(act), b.step(act)
        assert a.scene_seeds == b.scene_seeds and a.reset_seeds == b.reset_seeds
    old = dict(
        saved,
        config={
            k: v for k, v in saved['config'].items() if k not in ('envs_per_scene', 'hazard_count')
        },
    )
    # A state saved before these fields existed is a G = 1 back end's: it loads there, and
    # a G = 2 back end refuses it.
    c = BatchedInProcessBackend(dataclasses.replace(cfg, envs_per_scene=1), 4, pc, seed=1)
    c.load_state_dict(old)
    assert c.scene_seeds == saved['scene_seeds']
    with pytest.raises(ValueError, match='saved with'):
        BatchedInProcessBackend(cfg, 4, pc, seed=1).load_state_dict(old)
