"""The simulator state: a frozen batch of tensors, and its counter-based RNG.

`SimState` holds everything that changes during an episode (ego, agents, progress, flags,
RNG) with a leading batch dim B; what does not change (map, logs, route) lives in the
`Simulator`. Stepping returns a new state, so a snapshot is keeping the object and K-way
probing is `state.repeat_interleave(K)`.

Randomness is counter-based (splitmix64 of key and counter, in int64 tensor arithmetic):
a draw is a pure function of (rng_key, rng_counter, index), and every step advances the
counter by one whether it draws or not. Restoring a state therefore replays exactly, and
the K copies of a probe share their random numbers with the real step.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

# Sim time of step 0 [ns]; each step adds TRAJECTORY_SPEC.dt_s.
SIM_EPOCH_NS = 1_000_000_000

_MASK64 = (1 << 64) - 1


def _i64(v: int) -> int:
    """An unsigned 64-bit constant as the signed int64 with the same bits."""
    v &= _MASK64
    return v - (1 << 64) if v >= 1 << 63 else v


_GOLDEN = _i64(0x9E3779B97F4A7C15)
_MIX1 = _i64(0xBF58476D1CE4E5B9)
_MIX2 = _i64(0x94D049BB133111EB)
_STREAM = _i64(0xD1B54A32D192ED03)


def _shr(x: Tensor, k: int) -> Tensor:
    """Logical right shift of int64 bits (torch's >> is arithmetic)."""
    return (x >> k) & ((1 << (64 - k)) - 1)


def splitmix64(x: Tensor) -> Tensor:
    """The splitmix64 finaliser on int64 tensors (wrapping arithmetic), any shape."""
    z = x + _GOLDEN
    z = (z ^ _shr(z, 30)) * _MIX1
    z = (z ^ _shr(z, 27)) * _MIX2
    return z ^ _shr(z, 31)


def rng_key_from_seed(
    seeds: Sequence[int] | Tensor, device: torch.device | str = 'cpu'
) -> Tensor:  # [B] int64
    """RNG keys of a batch of seeds (distinct seeds give unrelated streams)."""
    s = torch.as_tensor(seeds, dtype=torch.int64, device=device).reshape(-1)
    return splitmix64(splitmix64(s) ^ _STREAM)


def rng_uniform(
    key: Tensor,  # [B] int64
    counter: Tensor,  # [B] int64
    n: int,
    stream: int = 0,
) -> Tensor:  # [B, n] float64 in [0, 1)
    """n uniform draws per batch element from (key, counter, stream)."""
    idx = torch.arange(n, dtype=torch.int64, device=key.device)
    x = splitmix64(key[:, None] ^ splitmix64(counter[:, None] * _STREAM + stream))
    bits = splitmix64(x + idx[None] * _GOLDEN)
    return _shr(bits, 11).to(torch.float64) * (1.0 / (1 << 53))


def rng_normal(key: Tensor, counter: Tensor, n: int, stream: int = 0) -> Tensor:  # [B, n]
    """n standard normal draws per batch element (Box-Muller on `rng_uniform`)."""
    u = rng_uniform(key, counter, 2 * n, stream)
    u1 = 1.0 - u[:, :n]  # (0, 1]
    return torch.sqrt(-2.0 * torch.log(u1)) * torch.cos(2.0 * math.pi * u[:, n:])


@dataclass(frozen=True, eq=False)
class SimState:
    """Everything that changes in an episode, batched (B elements, A agents).

    World frame: the map frame, metres, radians. The ego is referenced at its rear-axle
    midpoint (the ego frame's origin); agents at the centre of their box footprint.

    Attributes:
        step: [B] int64 step index (0 after reset); time = SIM_EPOCH_NS + step * dt.
        ego_xy_m: [B, 2] rear-axle position.
        ego_yaw_rad: [B] heading.
        ego_speed_mps: [B] signed longitudinal speed.
        ego_steer_rad: [B] front-wheel steering angle.
        ego_yaw_rate_rps: [B] yaw rate at the end of the last step.
        ego_accel_mps2: [B, 2] (longitudinal, lateral) mean acceleration of the last step.
        route_s_m: [B] arc length of the ego's projection on the route.
        agent_pose: [B, A, 3] (x, y, yaw) of every agent box.
        agent_speed_mps: [B, A] agent speeds.
        agent_s_m: [B, A] arc length of every agent along its path.
        agent_valid: [B, A] bool, False once an agent has left the scene.
        terminated: [B] bool, the episode ended by collision, off-road or route complete.
        truncated: [B] bool, the episode hit the time limit.
        rng_key: [B] int64 counter-based RNG key.
        rng_counter: [B] int64 RNG counter (advanced once per step).
    """

    step: Tensor
    ego_xy_m: Tensor
    ego_yaw_rad: Tensor
    ego_speed_mps: Tensor
    ego_steer_rad: Tensor
    ego_yaw_rate_rps: Tensor
    ego_accel_mps2: Tensor
    route_s_m: Tensor
    agent_pose: Tensor
    agent_speed_mps: Tensor
    agent_s_m: Tensor
    agent_valid: Tensor
    terminated: Tensor
    truncated: Tensor
    rng_key: Tensor
    rng_counter: Tensor

    def __post_init__(self) -> None:
        b = self.step.shape[0] if self.step.ndim == 1 else -1
        for name in _FIELD_NAMES:
            t = getattr(self, name)
            if not isinstance(t, Tensor) or t.ndim < 1 or t.shape[0] != b:
                shape = list(t.shape) if isinstance(t, Tensor) else type(t).__name__
                raise ValueError(
                    f'SimState.{name} must be a tensor with batch dim {b}, got {shape}'
                )

    @property
    def batch_size(self) -> int:
        return int(self.step.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.agent_pose.shape[1])

    @property
    def device(self) -> torch.device:
        return self.step.device

    @property
    def done(self) -> Tensor:  # [B] bool
        return self.terminated | self.truncated

    def tensors(self) -> dict[str, Tensor]:
        return {name: getattr(self, name) for name in _FIELD_NAMES}

    def map(self, fn: Callable[[Tensor], Tensor]) -> SimState:
        """A new state with `fn` applied to every tensor."""
        return SimState(**{k: fn(v) for k, v in self.tensors().items()})

    def replace(self, **changes: Tensor) -> SimState:
        return dataclasses.replace(self, **changes)

    def repeat_interleave(self, k: int) -> SimState:
        """[B] -> [B * K]: element b becomes rows b * K .. b * K + K - 1."""
        if k < 1:
            raise ValueError(f'repeat count must be >= 1, got {k}')
        return self.map(lambda t: t.repeat_interleave(k, dim=0))

    def select(self, index: int | Sequence[int] | Tensor) -> SimState:
        """The sub-batch at `index` (an int keeps a batch dim of 1)."""
        idx = torch.as_tensor(
            [index] if isinstance(index, int) else index, dtype=torch.long, device=self.device
        )
        if idx.numel() and (idx.min() < 0 or idx.max() >= self.batch_size):
            raise ValueError(f'state index {idx.tolist()} outside batch of {self.batch_size}')
        return self.map(lambda t: t.index_select(0, idx))

    def to(self, device: torch.device | str) -> SimState:
        return self.map(lambda t: t.to(device))

    def equal(self, other: SimState) -> bool:
        """Bit-identical tensors (shape, dtype and values)."""
        a, b = self.tensors(), other.tensors()
        return all(
            a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and bool(torch.equal(a[k], b[k]))
            for k in a
        )

    def split(self) -> tuple[SimState, ...]:
        """[B] -> B states of batch 1, views of this one's tensors (no copies)."""
        rows = [t.split(1) for t in self.tensors().values()]
        return tuple(SimState(*parts) for parts in zip(*rows, strict=True))

    @staticmethod
    def cat(states: Sequence[SimState]) -> SimState:
        if not states:
            raise ValueError('SimState.cat needs at least one state')
        parts = [s.tensors() for s in states]
        return SimState(**{k: torch.cat([p[k] for p in parts]) for k in _FIELD_NAMES})


# The field names in order, once (dataclasses.fields per call was a hot spot of RL collection).
_FIELD_NAMES = tuple(f.name for f in dataclasses.fields(SimState))
