"""Read episode MCAPs as time-aligned frames, without rclpy.

Any ROS 2 MCAP with the contract's topics reads the same way, whatever wrote it (the sim,
the `record` executable on a real car, an importer): the file's own schemas define the
types, so no message package needs to be installed.

    reader = EpisodeReader('episode.mcap')
    for frame in reader:
        frame.images['front']     # [H, W, 3] uint8 RGB
        frame.ego.speed_mps, frame.detections.center_m, frame.rig.T_ego_camera
        frame.points                # [P, 3] LiDAR / depth points in the ego frame, or None

A truncated or corrupt file raises `EpisodeReadError` naming the file and how far it was
readable, after every frame before the damage has been yielded (the readable part stays
usable); `EpisodeReader(..., on_error='stop')` logs the same and just ends.

A file may hold several episodes (a live recording across `sim/reset`: the sim time starts
again, so the header stamps jump back on every topic). The reader splits it where the
stamps restart: `Frame.episode_index` counts the episodes, and each frame is matched
(odometry, detections, action, rig, route) only with messages of its own episode. A topic
the recorder subscribed to late, whose first message is logged just before the other
topics restart, is placed in the episode its stamps belong to (`EpisodeSplitter`).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from mcap.records import Channel, Footer, Message, Metadata, Schema
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import TypesysError

from gsdrive_msgs_py.core import convert
from gsdrive_msgs_py.core.mcap_io import EPISODE_METADATA_NAME, MSGDEF_SEPARATOR, EpisodeInfo
from gsdrive_msgs_py.core.mcap_scan import MCAP_READ_ERRORS, CountingFile, scan_records
from gsdrive_msgs_py.core.names import EGO_FRAME, Topics
from gsdrive_msgs_py.core.rig import CAMERA_NAMES, CameraIntrinsics, CameraRig
from gsdrive_msgs_py.core.types import AnchorAction, Detections, EgoState, Route

log = logging.getLogger(__name__)


class EpisodeReadError(ValueError):
    """An episode file is truncated or corrupt.

    Attributes:
        path: The file.
        messages_read: Messages decoded before the damage.
        readable_until_ns: Log time of the last good message (-1: none).
        byte_offset: Bytes consumed when the damage was found.
        file_size: Size of the file [bytes].
    """

    def __init__(
        self,
        path: Path,
        cause: BaseException,
        messages_read: int,
        readable_until_ns: int,
        byte_offset: int,
        file_size: int,
    ) -> None:
        self.path, self.messages_read = path, messages_read
        self.readable_until_ns, self.byte_offset, self.file_size = (
            readable_until_ns,
            byte_offset,
            file_size,
        )
        until = (
            f'log time {readable_until_ns / 1e9:.3f} s' if readable_until_ns >= 0 else 'no message'
        )
        super().__init__(
            f'{path}: truncated or corrupt MCAP ({type(cause).__name__}: {cause}); readable '
            f'up to {until}: {messages_read} messages, byte {byte_offset} of {file_size}'
        )


@dataclass(frozen=True)
class RawMessage:
    """One decoded message of an episode."""

    topic: str
    typename: str
    log_time_ns: int
    msg: Any


@dataclass(frozen=True)
class Frame:
    """One time-aligned observation of an episode.

    Attributes:
        stamp_ns: Stamp of the frame (the images' stamp).
        images: Rig camera name -> [H, W, 3] uint8 RGB.
        intrinsics: Rig camera name -> intrinsics from its CameraInfo.
        rig: The camera rig (extrinsics) in force, when the episode has one.
        detections: Agents at the frame stamp (empty when the episode has none).
        ego: Ego state at the frame stamp, when the episode has odometry.
        route: The route in force, when any, with its road edges (`Route.left_edge_xy`,
            `right_edge_xy`) when the episode recorded them (`route/left_edge` and
            `route/right_edge` of the route's stamp and length; else None).
        action: The action answering this frame, when the episode recorded one.
        episode_index: Which episode of the file the frame belongs to (0 for the first;
            a new one starts where the header stamps restart; episodes without a frame,
            such as the latched rig and route of one reset before its first observation,
            take no number).
        points: [P, 3] float32 LiDAR (or depth) points in the ego frame at the frame stamp,
            when the episode has a point cloud topic (clouds in another frame are skipped).
    """

    stamp_ns: int
    images: dict[str, np.ndarray]
    intrinsics: dict[str, CameraIntrinsics]
    rig: CameraRig | None
    detections: Detections
    ego: EgoState | None
    route: Route | None
    action: AnchorAction | None = None
    episode_index: int = 0
    points: np.ndarray | None = None


def split_msgdef(typename: str, text: str) -> list[tuple[str, str]]:
    """A ros2msg definition with dependencies -> [(typename, own text), ...]."""
    out, name, lines = [], typename, []
    for line in text.splitlines():
        if line.strip() == MSGDEF_SEPARATOR or (
            set(line.strip()) == {'='} and len(line.strip()) >= 10
        ):
            out.append((name, '\n'.join(lines)))
            name, lines = '', []
        elif not name and line.startswith('MSG: '):
            name = line[5:].strip()
        else:
            lines.append(line)
    out.append((name, '\n'.join(lines)))
    return [(_full_name(n), t) for n, t in out if n]


def _full_name(name: str) -> str:
    parts = name.split('/')
    return f'{parts[0]}/msg/{parts[1]}' if len(parts) == 2 else name


class _Decoder:
    """Decodes CDR with the types defined by the file's own schemas."""

    def __init__(self) -> None:
        self.store = get_typestore(Stores.EMPTY)

    def add_schema(self, schema: Schema) -> None:
        if schema.encoding != 'ros2msg':
            raise ValueError(
                f'schema {schema.name!r} has encoding {schema.encoding!r}; '
                'only ros2msg is supported'
            )
        types: dict = {}
        for name, text in split_msgdef(schema.name, schema.data.decode()):
            if name not in self.store.fielddefs and name not in types:
                types.update(get_types_from_msg(text, name))
        try:
            self.store.register(types)
        except TypesysError as exc:
            raise ValueError(
                f'schema {schema.name!r} conflicts with an earlier one: {exc}'
            ) from exc

    def decode(self, data: bytes, typename: str) -> Any:
        return self.store.deserialize_cdr(data, typename)


@dataclass(frozen=True)
class ChannelInfo:
    """A recorded topic: its type, full definition text and rosbag2 channel metadata."""

    topic: str
    typename: str
    msgdef: str
    metadata: dict[str, str]


def iter_messages(
    path: str | Path,
    topics: set[str] | None = None,
    on_error: Literal['raise', 'stop'] = 'raise',
    metadata_out: dict | None = None,
    decode: bool = True,
    channels_out: dict[str, ChannelInfo] | None = None,
) -> Iterator[RawMessage]:
    """Stream the messages of an MCAP in file order.

    Args:
        path: The .mcap file.
        topics: Only these topics (all when None).
        on_error: 'raise' EpisodeReadError at damage, or 'stop' (log it and end).
        metadata_out: Filled with {record name: values} for metadata records met (the
            last complete record of each name).
        decode: Decode CDR into message objects (else RawMessage.msg is the CDR bytes).
        channels_out: Filled with {topic: ChannelInfo} as channels are met.
    Yields:
        RawMessage per message.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'no episode file {path}')
    size = path.stat().st_size
    decoder = _Decoder()
    channels: dict[int, tuple[str, str]] = {}
    schemas: dict[int, Schema] = {}
    count, last_ns = 0, -1
    with open(path, 'rb') as f:
        counted = CountingFile(f)
        try:
            for record in scan_records(counted):
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    schema = schemas.get(record.schema_id)
                    if schema is None:
                        raise ValueError(
                            f'channel {record.topic} refers to unknown schema {record.schema_id}'
                        )
                    if record.message_encoding != 'cdr':
                        raise ValueError(
                            f'channel {record.topic} has message encoding '
                            f'{record.message_encoding!r}; only cdr is supported'
                        )
                    if record.id not in channels and decode:
                        decoder.add_schema(schema)
                    channels[record.id] = (record.topic, schema.name)
                    if channels_out is not None:
                        channels_out[record.topic] = ChannelInfo(
                            record.topic, schema.name, schema.data.decode(), dict(record.metadata)
                        )
                elif isinstance(record, Message):
                    if record.channel_id not in channels:
                        raise ValueError(f'message on unknown channel {record.channel_id}')
                    topic, typename = channels[record.channel_id]
                    if topics is None or topic in topics:
                        msg = decoder.decode(record.data, typename) if decode else record.data
                        count += 1
                        last_ns = record.log_time
                        yield RawMessage(topic, typename, record.log_time, msg)
                elif isinstance(record, Metadata) and metadata_out is not None:
                    metadata_out[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    break
        except MCAP_READ_ERRORS as exc:
            err = EpisodeReadError(path, exc, count, last_ns, counted.count, size)
            if on_error == 'raise':
                raise err from exc
            log.warning('%s', err)


def read_episode_info(path: str | Path) -> EpisodeInfo | None:
    """The last complete 'gsdrive_episode' metadata record of a file (None: it has none).

    A complete file is read through its summary; a file without one (a recording that
    was killed) is read record by record up to the damage, and its last complete record
    before the damage is returned, with a warning naming the damage.

    Raises:
        FileNotFoundError: No file at `path`.
        EpisodeReadError: The file is damaged and has no such record before the damage.
    """
    from mcap.reader import make_reader

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'no episode file {path}')
    found: dict[str, str] | None = None
    summarised = False
    try:
        with open(path, 'rb') as f:
            reader = make_reader(f)
            if reader.get_summary() is not None:
                for rec in reader.iter_metadata():
                    if rec.name == EPISODE_METADATA_NAME:
                        found = dict(rec.metadata)
                summarised = True
    except MCAP_READ_ERRORS as exc:  # no usable summary: read the records themselves
        log.debug('%s: summary unreadable (%s); reading record by record', path, exc)
        found = None
    if not summarised:
        metadata: dict[str, dict[str, str]] = {}
        try:
            for _ in iter_messages(path, set(), 'raise', metadata, decode=False):
                pass
        except EpisodeReadError as err:
            if EPISODE_METADATA_NAME not in metadata:
                raise
            log.warning(
                '%s; using its last complete %s metadata record', err, EPISODE_METADATA_NAME
            )
        found = metadata.get(EPISODE_METADATA_NAME)
    return None if found is None else EpisodeInfo.from_metadata(found)


class EpisodeNamespaceError(ValueError):
    """The topics asked for are not the file's: it was recorded under another namespace."""


def recorded_namespaces(
    topics: Iterable[str], cameras: tuple[str, ...] = CAMERA_NAMES
) -> set[str]:
    """The stack namespaces of a file's topics: those of its camera images or odometry
    (`<ns>/camera/<cam>/image_raw`, `<ns>/ego/odom`; '' for the root)."""
    probe = Topics('')
    suffixes = [probe.image(c) for c in cameras] + [probe.odometry]
    return {topic[: -len(sfx)] for topic in topics for sfx in suffixes if topic.endswith(sfx)}


def summary_topics(path: str | Path) -> set[str] | None:
    """Topics with messages in a complete file's summary (None: the file has no usable
    summary, e.g. a recording that was killed)."""
    from mcap.reader import make_reader

    try:
        with open(path, 'rb') as f:
            summary = make_reader(f).get_summary()
    except (OSError, *MCAP_READ_ERRORS):
        return None
    if summary is None:
        return None
    counts = summary.statistics.channel_message_counts if summary.statistics else None
    return {c.topic for i, c in summary.channels.items() if counts is None or counts.get(i, 0) > 0}


@dataclass
class _Group:
    """Images of one frame being collected."""

    episode: int
    stamp_ns: int
    last_log_ns: int  # the reader's log clock at its latest image
    images: dict[str, np.ndarray] = field(default_factory=dict)


def _nearest(buf: Iterable[tuple[int, Any]], stamp_ns: int, tolerance_ns: int) -> Any:
    best, best_dt = None, tolerance_ns + 1
    for s, value in buf:
        dt = abs(s - stamp_ns)
        if dt < best_dt:
            best, best_dt = value, dt
    return best


class EpisodeSplitter:
    """Episode index of each message of a file that may hold several episodes.

    Within an episode every topic's header stamps increase (a stamp equal to the previous
    one on a topic is a re-publication: the lockstep sim republishes an unanswered
    observation). A stamp older than the previous one on the same topic starts that
    topic's next episode. Topics restart one by one at a boundary (their messages
    interleave there), so each topic counts for itself; a topic that restarts after
    another already did joins that episode. State topics (camera rig, route) are published
    once per episode with the episode's start stamp, so for them an equal stamp is a new
    episode too.

    A topic first seen after others (a recorder subscription that matched late) is
    ambiguous at a boundary: its first message may be the next episode's, logged before
    the other topics restart. When every other stream of the current episode has already
    moved past its stamp (by more than `tolerance_ns`), its messages are held back until
    that is decided: another topic restarts (they belong to the new episode), or half of
    `window_ns` of log time passes without one (they belong to the current episode: a
    stream that merely starts late and lags, like a camera with a slow driver; half, so
    they still reach the frames that wait `window_ns` for them). `push` returns what it
    can place, in order; `flush` the rest at the end of the file.

    Args:
        state_topics: Topics whose equal stamps mean a new publication.
        tolerance_ns: Stamps within this of each other belong to one observation.
        window_ns: The reader's frame window; a late topic's messages are held back at
            most half of it (log time).
    """

    def __init__(
        self,
        state_topics: Iterable[str] = (),
        tolerance_ns: int = 50_000_000,
        window_ns: int = 2_000_000_000,
    ) -> None:
        self.state_topics = frozenset(state_topics)
        self.tolerance_ns, self.window_ns = int(tolerance_ns), int(window_ns)
        self.current = 0  # the latest episode any topic is in
        self._last_ns: dict[str, int] = {}
        self._episode: dict[str, int] = {}
        # A late topic's held messages: topic -> (episode it would otherwise join, log time
        # of its first message, [(item, stamp), ...]).
        self._held: dict[str, tuple[int, int, list[tuple[Any, int]]]] = {}

    def push(
        self,
        item: Any,
        topic: str,
        stamp_ns: int,
        log_ns: int,
    ) -> list[tuple[Any, int, bool]]:
        """Place a message (`item` is the caller's, returned as it is).

        Returns:
            [(item, episode index, whether it repeats the previous stamp on a non-state
            topic), ...]: this message and held ones whose episode is now known, in order.
        """
        out: list[tuple[Any, int, bool]] = []
        for held_topic, (_, first_log, _) in list(self._held.items()):
            if log_ns - first_log > self.window_ns // 2:  # no restart: the current episode
                out += self._release(held_topic, restarted=False)
        if topic in self._held:
            self._held[topic][2].append((item, stamp_ns))
            return out
        if topic not in self._last_ns and self._behind_others(stamp_ns):
            self._held[topic] = (self.current, log_ns, [(item, stamp_ns)])
            return out
        before = self.current
        out.append((item, *self._place(topic, stamp_ns)))
        if self.current > before:  # a restart: held topics belong to the new episode
            for held_topic in [k for k, v in self._held.items() if v[0] < self.current]:
                out += self._release(held_topic, restarted=True)
        return out

    def flush(self) -> list[tuple[Any, int, bool]]:
        """The held messages at the end of the file (no restart came: the current episode)."""
        out: list[tuple[Any, int, bool]] = []
        for topic in list(self._held):
            out += self._release(topic, restarted=False)
        return out

    def _behind_others(self, stamp_ns: int) -> bool:
        """Whether every stream of the current episode is past `stamp_ns`."""
        others = [
            self._last_ns[k]
            for k, e in self._episode.items()
            if e == self.current and k not in self.state_topics
        ]
        return bool(others) and min(others) > stamp_ns + self.tolerance_ns

    def _release(self, topic: str, restarted: bool) -> list[tuple[Any, int, bool]]:
        episode, _, items = self._held.pop(topic)
        self._episode[topic] = episode + 1 if restarted else episode
        self._last_ns[topic] = items[0][1]
        out = [(items[0][0], self._episode[topic], False)]
        if self._episode[topic] > self.current:
            self.current = self._episode[topic]
        out += [(item, *self._place(topic, stamp)) for item, stamp in items[1:]]
        return out

    def _place(self, topic: str, stamp_ns: int) -> tuple[int, bool]:
        last = self._last_ns.get(topic)
        if last is None:
            self._episode[topic] = self.current
        elif stamp_ns < last or (stamp_ns == last and topic in self.state_topics):
            self._episode[topic] = max(self._episode[topic] + 1, self.current)
        elif stamp_ns == last:
            return self._episode[topic], True
        self._last_ns[topic] = stamp_ns
        if self._episode[topic] > self.current:
            self.current = self._episode[topic]
            log.info(
                'header stamps restart on %s (%.3f s after %.3f s): episode %d',
                topic,
                stamp_ns / 1e9,
                (last or 0) / 1e9,
                self.current,
            )
        return self._episode[topic], False


class _PerEpisode:
    """The latest value of a state stream per episode; an episode without one of its own
    sees the latest value of an earlier episode."""

    def __init__(self) -> None:
        self._values: dict[int, Any] = {}

    def set(self, episode: int, value: Any) -> None:
        self._values[episode] = value

    def get(self, episode: int) -> Any:
        keys = [k for k in self._values if k <= episode]
        return self._values[max(keys)] if keys else None

    def prune(self, episode: int) -> None:
        """Forget what no frame of `episode` or later can see."""
        keys = [k for k in self._values if k <= episode]
        for k in keys:
            if k < max(keys):
                del self._values[k]


def _route_with_edges(parts: dict[str, Any], path: Path) -> Route:
    """An episode's route from its latest route message, joined with its edge messages
    ('left', 'right') when both came and fit (stamp, frame and length; else without them,
    logged)."""
    plain = convert.route_from_path(parts['route'])
    if 'left' not in parts or 'right' not in parts:
        return plain
    try:
        return convert.route_with_edges(plain, parts['left'], parts['right'])
    except ValueError as exc:
        log.warning('%s: road edges left off the route: %s', path, exc)
        return plain


class EpisodeReader:
    """Iterate an episode MCAP as time-aligned frames.

    Images of the rig cameras whose stamps lie within `tolerance_ns` of each other form a
    frame; detections, odometry, the action and the point cloud are the messages with the
    nearest stamp within the tolerance; camera rig, intrinsics and route are the latest
    received (the route with its road edges when the file has the two edge topics of the
    route's stamp). A file holding several episodes (the stamps restart) is split
    (`EpisodeSplitter`): frames come episode after episode with their `episode_index`, each
    matched only within its own episode.

    A frame is complete once every stream of the file (each camera, detections, odometry,
    action, points: the topics with messages in the file's summary) has its image or has
    moved past the frame's stamp (stamps increase per topic), so the log order of a
    frame's messages does not matter: a recorder that stalls between a frame's images and
    its odometry loses nothing. A stream that stops (a node left) holds a frame for at most
    `window_ns` of log time. A file without a summary (a killed recording, before
    `reindex`) does not say which streams it has: its frames wait the whole window.

    Topics: without `topics`, the reader takes the namespace the episode metadata names
    (the recorder and the episode writer write it); a file without one (older files) is read
    under the one namespace its topics are in, and refused (`EpisodeNamespaceError`, naming
    them) when they are in several. Given `topics` that name none of the file's streams
    while another namespace has them, iterating raises `EpisodeNamespaceError` instead of
    yielding no frame.

    Args:
        path: The .mcap file.
        topics: Topic names of the episode (default: the recorded namespace's).
        cameras: Rig camera names expected in every frame.
        tolerance_ns: Stamp tolerance for aligning streams.
        window_ns: The longest (log time) a frame waits after its last image for streams
            that have not moved past its stamp; then it is emitted with what came.
        require_all_cameras: Drop frames that miss a camera (else keep what came).
        on_error: 'raise' EpisodeReadError at damage, or 'stop' (log it and end).
    """

    def __init__(
        self,
        path: str | Path,
        topics: Topics | None = None,
        cameras: tuple[str, ...] = CAMERA_NAMES,
        tolerance_ns: int = 50_000_000,
        window_ns: int = 2_000_000_000,
        require_all_cameras: bool = True,
        on_error: Literal['raise', 'stop'] = 'raise',
    ) -> None:
        self.path = Path(path)
        self._topics = topics
        self.cameras = tuple(cameras)
        self.tolerance_ns, self.window_ns = int(tolerance_ns), int(window_ns)
        self.require_all_cameras, self.on_error = require_all_cameras, on_error
        self.frames_dropped = 0
        self.images_repeated = 0
        self.episodes = 0
        self.points_skipped = 0
        self.metadata: dict[str, dict[str, str]] = {}

    @property
    def info(self) -> EpisodeInfo | None:
        """Episode metadata, once iteration has read it (or from the file)."""
        if EPISODE_METADATA_NAME not in self.metadata:  # read the file's summary once
            info = read_episode_info(self.path)
            if info is None:
                return None
            self.metadata[EPISODE_METADATA_NAME] = info.to_metadata()
        return EpisodeInfo.from_metadata(self.metadata[EPISODE_METADATA_NAME])

    @property
    def topics(self) -> Topics:
        """The episode's topic names: as given, else under the recorded namespace."""
        if self._topics is None:
            try:
                info = self.info
            except EpisodeReadError:  # damaged before any metadata: iteration says so
                info = None
            if info is not None and info.namespace is not None:
                self._topics = Topics(info.namespace)
            else:
                found = recorded_namespaces(summary_topics(self.path) or set(), self.cameras)
                if len(found) > 1:
                    raise EpisodeNamespaceError(
                        f'{self.path} names no namespace in its metadata and holds episode '
                        f'topics under {len(found)}: {sorted(found)}; pass '
                        'topics=Topics(<one of them>)'
                    )
                self._topics = Topics(found.pop()) if found else Topics()
        return self._topics

    def _check_namespace(self, t: Topics, in_summary: set[str] | None) -> None:
        """Refuse topics that match none of the file's streams when others would."""
        if in_summary is None:
            return
        mine = {t.image(c) for c in self.cameras} | {t.odometry}
        if mine & in_summary:
            return
        found = recorded_namespaces(in_summary, self.cameras)
        if found:
            raise EpisodeNamespaceError(
                f'{self.path} has no episode topics under {t.namespace or "/"}: it was '
                f'recorded under {sorted(found)} (read it with topics=None, or '
                f'Topics({sorted(found)[0]!r}))'
            )

    def __iter__(self) -> Iterator[Frame]:
        t = self.topics
        image_topic = {t.image(c): c for c in self.cameras}
        info_topic = {t.camera_info(c): c for c in self.cameras}
        wanted = (
            set(image_topic)
            | set(info_topic)
            | {
                t.camera_rig,
                t.detections,
                t.odometry,
                t.route,
                t.route_left_edge,
                t.route_right_edge,
                t.action,
                t.lidar,
            }
        )
        route_part = {t.route: 'route', t.route_left_edge: 'left', t.route_right_edge: 'right'}
        splitter = EpisodeSplitter((t.camera_rig, *route_part), self.tolerance_ns, self.window_ns)
        intrinsics = {c: _PerEpisode() for c in self.cameras}
        rig, route = _PerEpisode(), _PerEpisode()
        # Each episode's latest route and edge messages: 'route', 'left', 'right'.
        route_msgs: dict[int, dict[str, Any]] = {}
        stamped: dict[str, dict[int, deque]] = {
            t.detections: {},
            t.odometry: {},
            t.action: {},
            t.lidar: {},
        }
        groups: list[_Group] = []
        # The streams a frame waits for, and each one's (episode, latest stamp).
        aligned = set(image_topic) | set(stamped)
        in_summary = summary_topics(self.path)
        self._check_namespace(t, in_summary)
        waited = None if in_summary is None else aligned & in_summary
        latest: dict[str, tuple[int, int]] = {}
        self.frames_dropped = self.images_repeated = self.episodes = 0
        self.points_skipped = 0

        def complete(group: _Group) -> bool:
            if waited is None:
                return False
            for topic in waited:
                if image_topic.get(topic) in group.images:
                    continue
                e, stamp = latest.get(topic, (-1, 0))
                if e > group.episode:
                    continue
                if e < group.episode or stamp <= group.stamp_ns + self.tolerance_ns:
                    return False
            return True

        def nearest(topic: str, group: _Group) -> Any:
            return _nearest(
                stamped[topic].get(group.episode, ()), group.stamp_ns, self.tolerance_ns
            )

        # Episodes numbered by their frames: one that has none (a recording that began with
        # the latched rig and route of an episode reset before its first observation came)
        # takes no number; one whose frames were all dropped (missing cameras) keeps its.
        numbering: dict[int, int] = {}

        def emit(group: _Group) -> Frame | None:
            e = group.episode
            index = numbering.setdefault(e, len(numbering))  # dropped frames count too
            self.episodes = len(numbering)
            if self.require_all_cameras and len(group.images) < len(self.cameras):
                missing = sorted(set(self.cameras) - set(group.images))
                log.warning(
                    '%s: frame at %.3f s (episode %d) misses cameras %s; dropped',
                    self.path,
                    group.stamp_ns / 1e9,
                    e,
                    missing,
                )
                self.frames_dropped += 1
                return None
            det = nearest(t.detections, group)
            intr = {c: i.get(e) for c, i in intrinsics.items()}
            return Frame(
                stamp_ns=group.stamp_ns,
                images=group.images,
                intrinsics={c: i for c, i in intr.items() if i is not None},
                rig=rig.get(e),
                detections=det if det is not None else Detections(group.stamp_ns),
                ego=nearest(t.odometry, group),
                route=route.get(e),
                action=nearest(t.action, group),
                episode_index=index,
                points=nearest(t.lidar, group),
            )

        def forget_before(episode: int) -> None:
            for state in (rig, route, *intrinsics.values()):
                state.prune(episode)
            for old in [k for k in route_msgs if k < episode]:
                del route_msgs[old]
            for bufs in stamped.values():
                for old in [k for k in bufs if k < episode]:
                    del bufs[old]

        # Log time as it advances: a file written in-process across episodes restarts its
        # log time with the stamps; a jump back longer than the window is such a restart
        # (no time passes), a shorter one is write jitter.
        damage: list[EpisodeReadError] = []

        def messages() -> Iterator[RawMessage]:  # a damaged file's frames come before its error
            try:
                yield from iter_messages(self.path, wanted, self.on_error, self.metadata)
            except EpisodeReadError as err:
                damage.append(err)

        now_ns = 0

        def place(item: tuple[RawMessage, int], episode: int, repeated: bool) -> None:
            """File one (message, header stamp) of `episode` into the frames and state
            streams."""
            raw, stamp = item
            topic, msg = raw.topic, raw.msg
            if topic in aligned:
                latest[topic] = (episode, stamp)
            if topic in image_topic:
                if repeated:
                    self.images_repeated += 1
                    return
                cam = image_topic[topic]
                img = convert.image_from_msg(msg)
                for g in groups:
                    if (
                        g.episode == episode
                        and abs(g.stamp_ns - stamp) <= self.tolerance_ns
                        and cam not in g.images
                    ):
                        g.images[cam], g.last_log_ns = img, now_ns
                        break
                else:
                    groups.append(_Group(episode, stamp, now_ns, {cam: img}))
            elif topic in info_topic:
                intrinsics[info_topic[topic]].set(
                    episode, convert.intrinsics_from_camera_info(msg)[0]
                )
            elif topic == t.camera_rig:
                rig.set(episode, convert.rig_from_msg(msg))
            elif topic in route_part:
                parts = route_msgs.setdefault(episode, {})
                parts[route_part[topic]] = msg
                if 'route' in parts:
                    route.set(episode, _route_with_edges(parts, self.path))
            elif topic == t.lidar:
                if msg.header.frame_id != EGO_FRAME:
                    if not self.points_skipped:
                        log.warning(
                            '%s: point clouds on %s are in frame %r, not %r; skipped',
                            self.path,
                            topic,
                            msg.header.frame_id,
                            EGO_FRAME,
                        )
                    self.points_skipped += 1
                    return
                stamped[topic].setdefault(episode, deque(maxlen=64)).append(
                    (stamp, convert.points_from_pointcloud2(msg))
                )
            else:
                value = {
                    t.detections: convert.detections_from_msg,
                    t.odometry: convert.ego_from_odometry,
                    t.action: convert.action_from_msg,
                }[topic](msg)
                stamped[topic].setdefault(episode, deque(maxlen=64)).append(
                    (value.stamp_ns, value)
                )

        def ready() -> Iterator[Frame]:
            while groups and (
                complete(groups[0]) or now_ns - groups[0].last_log_ns > self.window_ns
            ):
                frame = emit(groups.pop(0))
                if frame is not None:
                    yield frame
                if groups:
                    forget_before(min(g.episode for g in groups))

        last_log_ns = None
        for raw in messages():
            if last_log_ns is None or raw.log_time_ns < last_log_ns - self.window_ns:
                last_log_ns = raw.log_time_ns
            elif raw.log_time_ns > last_log_ns:
                now_ns += raw.log_time_ns - last_log_ns
                last_log_ns = raw.log_time_ns
            stamp = convert.stamp_to_ns(raw.msg.header.stamp)
            for placed in splitter.push((raw, stamp), raw.topic, stamp, now_ns):
                place(*placed)
            yield from ready()
        for placed in splitter.flush():
            place(*placed)
        for g in groups:
            frame = emit(g)
            if frame is not None:
                yield frame
        if damage:
            raise damage[0]
