"""Benchmark the RL stage: env-steps per second of PPO collection and of the whole loop.

    python bench/rl.py --out artifacts/bench/rl.json [--updates 3] [--skip-ros]

Three arms, each a `PPOTrainer` at the paper's rollout (4 envs x 8 steps per update, K = 5
candidates over H = 6 steps, probing on, the compiled probe), timed after two warm-up
updates (the probe compiles, the scenes' first renders; six for the ROS arm, whose four
nodes each compile the probe of an agent mode on their first probe in it, ~35 s each, and
then six for the images arm too, so that both measure the same updates):

- images: the shipped `small` IL policy (six cameras rendered at its 112x64 input), the
  in-process back end;
- state: the `image_free` config (no cameras), the in-process back end;
- ros: the `small` policy against 4 lockstep sim nodes started here (`RosBackend`),
  images rendered by the nodes at 112x64 and decoded from their topics.

Scenes are drawn from the first 32 train seeds, their simulators (and, with images, their
Gaussians) built before the clock starts and kept, as in a long run where every scene has
been met once: `InProcessBackend.preload` with `BackendConfig.scene_count` and
`max_cached_sims` 32; the sim nodes build the same 32 before their services come up
(`RosBackendConfig.preload_scenes`, `node_cached_scenes` 32). Without that, each node met
most scenes for the first time inside the measured updates (0.5-1.5 s a reset against
0.1 s), while the in-process arm's four envs share one cache.
Every measured update trains the policy (no value warm-up; the camera backbone keeps
its IL weights, `RLConfig.freeze`), and its gradient steps are recorded (the KL early
stop ends some updates before their 16 minibatches).

Per arm: medians over the measured updates of the collection and update wall times,
env-steps per second
(`num_envs x num_steps` over them) and where the loop's time goes (the trainer's
`SectionTimer`: env step with the renders inside it, policy forward, reference forward,
candidate sampling, probe, PPO update), as shares of the loop's wall time.

The arithmetic behind them: one more update per arm runs under torch's `FlopCounterMode`
(attention's fused fast path off, so its matmuls are counted; the rasterizer's C++ and
the probe's compiled kernels are not torch matmuls and are not), giving the policy's
GFLOP per env-step in collection and in the update. `matmul_gflop_per_s` is this
machine's fp32 GEMM rate at the torch thread count, timed on a 1024x256 @ 256x1024
product; `<arm>.steps_per_s_if_all_flops_at_matmul_rate` is that rate over the arm's
GFLOP per env-step: what the loop would do if the network were its only cost and ran at
the GEMM rate, an upper bound to set the goals beside.
Two more arms (issue 23), at the `cpu` preset's shape, the one every RL run here trains
at: `--tiny-envs` (32) envs x `--tiny-steps` (16) steps, minibatches of
`--tiny-minibatch` (128), 4 epochs, the batched in-process back end
(`BackendConfig.batched`: one policy forward for all envs, one sim call per scene), its
compiled step and policy passes (`BackendConfig.compile_step`, `RLConfig.compile_policy`;
they compile in the warm-up) and its candidates (K = 5 spread over modes, noisy starts,
H = 6):
- tiny_state: a fresh `tiny_state` policy (no cameras);
- tiny_images: a fresh `tiny` policy, six cameras rendered at 112x64.
Their scenes are the first `--tiny-scenes` train seeds (default 32, as the other arms), so
how many envs share a scene (one batched sim call) depends on the draw.
JSON keys: collect_steps_per_s_images, loop_steps_per_s_images, collect_steps_per_s_state,
loop_steps_per_s_state, collect_steps_per_s_tiny_state, loop_steps_per_s_tiny_state,
collect_steps_per_s_tiny_images, loop_steps_per_s_tiny_images,
collect_steps_per_s_ros, loop_steps_per_s_ros, ros_over_inprocess
(wall-time ratio of the whole loop, images), matmul_gflop_per_s,
`goals.<key>.{goal, value, met}` (issue 11's targets) and `arms.<arm>` with the details
(`gflop_per_env_step.{collect, update, total}` among them).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torch.utils._python_dispatch import _disable_current_modes
from torch.utils.flop_counter import FlopCounterMode

from gsdrive_msgs_py.core import nuscenes_rig
from gsdrive_policy.core.config import get_config
from gsdrive_policy.core.policy import GSDrivePolicy
from gsdrive_sim.core.scenario import cached_scenario, split_seeds
from training.rl.backend import BackendConfig
from training.rl.ppo import (
    Args,
    PPOTrainer,
    initial_policy,
    make_backend,
    policy_pass,
    preset_args,
)
from training.rl.ppo_math import PPOConfig
from training.rl.ros_backend import RosBackendConfig

SCENES = 32
# Issue 11's goals on this 2-core CPU: key -> (goal, 'min' = at least / 'max' = at most).
GOALS = {
    'collect_steps_per_s_images': (30.0, 'min'),
    'loop_steps_per_s_images': (10.0, 'min'),
    'loop_steps_per_s_state': (300.0, 'min'),
    'ros_over_inprocess': (1.5, 'max'),
    'loop_steps_per_s_tiny_state': (300.0, 'min'),  # issue 23's goals
    'collect_steps_per_s_tiny_images': (30.0, 'min'),
}
ARMS = ('images', 'state', 'tiny_state', 'tiny_images', 'ros')
SECTIONS = (
    'env_step',
    'scene_build',
    'render',
    'policy_forward',
    'reference_forward',
    'candidates',
    'probe',
    'ppo_update',
)


def matmul_gflop_per_s(repeats: int = 50) -> float:
    """fp32 GEMM rate of this machine at torch's thread count (median of `repeats`)."""
    a, b = torch.randn(1024, 256), torch.randn(256, 1024)
    for _ in range(5):
        a @ b
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * 1024 * 256 * 1024 / statistics.median(times) / 1e9


