"""ROS 2 MCAP episode files without rosbag2 or rclpy: message types and the writer.

An episode MCAP is what `ros2 bag record -s mcap` would write: profile 'ros2', one
'ros2msg' schema per type with the full definition text (dependencies appended after
'=====' separators, custom types included), CDR messages, zstd chunks, and per channel the
`offered_qos_profiles` (and `topic_type_hash`) metadata of rosbag2. On top, an MCAP
metadata record named 'gsdrive_episode' describes the episode (source, scene, seed, rig,
anchor grid, sim config), so a file says where it came from without this project. A
file may hold several of them (the `record` executable writes one when it starts and a
fuller one when it closes); readers take the last complete one.

Crash safety: messages go into zstd chunks, and a chunk is closed (written and handed to
the OS; no fsync) when it reaches `chunk_size` bytes or is `max_chunk_age_s` old, so a
process killed without closing loses at most the open chunk: about the last second. The
file then has no summary (most readers refuse it); `reindex` rewrites its readable part.

`TypeRegistry` is a rosbags typestore for ROS 2 Jazzy plus the gsdrive_interfaces types
(read from their installed .msg files), used for schema text and type hashes, and to
serialise the messages that have no rclpy type here (tf2_msgs/msg/TFMessage).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.writer import CompressionType, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from gsdrive_msgs_py.core.anchors import AnchorGrid
from gsdrive_msgs_py.core.geometry import rotmat_to_quat_wxyz
from gsdrive_msgs_py.core.rig import CameraRig

log = logging.getLogger(__name__)

INTERFACES_PACKAGE = 'gsdrive_interfaces'
EPISODE_METADATA_NAME = 'gsdrive_episode'
TF_MESSAGE = 'tf2_msgs/msg/TFMessage'
MSGDEF_SEPARATOR = '=' * 80
# Bytes of an MCAP Message record besides its data: opcode, length, channel id, sequence,
# log and publish times.
MESSAGE_RECORD_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
# The mcap Writer's own size limit is off: McapEpisodeWriter decides when a chunk closes.
_NO_CHUNK_LIMIT = 1 << 62


def _interface_msg_dirs() -> list[Path]:
    """Where the gsdrive_interfaces .msg files are: every AMENT_PREFIX_PATH share dir, then
    the source tree (running from a checkout before `colcon build`)."""
    dirs = []
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            dirs.append(Path(prefix) / 'share' / INTERFACES_PACKAGE / 'msg')
    dirs.append(Path(__file__).resolve().parents[3] / INTERFACES_PACKAGE / 'msg')
    return [d for d in dirs if d.is_dir()]


class TypeRegistry:
    """ROS 2 Jazzy message types (rosbags typestore) plus gsdrive_interfaces."""

    _shared: TypeRegistry | None = None
    _lock = threading.Lock()

    def __init__(self) -> None:
        self.store = get_typestore(Stores.ROS2_JAZZY)
        dirs = _interface_msg_dirs()
        if not dirs:
            raise FileNotFoundError(
                f'cannot find the {INTERFACES_PACKAGE} .msg files: build ros_ws and source '
                'scripts/env.sh (AMENT_PREFIX_PATH)'
            )
        types: dict = {}
        for msg_file in sorted(dirs[0].glob('*.msg')):
            name = f'{INTERFACES_PACKAGE}/msg/{msg_file.stem}'
            types.update(get_types_from_msg(msg_file.read_text(), name))
        self.store.register(types)
        self._msgdefs: dict[str, tuple[str, str]] = {}

    @classmethod
    def shared(cls) -> TypeRegistry:
        """One registry per process (building it parses every .msg file)."""
        with cls._lock:
            if cls._shared is None:
                cls._shared = cls()
            return cls._shared

    def knows(self, typename: str) -> bool:
        return typename in self.store.fielddefs

    def msgdef(self, typename: str) -> str:
        """Full ros2msg definition text of a type (its dependencies appended)."""
        return self._definition(typename)[0]

    def type_hash(self, typename: str) -> str:
        """RIHS01 type hash, as rclpy and rosbag2 compute it."""
        return self._definition(typename)[1]

    def _definition(self, typename: str) -> tuple[str, str]:
        if typename not in self._msgdefs:
            if not self.knows(typename):
                raise KeyError(f'unknown message type {typename!r}')
            text, _ = self.store.generate_msgdef(typename, ros_version=2)
            self._msgdefs[typename] = (text, self.store.hash_rihs01(typename))
        return self._msgdefs[typename]

    def serialize(self, msg: Any, typename: str) -> bytes:
        return bytes(self.store.serialize_cdr(msg, typename))

    def deserialize(self, data: bytes, typename: str) -> Any:
        return self.store.deserialize_cdr(data, typename)

    def tf_message(self, transforms: list[tuple[int, str, str, np.ndarray]]) -> bytes:
        """CDR of a tf2_msgs/msg/TFMessage from (stamp_ns, parent, child, T [4, 4]) tuples."""
        t = self.store.types
        Time, Header = t['builtin_interfaces/msg/Time'], t['std_msgs/msg/Header']
        Vec, Quat = t['geometry_msgs/msg/Vector3'], t['geometry_msgs/msg/Quaternion']
        Tr, TrS = t['geometry_msgs/msg/Transform'], t['geometry_msgs/msg/TransformStamped']
        out = []
        for stamp_ns, parent, child, T in transforms:
            w, x, y, z = rotmat_to_quat_wxyz(np.asarray(T)[:3, :3])
            sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
            out.append(
                TrS(
                    header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=parent),
                    child_frame_id=child,
                    transform=Tr(
                        translation=Vec(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                        rotation=Quat(x=x, y=y, z=z, w=w),
                    ),
                )
            )
        return self.serialize(t[TF_MESSAGE](transforms=out), TF_MESSAGE)


@dataclass(frozen=True)
class EpisodeInfo:
    """What the 'gsdrive_episode' metadata record says about an episode.

    Attributes:
        source: Where the episode came from: 'sim', 'replay', 'live', 'nuscenes', ...
        scene_id: Scene file or procedural scene id ('' when unknown).
        seed: Scenario seed (-1 when unknown).
        rig: Camera rig of the episode, when known.
        anchor_grid: Anchor grid of the actions in it, when known.
        sim_config: Free-form simulator configuration (plain data).
        namespace: The stack namespace the topics were recorded under ('/gsdrive'; '' for
            the root), where `EpisodeReader` looks for them; None: not recorded (files
            from before it was).
    """

    source: str = 'live'
    scene_id: str = ''
    seed: int = -1
    rig: CameraRig | None = None
    anchor_grid: AnchorGrid | None = None
    sim_config: dict = field(default_factory=dict)
    namespace: str | None = None

    def to_metadata(self) -> dict[str, str]:
        """MCAP metadata record values (strings; structured values as JSON)."""
        extra = {} if self.namespace is None else {'namespace': self.namespace}
        return {
            **extra,
            'source': self.source,
            'scene_id': self.scene_id,
            'seed': str(self.seed),
            'rig': json.dumps(self.rig.to_dict()) if self.rig else '',
            'rig_digest': self.rig.digest() if self.rig else '',
            'anchor_grid': json.dumps(self.anchor_grid.to_dict()) if self.anchor_grid else '',
            'anchor_grid_hash': self.anchor_grid.hash if self.anchor_grid else '',
            'sim_config': json.dumps(self.sim_config, sort_keys=True),
            'format': 'gsdrive-episode/1',
        }

    @classmethod
    def from_metadata(cls, data: dict[str, str]) -> EpisodeInfo:
        try:
            return cls(
                source=data.get('source', ''),
                scene_id=data.get('scene_id', ''),
                seed=int(data.get('seed', '-1') or -1),
                rig=CameraRig.from_dict(json.loads(data['rig'])) if data.get('rig') else None,
                anchor_grid=(
                    AnchorGrid.from_dict(json.loads(data['anchor_grid']))
                    if data.get('anchor_grid')
                    else None
                ),
                sim_config=json.loads(data.get('sim_config') or '{}'),
                namespace=data.get('namespace'),
            )
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f'malformed {EPISODE_METADATA_NAME} metadata: {exc}') from exc


class McapEpisodeWriter:
    """Write a ROS 2 MCAP episode from CDR bytes. Thread-safe; `close()` makes it valid.

    Args:
        path: Output .mcap file (parent directories are created).
        chunk_size: Bytes per zstd chunk (uncompressed message records).
        registry: Type registry (the process-wide one by default).
        max_chunk_age_s: Close the open chunk once its first message is this old [s]
            (checked on every write and by `flush_if_stale`), so a process killed without
            closing loses at most this much; None: close chunks by size only.
        clock: Monotonic time source for the chunk age [s] (tests pass a fake one).
    """

    def __init__(
        self,
        path: str | Path,
        chunk_size: int = 1024 * 1024,
        registry: TypeRegistry | None = None,
        max_chunk_age_s: float | None = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if chunk_size <= 0:
            raise ValueError(f'chunk_size must be > 0 bytes, got {chunk_size}')
        if max_chunk_age_s is not None and not max_chunk_age_s > 0:
            raise ValueError(f'max_chunk_age_s must be > 0 s (or None), got {max_chunk_age_s}')
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.registry = registry or TypeRegistry.shared()
        self.chunk_size = int(chunk_size)
        self.max_chunk_age_s = max_chunk_age_s
        self._clock = clock
        self._file: BinaryIO = open(self.path, 'wb')
        self._writer = Writer(
            self._file, chunk_size=_NO_CHUNK_LIMIT, compression=CompressionType.ZSTD
        )
        self._writer.start(profile='ros2', library='gsdrive_msgs_py')
        self._file.flush()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: dict[str, int] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._chunk_bytes = 0
        self._chunk_opened_s: float | None = None  # clock() at the open chunk's first message
        self.message_count = 0
        self.chunk_count = 0

    def add_channel(
        self,
        topic: str,
        typename: str,
        offered_qos_yaml: str,
        msgdef: str | None = None,
        type_hash: str | None = None,
    ) -> None:
        """Declare a topic. Without `msgdef`, the registry provides the definition text."""
        with self._lock:
            self._add_channel(topic, typename, offered_qos_yaml, msgdef, type_hash)

    def _add_channel(
        self,
        topic: str,
        typename: str,
        offered_qos_yaml: str,
        msgdef: str | None,
        type_hash: str | None,
    ) -> None:
        if topic in self._channels:
            if self._channels[topic][1] != typename:
                raise ValueError(
                    f'topic {topic} already recorded as {self._channels[topic][1]}, not {typename}'
                )
            return
        if typename not in self._schemas:
            text = msgdef if msgdef is not None else self.registry.msgdef(typename)
            self._schemas[typename] = self._writer.register_schema(
                name=typename, encoding='ros2msg', data=text.encode()
            )
        if type_hash is None and self.registry.knows(typename):
            type_hash = self.registry.type_hash(typename)
        meta = {'offered_qos_profiles': offered_qos_yaml}
        if type_hash:
            meta['topic_type_hash'] = type_hash
        cid = self._writer.register_channel(
            topic=topic, message_encoding='cdr', schema_id=self._schemas[typename], metadata=meta
        )
        self._channels[topic] = (cid, typename)
        self._sequence[topic] = 0

    def has_channel(self, topic: str) -> bool:
        return topic in self._channels

    def write(
        self, topic: str, cdr: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Append one CDR message on a declared topic."""
        with self._lock:
            if self._closed:
                raise ValueError(f'{self.path} is closed')
            if topic not in self._channels:
                raise KeyError(f'topic {topic} has no channel; call add_channel first')
            cid, _ = self._channels[topic]
            seq = self._sequence[topic]
            self._sequence[topic] = seq + 1
            data = bytes(cdr)
            self._writer.add_message(
                channel_id=cid,
                log_time=int(log_time_ns),
                data=data,
                publish_time=int(publish_time_ns if publish_time_ns is not None else log_time_ns),
                sequence=seq,
            )
            self.message_count += 1
            now = self._clock()
            if self._chunk_opened_s is None:
                self._chunk_opened_s = now
            self._chunk_bytes += len(data) + MESSAGE_RECORD_OVERHEAD
            if self._chunk_bytes >= self.chunk_size or self._is_stale(now):
                self._close_chunk()

    def write_tf(
        self,
        topic: str,
        transforms: list[tuple[int, str, str, np.ndarray]],
        log_time_ns: int,
        offered_qos_yaml: str,
    ) -> None:
        """Append a tf2_msgs/msg/TFMessage (serialised by rosbags; no tf2 needed)."""
        with self._lock:
            self._add_channel(topic, TF_MESSAGE, offered_qos_yaml, None, None)
        self.write(topic, self.registry.tf_message(transforms), log_time_ns)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Append an MCAP metadata record. It is written at once (outside the chunks) and
        handed to the OS, so it survives the process being killed; write it again later
        with more (readers take the last record of a name)."""
        with self._lock:
            if self._closed:
                raise ValueError(f'{self.path} is closed')
            self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})
            self._file.flush()

    def flush(self) -> None:
        """Close the open chunk (if it has messages) and hand everything to the OS."""
        with self._lock:
            if not self._closed:
                self._close_chunk()

    def flush_if_stale(self) -> bool:
        """Close the open chunk if it is older than `max_chunk_age_s`. Call it from a timer
        where messages may stop coming (a chunk is otherwise only checked on a write).

        Returns:
            Whether a chunk was closed.
        """
        with self._lock:
            if self._closed or not self._is_stale(self._clock()):
                return False
            self._close_chunk()
            return True

    def _is_stale(self, now_s: float) -> bool:
        return (
            self.max_chunk_age_s is not None
            and self._chunk_opened_s is not None
            and now_s - self._chunk_opened_s >= self.max_chunk_age_s
        )

    def _close_chunk(self) -> None:
        if self._chunk_opened_s is None:
            return
        self._writer.flush()  # finishes the chunk, writes its index, flushes the file
        self._chunk_bytes, self._chunk_opened_s = 0, None
        self.chunk_count += 1

    def close(self) -> None:
        """Write the summary and footer; the file is a valid MCAP afterwards. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._chunk_opened_s is not None:
                self.chunk_count += 1
            self._writer.finish()
            self._file.close()
        log.info(
            'wrote %s: %d messages on %d topics',
            self.path,
            self.message_count,
            len(self._channels),
        )

    def __enter__(self) -> McapEpisodeWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
