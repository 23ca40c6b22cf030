"""The RL stage's rollouts over ROS: N sim nodes, one per namespace, driven by services.

    backend = RosBackend(RosBackendConfig(namespaces=('/rl0', '/rl1'), start_nodes=True),
                         policy.cfg, seed=0)
    obs = backend.reset()                       # sim/reset on every node, then its topics
    out = backend.step(actions)                 # sim/step on every node at once
    returns = backend.probe(candidates, 6, 0.9) # sim/probe on every node at once
    backend.close()                             # stops the nodes it started

The trainer sees a `RolloutBackend` (training.rl.backend: the conventions) and cannot tell
this one from `InProcessBackend`: for the same seed both draw the same scenes and reset
seeds (`draw_episode`, env by env in env order, auto-resets included) and, for the same
actions, give the same rewards, terminations, time limits and observations (give both the
same `time_limit_steps`).

How an env is driven (the design card's path):

- reset: `<ns>/sim/reset` with the scene id (the procedural seed as a string) and the
  reset seed; the Reset response carries the first observation's stamp.
- step: `<ns>/sim/step` with the `AnchorAction` of the anchor indices (waypoint from the
  default grid, as the policy node publishes it); the response's reward, terminated,
  truncated and StepInfo (its stamp is the new observation's).
- After either, the node has published the observation: odometry, detections, the six
  images + CameraInfo (only subscribed when the policy reads images) and, after a reset,
  the latched route (with its road edges, `route/left_edge` and `route/right_edge`, for a
  policy that reads them: `FusionConfig.use_road_edges`) and camera rig. The back end waits
  until every stream holds a message with the response's stamp, then decodes them exactly
  as the policy node does (`ego_from_odometry`, `detections_from_msg`, `route_from_path`
  (+ `route_with_edges`), `image_from_msg` +
  `undistort_image`, the rig from CameraInfo + the CameraRig message) and calls
  `observation_from_core` with the policy's config.
- probe: `<ns>/sim/probe` with the K candidates as a MultiModeTrajectory in `base_link`
  (float32 points on the wire: the trainer's candidates are float32, so nothing is lost).

Every observation of one episode but its first has a new stamp; all episodes' first
observations share the sim epoch's. So each wait clears the env's inbox before the request,
and an env whose node may hold an unanswered first observation (its start-up episode,
published again every `lockstep_republish_s`) is stepped once before its reset: a late
copy of that observation would otherwise pass for the new episode's.

What does not match `InProcessBackend` to the bit: the camera extrinsics travel as
quaternions (CameraRig message), so `Observation.T_ego_camera` differs from the in-process
one by up to 2.2e-16 (entries that are 0 in process), and so does the ego's yaw (Odometry),
which can move the route in the ego frame by an ulp (1.4e-17 m seen, next to a point at
0); images, intrinsics, detections, ego tensors, rewards and events are equal. The
in-process back end's `reactive_agents=False` (forced log replay) has no sim node
parameter: `reactive_agents` False there means each scenario's agent mode (the
in-process default, None). The time limit has one (`time_limit_steps`, both back ends).

Errors: a node that dies (a started one: its exit is seen at once, with its log's end) or
does not answer within `call_timeout_s` raises `RosBackendError` naming its namespace.

Checkpoints: `state_dict` holds the draw Generator, each env's scene and reset seed and the
anchor actions of its current episode. `load_state_dict` resets every node to its saved
episode and replays those actions (the sim is deterministic: its RNG lives in its state),
so a resumed run continues bit-for-bit, on these nodes or on fresh ones. The nodes'
`sim/snapshot` tokens cannot serve here: they live in one node process and a reset
invalidates them.

Sim nodes on other hosts. Any node of the same DDS domain can be an env: on each sim host

    export ROS_DOMAIN_ID=42 ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
    ros2 run gsdrive_sim sim_node --ros-args -r __ns:=/rl0 -r /tf:=tf -r /tf_static:=tf_static \\
        -p width:=112 -p height:=64

(one namespace per node, `width`/`height` the policy's input size), and on the trainer's
host, with the same two variables exported:

    python -m training.ppo --backend-kind ros --ros.namespaces /rl0 /rl1 /rl2 /rl3

(`--ros.start-nodes` starts one local node per namespace instead, and stops them at the
end). The number of namespaces must equal `--ppo.num-envs`.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
import torch
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.task import Future
from sensor_msgs.msg import CameraInfo, Image
from torch import Tensor

from gsdrive_interfaces.msg import AgentDetectionArray
from gsdrive_interfaces.msg import CameraRig as CameraRigMsg
from gsdrive_interfaces.srv import Probe, Reset, Step
from gsdrive_msgs_py.core import (
    CAMERA_NAMES,
    DEFAULT_ANCHOR_GRID,
    AnchorAction,
    Camera,
    CameraRig,
    MultiModeTrajectory,
)
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import (
    CAMERA_SUB_QOS,
    EGO_FRAME,
    LATCHED_QOS,
    RELIABLE_QOS,
    WORLD_FRAME,
    Topics,
)
from gsdrive_policy.core.config import PolicyConfig
from gsdrive_policy.core.observation import Observation, observation_from_core
from gsdrive_sim.core.reward import RewardConfig, reward_parameter_args
from gsdrive_sim.core.scenario import cached_scenario
from training.rl.backend import (
    EpisodeTally,
    RolloutBackend,
    StepResult,
    draw_episode,
    scene_pool,
)
from training.ros_processes import NodeProcess, NodeProcessError, executable

log = logging.getLogger(__name__)

# Remaps that keep each sim node's TF in its namespace (several sims share a domain).
TF_INTO_NAMESPACE = ('-r', '/tf:=tf', '-r', '/tf_static:=tf_static')

# Seconds between wait_for_service and the first call: a response sent before the server
# has matched the client's reply reader is lost (tests/conftest.py `wait_for_services`).
SETTLE_S = 1.0


class RosBackendError(RuntimeError):
    """A sim node died, refused a request or did not answer in time (named in the text)."""


@dataclass(frozen=True)
class RosBackendConfig:
    """The sim nodes of a ROS back end.

    Attributes:
        namespaces: One sim node per namespace, one env each (N = len(namespaces)).
        split: Scenario split the scenes are drawn from (training: 'train').
        scene_count: Draw from the split's first this many seeds (None: all of them), as
            `BackendConfig.scene_count`.
        start_nodes: Start one local `sim_node` per namespace (lockstep) and stop them on
            `close`; False: the nodes already run (here or on other hosts of the domain).
        width: Image width of started nodes [px] (the policy's input width).
        height: Image height of started nodes [px].
        reactive_agents: Started nodes' `reactive_agents` (False: each scenario's mode).
        time_limit_steps: The nodes' episode time limit (None: each scenario's). Started
            nodes get it as their `time_limit_steps` parameter; nodes that already run must
            have been started with the same value (the back end counts `steps_left` by it).
        compile_probe: Started nodes' `compile_probe`.
        node_cached_scenes: Started nodes' `max_cached_scenes` (each keeps the simulators of
            this many scenes it met; the in-process back end's `max_cached_sims`).
        preload_scenes: Started nodes build the scene pool's first `node_cached_scenes`
            scenes before their services come up (their `preload_scenes`), so that no reset
            stalls on a node's first meeting of a scene (0.5-1.5 s here, against 0.1 s for
            a scene it has met). The same builds, paid at start-up, 0.5-1.5 s a scene and
            node: raise `discovery_timeout_s` for a pool that takes longer.
        reward: Started nodes' base reward (their `reward.<field>` parameters). Nodes that
            already run keep the reward they were started with: start them with
            `reward_parameter_args`' words for a changed one.
        render_backend: Started nodes' rasterizer `backend`.
        device: Started nodes' torch `device`.
        node_threads: Started nodes' torch threads (OMP_NUM_THREADS; 0: this process's
            setting). One each: N nodes and the trainer share the cores.
        log_dir: Where started nodes write their logs (`<namespace>.log`).
        discovery_timeout_s: How long to wait for every node's services to appear [s].
        call_timeout_s: How long one request and its observation may take [s].
    """

    namespaces: tuple[str, ...] = ('/rl0', '/rl1', '/rl2', '/rl3')
    split: str = 'train'
    scene_count: int | None = None
    start_nodes: bool = False
    width: int = 112
    height: int = 64
    reactive_agents: bool = False
    time_limit_steps: int | None = None
    compile_probe: bool = False
    node_cached_scenes: int = 32
    preload_scenes: bool = False
    reward: RewardConfig = field(default_factory=RewardConfig)
    render_backend: str = 'auto'
    device: str = 'cpu'
    node_threads: int = 1
    log_dir: Path = Path('runs/ros_backend')
    discovery_timeout_s: float = 120.0
    call_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        scene_pool(self.split, self.scene_count, 'RosBackendConfig')
        names = [Topics(ns).namespace for ns in self.namespaces]
        if not names or len(set(names)) != len(names):
            raise ValueError(
                f'RosBackendConfig.namespaces must be distinct and non-empty, '
                f'got {self.namespaces}'
            )
        if self.width < 16 or self.height < 16:
            raise ValueError(
                f'RosBackendConfig width/height must be >= 16, got {self.width}x{self.height}'
            )
        if self.time_limit_steps is not None and self.time_limit_steps < 1:
            raise ValueError(
                f'RosBackendConfig.time_limit_steps must be >= 1, got {self.time_limit_steps}'
            )
        if self.node_cached_scenes < 1:
            raise ValueError(
                f'RosBackendConfig.node_cached_scenes must be >= 1, got {self.node_cached_scenes}'
            )
        if self.node_threads < 0:
            raise ValueError(
                f'RosBackendConfig.node_threads must be >= 0, got {self.node_threads}'
            )
        if self.discovery_timeout_s <= 0 or self.call_timeout_s <= 0:
            raise ValueError(
                'RosBackendConfig timeouts must be > 0, got '
                f'{self.discovery_timeout_s} and {self.call_timeout_s}'
            )


def start_sim_nodes(config: RosBackendConfig) -> list[NodeProcess]:
    """One lockstep `sim_node` process per namespace of `config` (logs in `log_dir`)."""
    exe = executable('gsdrive_sim', 'sim_node')
    env = os.environ.copy()
    if config.node_threads > 0:
        env['OMP_NUM_THREADS'] = str(config.node_threads)
    preload: list[str] = []
    if config.preload_scenes:
        pool = scene_pool(config.split, config.scene_count, 'RosBackendConfig')
        seeds = ','.join(str(int(s)) for s in pool[: config.node_cached_scenes])
        preload = ['-p', f'preload_scenes:={seeds}']
    procs: list[NodeProcess] = []
    try:
        for ns in config.namespaces:
            name = Topics(ns).namespace.strip('/').replace('/', '_')
            # The standard form: the node (/<ns>/gsdrive_sim), its topics and services move
            # with the namespace, and so does its TF (nav2's multi-robot remaps).
            argv = [
                exe,
                '--ros-args',
                '-r',
                f'__ns:={Topics(ns).namespace}',
                *TF_INTO_NAMESPACE,
                '-p',
                'mode:=lockstep',
                '-p',
                f'width:={config.width}',
                '-p',
                f'height:={config.height}',
                '-p',
                f'reactive_agents:={str(config.reactive_agents).lower()}',
                '-p',
                f'time_limit_steps:={config.time_limit_steps or 0}',
                '-p',
                f'compile_probe:={str(config.compile_probe).lower()}',
                '-p',
                f'backend:={config.render_backend}',
                '-p',
                f'device:={config.device}',
                '-p',
                f'max_cached_scenes:={config.node_cached_scenes}',
                *preload,
                *reward_parameter_args(config.reward),
            ]
            procs.append(
                NodeProcess(f'sim_node {ns}', argv, Path(config.log_dir) / f'{name}.log', env)
            )
    except BaseException:
        for proc in procs:
            proc.kill()
        raise
    return procs


class _Env:
    """One sim node: its clients, and the latest message of each stream it publishes."""

    def __init__(
        self, node: Node, namespace: str, use_images: bool, use_road_edges: bool = False
    ) -> None:
        t = self.topics = Topics(namespace)
        self.namespace = t.namespace
        self.lock = threading.Lock()
        self.inbox: dict[str, Any] = {}
        self.reset_client = node.create_client(Reset, t.srv_reset)
        self.step_client = node.create_client(Step, t.srv_step)
        self.probe_client = node.create_client(Probe, t.srv_probe)
        self.frame_streams = ['odom', 'dets']
        subs: list[tuple[type, str, str, Any]] = [
            (Odometry, t.odometry, 'odom', RELIABLE_QOS),
            (AgentDetectionArray, t.detections, 'dets', RELIABLE_QOS),
            (PathMsg, t.route, 'route', LATCHED_QOS),
        ]
        self.episode_streams = ['route']
        if use_road_edges:
            subs += [
                (PathMsg, t.route_left_edge, 'left_edge', LATCHED_QOS),
                (PathMsg, t.route_right_edge, 'right_edge', LATCHED_QOS),
            ]
            self.episode_streams += ['left_edge', 'right_edge']
        if use_images:
            subs.append((CameraRigMsg, t.camera_rig, 'rig', LATCHED_QOS))
            for cam in CAMERA_NAMES:
                subs += [
                    (Image, t.image(cam), f'cam:{cam}', CAMERA_SUB_QOS),
                    (CameraInfo, t.camera_info(cam), f'info:{cam}', CAMERA_SUB_QOS),
                ]
                self.frame_streams += [f'cam:{cam}', f'info:{cam}']
            self.episode_streams.append('rig')
        for msg_type, topic, stream, qos in subs:
            node.create_subscription(msg_type, topic, self._keeper(stream), qos)
        # Decoded per episode (latched topics published by reset).
        self.route = None
        self.extrinsics: dict[str, np.ndarray] = {}
        # The episode: what state_dict keeps and load_state_dict replays.
        self.scene_seed = -1
        self.reset_seed = -1
        self.actions: list[tuple[int, int]] = []
        self.stamp_ns = -1
        self.observation: Observation | None = None
        self.unanswered_first = True  # may hold a first observation republished late

    def _keeper(self, stream: str) -> Callable[[Any], None]:
        def keep(msg: Any) -> None:
            with self.lock:
                self.inbox[stream] = msg

        return keep

    def clear(self, streams: Sequence[str]) -> None:
        with self.lock:
            for s in streams:
                self.inbox.pop(s, None)

    def ready(self, streams: Sequence[str], stamp_ns: int) -> dict[str, Any] | None:
        """The streams' messages if every one holds `stamp_ns`, else None."""
        with self.lock:
            msgs = {s: self.inbox.get(s) for s in streams}
        if all(
            m is not None and codecs.stamp_to_ns(m.header.stamp) == stamp_ns for m in msgs.values()
        ):
            return msgs
        return None