def counted_update(trainer: PPOTrainer) -> tuple[float, float]:
    """GFLOP of one collection and one update of `trainer`, counted by torch.

    The probe runs outside the counter: a compiled graph meeting a dispatch mode falls
    back to eager for the rest of the process, and its kernels are no matmuls anyway.
    So does the step (`BackendConfig.compile_step`: the same fallback). The policy's
    passes run eagerly here (`RLConfig.compile_policy`), so their matmuls are counted.
    """
    backend = trainer.backend
    probe, step = backend.probe, backend.step
    compiled = trainer.policy_pass, trainer.sample_candidates
    trainer.policy_pass, trainer.sample_candidates = policy_pass, trainer.policy.sample_candidates

    def uncounted(fn):
        def call(*args, **kwargs):
            with _disable_current_modes():
                return fn(*args, **kwargs)

        return call

    fast = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)  # count attention's matmuls
    backend.probe, backend.step = uncounted(probe), uncounted(step)
    try:
        with FlopCounterMode(display=False) as collect:
            rollout = trainer.collect()
        with FlopCounterMode(display=False) as update:
            trainer.update(rollout)
    finally:
        del backend.probe, backend.step  # the class's methods again
        trainer.policy_pass, trainer.sample_candidates = compiled
        torch.backends.mha.set_fastpath_enabled(fast)
    return collect.get_total_flops() / 1e9, update.get_total_flops() / 1e9


