"""Read episode MCAPs as time-aligned frames, without rclpy.

Any ROS 2 MCAP with the contract's topics reads the same way, whatever wrote it (the sim,
the `record` executable on a real car, an importer): the file's own schemas define the
types, so no message package needs to be installed.

    reader = EpisodeReader('episode.mcap')
    for frame in reader:
        frame.images['front']     # [H, W, 3] uint8 RGB
        frame.ego.speed_mps, frame.detections.center_m, frame.rig.T_ego_camera

A truncated or corrupt file raises `EpisodeReadError` naming the file and how far it was
readable, after every frame before the damage has been yielded (the readable part stays
usable); `EpisodeReader(..., on_error='stop')` logs the same and just ends.
"""

from __future__ import annotations

import logging
import struct
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import TypesysError

from gsdrive_msgs_py.core import convert
from gsdrive_msgs_py.core.mcap_io import EPISODE_METADATA_NAME, MSGDEF_SEPARATOR, EpisodeInfo
from gsdrive_msgs_py.core.names import Topics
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

    def __init__(self, path: Path, cause: BaseException, messages_read: int,
                 readable_until_ns: int, byte_offset: int, file_size: int) -> None:
        self.path, self.messages_read = path, messages_read
        self.readable_until_ns, self.byte_offset, self.file_size = (
            readable_until_ns, byte_offset, file_size)
        until = (f'log time {readable_until_ns / 1e9:.3f} s' if readable_until_ns >= 0
                 else 'no message')
        super().__init__(
            f'{path}: truncated or corrupt MCAP ({type(cause).__name__}: {cause}); readable '
            f'up to {until}: {messages_read} messages, byte {byte_offset} of {file_size}')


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
        route: The route in force, when any.
        action: The action answering this frame, when the episode recorded one.
    """

    stamp_ns: int
    images: dict[str, np.ndarray]
    intrinsics: dict[str, CameraIntrinsics]
    rig: CameraRig | None
    detections: Detections
    ego: EgoState | None
    route: Route | None
    action: AnchorAction | None = None


def split_msgdef(typename: str, text: str) -> list[tuple[str, str]]:
    """A ros2msg definition with dependencies -> [(typename, own text), ...]."""
    out, name, lines = [], typename, []
    for line in text.splitlines():
        if line.strip() == MSGDEF_SEPARATOR or (set(line.strip()) == {'='}
                                                 and len(line.strip()) >= 10):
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
            raise ValueError(f'schema {schema.name!r} has encoding {schema.encoding!r}; '
                             'only ros2msg is supported')
        types: dict = {}
        for name, text in split_msgdef(schema.name, schema.data.decode()):
            if name not in self.store.fielddefs and name not in types:
                types.update(get_types_from_msg(text, name))
        try:
            self.store.register(types)
        except TypesysError as exc:
            raise ValueError(f'schema {schema.name!r} conflicts with an earlier one: {exc}') \
                from exc

    def decode(self, data: bytes, typename: str) -> Any:
        return self.store.deserialize_cdr(data, typename)


class _CountingFile:
    """File wrapper that remembers how many bytes were consumed."""

    def __init__(self, f: Any) -> None:
        self._f, self.count = f, 0

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.count += len(data)
        return data


_READ_ERRORS = (McapError, EOFError, struct.error, zstandard.ZstdError, ValueError,
                UnicodeDecodeError, KeyError, IndexError, AssertionError)


@dataclass(frozen=True)
class ChannelInfo:
    """A recorded topic: its type, full definition text and rosbag2 channel metadata."""

    topic: str
    typename: str
    msgdef: str
    metadata: dict[str, str]


def iter_messages(path: str | Path, topics: set[str] | None = None,
                  on_error: Literal['raise', 'stop'] = 'raise',
                  metadata_out: dict | None = None, decode: bool = True,
                  channels_out: dict[str, ChannelInfo] | None = None) -> Iterator[RawMessage]:
    """Stream the messages of an MCAP in file order.

    Args:
        path: The .mcap file.
        topics: Only these topics (all when None).
        on_error: 'raise' EpisodeReadError at damage, or 'stop' (log it and end).
        metadata_out: Filled with {record name: values} for metadata records met.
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
        counted = _CountingFile(f)
        try:
            for record in StreamReader(counted, validate_crcs=True,
                                       record_size_limit=1 << 30).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    schema = schemas.get(record.schema_id)
                    if schema is None:
                        raise ValueError(f'channel {record.topic} refers to unknown schema '
                                         f'{record.schema_id}')
                    if record.message_encoding != 'cdr':
                        raise ValueError(f'channel {record.topic} has message encoding '
                                         f'{record.message_encoding!r}; only cdr is supported')
                    if record.id not in channels and decode:
                        decoder.add_schema(schema)
                    channels[record.id] = (record.topic, schema.name)
                    if channels_out is not None:
                        channels_out[record.topic] = ChannelInfo(
                            record.topic, schema.name, schema.data.decode(),
                            dict(record.metadata))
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
        except _READ_ERRORS as exc:
            err = EpisodeReadError(path, exc, count, last_ns, counted.count, size)
            if on_error == 'raise':
                raise err from exc
            log.warning('%s', err)


def read_episode_info(path: str | Path) -> EpisodeInfo | None:
    """The 'gsdrive_episode' metadata of a complete file (None when it has none)."""
    from mcap.reader import make_reader

    path = Path(path)
    try:
        with open(path, 'rb') as f:
            for rec in make_reader(f).iter_metadata():
                if rec.name == EPISODE_METADATA_NAME:
                    return EpisodeInfo.from_metadata(dict(rec.metadata))
    except _READ_ERRORS as exc:
        raise EpisodeReadError(path, exc, 0, -1, 0, path.stat().st_size) from exc
    return None


