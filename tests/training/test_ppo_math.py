"""The RL stage's pure maths on tiny tensors, against numbers derived by hand in comments."""

from __future__ import annotations

import math

import pytest
import torch

from training.rl.ppo_math import (
    AdaptiveKL,
    KLConfig,
    PPOConfig,
    ProbeRewardConfig,
    ReturnNorm,
    adaptive_kappa,
    categorical_pair_kl,
    gae,
    k3_kl,
    kl_penalty,
    kl_to_reference,
    pair_entropy,
    pair_log_prob,
    potential_shaping,
    ppo_policy_loss,
    probe_horizon_mask,
    probe_horizon_scale,
    probe_mean,
    probe_potential,
    probe_reward,
    probe_term,
    shaped_reward,
    value_loss,
)

F64 = torch.float64
LN2, LN3 = 0.6931471805599453, 1.0986122886681098


def t64(x: object) -> torch.Tensor:
    return torch.tensor(x, dtype=F64)


def log_probs(*p: float) -> torch.Tensor:  # [1, A] logits of the given probabilities
    return t64([p]).log()


# --- GAE ---------------------------------------------------------------------------------------


def test_gae_termination_and_truncation_by_hand() -> None:
    # gamma 0.9, lam 0.5 (gamma lam = 0.45). Columns: env 0 terminates at row 1, env 1 is
    # truncated at row 1; both start a new episode at row 2.
    # env 0: r = 1, 2, 3; V = 0.5, 1, 2; next V = 1, 7 (ignored: terminal), 4
    #   delta = 1 + 0.9*1 - 0.5 = 1.4 | 2 + 0 - 1 = 1.0 | 3 + 0.9*4 - 2 = 4.6
    #   A2 = 4.6; A1 = 1.0 (cut); A0 = 1.4 + 0.45*1.0 = 1.85; returns = A + V = 2.35, 2, 6.6
    # env 1: r = 0, 1, -1; V = 1, 2, 0; next V = 2, 10 (the truncated episode's last obs), 3
    #   delta = 0 + 1.8 - 1 = 0.8 | 1 + 9 - 2 = 8.0 | -1 + 2.7 - 0 = 1.7
    #   A2 = 1.7; A1 = 8.0 (cut); A0 = 0.8 + 0.45*8 = 4.4; returns = 5.4, 10, 1.7
    rewards = t64([[1, 0], [2, 1], [3, -1]])
    values = t64([[0.5, 1], [1, 2], [2, 0]])
    next_values = t64([[1, 2], [7, 10], [4, 3]])
    terminated = torch.tensor([[False, False], [True, False], [False, False]])
    truncated = torch.tensor([[False, False], [False, True], [False, False]])
    adv, ret = gae(rewards, values, next_values, terminated, truncated, gamma=0.9, lam=0.5)
    torch.testing.assert_close(adv, t64([[1.85, 4.4], [1.0, 8.0], [4.6, 1.7]]))
    torch.testing.assert_close(ret, t64([[2.35, 5.4], [2.0, 10.0], [6.6, 1.7]]))

    # Terminated wins when both flags are set: env 1's row 1 then gives delta = 1 - 2 = -1,
    # A0 = 0.8 + 0.45 * -1 = 0.35.
    adv_both, _ = gae(rewards, values, next_values, terminated | truncated, truncated, 0.9, 0.5)
    torch.testing.assert_close(adv_both[:, 1], t64([0.35, -1.0, 1.7]))

    # lam = 0 leaves the one-step TD errors.
    adv0, _ = gae(rewards, values, next_values, terminated, truncated, gamma=0.9, lam=0.0)
    torch.testing.assert_close(adv0, t64([[1.4, 0.8], [1.0, 8.0], [4.6, 1.7]]))


