"""Data-parallel PPO learners (`training.rl.distributed`): 2 CPU ranks over gloo.

One `torch.multiprocessing.spawn` of 2 ranks (a FileStore rendezvous, no port) runs every
multi-rank check, so the processes start once: 2 updates of the trainer (a value-head
warm-up, then a full one, then an IL phase of the cyclic loop) on 2 envs x 4 steps each,
then `train` straight and resumed.
"""

from __future__ import annotations

import dataclasses
import datetime
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from gsdrive_policy.core.checkpoint import load_checkpoint
from tests.training.test_il import TRAIN_ARCS, write_arc
from tests.training.test_ppo_train import params, tiny_policy
from training.rl import distributed
from training.rl.backend import BackendConfig, InProcessBackend
from training.rl.cycle import CycleConfig
from training.rl.ppo import Args, PPOTrainer, rank_args, train
from training.rl.ppo_math import PPOConfig
from training.rl.ros_backend import RosBackendConfig

WORLD = 2


def ddp_args(out_dir: Path, updates: int = 2, **changes: object) -> Args:
    """2 envs x 4 steps per rank, minibatches of 4, a 3-step time limit, warm-up of 1."""
    base = Args(
        out_dir=out_dir,
        init=None,
        updates=updates,
        distributed=True,
        ppo=PPOConfig(num_envs=2, num_steps=4, minibatch_size=4, epochs=2, value_warmup_updates=1),
        backend=BackendConfig(time_limit_steps=3),
        progress=False,
        checkpoint_every=100,
    )
    return dataclasses.replace(base, **changes)


def _rank(rank: int, init_file: str, out_dir: Path) -> None:
    torch.set_num_threads(1)
    dist.init_process_group(
        'gloo',
        init_method=f'file://{init_file}',
        rank=rank,
        world_size=WORLD,
        timeout=datetime.timedelta(seconds=60),
    )
    try:
        cycle = CycleConfig(episodes=out_dir / 'expert', every=1, steps=2, batch_size=4)
        args = rank_args(ddp_args(out_dir, cycle=cycle), distributed.info())
        policy = tiny_policy(seed=rank)  # unequal on purpose: the trainer broadcasts rank 0's
        backend = InProcessBackend(args.backend, 2, policy.cfg, None, args.seed)
        tr = PPOTrainer(policy, backend, args)
        result = {
            'start': params(tr.policy),
            'seed': args.seed,
            'rollouts': [],
            'stats': [],
            'il': [],
        }
        for _ in range(2):
            ro = tr.collect()
            result['rollouts'].append(
                {
                    'actions': ro.actions,
                    'env_rewards': ro.env_rewards,
                    'scene_seeds': list(backend.scene_seeds),
                }
            )
            result['stats'].append(tr.update(ro))
            result['il'].append(tr.imitate())
        result.update(end=params(tr.policy), kl=tr.kl.state_dict())
        torch.save(result, out_dir / f'rank{rank}.pt')
        # the launch path: train() on the existing group, straight and resumed
        train(ddp_args(out_dir / 'a', updates=1, schedule_updates=2), tiny_policy())
        train(ddp_args(out_dir / 'b', resume=out_dir / 'a' / 'last.pt'))
        train(ddp_args(out_dir / 'c'), tiny_policy())
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope='module')
def ddp_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out_dir = tmp_path_factory.mktemp('ddp')
    (out_dir / 'expert').mkdir()
    for i, (v, w) in enumerate(TRAIN_ARCS):
        write_arc(out_dir / 'expert' / f'ep{i}.mcap', v, w)
    mp.spawn(_rank, args=(str(out_dir / 'store'), out_dir), nprocs=WORLD, join=True)
    return out_dir


