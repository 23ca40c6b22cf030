"""The sim node's outbound side: its publishers and the messages of an episode.

An episode goes out as `RosEpisodeWriter` writes one offline, so a live recording and an
offline one read the same: the latched part of a reset (rig, camera mounts, route and its
edges), one observation per tick (clock, images + CameraInfo, detections + markers,
odometry, /tf, the depth points) and a step report after each step. `static_messages` and
`observation_messages` build `(topic, message)` pairs; `SimOutbox` publishes them and tells
the action gate what went out, so a lockstep node can send an unanswered observation again
as it was built, without rendering it again.
"""

from __future__ import annotations

import time

from nav_msgs.msg import Odometry, Path
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import MarkerArray

from gsdrive_interfaces.msg import AgentDetectionArray, StepInfo
from gsdrive_interfaces.msg import CameraRig as CameraRigMsg
from gsdrive_msgs_py.core import CameraRig, StepReport
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import Topics, publisher_qos
from gsdrive_sim.core.action_gate import ActionGate
from gsdrive_sim.core.session import SimSession

Messages = list[tuple[str, object]]  # (topic, message), in publishing order


class SimPublishers:
    """Every topic the sim node publishes, created at once with the contract's QoS.

    A recorder or a late subscriber discovers all topics together, step_info included,
    instead of losing each topic's first message to discovery.
    """

    def __init__(self, node: Node, topics: Topics, rig: CameraRig, lidar: bool) -> None:
        """`lidar`: whether the node publishes depth points (`lidar_stride` > 0)."""
        t = topics
        self.by_topic = {  # topic -> its publisher
            topic: node.create_publisher(msg_type, topic, publisher_qos(t, topic))
            for topic, msg_type in [
                (t.clock, Clock),
                (t.camera_rig, CameraRigMsg),
                (t.route, Path),
                (t.route_left_edge, Path),
                (t.route_right_edge, Path),
                (t.detections, AgentDetectionArray),
                (t.detection_markers, MarkerArray),
                (t.odometry, Odometry),
                (t.step_info, StepInfo),
                (t.tf, TFMessage),
                (t.tf_static, TFMessage),
                *([(t.lidar, PointCloud2)] if lidar else []),
                *[(t.image(cam.name), Image) for cam in rig.cameras],
                *[(t.camera_info(cam.name), CameraInfo) for cam in rig.cameras],
            ]
        }

    def publish(self, msgs: Messages) -> None:
        """Send each message on its topic, in order."""
        for topic, msg in msgs:
            self.by_topic[topic].publish(msg)


def static_messages(session: SimSession, rig: CameraRig, topics: Topics) -> Messages:
    """The episode's latched part, as `RosEpisodeWriter.write_static` writes it."""
    stamp = session.stamp_ns()
    msgs: Messages = [
        (topics.camera_rig, codecs.rig_to_msg(rig, stamp)),
        (topics.tf_static, TFMessage(transforms=codecs.rig_transforms(rig, stamp))),
    ]
    route = session.route()
    msgs.append((topics.route, codecs.route_to_path(route)))
    if route.has_edges:  # the sim's routes always have them
        left, right = codecs.route_edges_to_paths(route)
        msgs += [(topics.route_left_edge, left), (topics.route_right_edge, right)]
    return msgs


def observation_messages(
    session: SimSession, rig: CameraRig, topics: Topics, lidar_stride: int
) -> tuple[int, Messages]:
    """One tick, as `RosEpisodeWriter.write_observation` (+ `write_points`) writes it:
    returns its stamp [ns] and its messages (renders the cameras, and the depth points
    when `lidar_stride` > 0)."""
    s, t = session, topics
    stamp = s.stamp_ns()
    sensors = s.render_sensors(lidar_stride)
    msgs: Messages = [(t.clock, codecs.clock_msg(stamp))]
    for cam in rig.cameras:
        msgs.append(
            (t.image(cam.name), codecs.image_to_msg(sensors.images[cam.name], stamp, cam.frame_id))
        )
        msgs.append(
            (
                t.camera_info(cam.name),
                codecs.camera_info_to_msg(cam.intrinsics, stamp, cam.frame_id),
            )
        )
    dets, ego = s.detections(), s.ego_state()
    msgs += [
        (t.detections, codecs.detections_to_msg(dets)),
        (t.detection_markers, codecs.detections_to_markers(dets)),
        (t.odometry, codecs.ego_to_odometry(ego)),
        (t.tf, TFMessage(transforms=[codecs.ego_transform(ego)])),
    ]
    if sensors.points is not None:
        msgs.append((t.lidar, codecs.points_to_pointcloud2(sensors.points, stamp)))
    return stamp, msgs


class SimOutbox:
    """What the sim node sends: a reset's latched part, observations, step reports.

    Each observation sent is handed to the action gate with its stamp (what a lockstep
    action must answer, and what goes out again while none does).
    """

    def __init__(
        self,
        publishers: SimPublishers,
        session: SimSession,
        gate: ActionGate,
        rig: CameraRig,
        topics: Topics,
        lidar_stride: int,
    ) -> None:
        self.publishers, self.session, self.gate = publishers, session, gate
        self.rig, self.topics, self.lidar_stride = rig, topics, lidar_stride

    @classmethod
    def for_node(
        cls,
        node: Node,
        session: SimSession,
        gate: ActionGate,
        rig: CameraRig,
        topics: Topics,
        lidar_stride: int,
    ) -> SimOutbox:
        """The outbox of `node`, with its publishers (`lidar/points` when lidar_stride > 0)."""
        publishers = SimPublishers(node, topics, rig, lidar=lidar_stride > 0)
        return cls(publishers, session, gate, rig, topics, lidar_stride)

    def static(self) -> None:
        """The episode's latched part (after a reset)."""
        self.publishers.publish(static_messages(self.session, self.rig, self.topics))

    def observation(self) -> None:
        """Render and send the current observation; the gate learns its stamp."""
        stamp, msgs = observation_messages(self.session, self.rig, self.topics, self.lidar_stride)
        self.send(msgs)
        self.gate.observed(stamp, msgs)

    def send(self, msgs: Messages) -> None:
        """Send observation messages (new, or the gate's copy of unanswered ones)."""
        self.publishers.publish(msgs)
        self.gate.sent(time.monotonic())

    def step_report(self, report: StepReport) -> None:
        """The report of the step that led to the current state."""
        self.publishers.publish(
            [(self.topics.step_info, codecs.step_report_to_msg(report, self.session.stamp_ns()))]
        )
