"""Benchmark the cost of probing against one env step of the driving simulator.

    python bench/probe.py --out artifacts/bench_probe.json [--repeats 15] [--backend auto]

One env step = the six nuScenes cameras rendered at 224x128 from a ~50k-Gaussian scenario
scene + one state step. The probed step adds `Simulator.probe` of K = 5 candidates over
H = 6 steps (render-free, batched) before the state step, as a trainer does. Both are
timed in the same run, interleaved in ABBA order after a warm-up; the JSON holds medians
(the CPU is shared: expect noise) and `ratio` = step_ms_probe / step_ms_no_probe.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from gsdrive_msgs_py.core.rig import nuscenes_rig
from gsdrive_sim.core.scenario import ScenarioConfig, make_scenario
from gsdrive_sim.core.sim import SimConfig, Simulator


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, required=True)
    parser.add_argument('--repeats', type=int, default=15)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--backend', default='auto')
    parser.add_argument('--n-gaussians', type=int, default=50_000)
    parser.add_argument('--k', type=int, default=5)
    parser.add_argument('--horizon', type=int, default=6)
    parser.add_argument('--device', default='cpu')
    args = parser.parse_args()

    device = torch.device(args.device)
    scenario = make_scenario(args.seed, ScenarioConfig())
    sim = Simulator(scenario, SimConfig(scene_n_gaussians=args.n_gaussians), device)
    rig = nuscenes_rig(224, 128)
    scene = sim.scene()
    state0 = sim.reset(0)
    wp = sim.expert_waypoint(state0)
    traj = torch.stack([wp * (i + 1) for i in range(6)], dim=1)[:, None]  # [1, 1, 6, 2]
    offsets = torch.linspace(-1.0, 1.0, args.k, dtype=wp.dtype, device=device)
    traj = traj.repeat(1, args.k, 1, 1)
    traj[..., 1] = traj[..., 1] + offsets[None, :, None] * torch.linspace(
        0.1, 0.6, 6, dtype=wp.dtype, device=device)

    def env_step(probe: bool) -> tuple[float, float, float]:
        # The order of a trainer's env step: probe the candidates from the current state,
        # step it, render the new observation.
        t0 = time.perf_counter()
        if probe:
            sim.probe(state0, traj, args.horizon, 0.9)
        t1 = time.perf_counter()
        state1, _ = sim.step(state0, wp)
        t2 = time.perf_counter()
        sim.render(state1, rig, 0, args.backend)
        t3 = time.perf_counter()
        return t3 - t0, t2 - t1, t1 - t0

    for _ in range(3):
        env_step(False)
        env_step(True)
    plain, probed, state_ms, probe_ms = [], [], [], []
    for i in range(args.repeats):
        # Alternate which arm goes first (ABBA), so drift on a shared CPU hits both alike.
        for probe in ((False, True) if i % 2 == 0 else (True, False)):
            total, st, pr = env_step(probe)
            if probe:
                probed.append(total)
                probe_ms.append(pr)
            else:
                plain.append(total)
                state_ms.append(st)
    step_no = 1e3 * statistics.median(plain)
    step_pr = 1e3 * statistics.median(probed)
    record = {
        'step_ms_no_probe': round(step_no, 3), 'step_ms_probe': round(step_pr, 3),
        'ratio': round(step_pr / step_no, 4),
        'probe_ms_median': round(1e3 * statistics.median(probe_ms), 3),
        'state_step_ms_median': round(1e3 * statistics.median(state_ms), 3),
        'render_ms_median': round(step_no - 1e3 * statistics.median(state_ms), 3),
        'k': args.k, 'horizon': args.horizon, 'repeats': args.repeats,
        'backend': args.backend, 'n_gaussians': scene.num_gaussians(),
        'image_size': [224, 128], 'cameras': len(rig.cameras), 'device': str(device),
        'torch_threads': torch.get_num_threads(), 'scenario_seed': args.seed,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + '\n')
    print(json.dumps(record, indent=2))


if __name__ == '__main__':
    main()
