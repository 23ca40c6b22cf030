"""`ros2 run gsdrive_msgs_py replay`: publish an episode MCAP on its original topics.

Messages go out with the log's timing (scaled by `rate`), from `start_offset_s` into the
episode, optionally looping, each topic with the QoS it was offered with when recorded
(latched topics stay latched). `/clock` is published from the log times unless
`publish_clock` is false; recorded clock topics are not re-published (the generated clock
replaces them). This is how a recorded real drive stands in for the sim node.

Namespaces: the replay node, like every stack node, starts in `/gsdrive` and moves with
`--ros-args -r __ns:=/sim1`. It publishes the recorded stack's topics (those under the
namespace the episode was recorded in: its metadata says, or the one namespace its topics
are in) under its own namespace, as a sim node there would: a drive recorded under
`/gsdrive_demo` replays on `/gsdrive/...` by default and on `/sim1/...` with
`-r __ns:=/sim1`. Topics outside the recorded namespace (`/tf`, `/tf_static`) keep their
names; `remap` entries (recorded names) win over the move.

Which recorded topics go out (`TopicFilter`; names as recorded, before `remap`):
- `topics`: only these exact names (empty: every topic of the file); a name the file does
  not have is a start-up error.
- `exclude`: regular expressions, each matched against the whole name (`re.fullmatch`); a
  plain topic name has no regex metacharacters, so it excludes just that topic. Exclusion
  wins over `topics`.
- The recorded policy outputs (`<namespace>/policy/...`: action, trajectories, plan) are
  not replayed by default, since a live policy node publishes them beside the replay;
  naming one in `topics`, or `include_policy_outputs:=true`, replays them.

    ros2 run gsdrive_msgs_py replay --ros-args -p input:=episodes/run1.mcap -p rate:=0.5 \
        -p remap:="['/gsdrive/camera/front/image_raw:=/car/front/image']" \
        -p exclude:="['/gsdrive/perception/.*']"
    ros2 run gsdrive_msgs_py replay --ros-args -r __ns:=/sim1 -p input:=episodes/run1.mcap
"""

from __future__ import annotations

import re
import time
from collections.abc import Collection, Sequence
from pathlib import Path

import rclpy
from mcap.exceptions import McapError
from mcap.reader import make_reader
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile

from gsdrive_msgs_py.core.episode import (
    ChannelInfo,
    EpisodeReadError,
    iter_messages,
    read_episode_info,
    recorded_namespaces,
)
from gsdrive_msgs_py.core.names import DEFAULT_NAMESPACE, Topics
from gsdrive_msgs_py.ros.codecs import clock_msg
from gsdrive_msgs_py.ros.contract import CLOCK_QOS, RELIABLE_QOS, refuse_namespace_parameter
from gsdrive_msgs_py.ros.qos import qos_from_yaml
from gsdrive_msgs_py.ros.spin import START_ERRORS
from gsdrive_msgs_py.ros.typesupport import import_message_type

CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
POLICY_OUTPUT = 'a policy output'  # TopicFilter.skip_reason of the recorded policy outputs


def parse_remaps(entries: list[str]) -> dict[str, str]:
    """['/a:=/b', ...] -> {'/a': '/b'}; a malformed entry is a ValueError."""
    out = {}
    for e in entries:
        if not e:
            continue
        src, sep, dst = e.partition(':=')
        if not sep or not src.startswith('/') or not dst.startswith('/'):
            raise ValueError(f'remap {e!r} must look like /from/topic:=/to/topic')
        out[src] = dst
    return out


