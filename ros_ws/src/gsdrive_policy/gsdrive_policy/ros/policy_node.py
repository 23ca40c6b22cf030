"""`ros2 run gsdrive_policy policy_node`: the GSDrive policy as a ROS 2 node.

Subscribes to six camera image topics (rgb8/bgr8 `Image`, or jpeg/png `CompressedImage`
with `image_transport:=compressed`) + their CameraInfo, the camera rig (or a calibration
YAML), detections (optional), ego odometry and the route (and, for a policy that reads road
edges, `FusionConfig.use_road_edges`, the route's `route/left_edge` and `route/right_edge`,
joined to the route of the same stamp); synchronises them by stamp;
runs the policy; publishes the multi-mode trajectories, the chosen plan (nav_msgs/Path)
and the anchor action, all stamped with the input stamp. Cameras may differ in resolution
(each is resized to the policy's input size, its intrinsics scaled to match).

A frame that cannot be answered publishes nothing and never stops the node: bad inputs
(WARN), outputs with NaN/inf (ERROR; nothing of that frame is published) and errors raised
by the network (ERROR; each kind logged once with its traceback) are logged, throttled, and
reported on /diagnostics with counters (`skipped_frames`, ...); the next good frame is
answered again.

    ros2 run gsdrive_policy policy_node                       # the shipped default policy
    ros2 run gsdrive_policy policy_node --ros-args -p checkpoint:=runs/il/small.pt
    ros2 run gsdrive_policy policy_node --ros-args -r __ns:=/sim1   # beside the sim in /sim1

The policy acts only with a route: until the (latched) route came it holds the latest
input set and answers it when the route comes, and /diagnostics lists `route` among the
missing inputs. A node that joined late used to answer its first camera frames with a
made-up straight road, as the route's transient-local delivery can trail the first images;
`-p require_route:=false` keeps that fallback (50 m straight ahead) for camera topics with
no route source. A road-edge policy acts only with a route whose edges came (the three
Paths of one publication) and lists `route_edges` until they do; other policies neither
subscribe to the edges nor wait for them.

Names are relative: the node starts in `/gsdrive`, and `-r __ns:=` moves it with all its
topics. Between episodes (the sim's `sim/step_info` said the episode ended, and no new
observation came) missing inputs are no problem: /diagnostics says it waits, nothing warns.
"""

from __future__ import annotations

import time
import traceback

import numpy as np
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from gsdrive_interfaces.msg import AgentDetectionArray, StepInfo
from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg
from gsdrive_interfaces.msg import CameraRig as CameraRigMsg
from gsdrive_interfaces.msg import MultiModeTrajectory as MultiModeTrajectoryMsg
from gsdrive_msgs_py.core import (
    CAMERA_NAMES,
    AnchorAction,
    Camera,
    CameraRig,
    MultiModeTrajectory,
    Route,
)
from gsdrive_msgs_py.core.sync import StampSynchronizer, SyncedSet
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import (
    CAMERA_SUB_QOS,
    DEFAULT_NAMESPACE,
    EGO_FRAME,
    LATCHED_QOS,
    RELIABLE_QOS,
    WORLD_FRAME,
    Topics,
    refuse_namespace_parameter,
)
from gsdrive_msgs_py.ros.spin import run_node
from gsdrive_policy.core.checkpoint import load_checkpoint
from gsdrive_policy.core.observation import observation_from_core
from gsdrive_policy.ros.share import DEFAULT_CHECKPOINT, default_checkpoint

# StepInfo flags that end an episode (gsdrive_sim.core.sim.EPISODE_EVENTS).
EPISODE_END_FLAGS = ('collided_dynamic', 'collided_static', 'off_road', 'deviated',
                     'wrong_way', 'route_complete', 'time_limit')


def _d(text: str) -> ParameterDescriptor:
    """Every parameter is read once at start-up: read-only (`ros2 param set` refuses)."""
    return ParameterDescriptor(description=text + ' (read at start-up)', read_only=True)