@dataclass
class _Group:
    stamp_ns: int
    last_log_ns: int
    images: dict[str, np.ndarray] = field(default_factory=dict)


def _nearest(buf: deque, stamp_ns: int, tolerance_ns: int) -> Any:
    best, best_dt = None, tolerance_ns + 1
    for s, value in buf:
        dt = abs(s - stamp_ns)
        if dt < best_dt:
            best, best_dt = value, dt
    return best


class EpisodeReader:
    """Iterate an episode MCAP as time-aligned frames.

    Images of the rig cameras whose stamps lie within `tolerance_ns` of each other form a
    frame; detections, odometry and the action are the messages with the nearest stamp
    within the tolerance; camera rig, intrinsics and route are the latest received.

    Args:
        path: The .mcap file.
        topics: Topic names of the episode.
        cameras: Rig camera names expected in every frame.
        tolerance_ns: Stamp tolerance for aligning streams.
        window_ns: How long (log time) after a frame's last image to wait for the
            other streams of that stamp before emitting it.
        require_all_cameras: Drop frames that miss a camera (else keep what came).
        on_error: 'raise' EpisodeReadError at damage, or 'stop' (log it and end).
    """

    def __init__(self, path: str | Path, topics: Topics | None = None,
                 cameras: tuple[str, ...] = CAMERA_NAMES, tolerance_ns: int = 50_000_000,
                 window_ns: int = 250_000_000, require_all_cameras: bool = True,
                 on_error: Literal['raise', 'stop'] = 'raise') -> None:
        self.path = Path(path)
        self.topics = topics or Topics()
        self.cameras = tuple(cameras)
        self.tolerance_ns, self.window_ns = int(tolerance_ns), int(window_ns)
        self.require_all_cameras, self.on_error = require_all_cameras, on_error
        self.frames_dropped = 0
        self.metadata: dict[str, dict[str, str]] = {}

    @property
    def info(self) -> EpisodeInfo | None:
        """Episode metadata, once iteration has read it (or from a complete file)."""
        if EPISODE_METADATA_NAME not in self.metadata:  # read the file's summary once
            info = read_episode_info(self.path)
            if info is None:
                return None
            self.metadata[EPISODE_METADATA_NAME] = info.to_metadata()
        return EpisodeInfo.from_metadata(self.metadata[EPISODE_METADATA_NAME])

    def __iter__(self) -> Iterator[Frame]:
        t = self.topics
        image_topic = {t.image(c): c for c in self.cameras}
        info_topic = {t.camera_info(c): c for c in self.cameras}
        wanted = set(image_topic) | set(info_topic) | {
            t.camera_rig, t.detections, t.odometry, t.route, t.action}
        intrinsics: dict[str, CameraIntrinsics] = {}
        rig: CameraRig | None = None
        route: Route | None = None
        dets: deque = deque(maxlen=64)
        egos: deque = deque(maxlen=64)
        actions: deque = deque(maxlen=64)
        groups: list[_Group] = []
        self.frames_dropped = 0

        def emit(group: _Group) -> Frame | None:
            if self.require_all_cameras and len(group.images) < len(self.cameras):
                missing = sorted(set(self.cameras) - set(group.images))
                log.warning('%s: frame at %.3f s misses cameras %s; dropped', self.path,
                            group.stamp_ns / 1e9, missing)
                self.frames_dropped += 1
                return None
            det = _nearest(dets, group.stamp_ns, self.tolerance_ns)
            return Frame(
                stamp_ns=group.stamp_ns, images=group.images, intrinsics=dict(intrinsics),
                rig=rig, detections=det if det is not None else Detections(group.stamp_ns),
                ego=_nearest(egos, group.stamp_ns, self.tolerance_ns), route=route,
                action=_nearest(actions, group.stamp_ns, self.tolerance_ns))

        for raw in iter_messages(self.path, wanted, self.on_error, self.metadata):
            topic, msg = raw.topic, raw.msg
            if topic in image_topic:
                cam = image_topic[topic]
                stamp = convert.stamp_to_ns(msg.header.stamp)
                img = convert.image_from_msg(msg)
                for g in groups:
                    if abs(g.stamp_ns - stamp) <= self.tolerance_ns and cam not in g.images:
                        g.images[cam], g.last_log_ns = img, raw.log_time_ns
                        break
                else:
                    groups.append(_Group(stamp, raw.log_time_ns, {cam: img}))
            elif topic in info_topic:
                intrinsics[info_topic[topic]] = convert.intrinsics_from_camera_info(msg)[0]
            elif topic == t.camera_rig:
                rig = convert.rig_from_msg(msg)
            elif topic == t.detections:
                d = convert.detections_from_msg(msg)
                dets.append((d.stamp_ns, d))
            elif topic == t.odometry:
                e = convert.ego_from_odometry(msg)
                egos.append((e.stamp_ns, e))
            elif topic == t.route:
                route = convert.route_from_path(msg)
            elif topic == t.action:
                a = convert.action_from_msg(msg)
                actions.append((a.stamp_ns, a))
            while groups and raw.log_time_ns - groups[0].last_log_ns > self.window_ns:
                frame = emit(groups.pop(0))
                if frame is not None:
                    yield frame
        for g in groups:
            frame = emit(g)
            if frame is not None:
                yield frame
