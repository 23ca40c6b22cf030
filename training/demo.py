"""`make demo`: the ROS stack drives held-out scenes end to end, and a report shows how well.

    make demo                        # 5 test scenes; DEMO_SCENES=10 make demo for more
    python -m training.demo --scenes 5 --out artifacts/demo

What it does:

1. **Over ROS**, as a user runs the stack: the installed `sim_node` (lockstep) and
   `policy_node` (the shipped default policy, or `--checkpoint`) as separate processes,
   and the project's `record` executable writing one MCAP per episode. The first scene is
   the sim's start-up episode; every later one starts through the sim's `sim/reset`
   service. Each episode runs to its end (route complete, time limit, or a failure), read
   from `sim/step_info`.
2. **In-process**, on the same scenes and reset seeds: the batched simulator core drives
   the same policy (its observation built by `observation_from_core`, the function the
   policy node uses, from the same renders), the camera policies that ship beside it
   (the IL policy `il_small.pt`, the default before DAgger, and the GSDrive RL policy
   `gsdrive_small.pt` trained from it, or `--rl-checkpoint`; `--no-rl` skips both), the
   rule-based expert (privileged: the upper bound) and the constant-velocity lane keeper
   (the lower bound).
   Lockstep is
   deterministic, so the ROS and the in-process policy rows must agree; the report says by
   how much they differ.
3. **Artifacts** under `--out`: `episodes/*.mcap` (Foxglove opens them), `metrics.json`,
   `report.md` (methods x metrics, per-scene rows), a bird's-eye PNG per ROS episode,
   a six-camera PNG of the moment before the episode's first failure (or its midpoint),
   an MP4 of one episode (cameras beside the bird's-eye view), and the nodes' logs.

It exits with 1 when a node died or an episode could not finish, and prints the table.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import rclpy
import torch
import tyro
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from tqdm import tqdm

from gsdrive_interfaces.msg import StepInfo
from gsdrive_interfaces.srv import Reset
from gsdrive_msgs_py.core import Topics, nuscenes_rig
from gsdrive_msgs_py.core.episode import EpisodeReader, Frame
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import RELIABLE_QOS
from gsdrive_policy.core.checkpoint import load_checkpoint
from gsdrive_sim.core.drive import constant_velocity_driver, expert_driver
from gsdrive_sim.core.scenario import cached_scenario, split_seeds
from gsdrive_sim.core.sim import EPISODE_EVENTS, SimConfig
from training import visualize as vis
from training.closed_loop import (
    TABLE,
    EpisodeResult,
    evaluate_methods,
    json_default,
    policy_driver,
    trace_to_log,
)
from training.driving_metrics import (
    EpisodeLog,
    EpisodeMetrics,
    aggregate,
    episode_log_from_mcap,
    episode_metrics,
)
from training.ros_processes import NodeProcess, NodeProcessError, executable

log = logging.getLogger('training.demo')

RECORDER_NODE = 'gsdrive_record'
SIM_NODE = 'gsdrive_sim'
RESET_SEED = 0  # every episode's reset seed (the sim's start-up episode uses 0)
RL_CHECKPOINT = 'gsdrive_small.pt'  # beside the default policy in gsdrive_policy's models/
IL_CHECKPOINT = 'il_small.pt'  # the IL camera policy (the default before DAgger), beside it

# Method keys of the report, in table order, and their row names.
METHODS = {
    'policy_ros': 'default policy, over ROS',
    'policy': 'default policy, in-process',
    'il_policy': 'IL camera policy, in-process',
    'rl_policy': 'GSDrive RL policy, in-process',
    'expert': 'expert (privileged)',
    'constant_velocity': 'constant velocity',
}


class DemoError(RuntimeError):
    """The demo could not finish: a node died or an episode did not end."""


@dataclass(frozen=True)
class Args:
    """Drive held-out scenes with the ROS stack and in-process, and report."""

    out: Path = Path('artifacts/demo')
    """Folder of the artifacts (its episodes/ and pictures are replaced)."""
    scenes: int = 5
    """How many scenes: the first of the split's seeds."""
    split: str = 'test'
    """Scene split ('test': held-out scenes)."""
    checkpoint: Path | None = None
    """Policy checkpoint (default: the one that ships with gsdrive_policy)."""
    width: int = 224
    """Camera width [px] of the sim node (the shipped policy trained on 224 x 128)."""
    height: int = 128
    namespace: str = '/gsdrive_demo'
    """Namespace of the demo's nodes (kept apart from a stack already running)."""
    start_timeout_s: float = 180.0
    """Longest wait for a node to start [s]."""
    stall_timeout_s: float = 90.0
    """An episode fails when no step happens for this long [s]."""
    in_process: bool = True
    """Also drive the scenes in-process (the policy, the camera IL and RL policies, the
    expert, constant velocity)."""
    rl_checkpoint: Path | None = None
    """The RL policy driven beside the default one in-process (default: the GSDrive
    checkpoint that ships with gsdrive_policy, `models/gsdrive_small.pt`)."""
    rl: bool = True
    """Drive the shipped camera policies (IL and RL) in-process too (`--no-rl`: neither)."""
    video: bool = True
    """Write the MP4 of one episode."""


