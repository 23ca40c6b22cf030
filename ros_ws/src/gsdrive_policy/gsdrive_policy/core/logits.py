"""Action logits from trajectories (the paper's construction), the MLP heads and the mix.

For the point p_m = (x_m, y_m) of mode m that the action names (`action_point`, default the
next waypoint, 0.5 s ahead) and anchors a_n of the grid:
    s_(m, n) = exp(-|x_m - a_n| / (tau_s Delta_max))                 (per axis)
    log P(n | m) = log_softmax_n(s_(m, n) / 0.5)
    Logit(a_n) = log sum_m exp(log P(n | m) + log w_m)
    Logits = alpha_L Logit + (1 - alpha_L) Residual Logit            (as the formula writes)
w_m are the normalised mode weights (the mode classifier's sigmoid probabilities divided by
their sum), so Logit is itself a log-probability.

Choices the paper leaves open:
- Delta_max = the anchor range (x_max - x_min, y_max - y_min), so tau_s Delta_max is in
  units of the grid: with N anchors one spacing h = Delta_max / (N - 1). tau_s = 1 / 16
  (the default) is L = h / 2 for the paper's 9 anchors and a smooth 7.5-spacing kernel on
  the default 121-anchor x axis; `LogitsConfig.tau_s` None is L = h / 2 on any grid.
- Since s lies in (0, 1] and the temperature is 0.5, the logits span at most 2 nats: the
  nearest anchor can never exceed e^2 / (e^2 + N - 1) = 0.48 probability for N = 9 (a
  bound of the formula, not of tau_s). What tau_s controls is the margin between the
  nearest anchor and the runner-up, 2 (exp(-d1 / L) - exp(-d2 / L)) with L = tau_s
  Delta_max; it is largest near L = h / 2 for points a quarter spacing off an anchor. So
  tau_s = 1 / 16: margin 1.73 nats on an anchor, >= 0.76 nats within a quarter spacing;
  the argmax is always the nearest anchor (the kernel is monotone). Tests check all three.
- Points outside the grid are clamped to its range first (the action space is bounded):
  an expert beyond x_max still gets a sharp target on the edge anchor, not a flat one.
- The CE target (the paper's \\hat{Logits}) is this construction applied to the ground-truth
  trajectory as a single mode of weight 1; the CE is soft-target cross-entropy against
  softmax(\\hat{Logits}).
- The ablation baseline ('direct') replaces trajectory logits and residual with one MLP on
  the pooled fused queries: Logits = MLP(q).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsdrive_msgs_py.core import AnchorGrid
from gsdrive_msgs_py.core.anchors_torch import anchor_tensors
from gsdrive_policy.core.config import LogitsConfig


class AxisLogits(NamedTuple):
    """Logits over the anchors of both axes.

    Attributes:
        x: [B, Nx] longitudinal anchor logits.
        y: [B, Ny] lateral anchor logits.
    """

    x: Tensor
    y: Tensor


def axis_tau_s(tau_s: float | None, num_anchors: int) -> float:
    """The kernel scale of one axis: `tau_s`, or half a spacing (1 / (2 (N - 1))) if None."""
    return 1.0 / (2.0 * (num_anchors - 1)) if tau_s is None else tau_s


def anchor_similarity(coord: Tensor, anchors: Tensor, tau_s: float, delta_max: float) -> Tensor:
    """Exponential-kernel similarity s = exp(-|c - a| / (tau_s Delta_max)).

    Args:
        coord: [...] coordinates on one axis [m].
        anchors: [N] anchors on that axis [m].
        tau_s: Kernel scale.
        delta_max: Normaliser Delta_max [m].

    Returns:
        [..., N] similarities in (0, 1].
    """
    return torch.exp(-(coord.unsqueeze(-1) - anchors).abs() / (tau_s * delta_max))


def mode_log_probs(
    coord: Tensor, anchors: Tensor, tau_s: float, delta_max: float, temperature: float
) -> Tensor:
    """log P(n | m) = log_softmax(s / temperature) over the anchors.

    Args:
        coord: [B, M] per-mode coordinates on one axis [m].
        anchors: [N] anchors [m].
        tau_s, delta_max, temperature: Kernel scale, normaliser [m], softmax temperature.

    Returns:
        [B, M, N] per-mode anchor log-probabilities.
    """
    s = anchor_similarity(coord, anchors, tau_s, delta_max)
    return F.log_softmax(s / temperature, dim=-1)


class AnchorLogits(nn.Module):
    """Trajectory-constructed logits over the anchor grid (no parameters)."""

    def __init__(self, grid: AnchorGrid, cfg: LogitsConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.delta_x = grid.x_max_m - grid.x_min_m
        self.delta_y = grid.y_max_m - grid.y_min_m
        self.tau_x = axis_tau_s(cfg.tau_s, grid.num_x)
        self.tau_y = axis_tau_s(cfg.tau_s, grid.num_y)
        self.range_x = (grid.x_min_m, grid.x_max_m)
        self.range_y = (grid.y_min_m, grid.y_max_m)
        anchors_x, anchors_y = anchor_tensors(grid, torch.float32)
        self.register_buffer('anchors_x', anchors_x, persistent=False)
        self.register_buffer('anchors_y', anchors_y, persistent=False)

    def forward(self, trajectories: Tensor, log_mode_weights: Tensor) -> AxisLogits:
        """Logit(a_n) = logsumexp_m(log P(n | m) + log w_m) on each axis.

        Args:
            trajectories: [B, M, T, 2] trajectories (ego frame) [m].
            log_mode_weights: [B, M] log w_m (log of weights that sum to 1 over m).

        Returns:
            AxisLogits(x [B, Nx], y [B, Ny]) log-probabilities.
        """
        if trajectories.ndim != 4 or log_mode_weights.shape != trajectories.shape[:2]:
            raise ValueError(
                f'trajectories [B, M, T, 2] and log weights [B, M] expected, '
                f'got {list(trajectories.shape)}, {list(log_mode_weights.shape)}'
            )
        c = self.cfg
        p = trajectories[:, :, c.action_point]  # [B, M, 2]
        px = p[..., 0].clamp(self.range_x[0], self.range_x[1])
        py = p[..., 1].clamp(self.range_y[0], self.range_y[1])
        lw = log_mode_weights.unsqueeze(-1)  # [B, M, 1]
        lx = mode_log_probs(
            px, self.anchors_x.to(p.dtype), self.tau_x, self.delta_x, c.temperature
        )
        ly = mode_log_probs(
            py, self.anchors_y.to(p.dtype), self.tau_y, self.delta_y, c.temperature
        )
        return AxisLogits(torch.logsumexp(lx + lw, dim=1), torch.logsumexp(ly + lw, dim=1))

    def targets(self, trajectory: Tensor) -> AxisLogits:
        """The CE target \\hat{Logits}: the construction on one trajectory of weight 1.

        Args:
            trajectory: [B, T, 2] ground-truth trajectory [m].

        Returns:
            AxisLogits(x [B, Nx], y [B, Ny]) log-probabilities.
        """
        traj = trajectory.unsqueeze(1)
        return self(traj, traj.new_zeros(traj.shape[:2]))


def mix_logits(traj: AxisLogits, residual: AxisLogits, alpha_l: float) -> AxisLogits:
    """Logits = alpha_L * trajectory logits + (1 - alpha_L) * residual logits.

    Args:
        traj: Trajectory-constructed logits ([B, Nx], [B, Ny]).
        residual: Residual MLP logits ([B, Nx], [B, Ny]).
        alpha_l: Mixing ratio in [0, 1].

    Returns:
        The mixed AxisLogits.
    """
    return AxisLogits(
        alpha_l * traj.x + (1 - alpha_l) * residual.x,
        alpha_l * traj.y + (1 - alpha_l) * residual.y,
    )


class ActionMLP(nn.Module):
    """MLP from pooled fused queries to anchor logits (the residual or the direct head)."""

    def __init__(self, d_model: int, hidden: int, num_x: int, num_y: int) -> None:
        super().__init__()
        self.num_x = num_x
        self.mlp = nn.Sequential(
            nn.Linear(d_model, hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, num_x + num_y),
        )

    def forward(self, pooled: Tensor) -> AxisLogits:
        """Args: pooled [B, d]. Returns: AxisLogits(x [B, Nx], y [B, Ny])."""
        out = self.mlp(pooled)
        return AxisLogits(out[:, : self.num_x], out[:, self.num_x :])


def soft_cross_entropy(logits: Tensor, target_logits: Tensor) -> Tensor:
    """Mean over the batch of -sum_n softmax(target)_n log_softmax(logits)_n.

    Args:
        logits: [B, N] predicted logits.
        target_logits: [B, N] target logits (log-probabilities up to a constant).

    Returns:
        [] scalar loss.
    """
    if logits.shape != target_logits.shape:
        raise ValueError(f'logits {list(logits.shape)} vs targets {list(target_logits.shape)}')
    target = target_logits.softmax(dim=-1)
    return -(target * F.log_softmax(logits, dim=-1)).sum(-1).mean()