def test_gae_lambda_one_is_discounted_return_minus_value() -> None:
    # No episode ends: next_values[t] = values[t+1], and the last row bootstraps from b.
    # Then A_t = sum_{k=t}^{T-1} gamma^(k-t) r_k + gamma^(T-t) b - V_t, summed directly here.
    g = torch.Generator().manual_seed(3)
    steps, envs, gamma = 7, 3, 0.97
    rewards = torch.randn(steps, envs, generator=g, dtype=F64)
    values = torch.randn(steps, envs, generator=g, dtype=F64)
    bootstrap = torch.randn(envs, generator=g, dtype=F64)
    next_values = torch.cat([values[1:], bootstrap[None]])
    none = torch.zeros(steps, envs, dtype=torch.bool)
    adv, ret = gae(rewards, values, next_values, none, none, gamma=gamma, lam=1.0)
    expected = torch.empty(steps, envs, dtype=F64)
    for t in range(steps):
        for n in range(envs):
            g_tn = sum(gamma ** (k - t) * float(rewards[k, n]) for k in range(t, steps))
            expected[t, n] = g_tn + gamma ** (steps - t) * float(bootstrap[n]) - values[t, n]
    torch.testing.assert_close(adv, expected)
    torch.testing.assert_close(ret, expected + values)


def test_gae_rejects_bad_inputs() -> None:
    x = torch.zeros(3, 2, dtype=F64)
    flags = torch.zeros(3, 2, dtype=torch.bool)
    with pytest.raises(ValueError, match='next_values'):
        gae(x, x, x[:2], flags, flags, 0.9, 0.9)
    with pytest.raises(ValueError, match='bool'):
        gae(x, x, x, flags.double(), flags, 0.9, 0.9)
    with pytest.raises(ValueError, match='gamma'):
        gae(x, x, x, flags, flags, 1.5, 0.9)


# --- the PPO losses ----------------------------------------------------------------------------


def test_clipped_surrogate_by_hand() -> None:
    # clip 0.2, so the ratio is clipped to [0.8, 1.2]; min(eta A, clip(eta) A) per sample:
    #   eta 1.1, A +2: 2.2 (inside)            eta 1.5, A +1: min(1.5, 1.2) = 1.2 (clipped)
    #   eta 0.5, A +1: min(0.5, 0.8) = 0.5     eta 1.5, A -1: min(-1.5, -1.2) = -1.5
    #   eta 0.5, A -1: min(-0.5, -0.8) = -0.8 (clipped)      eta 0.9, A -2: -1.8 (inside)
    # sum -0.2, loss = +0.2 / 6 = 0.0333333.
    # d loss / d logp_i = -eta_i A_i / 6 where the unclipped branch is the min, else 0:
    #   -2.2/6 = -0.3666667, 0, -0.5/6 = -0.0833333, +1.5/6 = 0.25, 0, +1.8/6 = 0.3.
    # clip fraction: 4 of 6 ratios are more than 0.2 from 1.
    # approx KL = mean((eta - 1) - ln eta): 0.1 - ln 1.1 = 0.0046898, 0.5 - ln 1.5 = 0.0945349
    #   (twice), -0.5 + ln 2 = 0.1931472 (twice), -0.1 - ln 0.9 = 0.0053605; mean 0.0975691.
    ratio = t64([1.1, 1.5, 0.5, 1.5, 0.5, 0.9])
    adv = t64([2, 1, 1, -1, -1, -2])
    logp_old = torch.full((6,), -1.0, dtype=F64)
    logp_new = (logp_old + ratio.log()).requires_grad_()
    loss, stats = ppo_policy_loss(logp_new, logp_old, adv, clip=0.2)
    assert float(loss.detach()) == pytest.approx(0.0333333, abs=1e-7)
    loss.backward()
    torch.testing.assert_close(
        logp_new.grad, t64([-0.3666667, 0, -0.0833333, 0.25, 0, 0.3]), atol=1e-7, rtol=0
    )
    assert float(stats.clip_fraction) == pytest.approx(4 / 6)
    assert float(stats.approx_kl) == pytest.approx(0.0975691, abs=1e-7)
    assert not stats.approx_kl.requires_grad


