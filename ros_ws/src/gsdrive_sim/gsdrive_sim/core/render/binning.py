"""Stage 2 of 3: bin projected Gaussians into screen tiles, each tile's list front to back.

One depth sort of every visible (camera, Gaussian) followed by a stable sort on the tile id
(a counting sort in the compiled path): each tile's list comes out in ascending depth. A tile
gets every Gaussian whose support ellipse meets the box of its pixel centres (an exact test
after the bounding box); there is no per-tile cap.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from gsdrive_sim.core.render.project import Projection


class TileBins(NamedTuple):
    """Per-tile Gaussian lists for C cameras of tiles_y x tiles_x tiles.

    Attributes:
        tile_offsets: [C * tiles_y * tiles_x + 1] int64; the list of tile t (camera-major,
            then row-major) is flat_ids[tile_offsets[t]:tile_offsets[t + 1]].
        flat_ids: [P] int64 index c * N + n of each (tile, Gaussian) pair, front to back.
        tiles_x: Tiles per image row.
        tiles_y: Tiles per image column.
    """

    tile_offsets: Tensor  # [C * TY * TX + 1]
    flat_ids: Tensor  # [P]
    tiles_x: int
    tiles_y: int


def tile_grid(width: int, height: int, tile_size: int) -> tuple[int, int]:
    """(tiles_x, tiles_y) covering an image."""
    return (width + tile_size - 1) // tile_size, (height + tile_size - 1) // tile_size


def tile_ranges(
    proj: Projection, width: int, height: int, tile_size: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Inclusive tile index ranges [x0, x1] x [y0, y1] of each support box, each [C, N].

    Culled Gaussians get an empty range (x1 < x0).
    """
    tiles_x, tiles_y = tile_grid(width, height, tile_size)
    m = proj.means2d.detach()
    r = proj.radii
    x0 = torch.floor((m[..., 0] - r[..., 0]) / tile_size).clamp(0, tiles_x - 1).long()
    x1 = torch.floor((m[..., 0] + r[..., 0]) / tile_size).clamp(-1, tiles_x - 1).long()
    y0 = torch.floor((m[..., 1] - r[..., 1]) / tile_size).clamp(0, tiles_y - 1).long()
    y1 = torch.floor((m[..., 1] + r[..., 1]) / tile_size).clamp(-1, tiles_y - 1).long()
    x1 = torch.where(proj.valid, x1, x0 - 1)
    return x0, x1, y0, y1


def ellipse_meets_tiles(
    proj: Projection, flat: Tensor, tx: Tensor, ty: Tensor, width: int, height: int, tile_size: int
) -> Tensor:  # -> [P] bool
    """Whether each splat's support ellipse meets the box of its tile's pixel centres.

    The quadratic d^2 = a dx^2 + 2 b dx dy + c dy^2 is minimised over the box: at the mean if
    inside, else on one of the four edges (clamped 1D minimisations). r^2 gets the same
    slack (x 1.002 + 1e-4) as the compiled path.

    Args:
        proj: The Projection.
        flat: [P] camera-major splat index c * N + n.
        tx, ty: [P] tile coordinates.
        width, height, tile_size: Image and tile size [px].
    """
    m = proj.means2d.detach().reshape(-1, 2)[flat]
    a, b, c = proj.conics.detach().reshape(-1, 3)[flat].unbind(-1)
    r2 = proj.support2.reshape(-1)[flat] * 1.002 + 1e-4
    x0 = (tx * tile_size).to(m.dtype) + 0.5
    y0 = (ty * tile_size).to(m.dtype) + 0.5
    x1 = torch.clamp(x0 + (tile_size - 1), max=width - 0.5)
    y1 = torch.clamp(y0 + (tile_size - 1), max=height - 0.5)
    dxlo, dxhi, dylo, dyhi = x0 - m[:, 0], x1 - m[:, 0], y0 - m[:, 1], y1 - m[:, 1]
    inside = (dxlo <= 0) & (dxhi >= 0) & (dylo <= 0) & (dyhi >= 0)

    def quad(dx: Tensor, dy: Tensor) -> Tensor:
        return a * dx * dx + 2.0 * b * dx * dy + c * dy * dy

    best = torch.minimum(
        torch.minimum(
            quad(dxlo, torch.clamp(-b * dxlo / c, dylo, dyhi)),
            quad(dxhi, torch.clamp(-b * dxhi / c, dylo, dyhi)),
        ),
        torch.minimum(
            quad(torch.clamp(-b * dylo / a, dxlo, dxhi), dylo),
            quad(torch.clamp(-b * dyhi / a, dxlo, dxhi), dyhi),
        ),
    )
    return inside | (best <= r2)


def bin_tiles(proj: Projection, width: int, height: int, tile_size: int = 16) -> TileBins:
    """Tile lists in front-to-back order.

    Args:
        proj: Output of `project` for C cameras and N Gaussians.
        width, height: Image size [px].
        tile_size: Tile edge [px].

    Returns:
        The TileBins (ties in depth keep the Gaussian index order).
    """
    C, N = proj.depths.shape
    device = proj.depths.device
    tiles_x, tiles_y = tile_grid(width, height, tile_size)
    x0, x1, y0, y1 = tile_ranges(proj, width, height, tile_size)
    nx = (x1 - x0 + 1).clamp(min=0)
    ny = (y1 - y0 + 1).clamp(min=0)
    counts = (nx * ny).reshape(-1)  # [C * N]
    # One depth sort (stable: ties keep index order), then a stable sort by tile.
    order = torch.sort(proj.depths.detach().reshape(-1), stable=True).indices  # [C * N]
    order = order[counts[order] > 0]
    cnt = counts[order]
    pair_gauss = torch.repeat_interleave(order, cnt)  # [P]
    start = torch.cumsum(cnt, 0) - cnt
    local = torch.arange(pair_gauss.shape[0], device=device) - torch.repeat_interleave(start, cnt)
    w = nx.reshape(-1)[pair_gauss]
    tx = x0.reshape(-1)[pair_gauss] + local % w.clamp(min=1)
    ty = y0.reshape(-1)[pair_gauss] + local // w.clamp(min=1)
    hit = ellipse_meets_tiles(proj, pair_gauss, tx, ty, width, height, tile_size)
    pair_gauss, tx, ty = pair_gauss[hit], tx[hit], ty[hit]
    cam = pair_gauss // N
    tile_id = (cam * tiles_y + ty) * tiles_x + tx
    tile_sorted, perm = torch.sort(tile_id, stable=True)
    flat_ids = pair_gauss[perm]
    n_tiles = C * tiles_y * tiles_x
    per_tile = torch.bincount(tile_sorted, minlength=n_tiles)
    tile_offsets = torch.zeros(n_tiles + 1, dtype=torch.long, device=device)
    tile_offsets[1:] = torch.cumsum(per_tile, 0)
    return TileBins(tile_offsets, flat_ids, tiles_x, tiles_y)
