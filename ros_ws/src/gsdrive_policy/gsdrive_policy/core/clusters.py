"""k-means of expert trajectories: the flow's sources p0 and the mode labels.

Clusters are computed from the training split (seeded k-means++ then Lloyd iterations,
all on a torch.Generator), saved with the model as plain tensors and loaded with
`weights_only=True`. Before any data exists, `default_centers` gives a deterministic fan
of constant-speed, constant-curvature trajectories so the network can run.
"""

from __future__ import annotations

import math
import pickle
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor

from gsdrive_msgs_py.core import TRAJECTORY_SPEC, TrajectorySpec


class TrajectoryClusters(NamedTuple):
    """k-means result.

    Attributes:
        centers: [K, T, 2] cluster centres (ego frame) [m].
        counts: [K] training trajectories per cluster.
        inertia: [] mean squared distance of each trajectory to its centre [m^2]
            (squared distances averaged over the T points, as in the OT cost).
    """

    centers: Tensor
    counts: Tensor
    inertia: Tensor


def _sq_dist(x: Tensor, centers: Tensor) -> Tensor:  # [N, T, 2], [K, T, 2] -> [N, K]
    return (x.unsqueeze(1) - centers.unsqueeze(0)).square().sum(-1).mean(-1)


def assign_modes(trajectories: Tensor, centers: Tensor) -> Tensor:
    """Index of the nearest centre (mean squared point distance) of each trajectory.

    Args:
        trajectories: [..., T, 2] trajectories [m].
        centers: [K, T, 2] centres [m].

    Returns:
        [...] long mode labels.
    """
    if trajectories.shape[-2:] != centers.shape[-2:] or centers.ndim != 3:
        raise ValueError(
            f'trajectories [..., T, 2] {list(trajectories.shape)} do not match '
            f'centres [K, T, 2] {list(centers.shape)}'
        )
    lead = trajectories.shape[:-2]
    flat = trajectories.reshape(-1, *centers.shape[1:]).to(centers.dtype)
    return _sq_dist(flat, centers).argmin(dim=1).reshape(lead)


def kmeans_trajectories(
    trajectories: Tensor, k: int, generator: torch.Generator, iters: int = 50
) -> TrajectoryClusters:
    """Seeded k-means (k-means++ init, Lloyd updates) of trajectories.

    An empty cluster is re-seeded at the trajectory farthest from its centre.

    Args:
        trajectories: [N, T, 2] expert trajectories (N >= k) [m].
        k: Number of clusters.
        generator: CPU torch.Generator for the k-means++ draws.
        iters: Lloyd iterations.

    Returns:
        TrajectoryClusters(centers [k, T, 2], counts [k], inertia []).
    """
    if trajectories.ndim != 3 or trajectories.shape[-1] != 2:
        raise ValueError(f'trajectories must be [N, T, 2], got {list(trajectories.shape)}')
    n = trajectories.shape[0]
    if k < 1 or n < k:
        raise ValueError(f'k-means needs 1 <= k <= N, got k={k}, N={n}')
    if not torch.isfinite(trajectories).all():
        raise ValueError('trajectories contain NaN/inf')
    x = trajectories.detach().to('cpu', torch.float64)
    first = int(torch.randint(n, (1,), generator=generator))
    centers = [x[first]]
    d2 = _sq_dist(x, x[first : first + 1]).squeeze(1)
    for _ in range(1, k):
        if float(d2.sum()) <= 0.0:
            idx = int(torch.randint(n, (1,), generator=generator))
        else:
            idx = int(torch.multinomial(d2 / d2.sum(), 1, generator=generator))
        centers.append(x[idx])
        d2 = torch.minimum(d2, _sq_dist(x, x[idx : idx + 1]).squeeze(1))
    c = torch.stack(centers)
    for _ in range(iters):
        dist = _sq_dist(x, c)
        labels = dist.argmin(dim=1)
        counts = torch.bincount(labels, minlength=k)
        sums = torch.zeros_like(c).index_add_(0, labels, x)
        new_c = sums / counts.clamp(min=1).view(-1, 1, 1).to(x.dtype)
        empty = (counts == 0).nonzero().flatten()
        if len(empty):
            far = dist.gather(1, labels[:, None]).squeeze(1).argsort(descending=True)
            new_c[empty] = x[far[: len(empty)]]
        if torch.equal(new_c, c):
            break
        c = new_c
    dist = _sq_dist(x, c)
    labels = dist.argmin(dim=1)
    counts = torch.bincount(labels, minlength=k)
    inertia = dist.gather(1, labels[:, None]).mean()
    dtype = trajectories.dtype if trajectories.is_floating_point() else torch.float32
    return TrajectoryClusters(c.to(dtype), counts, inertia.to(dtype))


def save_clusters(clusters: TrajectoryClusters, path: str | Path) -> None:
    """Write the clusters as a dict of tensors (read back with `load_clusters`)."""
    torch.save(
        {
            'centers': clusters.centers.cpu(),
            'counts': clusters.counts.cpu(),
            'inertia': clusters.inertia.cpu(),
        },
        Path(path),
    )


def load_clusters(path: str | Path) -> TrajectoryClusters:
    """Read clusters written by `save_clusters` (weights_only=True).

    Args:
        path: File path.

    Returns:
        TrajectoryClusters.
    """
    try:
        data = torch.load(Path(path), map_location='cpu', weights_only=True)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as exc:
        raise ValueError(f'cannot read clusters from {path}: {exc}') from exc
    if not isinstance(data, dict) or set(data) != {'centers', 'counts', 'inertia'}:
        raise ValueError(f'{path} is not a clusters file (keys centers, counts, inertia)')
    centers = data['centers']
    if centers.ndim != 3 or centers.shape[-1] != 2 or data['counts'].shape != centers.shape[:1]:
        raise ValueError(f'{path}: malformed centres {list(centers.shape)}')
    return TrajectoryClusters(centers, data['counts'], data['inertia'])


def arc_trajectory(
    speed_mps: float, curvature_1pm: float, spec: TrajectorySpec = TRAJECTORY_SPEC
) -> Tensor:
    """Constant-speed, constant-curvature trajectory from the ego origin: [T, 2] [m]."""
    s = speed_mps * torch.tensor(spec.times_s(), dtype=torch.float64)
    if abs(curvature_1pm) < 1e-9:
        return torch.stack([s, torch.zeros_like(s)], -1).float()
    th = curvature_1pm * s
    return torch.stack([th.sin() / curvature_1pm, (1 - th.cos()) / curvature_1pm], -1).float()


def default_centers(num_modes: int, spec: TrajectorySpec = TRAJECTORY_SPEC) -> Tensor:
    """A deterministic fan of arcs (0.5-15 m/s, |yaw rate| <= 0.5 rad/s), k-means'ed to M.

    Args:
        num_modes: M.
        spec: Trajectory spec.

    Returns:
        [M, T, 2] centres [m].
    """
    speeds = torch.linspace(0.5, 15.0, 8).tolist()
    yaw_rates = [math.copysign(c * c, c) * 0.5 for c in torch.linspace(-1, 1, 9).tolist()]
    fan = torch.stack([arc_trajectory(v, w / v, spec) for v in speeds for w in yaw_rates])
    if num_modes > fan.shape[0]:
        raise ValueError(f'default_centers supports up to {fan.shape[0]} modes, got {num_modes}')
    return kmeans_trajectories(fan, num_modes, torch.Generator().manual_seed(0)).centers
