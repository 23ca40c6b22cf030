"""`ros2 run gsdrive_sim sim_node`: the GSDrive simulator as a ROS 2 node.

Publishes the six camera images + CameraInfo, the camera rig (latched), detections (+
markers), ego odometry, the route and its road edges (latched: `route`, `route/left_edge`,
`route/right_edge`), the rendered depth as points (`lidar/points`, every
`lidar_stride`-th pixel), `clock`, `/tf` (map -> base_link) and `/tf_static` (the
camera mounts): the topics the offline episode writer records. Serves reset / step /
snapshot / restore / probe: a request that fails, for any reason, is answered with
`success: false` and the reason, and the node keeps serving.

Names are relative: the node starts in `/gsdrive`, and `--ros-args -r __ns:=/sim1` moves it
(node, topics, services) to `/sim1`. TF stays global, as tf2 wants it; several sims on one
domain each keep theirs with `-r /tf:=tf -r /tf_static:=tf_static` (nav2's multi-robot
form).

Modes:
- lockstep (default): the simulation advances when an action stamped with the latest
  observation's stamp arrives on `<ns>/policy/action` (or when a trainer calls `step`).
- realtime: a timer steps at `rate_hz` with the latest action; when no action arrived for
  `stale_action_timeout_s`, the ego brakes to a stop (logged). An action must answer one
  of the episode's last ANSWERABLE_OBSERVATIONS observations (by stamp): one stamped in
  the future, before the episode or for a long-gone observation (a replayed recording, a
  stale peer) is ignored (logged).

    ros2 run gsdrive_sim sim_node --ros-args -p scenario_seed:=3 -p mode:=lockstep
    ros2 run gsdrive_sim sim_node --ros-args -r __ns:=/sim1       # a second one beside it

The base reward's weights and thresholds are the parameters `reward.<field>`, one double
per `RewardConfig` field (`gsdrive_sim.core.reward`; `reward_parameter_args` writes them
all): an RL trainer that changes the reward (the RAD baseline's event rewards) starts its
sim nodes with them.
"""

from __future__ import annotations

import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import fields

import numpy as np
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import MarkerArray

from gsdrive_interfaces.msg import AgentDetectionArray, StepInfo
from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg
from gsdrive_interfaces.msg import CameraRig as CameraRigMsg
from gsdrive_interfaces.srv import Probe, Reset, Restore, Snapshot, Step
from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, AnchorAction, StepReport, nuscenes_rig
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import (
    DEFAULT_NAMESPACE,
    Topics,
    publisher_qos,
    refuse_namespace_parameter,
)
from gsdrive_msgs_py.ros.spin import run_node
from gsdrive_sim.core.reward import REWARD_PARAMETER_PREFIX, RewardConfig
from gsdrive_sim.core.session import (
    MAX_PROBE_CANDIDATES,
    SimSession,
    SimSessionConfig,
    SimSessionError,
    parse_seed_list,
    release_freed_memory,
)
from gsdrive_sim.core.sim import EPISODE_EVENTS
from gsdrive_sim.core.snapshots import SnapshotError, SnapshotStore

# Realtime: an action answering one of this many latest observations is taken.
ANSWERABLE_OBSERVATIONS = 64


def _desc(text: str, lo: float | None = None, hi: float | None = None,
          integer: bool = False) -> ParameterDescriptor:
    # Every parameter is read once at start-up: read-only, so `ros2 param set` says so
    # instead of reporting success and changing nothing.
    d = ParameterDescriptor(description=text + ' (read at start-up)', read_only=True)
    if lo is not None and integer:
        d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    elif lo is not None:
        d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
    return d


