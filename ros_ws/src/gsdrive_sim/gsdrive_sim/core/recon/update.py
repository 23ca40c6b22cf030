"""Lifelong update: refine an existing scene with a new drive of the same place.

No labels are needed beyond the new drive's poses (and, to mask moving objects, its
detections when it has them). The new drive's LiDAR / depth points that the existing
Gaussians do not explain (the scene renders nothing there, or its surface lies more than
`rel_margin` behind the point: a new parked car, a new obstacle) seed new Gaussians; then
the whole set is optimised on the new drive's views, where densification adds detail and
pruning removes what the new views show is gone (its opacity falls).
"""

from __future__ import annotations

import dataclasses

import torch

from gsdrive_sim.core.gaussians import GaussianSet
from gsdrive_sim.core.recon.init import init_gaussians
from gsdrive_sim.core.recon.views import ViewSet
from gsdrive_sim.core.render import RasterConfig, rasterize


@torch.no_grad()
def unexplained_points(
    gaussians: GaussianSet,
    views: ViewSet,
    rel_margin: float = 0.1,
    min_alpha: float = 0.5,
    backend: str = 'auto',
) -> torch.Tensor:  # [P, 3] world
    """The views' depth points in front of (or missing from) what `gaussians` render.

    Args:
        gaussians: The existing scene's static Gaussians.
        views: The new drive's views (with their sparse LiDAR depth maps).
        rel_margin: A point counts as new when its depth is below (1 - rel_margin) x the
            rendered surface depth.
        min_alpha: Where the render's alpha is below this, the scene has nothing there.
        backend: Rasterizer backend.

    Returns:
        [P, 3] float32 world points (at their pixel centres' rays).
    """
    width, height = views.size
    out = []
    raster = RasterConfig()
    for f in range(views.num_frames):
        r = rasterize(gaussians, views.viewmats[f], views.Ks[f], width, height, raster, backend)
        surface = r.depth / r.alpha.clamp_min(1e-6)
        lidar = views.depth[f]
        new = (
            (lidar > 0)
            & views.masks[f]
            & ((r.alpha < min_alpha) | (lidar < (1.0 - rel_margin) * surface))
        )
        c, v, u = new.nonzero(as_tuple=True)
        if c.numel() == 0:
            continue
        z = lidar[c, v, u]
        pix = torch.stack([u + 0.5, v + 0.5, torch.ones_like(z)], 1)  # [P, 3]
        K_inv = torch.linalg.inv(views.Ks[f].double())[c]  # [P, 3, 3]
        p_cam = torch.einsum('pij,pj->pi', K_inv, pix.double()) * z[:, None].double()
        T_wc = torch.linalg.inv(views.viewmats[f].double())[c]  # [P, 4, 4]
        out.append((torch.einsum('pij,pj->pi', T_wc[:, :3, :3], p_cam) + T_wc[:, :3, 3]).float())
    return torch.cat(out) if out else torch.zeros(0, 3, device=views.depth.device)


def update_init(
    gaussians: GaussianSet,
    views: ViewSet,
    rel_margin: float = 0.1,
    voxel_m: float = 0.15,
    max_new: int = 30_000,
    backend: str = 'auto',
    generator: torch.Generator | None = None,
) -> tuple[GaussianSet, int]:
    """The existing Gaussians plus new ones at the unexplained points of `views`.

    Returns:
        (the Gaussians to optimise, how many were added).
    """
    pts = unexplained_points(gaussians, views, rel_margin, backend=backend)
    if pts.shape[0] == 0:
        return gaussians, 0
    seeded = dataclasses.replace(views, points_world=pts)
    new = init_gaussians(
        seeded, voxel_m, max_new, sh_degree=gaussians.sh_degree, generator=generator
    )
    return GaussianSet.cat([gaussians.to(new.device).detach(), new]), len(new)
