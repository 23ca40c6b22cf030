"""Does a live run hold up? The sim node in realtime at 10 Hz with the policy node, per
camera resolution, `--minutes` each (10 by default).

    python bench/soak.py --out artifacts/bench/soak.json [--minutes 10 | --minutes 30 10] \
        [--rate-hz 10] [--sizes 224x128 448x256]

Both nodes run as their installed executables (the sim with `auto_reset`, so episodes
follow each other for the whole run; the policy with its shipped checkpoint), each with
`--node-threads` torch threads (1: the two nodes run concurrently on 2 cores). This
process listens to the sim's odometry and step_info, the policy's actions and
`/diagnostics`, and samples both processes' RSS (/proc) every `--rss-period-s`. The JSON:

- `sim_rate_hz`: steps per second achieved (step_info messages / wall time);
- `action_rate_ratio`: observations answered by an action stamped with them, over the
  observations published (1.0: the policy kept up; an episode's last observation, which
  the sim never steps from, is answered too);
- `latency_ms_p50`, `latency_ms_p95`: from an observation's odometry arriving here to the
  action stamped with it arriving here (what the policy node adds, transport included);
- `stale_action_brakes`: sim log lines, during the measured run, saying it braked for lack
  of a fresh action (throttled to one per 2 s);
- `dropped_frames`: input sets the policy's synchroniser dropped (its diagnostics);
- `episodes`: episodes ended during the run;
- `rss_mb`: per process, the samples [t_s, MB]; `rss_slope_mb_per_min` after the first
  minute; `rss_growth_fraction`: the worst process's growth after the first minute, the
  median of the last tenth of its samples over that of the first tenth, minus 1
  (`--rescore` recomputes both from a saved report's samples);
- `crashed`: a node died (its exit code and the end of its log are in `errors`).

One such report per size under `runs` ('224x128', ...), and `summary`: per size the sim
rate, the action rate ratio and each node's RSS slope [MB/min].
Goals (issues 10, 25): sim_rate_hz within 5 % of rate_hz, action_rate_ratio within 5 % of
1, rss_growth_fraction < 0.02 and the sim's slope < 0.1 MB a minute (over 30 minutes), no
crash.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor

from gsdrive_interfaces.msg import AnchorAction, StepInfo
from gsdrive_msgs_py.core import Topics
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import RELIABLE_QOS
from gsdrive_sim.core.sim import EPISODE_EVENTS
from training.ros_processes import NodeProcess, executable

BRAKE_LINE = re.compile(r'no action for .* braking')


def rss_mb(pid: int) -> float | None:
    """Resident set size of a process [MB] (None when it is gone)."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class _Listener:
    def __init__(self, topics: Topics) -> None:
        self.context = rclpy.Context()
        self.context.init()
        self.node = rclpy.create_node('gsdrive_soak', context=self.context)
        self.lock = threading.Lock()
        self.steps = 0
        self.episodes = 0
        self.actions = 0
        self.observations = 0
        self.answered = 0
        self.obs_wall: dict[int, float] = {}
        self.latencies_ms: list[float] = []
        self.dropped = 0
        n = self.node
        n.create_subscription(Odometry, topics.odometry, self._on_odom, RELIABLE_QOS)
        n.create_subscription(StepInfo, topics.step_info, self._on_step, RELIABLE_QOS)
        n.create_subscription(AnchorAction, topics.action, self._on_action, RELIABLE_QOS)
        n.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, RELIABLE_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(n)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 (the spin ends at shutdown)
            pass

    def _on_odom(self, msg: Odometry) -> None:
        with self.lock:
            self.observations += 1
            self.obs_wall[codecs.stamp_to_ns(msg.header.stamp)] = time.monotonic()
            if len(self.obs_wall) > 256:  # stamps restart each episode: keep it short
                self.obs_wall.pop(next(iter(self.obs_wall)))

    def _on_step(self, msg: StepInfo) -> None:
        with self.lock:
            self.steps += 1
            self.episodes += any(getattr(msg, e) for e in EPISODE_EVENTS)

    def _on_action(self, msg: AnchorAction) -> None:
        now = time.monotonic()
        with self.lock:
            self.actions += 1
            sent = self.obs_wall.pop(codecs.stamp_to_ns(msg.header.stamp), None)
            if sent is not None:
                self.answered += 1
                self.latencies_ms.append((now - sent) * 1e3)

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.hardware_id.endswith('gsdrive_policy'):
                for kv in status.values:
                    if kv.key == 'dropped_sets':
                        with self.lock:
                            self.dropped = max(self.dropped, int(kv.value))

    def counts(self) -> tuple[int, int, int, int]:
        """(sim steps, actions, observations, observations answered) so far."""
        with self.lock:
            return self.steps, self.actions, self.observations, self.answered

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


