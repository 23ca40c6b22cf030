"""Write episode MCAPs from rclpy messages, in-process (no node, no DDS).

The simulator's scenario recorder and tests use this; the `record` executable writes the
same format from live topics. Both go through `McapEpisodeWriter`.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.qos import QoSProfile
from rclpy.serialization import serialize_message

from gsdrive_msgs_py.core.mcap_io import EPISODE_METADATA_NAME, EpisodeInfo, McapEpisodeWriter
from gsdrive_msgs_py.core.names import EGO_FRAME, Topics
from gsdrive_msgs_py.core.rig import CameraRig
from gsdrive_msgs_py.core.types import Detections, EgoState, Route
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import LATCHED_QOS, RELIABLE_QOS, publisher_qos
from gsdrive_msgs_py.ros.qos import offered_qos_yaml
from gsdrive_msgs_py.ros.typesupport import typename_of


class RosEpisodeWriter:
    """An episode MCAP fed with rclpy messages and core types.

    Args:
        path: Output .mcap path.
        info: Episode description written as the 'gsdrive_episode' metadata record.
        topics: Names to write under.
        chunk_size: Bytes per zstd chunk (a crash loses at most the open chunk).
    """

    def __init__(
        self,
        path: str | Path,
        info: EpisodeInfo,
        topics: Topics | None = None,
        chunk_size: int = 1024 * 1024,
    ) -> None:
        self.topics = topics or Topics()
        # The namespace goes into the metadata, where readers find the topics.
        self.info = (
            info if info.namespace is not None else replace(info, namespace=self.topics.namespace)
        )
        self._mcap = McapEpisodeWriter(path, chunk_size=chunk_size)
        # The metadata goes in first too (readers take the last record): a writer that
        # dies before close still leaves a file that says what it holds.
        self._mcap.add_metadata(EPISODE_METADATA_NAME, self.info.to_metadata())
        self._closed = False

    @property
    def path(self) -> Path:
        return self._mcap.path

    def write_msg(
        self, topic: str, msg: Any, log_time_ns: int, qos: QoSProfile | None = None
    ) -> None:
        """Serialise and append one rclpy message (its channel is made on first use)."""
        if not self._mcap.has_channel(topic):
            qos = qos or publisher_qos(self.topics, topic)
            self._mcap.add_channel(topic, typename_of(type(msg)), offered_qos_yaml([qos]))
        self._mcap.write(topic, serialize_message(msg), log_time_ns)

    def write_static(self, rig: CameraRig, route: Route | None, stamp_ns: int) -> None:
        """The latched part of an episode: camera rig, /tf_static, route and, when the route
        has them, its road edges (`route/left_edge`, `route/right_edge`)."""
        self.write_msg(self.topics.camera_rig, codecs.rig_to_msg(rig, stamp_ns), stamp_ns)
        self._mcap.write_tf(
            self.topics.tf_static,
            [(stamp_ns, EGO_FRAME, c.frame_id, c.T_ego_camera) for c in rig.cameras],
            stamp_ns,
            offered_qos_yaml([LATCHED_QOS]),
        )
        if route is not None:
            self.write_msg(self.topics.route, codecs.route_to_path(route), stamp_ns)
            if route.has_edges:
                left, right = codecs.route_edges_to_paths(route)
                self.write_msg(self.topics.route_left_edge, left, stamp_ns)
                self.write_msg(self.topics.route_right_edge, right, stamp_ns)

    def write_observation(
        self,
        stamp_ns: int,
        rig: CameraRig,
        images: dict[str, np.ndarray],
        ego: EgoState,
        detections: Detections | None,
    ) -> None:
        """One tick: six images + CameraInfo, detections (+ markers), odometry, /tf, /clock."""
        for cam in rig.cameras:
            if cam.name not in images:
                raise ValueError(f'no image for camera {cam.name!r}')
            self.write_msg(
                self.topics.image(cam.name),
                codecs.image_to_msg(images[cam.name], stamp_ns, cam.frame_id),
                stamp_ns,
            )
            self.write_msg(
                self.topics.camera_info(cam.name),
                codecs.camera_info_to_msg(cam.intrinsics, stamp_ns, cam.frame_id),
                stamp_ns,
            )
        if detections is not None:
            self.write_msg(self.topics.detections, codecs.detections_to_msg(detections), stamp_ns)
            self.write_msg(
                self.topics.detection_markers, codecs.detections_to_markers(detections), stamp_ns
            )
        self.write_msg(self.topics.odometry, codecs.ego_to_odometry(ego), stamp_ns)
        self._mcap.write_tf(
            self.topics.tf,
            [(stamp_ns, ego.frame_id, EGO_FRAME, ego.T_world_ego)],
            stamp_ns,
            offered_qos_yaml([RELIABLE_QOS]),
        )
        self.write_msg(self.topics.clock, codecs.clock_msg(stamp_ns), stamp_ns)

    def write_points(
        self,
        stamp_ns: int,
        points: np.ndarray,  # [P, 3]
        frame_id: str = EGO_FRAME,
    ) -> None:
        """One LiDAR (or depth) sweep: [P, 3] points in `frame_id` (the ego frame)."""
        self.write_msg(
            self.topics.lidar, codecs.points_to_pointcloud2(points, stamp_ns, frame_id), stamp_ns
        )

    def close(self) -> None:
        """Write the episode metadata and finish the file (valid MCAP afterwards)."""
        if self._closed:
            return
        self._closed = True
        self._mcap.add_metadata(EPISODE_METADATA_NAME, self.info.to_metadata())
        self._mcap.close()

    def __enter__(self) -> RosEpisodeWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