# ---- over ROS --------------------------------------------------------------------------


class _Monitor:
    """The demo's own node: step_info and odometry of the sim, and the reset client."""

    def __init__(self, topics: Topics) -> None:
        # A context of its own: the caller may have rclpy initialised already.
        self.context = rclpy.Context()
        self.context.init()
        self.node: Node = rclpy.create_node('gsdrive_demo', context=self.context)
        self.topics = topics
        self.lock = threading.Lock()
        self.steps: list[StepInfo] = []
        self.last_odom_ns = -1
        self.last_step_wall = time.monotonic()
        self.node.create_subscription(StepInfo, topics.step_info, self._on_step, RELIABLE_QOS)
        self.node.create_subscription(Odometry, topics.odometry, self._on_odom, RELIABLE_QOS)
        self.reset_client = self.node.create_client(Reset, topics.srv_reset)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 (shutdown races end the spin; nothing to do)
            pass

    def _on_step(self, msg: StepInfo) -> None:
        with self.lock:
            self.steps.append(msg)
            self.last_step_wall = time.monotonic()

    def _on_odom(self, msg: Odometry) -> None:
        with self.lock:
            self.last_odom_ns = codecs.stamp_to_ns(msg.header.stamp)

    def steps_since(self, mark: int) -> list[StepInfo]:
        with self.lock:
            return self.steps[mark:]

    def recording_everything(self) -> bool:
        """Does the recorder subscribe to every topic the sim publishes?"""
        sim_topics = [
            t
            for t, _ in self.node.get_topic_names_and_types()
            if self.topics.owns(t)
            and any(i.node_name == SIM_NODE for i in self.node.get_publishers_info_by_topic(t))
        ]
        return bool(sim_topics) and all(
            any(i.node_name == RECORDER_NODE for i in self.node.get_subscriptions_info_by_topic(t))
            for t in sim_topics
        )

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


@dataclass(frozen=True)
class RosEpisode:
    """One episode driven over ROS."""

    scene_seed: int
    mcap: Path
    outcome: str
    steps: int
    wall_s: float


def _outcome(msg: StepInfo) -> str | None:
    for name in EPISODE_EVENTS:
        if getattr(msg, name):
            return name
    return None


def _wait(predicate, timeout_s: float, what: str, procs: Sequence[NodeProcess]) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        for p in procs:
            p.check_alive()
        if time.monotonic() > deadline:
            raise DemoError(f'timed out after {timeout_s:.0f} s waiting for {what}')
        time.sleep(0.05)