class TopicFilter:
    """Which recorded topics a replay publishes (the rule is in the module docstring).

    Args:
        include: Exact topic names to replay; empty: all. Empty strings are ignored.
        exclude: Regular expressions matched against the whole topic name; empty strings
            are ignored. A pattern that does not compile is a ValueError.
        policy_prefix: Topics under this prefix (e.g. '/gsdrive/policy/') are the recorded
            policy outputs, dropped unless named in `include`; None replays them.
    """

    def __init__(
        self,
        include: Sequence[str] = (),
        exclude: Sequence[str] = (),
        policy_prefix: str | None = None,
    ) -> None:
        self.include = tuple(t for t in include if t)
        bad = [t for t in self.include if not t.startswith('/')]
        if bad:
            raise ValueError(f'topics {bad} must be absolute topic names (start with /)')
        self.exclude: list[re.Pattern] = []
        for pattern in (e for e in exclude if e):
            try:
                self.exclude.append(re.compile(pattern))
            except re.error as exc:
                raise ValueError(
                    f'exclude pattern {pattern!r} is not a valid regular expression: {exc}'
                ) from exc
        self.policy_prefix = policy_prefix

    def skip_reason(self, topic: str) -> str | None:
        """None when `topic` is replayed, else why not."""
        if self.include and topic not in self.include:
            return 'not in topics'
        for pattern in self.exclude:
            if pattern.fullmatch(topic):
                return f'excluded by {pattern.pattern!r}'
        if (
            self.policy_prefix is not None
            and topic.startswith(self.policy_prefix)
            and topic not in self.include
        ):
            return POLICY_OUTPUT
        return None

    def check_available(self, available: Collection[str]) -> None:
        """Raise ValueError naming every `include` topic the file does not have."""
        unknown = [t for t in self.include if t not in available]
        if unknown:
            raise ValueError(
                f'topics {unknown} are not in the episode file; it has {sorted(available)}'
            )


