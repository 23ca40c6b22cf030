"""Cross-attention fusion of BEV, agent, route and ego tokens into learned queries.

Context tokens: BEV tokens (image configs only), agent tokens (masked), route tokens (P
points in the ego frame, each with an index embedding; with `use_road_edges` each point
also carries the offsets of the left and right road edges from it) and one ego token
(speed, yaw rate). Each kind gets a learned type embedding. The Q learned queries, offset
by the ego embedding, pass through pre-norm decoder layers: self-attention among the queries,
cross-attention to the context (padded agents masked out), FFN. The ego and route tokens
are always valid, so a sample without detections still has keys to attend to.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from gsdrive_policy.core.config import FusionConfig

SPEED_SCALE_MPS = 10.0
YAW_RATE_SCALE_RPS = 0.5
# Road-edge offsets from their route point are divided by this [m] (a lane is ~3.5 m).
ROAD_EDGE_SCALE_M = 5.0


class DecoderLayer(nn.Module):
    """Pre-norm transformer decoder layer: self-attention, cross-attention, FFN."""

    def __init__(self, d_model: int, num_heads: int, ffn_mult: int) -> None:
        super().__init__()
        self.norm_sa = nn.LayerNorm(d_model)
        self.self_attn = nn.MultiheadAttention(d_model, num_heads, batch_first=True)
        self.norm_q = nn.LayerNorm(d_model)
        self.norm_kv = nn.LayerNorm(d_model)
        self.cross_attn = nn.MultiheadAttention(d_model, num_heads, batch_first=True)
        self.norm_ffn = nn.LayerNorm(d_model)
        self.ffn = nn.Sequential(
            nn.Linear(d_model, ffn_mult * d_model),
            nn.GELU(),
            nn.Linear(ffn_mult * d_model, d_model),
        )

    def forward(self, x: Tensor, context: Tensor, ignore: Tensor | None = None) -> Tensor:
        """One layer.

        Args:
            x: [B, Q, d] queries.
            context: [B, T, d] keys / values.
            ignore: [B, T] bool, True = padding to ignore (or None).

        Returns:
            [B, Q, d] updated queries.
        """
        h = self.norm_sa(x)
        x = x + self.self_attn(h, h, h, need_weights=False)[0]
        kv = self.norm_kv(context)
        x = (
            x
            + self.cross_attn(self.norm_q(x), kv, kv, key_padding_mask=ignore, need_weights=False)[
                0
            ]
        )
        return x + self.ffn(self.norm_ffn(x))


class EgoRouteEncoder(nn.Module):
    """Ego state [B, 2] and route [B, P, 2] (ego frame) -> an ego token and P route tokens.

    With `use_road_edges` a route token reads (point / route extent, (left edge - point) /
    ROAD_EDGE_SCALE_M, (right edge - point) / ROAD_EDGE_SCALE_M): the edges as offsets
    from their point, at a lateral scale, so a kerb 0.5 m nearer is not a 1 % change.
    """

    def __init__(self, cfg: FusionConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.route_scale_m = cfg.route_points * cfg.route_spacing_m
        self.use_road_edges = cfg.use_road_edges
        route_in = 6 if cfg.use_road_edges else 2
        self.ego = nn.Sequential(nn.Linear(2, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        self.route = nn.Sequential(nn.Linear(route_in, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        self.route_index = nn.Parameter(0.02 * torch.randn(cfg.route_points, d))
        scale = torch.tensor([SPEED_SCALE_MPS, YAW_RATE_SCALE_RPS])
        self.register_buffer('ego_scale', scale, persistent=False)

    def forward(
        self, ego: Tensor, route: Tensor, road_edges: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Encode.

        Args:
            ego: [B, 2] (speed [m/s], yaw rate [rad/s]).
            route: [B, P, 2] route points (x, y) in the ego frame [m].
            road_edges: [B, P, 2, 2] road edges (left, right) beside the route points,
                ego frame [m]; required with `use_road_edges`, ignored without.

        Returns:
            ([B, d] ego token, [B, P, d] route tokens).
        """
        if route.shape[1] != self.route_index.shape[0]:
            raise ValueError(
                f'route must have {self.route_index.shape[0]} points, got {route.shape[1]}'
            )
        ego_tok = self.ego(ego / self.ego_scale)
        feats = route / self.route_scale_m  # [B, P, 2]
        if self.use_road_edges:
            if road_edges is None or road_edges.shape != (*route.shape[:2], 2, 2):
                got = None if road_edges is None else list(road_edges.shape)
                raise ValueError(
                    f'use_road_edges needs road_edges [{route.shape[0]}, '
                    f'{route.shape[1]}, 2, 2], got {got}'
                )
            offsets = (road_edges - route.unsqueeze(2)).flatten(2) / ROAD_EDGE_SCALE_M
            feats = torch.cat([feats, offsets], dim=-1)  # [B, P, 6]
        route_tok = self.route(feats) + self.route_index
        return ego_tok, route_tok


class QueryFusion(nn.Module):
    """Learned queries attending to all context tokens."""

    KINDS = ('bev', 'agent', 'route', 'ego')

    def __init__(self, cfg: FusionConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.queries = nn.Parameter(0.02 * torch.randn(cfg.num_queries, d))
        self.kind = nn.Parameter(0.02 * torch.randn(len(self.KINDS), d))
        self.layers = nn.ModuleList(
            DecoderLayer(d, cfg.num_heads, cfg.ffn_mult) for _ in range(cfg.num_layers)
        )
        self.norm = nn.LayerNorm(d)

    def forward(
        self,
        ego_tok: Tensor,
        route_tok: Tensor,
        agent_tok: Tensor,
        agent_mask: Tensor,
        bev_tok: Tensor | None,
    ) -> Tensor:
        """Fuse.

        Args:
            ego_tok: [B, d] ego token.
            route_tok: [B, P, d] route tokens.
            agent_tok: [B, N, d] agent tokens (N may be 0).
            agent_mask: [B, N] bool, True = a real detection.
            bev_tok: [B, T, d] BEV tokens, or None (image-free).

        Returns:
            [B, Q, d] fused queries.
        """
        b = ego_tok.shape[0]
        parts = [
            agent_tok + self.kind[1],
            route_tok + self.kind[2],
            (ego_tok + self.kind[3]).unsqueeze(1),
        ]
        valid = [agent_mask, agent_mask.new_ones(b, route_tok.shape[1] + 1)]
        if bev_tok is not None:
            parts.insert(0, bev_tok + self.kind[0])
            valid.insert(0, agent_mask.new_ones(b, bev_tok.shape[1]))
        context = torch.cat(parts, dim=1)  # [B, T_all, d]
        ignore = ~torch.cat(valid, dim=1)  # [B, T_all]
        x = self.queries.unsqueeze(0) + ego_tok.unsqueeze(1)  # [B, Q, d]
        for layer in self.layers:
            x = layer(x, context, ignore)
        return self.norm(x)
