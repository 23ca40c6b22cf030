"""The IL objective can fit: a tiny image-free policy overfits four scenes in 120 steps."""

from __future__ import annotations

import dataclasses

import torch
from policy_testing import random_observation

from gsdrive_policy.core.clusters import arc_trajectory
from gsdrive_policy.core.config import FlowConfig, FusionConfig, LogitsConfig, get_config
from gsdrive_policy.core.losses import ILLossConfig, il_loss
from gsdrive_policy.core.policy import GSDrivePolicy


def test_tiny_policy_overfits_four_scenes() -> None:
    cfg = dataclasses.replace(
        get_config('image_free'),
        name='tiny',
        fusion=FusionConfig(d_model=64, num_heads=4, num_layers=1, num_queries=4),
        flow=FlowConfig(num_modes=8, d_model=64, num_layers=1),
        logits=LogitsConfig(hidden=64),
    )
    model = GSDrivePolicy(cfg, seed=0)
    g = torch.Generator().manual_seed(0)
    obs = random_observation(cfg, 4, 3, g)
    gt = torch.stack(
        [
            arc_trajectory(3.0, 0.0),
            arc_trajectory(9.0, 0.0),
            arc_trajectory(6.0, 0.08),
            arc_trajectory(6.0, -0.08),
        ]
    )  # [4, 6, 2]

    def top_mode_ade() -> torch.Tensor:  # [4] ADE of the most probable mode [m]
        out = model.eval().act(obs, cfg_scale=1.0)
        top = out.trajectories[torch.arange(4), out.mode_probs.argmax(-1)]
        return (top - gt).norm(dim=-1).mean(-1)

    before = top_mode_ade()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    # Decayed to zero, so the end point is a converged fit, not a step of a wobble.
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 120)
    model.train()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny ops: one thread is faster on a shared CPU
    try:
        for _ in range(120):
            loss = il_loss(model.forward_train(obs, gt, g), ILLossConfig())
            opt.zero_grad()
            loss.total.backward()
            opt.step()
            sched.step()
    finally:
        torch.set_num_threads(threads)
    after = top_mode_ade()
    assert (after < 0.5).all() and (after < 0.1 * before).all(), (before, after)
    # The greedy action names the expert's next waypoint to within about one anchor
    # (0.1 m): the fit here lands on the nearest anchor or its neighbour.
    out = model.act(obs, cfg_scale=1.0)
    err = (out.waypoint - gt[:, 0]).abs()
    assert float(err.max()) <= 0.15, (out.waypoint, gt[:, 0])
