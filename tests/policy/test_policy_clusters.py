"""k-means of expert trajectories: seeded, recovers blobs, saved and loaded as tensors."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from gsdrive_policy.core.clusters import (
    arc_trajectory,
    assign_modes,
    default_centers,
    kmeans_trajectories,
    load_clusters,
    save_clusters,
)


def _blobs(generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    means = torch.stack(
        [arc_trajectory(3.0, 0.0), arc_trajectory(10.0, 0.0), arc_trajectory(6.0, 0.1)]
    )  # [3, 6, 2]
    labels = torch.arange(3).repeat_interleave(40)
    x = means[labels] + 0.1 * torch.randn(120, 6, 2, generator=generator)
    return x, means


def test_kmeans_recovers_blobs_and_is_seeded() -> None:
    x, means = _blobs(torch.Generator().manual_seed(0))
    a = kmeans_trajectories(x, 3, torch.Generator().manual_seed(1))
    b = kmeans_trajectories(x, 3, torch.Generator().manual_seed(1))
    assert torch.equal(a.centers, b.centers) and torch.equal(a.counts, b.counts)
    assert a.centers.shape == (3, 6, 2) and int(a.counts.sum()) == 120
    match = assign_modes(means, a.centers)  # each true mean has its own centre
    assert sorted(match.tolist()) == [0, 1, 2]
    torch.testing.assert_close(a.centers[match], means, atol=0.1, rtol=0)
    assert float(a.inertia) < 0.03
    assert assign_modes(x.view(4, 30, 6, 2), a.centers).shape == (4, 30)


def test_kmeans_rejects_bad_input() -> None:
    g = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match='k <= N'):
        kmeans_trajectories(torch.zeros(2, 6, 2), 3, g)
    with pytest.raises(ValueError, match='NaN'):
        kmeans_trajectories(torch.full((4, 6, 2), float('nan')), 2, g)
    with pytest.raises(ValueError, match=r'\[N, T, 2\]'):
        kmeans_trajectories(torch.zeros(4, 12), 2, g)


def test_save_load_roundtrip_and_corrupt_file(tmp_path: Path) -> None:
    x, _ = _blobs(torch.Generator().manual_seed(2))
    clusters = kmeans_trajectories(x, 3, torch.Generator().manual_seed(3))
    path = tmp_path / 'clusters.pt'
    save_clusters(clusters, path)
    back = load_clusters(path)
    for a, b in zip(clusters, back, strict=True):
        assert torch.equal(a, b)
    bad = tmp_path / 'bad.pt'
    bad.write_bytes(b'not a tensor file')
    with pytest.raises(ValueError, match='cannot read clusters'):
        load_clusters(bad)
    torch.save({'centers': torch.zeros(3, 6, 2)}, tmp_path / 'partial.pt')
    with pytest.raises(ValueError, match='not a clusters file'):
        load_clusters(tmp_path / 'partial.pt')


def test_default_centers_are_deterministic_arcs() -> None:
    c = default_centers(16)
    assert c.shape == (16, 6, 2) and torch.equal(c, default_centers(16))
    assert (c[:, :, 0] > 0).all()  # all drive forward
    assert len({tuple(r) for r in c.flatten(1).round(decimals=3).tolist()}) == 16