GROWTH_WINDOW = 0.1  # growth compares the medians of the first and last tenth of samples


def _rss_stats(samples: list[tuple[float, float]], warmup_s: float) -> dict:
    """Slope (least squares) and growth of one process's RSS after the warm-up.

    Growth is (median of the last window - median of the first) / the first, each window a
    tenth of the samples (at least 3): the sim's RSS swings by +-30 MB around a flat mean as
    each reset hands freed heap back to the OS, so two single samples measured the swing
    (a 30-minute run at 0.03 MB a minute read 7 % from one low first sample)."""
    late = [(t, m) for t, m in samples if t >= warmup_s]
    if len(late) < 2:
        return {'growth_fraction': None, 'slope_mb_per_min': None}
    t, m = np.array(late).T
    w = max(3, int(round(GROWTH_WINDOW * m.size)))
    first, last = float(np.median(m[:w])), float(np.median(m[-w:]))
    return {
        'growth_fraction': (last - first) / first,
        'slope_mb_per_min': float(np.polyfit(t / 60.0, m, 1)[0]),
    }


def rss_summary(rss: dict[str, list], warmup_s: float) -> dict:
    """`rss_slope_mb_per_min` per process and the worst `rss_growth_fraction`."""
    stats = {n: _rss_stats(s, warmup_s) for n, s in rss.items()}
    growth = [s['growth_fraction'] for s in stats.values() if s['growth_fraction'] is not None]
    return {
        'rss_slope_mb_per_min': {n: s['slope_mb_per_min'] for n, s in stats.items()},
        'rss_growth_fraction': max(growth) if growth else None,
    }


