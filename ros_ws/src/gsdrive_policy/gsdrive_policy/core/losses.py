"""IL losses: the paper's focal mode loss and L_IL.

L_IL = w_mode L_mode + w_traj (L_MSE(T, \\hat{T}) + L_v) + w_action L_CE(Logits, \\hat{Logits})

- L_mode = 1 / (N_m C_m) sum_i sum_j Focal(p_ij, y_ij), p = sigmoid(mode logit), y the
  one-hot target mode; Focal = -zeta (1 - p)^mu log p if y = 1, -(1 - zeta) p^mu log(1 - p)
  if y = 0 (computed with log-sigmoids for stability).
- L_MSE: the differentiable conditional roll-out T of every mode against \\hat{T}, weighted
  by the same OT weights w_i as L_v (per-coordinate squared error, [m^2]), averaged over the
  batch: the well-coupled modes carry the regression, as in the paper's L_v.
- L_v: `flow.ot_velocity_loss`.
- L_CE: soft-target cross-entropy of the final logits against softmax(\\hat{Logits}), x plus y.
Stage weighting (NOTES): IL uses 0.3 x anchor CE + 1.0 x trajectory loss; the paper gives
the mode loss a weight above the CE, here 1.0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch.nn.functional as F
from torch import Tensor

from gsdrive_msgs_py.core.checks import require_finite
from gsdrive_policy.core.flow import ot_velocity_loss
from gsdrive_policy.core.logits import soft_cross_entropy
from gsdrive_policy.core.policy import TrainOutput


@dataclass(frozen=True)
class ILLossConfig:
    """Weights and focal-loss hyper-parameters of L_IL.

    Attributes:
        w_mode: Weight of the focal mode loss.
        w_traj: Weight of L_MSE + L_v.
        w_action: Weight of the anchor CE (NOTES: 0.3 in IL).
        zeta: Focal weight of the positive class (RetinaNet's 0.25).
        mu: Focal exponent (RetinaNet's 2).
    """

    w_mode: float = 1.0
    w_traj: float = 1.0
    w_action: float = 0.3
    zeta: float = 0.25
    mu: float = 2.0

    def __post_init__(self) -> None:
        require_finite(self, ('w_mode', 'w_traj', 'w_action', 'mu'), positive=False)
        if not 0.0 <= self.zeta <= 1.0:
            raise ValueError(f'zeta must lie in [0, 1], got {self.zeta}')


class ILLoss(NamedTuple):
    """L_IL and its terms (all [] scalars).

    Attributes:
        total: The weighted sum.
        mode: L_mode.
        mse: L_MSE.
        velocity: L_v.
        action: L_CE (x + y).
    """

    total: Tensor
    mode: Tensor
    mse: Tensor
    velocity: Tensor
    action: Tensor


def focal_mode_loss(mode_logits: Tensor, labels: Tensor, zeta: float, mu: float) -> Tensor:
    """The paper's focal loss averaged over samples and modes.

    Args:
        mode_logits: [B, M] sigmoid logits.
        labels: [B] long target modes.
        zeta: Positive-class weight.
        mu: Focusing exponent.

    Returns:
        [] scalar 1 / (B M) sum_ij Focal(p_ij, y_ij).
    """
    if mode_logits.ndim != 2 or labels.shape != mode_logits.shape[:1]:
        raise ValueError(
            f'mode logits [B, M] and labels [B] expected, got '
            f'{list(mode_logits.shape)}, {list(labels.shape)}'
        )
    y = F.one_hot(labels, mode_logits.shape[1]).to(mode_logits.dtype)
    p = mode_logits.sigmoid()
    pos = -zeta * (1 - p).pow(mu) * F.logsigmoid(mode_logits)
    neg = -(1 - zeta) * p.pow(mu) * F.logsigmoid(-mode_logits)
    return (y * pos + (1 - y) * neg).mean()


def weighted_trajectory_mse(trajectories: Tensor, ground_truth: Tensor, weights: Tensor) -> Tensor:
    """mean_b sum_i w_i mean ||T_i - \\hat{T}||^2 (per coordinate).

    Args:
        trajectories: [B, M, T, 2] predicted modes.
        ground_truth: [B, T, 2] expert trajectory.
        weights: [B, M] mode weights (sum to 1).

    Returns:
        [] scalar [m^2].
    """
    err = (trajectories - ground_truth.unsqueeze(1)).square().flatten(2).mean(-1)  # [B, M]
    return (weights * err).sum(1).mean()


def il_loss(out: TrainOutput, cfg: ILLossConfig) -> ILLoss:
    """L_IL from a `GSDrivePolicy.forward_train` output.

    Args:
        out: TrainOutput.
        cfg: Loss weights.

    Returns:
        ILLoss(total, mode, mse, velocity, action).
    """
    mode = focal_mode_loss(out.mode_logits, out.mode_labels, cfg.zeta, cfg.mu)
    mse = weighted_trajectory_mse(out.trajectories, out.ground_truth, out.ot_weights)
    vel = ot_velocity_loss(out.velocity_pred, out.velocity_target, out.ot_weights)
    action = soft_cross_entropy(out.logits_x, out.target_logits_x) + soft_cross_entropy(
        out.logits_y, out.target_logits_y
    )
    total = cfg.w_mode * mode + cfg.w_traj * (mse + vel) + cfg.w_action * action
    return ILLoss(total, mode, mse, vel, action)