def test_value_loss_clipped_and_unclipped_by_hand() -> None:
    # clip 0.5, V_old = 1 everywhere.
    #   V 1.2, Re 2: (1.2-2)^2 = 0.64; clipped V 1.2, the same -> 0.64
    #   V 2.0, Re 3: 1.0; clipped V 1.5 -> 2.25 (the max: its gradient is 0, V is saturated)
    #   V 0.0, Re 2: 4.0; clipped V 0.5 -> 2.25 -> 4.0 (moving away: unclipped)
    #   V 2.0, Re 0: 4.0; clipped V 1.5 -> 2.25 -> 4.0
    # clipped: 0.5 * (0.64 + 2.25 + 4 + 4) / 4 = 1.36125; unclipped 0.5 * 9.64 / 4 = 1.205.
    # gradient (clipped) = 0.5 * 2 (V - Re) / 4 where the unclipped error wins:
    #   -0.2, 0, -0.5, 0.5.
    v_old = t64([1, 1, 1, 1])
    ret = t64([2, 3, 2, 0])
    v_new = t64([1.2, 2.0, 0.0, 2.0]).requires_grad_()
    loss = value_loss(v_new, v_old, ret, clip=0.5)
    assert float(loss.detach()) == pytest.approx(1.36125)
    loss.backward()
    torch.testing.assert_close(v_new.grad, t64([-0.2, 0.0, -0.5, 0.5]))
    assert float(value_loss(v_new, v_old, ret, clip=None).detach()) == pytest.approx(1.205)


def test_pair_log_prob_and_entropy_by_hand() -> None:
    # x probabilities (0.5, 0.25, 0.25), y (0.1, 0.9); action (1, 1): ln 0.25 + ln 0.9
    #   = -1.3862944 - 0.1053605 = -1.4916549.
    lx, ly = log_probs(0.5, 0.25, 0.25), log_probs(0.1, 0.9)
    logp = pair_log_prob(lx, ly, torch.tensor([1]), torch.tensor([1]))
    assert float(logp[0]) == pytest.approx(-1.4916549, abs=1e-7)
    # Entropy, row 0: H(0.5, 0.25, 0.25) = 0.5 ln 2 + 0.5 ln 4 = 1.5 ln 2; y = (1/2, 1/2, 0)
    #   (a -inf logit) gives ln 2: total 2.5 ln 2 = 1.7328680.
    # Row 1: x uniform over 3 (logits shifted by +7: no effect) gives ln 3; y a point mass, 0.
    inf = float('-inf')
    logits_x = torch.cat([lx, t64([[7.0, 7.0, 7.0]])])
    logits_y = t64([[0.0, 0.0, inf], [0.0, inf, inf]])
    torch.testing.assert_close(pair_entropy(logits_x, logits_y), t64([2.5 * LN2, LN3]))
    with pytest.raises(ValueError, match='outside'):
        pair_log_prob(lx, ly, torch.tensor([3]), torch.tensor([0]))


# --- KL to the reference and the adaptive controller ------------------------------------------


