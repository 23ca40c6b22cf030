"""Lift-splat-shoot (Philion & Fidler 2020) from the intrinsics K and extrinsics E.

Lift: a 1x1 head turns each stride-16 image feature into a depth distribution over D bins
(softmax) and a context vector of `bev_channels`; their outer product is a frustum of
features at D depths per pixel. Each frustum point is placed in the ego frame with
p_ego = R (d K^-1 [u, v, 1]) + t, where (R, t) = T_ego_camera and d is the bin's optical
depth (camera z). Splat: features are sum-pooled into a BEV grid centred on the ego (row =
ego x forward, column = ego y left); points outside the grid or the z band are dropped.
Shoot (here: encode): strided convolutions turn the grid into bev_token_cells**2 tokens with
a learned position embedding, for the cross-attention fusion.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from gsdrive_policy.core.backbone import conv_bn_relu
from gsdrive_policy.core.config import LSSConfig


class LSSOutput(NamedTuple):
    """Result of lift-splat-shoot.

    Attributes:
        bev: [B, bev_channels, X, Y] splatted BEV features (row = ego x, column = ego y).
        tokens: [B, T, d_model] encoded BEV tokens (T = bev_token_cells**2) with positions.
        depth: [B, C, D, Hf, Wf] per-pixel depth distributions.
    """

    bev: Tensor
    tokens: Tensor
    depth: Tensor


def depth_bin_centres(cfg: LSSConfig) -> Tensor:  # [D]
    """Centres of the D uniform depth bins [m] (float64; cast by the caller)."""
    step = (cfg.depth_max_m - cfg.depth_min_m) / cfg.depth_bins
    return cfg.depth_min_m + step * (torch.arange(cfg.depth_bins, dtype=torch.float64) + 0.5)


def frustum_points(
    K: Tensor,
    T_ego_camera: Tensor,
    depths_m: Tensor,
    feature_hw: tuple[int, int],
    image_hw: tuple[int, int],
) -> Tensor:
    """Ego-frame positions of every frustum point (pixel centre x depth bin).

    Feature cell (i, j) of an Hf x Wf map over an H x W image looks through the image point
    u = (j + 0.5) W / Wf, v = (i + 0.5) H / Hf (pixel centres at integer + 0.5, the K
    convention of the rig).

    Args:
        K: [B, C, 3, 3] intrinsics at the image size.
        T_ego_camera: [B, C, 4, 4] optical frame -> ego frame.
        depths_m: [D] optical depths (camera z) [m].
        feature_hw: (Hf, Wf) of the feature map.
        image_hw: (H, W) of the images K refers to.

    Returns:
        [B, C, D, Hf, Wf, 3] points (x, y, z) in the ego frame [m].
    """
    hf, wf = feature_hw
    h, w = image_hw
    dev, dt = K.device, K.dtype
    v = (torch.arange(hf, device=dev, dtype=dt) + 0.5) * (h / hf)  # [Hf]
    u = (torch.arange(wf, device=dev, dtype=dt) + 0.5) * (w / wf)  # [Wf]
    pix = torch.stack(
        [
            u.view(1, wf).expand(hf, wf),
            v.view(hf, 1).expand(hf, wf),
            torch.ones(hf, wf, device=dev, dtype=dt),
        ],
        dim=-1,
    )  # [Hf, Wf, 3]
    rays = torch.einsum('bcij,hwj->bchwi', torch.linalg.inv(K), pix)  # [B, C, Hf, Wf, 3]
    R, t = T_ego_camera[..., :3, :3], T_ego_camera[..., :3, 3]  # [B, C, 3, 3], [B, C, 3]
    rays_ego = torch.einsum('bcij,bchwj->bchwi', R, rays)  # [B, C, Hf, Wf, 3]
    d = depths_m.to(dev, dt).view(1, 1, -1, 1, 1, 1)
    return t[:, :, None, None, None, :] + d * rays_ego[:, :, None]  # [B, C, D, Hf, Wf, 3]


def splat(features: Tensor, points: Tensor, cfg: LSSConfig) -> Tensor:
    """Sum-pool frustum features into the BEV grid.

    Args:
        features: [B, P, F] features of P points per sample.
        points: [B, P, 3] their ego-frame positions [m].
        cfg: Grid definition.

    Returns:
        [B, F, X, Y] BEV grid (X = Y = bev_cells; row = ego x, column = ego y).
    """
    b, p, f = features.shape
    if points.shape != (b, p, 3):
        raise ValueError(f'points must be [{b}, {p}, 3], got {list(points.shape)}')
    n = cfg.bev_cells
    ij = torch.floor((points[..., :2] + cfg.bev_range_m) / cfg.cell_m).long()  # [B, P, 2]
    z = points[..., 2]
    keep = ((ij >= 0) & (ij < n)).all(-1) & (z >= cfg.z_min_m) & (z < cfg.z_max_m)  # [B, P]
    batch = torch.arange(b, device=features.device).view(b, 1).expand(b, p)
    flat = (batch * n + ij[..., 0]) * n + ij[..., 1]  # [B, P]
    grid = features.new_zeros(b * n * n, f)
    grid.index_add_(0, flat[keep], features[keep])
    return grid.view(b, n, n, f).permute(0, 3, 1, 2)


class LiftSplatShoot(nn.Module):
    """Image features + K + E -> BEV grid -> BEV tokens."""

    def __init__(self, cfg: LSSConfig, in_channels: int, d_model: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.head = nn.Conv2d(in_channels, cfg.depth_bins + cfg.bev_channels, 1)
        self.register_buffer('depths_m', depth_bin_centres(cfg).float(), persistent=False)
        n_down = (cfg.bev_cells // cfg.bev_token_cells).bit_length() - 1
        chans = [cfg.bev_channels] + [
            max(d_model >> (n_down - 1 - k), cfg.bev_channels) for k in range(n_down)
        ]
        layers: list[nn.Module] = [conv_bn_relu(cfg.bev_channels, chans[0])]
        layers += [conv_bn_relu(chans[k], chans[k + 1], 3, 2) for k in range(n_down)]
        layers += [conv_bn_relu(chans[-1], d_model), nn.Conv2d(d_model, d_model, 1)]
        self.encoder = nn.Sequential(*layers)
        self.pos = nn.Parameter(0.02 * torch.randn(cfg.bev_token_cells**2, d_model))

    def forward(
        self, features: Tensor, K: Tensor, T_ego_camera: Tensor, image_hw: tuple[int, int]
    ) -> LSSOutput:
        """Lift, splat and encode.

        Args:
            features: [B, C, F_in, Hf, Wf] stride-16 image features.
            K: [B, C, 3, 3] intrinsics at image_hw.
            T_ego_camera: [B, C, 4, 4] camera extrinsics (optical -> ego).
            image_hw: (H, W) of the input images [px].

        Returns:
            LSSOutput (bev [B, F, X, Y], tokens [B, T, d_model], depth [B, C, D, Hf, Wf]).
        """
        b, c, _, hf, wf = features.shape
        out = self.head(features.flatten(0, 1)).view(b, c, -1, hf, wf)
        n_d = self.cfg.depth_bins
        depth = out[:, :, :n_d].softmax(dim=2)  # [B, C, D, Hf, Wf]
        context = out[:, :, n_d:]  # [B, C, F, Hf, Wf]
        frustum = depth.unsqueeze(3) * context.unsqueeze(2)  # [B, C, D, F, Hf, Wf]
        frustum = frustum.permute(0, 1, 2, 4, 5, 3).reshape(b, -1, self.cfg.bev_channels)
        with torch.no_grad():
            pts = frustum_points(
                K.float(), T_ego_camera.float(), self.depths_m, (hf, wf), image_hw
            ).reshape(b, -1, 3)  # [B, C*D*Hf*Wf, 3]
        bev = splat(frustum, pts.to(frustum.dtype), self.cfg)  # [B, F, X, Y]
        tokens = self.encoder(bev).flatten(2).transpose(1, 2) + self.pos  # [B, T, d_model]
        return LSSOutput(bev, tokens, depth)
