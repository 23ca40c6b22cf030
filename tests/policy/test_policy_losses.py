"""The focal mode loss by hand and the IL weighting."""

from __future__ import annotations

import math

import pytest
import torch

from gsdrive_policy.core.losses import (
    ILLossConfig,
    focal_mode_loss,
    weighted_trajectory_mse,
)


def test_focal_loss_by_hand() -> None:
    # Two modes, label 0; p = sigmoid(logit) = (0.75, 0.25).
    logits = torch.tensor([[math.log(3.0), -math.log(3.0)]], dtype=torch.float64)
    zeta, mu = 0.25, 2.0
    pos = -zeta * (1 - 0.75) ** mu * math.log(0.75)
    neg = -(1 - zeta) * 0.25**mu * math.log(1 - 0.25)
    got = focal_mode_loss(logits, torch.tensor([0]), zeta, mu)
    assert float(got) == pytest.approx((pos + neg) / 2, rel=1e-12)
    # mu = 0, zeta = 0.5: half the binary cross-entropy.
    bce = torch.nn.functional.binary_cross_entropy_with_logits(
        logits, torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    )
    assert float(focal_mode_loss(logits, torch.tensor([0]), 0.5, 0.0)) == pytest.approx(
        0.5 * float(bce), rel=1e-12
    )
    with pytest.raises(ValueError):
        focal_mode_loss(logits, torch.tensor([0, 1]), zeta, mu)


def test_weighted_trajectory_mse_by_hand() -> None:
    gt = torch.zeros(1, 6, 2)
    traj = torch.stack([torch.ones(6, 2), 2 * torch.ones(6, 2)])[None]  # [1, 2, 6, 2]
    w = torch.tensor([[0.5, 0.5]])
    assert float(weighted_trajectory_mse(traj, gt, w)) == pytest.approx(0.5 * 1 + 0.5 * 4)


def test_loss_config_validation() -> None:
    cfg = ILLossConfig()
    assert (cfg.w_action, cfg.w_traj) == (0.3, 1.0)  # NOTES: 0.3 CE + 1.0 trajectory
    with pytest.raises(ValueError, match='zeta'):
        ILLossConfig(zeta=1.5)
    with pytest.raises(ValueError, match='w_mode'):
        ILLossConfig(w_mode=-1.0)
