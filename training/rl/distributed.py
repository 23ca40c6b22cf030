"""Data-parallel PPO learners over `torch.distributed`: the helpers `training.rl.ppo` calls.

    torchrun --nproc_per_node 2 -m training.ppo --distributed --out-dir runs/ppo_ddp
    torchrun --nnodes 2 --node-rank 0 --master-addr HOST0 --master-port 29500 \\
        --nproc_per_node 1 -m training.ppo --distributed ...        # and node-rank 1 on HOST1

torchrun sets WORLD_SIZE, RANK, LOCAL_RANK, MASTER_ADDR and MASTER_PORT in every process it
starts; `process_group` reads them (the `env://` rendezvous) and picks the collective back
end from the device: 'nccl' for CUDA, 'gloo' otherwise. A process group that already exists
(a test's, or a caller's) is used as it is and left alone.

What each rank owns and what the ranks share (training.rl.ppo's docstring has the trainer
side):

- Data: each rank runs its own back end and generators, seeded `rank_seed(seed, rank)` =
  seed + rank x 1_000_003 (a prime, so ranks of nearby seeds never share a stream; rank 0
  keeps `seed`, so its data are those of a single-process run of the same seed).
- Parameters: broadcast from rank 0 when the trainer is built, then kept equal by averaging
  the gradients (`average_gradients`, one all-reduce of the flattened gradients after each
  backward) before the identical clip and optimiser step on every rank. The sum of an
  all-reduce reaches every rank as the same bits, so the ranks stay bitwise equal.
- Scalars every rank must agree on: `all_mean` (one all-reduce, divided by the world size).
- Advantages: `normalise` with the global mean and (unbiased) std over every rank's rollout.
- Settings that must match (batch and minibatch sizes, epochs, ...): `check_same` compares
  the ranks' values and raises before the first update instead of deadlocking in it.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

import torch
import torch.distributed as dist
from torch import Tensor

log = logging.getLogger(__name__)

RANK_SEED_STRIDE = 1_000_003
"""Rank r's seed is seed + r x this (a prime)."""
TORCHRUN_VARS = ('WORLD_SIZE', 'RANK', 'LOCAL_RANK', 'MASTER_ADDR', 'MASTER_PORT')


class DistInfo(NamedTuple):
    """Where this process sits among the learners (world_size 1: not distributed)."""

    rank: int
    world_size: int
    local_rank: int


SINGLE = DistInfo(0, 1, 0)


def launched_by_torchrun() -> bool:
    """Whether torchrun's variables say this process is one of several (WORLD_SIZE > 1)."""
    return int(os.environ.get('WORLD_SIZE', '1')) > 1


def env_info() -> DistInfo:
    """This process's place from torchrun's environment variables.

    Raises:
        ValueError: A variable torchrun sets is missing.
    """
    missing = [name for name in TORCHRUN_VARS if name not in os.environ]
    if missing:
        raise ValueError(
            f'distributed training needs the variables torchrun sets; missing '
            f'{missing} (launch with `torchrun --nproc_per_node N -m '
            f'training.ppo --distributed ...`)'
        )
    return DistInfo(
        int(os.environ['RANK']), int(os.environ['WORLD_SIZE']), int(os.environ['LOCAL_RANK'])
    )


def info() -> DistInfo:
    """The current process group's rank and size (`SINGLE` when there is none)."""
    if not (dist.is_available() and dist.is_initialized()):
        return SINGLE
    return DistInfo(
        dist.get_rank(), dist.get_world_size(), int(os.environ.get('LOCAL_RANK', dist.get_rank()))
    )


def rank_seed(seed: int, rank: int) -> int:
    """Rank `rank`'s seed: seed + rank x `RANK_SEED_STRIDE` (rank 0 keeps `seed`)."""
    if rank < 0:
        raise ValueError(f'rank must be >= 0, got {rank}')
    return seed + rank * RANK_SEED_STRIDE


def rank_device(device: str, local_rank: int) -> str:
    """Rank `local_rank`'s device: a CUDA device without an index becomes cuda:<local_rank>;
    anything else (cpu, an explicit cuda:<i>) is kept."""
    d = torch.device(device)
    if d.type == 'cuda' and d.index is None:
        return f'cuda:{local_rank}'
    return device


def collective_backend(device: torch.device | str) -> str:
    """'nccl' for a CUDA device, 'gloo' otherwise."""
    return 'nccl' if torch.device(device).type == 'cuda' else 'gloo'