def test_kl_to_reference_by_hand() -> None:
    # pi: x (0.5, 0.5), y (0.5, 0.5); pi_ref: x (0.25, 0.75), y (0.5, 0.5).
    # Sampled actions (0, 0) and (1, 1); rho = pi_ref(a) / pi(a):
    #   rho_0 = 0.25 / 0.5 = 0.5 -> 0.5 - 1 - ln 0.5 = 0.1931472
    #   rho_1 = 0.75 / 0.5 = 1.5 -> 1.5 - 1 - ln 1.5 = 0.0945349;   mean 0.1438410
    # (the literal pi / pi_ref orientation would give rho 2 and 2/3, mean 0.1894923).
    # The exact KL(pi || pi_ref) = 0.5 ln(0.5/0.25) + 0.5 ln(0.5/0.75) = 0.5 ln(4/3)
    #   = 0.1438410 (y contributes 0): the two samples cover x evenly, so they hit it exactly.
    # Gradient: d/d logp_i = (1 - rho_i) / 2 = 0.25, -0.25; d logp / d logits_x = onehot - p:
    #   sample 0 (a_x = 0): 0.25 * (0.5, -0.5); sample 1 (a_x = 1): -0.25 * (-0.5, 0.5);
    #   both (0.125, -0.125): descending it moves pi_x toward the reference's 0.75 on x = 1.
    #   y has the same actions and weights, so the same per-sample gradient, although pi_y
    #   already is the reference: sample noise (here a_x = a_y); in expectation it is
    #   E[1 - rho_x] E[grad log pi_y] = 0, x and y being independent.
    logits_x = log_probs(0.5, 0.5).repeat(2, 1).requires_grad_()
    logits_y = log_probs(0.5, 0.5).repeat(2, 1).requires_grad_()
    ref_x, ref_y = log_probs(0.25, 0.75).repeat(2, 1), log_probs(0.5, 0.5).repeat(2, 1)
    a = torch.tensor([0, 1])
    d = kl_to_reference(logits_x, logits_y, ref_x, ref_y, a, a)
    assert float(d.detach()) == pytest.approx(0.1438410, abs=1e-7)
    d.backward()
    torch.testing.assert_close(logits_x.grad, t64([[0.125, -0.125], [0.125, -0.125]]))
    torch.testing.assert_close(logits_y.grad, t64([[0.125, -0.125], [0.125, -0.125]]))
    exact = categorical_pair_kl(logits_x.detach(), logits_y.detach(), ref_x, ref_y)
    torch.testing.assert_close(exact, t64([0.1438410, 0.1438410]), atol=1e-7, rtol=0)
    # k3 itself, with the sampler in the denominator: the same numbers.
    assert float(k3_kl(t64([0.5, 1.5]).log(), t64([0.0, 0.0]))) == pytest.approx(
        0.1438410, abs=1e-7
    )


def test_kl_to_reference_estimates_the_exact_kl_on_policy() -> None:
    # Monte Carlo: actions drawn from pi, the k3 mean converges to KL(pi || pi_ref).
    g = torch.Generator().manual_seed(0)
    n = 200_000
    lx, ly = t64([[1.0, 0.0, -1.0, 0.5]]), t64([[0.3, -0.2, 0.0]])
    rx, ry = t64([[0.0, 0.4, 0.1, -0.6]]), t64([[-0.5, 0.2, 0.6]])
    ax = torch.multinomial(lx.softmax(-1)[0], n, replacement=True, generator=g)
    ay = torch.multinomial(ly.softmax(-1)[0], n, replacement=True, generator=g)
    est = kl_to_reference(
        lx.expand(n, -1), ly.expand(n, -1), rx.expand(n, -1), ry.expand(n, -1), ax, ay
    )
    exact = float(categorical_pair_kl(lx, ly, rx, ry)[0])
    assert exact > 0.1
    assert float(est) == pytest.approx(exact, rel=0.03)


def test_k3_gradient_explodes_where_the_exact_kls_stays_bounded() -> None:
    # The policy has moved off the action the reference favours: pi(a) = e^-10 / Z,
    # pi_ref(a) ~ 1. k3's gradient in log pi(a) is 1 - rho, rho = pi_ref(a) / pi(a) ~ e^10
    # (5e4 here); the exact KL's gradient in the logits is pi (log pi - log pi_ref - KL),
    # bounded by the log ratio (a few 1e-4 here). RLConfig.kl_estimator='exact' uses it.
    lx = t64([[-10.0, 0.0, 0.0]]).requires_grad_()
    ly = t64([[0.0, 0.0]]).requires_grad_()
    rx, ry = t64([[10.0, 0.0, 0.0]]), t64([[0.0, 0.0]])
    a = torch.tensor([0])
    kl_to_reference(lx, ly, rx, ry, a, a).backward()
    k3_grad = float(lx.grad.norm())
    lx.grad = None
    categorical_pair_kl(lx, ly, rx, ry).sum().backward()
    exact_grad = float(lx.grad.norm())
    assert k3_grad > 1e4 and exact_grad < 1.0


