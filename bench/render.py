"""Benchmark the rasterizer on a street-like scene seen by the six nuScenes cameras.

    python bench/render.py --out artifacts/bench_render.json [--repeats 15] [--backend cpp]

Cases: 50k Gaussians at 6x224x128 and 6x448x256, 200k at 6x224x128. One JSON record per
case: timings are medians over `repeats` runs after warm-up (the CPU is shared, so expect
noise; min and max are recorded too). `psnr_vs_reference_db` compares the colour images with
the vectorised torch backend. The scene is the procedural street builder's
(gsdrive_sim.core.procedural.build_street, ego on a spawn point, actors placed), or the
synthetic street below when that package is not importable.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from gsdrive_msgs_py.core.rig import nuscenes_rig
from gsdrive_sim.core.gaussians import GaussianSet
from gsdrive_sim.core.render import RasterConfig, rasterize
from gsdrive_sim.core.render import cpp as render_cpp

CASES = ((50_000, 224, 128), (50_000, 448, 256), (200_000, 224, 128))


def _surface(
    rng: np.random.Generator,
    n: int,
    origin: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    rgb: np.ndarray,
    jitter: float,
) -> tuple[np.ndarray, ...]:
    """n flat Gaussians tiling the parallelogram origin + [0,1] u + [0,1] v."""
    area = np.linalg.norm(np.cross(u, v))
    step = math.sqrt(area / max(n, 1))
    a, b = rng.random((n, 1)), rng.random((n, 1))
    means = origin + a * u + b * v
    e1, e2 = u / np.linalg.norm(u), v / np.linalg.norm(v)
    normal = np.cross(e1, e2)
    R = np.stack([e1, np.cross(normal, e1), normal], axis=1)  # columns
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    if w > 1e-6:
        q = np.array(
            [
                w,
                (R[2, 1] - R[1, 2]) / (4 * w),
                (R[0, 2] - R[2, 0]) / (4 * w),
                (R[1, 0] - R[0, 1]) / (4 * w),
            ]
        )
    else:
        q = np.array([0.0, 1.0, 0.0, 0.0])
    scales = np.array([0.7 * step, 0.7 * step, 0.02])[None] * rng.uniform(0.8, 1.2, (n, 1))
    colour = np.clip(rgb + rng.normal(0.0, jitter, (n, 3)), 0.0, 1.0)
    return means, scales, np.broadcast_to(q, (n, 4)), rng.uniform(0.7, 0.99, n), colour


def synthetic_street(n: int, seed: int) -> GaussianSet:
    """Road, sidewalks, facades, parked boxes and tree blobs: n Gaussians around the ego."""
    rng = np.random.default_rng(seed)
    parts = []
    share = {'road': 0.32, 'walk': 0.12, 'facade': 0.32, 'cars': 0.16, 'trees': 0.08}
    length = 120.0
    x0 = -length / 2

    def add(m: int, origin: list, u: list, v: list, rgb: list, jitter: float = 0.04) -> None:
        parts.append(
            _surface(
                rng,
                m,
                np.array(origin, float),
                np.array(u, float),
                np.array(v, float),
                np.array(rgb, float),
                jitter,
            )
        )

    add(int(n * share['road']), [x0, -7.0, 0.0], [length, 0, 0], [0, 14.0, 0], [0.3] * 3)
    for side in (-1.0, 1.0):
        y = 7.0 if side > 0 else -11.0
        add(
            int(n * share['walk'] / 2),
            [x0, y, 0.12],
            [length, 0, 0],
            [0, 4.0, 0],
            [0.62, 0.6, 0.57],
        )
        yf = 11.0 * side
        add(
            int(n * share['facade'] / 2),
            [x0, yf, 0.0],
            [length, 0, 0],
            [0, 0, 12.0],
            rng.uniform(0.3, 0.8, 3),
            0.08,
        )
    n_cars = 24
    per_car = int(n * share['cars'] / n_cars)
    for i in range(n_cars):
        cx = x0 + 5.0 + i * (length - 10.0) / n_cars
        cy = 5.2 if i % 2 else -5.2
        body = rng.uniform(0.1, 0.9, 3)
        faces = [
            ([cx - 2.2, cy - 0.9, 1.5], [4.4, 0, 0], [0, 1.8, 0]),
            ([cx - 2.2, cy - 0.9, 0.0], [4.4, 0, 0], [0, 0, 1.5]),
            ([cx - 2.2, cy + 0.9, 0.0], [4.4, 0, 0], [0, 0, 1.5]),
            ([cx - 2.2, cy - 0.9, 0.0], [0, 1.8, 0], [0, 0, 1.5]),
            ([cx + 2.2, cy - 0.9, 0.0], [0, 1.8, 0], [0, 0, 1.5]),
        ]
        for origin, u, v in faces:
            add(per_car // len(faces), origin, u, v, body)
    n_tree = 30
    per_tree = int(n * share['trees'] / n_tree)
    for i in range(n_tree):
        centre = np.array([x0 + 2.0 + i * 4.0, 8.5 if i % 2 else -8.5, 4.0])
        means = centre + rng.normal(0.0, 1.2, (per_tree, 3))
        parts.append(
            (
                means,
                rng.uniform(0.15, 0.35, (per_tree, 3)),
                rng.normal(size=(per_tree, 4)),
                rng.uniform(0.5, 0.95, per_tree),
                np.clip(np.array([0.2, 0.45, 0.15]) + rng.normal(0, 0.06, (per_tree, 3)), 0, 1),
            )
        )
    means, scales, quats, opac, rgb = (np.concatenate(x) for x in zip(*parts, strict=True))
    missing = n - means.shape[0]  # pad with more road so the count is exact
    if missing > 0:
        extra = _surface(
            rng,
            missing,
            np.array([x0, -7.0, 0.0]),
            np.array([length, 0, 0]),
            np.array([0, 14.0, 0]),
            np.array([0.3] * 3),
            0.04,
        )
        base = (means, scales, quats, opac, rgb)
        means, scales, quats, opac, rgb = (
            np.concatenate([a, b]) for a, b in zip(base, extra, strict=True)
        )
    t = [
        torch.tensor(np.ascontiguousarray(a[:n]), dtype=torch.float32)
        for a in (means, scales, quats, opac, rgb)
    ]
    return GaussianSet.from_rgb(*t)


def street_scene(
    n: int, seed: int, width: int, height: int, kind: str = 'auto'
) -> tuple[GaussianSet, torch.Tensor, torch.Tensor, str]:
    """(Gaussians, viewmats [6, 4, 4], Ks [6, 3, 3], source) of a street seen from the ego.

    The procedural builder (gsdrive_sim.core.procedural.build_street, ego on a spawn point,
    actors placed around it) when it is importable, else the synthetic street with the ego at
    the origin (or when kind is 'synthetic').
    """
    try:
        if kind == 'synthetic':
            raise ImportError('synthetic scene requested')
        from gsdrive_sim.core.procedural import StreetConfig, build_street  # noqa: PLC0415
        from gsdrive_sim.core.procedural.placement import pick_ego_spawn, place_actors  # noqa: PLC0415
        from gsdrive_sim.core.render_rig import ego_pose, rig_viewmats  # noqa: PLC0415
    except ImportError:
        viewmats, Ks = rig_cameras(width, height)
        return synthetic_street(n, seed), viewmats, Ks, 'synthetic'
    scene = build_street(seed, StreetConfig(n_gaussians=n))
    rng = np.random.default_rng([seed, 99])
    ego_k = pick_ego_spawn(scene.road_map, rng, approach_junction=True)
    x, y, yaw = scene.road_map.spawn_points[ego_k]
    poses = place_actors(scene.road_map, ego_k, scene.actor_sizes().numpy(), rng)
    gs = scene.compose(torch.from_numpy(poses).float()).detach()
    gs = GaussianSet(*(t.float().contiguous() for t in gs.tensors()))
    rig = nuscenes_rig(width, height)
    viewmats = rig_viewmats(ego_pose(float(x), float(y), float(yaw)), rig).float()
    return gs, viewmats, torch.tensor(rig.K, dtype=torch.float32), 'procedural'


def rig_cameras(width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """viewmats [6, 4, 4] (ego at the world origin) and Ks [6, 3, 3]."""
    rig = nuscenes_rig(width, height)
    viewmats = torch.tensor(np.linalg.inv(rig.T_ego_camera), dtype=torch.float32)
    return viewmats, torch.tensor(rig.K, dtype=torch.float32)


def _time(fn, repeats: int, warmup: int = 2) -> list[float]:  # noqa: ANN001
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def psnr_db(a: torch.Tensor, b: torch.Tensor) -> float:
    mse = torch.mean((a.double().clamp(0, 1) - b.double().clamp(0, 1)) ** 2).item()
    return float('inf') if mse == 0.0 else 10.0 * math.log10(1.0 / mse)


def _load_1min() -> float:
    """The 1-minute load average (other processes share this CPU: read timings with it)."""
    try:
        return float(Path('/proc/loadavg').read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return float('nan')


def run_case(
    n: int, width: int, height: int, backend: str, repeats: int, seed: int, scene: str = 'auto'
) -> dict:
    gs, viewmats, Ks, source = street_scene(n, seed, width, height, scene)
    load_before = _load_1min()
    cfg = RasterConfig(background=(0.55, 0.7, 0.9))
    ext = render_cpp.load_extension()
    with torch.no_grad():
        fwd = _time(lambda: rasterize(gs, viewmats, Ks, width, height, cfg, backend), repeats)
        fast = rasterize(gs, viewmats, Ks, width, height, cfg, backend)
        ref = rasterize(gs, viewmats, Ks, width, height, cfg, 'torch')
        # Stage breakdown of the compiled forward (project -> bin -> composite).
        args = (
            *gs.tensors(),
            viewmats,
            Ks,
            width,
            height,
            cfg.near_m,
            cfg.far_m,
            cfg.eps2d,
            cfg.alpha_min,
            cfg.sigma_cutoff,
            cfg.clamp_jacobian,
            0,
            True,
        )
        packed, cam_rows, _ = ext.project_compact(*args)
        offsets, ids = ext.bin_splats(packed, cam_rows, width, height)
        cut = (
            list(cfg.background),
            cfg.alpha_max,
            cfg.alpha_min,
            -0.5 * cfg.sigma_cutoff**2,
            cfg.transmittance_min,
        )
        simd = 512 if ext.has_avx512() and backend == 'cpp' else 256
        t_project = _time(lambda: ext.project_compact(*args), repeats)
        t_bin = _time(lambda: ext.bin_splats(packed, cam_rows, width, height), repeats)
        t_comp = _time(
            lambda: ext.render_fwd(packed, offsets, ids, 6, width, height, *cut, simd), repeats
        )
    params = GaussianSet(*(t.clone().requires_grad_() for t in gs.tensors()))
    w = torch.rand(6, height, width, 3, generator=torch.Generator().manual_seed(seed))

    def fwd_bwd() -> None:
        out = rasterize(params, viewmats, Ks, width, height, cfg, backend)
        ((out.color * w).sum() + 0.01 * out.depth.sum() + out.alpha.sum()).backward()
        for t in params.tensors():
            t.grad = None

    fb = _time(fwd_bwd, repeats)
    pairs = int(ids.shape[0])
    med = statistics.median(fwd)
    return {
        'n_gaussians': len(gs),
        'n_requested': n,
        'width': width,
        'height': height,
        'cameras': 6,
        'backend': backend,
        'scene': source,
        'ms_per_frame_median': round(med, 2),
        'ms_per_frame_min': round(min(fwd), 2),
        'ms_per_frame_max': round(max(fwd), 2),
        'ms_fwd_bwd_median': round(statistics.median(fb), 2),
        'ms_fwd_bwd_min': round(min(fb), 2),
        'ms_stage_project_median': round(statistics.median(t_project), 2),
        'ms_stage_bin_median': round(statistics.median(t_bin), 2),
        'ms_stage_composite_median': round(statistics.median(t_comp), 2),
        'psnr_vs_reference_db': round(psnr_db(fast.color, ref.color), 2),
        'max_abs_diff_vs_reference': float((fast.color - ref.color).abs().max()),
        'pairs': pairs,
        'pairs_per_s': round(pairs / (med * 1e-3)),
        'repeats': repeats,
        'threads': torch.get_num_threads(),
        'loadavg_1min_before': load_before,
        'loadavg_1min_after': _load_1min(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, required=True, help='JSON file to write')
    parser.add_argument('--backend', default='cpp', help='backend to time (default cpp)')
    parser.add_argument('--repeats', type=int, default=15, help='timed runs per case')
    parser.add_argument('--seed', type=int, default=0, help='scene seed')
    parser.add_argument(
        '--scene',
        choices=('auto', 'synthetic'),
        default='auto',
        help='auto: the procedural builder if importable, else synthetic',
    )
    parser.add_argument(
        '--cases',
        default='all',
        help='comma-separated case indices (0: 50k@224, 1: 50k@448, 2: 200k)',
    )
    args = parser.parse_args()
    picks = range(len(CASES)) if args.cases == 'all' else [int(c) for c in args.cases.split(',')]
    records = []
    for i in picks:
        n, width, height = CASES[i]
        rec = run_case(n, width, height, args.backend, args.repeats, args.seed, args.scene)
        print(json.dumps(rec), flush=True)
        records.append(rec)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(records, indent=2) + '\n')


if __name__ == '__main__':
    main()
