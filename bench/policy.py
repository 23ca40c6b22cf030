"""Benchmark policy inference latency: camera images in -> anchor action out.

    python bench/policy.py --out artifacts/bench/policy.json [--configs small paper]
        [--repeats 30] [--warmup 5] [--threads N] [--device cpu] [--cfg-scales 2.0 1.0]

One JSON record per config and guidance scale (2.0: inference, 1.0: RL rollouts). The timed
path is what the policy node runs per message: six uint8 448x256 RGB images (the rig's
published size) + K + E + detections + ego state + route -> `observation_from_core`
(resize, K rescale, frames) -> `GSDrivePolicy.act` (backbone, lift-splat BEV, fusion, the
ODE with CFG, heads, logits, argmax action).
`ms_median` / `ms_p95` time that whole path; `network_ms_median` times `act` alone. CFG
with scale != 1 runs the conditional and null branches as one batch of 2 per velocity
evaluation; `velocity_evals` counts evaluations per action. The CPU may be shared: the
1-minute load average before and after is recorded; quote medians.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from gsdrive_msgs_py.core import Detections, EgoState, Route, nuscenes_rig
from gsdrive_policy.core.config import get_config
from gsdrive_policy.core.observation import observation_from_core
from gsdrive_policy.core.policy import GSDrivePolicy


def _inputs(seed: int) -> tuple[list[np.ndarray], object, EgoState, Route, Detections]:
    rng = np.random.default_rng(seed)
    rig = nuscenes_rig()  # 448x256, the published size
    images = [rng.integers(0, 256, (256, 448, 3), dtype=np.uint8) for _ in range(len(rig))]
    ego = EgoState(0, x_m=0.0, y_m=0.0, yaw_rad=0.0, speed_mps=8.0, yaw_rate_rps=0.02)
    route = Route(0, np.array([[-10.0, 0.0], [200.0, 5.0]]))
    n = 12
    det = Detections(
        0,
        center_m=np.c_[rng.uniform(-40, 40, (n, 2)), np.full(n, 0.8)],
        size_m=np.tile([4.5, 1.9, 1.6], (n, 1)),
        yaw_rad=rng.uniform(-3, 3, n),
        velocity_mps=np.c_[rng.normal(0, 4, (n, 2)), np.zeros(n)],
        category=('car',) * n,
        track_id=np.arange(n),
        score=np.ones(n),
    )
    return images, rig, ego, route, det


def _percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    k = min(len(s) - 1, max(0, math.ceil(q / 100.0 * len(s)) - 1))
    return s[k]


def bench_config(
    name: str,
    repeats: int,
    warmup: int,
    device: str,
    cfg_scale: float | None,
    ode_steps: int | None,
) -> dict:
    """Time one config; returns its JSON record."""
    cfg = get_config(name)
    model = GSDrivePolicy(cfg, seed=0).to(device).eval()
    images, rig, ego, route, det = _inputs(0)
    scale = cfg.flow.cfg_scale if cfg_scale is None else cfg_scale
    steps = cfg.flow.ode_steps if ode_steps is None else ode_steps

    def full() -> None:
        obs = observation_from_core(
            images if cfg.use_images else None,
            rig if cfg.use_images else None,
            ego,
            route,
            det,
            cfg,
            device,
        )
        out = model.act(obs, cfg_scale=scale, ode_steps=steps)
        int(out.action_x[0])  # forces the result (and a device sync)

    obs_fixed = observation_from_core(
        images if cfg.use_images else None,
        rig if cfg.use_images else None,
        ego,
        route,
        det,
        cfg,
        device,
    )

    def network() -> None:
        int(model.act(obs_fixed, cfg_scale=scale, ode_steps=steps).action_x[0])

    for _ in range(warmup):
        full()
    full_ms, net_ms = [], []
    for _ in range(repeats):  # interleaved, so both see the same load
        t0 = time.perf_counter()
        full()
        full_ms.append(1e3 * (time.perf_counter() - t0))
        t0 = time.perf_counter()
        network()
        net_ms.append(1e3 * (time.perf_counter() - t0))
    per_step = 2 if cfg.flow.solver == 'midpoint' else 1
    return {
        'config': name,
        'ms_median': round(statistics.median(full_ms), 2),
        'ms_p95': round(_percentile(full_ms, 95), 2),
        'ms_min': round(min(full_ms), 2),
        'network_ms_median': round(statistics.median(net_ms), 2),
        'network_ms_p95': round(_percentile(net_ms, 95), 2),
        'params': model.num_parameters(),
        'ode_steps': steps,
        'solver': cfg.flow.solver,
        'velocity_evals': steps * per_step,
        'cfg_scale': scale,
        'cfg_batched_branches': 1 if scale in (0.0, 1.0) else 2,
        'num_modes': cfg.flow.num_modes,
        'image_size': [cfg.image_width, cfg.image_height],
        'input_image_size': [448, 256],
        'num_detections': len(det),
        'batch': 1,
        'threads': torch.get_num_threads(),
        'device': device,
        'repeats': repeats,
        'torch': torch.__version__,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--out', type=Path, required=True, help='JSON file to write')
    parser.add_argument('--configs', nargs='+', default=['small', 'paper'])
    parser.add_argument('--repeats', type=int, default=30)
    parser.add_argument('--warmup', type=int, default=5)
    parser.add_argument('--threads', type=int, default=None, help='torch intra-op threads')
    parser.add_argument('--device', default='cpu')
    parser.add_argument(
        '--cfg-scales',
        type=float,
        nargs='+',
        default=[2.0, 1.0],
        help='guidance scales, one record each (NOTES: 2.0 inference, 1.0 rollouts)',
    )
    parser.add_argument('--ode-steps', type=int, default=None)
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    records = []
    for name in args.configs:
        for scale in args.cfg_scales:
            load_before = os.getloadavg()[0]
            rec = bench_config(name, args.repeats, args.warmup, args.device, scale, args.ode_steps)
            rec['loadavg_1min_before'] = round(load_before, 2)
            rec['loadavg_1min_after'] = round(os.getloadavg()[0], 2)
            rec['cpu_count'] = os.cpu_count()
            records.append(rec)
            print(json.dumps(rec))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(records, indent=2) + '\n')


if __name__ == '__main__':
    main()
