"""`ros2 run gsdrive_policy policy_node`: the GSDrive policy as a ROS 2 node.

Subscribes to the cameras (rgb8/bgr8 `Image`, or jpeg/png `CompressedImage` with
`image_transport:=compressed`; each resized to the policy's input) and their CameraInfo,
the camera rig (or a calibration YAML), detections, odometry and the route (with its road
edges, for a road-edge policy); synchronises them by stamp; publishes the multi-mode
trajectories, the chosen plan (nav_msgs/Path) and the anchor action, stamped with the input
stamp. A frame that cannot be answered publishes nothing, is counted on /diagnostics and
logged (`gsdrive_policy.ros.frames.SkipLog`), and never stops the node. What to act on, and
when missing inputs matter, `gsdrive_policy.core.inputs` decides (its docstring says why).

    ros2 run gsdrive_policy policy_node                       # the shipped default policy
    ros2 run gsdrive_policy policy_node --ros-args -p checkpoint:=runs/il/small.pt
    ros2 run gsdrive_policy policy_node --ros-args -r __ns:=/sim1   # beside the sim in /sim1
"""

from __future__ import annotations

import time

import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry, Path
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from gsdrive_interfaces.msg import AgentDetectionArray, StepInfo
from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg
from gsdrive_interfaces.msg import CameraRig as CameraRigMsg
from gsdrive_interfaces.msg import MultiModeTrajectory as MultiModeTrajectoryMsg
from gsdrive_msgs_py.core import CameraRig, Topics
from gsdrive_msgs_py.core.sync import StampSynchronizer, SyncedSet
from gsdrive_msgs_py.ros import codecs, contract
from gsdrive_msgs_py.ros.qos import CAMERA_SUB_QOS, LATCHED_QOS, RELIABLE_QOS
from gsdrive_msgs_py.ros.spin import run_node
from gsdrive_policy.core import inputs as core
from gsdrive_policy.core.checkpoint import load_checkpoint
from gsdrive_policy.core.node_config import PolicyNodeConfig
from gsdrive_policy.ros import frames
from gsdrive_policy.ros.share import DEFAULT_CHECKPOINT, default_checkpoint