def test_adaptive_kappa_three_cases_and_cap() -> None:
    # kappa_base 0.5, D_target 0.04: below 0.02 -> 0.8 * 0.5 = 0.4; in [0.02, 0.04] -> 0.5;
    # above: 0.5 (1 + 2 delta), delta = (D - 0.04) / 0.04: D 0.06 -> delta 0.5 -> 1.0;
    # D 0.2 -> delta 4 -> 4.5; D 0.3 -> delta 6.5 -> 7.0, capped at 10 * 0.5 = 5.0.
    cfg = KLConfig()
    cases = {0.0: 0.4, 0.01: 0.4, 0.02: 0.5, 0.03: 0.5, 0.04: 0.5, 0.06: 1.0, 0.2: 4.5, 0.3: 5.0}
    for d_ema, kappa in cases.items():
        assert adaptive_kappa(d_ema, cfg) == pytest.approx(kappa), d_ema
    assert adaptive_kappa(0.3, KLConfig(max_factor=20.0)) == pytest.approx(7.0)


def test_adaptive_kl_ema_updates_by_hand() -> None:
    # alpha 0.9 from 0: update(0.1) -> 0.01 (kappa 0.4); update(0.1) -> 0.009 + 0.01 = 0.019
    # (0.4); update(0.5) -> 0.0171 + 0.05 = 0.0671, delta 0.6775, kappa 0.5 * 2.355 = 1.1775.
    ctl = AdaptiveKL()
    assert ctl.update(0.1) == pytest.approx(0.4)
    assert ctl.d_ema == pytest.approx(0.01)
    assert ctl.update(torch.tensor(0.1)) == pytest.approx(0.4)
    assert ctl.d_ema == pytest.approx(0.019)
    assert ctl.update(0.5) == pytest.approx(1.1775)
    assert ctl.d_ema == pytest.approx(0.0671)
    fresh = AdaptiveKL()
    fresh.load_state_dict(ctl.state_dict())
    assert (fresh.d_ema, fresh.num_updates, fresh.kappa) == (ctl.d_ema, 3, ctl.kappa)


@pytest.mark.parametrize(
    ('d_ema_prev', 'd_batch', 'loss', 'grad', 'kappa'),
    [
        # D_EMA = 0.9 * 0.02 + 0.1 * 0.2 = 0.038 (between half and the target: kappa 0.5);
        # Delta = 0.038 - 0.02 = 0.018; L = 0.5 (0.036 + 0.5 * 0.000324) = 0.018081;
        # dL/dd = 0.1 * 0.5 * (2 + 0.018) = 0.1009.
        (0.02, 0.2, 0.018081, 0.1009, 0.5),
        # D_EMA = 0.045 + 0.014 = 0.059 > target: delta 0.475, kappa 0.5 * 1.95 = 0.975;
        # Delta 0.039; L = 0.975 (0.078 + 0.5 * 0.001521) = 0.0767914875;
        # dL/dd = 0.1 * 0.975 * 2.039 = 0.1988025.
        (0.05, 0.14, 0.0767914875, 0.1988025, 0.975),
        # D_EMA = 0.3, kappa capped at 5; Delta 0.28; L = 5 (0.56 + 0.0392) = 2.996;
        # dL/dd = 0.1 * 5 * 2.28 = 1.14.
        (0.3, 0.3, 2.996, 1.14, 5.0),
        # D_EMA = 0.015: above 0.25 D_target (0.01) but below 0.5 D_target, Delta = 0: L = 0.
        (0.0, 0.15, 0.0, 0.0, 0.4),
        # D_EMA = 0.005 < 0.25 D_target: L = 0.
        (0.0, 0.05, 0.0, 0.0, 0.4),
    ],
)
def test_kl_penalty_value_and_gradient_by_hand(
    d_ema_prev: float, d_batch: float, loss: float, grad: float, kappa: float
) -> None:
    ctl = AdaptiveKL()
    ctl.load_state_dict({'d_ema': d_ema_prev, 'num_updates': 0})
    d = torch.tensor(d_batch, dtype=F64, requires_grad=True)
    term = ctl.penalty(d)
    assert float(term.loss.detach()) == pytest.approx(loss, abs=1e-10)
    assert term.kappa == pytest.approx(kappa)
    term.loss.backward()
    assert float(d.grad) == pytest.approx(grad, abs=1e-10)
    # penalty leaves the state alone; update commits the same D_EMA and kappa.
    assert ctl.d_ema == d_ema_prev
    assert ctl.update(d.detach()) == pytest.approx(term.kappa)
    assert ctl.d_ema == pytest.approx(term.d_ema)


