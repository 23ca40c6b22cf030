"""Base reward terms on hand-computed cases, and the simulator's reward bookkeeping."""

from __future__ import annotations

import pytest
import torch

from gsdrive_sim.core.reward import RewardConfig, base_reward


def _t(*v: float) -> torch.Tensor:
    return torch.tensor(v, dtype=torch.float64)


def _b(*v: bool) -> torch.Tensor:
    return torch.tensor(v, dtype=torch.bool)


def test_terms_by_hand() -> None:
    cfg = RewardConfig(survival_bonus=1.0, progress_per_m=0.1, collision_penalty=5.0,
                       off_road_penalty=3.0, accel_penalty_per_mps2=0.5,
                       comfortable_accel_mps2=2.0, jerk_penalty_per_mps3=0.25,
                       comfortable_jerk_mps3=4.0)
    accel = torch.tensor([[0.0, 0.0], [3.0, 4.0], [0.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    prev = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [-2.0, 0.0]], dtype=torch.float64)
    terms, jerk = base_reward(_t(5.0, 2.0, -1.0, 0.0), _b(False, True, False, False),
                              _b(False, False, True, False), _b(False, False, False, True),
                              accel, prev, 0.5, cfg)
    assert terms.survival.tolist() == [1.0, 0.0, 0.0, 0.0]
    assert terms.progress.tolist() == pytest.approx([0.5, 0.2, -0.1, 0.0])
    assert terms.collision_dynamic.tolist() == [0.0, -5.0, 0.0, 0.0]
    assert terms.collision_static.tolist() == [0.0, 0.0, -5.0, 0.0]
    assert terms.off_road.tolist() == [0.0, 0.0, 0.0, -3.0]
    # |a| = 5 -> 0.5 * (5 - 2); jerk |(3, 4)| / 0.5 = 10 -> 0.25 * (10 - 4).
    assert terms.comfort_accel.tolist() == pytest.approx([0.0, -1.5, 0.0, 0.0])
    assert jerk.tolist() == pytest.approx([0.0, 10.0, 0.0, 6.0])
    assert terms.comfort_jerk.tolist() == pytest.approx([0.0, -1.5, 0.0, -0.5])
    total = terms.total()
    assert total.tolist() == pytest.approx([1.5, -7.8, -5.1, -3.5])
    masked = terms.masked(_b(True, False, True, True))
    assert masked.total().tolist() == pytest.approx([1.5, 0.0, -5.1, -3.5])


def test_config_validates() -> None:
    with pytest.raises(ValueError, match='collision_penalty'):
        RewardConfig(collision_penalty=-1.0)
    with pytest.raises(ValueError, match='progress_per_m'):
        RewardConfig(progress_per_m=float('nan'))
