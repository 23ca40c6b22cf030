"""Initial Gaussians of a reconstruction: the episode's depth points, back-projected.

The LiDAR (or depth) points of every frame, in the world frame, are merged on a voxel grid
(one Gaussian per occupied voxel, at the voxels' mean point), coloured from the nearest
camera that sees them, sized by the distance to their three nearest neighbours (the 3DGS
rule) and started at a low opacity.
"""

from __future__ import annotations

import torch

from gsdrive_sim.core.gaussians import GaussianSet
from gsdrive_sim.core.recon.views import ViewSet
from gsdrive_sim.core.scene import rotmat_to_quat


def voxel_downsample(
    points: torch.Tensor,  # [P, 3]
    voxel_m: float,
) -> torch.Tensor:  # [V, 3]
    """The mean point of every occupied voxel of edge `voxel_m`."""
    if voxel_m <= 0:
        raise ValueError(f'voxel_m must be > 0, got {voxel_m}')
    keys = torch.floor(points.double() / voxel_m).long()
    _, inverse, counts = torch.unique(keys, dim=0, return_inverse=True, return_counts=True)
    sums = torch.zeros(counts.shape[0], 3, dtype=torch.float64, device=points.device).index_add_(
        0, inverse, points.double()
    )
    return (sums / counts[:, None]).to(points.dtype)


def knn_distance(
    points: torch.Tensor,
    k: int = 3,  # [N, 3]
    block: int = 2048,
) -> torch.Tensor:  # [N]
    """Root mean square distance of each point to its k nearest other points."""
    return _knn(points, k, block)[0]


def _knn(
    points: torch.Tensor,
    k: int,
    block: int = 2048,
) -> tuple[torch.Tensor, torch.Tensor]:  # [N] rms distance, [N, k] neighbour index
    n = points.shape[0]
    dev = points.device
    if n <= 1:
        return (
            torch.ones(n, dtype=points.dtype, device=dev),
            torch.zeros(n, 0, dtype=torch.long, device=dev),
        )
    k = min(k, n - 1)
    dist = torch.empty(n, dtype=points.dtype, device=dev)
    index = torch.empty(n, k, dtype=torch.long, device=dev)
    for i in range(0, n, block):
        d2 = torch.cdist(points[i : i + block], points).pow(2)
        near = d2.topk(k + 1, dim=1, largest=False)  # the point itself comes first
        dist[i : i + block] = near.values[:, 1:].mean(dim=1).sqrt()
        index[i : i + block] = near.indices[:, 1:]
    return dist, index


def surface_frames(
    points: torch.Tensor,
    neighbours: torch.Tensor,  # [N, 3], [N, k]
) -> torch.Tensor:  # [N, 3, 3]
    """Rotations whose third column is the local surface normal (PCA of the neighbours)."""
    nb = points[neighbours] - points[:, None]  # [N, k, 3]
    cov = nb.transpose(1, 2) @ nb  # [N, 3, 3]
    _, vecs = torch.linalg.eigh(cov.double())  # ascending: column 0 is the normal
    R = torch.stack([vecs[..., 2], vecs[..., 1], vecs[..., 0]], -1)
    det = torch.linalg.det(R)
    R[..., 2] *= det.sign()[:, None]  # a proper rotation
    return R.to(points.dtype)


def point_colours(
    points: torch.Tensor,
    views: ViewSet,  # [N, 3]
) -> tuple[torch.Tensor, torch.Tensor]:  # [N, 3] rgb, [N] bool seen
    """Colour of each point in the nearest training camera it projects into."""
    n, dev = points.shape[0], points.device
    best_z = torch.full((n,), float('inf'), device=dev)
    rgb = torch.full((n, 3), 0.5, device=dev)
    width, height = views.size
    hom = torch.cat([points, torch.ones(n, 1, device=dev)], 1)  # [N, 4]
    for f in range(views.num_frames):
        for c in range(len(views.camera_names)):
            p = hom @ views.viewmats[f, c].T  # [N, 4] camera frame
            z = p[:, 2]
            uv = p[:, :3] @ views.Ks[f, c].T
            u = torch.floor(uv[:, 0] / uv[:, 2].clamp_min(1e-6)).long()
            v = torch.floor(uv[:, 1] / uv[:, 2].clamp_min(1e-6)).long()
            ok = (z > 0.1) & (u >= 0) & (u < width) & (v >= 0) & (v < height) & (z < best_z)
            idx = ok.nonzero().squeeze(1)
            if idx.numel() == 0:
                continue
            rgb[idx] = views.images[f, c, v[idx], u[idx]]
            best_z[idx] = z[idx]
    return rgb, torch.isfinite(best_z)


def init_gaussians(
    views: ViewSet,
    voxel_m: float = 0.15,
    max_points: int = 60_000,
    initial_opacity: float = 0.1,
    sh_degree: int = 0,
    generator: torch.Generator | None = None,
    flatness: float | None = 0.1,
) -> GaussianSet:
    """Gaussians from the views' depth points (see the module docstring).

    Args:
        views: Training views with `points_world`.
        voxel_m: Voxel edge of the merge [m].
        max_points: At most this many Gaussians (a random subset of the voxels, drawn with
            `generator`).
        initial_opacity: Opacity every Gaussian starts with.
        sh_degree: SH degree of the colours (the higher bands start at 0).
        generator: Randomness of the subset.
        flatness: Start each Gaussian as a disc in the local surface plane (PCA of its 8
            nearest points), its normal axis this fraction of the others; None: spheres.

    Returns:
        float32 Gaussians in the world frame, on the views' device.
    """
    if views.points_world.shape[0] == 0:
        raise ValueError(
            'the episode has no LiDAR / depth points (topic lidar/points): they '
            'are needed to initialise the Gaussians'
        )
    pts = voxel_downsample(views.points_world.float(), voxel_m)
    if pts.shape[0] > max_points:
        keep = torch.randperm(pts.shape[0], generator=generator)[:max_points]
        pts = pts[keep.sort().values.to(pts.device)]
    rgb, seen = point_colours(pts, views)
    pts, rgb = pts[seen], rgb[seen]
    n = pts.shape[0]
    scale = knn_distance(pts).clamp(0.01, 2.0)
    scales = scale[:, None].expand(n, 3).contiguous()
    quats = torch.zeros(n, 4, device=pts.device)
    quats[:, 0] = 1.0
    if flatness is not None and n > 3:
        _, nbrs = _knn(pts, 8)
        quats = rotmat_to_quat(surface_frames(pts, nbrs))
        scales = scales * torch.tensor([1.0, 1.0, float(flatness)], device=pts.device)
    return GaussianSet.from_rgb(
        pts,
        scales,
        quats,
        torch.full((n,), float(initial_opacity), device=pts.device),
        rgb,
        sh_degree,
    )
