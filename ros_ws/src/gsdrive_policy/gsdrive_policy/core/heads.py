"""Mode classifier and value head on the fused queries."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


def pool_queries(queries: Tensor) -> Tensor:
    """Mean over the fused queries: [B, Q, d] -> [B, d]."""
    return queries.mean(dim=1)


class ModeHead(nn.Module):
    """Mode classification C: one sigmoid logit per trajectory mode.

    The logits are trained with the paper's sigmoid focal loss; the mode weights w_m used by
    the anchor-logit construction are the sigmoid probabilities normalised to sum to 1
    (`log_mode_weights`).
    """

    def __init__(self, d_model: int, num_modes: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(d_model, d_model), nn.GELU(), nn.Linear(d_model, num_modes)
        )

    def forward(self, pooled: Tensor) -> Tensor:
        """Args: pooled [B, d]. Returns: [B, M] mode logits."""
        return self.mlp(pooled)


def log_mode_weights(mode_logits: Tensor) -> Tensor:
    """log w_m with w_m = sigmoid(l_m) / sum_k sigmoid(l_k): [B, M] -> [B, M]."""
    ls = F.logsigmoid(mode_logits)
    return ls - ls.logsumexp(dim=-1, keepdim=True)


class ValueHead(nn.Module):
    """State value V(s_t) for RL: [B, d] -> [B]."""

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(d_model, d_model), nn.GELU(), nn.Linear(d_model, 1))

    def forward(self, pooled: Tensor) -> Tensor:
        """Args: pooled [B, d]. Returns: [B] values."""
        return self.mlp(pooled).squeeze(-1)
