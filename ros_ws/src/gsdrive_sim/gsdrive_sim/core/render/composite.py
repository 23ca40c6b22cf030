"""Stage 3 of 3 (vectorised torch): front-to-back alpha compositing of the tile lists.

Tiles are processed in chunks of similar list length; inside a chunk every (pixel, list
entry) alpha is evaluated at once, the transmittance is a cumulative product and the
per-pixel stop is the first entry whose transmittance would drop below transmittance_min
(equivalent to the sequential 3DGS loop since the product never increases). Differentiable
by autograd; chunks are checkpointed so the backward stores no [pixels, list] tensors.
"""

from __future__ import annotations

import torch
import torch.utils.checkpoint
from torch import Tensor

from gsdrive_sim.core.render.binning import TileBins
from gsdrive_sim.core.render.config import RasterConfig, RenderOutput
from gsdrive_sim.core.render.project import Projection

_CHUNK_ELEMENTS = 1 << 22  # pixels x list entries evaluated at once


def pack_features(proj: Projection) -> Tensor:  # -> [C * N, 10]
    """(mx, my, a, b, c, opacity, r, g, b, z) per camera-major Gaussian."""
    feats = torch.cat(
        [
            proj.means2d,
            proj.conics,
            proj.opacities[..., None],
            proj.colors,
            proj.depths[..., None],
        ],
        dim=-1,
    )
    return feats.reshape(-1, 10)


def composite_chunk(
    feats: Tensor,
    ids: Tensor,
    pix: Tensor,
    alpha_max: float,
    alpha_min: float,
    power_min: float,
    t_min: float,
) -> Tensor:
    """Composite one chunk of tiles.

    Args:
        feats: [G, 10] packed features (see pack_features).
        ids: [nt, K] rows into feats, front to back; -1 pads.
        pix: [nt, P, 2] pixel centres of each tile [px].
        alpha_max, alpha_min, power_min, t_min: The cutoffs (power_min = -sigma^2 / 2).

    Returns:
        [nt, P, 5] (r, g, b, depth, T_final) per pixel.
    """
    g = feats[ids.clamp(min=0)]  # [nt, K, 10]
    dx = pix[:, :, None, 0] - g[:, None, :, 0]  # [nt, P, K]
    dy = pix[:, :, None, 1] - g[:, None, :, 1]
    a, b, c = g[:, None, :, 2], g[:, None, :, 3], g[:, None, :, 4]
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
    alpha = torch.clamp(g[:, None, :, 5] * torch.exp(power), max=alpha_max)
    keep = (power <= 0.0) & (power >= power_min) & (alpha >= alpha_min) & (ids >= 0)[:, None, :]
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    one_minus = 1.0 - alpha
    t_after = torch.cumprod(one_minus, dim=-1)
    included = t_after >= t_min
    t_before = torch.cat([torch.ones_like(t_after[..., :1]), t_after[..., :-1]], dim=-1)
    w = torch.where(included, alpha * t_before, torch.zeros_like(alpha))  # [nt, P, K]
    rgb = torch.einsum('tpk,tkj->tpj', w, g[..., 6:9])
    depth = torch.einsum('tpk,tk->tp', w, g[..., 9])
    t_final = torch.where(included, one_minus, torch.ones_like(one_minus)).prod(-1)
    return torch.cat([rgb, depth[..., None], t_final[..., None]], dim=-1)


def composite(
    proj: Projection, bins: TileBins, width: int, height: int, config: RasterConfig
) -> RenderOutput:
    """Composite every tile (vectorised torch).

    Args:
        proj: Projection of C cameras.
        bins: Their tile lists (bin_tiles).
        width, height: Image size [px].
        config: Cutoffs and background.

    Returns:
        The RenderOutput.
    """
    C = proj.depths.shape[0]
    device, dtype = proj.means2d.device, proj.means2d.dtype
    ts = config.tile_size
    tx, ty = bins.tiles_x, bins.tiles_y
    n_tiles = C * ty * tx
    feats = pack_features(proj)
    counts = bins.tile_offsets[1:] - bins.tile_offsets[:-1]  # [n_tiles]
    ly, lx = torch.meshgrid(
        torch.arange(ts, device=device), torch.arange(ts, device=device), indexing='ij'
    )
    local = torch.stack([lx.reshape(-1), ly.reshape(-1)], -1).to(dtype) + 0.5  # [P, 2]
    busy = torch.nonzero(counts > 0).reshape(-1)
    busy = busy[torch.argsort(counts[busy], descending=True)]
    counts_busy = counts[busy].tolist()
    power_min = -0.5 * config.sigma_cutoff**2
    out_tiles = torch.zeros(n_tiles, ts * ts, 5, device=device, dtype=dtype)
    out_tiles[:, :, 4] = 1.0
    results, done_ids = [], []
    i = 0
    while i < len(counts_busy):
        k = counts_busy[i]
        nt = max(1, min(len(counts_busy) - i, _CHUNK_ELEMENTS // (ts * ts * k)))
        tiles = busy[i : i + nt]
        starts = bins.tile_offsets[tiles]
        arange_k = torch.arange(k, device=device)
        rows = starts[:, None] + arange_k[None]
        ids = torch.where(
            arange_k[None] < counts[tiles][:, None],
            bins.flat_ids[rows.clamp(max=bins.flat_ids.shape[0] - 1)],
            torch.full_like(rows, -1),
        )
        tyx = tiles % (ty * tx)
        origin = torch.stack([tyx % tx, tyx // tx], -1).to(dtype) * ts  # [nt, 2]
        pix = origin[:, None, :] + local[None]
        args = (
            feats,
            ids,
            pix,
            config.alpha_max,
            config.alpha_min,
            power_min,
            config.transmittance_min,
        )
        if torch.is_grad_enabled() and feats.requires_grad:
            res = torch.utils.checkpoint.checkpoint(composite_chunk, *args, use_reentrant=False)
        else:
            res = composite_chunk(*args)
        results.append(res)
        done_ids.append(tiles)
        i += nt
    if results:
        out_tiles = out_tiles.index_copy(0, torch.cat(done_ids), torch.cat(results))
    else:  # nothing visible: stay on the autograd graph (zero gradients, not an error)
        out_tiles = out_tiles + feats[:0].sum()
    img = out_tiles.reshape(C, ty, tx, ts, ts, 5).permute(0, 1, 3, 2, 4, 5)
    img = img.reshape(C, ty * ts, tx * ts, 5)[:, :height, :width]
    t_final = img[..., 4]
    bg = config.background_tensor(device, dtype)
    color = img[..., :3] + t_final[..., None] * bg
    return RenderOutput(color, img[..., 3], 1.0 - t_final)