def drive_over_ros(args: Args, seeds: Sequence[int], out: Path) -> list[RosEpisode]:
    """Drive `seeds` with the installed sim, policy and recorder executables."""
    topics = Topics(args.namespace)
    logs, episodes_dir = out / 'logs', out / 'episodes'
    episodes_dir.mkdir(parents=True, exist_ok=True)
    sim_argv = [
        executable('gsdrive_sim', 'sim_node'),
        '--ros-args',
        '-r',
        f'__ns:={args.namespace}',
        '-p',
        f'scenario_seed:={seeds[0]}',
        '-p',
        'mode:=lockstep',
        '-p',
        f'width:={args.width}',
        '-p',
        f'height:={args.height}',
    ]
    policy_argv = [
        executable('gsdrive_policy', 'policy_node'),
        '--ros-args',
        '-r',
        f'__ns:={args.namespace}',
    ]
    if args.checkpoint is not None:
        policy_argv += ['-p', f'checkpoint:={args.checkpoint.resolve()}']
    sim_config = {
        'reactive_agents': False,
        'width': args.width,
        'height': args.height,
        'mode': 'lockstep',
    }
    record_exe = executable('gsdrive_msgs_py', 'record')

    monitor = _Monitor(topics)
    procs: list[NodeProcess] = []
    results: list[RosEpisode] = []
    try:
        sim = NodeProcess('sim_node', sim_argv, logs / 'sim_node.log')
        procs.append(sim)
        sim.wait_for_output(f'reset: procedural scenario {seeds[0]}', args.start_timeout_s)
        policy: NodeProcess | None = None
        for i, seed in enumerate(seeds):
            t0 = time.monotonic()
            path = episodes_dir / f'{i:02d}_scene_{seed}.mcap'
            rec = NodeProcess(
                f'record (scene {seed})',
                [
                    record_exe,
                    '--ros-args',
                    '-p',
                    f'output:={path}',
                    '-p',
                    'overwrite:=true',
                    '-r',
                    f'__ns:={args.namespace}',
                    '-p',
                    'source:=sim',
                    '-p',
                    f"scene_id:='{seed}'",
                    '-p',
                    f'seed:={RESET_SEED}',
                    '-p',
                    f"sim_config_json:='{json.dumps(sim_config)}'",
                ],
                logs / f'record_{i:02d}.log',
            )
            procs.append(rec)
            _wait(
                monitor.recording_everything,
                args.start_timeout_s,
                f'the recorder of scene {seed} to subscribe',
                procs,
            )
            time.sleep(0.5)  # graph seen; let DDS match the endpoints too
            mark = len(monitor.steps_since(0))
            if policy is None:  # the sim's start-up episode is the first scene
                policy = NodeProcess('policy_node', policy_argv, logs / 'policy_node.log')
                procs.append(policy)
            else:
                _reset(monitor, seed, procs, args.start_timeout_s)
            steps = _drive_episode(monitor, mark, seed, procs, args.stall_timeout_s)
            last = steps[-1]
            final_ns = codecs.stamp_to_ns(last.stamp)
            _wait(
                lambda fn=final_ns: monitor.last_odom_ns >= fn, 10.0, 'the last observation', procs
            )
            time.sleep(0.3)  # the recorder gets what the monitor got
            rc = rec.stop()
            procs.remove(rec)
            if rc != 0:
                raise DemoError(f'the recorder of scene {seed} exited with {rc}:\n{rec.tail()}')
            results.append(
                RosEpisode(
                    seed, path, _outcome(last) or 'unknown', len(steps), time.monotonic() - t0
                )
            )
        codes = {p.name: p.stop() for p in reversed(procs)}
        procs.clear()
        bad = {n: c for n, c in codes.items() if c != 0}
        if bad:
            raise DemoError(f'nodes exited with errors: {bad} (logs in {logs})')
    except NodeProcessError as exc:
        raise DemoError(str(exc)) from exc
    finally:
        for p in procs:
            p.kill()
        monitor.close()
    return results


def _reset(monitor: _Monitor, seed: int, procs: Sequence[NodeProcess], timeout_s: float) -> None:
    client = monitor.reset_client
    _wait(lambda: client.service_is_ready(), timeout_s, 'the sim/reset service', procs)
    future = client.call_async(Reset.Request(scene_id=str(seed), seed=RESET_SEED))
    _wait(future.done, timeout_s, f'the reset to scene {seed}', procs)
    res = future.result()
    if not res.success:
        raise DemoError(f'reset to scene {seed} failed: {res.message}')