class PolicyNode(Node):
    """A shell around `GSDrivePolicy.act`: subscriptions, synchronisation, publishing."""

    def __init__(self, namespace: str = DEFAULT_NAMESPACE, **node_kwargs: object) -> None:
        """`namespace` is the default one (`-r __ns:=` overrides it); `node_kwargs` go to
        rclpy's Node."""
        super().__init__('gsdrive_policy', namespace=namespace, **node_kwargs)
        refuse_namespace_parameter(self)
        p = self.declare_parameter
        p('checkpoint', '', _d('Policy checkpoint (.pt) to load (default: the shipped '
                               f'{DEFAULT_CHECKPOINT})'))
        p('cameras', list(CAMERA_NAMES), _d('Rig camera names, in the policy\'s order'))
        p('image_topics', [''], _d('Image topic per camera (default: the contract\'s)'))
        p('camera_info_topics', [''], _d('CameraInfo topic per camera (default: contract)'))
        p('image_transport', 'raw', _d("'raw' (sensor_msgs/Image rgb8 or bgr8) or "
                                       "'compressed' (sensor_msgs/CompressedImage)"))
        p('calibration_yaml', '', _d('Camera extrinsics from this YAML instead of the '
                                     'rig topic (CameraRig.save_yaml layout)'))
        p('use_detections', True, _d('Subscribe to detections and act on the sets that have '
                                 'them (false: act without detections)'))
        p('sync_tolerance_s', 0.03, _d('Largest stamp difference within one input set [s]'))
        p('stale_after_s', 2.0, _d('Report inputs missing for this long [s]'))
        p('require_route', True, _d('Hold input sets until a route came (false: act on 50 m '
                                    'straight ahead until one comes)'))
        p('cfg_scale', 0.0, _d('Classifier-free guidance scale (0: the checkpoint config\'s)'))
        p('ode_steps', 0, _d('Flow ODE steps (0: the checkpoint config\'s)'))
        p('device', 'cpu', _d("Torch device, e.g. 'cpu' or 'cuda:0'"))
        g = lambda name: self.get_parameter(name).value  # noqa: E731
        t = self.topics = Topics.relative_names()
        self.cameras = list(g('cameras'))
        image_topics = [x for x in g('image_topics') if x] or [
            t.compressed_image(c) if g('image_transport') == 'compressed' else t.image(c)
            for c in self.cameras]
        info_topics = [x for x in g('camera_info_topics') if x] or [
            t.camera_info(c) for c in self.cameras]
        if len(image_topics) != len(self.cameras) or len(info_topics) != len(self.cameras):
            raise ValueError(f'need one image and one camera_info topic per camera '
                             f'({len(self.cameras)}); got {len(image_topics)} and '
                             f'{len(info_topics)}')
        if g('image_transport') not in ('raw', 'compressed'):
            raise ValueError(f"image_transport must be 'raw' or 'compressed', got "
                             f"{g('image_transport')!r}")
        self.device = torch.device(g('device'))
        ckpt_path = g('checkpoint') or default_checkpoint()
        ckpt = load_checkpoint(ckpt_path, self.device)
        self.policy, self.cfg, self.trained_rig = ckpt.policy, ckpt.config, ckpt.rig
        self.grid = self.cfg.grid
        self.cfg_scale = float(g('cfg_scale')) or None
        self.ode_steps = int(g('ode_steps')) or None
        self.stale_after_ns = int(float(g('stale_after_s')) * 1e9)

        self.extrinsics: dict[str, np.ndarray] = {}
        if g('calibration_yaml'):
            calib = CameraRig.load_yaml(g('calibration_yaml'))
            self.extrinsics = {c.name: c.T_ego_camera for c in calib.cameras}
        else:
            self.create_subscription(CameraRigMsg, t.camera_rig, self._on_rig, LATCHED_QOS)
        self.infos: dict[str, tuple] = {}
        self.route: Route | None = None  # the latest route; with its edges once they came
        self.needs_edges = self.cfg.fusion.use_road_edges
        self.require_route = bool(g('require_route')) or self.needs_edges
        # The route messages of the publication being joined: 'route', 'left', 'right'.
        self._route_msgs: dict[str, Path] = {}
        self._held: SyncedSet | None = None  # an input set waiting for the route's edges
        streams = [f'cam:{c}' for c in self.cameras] + ['odom']
        # Detections are required when used: as an optional stream they joined a set only
        # when their callback happened to run before the odometry's, so the policy acted
        # on some frames without the agents it was given (measured in `make demo`).
        if g('use_detections'):
            streams.append('dets')
        self.sync = StampSynchronizer(
            streams, tolerance_ns=int(float(g('sync_tolerance_s')) * 1e9))
        # The route's subscriptions first: when a new episode's route and first observation
        # are ready in one wait, the executor takes them in this order.
        self.create_subscription(Path, t.route, self._on_route_part('route'), LATCHED_QOS)
        if self.needs_edges:
            self.create_subscription(Path, t.route_left_edge, self._on_route_part('left'),
                                     LATCHED_QOS)
            self.create_subscription(Path, t.route_right_edge, self._on_route_part('right'),
                                     LATCHED_QOS)
        msg_type = CompressedImage if g('image_transport') == 'compressed' else Image
        for cam, img_topic, info_topic in zip(self.cameras, image_topics, info_topics,
                                              strict=True):
            self.create_subscription(msg_type, img_topic, self._pusher(f'cam:{cam}'),
                                     CAMERA_SUB_QOS)
            self.create_subscription(CameraInfo, info_topic, self._info_cb(cam),
                                     CAMERA_SUB_QOS)
        self.create_subscription(Odometry, t.odometry, self._pusher('odom'), RELIABLE_QOS)
        if g('use_detections'):
            self.create_subscription(AgentDetectionArray, t.detections, self._pusher('dets'),
                                     RELIABLE_QOS)
        self.create_subscription(StepInfo, t.step_info, self._on_step_info, RELIABLE_QOS)
        self._episode_over = False  # the sim said the episode ended; no input came since
        self._episode_end_ns = -1  # the stamp of that episode's last observation
        self.pub_traj = self.create_publisher(MultiModeTrajectoryMsg, t.trajectories,
                                              RELIABLE_QOS)
        self.pub_plan = self.create_publisher(Path, t.plan, RELIABLE_QOS)
        self.pub_action = self.create_publisher(AnchorActionMsg, t.action, RELIABLE_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', RELIABLE_QOS)
        self._last_output_wall = time.monotonic()
        self._last_input_wall = time.monotonic()
        self._rig_warned = False
        self.outputs = 0
        # Frames not answered, by reason; the worst problem since the last report.
        self.skipped = {'bad_inputs': 0, 'nonfinite_outputs': 0, 'step_errors': 0}
        self._problem: tuple[bytes, str] | None = None
        self._tracebacks_logged: set[str] = set()
        self.create_timer(1.0, self._report)
        self.get_logger().info(f'policy {self.cfg.name!r} from {ckpt_path} '
                               f'({self.policy.num_parameters()} parameters) ready')

    # ---- inputs ---------------------------------------------------------------------------
    def _pusher(self, stream: str):
        def push(msg) -> None:
            stamp = codecs.stamp_to_ns(msg.header.stamp)
            self._last_input_wall = time.monotonic()
            if self._episode_over and stamp != self._episode_end_ns:
                self._episode_over = False  # an observation of the next episode
            jumps = self.sync.time_jumps
            self.sync.push(stream, stamp, msg, time.monotonic_ns())
            if self.sync.time_jumps != jumps:
                self.get_logger().info(f'input time jumped back to {stamp / 1e9:.3f} s (a reset '
                                       'or a replay loop): synchronizer buffers cleared')
            synced = self.sync.pop()
            if synced is not None:
                self._run(synced)
        return push

    def _info_cb(self, cam: str):
        def on_info(msg: CameraInfo) -> None:
            try:
                self.infos[cam] = (*codecs.intrinsics_from_camera_info(msg),
                                   msg.distortion_model, msg.header.frame_id)
            except ValueError as exc:
                self.get_logger().warning(f'camera {cam}: bad CameraInfo: {exc}',
                                          throttle_duration_sec=5.0)
        return on_info

    def _on_rig(self, msg: CameraRigMsg) -> None:
        try:
            rig = codecs.rig_from_msg(msg, expected_frame=EGO_FRAME)
        except ValueError as exc:
            self.get_logger().warning(f'bad camera rig message: {exc}',
                                      throttle_duration_sec=5.0)
            return
        self.extrinsics = {c.name: c.T_ego_camera for c in rig.cameras}

    def _on_step_info(self, msg: StepInfo) -> None:
        """The sim's step report: after the one that ends an episode, inputs stop until the
        next reset (lockstep without auto_reset), which is no missing input."""
        if any(getattr(msg, flag) for flag in EPISODE_END_FLAGS):
            self._episode_over, self._episode_end_ns = True, codecs.stamp_to_ns(msg.stamp)

    def _on_route_part(self, part: str):
        """The route ('route') or one of its edges ('left', 'right'). Each publication
        (a reset) sends all three with one stamp, and every episode starts at the same sim
        time: so a part that comes drops the edges in force (they may be the last
        episode's), and the three parts of one stamp are joined once, then forgotten."""
        def on_part(msg: Path) -> None:
            if part == 'route':
                try:
                    route = codecs.route_from_path(msg, expected_frame=WORLD_FRAME)
                except ValueError as exc:
                    self.get_logger().warning(f'bad route: {exc}', throttle_duration_sec=5.0)
                    return
            elif self.route is not None:
                route = Route(self.route.stamp_ns, self.route.points_xy, self.route.frame_id)
            else:
                route = None
            self.route = route
            if self.needs_edges:
                self._route_msgs[part] = msg
                self._join_route()
            elif route is not None:
                self._answer_held()
        return on_part

    def _answer_held(self) -> None:
        """The input set held for the route (or its edges), if any, is answered now."""
        held, self._held = self._held, None
        if held is not None:
            self._run(held)

    def _join_route(self) -> None:
        """The route with its edges once all three parts of one stamp came; then the input
        set held for them, if any, is answered."""
        parts = self._route_msgs
        if len(parts) < 3 or len({codecs.stamp_to_ns(m.header.stamp)
                                  for m in parts.values()}) > 1:
            return
        try:
            route = codecs.route_from_path(parts['route'], expected_frame=WORLD_FRAME)
            self.route = codecs.route_with_edges(route, parts['left'], parts['right'])
        except ValueError as exc:
            self.get_logger().warning(f'bad route edges: {exc}', throttle_duration_sec=5.0)
            return
        finally:
            parts.clear()
        self._answer_held()

    def _route_missing(self) -> list[str]:
        """What the policy still waits for ('route', 'route_edges'), else []."""
        if self.route is None:
            return ['route'] if self.require_route else []
        return ['route_edges'] if self.needs_edges and not self.route.has_edges else []

    # ---- one policy step ------------------------------------------------------------------
    def _decode(self, cam: str, msg) -> np.ndarray:
        if cam not in self.infos:
            raise ValueError(f'camera {cam}: no CameraInfo yet')
        intr, D, model, _ = self.infos[cam]
        size = (intr.width, intr.height)
        try:
            if isinstance(msg, CompressedImage):
                img = codecs.compressed_image_from_msg(msg, expected_size=size)
            else:
                img = codecs.image_from_msg(msg, expected_size=size)
        except ValueError as exc:
            raise ValueError(f'camera {cam}: {exc}') from exc
        return codecs.undistort_image(img, intr, D, model)

    def _rig(self) -> CameraRig:
        missing = [c for c in self.cameras if c not in self.extrinsics]
        if missing:
            raise ValueError(f'no extrinsics for cameras {missing} (rig topic or '
                             'calibration_yaml)')
        rig = CameraRig(tuple(Camera(c, self.infos[c][3], self.infos[c][0],
                                     self.extrinsics[c]) for c in self.cameras))
        if self.trained_rig is not None and not self._rig_warned:
            w, h = self.trained_rig.cameras[0].intrinsics.width, \
                self.trained_rig.cameras[0].intrinsics.height
            if rig.scaled(w, h).digest() != self.trained_rig.digest():
                self.get_logger().warning('camera rig differs from the one the policy was '
                                          'trained on (intrinsics or extrinsics)')
            self._rig_warned = True
        return rig

    def _run(self, synced: SyncedSet) -> None:
        try:
            self._act(synced)
        except Exception as exc:  # noqa: BLE001 (one frame must never stop the node)
            if not self.context.ok():
                return  # shutting down (SIGINT mid-frame): publishing fails, nothing is wrong
            self._step_error(synced.stamp_ns, exc)

    def _act(self, synced: SyncedSet) -> None:
        """Inputs -> policy -> the three outputs; a frame that fails publishes nothing."""
        stamp = synced.stamp_ns
        if self._route_missing():  # answered once the route (and its edges) came
            self._held = synced
            return
        try:
            ego = codecs.ego_from_odometry(synced.items['odom'], expected_frame=WORLD_FRAME)
            dets = synced.items.get('dets')
            dets = codecs.detections_from_msg(dets) if dets is not None else None
            route = self.route or Route(stamp, np.array(
                [[ego.x_m, ego.y_m], [ego.x_m + 50 * np.cos(ego.yaw_rad),
                                      ego.y_m + 50 * np.sin(ego.yaw_rad)]]))
            images = rig = None
            if self.cfg.use_images:
                images = [self._decode(c, synced.items[f'cam:{c}']) for c in self.cameras]
                rig = self._rig()
            obs = observation_from_core(images, rig, ego, route, dets, self.cfg, self.device)
        except ValueError as exc:
            self._skip('bad_inputs', DiagnosticStatus.WARN, f'bad inputs at {stamp}: {exc}')
            return
        out = self.policy.act(obs, cfg_scale=self.cfg_scale, ode_steps=self.ode_steps)
        traj = out.trajectories[0].float().cpu().numpy()  # [M, T, 2]
        probs = out.mode_probs[0].float().cpu().numpy()  # [M]
        bad = [name for name, v in (('trajectories', traj), ('mode probabilities', probs))
               if not np.isfinite(v).all()]
        if bad:
            self._skip('nonfinite_outputs', DiagnosticStatus.ERROR,
                       f'policy output at {stamp} has NaN/inf {" and ".join(bad)} (is the '
                       'checkpoint broken?): nothing published')
            return
        best = int(probs.argmax())
        try:  # every message built before any goes out: all of a frame or nothing
            msgs = [(self.pub_traj, codecs.trajectory_to_msg(MultiModeTrajectory(
                        stamp, traj, probs, self.cfg.spec.dt_s, best))),
                    (self.pub_plan, codecs.plan_to_path(traj[best], stamp,
                                                        dt_s=self.cfg.spec.dt_s)),
                    (self.pub_action, codecs.action_to_msg(AnchorAction.from_indices(
                        self.grid, int(out.action_x[0]), int(out.action_y[0]), stamp)))]
        except ValueError as exc:
            self._skip('nonfinite_outputs', DiagnosticStatus.ERROR,
                       f'policy output at {stamp} is invalid: {exc}: nothing published')
            return
        for pub, msg in msgs:
            pub.publish(msg)
        self._last_output_wall = time.monotonic()
        self.outputs += 1

    def _skip(self, reason: str, level: bytes, message: str) -> None:
        """Count, log (throttled) and remember for /diagnostics a frame left unanswered."""
        self.skipped[reason] += 1
        if self._problem is None or level >= self._problem[0]:
            self._problem = (level, message)
        text = f'{message} ({reason}: {self.skipped[reason]} frames so far)'
        # One call site per severity: rclpy refuses to change a call site's severity.
        if level == DiagnosticStatus.ERROR:
            self.get_logger().error(text, throttle_duration_sec=2.0)
        else:
            self.get_logger().warning(text, throttle_duration_sec=2.0)

    def _step_error(self, stamp: int, exc: Exception) -> None:
        """An exception out of a policy step (torch's RuntimeError, or a bug): skipped and
        reported; the first of each kind is logged with its traceback, so a programming error
        is not swallowed."""
        kind = f'{type(exc).__module__}.{type(exc).__qualname__}'
        if kind not in self._tracebacks_logged:
            self._tracebacks_logged.add(kind)
            self.get_logger().error(
                f'policy step at {stamp} raised {kind} (frame skipped; later ones are only '
                'counted):\n' + ''.join(traceback.format_exception(exc)))
        self._skip('step_errors', DiagnosticStatus.ERROR,
                   f'policy step at {stamp} failed: {kind}: {exc}')

    # ---- health ---------------------------------------------------------------------------
    def _report(self) -> None:
        now = time.monotonic()
        stale = now - self._last_output_wall > self.stale_after_ns / 1e9
        missing = self.sync.missing() + self._route_missing()
        late = [s for s, t in self.sync.last_arrival_ns.items()
                if now * 1e9 - t > self.stale_after_ns]
        level, message = DiagnosticStatus.OK, 'ok'
        # No episode runs: the last one ended and nothing arrived since its last observation.
        idle = self._episode_over and now - self._last_input_wall > self.stale_after_ns / 1e9
        if idle:
            stale, message = False, 'episode ended: waiting for the next one'
        if stale:
            level = DiagnosticStatus.WARN
            message = (f'no output for {now - self._last_output_wall:.1f} s; missing '
                       f'{missing or late}')
        problem, self._problem = self._problem, None  # the worst skip since the last report
        if problem is not None and problem[0] >= level:
            level, message = problem
        status = DiagnosticStatus(
            name=f'{self.get_fully_qualified_name()}: inputs',
            hardware_id=self.get_fully_qualified_name(), level=level,
            message=message,
            values=[KeyValue(key='outputs', value=str(self.outputs)),
                    KeyValue(key='skipped_frames', value=str(sum(self.skipped.values()))),
                    *(KeyValue(key=k, value=str(v)) for k, v in self.skipped.items()),
                    KeyValue(key='dropped_sets', value=str(self.sync.dropped)),
                    KeyValue(key='time_jumps', value=str(self.sync.time_jumps)),
                    KeyValue(key='missing', value=','.join(missing)),
                    KeyValue(key='late', value=','.join(late))])
        self.pub_diag.publish(DiagnosticArray(header=codecs.header(time.time_ns(), ''),
                                              status=[status]))
        if stale:
            self.get_logger().warning(message, throttle_duration_sec=5.0)


def main(args: list[str] | None = None) -> None:
    run_node(PolicyNode, args, 'gsdrive_policy')


if __name__ == '__main__':
    main()