def soak(args: argparse.Namespace, width: int, height: int) -> dict:
    """One run at `width` x `height` (the report's fields: the module docstring)."""
    ns = args.namespace
    logs = args.out.parent / 'soak_logs' / f'{width}x{height}'
    env = os.environ.copy()
    if args.node_threads > 0:
        env['OMP_NUM_THREADS'] = str(args.node_threads)
    sim = NodeProcess(
        'sim_node',
        [
            executable('gsdrive_sim', 'sim_node'),
            '--ros-args',
            '-r',
            f'__ns:={ns}',
            '-p',
            'mode:=realtime',
            '-p',
            f'rate_hz:={args.rate_hz}',
            '-p',
            'auto_reset:=true',
            '-p',
            f'width:={width}',
            '-p',
            f'height:={height}',
            '-p',
            f'scenario_seed:={args.scenario_seed}',
        ],
        logs / 'sim_node.log',
        env=env,
    )
    policy = NodeProcess(
        'policy_node',
        [executable('gsdrive_policy', 'policy_node'), '--ros-args', '-r', f'__ns:={ns}'],
        logs / 'policy_node.log',
        env=env,
    )
    procs = {'sim_node': sim, 'policy_node': policy}
    listener = _Listener(Topics(ns))
    errors: list[str] = []
    rss: dict[str, list[tuple[float, float]]] = {k: [] for k in procs}
    try:
        sim.wait_for_output('reset: procedural scenario', 180)
        policy.wait_for_output('ready', 180)
        # Measure from the first answered step on (start-up is not the soak).
        deadline = time.monotonic() + 120
        while listener.counts()[1] == 0 and time.monotonic() < deadline:
            time.sleep(0.1)
        steps0, actions0, obs0, answered0 = listener.counts()
        log_mark = len(sim.output())
        with listener.lock:  # observations published before the window do not count
            listener.latencies_ms.clear()
            listener.obs_wall.clear()
        t0 = time.monotonic()
        next_sample = t0
        while (now := time.monotonic()) - t0 < args.minutes * 60.0:
            if now >= next_sample:
                for name, p in procs.items():
                    mb = rss_mb(p.pid)
                    if mb is not None:
                        rss[name].append((round(now - t0, 1), round(mb, 1)))
                next_sample += args.rss_period_s
            dead = [n for n, p in procs.items() if not p.alive()]
            if dead:
                errors += [
                    f'{n} exited with {procs[n].popen.poll()}:\n{procs[n].tail()}' for n in dead
                ]
                break
            time.sleep(0.2)
        wall = time.monotonic() - t0
        steps1, actions1, obs1, answered1 = listener.counts()
        brakes = len(BRAKE_LINE.findall(sim.output()[log_mark:]))
    finally:
        codes = {n: p.stop() for n, p in procs.items()}
        listener.close()
    steps, actions = steps1 - steps0, actions1 - actions0
    observations, answered = obs1 - obs0, answered1 - answered0
    lat = np.array(listener.latencies_ms) if listener.latencies_ms else np.array([np.nan])
    return {
        'duration_s': round(wall, 1),
        'rate_hz_target': args.rate_hz,
        'sim_rate_hz': round(steps / wall, 3) if wall > 0 else None,
        'sim_steps': steps,
        'actions': actions,
        'observations': observations,
        'action_rate_ratio': round(answered / observations, 4) if observations else None,
        'latency_ms_p50': round(float(np.nanpercentile(lat, 50)), 2),
        'latency_ms_p95': round(float(np.nanpercentile(lat, 95)), 2),
        'stale_action_brakes': brakes,
        'dropped_frames': listener.dropped,
        'episodes': listener.episodes,
        'rss_mb': rss,
        **rss_summary(rss, args.warmup_s),
        'warmup_s': args.warmup_s,
        'crashed': bool(errors),
        'errors': errors,
        'exit_codes': codes,
        'image_size': [width, height],
        'node_threads': args.node_threads,
        'cpu_count': os.cpu_count(),
        'loadavg_1min_after': round(os.getloadavg()[0], 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, required=True, help='JSON report')
    parser.add_argument(
        '--minutes',
        type=float,
        nargs='+',
        default=[10.0],
        help='length of each run [min]: one value for every size, or one '
        'per size (e.g. --minutes 30 10)',
    )
    parser.add_argument('--rate-hz', type=float, default=10.0)
    parser.add_argument(
        '--sizes',
        nargs='+',
        default=['224x128', '448x256'],
        help='camera sizes WIDTHxHEIGHT, one run each',
    )
    parser.add_argument('--rss-period-s', type=float, default=10.0)
    parser.add_argument(
        '--warmup-s',
        type=float,
        default=60.0,
        help='RSS growth is measured after this much of the run',
    )
    parser.add_argument('--scenario-seed', type=int, default=10000)
    parser.add_argument('--namespace', default='/gsdrive_soak')
    parser.add_argument(
        '--node-threads',
        type=int,
        default=1,
        help='OMP_NUM_THREADS of each node (0: torch default, one per core; '
        'two nodes of 2 threads on 2 cores made 2.6 of 10 Hz)',
    )
    parser.add_argument(
        '--rescore',
        action='store_true',
        help='recompute the RSS statistics and summary of the report at '
        '--out from its samples, and rewrite it (no run)',
    )
    args = parser.parse_args()
    if args.rescore:
        report = json.loads(args.out.read_text())
        for size, r in report['runs'].items():
            summary = rss_summary(r['rss_mb'], r['warmup_s'])
            r.update(summary)
            report['summary'][size].update(summary)
        args.out.write_text(json.dumps(report, indent=1) + '\n')
        print(json.dumps(report['summary'], indent=1))  # noqa: T201
        return
    if len(args.minutes) not in (1, len(args.sizes)):
        parser.error(
            f'--minutes takes one value or one per size ({len(args.sizes)}), got '
            f'{len(args.minutes)}'
        )
    minutes = dict(
        zip(
            args.sizes,
            args.minutes * len(args.sizes) if len(args.minutes) == 1 else args.minutes,
            strict=True,
        )
    )
    runs = {}
    for size in args.sizes:
        width, height = (int(v) for v in size.lower().split('x'))
        runs[size] = soak(
            argparse.Namespace(**{**vars(args), 'minutes': minutes[size]}), width, height
        )
    summary = {
        size: {
            'minutes': minutes[size],
            'sim_rate_hz': r['sim_rate_hz'],
            'rate_hz_target': r['rate_hz_target'],
            'action_rate_ratio': r['action_rate_ratio'],
            'latency_ms_p50': r['latency_ms_p50'],
            'rss_slope_mb_per_min': r['rss_slope_mb_per_min'],
            'rss_growth_fraction': r['rss_growth_fraction'],
            'episodes': r['episodes'],
            'crashed': r['crashed'],
        }
        for size, r in runs.items()
    }
    report = {'minutes': minutes, 'summary': summary, 'runs': runs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + '\n')
    print(json.dumps(summary, indent=1))  # noqa: T201


if __name__ == '__main__':
    main()
