"""The PPO trainer's checkpoints: what a run saves, how it resumes, and each rank's own state.

A PPO checkpoint is a policy checkpoint (`gsdrive_policy.core.checkpoint`: the policy node
and `load_checkpoint` read it as any other) that also holds the optimiser and, in
`metadata['rl']`, the trainer's state (`trainer_state`): the update index, the KL
controller, the three torch Generators, the back end's state, the probe potential, the
optional parts (the cyclic IL phases, the value statistics) and the frozen reference's
weights. Everything random is in it, so `--resume` continues bit-for-bit.

Data-parallel (training.rl.distributed): rank 0 writes the checkpoint, a complete
single-process one with rank 0's generators and back end; rank r > 0 writes what only it
has (`rank_state`: its generators, back end and potential) to
`distributed.rank_path(path, r)` beside it. A resume on the same world size reads the
checkpoint on every rank, then ranks > 0 their own file (`restore`), so the out dir must be
visible to every rank.

The settings (`ppo.Args`, nested frozen dataclasses) travel in the metadata as plain data
(`args_to_dict` / `args_from_dict`).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from gsdrive_msgs_py.core import CameraRig
from gsdrive_policy.core.checkpoint import LoadedCheckpoint, load_checkpoint, save_checkpoint
from training.rl import distributed

if TYPE_CHECKING:  # for annotations only: ppo imports this module
    from training.rl.ppo import PPOTrainer

CHECKPOINT_KIND = 'gsdrive-ppo/1'
RANK_STATE_KIND = 'gsdrive-ppo-rank/1'
# The optional trainer parts a checkpoint resumes only with (`load_optional`).
CYCLE_SETTING = 'the cyclic IL phases (cycle.episodes)'
VALUE_NORM_SETTING = 'value normalisation (rl.value_norm)'


def trainer_state(trainer: PPOTrainer) -> dict[str, Any]:
    """Everything of `trainer` but the policy's weights and the optimiser (those are the
    checkpoint's own)."""
    return {
        'kind': CHECKPOINT_KIND,
        'update': trainer.update_index,
        'kl': trainer.kl.state_dict(),
        'generators': {k: g.get_state() for k, g in trainer.generators.items()},
        'backend': trainer.backend.state_dict(),
        'potential': trainer.potential,
        'cycle': None if trainer.il_phase is None else trainer.il_phase.state_dict(),
        'value_norm': (None if trainer.value_norm is None else trainer.value_norm.state_dict()),
        'reference': {
            k: v.detach().cpu().clone() for k, v in trainer.reference.state_dict().items()
        },
    }


def load_trainer_state(trainer: PPOTrainer, state: dict[str, Any]) -> None:
    """Restore `trainer_state`'s output into `trainer` (the policy and optimiser are loaded
    apart)."""
    if state.get('kind') != CHECKPOINT_KIND:
        raise ValueError(f'not a {CHECKPOINT_KIND} trainer state: {state.get("kind")!r}')
    trainer.update_index = int(state['update'])
    trainer.kl.load_state_dict(state['kl'])
    for k, g in trainer.generators.items():
        g.set_state(state['generators'][k])
    trainer.backend.load_state_dict(state['backend'])
    trainer.reference.load_state_dict(state['reference'])
    trainer.obs = trainer.backend.observations()
    trainer.potential = state.get('potential')
    load_optional(CYCLE_SETTING, trainer.il_phase, state.get('cycle'))
    load_optional(VALUE_NORM_SETTING, trainer.value_norm, state.get('value_norm'))


def load_optional(what: str, part: Any, saved: dict[str, Any] | None) -> None:
    """Load an optional part's state (the cyclic IL phases, the value statistics): the
    checkpoint and the run must both have it or both not.

    Raises:
        ValueError: One has the part and the other not (`what` names it).
    """
    if (saved is None) != (part is None):
        trained, run = ('without', 'with') if saved is None else ('with', 'without')
        raise ValueError(
            f'the checkpoint was trained {trained} {what} and this run is '
            f'set {run}: resume with the setting it was trained with'
        )
    if part is not None:
        part.load_state_dict(saved)


def rank_state(trainer: PPOTrainer) -> dict[str, Any]:
    """What only this rank has: its generators and back end (the rest is rank 0's)."""
    return {
        'kind': RANK_STATE_KIND,
        'update': trainer.update_index,
        'rank': trainer.dist.rank,
        'world_size': trainer.dist.world_size,
        'generators': {k: g.get_state() for k, g in trainer.generators.items()},
        'backend': trainer.backend.state_dict(),
        'potential': trainer.potential,
        'cycle': None if trainer.il_phase is None else trainer.il_phase.state_dict(),
    }