def _drive_episode(
    monitor: _Monitor, mark: int, seed: int, procs: Sequence[NodeProcess], stall_timeout_s: float
) -> list[StepInfo]:
    """Wait (with a progress bar) until the episode's step_info says it ended."""
    limit = cached_scenario(seed).time_limit_steps
    monitor.last_step_wall = time.monotonic()
    with tqdm(total=limit, desc=f'scene {seed} over ROS', unit='step', leave=True) as bar:
        while True:
            steps = monitor.steps_since(mark)
            bar.update(len(steps) - bar.n)
            if steps and _outcome(steps[-1]) is not None:
                bar.set_postfix_str(_outcome(steps[-1]))
                return steps
            for p in procs:
                p.check_alive()
            if time.monotonic() - monitor.last_step_wall > stall_timeout_s:
                raise DemoError(
                    f'scene {seed}: no step for {stall_timeout_s:.0f} s after '
                    f'step {len(steps)} (logs beside the episodes)'
                )
            time.sleep(0.05)


# ---- in-process ------------------------------------------------------------------------


def drive_in_process(args: Args, seeds: Sequence[int]) -> list[EpisodeResult]:
    """The policy, the RL policy, the expert and constant velocity on the same scenes,
    no ROS."""
    ckpt = load_checkpoint(args.checkpoint or _default_checkpoint(), 'cpu')
    rig = nuscenes_rig(args.width, args.height)  # the sim node's rig
    drivers = {'policy': policy_driver(ckpt.policy, rig, wire=True)}
    if args.rl:
        il = load_checkpoint(_default_checkpoint().with_name(IL_CHECKPOINT), 'cpu')
        drivers['il_policy'] = policy_driver(il.policy, rig, wire=True)
        rl = load_checkpoint(args.rl_checkpoint or rl_checkpoint(), 'cpu')
        drivers['rl_policy'] = policy_driver(rl.policy, rig, wire=True)
    drivers.update(expert=expert_driver, constant_velocity=constant_velocity_driver)
    return evaluate_methods(drivers, seeds, (False,), SimConfig(), progress=True)


def _default_checkpoint() -> Path:
    from gsdrive_policy.ros.share import default_checkpoint

    return default_checkpoint()


def rl_checkpoint() -> Path:
    """The GSDrive (PPO + probing) checkpoint that ships beside the default IL policy."""
    return _default_checkpoint().with_name(RL_CHECKPOINT)


# ---- report ----------------------------------------------------------------------------


def agreement(ros_log: EpisodeLog, trace_log: EpisodeLog) -> dict:
    """How far the ROS episode's ego path is from the in-process one's."""
    n = min(ros_log.t_s.shape[0], trace_log.t_s.shape[0])
    d = np.hypot(ros_log.x_m[:n] - trace_log.x_m[:n], ros_log.y_m[:n] - trace_log.y_m[:n])
    return {
        'samples_ros': int(ros_log.t_s.shape[0]),
        'samples_in_process': int(trace_log.t_s.shape[0]),
        'max_position_diff_m': float(d.max()) if n else None,
    }


