"""Benchmark the cost of probing against one env step of the driving simulator.

    python bench/probe.py --out artifacts/bench_probe.json [--repeats 15] [--backend auto]

One env step = the six nuScenes cameras rendered at 224x128 from a ~50k-Gaussian scenario
scene + one state step. The probed step adds `Simulator.probe` of K = 5 candidates over
H = 6 steps (render-free, batched) before the state step, as a trainer does. Three arms
are timed in the same run, rotated every repeat after a warm-up: no probe, the compiled
probe (`SimConfig(compile_probe=True)`, what trainers run; its one-off compile is timed
apart as `compile_s`) and the eager probe. The JSON holds medians (the CPU is shared:
expect noise): `ratio` = step_ms_probe / step_ms_no_probe for the compiled probe,
`ratio_eager` for the eager one.
"""

from __future__ import annotations

import argparse
import dataclasses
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
        0.1, 0.6, 6, dtype=wp.dtype, device=device
    )

    compiled = Simulator(scenario, dataclasses.replace(sim.config, compile_probe=True), device)
    t0 = time.perf_counter()
    compiled.probe(state0, traj, args.horizon, 0.9)  # the one-off compile
    compile_s = time.perf_counter() - t0
    probers = {'none': None, 'compiled': compiled, 'eager': sim}

    def env_step(arm: str) -> tuple[float, float, float]:
        # The order of a trainer's env step: probe the candidates from the current state,
        # step it, render the new observation.
        t0 = time.perf_counter()
        if probers[arm] is not None:
            probers[arm].probe(state0, traj, args.horizon, 0.9)
        t1 = time.perf_counter()
        state1, _ = sim.step(state0, wp)
        t2 = time.perf_counter()
        sim.render(state1, rig, 0, args.backend)
        t3 = time.perf_counter()
        return t3 - t0, t2 - t1, t1 - t0

    arms = list(probers)
    for _ in range(3):
        for arm in arms:
            env_step(arm)
    total: dict[str, list[float]] = {a: [] for a in arms}
    probe_s: dict[str, list[float]] = {a: [] for a in arms}
    state_s: list[float] = []
    for i in range(args.repeats):
        # Rotate which arm goes first, so drift on a shared CPU hits all alike.
        for arm in arms[i % 3 :] + arms[: i % 3]:
            t, st, pr = env_step(arm)
            total[arm].append(t)
            probe_s[arm].append(pr)
            if arm == 'none':
                state_s.append(st)

    def ms(v: list[float]) -> float:
        return round(1e3 * statistics.median(v), 3)

    step_no = ms(total['none'])
    record = {
        'step_ms_no_probe': step_no,
        'step_ms_probe': ms(total['compiled']),
        'ratio': round(ms(total['compiled']) / step_no, 4),
        'probe_ms_median': ms(probe_s['compiled']),
        'step_ms_probe_eager': ms(total['eager']),
        'ratio_eager': round(ms(total['eager']) / step_no, 4),
        'probe_ms_median_eager': ms(probe_s['eager']),
        'compile_s': round(compile_s, 1),
        'state_step_ms_median': ms(state_s),
        'render_ms_median': round(step_no - ms(state_s), 3),
        'k': args.k,
        'horizon': args.horizon,
        'repeats': args.repeats,
        'backend': args.backend,
        'n_gaussians': scene.num_gaussians(),
        'image_size': [224, 128],
        'cameras': len(rig.cameras),
        'device': str(device),
        'torch_threads': torch.get_num_threads(),
        'scenario_seed': args.seed,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + '\n')
    print(json.dumps(record, indent=2))


if __name__ == '__main__':
    main()