class SimNode(Node):
    """A shell around `SimSession`: parameters, publishers, services, timers."""

    def __init__(self, namespace: str = DEFAULT_NAMESPACE, **node_kwargs: object) -> None:
        """`namespace` is the default one (`-r __ns:=` overrides it); `node_kwargs` go to
        rclpy's Node (a `context`, `parameter_overrides`: how a test builds one
        in-process)."""
        super().__init__('gsdrive_sim', namespace=namespace, **node_kwargs)
        refuse_namespace_parameter(self)
        p = self.declare_parameter
        p('scenario_seed', 0, _desc('Procedural scenario seed used when reset names none',
                                     0, 2**31 - 1, integer=True))
        p('scene_file', '', _desc('Gaussian scene .npz to drive in (empty: procedural)'))
        p('mode', 'lockstep', _desc("'lockstep' (advance on an action or step call) or "
                                    "'realtime' (timer at rate_hz)"))
        p('rate_hz', 2.0, _desc('Realtime step rate [Hz] (2 Hz = simulated time)', 0.1, 50.0))
        p('stale_action_timeout_s', 1.0, _desc(
            'Realtime: brake to a stop after this long without an action [s]', 0.05, 60.0))
        # 224 x 128: what the shipped policy trained on, and what holds 10 Hz in realtime
        # beside it on 2 cores (448 x 256 renders 2.6x longer: README, bench/soak.py).
        p('width', 224, _desc('Image width [px]', 16, 4096, integer=True))
        p('height', 128, _desc('Image height [px]', 16, 4096, integer=True))
        p('max_snapshots', 64, _desc('Snapshots kept (oldest evicted)', 1, 100000,
                                     integer=True))
        p('backend', 'auto', _desc("Rasterizer backend: auto, cpp, cpp_avx2, torch, gsplat"))
        p('device', 'cpu', _desc("Torch device, e.g. 'cpu' or 'cuda:0'"))
        p('reactive_agents', False, _desc('Agents follow IDM and yield instead of the log'))
        p('auto_reset', False, _desc('Start the next episode when one ends'))
        p('lockstep_republish_s', 1.0, _desc(
            'Lockstep: publish the current observation again after this long without the '
            'action that answers it (a policy that started late, or a lost message); '
            '0: never', 0.0, 60.0))
        p('compile_probe', False, _desc(
            'Probe through torch.compile: 3x faster probes; the first probe call of a '
            'horizon and agent mode compiles for about a minute on 2 cores'))
        p('max_cached_scenes', 4, _desc(
            'Procedural scenes whose simulators are kept for later resets (an RL env draws '
            'a new scene every episode)', 1, 10000, integer=True))
        preload = _desc("Procedural scene seeds to build before the services come up, e.g. "
                        "'0-31,40' or 7 (an RL fleet that draws from them then never stalls "
                        'on a first meeting); at most max_cached_scenes')
        preload.dynamic_typing = True  # `-p preload_scenes:=7` arrives as an integer
        p('preload_scenes', '', preload)
        p('time_limit_steps', 0, _desc('Episode time limit [steps] (0: each scenario\'s)', 0,
                                       1_000_000, integer=True))
        p('lidar_stride', 4, _desc(
            'Pixel step of the rendered depth points published on lidar/points, as the '
            'scenario recorder writes them (0: no points)', 0, 64, integer=True))
        default_reward = RewardConfig()
        for f in fields(RewardConfig):
            p(REWARD_PARAMETER_PREFIX + f.name, float(getattr(default_reward, f.name)),
              _desc(f'Base reward: RewardConfig.{f.name} (gsdrive_sim.core.reward)'))
        g = lambda name: self.get_parameter(name).value  # noqa: E731
        self.mode = g('mode')
        if self.mode not in ('lockstep', 'realtime'):
            raise ValueError(f"mode must be 'lockstep' or 'realtime', got {self.mode!r}")
        self.topics = Topics.relative_names()
        self.lidar_stride = int(g('lidar_stride'))
        self.rig = nuscenes_rig(int(g('width')), int(g('height')))
        self.config = SimSessionConfig(
            scenario_seed=int(g('scenario_seed')), scene_file=g('scene_file'),
            backend=g('backend'), device=g('device'),
            reactive_agents=bool(g('reactive_agents')),
            compile_probe=bool(g('compile_probe')),
            time_limit_steps=int(g('time_limit_steps')),
            max_cached_scenes=int(g('max_cached_scenes')),
            preload_scenes=parse_seed_list(str(g('preload_scenes'))),
            reward=RewardConfig(**{f.name: float(g(REWARD_PARAMETER_PREFIX + f.name))
                                   for f in fields(RewardConfig)}))
        self.session = SimSession(self.config, self.rig)
        if self.config.preload_scenes:  # before any service exists: not ready until built
            seconds = self.session.preload()
            self.get_logger().info(f'preloaded {len(self.config.preload_scenes)} scenes in '
                                   f'{seconds:.1f} s')
        self.snapshots: SnapshotStore = SnapshotStore(int(g('max_snapshots')))
        self.stale_timeout_s = float(g('stale_action_timeout_s'))
        self.auto_reset = bool(g('auto_reset'))

        t = self.topics
        # Every publisher exists from the start (a recorder or a late subscriber discovers
        # all topics at once, step_info included, instead of losing each topic's first
        # message to discovery).
        self._pubs: dict[str, object] = {
            topic: self.create_publisher(msg_type, topic, publisher_qos(t, topic))
            for topic, msg_type in [
                (t.clock, Clock), (t.camera_rig, CameraRigMsg), (t.route, Path),
                (t.route_left_edge, Path), (t.route_right_edge, Path),
                (t.detections, AgentDetectionArray), (t.detection_markers, MarkerArray),
                (t.odometry, Odometry), (t.step_info, StepInfo),
                (t.tf, TFMessage), (t.tf_static, TFMessage),
                *([(t.lidar, PointCloud2)] if self.lidar_stride else []),
                *[(t.image(c.name), Image) for c in self.rig.cameras],
                *[(t.camera_info(c.name), CameraInfo) for c in self.rig.cameras]]}
        self._errors_logged: set[str] = set()  # exception kinds logged with a traceback
        for srv, name, handler in ((Reset, t.srv_reset, self._on_reset),
                                   (Step, t.srv_step, self._on_step),
                                   (Snapshot, t.srv_snapshot, self._on_snapshot),
                                   (Restore, t.srv_restore, self._on_restore),
                                   (Probe, t.srv_probe, self._on_probe)):
            self.create_service(srv, name, self._guarded_service(srv, name, handler))
        self.create_subscription(AnchorActionMsg, t.action,
                                 self._guarded(t.action, self._on_action),
                                 publisher_qos(t, t.action))
        self._scene_id = ''  # the scene of the last reset (auto_reset repeats it)
        self._latest_action: AnchorAction | None = None
        self._latest_action_wall = 0.0
        self._timeline_wall = time.monotonic()  # when the current episode or restore began
        self._observed_ns: deque[int] = deque(maxlen=ANSWERABLE_OBSERVATIONS)  # this episode
        self._previous_ns: set[int] = set()  # the last episode's (late answers: no warning)
        # The first episode starts from a timer: no heavy work in __init__.
        self._start_timer = self.create_timer(0.0, self._start)
        if self.mode == 'realtime':
            self.create_timer(1.0 / float(g('rate_hz')), self._guarded('tick', self._on_tick))
        self._last_observation_wall = time.monotonic()
        self._sent: tuple[int, list[tuple[str, object]]] | None = None
        """The last observation's stamp and messages (lockstep republishes them as sent)."""
        self.republish_s = float(g('lockstep_republish_s'))
        if self.mode == 'lockstep' and self.republish_s > 0:
            self.create_timer(min(self.republish_s, 0.25),
                              self._guarded('republish', self._on_idle))
        self.get_logger().info(f'sim node in {self.mode} mode under {self.get_namespace()}')

    # ---- errors ----------------------------------------------------------------------------
    def _unexpected(self, where: str, exc: Exception) -> str:
        """Log an exception no check foresaw (the first of each kind with its traceback);
        returns the one-line reason a response carries."""
        kind = f'{type(exc).__module__}.{type(exc).__qualname__}'
        reason = f'{where} failed: {type(exc).__name__}: {exc}'
        if len(reason) > 500:  # a request's megabytes do not go back into its answer
            reason = reason[:500] + f'... ({len(reason)} chars)'
        if kind not in self._errors_logged:
            self._errors_logged.add(kind)
            self.get_logger().error(f'{reason} (the node keeps serving):\n'
                                    + ''.join(traceback.format_exception(exc)))
        else:
            self.get_logger().error(reason, throttle_duration_sec=2.0)
        return reason

    def _guarded_service(self, srv: type, name: str, handler: Callable) -> Callable:
        """A service callback that answers every exception as `success: false` with its
        reason, instead of letting it end the node (a request is never fatal)."""
        def serve(req, res):
            try:
                return handler(req, res)
            except Exception as exc:  # noqa: BLE001 (one request must never stop the node)
                out = srv.Response()
                out.success, out.message = False, self._unexpected(name, exc)
                return out
        return serve

    def _guarded(self, where: str, callback: Callable) -> Callable:
        """A subscription or timer callback whose unforeseen exceptions are logged, not
        fatal."""
        def run(*args):
            try:
                callback(*args)
            except Exception as exc:  # noqa: BLE001 (a message or tick must not stop the node)
                self._unexpected(where, exc)
        return run

    # ---- publishing ----------------------------------------------------------------------
    def _publish(self, topic: str, msg: object) -> None:
        self._pubs[topic].publish(msg)

    def _publish_static(self) -> None:
        """The episode's latched part, as `RosEpisodeWriter.write_static` writes it."""
        stamp = self.session.stamp_ns()
        self._publish(self.topics.camera_rig, codecs.rig_to_msg(self.rig, stamp))
        self._publish(self.topics.tf_static,
                      TFMessage(transforms=codecs.rig_transforms(self.rig, stamp)))
        route = self.session.route()
        self._publish(self.topics.route, codecs.route_to_path(route))
        if route.has_edges:  # the sim's routes always have them
            left, right = codecs.route_edges_to_paths(route)
            self._publish(self.topics.route_left_edge, left)
            self._publish(self.topics.route_right_edge, right)

    def _publish_observation(self) -> None:
        """One tick, as `RosEpisodeWriter.write_observation` (+ `write_points`) writes it."""
        s, t = self.session, self.topics
        stamp = s.stamp_ns()
        sensors = s.render_sensors(self.lidar_stride)
        msgs: list[tuple[str, object]] = [(t.clock, codecs.clock_msg(stamp))]
        for cam in self.rig.cameras:
            msgs.append((t.image(cam.name),
                         codecs.image_to_msg(sensors.images[cam.name], stamp, cam.frame_id)))
            msgs.append((t.camera_info(cam.name),
                         codecs.camera_info_to_msg(cam.intrinsics, stamp, cam.frame_id)))
        dets, ego = s.detections(), s.ego_state()
        msgs += [(t.detections, codecs.detections_to_msg(dets)),
                 (t.detection_markers, codecs.detections_to_markers(dets)),
                 (t.odometry, codecs.ego_to_odometry(ego)),
                 (t.tf, TFMessage(transforms=[codecs.ego_transform(ego)]))]
        if sensors.points is not None:
            msgs.append((t.lidar, codecs.points_to_pointcloud2(sensors.points, stamp)))
        self._sent = (stamp, msgs)
        self._send(msgs)
        if not self._observed_ns or self._observed_ns[-1] != stamp:
            self._observed_ns.append(stamp)

    def _send(self, msgs: list[tuple[str, object]]) -> None:
        for topic, msg in msgs:
            self._publish(topic, msg)
        self._last_observation_wall = time.monotonic()

    # ---- episode control -----------------------------------------------------------------
    def _start(self) -> None:
        self._start_timer.cancel()
        try:
            self._reset('', 0)
        except SimSessionError as exc:
            self.get_logger().error(f'could not start the first episode: {exc}')

    def _reset(self, scene_id: str, seed: int) -> str:
        summary = self.session.reset(scene_id, seed)
        self._scene_id = scene_id
        release_freed_memory()  # the last episode's heap: a long run's RSS stays flat
        self.snapshots.new_episode()
        self._new_timeline()
        self._publish_static()
        self._publish_observation()
        self.get_logger().info(f'reset: {summary}')
        return summary

    def _new_timeline(self) -> None:
        """A reset or a restore: actions answering earlier observations no longer apply."""
        self._latest_action = None
        self._timeline_wall = time.monotonic()
        self._previous_ns = set(self._observed_ns)
        self._observed_ns.clear()

    def _advance(self, waypoint_xy: np.ndarray):
        out = self.session.step(waypoint_xy)
        self._publish(self.topics.step_info,
                      codecs.step_report_to_msg(out, self.session.stamp_ns()))
        self._publish_observation()
        if out.terminated or out.truncated:
            self.get_logger().info(
                f'episode ended at step {out.step_index}: {episode_outcome(out)} '
                f'(route {out.route_progress_m:.1f} m; {self.topics.step_info} has every '
                f'event); ' + ('starting the next one' if self.auto_reset
                               else f'call {self.topics.srv_reset} for the next one'))
            if self.auto_reset:  # the scene of the last reset, with the next seed
                try:
                    self._reset(self._scene_id, self.session.seed + 1)
                except SimSessionError as exc:
                    self.get_logger().error(f'auto_reset failed: {exc}')
        return out

    # ---- services --------------------------------------------------------------------------
    def _on_reset(self, req: Reset.Request, res: Reset.Response) -> Reset.Response:
        try:
            res.message = self._reset(req.scene_id, int(req.seed))
            res.success = True
            res.stamp = codecs.ns_to_stamp(self.session.stamp_ns())
        except SimSessionError as exc:
            res.success, res.message = False, str(exc)
            self.get_logger().error(f'reset failed: {exc}')
        return res

    def _on_step(self, req: Step.Request, res: Step.Response) -> Step.Response:
        try:
            action = self._validated(req.action)
            out = self._advance(np.array([action.waypoint_x_m, action.waypoint_y_m]))
        except (ValueError, SimSessionError) as exc:
            res.success, res.message = False, str(exc)
            return res
        res.success = True
        res.reward, res.terminated, res.truncated = out.reward, out.terminated, out.truncated
        res.info = codecs.step_report_to_msg(out, self.session.stamp_ns())
        return res

    def _on_snapshot(self, req: Snapshot.Request, res: Snapshot.Response
                     ) -> Snapshot.Response:
        if not self.session.ready:
            res.success, res.message = False, 'no episode: call reset first'
            return res
        res.success, res.token = True, self.snapshots.put(self.session.state)
        return res

    def _on_restore(self, req: Restore.Request, res: Restore.Response) -> Restore.Response:
        try:
            self.session.restore(self.snapshots.get(req.token))
        except SnapshotError as exc:
            res.success, res.message = False, str(exc)
            return res
        self._new_timeline()
        self._publish_observation()
        res.success, res.stamp = True, codecs.ns_to_stamp(self.session.stamp_ns())
        return res

    def _on_probe(self, req: Probe.Request, res: Probe.Response) -> Probe.Response:
        try:
            if len(req.candidates.mode_scores) > MAX_PROBE_CANDIDATES:  # before decoding it
                raise SimSessionError(f'probe takes at most {MAX_PROBE_CANDIDATES} candidates, '
                                      f'got {len(req.candidates.mode_scores)}')
            traj = codecs.trajectory_from_msg(req.candidates, expected_frame='base_link')
            res.returns = self.session.probe(traj.points_xy, int(req.horizon_steps),
                                             float(req.gamma)).tolist()
            res.success = True
        except (ValueError, SimSessionError) as exc:
            res.success, res.message = False, str(exc)
        return res

    # ---- actions -----------------------------------------------------------------------------
    def _validated(self, msg: AnchorActionMsg) -> AnchorAction:
        action = codecs.action_from_msg(msg, expected_frame='base_link')
        action.validate(DEFAULT_ANCHOR_GRID)
        return action

    def _on_action(self, msg: AnchorActionMsg) -> None:
        try:
            action = self._validated(msg)
        except ValueError as exc:
            self.get_logger().warning(f'rejected action: {exc}', throttle_duration_sec=2.0)
            return
        if self.mode == 'realtime':
            if action.stamp_ns not in self._observed_ns:
                if action.stamp_ns in self._previous_ns:
                    return  # a late answer from before the last reset or restore
                self.get_logger().warning(
                    f'ignoring action for stamp {action.stamp_ns}: it answers none of the '
                    f'last {len(self._observed_ns)} observations', throttle_duration_sec=2.0)
                return
            self._latest_action, self._latest_action_wall = action, time.monotonic()
            return
        if not self.session.ready or self.session.done:
            return  # (the policy answering an episode's last observation is no error)
        if action.stamp_ns != self.session.stamp_ns():
            if action.stamp_ns in self._previous_ns:
                return  # a late answer from before the last reset (or auto-reset) or restore
            self.get_logger().warning(
                f'ignoring action for stamp {action.stamp_ns}, latest observation is '
                f'{self.session.stamp_ns()}', throttle_duration_sec=2.0)
            return
        try:
            self._advance(np.array([action.waypoint_x_m, action.waypoint_y_m]))
        except SimSessionError as exc:
            self.get_logger().warning(str(exc), throttle_duration_sec=2.0)

    def _on_idle(self) -> None:
        """Lockstep: nobody answered the current observation for a while, so publish it
        again (same stamp): nodes may start in any order, and a lost message only costs a
        pause."""
        if not self.session.ready or self.session.done:
            return
        if time.monotonic() - self._last_observation_wall >= self.republish_s:
            self.get_logger().info(
                f'no action for the observation at {self.session.stamp_ns() / 1e9:.1f} s '
                f'after {self.republish_s} s: publishing it again', throttle_duration_sec=10.0)
            if self._sent is not None and self._sent[0] == self.session.stamp_ns():
                self._send(self._sent[1])  # the same messages: nothing to render again
            else:
                self._publish_observation()

    def _on_tick(self) -> None:
        if not self.session.ready or self.session.done:
            return
        now = time.monotonic()
        if self._latest_action is None:
            # A new episode (or a restore) waits up to the stale timeout for its first
            # action: a reset inside a tick made the next tick due at once, before any
            # policy could answer, and every episode began with a brake.
            if now - self._timeline_wall <= self.stale_timeout_s:
                return
            waypoint = self.session.braking_waypoint()
            self.get_logger().warning(
                f'no action for the episode after {self.stale_timeout_s} s: braking',
                throttle_duration_sec=2.0)
        elif now - self._latest_action_wall <= self.stale_timeout_s:
            a = self._latest_action
            waypoint = np.array([a.waypoint_x_m, a.waypoint_y_m])
        else:
            waypoint = self.session.braking_waypoint()
            self.get_logger().warning(
                f'no action for {self.stale_timeout_s} s: braking', throttle_duration_sec=2.0)
        self._advance(waypoint)


def episode_outcome(out: StepReport) -> str:
    """Why an episode ended: the first event set of the step that ended it."""
    for name in EPISODE_EVENTS:
        if getattr(out, name):
            return name
    return 'unknown'


def main(args: list[str] | None = None) -> None:
    run_node(SimNode, args, 'gsdrive_sim')


if __name__ == '__main__':
    main()