@contextlib.contextmanager
def process_group(device: str) -> Iterator[DistInfo]:
    """Join the learners torchrun started (or use the process group that exists).

    Args:
        device: The run's device; this rank's (`rank_device`'s) picks 'nccl' or 'gloo'.

    Yields:
        This process's `DistInfo`; the group this call created is destroyed on exit.
    """
    if dist.is_initialized():
        yield info()
        return
    env = env_info()
    device = rank_device(device, env.local_rank)
    backend = collective_backend(device)
    d = torch.device(device)
    dist.init_process_group(
        backend,
        init_method='env://',
        rank=env.rank,
        world_size=env.world_size,
        device_id=d if d.type == 'cuda' else None,
    )
    log.info(
        'rank %d of %d (local %d) joined with %s on %s',
        env.rank,
        env.world_size,
        env.local_rank,
        backend,
        device,
    )
    try:
        yield env
    finally:
        dist.destroy_process_group()


# --- collectives (every rank calls each, in the same order) ---------------------------------


def barrier() -> None:
    """Wait for every rank (nothing without a process group)."""
    if info().world_size > 1:
        dist.barrier()


def broadcast_module(module: torch.nn.Module, src: int = 0) -> None:
    """Overwrite every parameter and buffer of `module` with rank `src`'s (in place)."""
    with torch.no_grad():
        for tensor in module.state_dict(keep_vars=True).values():
            dist.broadcast(tensor.data, src)


def average_gradients(params: Sequence[Tensor]) -> None:
    """Replace each parameter's gradient by its mean over the ranks (in place).

    One all-reduce of the flattened gradients. A parameter with no gradient on any rank
    keeps None (so Adam skips it, as in a single process); one with a gradient on some
    ranks only gets zeros from the others.
    """
    world = info().world_size
    if world == 1 or not params:
        return
    device = params[0].device
    has = torch.tensor([p.grad is not None for p in params], dtype=torch.int32, device=device)
    dist.all_reduce(has, dist.ReduceOp.MAX)
    live = [p for p, h in zip(params, has.tolist(), strict=True) if h]
    if not live:
        return
    flat = torch.cat(
        [(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in live]
    )
    dist.all_reduce(flat, dist.ReduceOp.SUM)
    flat /= world
    offset = 0
    for p in live:
        n = p.numel()
        p.grad = flat[offset : offset + n].view_as(p).clone()
        offset += n


def all_mean(values: Tensor) -> Tensor:  # same shape, equal bits on every rank
    """Mean over the ranks of `values` (a new tensor; `values` itself without a group)."""
    world = info().world_size
    if world == 1:
        return values
    out = values.detach().clone()
    dist.all_reduce(out, dist.ReduceOp.SUM)
    return out / world


def normalise(
    x: Tensor,  # [M] this rank's samples
    eps: float = 1e-8,
) -> Tensor:  # [M]
    """(x - mean) / (std + eps) with the mean and unbiased std of every rank's samples.

    Without a group: exactly `(x - x.mean()) / (x.std() + eps)`.
    """
    if x.ndim != 1:
        raise ValueError(f'normalise expects a flat [M] tensor, got {tuple(x.shape)}')
    if info().world_size == 1:
        return (x - x.mean()) / (x.std() + eps)
    moments = torch.stack(
        [x.sum(), torch.tensor(float(x.numel()), dtype=x.dtype, device=x.device)]
    )
    dist.all_reduce(moments, dist.ReduceOp.SUM)
    total, count = moments[0], moments[1]
    mean = total / count
    sq = ((x - mean) ** 2).sum()
    dist.all_reduce(sq, dist.ReduceOp.SUM)
    std = (sq / (count - 1)).sqrt()
    return (x - mean) / (std + eps)


def check_same(
    names: Sequence[str], values: Sequence[int], device: torch.device | str = 'cpu'
) -> None:
    """Raise ValueError (on every rank) unless every rank passes the same `values`."""
    if info().world_size == 1:
        return
    v = torch.tensor(list(values), dtype=torch.int64, device=device)
    lo, hi = v.clone(), v.clone()
    dist.all_reduce(lo, dist.ReduceOp.MIN)
    dist.all_reduce(hi, dist.ReduceOp.MAX)
    bad = [name for name, a, b in zip(names, lo.tolist(), hi.tolist(), strict=True) if a != b]
    if bad:
        raise ValueError(
            f'ranks disagree on {bad} (min {lo.tolist()}, max {hi.tolist()}): '
            f'every rank must run the same settings'
        )


# --- per-rank checkpoint files ---------------------------------------------------------------


def rank_path(path: Path, rank: int) -> Path:
    """Rank `rank`'s state file beside checkpoint `path`: last.pt -> last.rank<r>.pt."""
    return path.with_name(f'{path.stem}.rank{rank}{path.suffix}')
