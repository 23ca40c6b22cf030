"""Rasterizer backends against the slow reference twin (images, gradients, cutoffs)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core.rig import nuscenes_rig
from gsdrive_sim.core.gaussians import GaussianSet, num_sh_coeffs
from gsdrive_sim.core.render import (
    RasterConfig,
    available_backends,
    bin_tiles,
    project,
    rasterize,
    resolve_backend,
)
from gsdrive_sim.core.render import cpp as render_cpp
from gsdrive_sim.core.render.reference import rasterize_reference

W, H = 32, 24
CPU_BACKENDS = ['torch', 'cpp', 'cpp_avx2']


def cameras(dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """Two cameras: one at the origin, one shifted and yawed (viewmats [2, 4, 4], Ks)."""
    yaw = 0.25
    R = torch.tensor(
        [
            [math.cos(yaw), 0.0, -math.sin(yaw)],
            [0.0, 1.0, 0.0],
            [math.sin(yaw), 0.0, math.cos(yaw)],
        ],
        dtype=dtype,
    )
    v1 = torch.eye(4, dtype=dtype)
    v1[:3, :3] = R
    v1[:3, 3] = torch.tensor([0.4, -0.1, 0.3], dtype=dtype)
    viewmats = torch.stack([torch.eye(4, dtype=dtype), v1])
    K = torch.tensor([[28.0, 0.0, 16.0], [0.0, 28.0, 12.0], [0.0, 0.0, 1.0]], dtype=dtype)
    return viewmats, torch.stack([K, K * torch.tensor([[1.1], [1.1], [1.0]], dtype=dtype)])


def random_scene(
    n: int, seed: int, sh_degree: int = 0, dtype: torch.dtype = torch.float64
) -> GaussianSet:
    """n Gaussians in front of the cameras plus a few edge cases at the end."""
    g = torch.Generator().manual_seed(seed)
    means = torch.stack(
        [
            torch.rand(n, generator=g, dtype=dtype) * 3.0 - 1.5,
            torch.rand(n, generator=g, dtype=dtype) * 2.0 - 1.0,
            torch.rand(n, generator=g, dtype=dtype) * 3.0 + 2.5,
        ],
        -1,
    )
    log_scales = torch.rand(n, 3, generator=g, dtype=dtype) * 2.0 - 3.0
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    logits = torch.rand(n, generator=g, dtype=dtype) * 5.0 - 1.0
    sh = torch.randn(n, num_sh_coeffs(sh_degree), 3, generator=g, dtype=dtype) * 0.3
    sh[:, 0] = torch.rand(n, 3, generator=g, dtype=dtype) * 3.0 - 1.5
    return GaussianSet(means, log_scales, quats, logits, sh)


def edge_cases(dtype: torch.dtype = torch.float64) -> GaussianSet:
    """Behind the camera, almost transparent, clamped opaque stack, big, off screen."""
    # The opaque stack (rows 2-4) sits on a pixel centre of camera 0: alpha clamps at 0.99,
    # then 0.97 leaves T = 3e-4 (no tie with the 1e-4 stop), then the third stops the pixel.
    means = torch.tensor(
        [
            [0.0, 0.0, -2.0],
            [0.1, 0.1, 3.0],
            [2.5, 0.5, 28.0],
            [2.5, 0.5, 28.0],
            [2.5, 0.5, 28.0],
            [0.2, 0.02, 2.3],
            [0.0, 0.0, 6.0],
            [9.0, 0.0, 3.0],
            [-0.3, -0.2, 0.02],
        ],
        dtype=dtype,
    )
    means[2:5] *= torch.tensor([2.0, 2.1, 2.2], dtype=dtype)[:, None] / 28.0
    log_scales = torch.tensor(
        [
            [-1.0] * 3,
            [-1.5] * 3,
            [-1.6] * 3,
            [-1.6] * 3,
            [-1.6] * 3,
            [-1.7] * 3,
            [0.3, -0.5, 0.0],
            [-1.0] * 3,
            [-2.0] * 3,
        ],
        dtype=dtype,
    )
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 9, dtype=dtype)
    logits = torch.tensor([3.0, -6.5, 8.0, 3.476, 8.0, 8.0, -2.2, 2.0, 2.0], dtype=dtype)
    sh = torch.linspace(-1.5, 1.5, 27, dtype=dtype).reshape(9, 1, 3)
    return GaussianSet(means, log_scales, quats, logits, sh)


def backends() -> list[str]:
    have = available_backends('cpu')
    return [b for b in CPU_BACKENDS if b in have]


def with_grad(gs: GaussianSet, dtype: torch.dtype) -> GaussianSet:
    return GaussianSet(*(t.detach().to(dtype).clone().requires_grad_() for t in gs.tensors()))


def loss_weights(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(2, H, W, 3, generator=g, dtype=torch.float64),
        torch.randn(2, H, W, generator=g, dtype=torch.float64) * 0.1,
        torch.randn(2, H, W, generator=g, dtype=torch.float64),
    )


def loss_of(out, weights) -> torch.Tensor:  # noqa: ANN001
    wc, wd, wa = weights
    return (
        (out.color.double() * wc).sum()
        + (out.depth.double() * wd).sum()
        + (out.alpha.double() * wa).sum()
    )


def test_compiled_path_exists_on_this_machine() -> None:
    # CPU CI must exercise the compiled path users run: fail loudly if it did not build.
    assert render_cpp.is_available(), render_cpp.build_error()
    assert resolve_backend('auto', torch.device('cpu')) == 'cpp'


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match='alpha_min'):
        RasterConfig(alpha_min=0.995)
    with pytest.raises(ValueError, match='near_m'):
        RasterConfig(near_m=0.0)
    with pytest.raises(ValueError, match='tile_size'):
        RasterConfig(tile_size=8)
    with pytest.raises(ValueError, match='background'):
        RasterConfig(background=(0.0, 0.0))


def test_bad_shapes_raise() -> None:
    gs = random_scene(3, seed=0)
    viewmats, Ks = cameras()
    with pytest.raises(ValueError, match='viewmats'):
        rasterize(gs, viewmats[:, :3], Ks, W, H, backend='torch')
    with pytest.raises(ValueError, match='Ks'):
        rasterize(gs, viewmats, Ks[:1], W, H, backend='torch')
    with pytest.raises(ValueError, match='backend'):
        rasterize(gs, viewmats, Ks, W, H, backend='vulkan')
    with pytest.raises(ValueError, match='sh_degree'):
        rasterize(gs, viewmats, Ks, W, H, RasterConfig(sh_degree=2), backend='torch')


@pytest.mark.parametrize('scene', ['random', 'edge', 'sh3'])
def test_every_backend_matches_the_twin(scene: str) -> None:
    if scene == 'random':
        gs = random_scene(10, seed=1)
    elif scene == 'edge':
        gs = edge_cases()
    else:
        gs = random_scene(6, seed=2, sh_degree=3)
    viewmats, Ks = cameras()
    cfg = RasterConfig(background=(0.1, 0.5, 0.9))
    ref = rasterize_reference(gs, viewmats, Ks, W, H, cfg)
    assert ref.alpha.max() > 0.5
    for backend in backends():
        out = rasterize(gs.to('cpu'), viewmats, Ks, W, H, cfg, backend=backend)
        for name, a, b in zip(('color', 'depth', 'alpha'), out, ref, strict=True):
            assert a.shape == b.shape, (backend, name)
            err = (a.double() - b).abs().max().item()
            assert err < 1e-4, f'{backend} {name} differs from the twin by {err}'


@pytest.mark.parametrize(
    'changed',
    [
        {'transmittance_min': 5e-4},
        {'alpha_max': 0.999},
        {'alpha_min': 1.2 / 255},
        {'sigma_cutoff': 3.1},
    ],
)
def test_edge_scene_exercises_every_cutoff(changed: dict) -> None:
    # A backend with a different cutoff would miss the twin by far more than 1e-4.
    gs = edge_cases()
    viewmats, Ks = cameras()
    base = rasterize(gs, viewmats, Ks, W, H, backend='torch')
    other = rasterize(gs, viewmats, Ks, W, H, RasterConfig(**changed), backend='torch')
    assert (base.color - other.color).abs().max() > 1e-3


def test_cutoffs_are_exercised() -> None:
    gs = edge_cases()
    viewmats, Ks = cameras()
    out = rasterize(gs, viewmats, Ks, W, H, backend='torch')
    cfg = RasterConfig()
    assert out.alpha.max().item() > 1.0 - 1e-3
    assert out.alpha.max().item() <= 1.0 - cfg.transmittance_min * (1 - cfg.alpha_max) + 1e-12
    proj = project(gs, viewmats, Ks, W, H, cfg)
    assert not proj.valid[0, 0]  # behind the camera
    assert not proj.valid[:, 1].any()  # opacity sigmoid(-6.5) < 1/255: can never show
    assert not proj.valid[0, 7]  # off screen


def test_depth_is_alpha_weighted_not_normalised() -> None:
    gs = GaussianSet.from_rgb(
        torch.tensor([[0.0, 0.0, 4.0]]),
        torch.full((1, 3), 0.3),
        torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        torch.tensor([0.5]),
        torch.tensor([[0.2, 0.4, 0.6]]),
    )
    viewmats, Ks = cameras(torch.float32)
    for backend in backends():
        out = rasterize(gs, viewmats[:1], Ks[:1], W, H, backend=backend)
        a = out.alpha[0, 11:13, 15:17]
        assert torch.allclose(out.depth[0, 11:13, 15:17], 4.0 * a, atol=1e-5), backend
        assert 0.45 < a.max() < 0.5


def test_empty_scene_is_background() -> None:
    gs = random_scene(4, seed=3, dtype=torch.float32)
    gs = GaussianSet(gs.means - torch.tensor([0.0, 0.0, 20.0]), *gs.tensors()[1:])
    viewmats, Ks = cameras(torch.float32)
    cfg = RasterConfig(background=(0.25, 0.5, 0.75))
    for backend in backends():
        params = with_grad(gs, torch.float32)
        out = rasterize(params, viewmats, Ks, W, H, cfg, backend=backend)
        assert torch.equal(out.alpha, torch.zeros(2, H, W)), backend
        assert torch.allclose(out.color, torch.tensor([0.25, 0.5, 0.75]).expand(2, H, W, 3))
        (out.color.sum() + out.alpha.sum()).backward()  # nothing visible: zero, not an error
        assert all(not p.grad.any() for p in params.tensors()), backend


def test_no_per_tile_cap() -> None:
    # 300 faint Gaussians in one 16x16 tile: every one must be composited.
    g = torch.Generator().manual_seed(4)
    n = 300
    means = torch.stack(
        [
            torch.rand(n, generator=g) * 0.2 - 0.1,
            torch.rand(n, generator=g) * 0.2 - 0.1,
            torch.linspace(2.0, 8.0, n),
        ],
        -1,
    ).double()
    gs = GaussianSet.from_rgb(
        means,
        torch.full((n, 3), 0.05).double(),
        torch.tensor([[1.0, 0.0, 0.0, 0.0]]).double().expand(n, 4),
        torch.full((n,), 0.02).double(),
        torch.rand(n, 3, generator=g).double(),
    )
    viewmats = torch.eye(4, dtype=torch.float64)[None]
    Ks = torch.tensor([[[20.0, 0.0, 8.0], [0.0, 20.0, 8.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    ref = rasterize_reference(gs, viewmats, Ks, 16, 16)
    bins = bin_tiles(project(gs, viewmats, Ks, 16, 16, RasterConfig()), 16, 16)
    assert bins.flat_ids.shape[0] == n
    for backend in backends():
        out = rasterize(gs, viewmats, Ks, 16, 16, backend=backend)
        assert (out.color.double() - ref.color).abs().max() < 1e-4, backend
        assert (out.alpha.double() - ref.alpha).abs().max() < 1e-4, backend


def test_tile_lists_are_front_to_back_and_agree() -> None:
    gs = random_scene(40, seed=5, dtype=torch.float32)
    viewmats, Ks = cameras(torch.float32)
    proj = project(gs, viewmats, Ks, W, H, RasterConfig())
    bins = bin_tiles(proj, W, H)
    depth = proj.depths.reshape(-1)
    for t in range(bins.tile_offsets.shape[0] - 1):
        ids = bins.flat_ids[bins.tile_offsets[t] : bins.tile_offsets[t + 1]]
        assert torch.all(depth[ids][1:] >= depth[ids][:-1])
    cam_rows = torch.tensor([0, len(gs), 2 * len(gs)])
    offsets, ids = render_cpp.load_extension().bin_splats(
        render_cpp.pack_splats(proj), cam_rows, W, H
    )
    assert torch.equal(offsets, bins.tile_offsets)
    assert torch.equal(ids.long(), bins.flat_ids)


def test_torch_gradients_match_finite_differences() -> None:
    gs = random_scene(6, seed=6, sh_degree=1)
    viewmats, Ks = cameras()
    weights = loss_weights(7)
    cfg = RasterConfig(background=(0.3, 0.3, 0.3))
    params = with_grad(gs, torch.float64)
    loss_of(rasterize(params, viewmats, Ks, W, H, cfg, backend='torch'), weights).backward()
    g = torch.Generator().manual_seed(8)
    eps = 1e-6
    for i, (name, p) in enumerate(
        zip(
            ('means', 'log_scales', 'quats', 'opacity_logits', 'sh'), params.tensors(), strict=True
        )
    ):
        direction = torch.randn(p.shape, generator=g, dtype=torch.float64)
        values = []
        for sign in (1.0, -1.0):
            tensors = [t.detach() for t in params.tensors()]
            tensors[i] = tensors[i] + sign * eps * direction
            out = rasterize(GaussianSet(*tensors), viewmats, Ks, W, H, cfg, backend='torch')
            values.append(loss_of(out, weights).item())
        fd = (values[0] - values[1]) / (2 * eps)
        analytic = (p.grad * direction).sum().item()
        assert abs(fd - analytic) <= 1e-5 * max(1.0, abs(fd)), (name, fd, analytic)


def test_every_backend_gradient_matches_the_twin() -> None:
    gs = random_scene(6, seed=9, sh_degree=2)
    viewmats, Ks = cameras()
    weights = loss_weights(10)
    cfg = RasterConfig(background=(0.2, 0.1, 0.4))
    ref_params = with_grad(gs, torch.float64)
    loss_of(rasterize_reference(ref_params, viewmats, Ks, W, H, cfg), weights).backward()
    ref_grads = [p.grad for p in ref_params.tensors()]
    for backend in backends():
        dtype = torch.float64 if backend == 'torch' else torch.float32
        params = with_grad(gs, dtype)
        loss_of(rasterize(params, viewmats, Ks, W, H, cfg, backend=backend), weights).backward()
        tol = 1e-9 if backend == 'torch' else 2e-5
        for name, p, ref in zip(
            ('means', 'log_scales', 'quats', 'opacity_logits', 'sh'),
            params.tensors(),
            ref_grads,
            strict=True,
        ):
            err = (p.grad.double() - ref).abs().max().item()
            scale = ref.abs().max().item()
            assert scale > 0.0, name
            assert err <= tol * max(1.0, scale), f'{backend} d/d{name}: {err} (scale {scale})'


def test_compiled_simd_paths_agree_bitwise_in_forward() -> None:
    gs = random_scene(30, seed=11, dtype=torch.float32)
    viewmats, Ks = cameras(torch.float32)
    if 'cpp' not in available_backends() or not render_cpp.cpu_has_avx512():
        pytest.skip('this CPU has no AVX-512')
    a = rasterize(gs, viewmats, Ks, W, H, backend='cpp')
    b = rasterize(gs, viewmats, Ks, W, H, backend='cpp_avx2')
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)


def test_auto_falls_back_to_torch_without_compiler(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    from gsdrive_sim.core.render import api  # noqa: PLC0415

    monkeypatch.setattr(render_cpp, '_module', None)
    monkeypatch.setattr(render_cpp, '_error', None)
    monkeypatch.setattr(api, '_warned_fallback', False)
    monkeypatch.setenv('GSDRIVE_RENDER_DISABLE_CPP', '1')
    with caplog.at_level(logging.WARNING):
        assert resolve_backend('auto', torch.device('cpu')) == 'torch'
    assert 'falling back' in caplog.text
    assert available_backends() == ('torch',)
    with pytest.raises(render_cpp.CompilerUnavailableError, match='GSDRIVE_RENDER_DISABLE_CPP'):
        render_cpp.load_extension()


@pytest.mark.parametrize('sh_degree', [0, 3])
def test_compiled_projection_matches_torch_projection(sh_degree: int) -> None:
    gs = random_scene(40, seed=13, sh_degree=sh_degree, dtype=torch.float32)
    viewmats, Ks = cameras(torch.float32)
    cfg = RasterConfig()
    expected = render_cpp.pack_splats(project(gs, viewmats, Ks, W, H, cfg))  # [C, N, 16]
    valid = expected[..., 10] > 0
    got, cam_rows, flat = render_cpp.load_extension().project_compact(
        *gs.tensors(),
        viewmats,
        Ks,
        W,
        H,
        cfg.near_m,
        cfg.far_m,
        cfg.eps2d,
        cfg.alpha_min,
        cfg.sigma_cutoff,
        cfg.clamp_jacobian,
        sh_degree,
        True,
    )
    assert valid.sum() > 20
    assert cam_rows.tolist() == [0, int(valid[0].sum()), int(valid.sum())]
    assert torch.equal(flat.long(), torch.nonzero(valid.reshape(-1)).reshape(-1))
    assert torch.allclose(got, expected[valid], rtol=1e-5, atol=1e-5)


def test_torch_projection_with_compiled_compositing_matches() -> None:
    gs = random_scene(12, seed=15, sh_degree=1, dtype=torch.float32)
    viewmats, Ks = cameras(torch.float32)
    weights = loss_weights(16)
    grads = []
    for mixed in (False, True):
        params = with_grad(gs, torch.float32)
        if mixed:
            cfg = RasterConfig()
            out = render_cpp.rasterize_projected(
                project(params, viewmats, Ks, W, H, cfg), W, H, cfg
            )
        else:
            out = rasterize(params, viewmats, Ks, W, H, backend='torch')
        loss_of(out, weights).backward()
        grads.append([p.grad for p in params.tensors()])
    for a, b in zip(*grads, strict=True):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4 * b.abs().max().item())


def test_compiled_grad_and_no_grad_paths_agree() -> None:
    gs = random_scene(30, seed=14, sh_degree=1, dtype=torch.float32)
    viewmats, Ks = cameras(torch.float32)
    plain = rasterize(gs, viewmats, Ks, W, H, backend='cpp')
    tracked = rasterize(with_grad(gs, torch.float32), viewmats, Ks, W, H, backend='cpp')
    for a, b in zip(plain, tracked, strict=True):
        assert (a - b.detach()).abs().max() < 1e-5


def test_compiled_path_psnr_against_torch_on_a_street_rig() -> None:
    # A few thousand street-like Gaussians in the six nuScenes cameras (the bench check,
    # smaller): the compiled path must agree with the vectorised torch reference.
    g = torch.Generator().manual_seed(17)
    n = 4000
    ground = torch.rand(n, 3, generator=g) * torch.tensor([60.0, 20.0, 0.0]) - torch.tensor(
        [30.0, 10.0, 0.0]
    )
    walls = torch.rand(n // 2, 3, generator=g) * torch.tensor([60.0, 0.3, 6.0]) - torch.tensor(
        [30.0, -9.0, 0.0]
    )
    means = torch.cat([ground, walls])
    m = means.shape[0]
    scales = torch.rand(m, 3, generator=g) * 0.4 + 0.05
    scales[:n, 2] = 0.02
    gs = GaussianSet.from_rgb(
        means,
        scales,
        torch.randn(m, 4, generator=g),
        torch.rand(m, generator=g) * 0.6 + 0.35,
        torch.rand(m, 3, generator=g),
    )
    rig = nuscenes_rig(112, 64)
    viewmats = torch.tensor(np.linalg.inv(rig.T_ego_camera), dtype=torch.float32)
    Ks = torch.tensor(rig.K, dtype=torch.float32)
    ref = rasterize(gs, viewmats, Ks, 112, 64, backend='torch')
    assert ref.alpha.mean() > 0.3
    for backend in backends():
        out = rasterize(gs, viewmats, Ks, 112, 64, backend=backend)
        mse = torch.mean((out.color - ref.color) ** 2).item()
        psnr = 10.0 * math.log10(1.0 / max(mse, 1e-20))
        assert psnr > 50.0, (backend, psnr)