def _table(rows: dict[str, dict]) -> str:
    head = '| method | ' + ' | '.join(h for _, h, _ in TABLE) + ' |'
    lines = [head, '|' + '---|' * (len(TABLE) + 1)]
    for name, agg in rows.items():
        cells = [(fmt.format(agg[k]) if agg.get(k) is not None else '-') for k, _, fmt in TABLE]
        lines.append(f'| {name} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def run(args: Args) -> dict:
    seeds = list(split_seeds(args.split))[: args.scenes]
    if not seeds:
        raise ValueError(f'--scenes must be >= 1, got {args.scenes}')
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    ros = drive_over_ros(args, seeds, out)
    wall_ros = time.perf_counter() - t0
    per_method: dict[str, list[EpisodeMetrics]] = {'policy_ros': []}
    ros_logs = {}
    scenes: list[dict] = []
    for ep in ros:
        ros_log = episode_log_from_mcap(ep.mcap, Topics(args.namespace))
        ros_logs[ep.scene_seed] = ros_log
        m = episode_metrics(ros_log)
        per_method['policy_ros'].append(m)
        scenes.append(
            {
                'scene_seed': ep.scene_seed,
                'method': 'policy_ros',
                'outcome': ep.outcome,
                'steps': ep.steps,
                'mcap': str(ep.mcap),
                'wall_s': round(ep.wall_s, 1),
                **m.to_dict(),
            }
        )
    results: list[EpisodeResult] = []
    t1 = time.perf_counter()
    if args.in_process:
        results = drive_in_process(args, seeds)
        for r in results:
            per_method.setdefault(r.method, []).append(r.metrics)
            row = {
                'scene_seed': r.scene_seed,
                'method': r.method,
                'outcome': r.trace.outcome,
                'steps': int(r.trace.reward.shape[0]),
                **r.metrics.to_dict(),
            }
            if r.method == 'policy':
                row['agreement_with_ros'] = agreement(
                    ros_logs[r.scene_seed], trace_to_log(r.trace)
                )
            scenes.append(row)
    wall_in_process = time.perf_counter() - t1
    summary = {k: aggregate(v) for k, v in per_method.items()}
    report = {
        'meta': {
            'split': args.split,
            'seeds': seeds,
            'reset_seed': RESET_SEED,
            'width': args.width,
            'height': args.height,
            'checkpoint': str(args.checkpoint or _default_checkpoint()),
            'rl_checkpoint': (
                str(args.rl_checkpoint or rl_checkpoint()) if args.in_process and args.rl else None
            ),
            'wall_s_ros': round(wall_ros, 1),
            'wall_s_in_process': round(wall_in_process, 1),
        },
        'summary': summary,
        'episodes': scenes,
    }
    pictures = _pictures(args, ros, ros_logs, out)
    report['meta']['pictures'] = pictures
    report['meta']['wall_s'] = round(time.perf_counter() - t0, 1)
    (out / 'metrics.json').write_text(json.dumps(report, indent=1, default=json_default) + '\n')
    (out / 'report.md').write_text(_markdown(report))
    return report


def _frames(mcap: Path, topics: Topics) -> list[Frame]:
    """The episode's frames with odometry, one per stamp (a republished observation, sent
    again while lockstep waited for the policy, is kept once)."""
    frames: list[Frame] = []
    for f in EpisodeReader(mcap, topics, require_all_cameras=False):
        if f.ego is not None and (not frames or f.stamp_ns > frames[-1].stamp_ns):
            frames.append(f)
    return frames


def episode_pictures(
    ep: RosEpisode, ros_log: EpisodeLog, topics: Topics, out: Path, video: bool
) -> dict[str, str]:
    """A ROS episode's pictures, all from its MCAP: the bird's-eye view (route, lanes, ego
    path by speed, the detected agents, the failure marker), the six cameras before the
    failure (or at the midpoint) and, with `video`, the MP4 of cameras and bird's-eye view.
    """
    frames = _frames(ep.mcap, topics)
    scenario = cached_scenario(ep.scene_seed)
    boxes = valid = None
    if len(frames) == ros_log.t_s.shape[0]:
        boxes, valid = vis.track_boxes(
            [
                (
                    f.detections.track_id,
                    vis.boxes_ego_to_world(
                        f.detections.center_m[:, :2],
                        f.detections.size_m[:, :2],
                        f.detections.yaw_rad,
                        np.array([f.ego.x_m, f.ego.y_m]),
                        f.ego.yaw_rad,
                    ),
                )
                for f in frames
            ]
        )
    else:
        log.warning(
            '%s: %d frames for %d odometry samples; no agents drawn',
            ep.mcap,
            len(frames),
            ros_log.t_s.shape[0],
        )
    episode = vis.episode_arrays_from_log(
        ros_log, agent_boxes=boxes, agent_valid=valid, vehicle=scenario.config.vehicle
    )
    map_ = vis.map_arrays(scenario.road_map)
    last = episode.num_steps - 1
    episode = dataclasses.replace(
        episode, event=vis.failure_event(ep.outcome, episode, last, map_, scenario.road_map)
    )
    failed = episode.event is not None
    title = (
        f'scene {ep.scene_seed}  |  default policy over ROS  |  {ep.outcome}  |  {ep.steps} '
        f'steps  |  mean speed {ros_log.speed_mps.mean():.1f} m/s'
    )
    stem = f'scene_{ep.scene_seed}'
    paths = {'bev': out / 'bev' / f'{stem}.png', 'cameras': out / 'cameras' / f'{stem}.png'}
    for path in paths.values():
        path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(paths['bev']), vis.bev_image(episode, map_, title))
    moment = max(last - 1, 0) if failed else last // 2
    if moment < len(frames):
        what = f'before {ep.outcome}' if failed else 'midpoint'
        f = frames[moment]
        t_s = (f.stamp_ns - frames[0].stamp_ns) / 1e9
        cv2.imwrite(
            str(paths['cameras']),
            vis.camera_grid(
                f.images, caption=f'scene {ep.scene_seed}, t = {t_s:.1f} s (step {moment}, {what})'
            ),
        )
    if video and len(frames) == episode.num_steps:
        paths['video'] = out / f'{stem}.mp4'
        with vis.EpisodeVideo(paths['video'], episode, map_, title) as writer:
            for t, f in enumerate(frames):
                writer.add_frame(f.images, t)
    return {k: str(v) for k, v in paths.items() if v.is_file()}


