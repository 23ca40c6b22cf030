"""Policy checkpoints: weights + config + clusters + anchor grid, loaded with weights_only.

A checkpoint is one `torch.save` of plain data (no pickled classes), so
`torch.load(..., weights_only=True)` reads it:

    {'format': 'gsdrive-policy/1', 'config': <PolicyConfig as nested dicts>,
     'state_dict': ..., 'clusters': [M, T, 2] (also inside state_dict as `centers`),
     'anchor_grid': {...}, 'anchor_grid_hash': '...', 'rig': <CameraRig dict> | None,
     'step': int, 'optimizer': <state_dict> | None, 'metadata': {...}}

Weights may be stored as float16 (`save_checkpoint(..., weights_dtype=torch.float16)`, what
the shipped default policy does to halve its size); loading always builds a float32 network.

Loading checks everything a consumer relies on and raises a ValueError that names the file:
unreadable or truncated file, not a GSDrive checkpoint, a config that does not build, weights
that do not fit the config, and (AnchorGridMismatch) an anchor grid other than the
receiver's.
"""

from __future__ import annotations

import dataclasses
import pickle
import typing
from pathlib import Path
from typing import Any, NamedTuple

import torch

from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, AnchorGrid, CameraRig, check_grid_hash
from gsdrive_policy.core.config import PolicyConfig
from gsdrive_policy.core.policy import GSDrivePolicy

FORMAT = 'gsdrive-policy/1'


def config_to_dict(config: Any) -> dict:
    """A (nested) config dataclass as plain data."""
    return dataclasses.asdict(config)


def config_from_dict(cls: type, data: dict) -> Any:
    """Rebuild a (nested, frozen) config dataclass from `config_to_dict` output."""
    if not isinstance(data, dict):
        raise ValueError(f'{cls.__name__} must be a mapping, got {type(data).__name__}')
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        kwargs[f.name] = _value(hints[f.name], data[f.name])
    unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f'{cls.__name__} has no fields {sorted(unknown)}')
    return cls(**kwargs)


def _value(hint: Any, value: Any) -> Any:
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        return config_from_dict(hint, value)
    if typing.get_origin(hint) is tuple and isinstance(value, list | tuple):
        return tuple(value)
    return value


class LoadedCheckpoint(NamedTuple):
    """What `load_checkpoint` returns.

    Attributes:
        policy: The network, in eval mode, on the requested device.
        config: Its config.
        rig: The camera rig it was trained with (None for the image-free config).
        step: Training step of the checkpoint.
        optimizer: Optimizer state to resume from, or None.
        metadata: Free-form training metadata (args, metrics).
    """

    policy: GSDrivePolicy
    config: PolicyConfig
    rig: CameraRig | None
    step: int
    optimizer: dict | None
    metadata: dict


def save_checkpoint(
    path: str | Path,
    policy: GSDrivePolicy,
    step: int,
    rig: CameraRig | None = None,
    optimizer: dict | None = None,
    metadata: dict | None = None,
    weights_dtype: torch.dtype | None = None,
) -> None:
    """Write a checkpoint atomically (a crash mid-write leaves the old file intact).

    Args:
        weights_dtype: Store the learned parameters in this dtype (e.g. torch.float16);
            buffers (cluster centres, norm statistics) stay as they are. None: all as is.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    grid = policy.cfg.grid
    learned = {name for name, _ in policy.named_parameters()}

    def stored(name: str, v: torch.Tensor) -> torch.Tensor:
        v = v.detach().cpu()
        cast = weights_dtype is not None and name in learned and v.is_floating_point()
        return v.to(weights_dtype) if cast else v

    payload = {
        'format': FORMAT,
        'config': config_to_dict(policy.cfg),
        'state_dict': {k: stored(k, v) for k, v in policy.state_dict().items()},
        'clusters': policy.centers.detach().cpu().clone(),
        'anchor_grid': grid.to_dict(),
        'anchor_grid_hash': grid.hash,
        'rig': rig.to_dict() if rig is not None else None,
        'step': int(step),
        'optimizer': optimizer,
        'metadata': dict(metadata or {}),
    }
    tmp = path.with_name(path.name + '.tmp')
    torch.save(payload, tmp)
    tmp.replace(path)


def load_checkpoint(
    path: str | Path,
    device: torch.device | str = 'cpu',
    expected_grid: AnchorGrid = DEFAULT_ANCHOR_GRID,
) -> LoadedCheckpoint:
    """Read and check a checkpoint; see the module docstring for what is checked."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'no checkpoint file {path}')
    try:
        data = torch.load(path, map_location='cpu', weights_only=True)
    except (
        RuntimeError,
        EOFError,
        OSError,
        ValueError,
        KeyError,
        pickle.UnpicklingError,
    ) as exc:  # what torch.load raises on non-checkpoints
        raise ValueError(
            f'{path}: not a readable checkpoint (truncated or corrupt?): {exc}'
        ) from exc
    if not isinstance(data, dict) or data.get('format') != FORMAT:
        fmt = data.get('format') if isinstance(data, dict) else type(data).__name__
        raise ValueError(
            f'{path}: not a GSDrive policy checkpoint (format {fmt!r}, expected {FORMAT!r})'
        )
    missing = {'config', 'state_dict', 'anchor_grid_hash', 'step'} - set(data)
    if missing:
        raise ValueError(f'{path}: checkpoint misses {sorted(missing)}')
    check_grid_hash(data['anchor_grid_hash'], expected_grid, f'checkpoint {path}')
    try:
        config = config_from_dict(PolicyConfig, data['config'])
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{path}: checkpoint config does not build: {exc}') from exc
    if config.grid.hash != data['anchor_grid_hash']:
        raise ValueError(
            f'{path}: config grid {config.grid.hash} disagrees with the '
            f'recorded hash {data["anchor_grid_hash"]}'
        )
    policy = GSDrivePolicy(config)
    try:  # float16-stored weights are copied into the float32 parameters
        policy.load_state_dict(data['state_dict'], strict=True)
    except RuntimeError as exc:
        raise ValueError(
            f'{path}: weights do not fit config {config.name!r}: {str(exc).splitlines()[0]}'
        ) from exc
    rig = CameraRig.from_dict(data['rig']) if data.get('rig') else None
    return LoadedCheckpoint(
        policy.to(device).eval(),
        config,
        rig,
        int(data['step']),
        data.get('optimizer'),
        dict(data.get('metadata') or {}),
    )
