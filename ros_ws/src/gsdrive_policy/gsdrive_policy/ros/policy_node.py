"""`ros2 run gsdrive_policy policy_node`: the GSDrive policy as a ROS 2 node.

Subscribes to the cameras (rgb8/bgr8 `Image`, or jpeg/png `CompressedImage` with
`image_transport:=compressed`) and their CameraInfo, the camera rig (or a calibration YAML),
detections (optional), ego odometry and the route (and, for a road-edge policy, the route's
`route/left_edge` and `route/right_edge`); synchronises them by stamp; runs the policy;
publishes the multi-mode trajectories, the chosen plan (nav_msgs/Path) and the anchor
action, stamped with the input stamp. Cameras may differ in resolution (each is resized to
the policy's input, its intrinsics scaled to match). A frame that cannot be answered (bad
inputs: WARN; NaN/inf outputs or a network error: ERROR, each kind logged once with its
traceback) publishes nothing, is counted on /diagnostics (`skipped_frames`, ...) and never
stops the node.

    ros2 run gsdrive_policy policy_node                       # the shipped default policy
    ros2 run gsdrive_policy policy_node --ros-args -p checkpoint:=runs/il/small.pt
    ros2 run gsdrive_policy policy_node --ros-args -r __ns:=/sim1   # beside the sim in /sim1

The policy acts only with a route (`-p require_route:=false`: 50 m straight ahead until
one comes), a road-edge policy only with its edges too; between episodes missing inputs
are no problem: `gsdrive_policy.core.inputs` decides all that (its docstring says why),
this shell decodes messages, calls it and publishes. Names are relative (`-r __ns:=` moves
the node, which starts in `/gsdrive`, with all its topics).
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
from gsdrive_msgs_py.core import EGO_FRAME, WORLD_FRAME, CameraRig, Topics
from gsdrive_msgs_py.core.sync import StampSynchronizer, SyncedSet
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import DEFAULT_NAMESPACE, refuse_namespace_parameter
from gsdrive_msgs_py.ros.qos import CAMERA_SUB_QOS, LATCHED_QOS, RELIABLE_QOS
from gsdrive_msgs_py.ros.spin import run_node
from gsdrive_policy.core import inputs as core
from gsdrive_policy.core.checkpoint import load_checkpoint
from gsdrive_policy.core.node_config import PolicyNodeConfig
from gsdrive_policy.ros.share import DEFAULT_CHECKPOINT, default_checkpoint


def _d(text: str) -> ParameterDescriptor:
    """Every parameter is read once at start-up: read-only (`ros2 param set` refuses)."""
    return ParameterDescriptor(description=text + ' (read at start-up)', read_only=True)


class PolicyNode(Node):
    """A shell around `GSDrivePolicy.act`: subscriptions, synchronisation, publishing."""

    route = property(lambda self: self.inputs.route)  # the route in force (with its edges)
    skipped = property(lambda self: self.health.skipped)  # frames not answered, by reason

    def __init__(self, namespace: str = DEFAULT_NAMESPACE, **node_kwargs: object) -> None:
        """`namespace` is the default one (`-r __ns:=` overrides it); `node_kwargs` go to
        rclpy's Node."""
        super().__init__('gsdrive_policy', namespace=namespace, **node_kwargs)
        refuse_namespace_parameter(self)
        params = PolicyNodeConfig.parameters()
        for name, default, text in params:
            self.declare_parameter(name, default, _d(text.format(
                default_checkpoint=DEFAULT_CHECKPOINT)))
        conf = self.config = PolicyNodeConfig(**{
            name: self.get_parameter(name).value for name, _, _ in params})
        t = self.topics = Topics.relative_names()
        self.cameras, self.device = list(conf.cameras), torch.device(conf.device)
        ckpt_path = conf.checkpoint or default_checkpoint()
        ckpt = load_checkpoint(ckpt_path, self.device)
        self.policy, self.cfg = ckpt.policy, ckpt.config
        self.cfg_scale = float(conf.cfg_scale) or None
        self.ode_steps = int(conf.ode_steps) or None
        self.inputs = core.PolicyInputs(self.cameras, self.cfg, conf.require_route, ckpt.rig,
                                        self.device, self._rig_differs)
        if conf.calibration_yaml:
            calib = CameraRig.load_yaml(conf.calibration_yaml)
            self.inputs.extrinsics = {c.name: c.T_ego_camera for c in calib.cameras}
        else:
            self.create_subscription(CameraRigMsg, t.camera_rig, self._on_rig, LATCHED_QOS)
        # Detections are required when used: as an optional stream they joined a set only
        # when their callback happened to run before the odometry's, so the policy acted
        # on some frames without the agents it was given (measured in `make demo`).
        streams = [f'cam:{c}' for c in self.cameras] + ['odom']
        self.sync = StampSynchronizer(streams + (['dets'] if conf.use_detections else []),
                                      tolerance_ns=conf.sync_tolerance_ns)
        # The route's subscriptions first: when a new episode's route and first observation
        # are ready in one wait, the executor takes them in this order.
        sub = self.create_subscription
        sub(Path, t.route, self._on_route_part('route'), LATCHED_QOS)
        if self.inputs.needs_edges:
            sub(Path, t.route_left_edge, self._on_route_part('left'), LATCHED_QOS)
            sub(Path, t.route_right_edge, self._on_route_part('right'), LATCHED_QOS)
        for cam, img_topic, info_topic in zip(self.cameras, conf.image_topic_names(),
                                              conf.info_topic_names(), strict=True):
            sub(CompressedImage if conf.compressed else Image, img_topic,
                self._pusher(f'cam:{cam}'), CAMERA_SUB_QOS)
            sub(CameraInfo, info_topic, self._info_cb(cam), CAMERA_SUB_QOS)
        sub(Odometry, t.odometry, self._pusher('odom'), RELIABLE_QOS)
        if conf.use_detections:
            sub(AgentDetectionArray, t.detections, self._pusher('dets'), RELIABLE_QOS)
        sub(StepInfo, t.step_info, self._on_step_info, RELIABLE_QOS)
        pub = self.create_publisher
        self.pub_traj = pub(MultiModeTrajectoryMsg, t.trajectories, RELIABLE_QOS)
        self.pub_plan = pub(Path, t.plan, RELIABLE_QOS)
        self.pub_action = pub(AnchorActionMsg, t.action, RELIABLE_QOS)
        self.pub_diag = pub(DiagnosticArray, '/diagnostics', RELIABLE_QOS)
        self.health = core.InputHealth(conf.stale_after_ns, time.monotonic())
        self._tracebacks_logged: set[str] = set()
        self.create_timer(1.0, self._report)
        self.get_logger().info(f'policy {self.cfg.name!r} from {ckpt_path} '
                               f'({self.policy.num_parameters()} parameters) ready')

    # ---- inputs ---------------------------------------------------------------------------
    def _pusher(self, stream: str):
        def push(msg) -> None:
            stamp = codecs.stamp_to_ns(msg.header.stamp)
            self.health.input_came(stamp, time.monotonic())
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
                self.inputs.camera_info_came(cam, *codecs.intrinsics_from_camera_info(msg),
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
        self.inputs.extrinsics = {c.name: c.T_ego_camera for c in rig.cameras}

    def _rig_differs(self) -> None:
        self.get_logger().warning(core.RIG_MISMATCH)

    def _on_step_info(self, msg: StepInfo) -> None:
        """The sim's step report: after one that ends an episode, inputs may stop."""
        if any(getattr(msg, flag) for flag in core.EPISODE_END_FLAGS):
            self.health.episode_ended(codecs.stamp_to_ns(msg.stamp))

    def _on_route_part(self, part: str):
        """The route ('route') or one of its edges ('left', 'right'), decoded; the core
        joins the three parts of one stamp."""
        def on_part(msg: Path) -> None:
            try:
                route = codecs.route_from_path(msg, expected_frame=WORLD_FRAME)
            except ValueError as exc:
                if part == 'route':
                    self.get_logger().warning(f'bad route: {exc}', throttle_duration_sec=5.0)
                    return
                route = exc  # a bad edge still counts as its stamp's part: the join fails
            update = self.inputs.route_came(route) if part == 'route' else \
                self.inputs.edge_came(part, codecs.stamp_to_ns(msg.header.stamp), route)
            if update.error is not None:
                self.get_logger().warning(f'bad route edges: {update.error}',
                                          throttle_duration_sec=5.0)
            if update.held is not None:  # the input set held for the route is answered now
                self._run(update.held)
        return on_part

    # ---- one policy step ------------------------------------------------------------------
    def _decode(self, cam: str, msg) -> np.ndarray:
        intr, D, model, _ = self.inputs.camera(cam)
        try:
            decode = codecs.compressed_image_from_msg if isinstance(msg, CompressedImage) \
                else codecs.image_from_msg
            img = decode(msg, expected_size=(intr.width, intr.height))
        except ValueError as exc:
            raise ValueError(f'camera {cam}: {exc}') from exc
        return codecs.undistort_image(img, intr, D, model)

    def _run(self, synced: SyncedSet) -> None:
        try:
            self._act(synced)
        except Exception as exc:  # noqa: BLE001 (one frame must never stop the node)
            if not self.context.ok():
                return  # shutting down (SIGINT mid-frame): publishing fails, nothing is wrong
            self._step_error(synced.stamp_ns, exc)

    def _act(self, synced: SyncedSet) -> None:
        """Inputs -> policy -> the three outputs; a frame that fails publishes nothing."""
        stamp, items = synced.stamp_ns, synced.items
        if self.inputs.hold(synced):  # answered once the route (and its edges) came
            return
        try:
            ego = codecs.ego_from_odometry(items['odom'], expected_frame=WORLD_FRAME)
            dets = items.get('dets')
            dets = codecs.detections_from_msg(dets) if dets is not None else None
            images = [self._decode(c, items[f'cam:{c}']) for c in self.cameras] \
                if self.cfg.use_images else None
            obs = self.inputs.observation(stamp, ego, dets, images)
        except ValueError as exc:
            self._skip('bad_inputs', DiagnosticStatus.WARN, f'bad inputs at {stamp}: {exc}')
            return
        out = self.policy.act(obs, cfg_scale=self.cfg_scale, ode_steps=self.ode_steps)
        try:  # every message built before any goes out: all of a frame or nothing
            answer = core.answer_of(out, stamp, self.cfg)
            msgs = [(self.pub_traj, codecs.trajectory_to_msg(answer.trajectories)),
                    (self.pub_plan, codecs.plan_to_path(answer.plan_xy, stamp,
                                                        dt_s=self.cfg.spec.dt_s)),
                    (self.pub_action, codecs.action_to_msg(answer.action))]
        except ValueError as exc:
            self._skip('nonfinite_outputs', DiagnosticStatus.ERROR,
                       str(exc) if isinstance(exc, core.NonFiniteOutputs) else
                       f'policy output at {stamp} is invalid: {exc}: nothing published')
            return
        for pub, msg in msgs:
            pub.publish(msg)
        self.health.answered(time.monotonic())

    def _skip(self, reason: str, level: bytes, message: str) -> None:
        """Count, log (throttled) and remember for /diagnostics a frame left unanswered."""
        text = self.health.skip(reason, level, message)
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
        sync, name = self.sync, self.get_fully_qualified_name()
        rep = self.health.report(time.monotonic(), sync.missing() + self.inputs.missing(),
                                 sync.last_arrival_ns, sync.dropped, sync.time_jumps)
        status = DiagnosticStatus(name=f'{name}: inputs', hardware_id=name, level=rep.level,
                                  message=rep.message,
                                  values=[KeyValue(key=k, value=v) for k, v in rep.values])
        self.pub_diag.publish(DiagnosticArray(header=codecs.header(time.time_ns(), ''),
                                              status=[status]))
        if rep.warn:
            self.get_logger().warning(rep.message, throttle_duration_sec=5.0)


def main(args: list[str] | None = None) -> None:
    run_node(PolicyNode, args, 'gsdrive_policy')


if __name__ == '__main__':
    main()
