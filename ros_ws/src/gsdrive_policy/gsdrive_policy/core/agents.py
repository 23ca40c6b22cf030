"""Agent detections as network input: the padded feature layout and the encoder.

The paper feeds ground-truth boxes; a real car may have none, so every part works with an
empty set (N = 0, or every entry masked): the fusion always has the ego and route tokens
to attend to, so a query never sees an all-masked key set.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from gsdrive_msgs_py.core.types import AGENT_CATEGORIES, canonical_category

# Layout of one detection row (ego frame, SI units). The categories are the contract's
# (gsdrive_msgs_py.core.types): names not listed map to 'other', aliases to their class.
DETECTION_FIELDS: tuple[str, ...] = (
    'x_m',
    'y_m',
    'z_m',
    'length_m',
    'width_m',
    'height_m',
    'cos_yaw',
    'sin_yaw',
    'vx_mps',
    'vy_mps',
    'score',
) + tuple(f'is_{c}' for c in AGENT_CATEGORIES)
DETECTION_DIM = len(DETECTION_FIELDS)


def category_index(name: str) -> int:
    """Index of a category name in AGENT_CATEGORIES (unknown names -> 'other')."""
    return AGENT_CATEGORIES.index(canonical_category(name))


def detection_rows(
    center_m: np.ndarray,
    size_m: np.ndarray,
    yaw_rad: np.ndarray,
    velocity_mps: np.ndarray,
    score: np.ndarray,
    category: tuple[str, ...],
) -> np.ndarray:
    """Rows of DETECTION_FIELDS for N boxes already in the ego frame.

    Args:
        center_m: [N, 3] box centres [m].
        size_m: [N, 3] length, width, height [m].
        yaw_rad: [N] headings about +z [rad].
        velocity_mps: [N, 3] velocities [m/s].
        score: [N] confidences.
        category: N class names.

    Returns:
        [N, DETECTION_DIM] float32 rows.
    """
    n = center_m.shape[0]
    out = np.zeros((n, DETECTION_DIM), dtype=np.float32)
    out[:, 0:3] = center_m
    out[:, 3:6] = size_m
    out[:, 6] = np.cos(yaw_rad)
    out[:, 7] = np.sin(yaw_rad)
    out[:, 8:10] = velocity_mps[:, :2]
    out[:, 10] = score
    for k, name in enumerate(category):
        out[k, 11 + category_index(name)] = 1.0
    return out


class AgentEncoder(nn.Module):
    """Per-detection MLP: [B, N, DETECTION_DIM] -> [B, N, d_model] tokens."""

    def __init__(self, d_model: int, range_m: float) -> None:
        super().__init__()
        scale = torch.ones(DETECTION_DIM)
        scale[0:3] = range_m
        scale[3:6] = 10.0
        scale[8:10] = 10.0
        self.register_buffer('scale', scale, persistent=False)
        self.mlp = nn.Sequential(
            nn.Linear(DETECTION_DIM, d_model),
            nn.ReLU(inplace=True),
            nn.Linear(d_model, d_model),
            nn.LayerNorm(d_model),
        )

    def forward(self, detections: Tensor, mask: Tensor) -> Tensor:
        """Encode detections; masked rows give zero tokens (attention ignores them anyway).

        Args:
            detections: [B, N, DETECTION_DIM] rows (N may be 0).
            mask: [B, N] bool, True = a real detection.

        Returns:
            [B, N, d_model] tokens.
        """
        if detections.ndim != 3 or detections.shape[-1] != DETECTION_DIM:
            raise ValueError(
                f'detections must be [B, N, {DETECTION_DIM}], got {list(detections.shape)}'
            )
        if mask.shape != detections.shape[:2]:
            raise ValueError(
                f'detection mask must be {list(detections.shape[:2])}, got {list(mask.shape)}'
            )
        tokens = self.mlp(detections / self.scale)
        return tokens * mask.unsqueeze(-1).to(tokens.dtype)
