"""Recover a truncated or damaged MCAP, like `ros2 bag reindex` or `mcap recover`.

A recorder killed without finishing (SIGKILL, power loss, a full disk) leaves an MCAP
without its summary and footer, and possibly a torn last chunk: rosbags, mcap and
mcap_ros2 refuse it. `reindex` reads it record by record up to the damage and writes a new,
valid MCAP with every complete message, schema and channel (channel metadata such as
rosbag2's `offered_qos_profiles` kept), every attachment, and the last metadata record of
each name (the 'gsdrive_episode' one included). A recording killed before its end has only
the metadata written at its start, without the camera rig and anchor grid the recorder
adds when it finishes: `reindex` adds them from the recovered messages (the last CameraRig,
the first action's grid hash), as the recorder would have:

    ros2 run gsdrive_msgs_py reindex episodes/killed.mcap              # -> killed.reindexed.mcap
    ros2 run gsdrive_msgs_py reindex killed.mcap fixed.mcap --overwrite

Or from Python: `report = reindex('killed.mcap', 'fixed.mcap'); print(report.describe())`.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from mcap.records import (
    Attachment,
    Channel,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.writer import CompressionType, Writer

from gsdrive_msgs_py.core.anchors import DEFAULT_ANCHOR_GRID
from gsdrive_msgs_py.core.convert import rig_from_msg
from gsdrive_msgs_py.core.mcap_io import EPISODE_METADATA_NAME, TypeRegistry
from gsdrive_msgs_py.core.mcap_scan import MCAP_READ_ERRORS, CountingFile, scan_records

RIG_TYPE = 'gsdrive_interfaces/msg/CameraRig'
ACTION_TYPE = 'gsdrive_interfaces/msg/AnchorAction'

log = logging.getLogger(__name__)

OUTPUT_SUFFIX = '.reindexed.mcap'


class ReindexError(ValueError):
    """The input cannot be recovered (not an MCAP, nothing readable) or the output is
    refused (it exists, or it is the input)."""


@dataclass(frozen=True)
class ReindexReport:
    """What `reindex` recovered.

    Attributes:
        input: The damaged file.
        output: The valid MCAP written.
        messages: Messages recovered.
        messages_per_topic: Topic -> messages recovered on it.
        channels: Channels recovered.
        schemas: Schemas recovered.
        attachments: Attachments recovered.
        metadata_names: Names of the metadata records kept (the last of each name).
        episode_metadata: Whether a 'gsdrive_episode' metadata record was recovered.
        episode_metadata_stage: Its 'stage' value ('start', 'close'; '' when absent).
        first_log_ns: Log time of the first recovered message (-1: none).
        last_log_ns: Log time of the last recovered message (-1: none).
        bytes_read: Bytes of the input up to the end of its last complete record.
        file_size: Size of the input [bytes].
        damage: What stopped the reading ('' when the input was complete).
        messages_dropped: Complete messages left out (their channel was never declared).
    """

    input: Path
    output: Path
    messages: int
    messages_per_topic: dict[str, int]
    channels: int
    schemas: int
    attachments: int
    metadata_names: tuple[str, ...]
    episode_metadata: bool
    episode_metadata_stage: str
    first_log_ns: int
    last_log_ns: int
    bytes_read: int
    file_size: int
    damage: str
    messages_dropped: int = 0

    @property
    def complete(self) -> bool:
        """Whether the input was a complete MCAP (nothing was lost)."""
        return not self.damage

    @property
    def bytes_lost(self) -> int:
        """Bytes of the input after its last complete record (0 for a complete input)."""
        return 0 if self.complete else self.file_size - self.bytes_read

    def describe(self) -> str:
        """A few lines for a person: what was recovered and what was lost."""
        span = (self.last_log_ns - self.first_log_ns) / 1e9 if self.messages else 0.0
        meta = 'none'
        if self.episode_metadata:
            stage = self.episode_metadata_stage
            meta = f'found (the {stage!r} record)' if stage else 'found'

        lines = [
            f'{self.input} -> {self.output}',
            f'  messages: {self.messages} on {self.channels} channels ({self.schemas} '
            f'schemas), {span:.3f} s of log time',
            f'  {EPISODE_METADATA_NAME} metadata: {meta}; metadata records kept: '
            f'{", ".join(self.metadata_names) or "none"}',
        ]
        if self.attachments:
            lines.append(f'  attachments: {self.attachments}')
        if self.complete:
            lines.append(f'  input was complete ({self.file_size} bytes): nothing lost')
        else:
            lines.append(
                f'  damaged: {self.damage}; readable up to byte {self.bytes_read} '
                f'of {self.file_size}: {self.bytes_lost} bytes lost'
            )
        if self.messages_dropped:
            lines.append(f'  {self.messages_dropped} messages without a channel left out')
        for topic, n in sorted(self.messages_per_topic.items()):
            lines.append(f'    {topic}: {n}')
        return '\n'.join(lines)


def default_output(input_path: str | Path) -> Path:
    """Where `reindex` writes without an explicit output: <stem>.reindexed.mcap beside it."""
    p = Path(input_path)
    return p.with_name(p.stem + OUTPUT_SUFFIX)


def reindex(
    input_path: str | Path,
    output_path: str | Path | None = None,
    overwrite: bool = False,
    chunk_size: int = 1024 * 1024,
) -> ReindexReport:
    """Copy every complete record of a (possibly damaged) MCAP into a new valid one.

    Args:
        input_path: The damaged (or complete) MCAP.
        output_path: The new file (default: `default_output(input_path)`).
        overwrite: Replace an existing output (never the input itself).
        chunk_size: Bytes per zstd chunk of the output.
    Returns:
        The report of what was recovered.
    Raises:
        FileNotFoundError: No input file.
        ReindexError: The output exists (without `overwrite`) or is the input, or the
            input is not an MCAP / has no complete record.
    """
    src = Path(input_path)
    dst = Path(output_path) if output_path is not None else default_output(src)
    if not src.is_file():
        raise FileNotFoundError(f'no input file {src}')
    if dst.exists() and dst.resolve() == src.resolve():
        raise ReindexError(f'output {dst} is the input; write the recovered file elsewhere')
    if dst.exists() and not overwrite:
        raise ReindexError(
            f'{dst} exists ({dst.stat().st_size} bytes); not overwriting it '
            '(--overwrite to replace it)'
        )
    dst.parent.mkdir(parents=True, exist_ok=True)
    partial = dst.with_name(dst.name + '.partial')
    try:
        with open(partial, 'wb') as out:
            report = _copy(src, dst, out, chunk_size)
        os.replace(partial, dst)
    finally:
        partial.unlink(missing_ok=True)
    log.info('%s', report.describe())
    return report


def _copy(src: Path, dst: Path, out: BinaryIO, chunk_size: int) -> ReindexReport:
    """Stream `src` into a Writer on `out` up to the damage; returns the report."""
    size = src.stat().st_size
    writer: Writer | None = None
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    topics: dict[int, str] = {}
    schema_names: dict[int, str] = {}  # input schema id -> type name
    channel_types: dict[int, str] = {}  # input channel id -> type name
    last_of_type: dict[str, bytes] = {}  # the latest rig, the first action (CDR)
    per_topic: Counter = Counter()
    metadata: dict[str, dict[str, str]] = {}
    attachments = dropped = 0
    first_ns = last_ns = -1
    good_bytes, damage = 0, ''
    with open(src, 'rb') as f:
        counted = CountingFile(f)
        try:
            for record in scan_records(counted):
                if isinstance(record, Header):
                    writer = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD)
                    writer.start(profile=record.profile, library=record.library)
                elif writer is None:
                    raise ReindexError(
                        f'{src}: the first record is a {type(record).__name__}, not a Header'
                    )
                elif isinstance(record, Schema):
                    if record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data
                        )
                        schema_names[record.id] = record.name
                elif isinstance(record, Channel):
                    if record.id not in channel_ids and record.schema_id in schema_ids:
                        channel_ids[record.id] = writer.register_channel(
                            record.topic,
                            record.message_encoding,
                            schema_ids[record.schema_id],
                            dict(record.metadata),
                        )
                        topics[record.id] = record.topic
                        channel_types[record.id] = schema_names.get(record.schema_id, '')
                    elif record.schema_id not in schema_ids:
                        log.warning(
                            '%s: channel %s refers to unknown schema %d; left out',
                            src,
                            record.topic,
                            record.schema_id,
                        )
                elif isinstance(record, Message):
                    if record.channel_id not in channel_ids:
                        dropped += 1
                        continue
                    writer.add_message(
                        channel_ids[record.channel_id],
                        record.log_time,
                        record.data,
                        record.publish_time,
                        record.sequence,
                    )
                    per_topic[topics[record.channel_id]] += 1
                    typename = channel_types[record.channel_id]
                    if typename == RIG_TYPE or (
                        typename == ACTION_TYPE and typename not in last_of_type
                    ):
                        last_of_type[typename] = record.data
                    first_ns = record.log_time if first_ns < 0 else min(first_ns, record.log_time)
                    last_ns = max(last_ns, record.log_time)
                elif isinstance(record, Metadata):
                    metadata.pop(record.name, None)  # keep the order of the last records
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time,
                        record.log_time,
                        record.name,
                        record.media_type,
                        record.data,
                    )
                    attachments += 1
                good_bytes = counted.count
                if isinstance(record, DataEnd | Footer):  # the rest is the summary
                    good_bytes = size
                    break
        except MCAP_READ_ERRORS as exc:
            if isinstance(exc, ReindexError):
                raise
            if counted.count < size:  # stopped before the end: corrupt bytes
                damage = f'corrupt record ({type(exc).__name__}: {exc})'
            elif counted.count > good_bytes:
                damage = 'the file ends inside a record (truncated)'
            else:
                damage = 'the file ends without summary and footer (the writer never finished)'
            if writer is None:
                raise ReindexError(
                    f'{src} is not an MCAP file, or is damaged before its first record ({damage})'
                ) from exc
    if writer is None:
        raise ReindexError(f'{src} has no MCAP records')
    if EPISODE_METADATA_NAME in metadata:
        metadata[EPISODE_METADATA_NAME] = _completed(
            metadata[EPISODE_METADATA_NAME], last_of_type, src
        )
    for name, values in metadata.items():
        writer.add_metadata(name, values)
    writer.finish()
    if damage:
        log.warning(
            '%s: damaged at byte %d of %d (%s); recovered what came before',
            src,
            good_bytes,
            size,
            damage,
        )
    episode = metadata.get(EPISODE_METADATA_NAME)
    return ReindexReport(
        input=src,
        output=dst,
        messages=sum(per_topic.values()),
        messages_per_topic=dict(per_topic),
        channels=len(channel_ids),
        schemas=len(schema_ids) - 1,
        attachments=attachments,
        metadata_names=tuple(metadata),
        episode_metadata=episode is not None,
        episode_metadata_stage=(episode or {}).get('stage', ''),
        first_log_ns=first_ns,
        last_log_ns=last_ns,
        bytes_read=good_bytes,
        file_size=size,
        damage=damage,
        messages_dropped=dropped,
    )


def _completed(meta: dict[str, str], messages: dict[str, bytes], src: Path) -> dict[str, str]:
    """The episode metadata with the camera rig and anchor grid the recorder writes when it
    finishes, taken from the recovered messages where the record lacks them."""
    meta = dict(meta)
    registry = TypeRegistry.shared()
    if not meta.get('rig') and RIG_TYPE in messages:
        try:
            rig = rig_from_msg(registry.deserialize(messages[RIG_TYPE], RIG_TYPE))
        except (ValueError, KeyError, TypeError) as exc:
            log.warning(
                '%s: the recovered camera rig message is unreadable (%s); the '
                'metadata keeps no rig',
                src,
                exc,
            )
        else:
            meta['rig'], meta['rig_digest'] = json.dumps(rig.to_dict()), rig.digest()
    if not meta.get('anchor_grid') and ACTION_TYPE in messages:
        try:
            grid_hash = registry.deserialize(messages[ACTION_TYPE], ACTION_TYPE).anchor_grid_hash
        except (ValueError, KeyError, TypeError):
            grid_hash = ''
        if grid_hash == DEFAULT_ANCHOR_GRID.hash:
            meta['anchor_grid'] = json.dumps(DEFAULT_ANCHOR_GRID.to_dict())
            meta['anchor_grid_hash'] = grid_hash
        elif grid_hash:
            meta['anchor_grid_hash'] = grid_hash
    return meta


def main(argv: list[str] | None = None) -> int:
    """`reindex INPUT [OUTPUT] [--overwrite]`: recover a damaged MCAP; prints the report.

    Returns:
        Exit status: 0 recovered (the input may have been damaged), 2 refused or failed.
    """
    parser = argparse.ArgumentParser(
        prog='reindex',
        description='Recover a truncated or damaged MCAP (a recording killed without '
        'finishing): copy every complete message, schema, channel (with its '
        'metadata), attachment and the last metadata record of each name into '
        'a new, valid MCAP that rosbags, mcap and mcap_ros2 can open.',
        epilog='example: ros2 run gsdrive_msgs_py reindex episodes/run1.mcap '
        'episodes/run1_fixed.mcap',
    )
    parser.add_argument('input', type=Path, help='the damaged .mcap')
    parser.add_argument(
        'output',
        type=Path,
        nargs='?',
        default=None,
        help=f'the recovered .mcap (default: <input stem>{OUTPUT_SUFFIX})',
    )
    parser.add_argument(
        '--overwrite',
        action='store_true',
        help='replace an existing output file (never the input)',
    )
    parser.add_argument(
        '--chunk-size',
        type=int,
        default=1024 * 1024,
        help='bytes per zstd chunk of the output (default: 1 MiB)',
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format='reindex: %(message)s')
    try:
        report = reindex(
            args.input, args.output, overwrite=args.overwrite, chunk_size=args.chunk_size
        )
    except (FileNotFoundError, ReindexError) as exc:
        print(f'reindex: error: {exc}', file=sys.stderr)  # noqa: T201 (CLI output)
        return 2
    print(report.describe())  # noqa: T201 (CLI output)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