def test_kl_penalty_gate_is_on_d_ema() -> None:
    # kl_penalty alone, with D_EMA as the input: 0.03 -> Delta 0.01, L = 1 (0.02 + 0.00005).
    d = torch.tensor(0.03, dtype=F64, requires_grad=True)
    out = kl_penalty(d, kappa=1.0, d_target=0.04)
    assert float(out.detach()) == pytest.approx(0.02005)
    out.backward()
    assert float(d.grad) == pytest.approx(2.01)  # 2 + Delta


def test_early_stop_at_one_and_a_half_targets() -> None:
    ctl = AdaptiveKL()  # 1.5 * 0.04 = 0.06
    assert not ctl.should_stop(0.059)
    assert ctl.should_stop(torch.tensor(0.061))
    assert not AdaptiveKL(KLConfig(early_stop_factor=None)).should_stop(10.0)


def test_kl_config_validation() -> None:
    with pytest.raises(ValueError, match='alpha'):
        KLConfig(alpha=1.0)
    with pytest.raises(ValueError, match='d_target'):
        KLConfig(d_target=0.0)
    with pytest.raises(ValueError, match='max_factor'):
        KLConfig(max_factor=0.5)


# --- the probing reward ------------------------------------------------------------------------


def test_probe_term_mean_and_shaped_rewards_by_hand() -> None:
    # returns [[1, 5, 3], [-2, -1, -4]]: max 5, -1; mean 3, -7/3.
    # Mask [[T, F, T], [F, F, F]]: max 3 (the 5 is masked), 0 (nothing valid); mean 2, 0.
    returns = t64([[1, 5, 3], [-2, -1, -4]])
    mask = torch.tensor([[True, False, True], [False, False, False]])
    torch.testing.assert_close(probe_term(returns), t64([5, -1]))
    torch.testing.assert_close(probe_term(returns, mask), t64([3, 0]))
    torch.testing.assert_close(probe_mean(returns), t64([3, -7 / 3]))
    torch.testing.assert_close(probe_mean(returns, mask), t64([2, 0]))
    # Paper, w_env 1, w_probe 0.5, r_env (1, 0.5): 1 + 2.5 = 3.5; 0.5 - 0.5 = 0.
    r_env = t64([1.0, 0.5])
    torch.testing.assert_close(shaped_reward(r_env, probe_term(returns), 1.0, 0.5), t64([3.5, 0]))
    torch.testing.assert_close(probe_reward(r_env, returns, ProbeRewardConfig()), t64([3.5, 0]))
    # Release: + 0.2 * mean: 3.5 + 0.6 = 4.1; 0 - 0.4666667.
    release = ProbeRewardConfig(variant='release')
    torch.testing.assert_close(probe_reward(r_env, returns, release), t64([4.1, -7 / 15]))
    # With the mask, release: 1 + 1.5 + 0.4 = 2.9; 0.5 + 0 + 0 = 0.5.
    torch.testing.assert_close(probe_reward(r_env, returns, release, mask), t64([2.9, 0.5]))


