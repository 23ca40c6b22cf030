"""Anchor logits: the paper's construction on a hand case, target sharpness, the mix."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, RELEASE_ANCHOR_GRID, AnchorGrid
from gsdrive_policy.core.config import LogitsConfig
from gsdrive_policy.core.logits import (
    AnchorLogits,
    AxisLogits,
    mix_logits,
    soft_cross_entropy,
)

GRID = DEFAULT_ANCHOR_GRID
CFG = LogitsConfig()


def _traj(points_xy: list[tuple[float, float]]) -> torch.Tensor:
    """[1, M, 6, 2] trajectories whose action point (index 0) is each given point."""
    p = torch.tensor(points_xy, dtype=torch.float64)  # [M, 2]
    return p.view(1, -1, 1, 2).expand(-1, -1, 6, -1).clone()


def _numpy_axis(coord: float, anchors: np.ndarray, delta: float) -> np.ndarray:
    s = np.exp(-np.abs(coord - anchors) / (CFG.tau_s * delta))
    z = s / 0.5
    return z - np.log(np.exp(z).sum())


def test_construction_on_a_hand_case() -> None:
    mod = AnchorLogits(GRID, CFG).double()
    ax, ay = GRID.anchors_x, GRID.anchors_y
    pts = [(ax[30], ay[40]), (ax[60] + 0.03, ay[10] - 0.04)]
    w = np.array([0.1, 0.9])
    out = mod(_traj(pts), torch.tensor(np.log(w))[None])
    dx, dy = GRID.x_max_m - GRID.x_min_m, GRID.y_max_m - GRID.y_min_m
    for axis, anchors, delta, got in ((0, ax, dx, out.x), (1, ay, dy, out.y)):
        per_mode = np.stack([_numpy_axis(p[axis], anchors, delta) for p in pts])  # [2, N]
        expected = np.log((np.exp(per_mode) * w[:, None]).sum(0))
        # The module keeps its anchors in float32: ~1e-7 m against a 0.05 m kernel scale.
        np.testing.assert_allclose(got[0].numpy(), expected, rtol=0, atol=1e-5)
        # A log-probability: sums to one over the anchors.
        assert float(got.exp().sum()) == pytest.approx(1.0)
    # The 0.9 mode dominates: its anchors win on both axes.
    assert int(out.x.argmax()) == 60 and int(out.y.argmax()) == 10


@pytest.mark.parametrize(
    'grid', [DEFAULT_ANCHOR_GRID, RELEASE_ANCHOR_GRID], ids=['default', 'release']
)
def test_targets_are_sharp_on_the_nearest_anchor(grid: AnchorGrid) -> None:
    # Half a spacing (tau_s None; the default 1 / 16 on the release's 9 anchors).
    mod = AnchorLogits(grid, LogitsConfig(tau_s=None)).double()
    g = torch.Generator().manual_seed(0)
    n = 400
    x = grid.x_min_m + (grid.x_max_m - grid.x_min_m) * torch.rand(
        n, generator=g, dtype=torch.float64
    )
    y = grid.y_min_m + (grid.y_max_m - grid.y_min_m) * torch.rand(
        n, generator=g, dtype=torch.float64
    )
    traj = torch.stack([x, y], -1).view(n, 1, 2).expand(-1, 6, -1)
    tgt = mod.targets(traj)
    ix, iy = grid.nearest(x.numpy(), y.numpy())
    np.testing.assert_array_equal(tgt.x.argmax(-1).numpy(), ix)  # the argmax is the nearest
    np.testing.assert_array_equal(tgt.y.argmax(-1).numpy(), iy)
    for logits, coord, anchors, h in (
        (tgt.x, x, grid.anchors_x, grid.spacing_x_m),
        (tgt.y, y, grid.anchors_y, grid.spacing_y_m),
    ):
        top2 = logits.topk(2, dim=-1).values
        margin = (top2[:, 0] - top2[:, 1]).numpy()
        offset = np.abs(coord.numpy()[:, None] - anchors).min(1) / h  # in spacings
        near = offset <= 0.25
        assert near.sum() > 50
        assert margin[near].min() >= 0.76  # >= 0.76 nats within a quarter spacing
    on_anchor = mod.targets(_traj([(grid.anchors_x[4], grid.anchors_y[4])])[0])
    for logits in on_anchor:
        top2 = logits[0].topk(2).values
        assert float(top2[0] - top2[1]) == pytest.approx(2 * (1 - math.exp(-2)), abs=1e-5)
        # The formula's ceiling: s <= 1 at temperature 0.5 caps the top probability.
        n = logits.shape[-1]
        bound = math.e**2 / (math.e**2 + n - 1)
        assert 0.9 * bound < float(logits.exp().max()) < bound


def test_default_kernel_targets_the_nearest_anchor_and_credits_its_neighbours() -> None:
    mod = AnchorLogits(GRID, CFG).double()
    g = torch.Generator().manual_seed(3)
    x = 0.5 + 9.0 * torch.rand(200, generator=g, dtype=torch.float64)
    y = -2.0 + 4.0 * torch.rand(200, generator=g, dtype=torch.float64)
    tgt = mod.targets(torch.stack([x, y], -1).view(200, 1, 2).expand(-1, 6, -1))
    ix, iy = GRID.nearest(x.numpy(), y.numpy())
    np.testing.assert_array_equal(tgt.x.argmax(-1).numpy(), ix)
    np.testing.assert_array_equal(tgt.y.argmax(-1).numpy(), iy)
    # Graded: the target decreases monotonically away from the nearest anchor, and the
    # anchors within 0.5 m get a real share (the residual head learns from them too).
    p = tgt.x.softmax(-1)
    rows = torch.arange(200)
    near = torch.as_tensor(ix)
    assert bool((p[rows, (near + 3).clamp(max=GRID.num_x - 1)] < p[rows, near]).all())
    share = torch.stack([p[rows, (near + d).clamp(0, GRID.num_x - 1)] for d in range(-5, 6)]).sum(
        0
    )
    assert float(share.min()) > 2.5 * 11 / GRID.num_x  # ~0.27: 3x what uniform gives


def test_points_beyond_the_grid_target_the_edge_anchor() -> None:
    mod = AnchorLogits(GRID, CFG).double()
    far = mod.targets(_traj([(25.0, -9.0)])[0])
    edge = mod.targets(_traj([(GRID.x_max_m, GRID.y_min_m)])[0])
    torch.testing.assert_close(far.x, edge.x)
    torch.testing.assert_close(far.y, edge.y)
    assert int(far.x.argmax()) == GRID.num_x - 1 and int(far.y.argmax()) == 0


def test_mix_is_the_formula() -> None:
    g = torch.Generator().manual_seed(1)
    tr = AxisLogits(torch.randn(2, 9, generator=g), torch.randn(2, 9, generator=g))
    res = AxisLogits(torch.randn(2, 9, generator=g), torch.randn(2, 9, generator=g))
    out = mix_logits(tr, res, 0.8)
    torch.testing.assert_close(out.x, 0.8 * tr.x + 0.2 * res.x)
    torch.testing.assert_close(out.y, 0.8 * tr.y + 0.2 * res.y)
    torch.testing.assert_close(mix_logits(tr, res, 1.0).x, tr.x)


def test_soft_cross_entropy_by_hand() -> None:
    logits = torch.log(torch.tensor([[0.5, 0.25, 0.25]]))
    target = torch.log(torch.tensor([[1.0, 1e-30, 1e-30]]))
    assert float(soft_cross_entropy(logits, target)) == pytest.approx(math.log(2))
    with pytest.raises(ValueError):
        soft_cross_entropy(logits, target[:, :2])
