"""OT-guided flow matching with classifier-free guidance (the paper's trajectory head).

Separated as in facebookresearch/flow_matching and torchcfm: the path (`linear_path_sample`,
`ot_path_sample`), the coupling (`sinkhorn_log`, `ot_coupling`), the solver (`integrate`,
fixed-step Euler / midpoint), guidance (`cfg_combine`, `drop_condition`) and the model
(`VelocityNet.forward(x_t, t, cond)`); the loss (`ot_velocity_loss`) is a few lines.

The paper's equations, as implemented:
- Coupling: pi* from entropic OT with cost C_ij = ||tau0_i - tau1_j||^2 (we use the mean
  over the 6 points of the squared point distance, [m^2]), solved by log-domain Sinkhorn
  with a fixed number of iterations, batched over a leading dim. P = diag(u) K diag(v),
  K = exp(-C / eps_1), i.e. P_ij = a_i b_j exp((f_i + g_j - C_ij) / eps_1) with the dual
  potentials f = eps log(u / a), g = eps log(v / b). (The paper writes "+ eps_1 H(pi)";
  the usual entropic sign, minimising <P, C> - eps H(P), is what its P* form implies.)
- Interpolation: tau_t^(i) = sum_j P_ij / a_i [(1 - t) tau0_i + t tau1_j], a_i = sum_j P_ij.
- Velocity target: nu_t^(i) = sum_j w_j^(i) (tau1_j - tau0_i), w_j^(i) = P_ij / a_i.
- Loss: L_v = E_t [sum_i w_i ||V(tau_t^(i), t) - nu^(i)||^2], w_i = a_i / sum_k a_k
  (the normalised marginal weight); the squared norm is averaged over the 12 coordinates.

The coupling choice (the paper can be read both ways):
- Across the batch (OT-CFM style: B sources, B targets) would pair scene i's modes with
  scene j's expert trajectory, and the velocity field, which is conditioned on scene i,
  would be regressed towards another scene's future: wrong for a conditional model.
  So the coupling is PER SAMPLE: sources = the M k-means centres (a_i = 1 / M), targets =
  that sample's ground truth (one, b = 1; `ot_coupling` accepts several per sample).
- Balanced Sinkhorn with uniform source marginals forces a_i = sum_j P_ij = 1 / M, so
  w_i = 1 / M is constant and, with one target, every mode would be transported to the
  ground truth with equal weight (all modes collapse onto the expert, no multi-modality).
  The paper cites unbalanced Sinkhorn (Pham et al. 2020), and its loss text asks for "a
  heavier emphasis on well-coupled mode pairs": we relax the SOURCE marginal with a KL
  penalty rho (target marginal kept hard; `sinkhorn_rho`). Then P_i is proportional to
  a_i exp(-C_i / (eps + rho)) and w_i = softmax_i(-C_i / (eps + rho)): a soft
  winner-take-all over modes whose temperature is eps + rho [m^2]. rho -> infinity
  recovers the balanced (constant-weight) case, eps + rho -> 0 a hard winner-take-all.
  Defaults eps = 0.5, rho = 1.5: a mode 1 m (RMS) off the expert outweighs one 2 m off by
  exp(3 / 2) = 4.5.
  Tests check this closed form, the balanced 2x2 case by hand, and POT on random problems.

Sampling starts at the cluster centres (t = 0) and integrates V to t = 1 with a fixed
number of steps. Guidance: V = V(x, t, null) + s (V(x, t, cond) - V(x, t, null)); s = 0 is
unconditional, s = 1 conditional, s > 1 extrapolates (NOTES: 2.0 at inference, 1.0 in
rollouts). In training the condition is replaced by a learned null condition with
probability `cond_dropout` per sample.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor, nn

from gsdrive_policy.core.fusion import DecoderLayer

VelocityFn = Callable[[Tensor, Tensor], Tensor]


class PathSample(NamedTuple):
    """A point on a probability path.

    Attributes:
        t: [...] interpolation times in [0, 1].
        x_t: [..., *S] positions at t.
        dx_t: [..., *S] velocity targets at t.
    """

    t: Tensor
    x_t: Tensor
    dx_t: Tensor


class SinkhornResult(NamedTuple):
    """Entropic OT plan and its dual potentials.

    Attributes:
        plan: [B, n, m] transport plan P.
        log_plan: [B, n, m] log P (finite where P underflows to 0).
        f: [B, n] source potential (eps log(u / a)).
        g: [B, m] target potential (eps log(v / b)).
    """

    plan: Tensor
    log_plan: Tensor
    f: Tensor
    g: Tensor


class OTTargets(NamedTuple):
    """Everything the OT-weighted velocity loss needs, per sample and source.

    Attributes:
        t: [B, n] interpolation times.
        x_t: [B, n, *S] OT-guided interpolants tau_t^(i).
        velocity: [B, n, *S] velocity targets nu^(i).
        weights: [B, n] normalised marginal weights w_i (sum to 1 over i).
        plan: [B, n, m] the coupling P*.
    """

    t: Tensor
    x_t: Tensor
    velocity: Tensor
    weights: Tensor
    plan: Tensor


def _expand_t(t: Tensor, x: Tensor) -> Tensor:
    return t.reshape(t.shape + (1,) * (x.ndim - t.ndim))


def linear_path_sample(x0: Tensor, x1: Tensor, t: Tensor) -> PathSample:
    """The straight conditional path x_t = (1 - t) x0 + t x1 with velocity x1 - x0.

    Args:
        x0: [..., *S] sources.
        x1: [..., *S] targets (same shape).
        t: [...] times (the leading dims of x0).

    Returns:
        PathSample(t, x_t, dx_t).
    """
    if x0.shape != x1.shape:
        raise ValueError(f'x0 {list(x0.shape)} and x1 {list(x1.shape)} must match')
    te = _expand_t(t, x0)
    return PathSample(t, (1 - te) * x0 + te * x1, x1 - x0)


def squared_cost(x0: Tensor, x1: Tensor) -> Tensor:
    """Mean squared point distance between trajectory sets.

    Args:
        x0: [B, n, T, 2] sources.
        x1: [B, m, T, 2] targets.

    Returns:
        [B, n, m] C_ij = mean_k ||x0_ik - x1_jk||^2 [m^2].
    """
    if x0.ndim != 4 or x1.ndim != 4 or x0.shape[0] != x1.shape[0] or x0.shape[2:] != x1.shape[2:]:
        raise ValueError(
            f'cost needs [B, n, T, 2] and [B, m, T, 2], got {list(x0.shape)} and {list(x1.shape)}'
        )
    diff = x0.unsqueeze(2) - x1.unsqueeze(1)  # [B, n, m, T, 2]
    return diff.square().sum(-1).mean(-1)


def sinkhorn_log(
    cost: Tensor,
    a: Tensor,
    b: Tensor,
    eps: float,
    iters: int,
    rho_a: float | None = None,
    rho_b: float | None = None,
) -> SinkhornResult:
    """Entropic (optionally unbalanced) OT by log-domain Sinkhorn, fixed iterations, batched.

    Solves min_P <P, C> + eps KL(P | a b^T) + rho_a KL(P 1 | a) + rho_b KL(P^T 1 | b); a
    None rho is a hard marginal (balanced when both are None; the plan then equals the
    paper's diag(u) K diag(v)). Updates (Chizat et al. 2018), lambda = rho / (rho + eps):
    f = -lambda_a eps LSE_j(log b_j + (g_j - C_ij) / eps), then the same for g.

    Args:
        cost: [B, n, m] costs.
        a: [B, n] positive source marginal.
        b: [B, m] positive target marginal.
        eps: Entropic regulariser (> 0), same unit as cost.
        iters: Number of (f, g) update pairs.
        rho_a, rho_b: KL relaxations of the marginals, or None (hard).

    Returns:
        SinkhornResult(plan [B, n, m], f [B, n], g [B, m]).
    """
    if cost.ndim != 3 or a.shape != cost.shape[:2] or b.shape != (cost.shape[0], cost.shape[2]):
        raise ValueError(
            f'sinkhorn needs cost [B, n, m], a [B, n], b [B, m]; got '
            f'{list(cost.shape)}, {list(a.shape)}, {list(b.shape)}'
        )
    if not eps > 0 or iters < 1:
        raise ValueError(f'sinkhorn needs eps > 0 and iters >= 1, got {eps}, {iters}')
    lam_a = 1.0 if rho_a is None else rho_a / (rho_a + eps)
    lam_b = 1.0 if rho_b is None else rho_b / (rho_b + eps)
    log_a, log_b = a.log(), b.log()
    f = torch.zeros_like(a)
    g = torch.zeros_like(b)
    for _ in range(iters):
        f = (
            -lam_a
            * eps
            * torch.logsumexp(log_b.unsqueeze(1) + (g.unsqueeze(1) - cost) / eps, dim=2)
        )
        g = (
            -lam_b
            * eps
            * torch.logsumexp(log_a.unsqueeze(2) + (f.unsqueeze(2) - cost) / eps, dim=1)
        )
    log_plan = (
        log_a.unsqueeze(2) + log_b.unsqueeze(1) + (f.unsqueeze(2) + g.unsqueeze(1) - cost) / eps
    )
    return SinkhornResult(log_plan.exp(), log_plan, f, g)


def ot_coupling(x0: Tensor, x1: Tensor, eps: float, iters: int, rho: float | None) -> Tensor:
    """Per-sample coupling of the M mode sources to the sample's targets.

    Uniform marginals a = 1 / n, b = 1 / m; the source marginal is KL-relaxed by rho (None
    = balanced, which makes the weights w_i constant), the target marginal is hard.

    Args:
        x0: [B, n, T, 2] sources (the cluster centres, expanded over the batch).
        x1: [B, m, T, 2] targets (the ground truth; m = 1 in IL).
        eps: Entropic regulariser [m^2].
        iters: Fixed Sinkhorn iterations.
        rho: Source-marginal relaxation [m^2], or None.

    Returns:
        [B, n, m] log P* (log domain: a far mode's mass may underflow in float32).
    """
    cost = squared_cost(x0, x1)
    bsz, n, m = cost.shape
    a = cost.new_full((bsz, n), 1.0 / n)
    b = cost.new_full((bsz, m), 1.0 / m)
    return sinkhorn_log(cost, a, b, eps, iters, rho_a=rho, rho_b=None).log_plan


def ot_path_sample(x0: Tensor, x1: Tensor, log_plan: Tensor, t: Tensor) -> OTTargets:
    """OT-guided interpolation, velocity target and marginal weights (the paper's equations).

    The ratios P_ij / a_i and a_i / sum_k a_k are softmaxes of log P (over j, resp. of
    logsumexp_j log P over i), so a mode whose mass underflows still gets a finite
    conditional w_j^(i) (and a zero weight w_i).

    Args:
        x0: [B, n, *S] sources tau0_i.
        x1: [B, m, *S] targets tau1_j.
        log_plan: [B, n, m] log of the coupling P*.
        t: [B, n] interpolation times t^v.

    Returns:
        OTTargets(t, x_t [B, n, *S], velocity [B, n, *S], weights [B, n], plan).
    """
    bsz, n, m = log_plan.shape
    if x0.shape[:2] != (bsz, n) or x1.shape[:2] != (bsz, m) or x0.shape[2:] != x1.shape[2:]:
        raise ValueError(
            f'plan {list(log_plan.shape)} does not match x0 {list(x0.shape)} and '
            f'x1 {list(x1.shape)}'
        )
    if t.shape != (bsz, n):
        raise ValueError(f't must be [{bsz}, {n}], got {list(t.shape)}')
    log_a = torch.logsumexp(log_plan, dim=2)  # [B, n] log a_i
    cond = (log_plan - log_a.unsqueeze(2)).exp()  # [B, n, m] w_j^(i) = P_ij / a_i
    te = _expand_t(t, x0).unsqueeze(2)  # [B, n, 1, 1...]
    pairs = (1 - te) * x0.unsqueeze(2) + te * x1.unsqueeze(1)  # [B, n, m, *S]
    w = _expand_t(cond, pairs)
    x_t = (w * pairs).sum(dim=2)  # [B, n, *S]
    velocity = (w * (x1.unsqueeze(1) - x0.unsqueeze(2))).sum(dim=2)  # [B, n, *S]
    weights = log_a.softmax(dim=1)  # [B, n] w_i = a_i / sum_k a_k
    return OTTargets(t, x_t, velocity, weights, log_plan.exp())


def ot_velocity_loss(v_pred: Tensor, v_target: Tensor, weights: Tensor) -> Tensor:
    """L_v = mean over samples of sum_i w_i ||V_i - nu_i||^2 (norm averaged over coords).

    Args:
        v_pred: [B, n, *S] predicted velocities.
        v_target: [B, n, *S] targets nu^(i).
        weights: [B, n] w_i.

    Returns:
        [] scalar loss.
    """
    if v_pred.shape != v_target.shape or weights.shape != v_pred.shape[:2]:
        raise ValueError(
            f'velocity loss shapes: pred {list(v_pred.shape)}, target '
            f'{list(v_target.shape)}, weights {list(weights.shape)}'
        )
    per = (v_pred - v_target).square().flatten(2).mean(-1)  # [B, n]
    return (weights * per).sum(dim=1).mean()


def uniform_times(
    shape: tuple[int, ...], generator: torch.Generator, device: torch.device | str
) -> Tensor:
    """t ~ U[0, 1] drawn with `generator` (on its own device), then moved to `device`."""
    return torch.rand(shape, generator=generator, device=generator.device).to(device)


def drop_condition(
    cond: Tensor, null_cond: Tensor, p: float, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """Replace each sample's condition by the null condition with probability p (CFG).

    Args:
        cond: [B, Q, d] fused queries.
        null_cond: [Q, d] learned null condition.
        p: Drop probability.
        generator: Source of the Bernoulli draws.

    Returns:
        ([B, Q, d] conditions, [B] bool, True = dropped).
    """
    dropped = uniform_times((cond.shape[0],), generator, cond.device) < p
    out = torch.where(dropped.view(-1, 1, 1), null_cond.unsqueeze(0).to(cond.dtype), cond)
    return out, dropped


def cfg_combine(v_cond: Tensor, v_uncond: Tensor, scale: float | Tensor) -> Tensor:
    """Classifier-free guidance: v_uncond + s (v_cond - v_uncond).

    Args:
        v_cond: [B, ...] conditional velocity.
        v_uncond: [B, ...] unconditional velocity.
        scale: Guidance scale s (float, or [B] per sample).

    Returns:
        [B, ...] guided velocity.
    """
    if isinstance(scale, Tensor):
        scale = _expand_t(scale.to(v_cond.dtype), v_cond)
    return v_uncond + scale * (v_cond - v_uncond)


def integrate(velocity: VelocityFn, x0: Tensor, steps: int, solver: str = 'midpoint') -> Tensor:
    """Integrate dx/dt = velocity(x, t) from t = 0 to 1 with fixed steps.

    Args:
        velocity: (x [B, n, *S], t [B, 1]) -> [B, n, *S]; t is one time per sample, the
            same for its n rows (a velocity net then embeds it once, not n times).
        x0: [B, n, *S] start (the cluster centres).
        steps: Number of steps (Euler: `steps` evaluations; midpoint: 2 `steps`).
        solver: 'euler' or 'midpoint'.

    Returns:
        [B, n, *S] x at t = 1.
    """
    if steps < 1 or solver not in ('euler', 'midpoint'):
        raise ValueError(f'integrate needs steps >= 1 and euler|midpoint, got {steps}, {solver!r}')
    h = 1.0 / steps
    x = x0
    tshape = (x0.shape[0], 1)
    for k in range(steps):
        t = x0.new_full(tshape, k * h)
        if solver == 'euler':
            x = x + h * velocity(x, t)
        else:
            x_mid = x + 0.5 * h * velocity(x, t)
            x = x + h * velocity(x_mid, t + 0.5 * h)
    return x


def time_embedding(t: Tensor, dim: int) -> Tensor:
    """Sinusoidal embedding of t in [0, 1]: [...] -> [..., dim]."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(1000.0) * torch.arange(half, device=t.device, dtype=t.dtype) / half
    )
    angles = 1000.0 * t.unsqueeze(-1) * freqs
    emb = torch.cat([angles.sin(), angles.cos()], dim=-1)
    return emb if dim % 2 == 0 else torch.cat([emb, emb.new_zeros(*emb.shape[:-1], 1)], -1)


class VelocityNet(nn.Module):
    """V_theta(x_t, t, cond): per-mode tokens attending to the fused queries.

    Each mode's token embeds its current trajectory (divided by traj_scale_m), the time t and
    a learned mode embedding (the mode index is part of the condition: paths from different
    centres may cross). Layers: self-attention among the modes, cross-attention to the
    condition [B, Q, d], FFN. The output layer starts at zero.
    """

    def __init__(
        self,
        num_modes: int,
        num_points: int,
        d_model: int,
        num_layers: int,
        num_heads: int,
        num_queries: int,
        traj_scale_m: float,
    ) -> None:
        super().__init__()
        self.d_model = d_model
        self.traj_scale_m = traj_scale_m
        self.inp = nn.Linear(2 * num_points, d_model)
        self.time = nn.Sequential(
            nn.Linear(d_model, d_model), nn.SiLU(), nn.Linear(d_model, d_model)
        )
        self.mode = nn.Parameter(0.02 * torch.randn(num_modes, d_model))
        self.layers = nn.ModuleList(DecoderLayer(d_model, num_heads, 4) for _ in range(num_layers))
        self.norm = nn.LayerNorm(d_model)
        self.out = nn.Linear(d_model, 2 * num_points)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.null_cond = nn.Parameter(0.02 * torch.randn(num_queries, d_model))

    def forward(self, x_t: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        """Velocity of every mode.

        Args:
            x_t: [B, M, T, 2] trajectories at time t [m].
            t: [B, M] times, or [B, 1]: one time for all of a sample's modes (the ODE's),
                embedded once per sample.
            cond: [B, Q, d] condition (fused queries, or the null condition).

        Returns:
            [B, M, T, 2] velocities [m per unit t].
        """
        bsz, m = x_t.shape[:2]
        if m != self.mode.shape[0] or t.shape not in ((bsz, m), (bsz, 1)):
            raise ValueError(
                f'velocity net expects [B, {self.mode.shape[0]}, T, 2] and t '
                f'[B, M] or [B, 1]; got {list(x_t.shape)} and {list(t.shape)}'
            )
        h = self.inp(x_t.flatten(2) / self.traj_scale_m)
        h = h + self.time(time_embedding(t, self.d_model)) + self.mode
        for layer in self.layers:
            h = layer(h, cond)
        v = self.out(self.norm(h)) * self.traj_scale_m
        return v.view_as(x_t)

    def guided(self, x_t: Tensor, t: Tensor, cond: Tensor, scale: float | Tensor) -> Tensor:
        """CFG velocity; one batched call when both branches are needed.

        Args:
            x_t: [B, M, T, 2] trajectories.
            t: [B, M] or [B, 1] times (as `forward`).
            cond: [B, Q, d] condition.
            scale: Guidance scale (float, or [B]); 1 skips the null branch, 0 the
                conditional one.

        Returns:
            [B, M, T, 2] guided velocities.
        """
        null = self.null_cond.unsqueeze(0).expand_as(cond)
        if not isinstance(scale, Tensor):
            if scale == 1.0:
                return self(x_t, t, cond)
            if scale == 0.0:
                return self(x_t, t, null)
        v = self(torch.cat([x_t, x_t]), torch.cat([t, t]), torch.cat([cond, null]))
        v_cond, v_uncond = v.chunk(2)
        return cfg_combine(v_cond, v_uncond, scale)