class Replayer(Node):
    """Publishes one episode file; `play()` returns when it is done (or shut down)."""

    def __init__(self, namespace: str = DEFAULT_NAMESPACE, **node_kwargs: object) -> None:
        super().__init__('gsdrive_replay', namespace=namespace, **node_kwargs)
        refuse_namespace_parameter(self)
        p = self.declare_parameter
        p('input', '', ParameterDescriptor(description='Episode .mcap to publish'))
        p('rate', 1.0, ParameterDescriptor(description='Playback speed factor (> 0)'))
        p('loop', False, ParameterDescriptor(description='Start over at the end'))
        p(
            'start_offset_s',
            0.0,
            ParameterDescriptor(description='Skip this much of the episode [s of log time]'),
        )
        p('remap', [''], ParameterDescriptor(description="Topic remaps '/from:=/to'"))
        p(
            'publish_clock',
            True,
            ParameterDescriptor(description='Publish rosgraph_msgs/Clock from the log times'),
        )
        p(
            'clock_topic',
            '',
            ParameterDescriptor(
                description="Clock topic (default: 'clock' in the node's namespace; remap "
                '/clock to it)'
            ),
        )
        p(
            'delay_s',
            1.0,
            ParameterDescriptor(
                description='Wait before the first message so subscribers discover us [s]'
            ),
        )
        p(
            'wait_for_topics',
            [''],
            ParameterDescriptor(
                description='Before playing, wait (up to wait_timeout_s) until each of these '
                'output topics has a subscriber'
            ),
        )
        p(
            'wait_timeout_s',
            15.0,
            ParameterDescriptor(description='Longest wait for wait_for_topics [s]'),
        )
        p(
            'topics',
            [''],
            ParameterDescriptor(
                description='Replay only these recorded topics (exact names; empty: all)'
            ),
        )
        p(
            'exclude',
            [''],
            ParameterDescriptor(
                description='Do not replay topics whose whole name matches one of these regular '
                'expressions (a plain name excludes just that topic)'
            ),
        )
        p(
            'include_policy_outputs',
            False,
            ParameterDescriptor(
                description="Also replay the recorded '<namespace>/policy/...' topics (off: a "
                'live policy node publishes them)'
            ),
        )
        g = self.get_parameter
        self.path = Path(g('input').value)
        self.rate = float(g('rate').value)
        if not self.rate > 0:
            raise ValueError(f'rate must be > 0, got {self.rate}')
        self.loop = bool(g('loop').value)
        self.offset_ns = int(float(g('start_offset_s').value) * 1e9)
        self.remaps = parse_remaps(list(g('remap').value))
        self.delay_s = float(g('delay_s').value)
        self.wait_for = [t for t in g('wait_for_topics').value if t]
        self.wait_timeout_s = float(g('wait_timeout_s').value)
        if not self.path.is_file():
            raise FileNotFoundError(f'no episode file {self.path}')
        channels = self._channels()
        self.recorded = Topics(self._recorded_namespace(channels))
        self.moved_to = Topics(self.get_namespace())
        policy_prefix = f'{self.recorded.namespace}/policy/'
        self.filter = TopicFilter(
            list(g('topics').value),
            list(g('exclude').value),
            None if g('include_policy_outputs').value else policy_prefix,
        )
        self._clock_pub = None
        if g('publish_clock').value:
            clock_topic = g('clock_topic').value or Topics.relative_names().clock
            self._clock_pub = self.create_publisher(
                import_message_type(CLOCK_TYPE), clock_topic, CLOCK_QOS
            )
        self._pubs: dict[str, object] = {}
        self._skipped: set[str] = set()
        self.published = 0
        if self.recorded != self.moved_to:
            self.get_logger().info(
                f'recorded under {self.recorded.namespace or "/"}: '
                f'replaying under {self.moved_to.namespace or "/"}'
            )
        self.filter.check_available(channels)
        for channel in channels.values():
            self._publisher(channel)
        reasons = {t: self.filter.skip_reason(t) for t in channels}
        policy = sorted(t for t, r in reasons.items() if r == POLICY_OUTPUT)
        if policy:
            self.get_logger().info(
                f'not replaying the recorded policy outputs {policy} (a live policy node '
                'publishes them); -p include_policy_outputs:=true replays them'
            )
        others = sorted(t for t, r in reasons.items() if r not in (None, POLICY_OUTPUT))
        if others:
            self.get_logger().info(f'not replaying {others} (topics / exclude)')
        if all(r is not None for r in reasons.values()):
            self.get_logger().warning('topics / exclude leave nothing to replay')

    def _recorded_namespace(self, channels: dict[str, ChannelInfo]) -> str:
        """The namespace the episode was recorded in: its metadata's, else the one its
        topics are in (several, or none: the node's own, so nothing moves)."""
        try:
            info = read_episode_info(self.path)
        except EpisodeReadError:
            info = None
        if info is not None and info.namespace is not None:
            return info.namespace
        found = recorded_namespaces(channels)
        if len(found) == 1:
            return found.pop()
        if found:
            self.get_logger().warning(
                f'{self.path} holds topics under {sorted(found)} and '
                'names none in its metadata: replaying them as recorded'
            )
        return self.get_namespace().rstrip('/')

    def out_topic(self, topic: str) -> str:
        """Where a recorded topic goes out: `remap`, else moved from the recorded namespace
        to the node's."""
        if topic in self.remaps:
            return self.remaps[topic]
        if topic in (self.recorded.tf, self.recorded.tf_static):
            return topic  # global, whatever the namespaces
        if self.recorded.owns(topic):
            return self.moved_to.namespace + topic[len(self.recorded.namespace) :]
        return topic

    def _channels(self) -> dict[str, ChannelInfo]:
        """Every channel of the file: from its summary, or by streaming a damaged file."""
        channels: dict[str, ChannelInfo] = {}
        try:
            with open(self.path, 'rb') as f:
                summary = make_reader(f).get_summary()
        except (McapError, EOFError, ValueError):
            summary = None
        if summary is not None:
            for ch in summary.channels.values():
                schema = summary.schemas[ch.schema_id]
                channels[ch.topic] = ChannelInfo(
                    ch.topic, schema.name, schema.data.decode(), dict(ch.metadata)
                )
            return channels
        for _ in iter_messages(self.path, decode=False, on_error='stop', channels_out=channels):
            pass
        return channels

    def _wait_for_subscribers(self) -> None:
        deadline = time.monotonic() + self.wait_timeout_s
        pending = list(self.wait_for)
        while pending and rclpy.ok() and time.monotonic() < deadline:
            pending = [t for t in pending if self.count_subscribers(t) == 0]
            time.sleep(0.02)
        if pending:
            self.get_logger().warning(
                f'no subscriber on {pending} after {self.wait_timeout_s} s; playing anyway'
            )

    def _publisher(self, channel: ChannelInfo):
        topic = channel.topic
        if topic in self._pubs or topic in self._skipped:
            return self._pubs.get(topic)
        if self.filter.skip_reason(topic) is not None:
            self._skipped.add(topic)
            return None
        if channel.typename == CLOCK_TYPE and self._clock_pub is not None:
            self._skipped.add(topic)
            return None
        try:
            msg_type = import_message_type(channel.typename)
        except ImportError as exc:
            self.get_logger().warning(f'not replaying {topic}: {exc}')
            self._skipped.add(topic)
            return None
        offered = qos_from_yaml(channel.metadata.get('offered_qos_profiles', ''))
        qos: QoSProfile = offered[0] if offered else RELIABLE_QOS
        self._pubs[topic] = self.create_publisher(msg_type, self.out_topic(topic), qos)
        return self._pubs[topic]

    def play(self) -> None:
        """Publish the episode (again and again with loop) until done or shut down."""
        self._wait_for_subscribers()
        time.sleep(self.delay_s)
        self.get_logger().info(f'playing {self.path}')
        while rclpy.ok():
            self._play_once()
            if not self.loop:
                break

    def _play_once(self) -> None:
        channels: dict[str, ChannelInfo] = {}
        first_ns = None
        wall0 = time.monotonic()
        try:
            for raw in iter_messages(self.path, decode=False, channels_out=channels):
                if first_ns is None:
                    first_ns = raw.log_time_ns + self.offset_ns
                if raw.log_time_ns < first_ns:
                    continue
                pub = self._publisher(channels[raw.topic])
                if pub is None:
                    continue
                due = wall0 + (raw.log_time_ns - first_ns) / 1e9 / self.rate
                while rclpy.ok():
                    wait = due - time.monotonic()
                    if wait <= 0:
                        break
                    time.sleep(min(wait, 0.05))
                if not rclpy.ok():
                    return
                if self._clock_pub is not None:
                    self._clock_pub.publish(clock_msg(raw.log_time_ns))
                pub.publish(raw.msg)
                self.published += 1
        except EpisodeReadError as exc:
            self.get_logger().error(f'{exc}; replayed the readable part')
        self.flush()

    def flush(self, timeout_s: float = 2.0) -> None:
        """Wait until reliable subscribers acknowledged what was published: exiting right
        after the last publish would drop the samples DDS had not delivered yet."""
        for pub in list(self._pubs.values()) + [self._clock_pub]:
            if pub is not None and not pub.wait_for_all_acked(Duration(seconds=timeout_s)):
                self.get_logger().warning(
                    f'{pub.topic_name}: not every subscriber acknowledged within {timeout_s} s'
                )


def main(args: list[str] | None = None) -> None:
    rclpy.init(args=args)
    node = None
    try:
        node = Replayer()
        node.play()
        node.get_logger().info(f'replayed {node.published} messages from {node.path}')
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except START_ERRORS as exc:
        rclpy.logging.get_logger('gsdrive_replay').error(str(exc))
        raise SystemExit(2) from exc
    except Exception:
        if rclpy.ok():
            raise
        # Ctrl-C (SIGINT / SIGTERM) shut the context down between a check and a publish,
        # whose RCLError then says the context is invalid: that is the stop, not a failure.
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