class RosBackend(RolloutBackend):
    """N sim nodes as the RL stage's environments (module docstring: how, and what matches).

    Args:
        config: The nodes (namespaces, whether to start them, timeouts).
        policy_config: The policy the observations are for (images or not, input size).
        seed: Seed of the scene and reset-seed draws (as `InProcessBackend`'s).
        device: Device of the observations' tensors.
        processes: Already running node processes, one per namespace, whose deaths are
            reported at once (default: the ones `config.start_nodes` starts, or none).
    """

    def __init__(
        self,
        config: RosBackendConfig,
        policy_config: PolicyConfig,
        seed: int = 0,
        device: torch.device | str = 'cpu',
        processes: Sequence[NodeProcess] | None = None,
    ) -> None:
        if (
            policy_config.use_images
            and config.start_nodes
            and (
                (config.width, config.height)
                != (policy_config.image_width, policy_config.image_height)
            )
        ):
            log.warning(
                'sim nodes render %dx%d, the policy reads %dx%d: every frame is resized',
                config.width,
                config.height,
                policy_config.image_width,
                policy_config.image_height,
            )
        self.config = config
        self.policy_config = policy_config
        self.device = torch.device(device)
        self.num_envs = len(config.namespaces)
        self._scene_pool = scene_pool(config.split, config.scene_count, 'RosBackendConfig')
        self._rng = np.random.default_rng(seed)
        self.tally = EpisodeTally(self.num_envs)
        self._owned: list[NodeProcess] = []
        if processes is not None:
            if len(processes) != self.num_envs:
                raise ValueError(f'{len(processes)} processes for {self.num_envs} namespaces')
            self.processes: list[NodeProcess | None] = list(processes)
        elif config.start_nodes:
            self._owned = start_sim_nodes(config)
            self.processes = list(self._owned)
        else:
            self.processes = [None] * self.num_envs
        self.context = rclpy.Context()
        self.context.init()
        try:
            self.node = rclpy.create_node('gsdrive_rl_backend', context=self.context)
            self.envs = [
                _Env(self.node, ns, policy_config.use_images, policy_config.fusion.use_road_edges)
                for ns in config.namespaces
            ]
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
            self._thread = threading.Thread(target=self._spin, daemon=True)
            self._thread.start()
            self._wait_for_services()
        except BaseException:
            self.close()
            raise

    # --- plumbing -------------------------------------------------------------------------

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 (shutdown races end the spin; nothing to do)
            pass

    def _check_alive(self, i: int) -> None:
        proc = self.processes[i]
        if proc is not None:
            try:
                proc.check_alive()
            except NodeProcessError as exc:
                raise RosBackendError(
                    f'the sim node of {self.envs[i].namespace} died: {exc}'
                ) from exc

    def _wait_for_services(self) -> None:
        deadline = time.monotonic() + self.config.discovery_timeout_s
        for i, env in enumerate(self.envs):
            for client in (env.reset_client, env.step_client, env.probe_client):
                while not client.wait_for_service(timeout_sec=0.25):
                    self._check_alive(i)
                    if time.monotonic() > deadline:
                        raise RosBackendError(
                            f'{client.srv_name} did not appear within '
                            f'{self.config.discovery_timeout_s:.0f} s: is a sim node running '
                            f'under {env.namespace} in this ROS_DOMAIN_ID (and, across hosts, '
                            'ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET)?'
                        )
        time.sleep(SETTLE_S)

    def _wait(self, ids: Sequence[int], done: Callable[[int], bool], what: str) -> None:
        """Until done(i) for every env i in ids; raise naming the first node that died or
        did not answer within the call timeout."""
        deadline = time.monotonic() + self.config.call_timeout_s
        pending = list(ids)
        while pending:
            pending = [i for i in pending if not done(i)]
            if not pending:
                return
            for i in pending:
                self._check_alive(i)
            if time.monotonic() > deadline:
                names = ', '.join(self.envs[i].namespace for i in pending)
                raise RosBackendError(
                    f'no {what} from the sim node(s) of {names} within '
                    f'{self.config.call_timeout_s:.0f} s (dead or stuck?)'
                )
            time.sleep(0.002)

    def _call(self, calls: dict[int, tuple[Any, Any]], what: str) -> dict[int, Any]:
        """Send every env's request at once (env -> (client, request)); their responses,
        each checked for success."""
        futures: dict[int, Future] = {
            i: client.call_async(req) for i, (client, req) in calls.items()
        }
        self._wait(list(futures), lambda i: futures[i].done(), f'{what} response')
        out = {}
        for i, fut in futures.items():
            res = fut.result()
            if res is None or not res.success:
                msg = 'no response' if res is None else res.message
                raise RosBackendError(f'{self.envs[i].namespace}: {what} failed: {msg}')
            out[i] = res
        return out

    def _observe(
        self, ids: Sequence[int], stamps: dict[int, int], episode: bool
    ) -> dict[int, Observation]:
        """Wait for each env's observation at its stamp and decode it (as the policy node)."""
        streams = {
            i: self.envs[i].frame_streams + (self.envs[i].episode_streams if episode else [])
            for i in ids
        }
        msgs: dict[int, dict[str, Any]] = {}

        def done(i: int) -> bool:
            got = self.envs[i].ready(streams[i], stamps[i])
            if got is not None:
                msgs[i] = got
            return got is not None

        self._wait(list(ids), done, 'observation')
        return {i: self._decode(i, msgs[i], episode) for i in ids}

    def _decode(self, i: int, msgs: dict[str, Any], episode: bool) -> Observation:
        env, cfg = self.envs[i], self.policy_config
        try:
            if episode:
                env.route = codecs.route_from_path(msgs['route'], expected_frame=WORLD_FRAME)
                if cfg.fusion.use_road_edges:
                    env.route = codecs.route_with_edges(
                        env.route, msgs['left_edge'], msgs['right_edge']
                    )
                if cfg.use_images:
                    rig = codecs.rig_from_msg(msgs['rig'], expected_frame=EGO_FRAME)
                    env.extrinsics = {c.name: c.T_ego_camera for c in rig.cameras}
            ego = codecs.ego_from_odometry(msgs['odom'], expected_frame=WORLD_FRAME)
            dets = codecs.detections_from_msg(msgs['dets'])
            images = rig = None
            if cfg.use_images:
                images, cams = [], []
                for c in CAMERA_NAMES:
                    info = msgs[f'info:{c}']
                    intr, D = codecs.intrinsics_from_camera_info(info)
                    img = codecs.image_from_msg(
                        msgs[f'cam:{c}'], expected_size=(intr.width, intr.height)
                    )
                    images.append(codecs.undistort_image(img, intr, D, info.distortion_model))
                    cams.append(Camera(c, info.header.frame_id, intr, env.extrinsics[c]))
                rig = CameraRig(tuple(cams))
            return observation_from_core(images, rig, ego, env.route, dets, cfg, self.device)
        except (ValueError, KeyError) as exc:
            raise RosBackendError(f'{env.namespace}: bad observation: {exc}') from exc

    def _step_msgs(self, i: int, action_xy: tuple[int, int]) -> tuple[Any, Any]:
        env = self.envs[i]
        action = AnchorAction.from_indices(
            DEFAULT_ANCHOR_GRID, action_xy[0], action_xy[1], max(env.stamp_ns, 0)
        )
        return env.step_client, Step.Request(action=codecs.action_to_msg(action))

    def _start(self, ids: Sequence[int], replay: bool = False) -> None:
        """Reset each env of `ids` to its (scene, reset seed) and, with `replay`, step it
        through its episode's saved actions; its observation is then current."""
        ids = list(ids)
        if not ids:
            return
        first = [i for i in ids if self.envs[i].unanswered_first]
        if first:  # see the module docstring: no late copy of a first observation
            calls = {i: self._step_msgs(i, (0, 0)) for i in first}
            futures = {i: client.call_async(req) for i, (client, req) in calls.items()}
            self._wait(first, lambda i: futures[i].done(), 'step response')
        for i in ids:
            env = self.envs[i]
            env.unanswered_first = False
            env.clear(env.frame_streams + env.episode_streams)
        res = self._call(
            {
                i: (
                    self.envs[i].reset_client,
                    Reset.Request(
                        scene_id=str(self.envs[i].scene_seed), seed=self.envs[i].reset_seed
                    ),
                )
                for i in ids
            },
            'reset',
        )
        stamps = {i: codecs.stamp_to_ns(r.stamp) for i, r in res.items()}
        obs = self._observe(ids, stamps, episode=True)
        for i in ids:
            self.envs[i].stamp_ns, self.envs[i].observation = stamps[i], obs[i]
        if replay:
            for k in range(max(len(self.envs[i].actions) for i in ids)):
                live = [i for i in ids if k < len(self.envs[i].actions)]
                self._advance({i: self.envs[i].actions[k] for i in live})

    def _advance(self, actions: dict[int, tuple[int, int]]) -> dict[int, Any]:
        """One step of every env in `actions` at once; their Step responses (the envs'
        observations are then the new states', ended episodes' included)."""
        for i in actions:
            env = self.envs[i]
            env.clear(env.frame_streams)
        res = self._call({i: self._step_msgs(i, a) for i, a in actions.items()}, 'step')
        stamps = {i: codecs.stamp_to_ns(r.info.stamp) for i, r in res.items()}
        obs = self._observe(list(res), stamps, episode=False)
        for i in res:
            self.envs[i].stamp_ns, self.envs[i].observation = stamps[i], obs[i]
        return res

    def _new_episodes(self, ids: Sequence[int]) -> None:
        for i in ids:  # draws in env order, as InProcessBackend
            env = self.envs[i]
            env.scene_seed, env.reset_seed = draw_episode(self._rng, self._scene_pool)
            env.actions = []
            self.tally.start(i)
        self._start(ids)

    # --- RolloutBackend -------------------------------------------------------------------

    def reset(self, env_ids: Sequence[int] | None = None) -> list[Observation]:
        ids = list(range(self.num_envs)) if env_ids is None else [int(i) for i in env_ids]
        for i in ids:
            if not 0 <= i < self.num_envs:
                raise ValueError(f'env id {i} outside [0, {self.num_envs})')
        self._new_episodes(ids)
        return self.observations()

    def observations(self) -> list[Observation]:
        out = []
        for env in self.envs:
            if env.observation is None:
                raise RuntimeError('call reset() (or load_state_dict) before using the back end')
            out.append(env.observation)
        return out

    def step(self, actions: Tensor) -> StepResult:  # actions [N, 2] int64
        a = torch.as_tensor(actions)
        if a.shape != (self.num_envs, 2) or a.is_floating_point() or a.dtype == torch.bool:
            raise ValueError(
                f'actions must be integer [{self.num_envs}, 2] anchor indices, '
                f'got {a.dtype} {tuple(a.shape)}'
            )
        self.observations()  # raises before any reset
        n = self.num_envs
        pairs = {i: (int(a[i, 0]), int(a[i, 1])) for i in range(n)}
        res = self._advance(pairs)
        self.tally.begin()
        finals: list[Observation | None] = [None] * n
        ended = []
        for i in range(n):
            term, trunc = self.tally.record(
                i, float(res[i].reward), bool(res[i].terminated), bool(res[i].truncated)
            )
            self.envs[i].actions.append(pairs[i])
            if term or trunc:
                if trunc:
                    finals[i] = self.envs[i].observation
                ended.append(i)
        self._new_episodes(ended)
        return self.tally.result(self.observations(), finals, self.steps_left())

    def probe(
        self,
        candidates: Tensor,  # [N, K, T, 2]
        horizon: int,
        gamma: float,
    ) -> Tensor:  # [N, K] float64
        c = self._check_candidates(candidates)
        k = c.shape[1]
        pts = c.detach().cpu().numpy()
        calls = {}
        for i, env in enumerate(self.envs):
            traj = MultiModeTrajectory(
                env.stamp_ns,
                pts[i],
                np.full(k, 1.0 / k, np.float32),
                self.policy_config.spec.dt_s,
                -1,
                EGO_FRAME,
            )
            calls[i] = (
                env.probe_client,
                Probe.Request(
                    candidates=codecs.trajectory_to_msg(traj),
                    horizon_steps=int(horizon),
                    gamma=float(gamma),
                ),
            )
        res = self._call(calls, 'probe')
        rows = []
        for i in range(self.num_envs):
            if len(res[i].returns) != k:
                raise RosBackendError(
                    f'{self.envs[i].namespace}: probe returned '
                    f'{len(res[i].returns)} returns for {k} candidates'
                )
            rows.append(list(res[i].returns))
        return torch.tensor(rows, dtype=torch.float64)

    def steps_left(self) -> Tensor:  # [N] int64
        limit = self.config.time_limit_steps
        return torch.tensor(
            [
                (limit or cached_scenario(env.scene_seed).time_limit_steps) - len(env.actions)
                for env in self.envs
            ],
            dtype=torch.int64,
        )

    def state_dict(self) -> dict[str, Any]:
        return {
            'config': {
                'split': self.config.split,
                'scene_count': self.config.scene_count,
                'time_limit_steps': self.config.time_limit_steps,
                'reactive_agents': self.config.reactive_agents,
                'num_envs': self.num_envs,
            },
            'rng': self._rng.bit_generator.state,
            'scene_seeds': [e.scene_seed for e in self.envs],
            'reset_seeds': [e.reset_seed for e in self.envs],
            'actions': [list(map(list, e.actions)) for e in self.envs],
            **self.tally.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Reset every node to its saved episode and replay its actions (bit-for-bit)."""
        mine = self.state_dict()['config']
        if state.get('config') != mine:
            raise ValueError(
                f'state was saved with {state.get("config")}, this back end has {mine}'
            )
        self._rng.bit_generator.state = state['rng']
        for env, scene, seed, acts in zip(
            self.envs, state['scene_seeds'], state['reset_seeds'], state['actions'], strict=True
        ):
            env.scene_seed, env.reset_seed = int(scene), int(seed)
            env.actions = [(int(x), int(y)) for x, y in acts]
        # `_advance` records no actions (only `step` does): the replay keeps the lists.
        self._start(range(self.num_envs), replay=True)
        self.tally.load_state_dict(state)

    # --- teardown ---------------------------------------------------------------------------

    def close(self) -> None:
        """Stop the spinning thread and ROS context, and the nodes this back end started."""
        executor = getattr(self, 'executor', None)
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
            self._thread.join(timeout=5.0)
        node = getattr(self, 'node', None)
        if node is not None:
            node.destroy_node()
        self.context.try_shutdown()
        for proc in self._owned:
            proc.stop()
        self._owned = []

    def __enter__(self) -> RosBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