class PolicyNode(Node):
    """A shell around `GSDrivePolicy.act`: subscriptions, synchronisation, publishing."""

    route = property(lambda self: self.inputs.route)  # the route in force (with its edges)
    skipped = property(lambda self: self.health.skipped)  # frames not answered, by reason

    def __init__(self, namespace: str = contract.DEFAULT_NAMESPACE, **node_kwargs: object) -> None:
        """`namespace`: the default one (`-r __ns:=` overrides it); `node_kwargs`: rclpy's."""
        super().__init__('gsdrive_policy', namespace=namespace, **node_kwargs)
        contract.refuse_namespace_parameter(self)
        fmt = {'default_checkpoint': DEFAULT_CHECKPOINT}
        specs = [(n, d, text.format(**fmt)) for n, d, text in PolicyNodeConfig.parameters()]
        conf = self.config = PolicyNodeConfig(**contract.declare_startup_parameters(self, specs))
        t = self.topics = Topics.relative_names()
        self.cameras, self.device = list(conf.cameras), torch.device(conf.device)
        ckpt = load_checkpoint(ckpt_path := conf.checkpoint or default_checkpoint(), self.device)
        self.policy, self.cfg, self.act_options = ckpt.policy, ckpt.config, conf.act_options()
        self.inputs = core.PolicyInputs(
            self.cameras,
            self.cfg,
            conf.require_route,
            ckpt.rig,
            self.device,
            lambda: self.get_logger().warning(core.RIG_MISMATCH),
        )
        slow = self.slow_inputs = frames.SlowInputs(self, self.inputs, self._run)
        if conf.calibration_yaml:
            calib = CameraRig.load_yaml(conf.calibration_yaml)
            self.inputs.extrinsics = {c.name: c.T_ego_camera for c in calib.cameras}
        else:
            self.create_subscription(CameraRigMsg, t.camera_rig, slow.rig, LATCHED_QOS)
        self.sync = StampSynchronizer(conf.sync_streams(), tolerance_ns=conf.sync_tolerance_ns)
        # The route's subscriptions first: when a new episode's route and first observation
        # are ready in one wait, the executor takes them in this order.
        sub = self.create_subscription
        sub(Path, t.route, slow.route_part('route'), LATCHED_QOS)
        if self.inputs.needs_edges:
            sub(Path, t.route_left_edge, slow.route_part('left'), LATCHED_QOS)
            sub(Path, t.route_right_edge, slow.route_part('right'), LATCHED_QOS)
        for cam, img_topic, info_topic in zip(
            self.cameras, conf.image_topic_names(), conf.info_topic_names(), strict=True
        ):
            sub(
                CompressedImage if conf.compressed else Image,
                img_topic,
                self._pusher(f'cam:{cam}'),
                CAMERA_SUB_QOS,
            )
            sub(CameraInfo, info_topic, slow.camera_info(cam), CAMERA_SUB_QOS)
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
        self.skips = frames.SkipLog(self, self.health)
        self.create_timer(1.0, self._report)
        self.get_logger().info(
            f'policy {self.cfg.name!r} from {ckpt_path} '
            f'({self.policy.num_parameters()} parameters) ready'
        )

    # ---- inputs ---------------------------------------------------------------------------
    def _pusher(self, stream: str):
        def push(msg) -> None:
            stamp = codecs.stamp_to_ns(msg.header.stamp)
            self.health.input_came(stamp, time.monotonic())
            jumps = self.sync.time_jumps
            self.sync.push(stream, stamp, msg, time.monotonic_ns())
            if self.sync.time_jumps != jumps:
                self.get_logger().info(
                    f'input time jumped back to {stamp / 1e9:.3f} s (a reset '
                    'or a replay loop): synchronizer buffers cleared'
                )
            if (synced := self.sync.pop()) is not None:
                self._run(synced)

        return push

    def _on_step_info(self, msg: StepInfo) -> None:
        """The sim's step report: after one that ends an episode, inputs may stop."""
        if any(getattr(msg, flag) for flag in core.EPISODE_END_FLAGS):
            self.health.episode_ended(codecs.stamp_to_ns(msg.stamp))

    # ---- one policy step ------------------------------------------------------------------
    def _run(self, synced: SyncedSet) -> None:
        try:
            self._act(synced)
        except Exception as exc:  # noqa: BLE001 (one frame must never stop the node)
            if not self.context.ok():
                return  # shutting down (SIGINT mid-frame): publishing fails, nothing is wrong
            self.skips.step_error(synced.stamp_ns, exc)

    def _act(self, synced: SyncedSet) -> None:
        """Inputs -> policy -> the three outputs; a frame that fails publishes nothing."""
        stamp = synced.stamp_ns
        if self.inputs.hold(synced):  # answered once the route (and its edges) came
            return
        try:
            obs = self.inputs.observation(
                stamp,
                *frames.decode_input_set(
                    synced.items, self.cameras, self.inputs, self.cfg.use_images
                ),
            )
        except ValueError as exc:
            self._skip('bad_inputs', DiagnosticStatus.WARN, f'bad inputs at {stamp}: {exc}')
            return
        out = self.policy.act(obs, **self.act_options)
        try:
            msgs = frames.answer_messages(out, stamp, self.cfg)
        except ValueError as exc:
            self._skip('nonfinite_outputs', DiagnosticStatus.ERROR, str(exc))
            return
        for pub, msg in zip((self.pub_traj, self.pub_plan, self.pub_action), msgs, strict=True):
            pub.publish(msg)
        self.health.answered(time.monotonic())

    _skip = property(lambda self: self.skips.skip)  # count and log a frame not answered

    # ---- health ---------------------------------------------------------------------------
    def _report(self) -> None:
        sync, name = self.sync, self.get_fully_qualified_name()
        rep = self.health.report(
            time.monotonic(),
            sync.missing() + self.inputs.missing(),
            sync.last_arrival_ns,
            sync.dropped,
            sync.time_jumps,
        )
        self.pub_diag.publish(frames.diagnostics_message(rep, name))
        if rep.warn:
            self.get_logger().warning(rep.message, throttle_duration_sec=5.0)


def main(args: list[str] | None = None) -> None:
    run_node(PolicyNode, args, 'gsdrive_policy')


if __name__ == '__main__':
    main()