def test_potential_shaping_by_hand() -> None:
    # gamma 0.5: (0.5 * 4 - 2, ended: 0 - 1, 0.5 * 9 - 3) = (0, -1, 1.5).
    f = potential_shaping(t64([2, 1, 3]), t64([4, 5, 9]), torch.tensor([False, True, False]), 0.5)
    torch.testing.assert_close(f, t64([0.0, -1.0, 1.5]))
    # An episode with Phi(s_0..s_2) = 3, 5, 2 that terminates after its third transition,
    # gamma 0.9: F = (4.5 - 3, 1.8 - 5, 0 - 2) = (1.5, -3.2, -2); discounted sum
    # 1.5 - 2.88 - 1.62 = -3 = -Phi(s_0), whatever the path.
    phi, nxt = t64([3, 5, 2]), t64([5, 2, 7])
    ended = torch.tensor([False, False, True])
    f = potential_shaping(phi, nxt, ended, 0.9)
    torch.testing.assert_close(f, t64([1.5, -3.2, -2.0]))
    torch.testing.assert_close((f * t64([1, 0.9, 0.81])).sum(), torch.tensor(-3.0, dtype=F64))
    # Phi is the probe term: the max over K (5 and -1) ...
    returns = t64([[1, 5, 3], [-2, -1, -4]])
    torch.testing.assert_close(probe_potential(returns, ProbeRewardConfig()), t64([5, -1]))
    # ... renormalised to the full horizon where asked: steps_left 2 of H = 6, gamma 0.9:
    # (1 - 0.9^6) / 0.1 / 1.9 = 2.466100; 5 * that = 12.330500.
    cut = ProbeRewardConfig(renormalise_time_limit=True)
    torch.testing.assert_close(
        probe_potential(returns, cut, torch.tensor([2, 6])),
        t64([12.3305, -1.0]),
        atol=1e-4,
        rtol=0,
    )
    with pytest.raises(ValueError, match='steps_left < 1'):
        probe_potential(returns, cut, torch.tensor([0, 6]))
    with pytest.raises(ValueError, match='same'):
        potential_shaping(t64([1, 2]), t64([1]), torch.tensor([False, False]), 0.9)
    with pytest.raises(ValueError, match='bool'):
        potential_shaping(t64([1]), t64([1]), torch.tensor([0]), 0.9)
    with pytest.raises(ValueError, match='gamma'):
        potential_shaping(t64([1]), t64([1]), torch.tensor([False]), 1.5)
    with pytest.raises(ValueError, match="'potential' needs the previous"):
        probe_reward(t64([1, 0]), returns, ProbeRewardConfig(variant='potential'))


def test_probe_horizon_mask_and_scale_by_hand() -> None:
    # H = 4: step h counts iff h < steps_left.
    assert probe_horizon_mask(2, 4).tolist() == [True, True, False, False]
    mask = probe_horizon_mask(torch.tensor([6, 3, 1, 4]), 4)
    assert mask.tolist() == [
        [True] * 4,
        [True, True, True, False],
        [True, False, False, False],
        [True] * 4,
    ]
    # gamma 0.5: full mass 1 + 0.5 + 0.25 + 0.125 = 1.875; L = 3: 1.75 -> 1.0714286;
    # L = 1: 1 -> 1.875; L >= 4: 1.
    torch.testing.assert_close(
        probe_horizon_scale(mask, 0.5), t64([1.0, 1.875 / 1.75, 1.875, 1.0])
    )
    with pytest.raises(ValueError, match='steps_left >= 1'):
        probe_horizon_scale(probe_horizon_mask(torch.tensor([2, 0]), 4), 0.5)


def test_probe_near_the_time_limit_does_not_shrink() -> None:
    # Reward 1 per step, gamma 0.5, H = 4. With 3 steps left the sim's probe sums
    # 1 + 0.5 + 0.25 = 1.75 (the 4th step is past the limit); a second candidate earned half
    # that, 0.875. Renormalised: 1.875 and 0.9375, the full horizon's 1.875 for the first.
    # Env 1 has the whole horizon (10 steps left): 1.875 stays. Env 2 is at the limit
    # (0 steps left) and masked out: probe term 0. r_env 0, w_probe 1.
    cfg = ProbeRewardConfig(w_probe=1.0, horizon=4, gamma=0.5, renormalise_time_limit=True)
    returns = t64([[1.75, 0.875], [1.875, 1.0], [0.0, 0.0]])
    mask = torch.tensor([[True, True], [True, True], [False, False]])
    steps_left = torch.tensor([3, 10, 0])
    out = probe_reward(torch.zeros(3, dtype=F64), returns, cfg, mask, steps_left)
    torch.testing.assert_close(out, t64([1.875, 1.875, 0.0]))
    # Without renormalising, the near-limit probe shrinks to 1.75.
    off = ProbeRewardConfig(w_probe=1.0, horizon=4, gamma=0.5, renormalise_time_limit=False)
    out_off = probe_reward(torch.zeros(3, dtype=F64), returns, off, mask, steps_left)
    torch.testing.assert_close(out_off, t64([1.75, 1.875, 0.0]))
    with pytest.raises(ValueError, match='time limit'):
        probe_reward(torch.zeros(3, dtype=F64), returns, cfg, None, steps_left)


