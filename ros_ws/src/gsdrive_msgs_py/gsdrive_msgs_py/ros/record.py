"""`ros2 run gsdrive_msgs_py record`: record live topics into an episode MCAP.

Subscribes to the gsdrive topics (all topics under the node's namespace, plus /tf and
/tf_static, by default; or an explicit list), matching each publisher's offered QoS as
rosbag2 does, and writes the serialised CDR bytes as they arrive. SIGINT/SIGTERM finish
the file: everything received before the signal is in it and the MCAP is valid.

The episode metadata ('gsdrive_episode': source, scene, seed, sim config) is written when
recording starts, and again at the end with what the recording learned (camera rig,
anchor grid). Chunks are closed every `max_chunk_age_s` (or `chunk_size_bytes`), so a
recorder killed outright (SIGKILL, power loss) loses about the last second; `reindex`
makes such a file whole again (`ros2 run gsdrive_msgs_py reindex killed.mcap`).

    ros2 run gsdrive_msgs_py record --ros-args -p output:=episodes/run1.mcap \
        -p source:=sim -p seed:=7                      # the stack in /gsdrive
    ros2 run gsdrive_msgs_py record --ros-args -r __ns:=/sim1 -p output:=sim1.mcap

The recorder records the stack of its own namespace (`/gsdrive` by default, `-r __ns:=`
moves it), and writes that namespace into the episode metadata (`namespace`), where
`EpisodeReader` finds it.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions

from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg
from gsdrive_interfaces.msg import CameraRig as CameraRigMsg
from gsdrive_msgs_py.core.anchors import DEFAULT_ANCHOR_GRID
from gsdrive_msgs_py.core.convert import rig_from_msg
from gsdrive_msgs_py.core.mcap_io import EPISODE_METADATA_NAME, EpisodeInfo, McapEpisodeWriter
from gsdrive_msgs_py.core.names import DEFAULT_NAMESPACE, Topics
from gsdrive_msgs_py.ros.contract import refuse_namespace_parameter
from gsdrive_msgs_py.ros.qos import adapt_subscription_qos, offered_qos_yaml
from gsdrive_msgs_py.ros.spin import START_ERRORS
from gsdrive_msgs_py.ros.typesupport import import_message_type

RIG_TYPE = 'gsdrive_interfaces/msg/CameraRig'
ACTION_TYPE = 'gsdrive_interfaces/msg/AnchorAction'


class Recorder(Node):
    """Records topics to one MCAP file until shut down."""

    def __init__(self, namespace: str = DEFAULT_NAMESPACE, **node_kwargs: object) -> None:
        super().__init__('gsdrive_record', namespace=namespace, **node_kwargs)
        refuse_namespace_parameter(self)
        p = self.declare_parameter
        p(
            'output',
            '',
            ParameterDescriptor(
                description='Output .mcap path (default: episodes/episode_<UTC time>.mcap)'
            ),
        )
        p(
            'overwrite',
            False,
            ParameterDescriptor(
                description='Replace an existing output file (default: refuse, like rosbag2)'
            ),
        )
        p(
            'topics',
            [''],
            ParameterDescriptor(
                description="Exact topics to record; empty: every topic under the node's "
                'namespace plus /tf and /tf_static'
            ),
        )
        p(
            'discovery_period_s',
            0.25,
            ParameterDescriptor(description='How often to look for new topics [s]'),
        )
        p('source', 'live', ParameterDescriptor(description='Episode source for the metadata'))
        p('scene_id', '', ParameterDescriptor(description='Scene id for the metadata'))
        p('seed', -1, ParameterDescriptor(description='Scenario seed for the metadata'))
        p(
            'sim_config_json',
            '{}',
            ParameterDescriptor(
                description='Simulator configuration (JSON object) for the metadata'
            ),
        )
        p(
            'max_chunk_age_s',
            1.0,
            ParameterDescriptor(
                description='Close (write out) a chunk once it is this old [s]: what a recorder '
                'killed without finishing loses at most',
                floating_point_range=[
                    FloatingPointRange(from_value=0.01, to_value=3600.0, step=0.0)
                ],
            ),
        )
        p(
            'chunk_size_bytes',
            1024 * 1024,
            ParameterDescriptor(
                description='Close a chunk once it holds this many bytes (uncompressed)',
                integer_range=[IntegerRange(from_value=1024, to_value=1 << 30, step=1)],
            ),
        )
        g = self.get_parameter
        self.topics = Topics(self.get_namespace())
        self.explicit = [t for t in g('topics').value if t]
        output = Path(
            g('output').value
            or time.strftime('episodes/episode_%Y%m%d_%H%M%S.mcap', time.gmtime())
        )
        if output.exists() and not g('overwrite').value:
            raise FileExistsError(
                f'{output} exists ({output.stat().st_size} bytes); not '
                'overwriting it (-p overwrite:=true to replace it)'
            )
        try:
            sim_config = json.loads(g('sim_config_json').value or '{}')
        except json.JSONDecodeError as exc:
            raise ValueError(f'sim_config_json is not JSON: {exc}') from exc
        if not isinstance(sim_config, dict):
            raise ValueError(f'sim_config_json must be a JSON object, got {sim_config!r}')
        self.info = EpisodeInfo(
            source=g('source').value,
            scene_id=g('scene_id').value,
            seed=int(g('seed').value),
            sim_config=sim_config,
            namespace=self.topics.namespace,
        )
        max_age_s = float(g('max_chunk_age_s').value)
        self.writer = McapEpisodeWriter(
            output, chunk_size=int(g('chunk_size_bytes').value), max_chunk_age_s=max_age_s
        )
        self.writer.add_metadata(EPISODE_METADATA_NAME, self._metadata('start'))
        self._subs: dict[str, object] = {}
        self._skipped: set[str] = set()
        self._rig = None
        self._grid_hash = ''
        self.create_timer(g('discovery_period_s').value, self._discover)
        # Close a chunk on time even when messages stop coming (writes check it too).
        self.create_timer(min(0.25, max_age_s / 2), self.writer.flush_if_stale)
        self.get_logger().info(
            f'recording to {self.writer.path} (the stack in {self.topics.namespace or "/"})'
        )

    def _wanted(self, topic: str) -> bool:
        if self.explicit:
            return topic in self.explicit
        return self.topics.owns(topic) or topic in (self.topics.tf, self.topics.tf_static)

    def _discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self._subs or topic in self._skipped or not self._wanted(topic):
                continue
            typename = types[0]
            try:
                msg_type = import_message_type(typename)
                msgdef = self.writer.registry.msgdef(typename)
            except (ImportError, KeyError) as exc:
                self.get_logger().warning(f'not recording {topic}: {exc}')
                self._skipped.add(topic)
                continue
            offered = [i.qos_profile for i in self.get_publishers_info_by_topic(topic)]
            if not offered:
                continue
            self.writer.add_channel(topic, typename, offered_qos_yaml(offered), msgdef)
            self._subs[topic] = self.create_subscription(
                msg_type,
                topic,
                self._callback(topic, typename),
                adapt_subscription_qos(offered),
                raw=True,
            )
            self.get_logger().info(f'recording {topic} [{typename}]')

    def _callback(self, topic: str, typename: str):
        first = [True]

        def on_message(data: bytes) -> None:
            self.writer.write(topic, data, self.get_clock().now().nanoseconds)
            if first[0]:  # the subscription has matched a publisher and receives
                first[0] = False
                self.get_logger().info(f'first message on {topic}')
            if typename == RIG_TYPE:
                self._rig = rig_from_msg(deserialize_message(data, CameraRigMsg))
            elif typename == ACTION_TYPE and not self._grid_hash:
                self._grid_hash = deserialize_message(data, AnchorActionMsg).anchor_grid_hash

        return on_message

    def _metadata(self, stage: str) -> dict[str, str]:
        """The 'gsdrive_episode' record: the parameters, and at 'close' also the camera rig
        and anchor grid the recording saw.

        Args:
            stage: 'start' (written when recording starts) or 'close' (at the end).
        """
        if stage == 'start':
            meta = self.info.to_metadata()
        else:
            default = self._grid_hash in ('', DEFAULT_ANCHOR_GRID.hash)
            meta = replace(
                self.info, rig=self._rig, anchor_grid=DEFAULT_ANCHOR_GRID if default else None
            ).to_metadata()
            if not default:
                meta['anchor_grid_hash'] = self._grid_hash
        meta['stage'] = stage
        return meta

    def finish(self) -> None:
        """Write the episode metadata again (with the rig and grid) and close the file."""
        self.writer.add_metadata(EPISODE_METADATA_NAME, self._metadata('close'))
        self.writer.close()


def main(args: list[str] | None = None) -> None:
    # rclpy's own handlers raise KeyboardInterrupt wherever the signal lands, possibly in
    # the middle of an MCAP write (leaving chunk and index inconsistent). Here a signal only
    # sets a flag; the loop below sees it between callbacks and then finishes the file.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        node = Recorder()
    except START_ERRORS as exc:
        rclpy.logging.get_logger('gsdrive_record').error(str(exc))
        rclpy.try_shutdown()
        raise SystemExit(2) from exc
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.05)
    finally:
        node.finish()
        node.get_logger().info(
            f'finished {node.writer.path}: {node.writer.message_count} messages'
        )
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
