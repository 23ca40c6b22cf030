"""The network: sizes, shapes, determinism, empty detections, CFG, heads, LSS geometry."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from policy_testing import random_observation, straight_trajectories

from gsdrive_msgs_py.core import nuscenes_rig
from gsdrive_policy.core.backbone import ChannelsLastMaxPool2d, ResNetBackbone
from gsdrive_policy.core.config import (
    FlowConfig,
    FusionConfig,
    LogitsConfig,
    LSSConfig,
    get_config,
    paper_config,
    small_config,
)
from gsdrive_policy.core.heads import pool_queries
from gsdrive_policy.core.losses import ILLossConfig, il_loss
from gsdrive_policy.core.lss import frustum_points, splat
from gsdrive_policy.core.observation import Observation
from gsdrive_policy.core.policy import GSDrivePolicy

# torchvision's resnet18 without its 1000-way fc layer: 11,689,512 - 513,000.
RESNET18_FEATURE_PARAMS = 11_176_512


def _with_flow(model: GSDrivePolicy) -> GSDrivePolicy:
    """Give the (zero-initialised) velocity output layer weights, so the flow moves."""
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        torch.nn.init.normal_(model.flow.out.weight, std=0.05)
    return model.eval()


@pytest.fixture(scope='module')
def small() -> GSDrivePolicy:
    return _with_flow(GSDrivePolicy(small_config(), seed=0))


def test_parameter_counts() -> None:
    n_small = GSDrivePolicy(small_config()).num_parameters()
    assert 3.5e6 < n_small < 4.5e6, n_small
    paper = GSDrivePolicy(paper_config())
    bb = paper.backbone
    stem_and_stages = sum(p.numel() for mod in (bb.stem, bb.stages) for p in mod.parameters())
    assert stem_and_stages == RESNET18_FEATURE_PARAMS  # ResNet-18 width and depth
    assert 15e6 < paper.num_parameters() < 25e6
    free = GSDrivePolicy(get_config('image_free'))
    assert free.backbone is None and free.lss is None
    # The image-free variant shares every other part with small.
    n_small_rest = n_small - sum(
        p.numel()
        for mod in ('backbone', 'lss')
        for p in getattr(GSDrivePolicy(small_config()), mod).parameters()
    )
    assert free.num_parameters() == n_small_rest


def test_shapes_and_seeded_determinism(small: GSDrivePolicy) -> None:
    cfg = small.cfg
    obs = random_observation(cfg, 2, 3, torch.Generator().manual_seed(0))
    out = small.act(obs)
    m, g = cfg.flow.num_modes, cfg.grid
    assert out.trajectories.shape == (2, m, 6, 2)
    assert out.mode_probs.shape == (2, m) and out.mode_logits.shape == (2, m)
    assert out.logits_x.shape == (2, g.num_x) and out.logits_y.shape == (2, g.num_y)
    assert out.value.shape == (2,) and out.action_x.shape == (2,)
    assert out.waypoint.shape == (2, 2)
    torch.testing.assert_close(out.mode_probs.sum(-1), torch.ones(2))
    again = small.act(obs)
    for a, b in zip(out, again, strict=True):
        assert torch.equal(a, b)
    other = _with_flow(GSDrivePolicy(cfg, seed=0)).act(obs)  # same seed, same network
    for a, b in zip(out, other, strict=True):
        assert torch.equal(a, b)
    s1 = small.act(obs, generator=torch.Generator().manual_seed(5))
    s2 = small.act(obs, generator=torch.Generator().manual_seed(5))
    assert torch.equal(s1.action_x, s2.action_x) and torch.equal(s1.action_y, s2.action_y)
    state = torch.random.get_rng_state()
    GSDrivePolicy(get_config('image_free'), seed=3)
    assert torch.equal(state, torch.random.get_rng_state())  # the global RNG is untouched


def test_runs_without_detections(small: GSDrivePolicy) -> None:
    obs = random_observation(small.cfg, 2, 4, torch.Generator().manual_seed(1))
    masked = dataclasses.replace(obs, detection_mask=torch.zeros(2, 4, dtype=torch.bool))
    empty = dataclasses.replace(
        obs, detections=obs.detections[:, :0], detection_mask=obs.detection_mask[:, :0]
    )
    out_masked, out_empty = small.act(masked), small.act(empty)
    for a, b in zip(out_masked, out_empty, strict=True):
        assert torch.isfinite(a.float()).all()
        torch.testing.assert_close(a, b)  # padding is invisible
    assert not torch.allclose(small.act(obs).mode_logits, out_empty.mode_logits)


def test_cfg_scale_zero_ignores_the_observation(small: GSDrivePolicy) -> None:
    g = torch.Generator().manual_seed(2)
    a, b = (random_observation(small.cfg, 1, 2, g) for _ in range(2))
    u_a, u_b = small.act(a, cfg_scale=0.0), small.act(b, cfg_scale=0.0)
    torch.testing.assert_close(u_a.trajectories, u_b.trajectories)  # unconditional
    c_a, c_b = small.act(a, cfg_scale=1.0), small.act(b, cfg_scale=1.0)
    assert not torch.allclose(c_a.trajectories, c_b.trajectories)  # conditional
    assert not torch.allclose(small.act(a, cfg_scale=2.0).trajectories, c_a.trajectories)


def test_cfg_scale_w_extrapolates_one_euler_step() -> None:
    base = get_config('image_free')
    cfg = dataclasses.replace(base, flow=dataclasses.replace(base.flow, solver='euler'))
    model = _with_flow(GSDrivePolicy(cfg))
    obs = random_observation(cfg, 2, 1, torch.Generator().manual_seed(9))
    u, c, w = (model.act(obs, cfg_scale=s, ode_steps=1).trajectories for s in (0.0, 1.0, 2.5))
    torch.testing.assert_close(w, u + 2.5 * (c - u), atol=1e-5, rtol=1e-5)
    assert (w - c).abs().max() > 1e-3


def test_logits_mix_and_direct_head(small: GSDrivePolicy) -> None:
    obs = random_observation(small.cfg, 2, 1, torch.Generator().manual_seed(3))
    out = small.act(obs)
    with torch.no_grad():
        res = small.action_mlp(pool_queries(small.encode(obs)))
    alpha = small.cfg.logits.alpha_l
    torch.testing.assert_close(out.logits_x, alpha * out.traj_logits_x + (1 - alpha) * res.x)
    torch.testing.assert_close(out.logits_y, alpha * out.traj_logits_y + (1 - alpha) * res.y)
    cfg = dataclasses.replace(
        get_config('image_free'), logits=LogitsConfig(hidden=128, action_head='direct')
    )
    direct = GSDrivePolicy(cfg).eval()
    obs_free = random_observation(cfg, 2, 1, torch.Generator().manual_seed(3))
    d = direct.act(obs_free)
    with torch.no_grad():
        mlp = direct.action_mlp(pool_queries(direct.encode(obs_free)))
    torch.testing.assert_close(d.logits_x, mlp.x)
    assert not d.traj_logits_x.any()


def test_sample_candidates(small: GSDrivePolicy) -> None:
    obs = random_observation(small.cfg, 2, 2, torch.Generator().manual_seed(4))
    c1 = small.sample_candidates(obs, 5, torch.Generator().manual_seed(0))
    c2 = small.sample_candidates(obs, 5, torch.Generator().manual_seed(0))
    assert c1.trajectories.shape == (2, 5, 6, 2) and c1.modes.shape == (2, 5)
    for a, b in zip(c1, c2, strict=True):
        assert torch.equal(a, b)
    assert (c1.cfg_scales >= 0).all() and (c1.cfg_scales <= small.cfg.flow.cfg_scale).all()
    ix, iy = small.cfg.grid.nearest(
        c1.trajectories[..., 0, 0].numpy(), c1.trajectories[..., 0, 1].numpy()
    )
    assert (c1.action_x.numpy() == ix).all() and (c1.action_y.numpy() == iy).all()


def test_train_step_on_small() -> None:
    model = GSDrivePolicy(small_config(), seed=1).train()
    obs = random_observation(model.cfg, 2, 2, torch.Generator().manual_seed(5))
    gt = straight_trajectories(2, 6.0)
    out = model.forward_train(obs, gt, torch.Generator().manual_seed(0))
    loss = il_loss(out, ILLossConfig())
    for term in loss:
        assert torch.isfinite(term)
    parts = loss.mode + loss.mse + loss.velocity + 0.3 * loss.action
    assert float(loss.total.detach()) == pytest.approx(float(parts.detach()), rel=1e-6)
    loss.total.backward()
    for name in (
        'backbone.stem.0.0.weight',
        'lss.head.weight',
        'fusion.queries',
        'flow.out.weight',
        'mode_head.mlp.0.weight',
        'action_mlp.mlp.0.weight',
    ):
        grad = dict(model.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name  # (flow.out starts at zero)
    torch.testing.assert_close(out.ot_weights.sum(1), torch.ones(2))


def test_backbone_output_stride() -> None:
    bb = ResNetBackbone(small_config().backbone).eval()
    with torch.no_grad():
        f = bb(torch.rand(1, 3, 64, 112))
    assert f.shape == (1, 128, 4, 7)


def test_channels_last_max_pool_is_the_max_pool() -> None:
    """The stem's pool (a channels-last round trip, for speed) gives nn.MaxPool2d's exact
    values and gradients, on NCHW inputs, and returns NCHW."""
    x = torch.randn(3, 8, 17, 30, generator=torch.Generator().manual_seed(0))
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    ya, yb = ChannelsLastMaxPool2d(3, 2, 1)(a), torch.nn.MaxPool2d(3, 2, 1)(b)
    assert torch.equal(ya, yb) and ya.is_contiguous()
    w = torch.randn(ya.shape, generator=torch.Generator().manual_seed(1))
    (ya * w).sum().backward()
    (yb * w).sum().backward()
    assert torch.equal(a.grad, b.grad)


def test_frustum_geometry_of_the_front_camera() -> None:
    rig = nuscenes_rig(112, 48)
    K = torch.tensor(rig.K, dtype=torch.float64)[None]
    T = torch.tensor(rig.T_ego_camera, dtype=torch.float64)[None]
    depths = torch.tensor([2.0, 10.0], dtype=torch.float64)
    pts = frustum_points(K, T, depths, (3, 7), (48, 112))  # [1, 6, 2, 3, 7, 3]
    front = rig.names.index('front')
    # The centre cell looks through the principal point: straight ahead of the camera.
    x, y, z = rig['front'].T_ego_camera[:3, 3]
    for k, d in enumerate((2.0, 10.0)):
        torch.testing.assert_close(
            pts[0, front, k, 1, 3], torch.tensor([x + d, y, z], dtype=torch.float64)
        )
    back = rig.names.index('back')
    assert float(pts[0, back, 1, 1, 3, 0]) < -9.0  # the back camera looks backwards


def test_splat_matches_a_loop() -> None:
    cfg = LSSConfig(
        bev_cells=8, bev_range_m=4.0, bev_channels=3, bev_token_cells=1, z_min_m=-1.0, z_max_m=1.0
    )
    g = torch.Generator().manual_seed(6)
    pts = (torch.rand(2, 50, 3, generator=g) - 0.5) * torch.tensor([10.0, 10.0, 3.0])
    feats = torch.rand(2, 50, 3, generator=g)
    out = splat(feats, pts, cfg)
    ref = torch.zeros(2, 3, 8, 8)
    for b in range(2):
        for p in range(50):
            x, y, z = pts[b, p].tolist()
            i, j = int((x + 4.0) // 1.0), int((y + 4.0) // 1.0)
            if 0 <= i < 8 and 0 <= j < 8 and -1.0 <= z < 1.0:
                ref[b, :, i, j] += feats[b, p]
    torch.testing.assert_close(out, ref)


def test_observation_validation() -> None:
    obs = random_observation(get_config('image_free'), 1, 0, torch.Generator().manual_seed(7))
    with pytest.raises(ValueError, match='ego must be'):
        dataclasses.replace(obs, ego=torch.zeros(1, 3))
    with pytest.raises(ValueError, match='detection_mask'):
        dataclasses.replace(obs, detection_mask=torch.zeros(1, 1, dtype=torch.bool))
    with pytest.raises(ValueError, match='together'):
        dataclasses.replace(obs, images=torch.zeros(1, 6, 3, 64, 112))
    small = GSDrivePolicy(get_config('image_free'))
    with pytest.raises(ValueError, match='needs images'):
        GSDrivePolicy(small_config()).encode(obs)
    assert isinstance(small.act(obs).value, torch.Tensor)
    two = Observation.collate(
        [obs, random_observation(small.cfg, 1, 3, torch.Generator().manual_seed(8))]
    )
    assert two.detections.shape[:2] == (2, 3) and two.detection_mask.sum() == 3


def test_config_validation() -> None:
    with pytest.raises(ValueError, match='power of two'):
        LSSConfig(bev_cells=100, bev_token_cells=16)
    with pytest.raises(ValueError, match='solver'):
        FlowConfig(solver='rk4')
    with pytest.raises(ValueError, match='num_heads'):
        FusionConfig(d_model=100, num_heads=8)
    with pytest.raises(ValueError, match='alpha_l'):
        LogitsConfig(alpha_l=1.5)
    with pytest.raises(ValueError, match='unknown policy config'):
        get_config('huge')
    bad = dataclasses.replace(small_config(), flow=FlowConfig(d_model=64))
    with pytest.raises(ValueError, match='d_model'):
        GSDrivePolicy(bad)
    with pytest.raises(ValueError, match='centres must be'):
        GSDrivePolicy(get_config('image_free'), centers=torch.zeros(3, 6, 2))
