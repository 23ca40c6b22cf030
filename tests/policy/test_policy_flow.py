"""Flow matching: Sinkhorn against POT, the OT path by hand, solvers, CFG."""

from __future__ import annotations

import math

import numpy as np
import ot
import pytest
import torch

from gsdrive_policy.core.flow import (
    VelocityNet,
    cfg_combine,
    drop_condition,
    integrate,
    linear_path_sample,
    ot_coupling,
    ot_path_sample,
    ot_velocity_loss,
    sinkhorn_log,
    squared_cost,
)


def _random_problem(seed: int, b: int, n: int, m: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    cost = torch.rand(b, n, m, generator=g, dtype=torch.float64)
    a = torch.rand(b, n, generator=g, dtype=torch.float64) + 0.2
    b_ = torch.rand(b, m, generator=g, dtype=torch.float64) + 0.2
    return cost, a / a.sum(1, keepdim=True), b_ / b_.sum(1, keepdim=True)


def test_balanced_sinkhorn_matches_pot() -> None:
    cost, a, b = _random_problem(0, 3, 5, 4)
    res = sinkhorn_log(cost, a, b, eps=0.05, iters=2000)
    for k in range(3):
        ref = ot.sinkhorn(
            a[k].numpy(), b[k].numpy(), cost[k].numpy(), 0.05, numItermax=100_000, stopThr=1e-13
        )
        np.testing.assert_allclose(res.plan[k].numpy(), ref, atol=1e-10)
    np.testing.assert_allclose(res.plan.sum(1).numpy(), b.numpy(), atol=1e-10)
    np.testing.assert_allclose(res.plan.sum(2).numpy(), a.numpy(), atol=1e-10)


@pytest.mark.parametrize('rho_a,rho_b', [(0.3, 0.7), (0.4, None)])
def test_unbalanced_sinkhorn_matches_pot(rho_a: float, rho_b: float | None) -> None:
    cost, a, b = _random_problem(1, 2, 4, 3)
    res = sinkhorn_log(cost, a, b, eps=0.1, iters=1000, rho_a=rho_a, rho_b=rho_b)
    reg_m = (rho_a, math.inf if rho_b is None else rho_b)
    for k in range(2):
        ref = ot.unbalanced.sinkhorn_unbalanced(
            a[k].numpy(),
            b[k].numpy(),
            cost[k].numpy(),
            0.1,
            reg_m,
            numItermax=100_000,
            stopThr=1e-13,
        )
        np.testing.assert_allclose(res.plan[k].numpy(), ref, atol=1e-10)
    if rho_b is None:  # semi-relaxed: the target marginal stays hard
        np.testing.assert_allclose(res.plan.sum(1).numpy(), b.numpy(), atol=1e-10)


def test_small_eps_sinkhorn_approaches_exact_lp() -> None:
    g = torch.Generator().manual_seed(2)
    cost = torch.rand(1, 5, 5, generator=g, dtype=torch.float64)
    u = torch.full((1, 5), 0.2, dtype=torch.float64)
    plan = sinkhorn_log(cost, u, u, eps=2e-3, iters=3000).plan[0].numpy()
    exact = ot.emd(u[0].numpy(), u[0].numpy(), cost[0].numpy())
    np.testing.assert_allclose(plan, exact, atol=2e-3)
    lp_cost = float((exact * cost[0].numpy()).sum())
    assert float((plan * cost[0].numpy()).sum()) == pytest.approx(lp_cost, abs=1e-3)


def test_ot_path_and_velocity_on_a_hand_computed_2x2_case() -> None:
    # Sources (0, 0), (2, 0); targets (0, 1), (2, 1); one point per trajectory.
    x0 = torch.tensor([[[[0.0, 0.0]], [[2.0, 0.0]]]], dtype=torch.float64)  # [1, 2, 1, 2]
    x1 = torch.tensor([[[[0.0, 1.0]], [[2.0, 1.0]]]], dtype=torch.float64)
    cost = squared_cost(x0, x1)
    np.testing.assert_allclose(cost[0].numpy(), [[1.0, 5.0], [5.0, 1.0]])
    eps = 4.0
    log_plan = ot_coupling(x0, x1, eps=eps, iters=200, rho=None)
    plan = log_plan.exp()
    # Uniform marginals: P = [[p, 1/2 - p], [1/2 - p, p]] and P11 P22 / (P12 P21) =
    # exp(-(C11 + C22 - C12 - C21) / eps) = e^2, so p / (1/2 - p) = e.
    p = math.e / (2 * (1 + math.e))
    np.testing.assert_allclose(plan[0].numpy(), [[p, 0.5 - p], [0.5 - p, p]], atol=1e-12)
    t = torch.tensor([[0.5, 0.25]], dtype=torch.float64)
    out = ot_path_sample(x0, x1, log_plan, t)
    q = 2 * p  # w_1^(1) = P11 / a_1
    # tau_t^(1) = (1 - t) (0, 0) + t (q (0, 1) + (1 - q) (2, 1)) at t = 0.5.
    np.testing.assert_allclose(out.x_t[0, 0, 0].numpy(), [1 - q, 0.5], atol=1e-12)
    # tau_t^(2) = 0.75 (2, 0) + 0.25 ((1 - q) (0, 1) + q (2, 1)).
    np.testing.assert_allclose(out.x_t[0, 1, 0].numpy(), [1.5 + 0.5 * q, 0.25], atol=1e-12)
    np.testing.assert_allclose(out.velocity[0, 0, 0].numpy(), [2 * (1 - q), 1.0], atol=1e-12)
    np.testing.assert_allclose(out.velocity[0, 1, 0].numpy(), [-2 * (1 - q), 1.0], atol=1e-12)
    # Balanced Sinkhorn, uniform marginals: the marginal weights w_i are constant.
    np.testing.assert_allclose(out.weights[0].numpy(), [0.5, 0.5], atol=1e-12)


def test_per_sample_semi_relaxed_coupling_is_a_soft_winner_take_all() -> None:
    g = torch.Generator().manual_seed(3)
    x0 = torch.randn(2, 5, 6, 2, generator=g, dtype=torch.float64) * 3  # 5 modes
    x1 = torch.randn(2, 1, 6, 2, generator=g, dtype=torch.float64) * 3  # one expert
    eps, rho = 0.5, 1.5
    log_plan = ot_coupling(x0, x1, eps=eps, iters=20, rho=rho)
    t = torch.rand(2, 5, generator=g, dtype=torch.float64)
    out = ot_path_sample(x0, x1, log_plan, t)
    cost = squared_cost(x0, x1)[..., 0]  # [2, 5]
    expected = torch.softmax(-cost / (eps + rho), dim=1)
    np.testing.assert_allclose(out.weights.numpy(), expected.numpy(), atol=1e-10)
    assert (out.weights.argmax(1) == cost.argmin(1)).all()
    # One target: every mode moves straight to the expert.
    straight = linear_path_sample(x0, x1.expand_as(x0), t)
    np.testing.assert_allclose(out.x_t.numpy(), straight.x_t.numpy(), atol=1e-12)
    np.testing.assert_allclose(out.velocity.numpy(), straight.dx_t.numpy(), atol=1e-12)
    # The balanced alternative gives every mode the same weight 1 / M.
    bal = ot_path_sample(x0, x1, ot_coupling(x0, x1, eps=eps, iters=20, rho=None), t)
    np.testing.assert_allclose(bal.weights.numpy(), np.full((2, 5), 0.2), atol=1e-12)


def test_far_modes_underflow_safely_in_float32() -> None:
    x0 = torch.zeros(1, 3, 6, 2)
    x0[0, 1] = 40.0  # 40 m away: exp(-C / (eps + rho)) underflows in float32
    x0[0, 2] = -60.0
    x1 = torch.full((1, 1, 6, 2), 0.5)
    out = ot_path_sample(x0, x1, ot_coupling(x0, x1, 0.5, 20, 1.5), torch.rand(1, 3))
    assert torch.isfinite(out.x_t).all() and torch.isfinite(out.velocity).all()
    torch.testing.assert_close(out.weights, torch.tensor([[1.0, 0.0, 0.0]]))
    torch.testing.assert_close(out.velocity[0, 1], x1[0, 0] - x0[0, 1])


def test_ot_velocity_loss_by_hand() -> None:
    pred = torch.zeros(1, 2, 3, 2)
    target = torch.ones(1, 2, 3, 2)
    target[0, 1] = 3.0
    w = torch.tensor([[0.25, 0.75]])
    assert float(ot_velocity_loss(pred, target, w)) == pytest.approx(0.25 * 1 + 0.75 * 9)
    assert float(ot_velocity_loss(target, target, w)) == 0.0
    with pytest.raises(ValueError, match='velocity loss shapes'):
        ot_velocity_loss(pred, target, w[:, :1])


def test_solvers_on_known_fields() -> None:
    x0 = torch.ones(1, 1, 1, 1, dtype=torch.float64)
    const = integrate(lambda x, t: torch.full_like(x, 3.0), x0, steps=1, solver='euler')
    assert float(const) == pytest.approx(4.0)
    # dx/dt = x: Euler gives (1 + h)^n, midpoint (1 + h + h^2 / 2)^n.
    assert float(integrate(lambda x, t: x, x0, 4, 'euler')) == pytest.approx(1.25**4)
    mid = 1 + 0.25 + 0.25**2 / 2
    assert float(integrate(lambda x, t: x, x0, 4, 'midpoint')) == pytest.approx(mid**4)
    # dx/dt = 2 t: midpoint is exact.
    assert float(
        integrate(lambda x, t: 2 * t.view(-1, 1, 1, 1), x0, 3, 'midpoint')
    ) == pytest.approx(2.0)
    with pytest.raises(ValueError):
        integrate(lambda x, t: x, x0, 0, 'euler')


def _velocity_net() -> VelocityNet:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = VelocityNet(
            num_modes=3,
            num_points=6,
            d_model=32,
            num_layers=1,
            num_heads=4,
            num_queries=4,
            traj_scale_m=10.0,
        )
        torch.nn.init.normal_(net.out.weight, std=0.1)
    return net.eval()


def test_cfg_scales_zero_one_and_w() -> None:
    net = _velocity_net()
    g = torch.Generator().manual_seed(4)
    x = torch.randn(2, 3, 6, 2, generator=g)
    t = torch.rand(2, 3, generator=g)
    cond = torch.randn(2, 4, 32, generator=g)
    null = net.null_cond.unsqueeze(0).expand_as(cond)
    with torch.no_grad():
        v_c, v_u = net(x, t, cond), net(x, t, null)
        assert not torch.allclose(v_c, v_u)
        torch.testing.assert_close(net.guided(x, t, cond, 0.0), v_u)
        torch.testing.assert_close(net.guided(x, t, cond, 1.0), v_c)
        v_w = net.guided(x, t, cond, 2.5)
        torch.testing.assert_close(v_w, v_u + 2.5 * (v_c - v_u), atol=1e-5, rtol=1e-5)
        # Beyond the conditional velocity, on the far side from the unconditional one.
        torch.testing.assert_close(v_w - v_c, 1.5 * (v_c - v_u), atol=1e-5, rtol=1e-5)
        per_sample = net.guided(x, t, cond, torch.tensor([0.0, 2.5]))
        torch.testing.assert_close(per_sample[0], v_u[0], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(per_sample[1], v_w[1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(cfg_combine(v_c, v_u, 1.0), v_c)


def test_one_time_per_sample_equals_the_same_time_for_every_mode() -> None:
    """The ODE passes t as [B, 1] (embedded once per sample); it must mean t for all modes."""
    net = _velocity_net()
    g = torch.Generator().manual_seed(5)
    x = torch.randn(2, 3, 6, 2, generator=g)
    cond = torch.randn(2, 4, 32, generator=g)
    t = torch.tensor([[0.25], [0.75]])
    with torch.no_grad():
        torch.testing.assert_close(net(x, t, cond), net(x, t.expand(2, 3), cond))
        torch.testing.assert_close(
            net.guided(x, t, cond, 2.0), net.guided(x, t.expand(2, 3), cond, 2.0)
        )
        assert not torch.allclose(net(x, t, cond), net(x, t.flip(0), cond))
        with pytest.raises(ValueError, match=r'\[B, M\] or \[B, 1\]'):
            net(x, torch.zeros(2, 2), cond)
    seen = []
    integrate(lambda xx, tt: seen.append(tt.shape) or torch.zeros_like(xx), x, 2, 'euler')
    assert seen == [torch.Size([2, 1])] * 2


def test_condition_dropout_uses_the_generator() -> None:
    cond = torch.ones(64, 4, 8)
    null = torch.zeros(4, 8)
    out0, d0 = drop_condition(cond, null, 0.0, torch.Generator().manual_seed(0))
    assert not d0.any() and torch.equal(out0, cond)
    out_a, d_a = drop_condition(cond, null, 0.5, torch.Generator().manual_seed(1))
    out_b, d_b = drop_condition(cond, null, 0.5, torch.Generator().manual_seed(1))
    assert torch.equal(d_a, d_b) and 10 < int(d_a.sum()) < 54
    assert (out_a[d_a] == 0).all() and (out_a[~d_a] == 1).all()
