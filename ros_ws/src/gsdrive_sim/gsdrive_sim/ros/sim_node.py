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

Modes (`mode`; the rules are `gsdrive_sim.core.action_gate`'s): lockstep (default) steps
when an action answering the latest observation arrives on `<ns>/policy/action` (or a
trainer calls `step`); realtime steps at `rate_hz` with the latest action, and brakes
after `stale_action_timeout_s` without one.

    ros2 run gsdrive_sim sim_node --ros-args -p scenario_seed:=3 -p mode:=lockstep
    ros2 run gsdrive_sim sim_node --ros-args -r __ns:=/sim1       # a second one beside it

The base reward is the parameters `reward.<field>`, one double per `RewardConfig` field
(`reward_parameter_args` writes them all: the RAD baseline starts its sim nodes with them).
"""

from __future__ import annotations

import time
from collections.abc import Callable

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
from gsdrive_sim.core.action_gate import ActionGate, Decision, Do
from gsdrive_sim.core.node_config import SIM_NODE_PARAMETERS, ParameterSpec, SimNodeConfig
from gsdrive_sim.core.node_report import FailureLog, episode_end_message
from gsdrive_sim.core.session import (
    MAX_PROBE_CANDIDATES,
    SimSession,
    SimSessionError,
    release_freed_memory,
)
from gsdrive_sim.core.snapshots import SnapshotError, SnapshotStore


def _desc(spec: ParameterSpec) -> ParameterDescriptor:
    # Every parameter is read once at start-up: read-only, so `ros2 param set` says so
    # instead of reporting success and changing nothing.
    d = ParameterDescriptor(description=spec.description + ' (read at start-up)',
                            read_only=True, dynamic_typing=spec.dynamic_typing)
    if spec.lo is not None and spec.integer:
        d.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi), step=1)]
    elif spec.lo is not None:
        d.floating_point_range = [FloatingPointRange(from_value=spec.lo, to_value=spec.hi,
                                                     step=0.0)]
    return d


class SimNode(Node):
    """A shell around `SimSession` and `ActionGate`: parameters, publishers, services,
    timers."""

    def __init__(self, namespace: str = DEFAULT_NAMESPACE, **node_kwargs: object) -> None:
        """`namespace` is the default one (`-r __ns:=` overrides it); `node_kwargs` go to
        rclpy's Node (a `context`, `parameter_overrides`: how a test builds one
        in-process)."""
        super().__init__('gsdrive_sim', namespace=namespace, **node_kwargs)
        refuse_namespace_parameter(self)
        for spec in SIM_NODE_PARAMETERS:
            self.declare_parameter(spec.name, spec.default, _desc(spec))
        self.config = c = SimNodeConfig.from_parameters(
            {spec.name: self.get_parameter(spec.name).value for spec in SIM_NODE_PARAMETERS})
        self.topics = t = Topics.relative_names()
        self.rig = nuscenes_rig(c.width, c.height)
        self.session = SimSession(c.session, self.rig)
        if c.session.preload_scenes:  # before any service exists: not ready until built
            seconds = self.session.preload()
            self.get_logger().info(f'preloaded {len(c.session.preload_scenes)} scenes in '
                                   f'{seconds:.1f} s')
        self.snapshots: SnapshotStore = SnapshotStore(c.max_snapshots)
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
                *([(t.lidar, PointCloud2)] if c.lidar_stride else []),
                *[(t.image(cam.name), Image) for cam in self.rig.cameras],
                *[(t.camera_info(cam.name), CameraInfo) for cam in self.rig.cameras]]}
        self._failures = FailureLog()
        for srv, name, handler in ((Reset, t.srv_reset, self._on_reset),
                                   (Step, t.srv_step, self._on_step),
                                   (Snapshot, t.srv_snapshot, self._on_snapshot),
                                   (Restore, t.srv_restore, self._on_restore),
                                   (Probe, t.srv_probe, self._on_probe)):
            self.create_service(srv, name, self._guarded(name, handler, srv))
        self.create_subscription(AnchorActionMsg, t.action,
                                 self._guarded(t.action, self._on_action),
                                 publisher_qos(t, t.action))
        self._scene_id = ''  # the scene of the last reset (auto_reset repeats it)
        self.gate = ActionGate(c.gate, time.monotonic())
        # The first episode starts from a timer: no heavy work in __init__.
        self._start_timer = self.create_timer(0.0, self._start)
        if c.gate.mode == 'realtime':
            self.create_timer(1.0 / c.rate_hz, self._guarded('tick', self._on_tick))
        elif c.gate.republish_s > 0:
            self.create_timer(min(c.gate.republish_s, 0.25),
                              self._guarded('republish', self._on_idle))
        self.get_logger().info(f'sim node in {c.gate.mode} mode under {self.get_namespace()}')

    @property
    def _observed_ns(self):  # the gate's (tests read them here)
        return self.gate.observed_ns

    @property
    def _previous_ns(self) -> set[int]:
        return self.gate.previous_ns

    # ---- errors ----------------------------------------------------------------------------
    def _unexpected(self, where: str, exc: Exception) -> str:
        """Log an exception no check foresaw (the first of each kind with its traceback);
        returns the one-line reason a response carries."""
        reason, trace = self._failures.report(where, exc)
        if trace is not None:
            self.get_logger().error(f'{reason} (the node keeps serving):\n' + trace)
        else:
            self.get_logger().error(reason, throttle_duration_sec=2.0)
        return reason

    def _guarded(self, where: str, callback: Callable, srv: type | None = None) -> Callable:
        """A callback whose unforeseen exceptions are logged, not fatal; a service answers
        them as `success: false` with the reason (a request is never fatal)."""
        def run(*args):
            try:
                return callback(*args)
            except Exception as exc:  # noqa: BLE001 (no request, message or tick may end the node)
                reason = self._unexpected(where, exc)
                if srv is None:
                    return None
                out = srv.Response()
                out.success, out.message = False, reason
                return out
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
        sensors = s.render_sensors(self.config.lidar_stride)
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
        self._send(msgs)
        self.gate.observed(stamp, msgs)

    def _send(self, msgs: list[tuple[str, object]]) -> None:
        for topic, msg in msgs:
            self._publish(topic, msg)
        self.gate.sent(time.monotonic())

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
        self.gate.new_timeline(time.monotonic())
        self._publish_static()
        self._publish_observation()
        self.get_logger().info(f'reset: {summary}')
        return summary

    def _advance(self, waypoint_xy: np.ndarray) -> StepReport:
        out = self.session.step(waypoint_xy)
        self._publish(self.topics.step_info,
                      codecs.step_report_to_msg(out, self.session.stamp_ns()))
        self._publish_observation()
        if out.terminated or out.truncated:
            self.get_logger().info(episode_end_message(
                out, self.topics.step_info, self.topics.srv_reset, self.config.auto_reset))
            if self.config.auto_reset:  # the scene of the last reset, with the next seed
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
        self.gate.new_timeline(time.monotonic())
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
        decision = self.gate.on_action(action, self._running_stamp(), time.monotonic())
        try:
            self._execute(decision)
        except SimSessionError as exc:
            self.get_logger().warning(str(exc), throttle_duration_sec=2.0)

    def _on_idle(self) -> None:
        self._execute(self.gate.on_idle(self._running_stamp(), time.monotonic()))

    def _on_tick(self) -> None:
        running = self.session.ready and not self.session.done
        self._execute(self.gate.on_tick(running, time.monotonic()))

    def _running_stamp(self) -> int | None:
        """The current observation's stamp; None before the first reset or after the end."""
        s = self.session
        return s.stamp_ns() if s.ready and not s.done else None

    def _execute(self, d: Decision) -> None:
        """Log what the gate says, then do what it decided."""
        waypoint = self.session.braking_waypoint() if d.do is Do.BRAKE else d.waypoint_xy
        if d.warning is not None:
            self.get_logger().warning(d.warning)
        if d.info is not None:
            self.get_logger().info(d.info)
        if d.do in (Do.STEP, Do.BRAKE):
            self._advance(waypoint)
        elif d.do is Do.RESEND:
            self._send(d.messages)  # the same messages: nothing to render again
        elif d.do is Do.PUBLISH:
            self._publish_observation()


def main(args: list[str] | None = None) -> None:
    run_node(SimNode, args, 'gsdrive_sim')


if __name__ == '__main__':
    main()