def _pictures(
    args: Args, ros: Sequence[RosEpisode], ros_logs: dict[int, EpisodeLog], out: Path
) -> dict[str, dict[str, str]]:
    """Pictures of every ROS episode; the video of the first failed one (else the first)."""
    failed = [ep for ep in ros if ep.outcome not in ('route_complete', 'time_limit')]
    video_of = (failed or list(ros))[0].scene_seed if ros else None
    topics = Topics(args.namespace)
    return {
        str(ep.scene_seed): episode_pictures(
            ep, ros_logs[ep.scene_seed], topics, out, args.video and ep.scene_seed == video_of
        )
        for ep in tqdm(ros, desc='pictures', unit='episode')
    }


def _markdown(report: dict) -> str:
    meta, summary = report['meta'], report['summary']
    rows = {METHODS.get(k, k): v for k, v in summary.items()}
    md = [
        f'# `make demo`: {len(meta["seeds"])} {meta["split"]} scenes\n\n',
        f'Scenes {meta["seeds"]} (reset seed {meta["reset_seed"]}, log-replay agents), '
        f'cameras {meta["width"]} x {meta["height"]}, policy `{meta["checkpoint"]}`. '
        f'Over ROS {meta["wall_s_ros"]} s, in-process {meta["wall_s_in_process"]} s.\n\n',
        _table(rows),
        '\n',
        'Over ROS, the steering angle is not in the recording, so MSA and max steer are '
        'blank there; everything else comes from the episode MCAP (odometry and '
        '`sim/step_info`).\n\n## Per scene\n\n',
        '| scene | method | outcome | steps | ER | SR | ROS vs in-process [m] |\n',
        '|---|---|---|---|---|---|---|\n',
    ]
    for e in sorted(report['episodes'], key=lambda e: (e['scene_seed'], e['method'])):
        agree = e.get('agreement_with_ros', {}).get('max_position_diff_m')
        md.append(
            f'| {e["scene_seed"]} | {METHODS.get(e["method"], e["method"])} | '
            f'{e["outcome"]} | {e["steps"]} | {e["episode_reward"]:.2f} | '
            f'{"yes" if e["success"] else "no"} | '
            f'{"" if agree is None else f"{agree:.2e}"} |\n'
        )
    return ''.join(md)


def main() -> None:
    logging.basicConfig(level=logging.INFO, format='%(message)s')
    args = tyro.cli(Args)
    try:
        report = run(args)
    except DemoError as exc:
        log.error('demo failed: %s', exc)
        sys.exit(1)
    rows = {METHODS.get(k, k): v for k, v in report['summary'].items()}
    print(_table(rows))  # noqa: T201 (CLI output)
    print(f'report: {args.out / "report.md"} (wall {report["meta"]["wall_s"]} s)')  # noqa: T201


if __name__ == '__main__':
    main()