def test_ranks_keep_identical_parameters_on_different_data(ddp_run: Path) -> None:
    r0, r1 = (torch.load(ddp_run / f'rank{r}.pt', weights_only=False) for r in range(WORLD))
    assert (r0['seed'], r1['seed']) == (0, distributed.RANK_SEED_STRIDE)
    for key in r0['start']:  # rank 0's initial weights reached rank 1
        assert torch.equal(r0['start'][key], r1['start'][key]), key
    for key in r0['end']:  # bitwise equal after 2 updates
        assert torch.equal(r0['end'][key], r1['end'][key]), key
    changed = {k for k in r0['end'] if not torch.equal(r0['start'][k], r0['end'][k])}
    assert any(k.startswith('value_head.') for k in changed)  # the warm-up update
    assert any(k.startswith('action_mlp.') for k in changed)  # the full update
    for a, b in zip(r0['rollouts'], r1['rollouts'], strict=True):  # each rank its own data
        assert a['actions'].shape == (4, 2, 2)
        assert not torch.equal(a['actions'], b['actions'])
        assert a['scene_seeds'] != b['scene_seeds']
    assert r0['kl'] == r1['kl'] and r0['kl']['num_updates'] > 0  # one KL controller state
    assert r0['stats'] == r1['stats']  # the same (agreed) stats, early stop included
    # The IL phase after update 2 (none after the warm-up): each rank its own expert
    # batch, one averaged gradient, so the parameters above stayed equal through it.
    assert r0['il'][0] is None and r1['il'][0] is None
    assert r0['il'][1]['total'] != r1['il'][1]['total']


def test_rank_zero_writes_and_every_rank_resumes(ddp_run: Path) -> None:
    for run in ('a', 'b', 'c'):
        assert (ddp_run / run / 'last.pt').exists() and (ddp_run / run / 'tb').is_dir()
        assert (ddp_run / run / 'last.rank1.pt').exists()
        assert not (ddp_run / run / 'last.rank0.pt').exists()
    b, c = (load_checkpoint(ddp_run / run / 'last.pt', 'cpu') for run in ('b', 'c'))
    assert b.step == c.step == 2
    pb, pc = params(b.policy), params(c.policy)
    assert all(torch.equal(pb[k], pc[k]) for k in pc)  # resumed = straight, bit for bit
    assert b.metadata['rl']['kl'] == c.metadata['rl']['kl']
    sb, sc = (torch.load(ddp_run / run / 'last.rank1.pt', weights_only=True) for run in ('b', 'c'))
    assert sb['update'] == sc['update'] == 2 and sb['world_size'] == WORLD
    for name in sc['generators']:
        assert torch.equal(sb['generators'][name], sc['generators'][name])
    assert sb['backend']['scene_seeds'] == sc['backend']['scene_seeds']
    assert sb['backend']['scene_seeds'] != c.metadata['rl']['backend']['scene_seeds']


def test_rank_settings() -> None:
    assert distributed.rank_seed(7, 0) == 7 and distributed.rank_seed(7, 2) == 7 + 2_000_006
    assert distributed.rank_device('cuda', 1) == 'cuda:1'
    assert distributed.rank_device('cuda:0', 1) == 'cuda:0'
    assert distributed.rank_device('cpu', 1) == 'cpu'
    assert distributed.collective_backend('cuda:1') == 'nccl'
    assert distributed.collective_backend('cpu') == 'gloo'
    assert distributed.rank_path(Path('runs/x/last.pt'), 3) == Path('runs/x/last.rank3.pt')
    ros = RosBackendConfig(namespaces=('/a', '/b', '/c', '/d'))
    args = dataclasses.replace(ddp_args(Path('unused')), backend_kind='ros', ros=ros)
    second = rank_args(args, distributed.DistInfo(1, 2, 1))
    assert second.ros.namespaces == ('/c', '/d') and second.seed == distributed.RANK_SEED_STRIDE
    with pytest.raises(ValueError, match='world_size x num_envs'):
        rank_args(args, distributed.DistInfo(0, 3, 0))


def test_single_process_helpers_and_guards(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    x = torch.tensor([1.0, 2.0, 4.0, 9.0])
    assert torch.equal(distributed.normalise(x), (x - x.mean()) / (x.std() + 1e-8))
    assert distributed.all_mean(x) is x
    monkeypatch.setenv('WORLD_SIZE', '2')
    with pytest.raises(ValueError, match='without --distributed'):
        train(dataclasses.replace(ddp_args(tmp_path), distributed=False), tiny_policy())
    monkeypatch.delenv('MASTER_ADDR', raising=False)
    with pytest.raises(ValueError, match='MASTER_ADDR'):
        train(ddp_args(tmp_path), tiny_policy())