def run_arm(args: Args, policy: GSDrivePolicy, rig, updates: int, warmup: int) -> dict:
    """`warmup` + `updates` PPO updates of one trainer; medians of the measured ones, then
    one counted update (`counted_update`)."""
    backend = make_backend(args, policy.cfg, rig)
    try:
        preload = getattr(backend, 'preload', None)  # the ROS arm's nodes preloaded theirs
        if preload is not None:
            preload()
        trainer = PPOTrainer(policy, backend, args)
        steps = args.ppo.num_envs * args.ppo.num_steps
        collect_s, update_s, grad_steps = [], [], []
        shares: dict[str, list[float]] = {name: [] for name in SECTIONS}
        for u in range(warmup + updates):
            trainer.timer.reset()
            t0 = time.perf_counter()
            rollout = trainer.collect()
            t1 = time.perf_counter()
            stats = trainer.update(rollout)
            t2 = time.perf_counter()
            if u < warmup:
                continue
            grad_steps.append(stats.gradient_steps)
            collect_s.append(t1 - t0)
            update_s.append(t2 - t1)
            seconds = trainer.timer.seconds()
            for name in SECTIONS:
                shares[name].append(seconds.get(name, 0.0) / (t2 - t0))
        gflop_collect, gflop_update = counted_update(trainer)
    finally:
        close = getattr(backend, 'close', None)
        if close is not None:
            close()
    collect, update = statistics.median(collect_s), statistics.median(update_s)
    loop = statistics.median([c + u for c, u in zip(collect_s, update_s, strict=True)])
    return {
        'config': policy.cfg.name,
        'backend': args.backend_kind,
        'env_steps_per_update': steps,
        'updates_measured': updates,
        'collect_s_median': round(collect, 4),
        'update_s_median': round(update, 4),
        'loop_s_median': round(loop, 4),
        'collect_steps_per_s': round(steps / collect, 3),
        'loop_steps_per_s': round(steps / loop, 3),
        'share_of_loop': {name: round(statistics.median(v), 4) for name, v in shares.items()},
        'gflop_per_env_step': {
            'collect': round(gflop_collect / steps, 4),
            'update': round(gflop_update / steps, 4),
            'total': round((gflop_collect + gflop_update) / steps, 4),
        },
        'gradient_steps': grad_steps,
        'collect_s': [round(x, 4) for x in collect_s],
        'update_s': [round(x, 4) for x in update_s],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, required=True)
    parser.add_argument('--updates', type=int, default=3, help='measured updates per arm')
    parser.add_argument('--warmup', type=int, default=2, help='unmeasured first updates')
    parser.add_argument(
        '--ros-warmup',
        type=int,
        default=6,
        help='unmeasured first updates of the ROS arm: each of its 4 nodes '
        'compiles its probe on its first probe in each agent mode',
    )
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--skip-ros', action='store_true', help='no ROS arm (no sim nodes)')
    parser.add_argument('--device', default='cpu')
    parser.add_argument(
        '--arms',
        nargs='+',
        choices=ARMS,
        default=list(ARMS),
        help='arms to run (ros also needs no --skip-ros)',
    )
    parser.add_argument('--tiny-envs', type=int, default=32)
    parser.add_argument('--tiny-minibatch', type=int, default=128)
    parser.add_argument('--tiny-steps', type=int, default=16)
    parser.add_argument('--tiny-scenes', type=int, default=SCENES)
    parser.add_argument(
        '--tiny-envs-per-scene',
        type=int,
        default=None,
        help="envs sharing a scene (BackendConfig.envs_per_scene; default: the cpu preset's)",
    )
    opts = parser.parse_args()

    for seed in split_seeds('train')[:SCENES]:
        cached_scenario(seed)
    with tempfile.TemporaryDirectory() as tmp:
        base = Args(
            out_dir=Path(tmp),
            seed=opts.seed,
            device=opts.device,
            progress=False,
            ppo=PPOConfig(value_warmup_updates=0),
            backend=BackendConfig(compile_probe=True, scene_count=SCENES, max_cached_sims=SCENES),
        )
        arms: dict[str, dict] = {}
        ros = not opts.skip_ros and 'ros' in opts.arms
        if 'images' in opts.arms:
            policy, rig = initial_policy(base)
            # With the ROS arm, the images arm warms up as long: both back ends give the
            # same trajectories for a seed, so both then measure the same updates (the same
            # KL early stops, the same gradient steps) and their ratio is the back ends'.
            arms['images'] = run_arm(
                base, policy, rig, opts.updates, opts.ros_warmup if ros else opts.warmup
            )
        if 'state' in opts.arms:
            state_args = dataclasses.replace(base, init=None, config='image_free')
            state_policy = GSDrivePolicy(get_config('image_free'), seed=opts.seed).to(opts.device)
            arms['state'] = run_arm(state_args, state_policy, None, opts.updates, opts.warmup)
        for arm, config in (('tiny_state', 'tiny_state'), ('tiny_images', 'tiny')):
            if arm not in opts.arms:
                continue
            cpu = preset_args('cpu')
            tiny_args = dataclasses.replace(
                cpu,
                out_dir=Path(tmp),
                seed=opts.seed,
                device=opts.device,
                progress=False,
                init=None,
                config=config,
                ppo=dataclasses.replace(
                    cpu.ppo,
                    num_envs=opts.tiny_envs,
                    num_steps=opts.tiny_steps,
                    minibatch_size=opts.tiny_minibatch,
                    value_warmup_updates=0,
                ),
                backend=dataclasses.replace(
                    cpu.backend,
                    scene_count=opts.tiny_scenes,
                    max_cached_sims=opts.tiny_scenes,
                    envs_per_scene=opts.tiny_envs_per_scene or cpu.backend.envs_per_scene,
                ),
            )
            tiny = GSDrivePolicy(get_config(config), seed=opts.seed).to(opts.device)
            tiny_rig = (
                nuscenes_rig(tiny.cfg.image_width, tiny.cfg.image_height)
                if tiny.cfg.use_images
                else None
            )
            arms[arm] = run_arm(tiny_args, tiny, tiny_rig, opts.updates, opts.warmup)
            arms[arm].update(
                num_envs=opts.tiny_envs,
                num_steps=opts.tiny_steps,
                envs_per_scene=tiny_args.backend.envs_per_scene,
            )
        if ros:
            ros_args = dataclasses.replace(
                base,
                backend_kind='ros',
                ros=RosBackendConfig(
                    namespaces=tuple(f'/bench_rl{i}' for i in range(base.ppo.num_envs)),
                    scene_count=SCENES,
                    start_nodes=True,
                    compile_probe=True,
                    device=opts.device,
                    preload_scenes=True,
                    node_cached_scenes=SCENES,
                    discovery_timeout_s=600.0,
                    log_dir=Path(tmp) / 'nodes',
                    call_timeout_s=900.0,
                ),
            )  # the nodes' compiles
            policy, rig = initial_policy(base)
            arms['ros'] = run_arm(ros_args, policy, rig, opts.updates, opts.ros_warmup)

    gemm = matmul_gflop_per_s()
    for res in arms.values():
        res['steps_per_s_if_all_flops_at_matmul_rate'] = round(
            gemm / res['gflop_per_env_step']['total'], 1
        )
    out = {
        'torch_threads': torch.get_num_threads(),
        'cpu_count': os.cpu_count(),
        'load_avg_1min': round(os.getloadavg()[0], 2),
        'platform': platform.platform(),
        'device': opts.device,
        'seed': opts.seed,
        'num_envs': base.ppo.num_envs,
        'num_steps': base.ppo.num_steps,
        'num_candidates': base.reward.num_candidates,
        'horizon': base.reward.horizon,
    }
    out['matmul_gflop_per_s'] = round(gemm, 1)
    for arm, res in arms.items():
        out[f'collect_steps_per_s_{arm}'] = res['collect_steps_per_s']
        out[f'loop_steps_per_s_{arm}'] = res['loop_steps_per_s']
    if 'ros' in arms:
        out['ros_over_inprocess'] = round(
            arms['ros']['loop_s_median'] / arms['images']['loop_s_median'], 3
        )
    out['goals'] = {
        key: {
            'goal': goal,
            'value': out[key],
            'met': out[key] >= goal if kind == 'min' else out[key] <= goal,
        }
        for key, (goal, kind) in GOALS.items()
        if key in out
    }
    out['arms'] = arms
    opts.out.parent.mkdir(parents=True, exist_ok=True)
    opts.out.write_text(json.dumps(out, indent=2) + '\n')
    print(json.dumps({k: v for k, v in out.items() if k != 'arms'}, indent=2))


if __name__ == '__main__':
    main()