# --- PPOConfig ---------------------------------------------------------------------------------


def test_ppo_config_release_defaults_and_validation() -> None:
    cfg = PPOConfig()
    assert (
        cfg.learning_rate,
        cfg.clip,
        cfg.gamma,
        cfg.gae_lambda,
        cfg.epochs,
        cfg.minibatch_size,
    ) == (1e-5, 0.15, 0.99, 0.95, 2, 4)
    assert (cfg.batch_size, cfg.num_minibatches) == (32, 8)
    # Entropy coefficient 0.3 -> 0.1 linearly: 0.2 half way.
    assert cfg.ent_coef(0.0) == pytest.approx(0.3)
    assert cfg.ent_coef(0.5) == pytest.approx(0.2)
    assert cfg.ent_coef(1.0) == pytest.approx(0.1)
    with pytest.raises(ValueError, match='minibatch_size'):
        PPOConfig(minibatch_size=5)  # 32 samples
    with pytest.raises(ValueError, match='clip'):
        PPOConfig(clip=1.0)
    with pytest.raises(ValueError, match='value_clip'):
        PPOConfig(value_clip=0.0)
    with pytest.raises(ValueError, match="'paper', 'release' or 'potential'"):
        ProbeRewardConfig(variant='best')  # type: ignore[arg-type]
    assert math.isclose(PPOConfig(value_clip=None, num_envs=2, minibatch_size=16).batch_size, 16)


# --- value normalisation (PopArt) -------------------------------------------------------------


def test_return_norm_statistics_by_hand() -> None:
    """beta 0.5: after batches with (E[x], E[x^2]) = (2, 8) then (4, 20), the debiased
    moments are (2, 8) and ((0.25 * 2 + 0.5 * 4) / 0.75, (0.25 * 8 + 0.5 * 20) / 0.75)
    = (10 / 3, 16)."""
    norm, layer = ReturnNorm(beta=0.5), torch.nn.Linear(3, 1)
    norm.update(2.0, 8.0, layer)
    assert (norm.mean, norm.std) == (2.0, 2.0)
    norm.update(4.0, 20.0, layer)
    assert norm.mean == pytest.approx(10 / 3)
    assert norm.std == pytest.approx(math.sqrt(16 - (10 / 3) ** 2))
    assert torch.equal(norm.normalise(t64([norm.mean + norm.std])), t64([1.0]))
    norm.update(5.0, 25.0, layer)  # zero variance on its own: the floor holds sigma > 0
    assert norm.std >= norm.min_std
    state = norm.state_dict()
    other = ReturnNorm(beta=0.5)
    other.load_state_dict(state)
    assert other.state_dict() == state


def test_return_norm_keeps_every_value_when_the_statistics_move() -> None:
    """PopArt: the denormalised outputs of the rescaled layer equal the old ones."""
    gen = torch.Generator().manual_seed(0)
    layer = torch.nn.Linear(8, 1).double()
    h = torch.randn(64, 8, generator=gen, dtype=F64)
    norm = ReturnNorm(beta=0.9)
    for mean, second in ((30.0, 1000.0), (-5.0, 400.0), (80.0, 6500.0)):
        with torch.no_grad():
            before = norm.denormalise(layer(h))
        norm.update(mean, second, layer)
        with torch.no_grad():
            after = norm.denormalise(layer(h))
        torch.testing.assert_close(after, before, rtol=1e-12, atol=1e-10)
    assert norm.mean > 0 and norm.std > 1.0  # it did move


def test_return_norm_rejects_bad_settings() -> None:
    for kwargs in ({'beta': 1.0}, {'beta': -0.1}, {'min_std': 0.0}):
        with pytest.raises(ValueError, match='ReturnNorm'):
            ReturnNorm(**kwargs)
    with pytest.raises(ValueError, match='finite'):
        ReturnNorm().update(math.nan, 1.0, torch.nn.Linear(2, 1))