def load_rank_state(trainer: PPOTrainer, state: dict[str, Any]) -> None:
    """Restore `rank_state`'s output, after `load_trainer_state` of rank 0's state."""
    if state.get('kind') != RANK_STATE_KIND:
        raise ValueError(f'not a {RANK_STATE_KIND} rank state: {state.get("kind")!r}')
    mine = (trainer.update_index, trainer.dist.rank, trainer.dist.world_size)
    saved = (int(state['update']), int(state['rank']), int(state['world_size']))
    if saved != mine:
        raise ValueError(
            f'rank state is of (update, rank, world size) {saved}, this trainer is at {mine}'
        )
    for k, g in trainer.generators.items():
        g.set_state(state['generators'][k])
    trainer.backend.load_state_dict(state['backend'])
    trainer.obs = trainer.backend.observations()
    trainer.potential = state.get('potential')
    load_optional(CYCLE_SETTING, trainer.il_phase, state.get('cycle'))


def save(
    trainer: PPOTrainer, path: Path, rig: CameraRig | None, metadata: dict | None = None
) -> None:
    """Write `trainer`'s checkpoint to `path`: the policy checkpoint with the optimiser and,
    in `metadata['rl']`, `trainer_state`.

    Data-parallel: rank 0 writes it, rank r > 0 its `rank_state` to
    `distributed.rank_path(path, r)`; every rank returns once all are written.
    """
    if trainer.dist.rank > 0:
        own = distributed.rank_path(path, trainer.dist.rank)
        tmp = own.with_name(own.name + '.tmp')
        torch.save(rank_state(trainer), tmp)
        tmp.replace(own)  # as save_checkpoint: never a half-written file
    else:
        meta = dict(metadata or {})
        meta['rl'] = trainer_state(trainer)
        save_checkpoint(
            path, trainer.policy, trainer.update_index, rig, trainer.optimizer.state_dict(), meta
        )
    distributed.barrier()


def read_checkpoint(path: Path, device: torch.device | str) -> LoadedCheckpoint:
    """`save`'s checkpoint at `path`, loaded onto `device`.

    Raises:
        ValueError: `path` is a policy checkpoint without a trainer or optimiser state.
    """
    ck = load_checkpoint(path, device)
    if ck.metadata.get('rl') is None or ck.optimizer is None:
        raise ValueError(f'{path}: not a PPO checkpoint (no trainer or optimiser state)')
    return ck


def restore(trainer: PPOTrainer, ck: LoadedCheckpoint, path: Path) -> None:
    """Resume `trainer` (built from `ck`'s policy) from `read_checkpoint(path)`'s `ck`: the
    optimiser, the trainer state and, on rank r > 0, that rank's own file beside `path`.

    Raises:
        ValueError: A rank r > 0 finds no state file of its own (another world size).
    """
    trainer.optimizer.load_state_dict(ck.optimizer)
    load_trainer_state(trainer, ck.metadata['rl'])
    if trainer.dist.rank > 0:  # data-parallel: this rank's generators and back end
        own = distributed.rank_path(path, trainer.dist.rank)
        if not own.exists():
            raise ValueError(
                f'{own}: no state of rank {trainer.dist.rank} beside {path} '
                f'(resume on the world size that wrote it)'
            )
        load_rank_state(trainer, torch.load(own, map_location='cpu', weights_only=True))


def args_to_dict(args: Any) -> Any:
    """Settings (nested dataclasses) as plain data a checkpoint holds (paths as str)."""
    if dataclasses.is_dataclass(args):
        return {f.name: args_to_dict(getattr(args, f.name)) for f in dataclasses.fields(args)}
    if isinstance(args, Path):
        return str(args)
    if isinstance(args, tuple | list):
        return [args_to_dict(v) for v in args]
    return args


def args_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """`args_to_dict`'s inverse: the dataclass `cls` (e.g. `Args`) rebuilt from its data."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f'{cls.__name__} has no fields {sorted(unknown)}')
    return cls(**{k: _from_plain(hints[k], v) for k, v in data.items()})


def _from_plain(hint: Any, value: Any) -> Any:
    if value is None:
        return None
    options = (
        typing.get_args(hint)
        if typing.get_origin(hint) in (typing.Union, types.UnionType)
        else (hint,)
    )
    for option in options:
        if dataclasses.is_dataclass(option) and isinstance(value, dict):
            return args_from_dict(option, value)
        if option is Path:
            return Path(value)
        if typing.get_origin(option) is tuple and isinstance(value, list):
            return tuple(value)
    return value
