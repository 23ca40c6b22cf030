"""Recordings a user can trust: a recorder killed with SIGKILL loses about the last
`max_chunk_age_s`, its episode metadata survives, and `reindex` turns the file into a valid
MCAP that mcap, mcap_ros2 and rosbags open."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from conftest import HELPERS, executable, wait_until
from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, EgoState, Route, Topics, nuscenes_rig
from gsdrive_msgs_py.core.episode import (
    CountingFile,
    EpisodeReader,
    EpisodeReadError,
    iter_messages,
    read_episode_info,
)
from gsdrive_msgs_py.core.mcap_io import (
    EPISODE_METADATA_NAME,
    MESSAGE_RECORD_OVERHEAD,
    EpisodeInfo,
    McapEpisodeWriter,
)
from gsdrive_msgs_py.core.reindex import ReindexError, default_output, reindex
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import publisher_qos
from gsdrive_msgs_py.ros.qos import offered_qos_yaml
from gsdrive_msgs_py.ros.typesupport import typename_of

T0, DT = 1_000_000_000, 100_000_000
RIG = nuscenes_rig(32, 16)
INFO = EpisodeInfo(source='test', scene_id='straight_3lane', seed=11, sim_config={'dt_s': 0.1})


class FakeClock:
    """A monotonic clock the test moves by hand [s]."""

    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


def write_msg(w: McapEpisodeWriter, topics: Topics, topic: str, msg: object, log_ns: int) -> None:
    if not w.has_channel(topic):
        w.add_channel(
            topic, typename_of(type(msg)), offered_qos_yaml([publisher_qos(topics, topic)])
        )
    w.write(topic, serialize_message(msg), log_ns)


def write_tick(w: McapEpisodeWriter, topics: Topics, k: int) -> None:
    """Six images (pixel [0, 0] = k), odometry and the clock of tick k."""
    s = T0 + k * DT
    for cam in RIG.cameras:
        img = np.full((16, 32, 3), 40, dtype=np.uint8)
        img[0, 0, 0] = k
        write_msg(w, topics, topics.image(cam.name), codecs.image_to_msg(img, s, cam.frame_id), s)
    write_msg(
        w, topics, topics.odometry, codecs.ego_to_odometry(EgoState(s, 0.5 * k, 0, 0, 5, 0)), s
    )
    write_msg(w, topics, topics.clock, codecs.clock_msg(s), s)


def write_recording(path: Path, ticks: int = 24, chunk_size: int = 8 * 1024) -> None:
    """A file the way `record` writes one: metadata at start, chunks, metadata at close."""
    t = Topics()
    w = McapEpisodeWriter(path, chunk_size=chunk_size)
    w.add_metadata(EPISODE_METADATA_NAME, {**INFO.to_metadata(), 'stage': 'start'})
    write_msg(w, t, t.camera_rig, codecs.rig_to_msg(RIG, T0), T0)
    for k in range(ticks):
        write_tick(w, t, k)
    closing = EpisodeInfo(
        source=INFO.source,
        scene_id=INFO.scene_id,
        seed=INFO.seed,
        rig=RIG,
        anchor_grid=DEFAULT_ANCHOR_GRID,
        sim_config=INFO.sim_config,
    )
    w.add_metadata(EPISODE_METADATA_NAME, {**closing.to_metadata(), 'stage': 'close'})
    w.close()


def layout(path: Path) -> tuple[list[tuple[int, int]], list[tuple[int, str]], int]:
    """Oracle from the complete file: (end byte, messages) of every chunk, (end byte,
    stage) of every episode metadata record, in file order, and where the data ends."""
    from mcap.records import Chunk, DataEnd, Message, Metadata
    from mcap.stream_reader import StreamReader, breakup_chunk

    chunks, metas = [], []
    with open(path, 'rb') as f:
        counted = CountingFile(f)
        for rec in StreamReader(counted, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                n = sum(isinstance(r, Message) for r in breakup_chunk(rec))
                chunks.append((counted.count, n))
            elif isinstance(rec, Metadata) and rec.name == EPISODE_METADATA_NAME:
                metas.append((counted.count, rec.metadata['stage']))
            elif isinstance(rec, DataEnd):
                return chunks, metas, counted.count
    raise AssertionError(f'{path} has no DataEnd record')


def open_with_third_party_readers(path: Path) -> int:
    """Read every message with mcap, the mcap_ros2 decoder and rosbags; their count."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        n_mcap = sum(1 for _ in reader.iter_messages())
        n_decoded = sum(1 for _ in reader.iter_decoded_messages())
        assert n_mcap == n_decoded == summary.statistics.message_count
    with AnyReader([path]) as bag:
        n_rosbags = 0
        for conn, _, raw in bag.messages():
            bag.deserialize(raw, conn.msgtype)
            n_rosbags += 1
    assert n_rosbags == n_mcap
    return n_mcap


def test_chunks_close_by_age_and_by_size(tmp_path: Path) -> None:
    """A chunk reaches the disk (readable after a crash) once it is max_chunk_age_s old,
    when written to or polled, or once it holds chunk_size bytes."""
    t, clock = Topics(), FakeClock()
    path = tmp_path / 'open.mcap'
    w = McapEpisodeWriter(path, chunk_size=1 << 30, max_chunk_age_s=1.0, clock=clock)

    def on_disk() -> int:
        return sum(1 for _ in iter_messages(path, on_error='stop', decode=False))

    for k in range(3):
        clock.now_s = 0.3 * k
        write_msg(w, t, t.clock, codecs.clock_msg(T0 + k), T0 + k)
    assert on_disk() == 0 and w.chunk_count == 0  # the open chunk is 0.6 s old
    clock.now_s = 1.0
    write_msg(w, t, t.clock, codecs.clock_msg(T0 + 3), T0 + 3)
    assert on_disk() == 4 and w.chunk_count == 1
    write_msg(w, t, t.clock, codecs.clock_msg(T0 + 4), T0 + 4)
    assert not w.flush_if_stale() and on_disk() == 4
    clock.now_s = 2.5  # no message comes: the recorder's timer polls
    assert w.flush_if_stale() and on_disk() == 5
    assert not w.flush_if_stale()  # nothing open
    w.close()

    img = codecs.image_to_msg(np.zeros((10, 20, 3), np.uint8), T0, 'f')
    record_bytes = len(serialize_message(img)) + MESSAGE_RECORD_OVERHEAD
    sized = McapEpisodeWriter(
        tmp_path / 'sized.mcap', chunk_size=4 * record_bytes - 1, max_chunk_age_s=None, clock=clock
    )
    for k in range(6):  # a chunk closes at its 4th message
        write_msg(sized, t, t.image('front'), img, T0 + k)
    assert sized.chunk_count == 1
    assert sum(1 for _ in iter_messages(sized.path, on_error='stop', decode=False)) == 4
    sized.close()
    with pytest.raises(ValueError, match='max_chunk_age_s must be > 0'):
        McapEpisodeWriter(tmp_path / 'bad.mcap', max_chunk_age_s=0.0)


def test_truncated_at_many_offsets_recovers_every_complete_chunk(tmp_path: Path) -> None:
    full = tmp_path / 'full.mcap'
    write_recording(full)
    chunks, metas, data_end = layout(full)
    assert len(chunks) >= 5 and [s for _, s in metas] == ['start', 'close']
    data = full.read_bytes()
    originals = [raw.msg for raw in iter_messages(full, decode=False)]
    rng = np.random.default_rng(3)
    boundaries = [end for end, _ in chunks]
    cuts = sorted(
        {
            *boundaries,
            *(b - 1 for b in boundaries),
            *(b + 7 for b in boundaries),
            metas[0][0],
            metas[0][0] - 1,
            data_end - 1,
            data_end,
            len(data) - 1,
            *rng.integers(metas[0][0], len(data), 12).tolist(),
        }
    )
    for cut in cuts:
        src = tmp_path / f'cut_{cut}.mcap'
        src.write_bytes(data[:cut])
        out = tmp_path / f'fixed_{cut}.mcap'
        if cut < metas[0][0]:  # not even the start metadata is complete
            with pytest.raises(EpisodeReadError, match=src.name):
                read_episode_info(src)
        else:
            info = read_episode_info(src)
            assert (info.source, info.scene_id, info.seed, info.sim_config) == (
                'test',
                'straight_3lane',
                11,
                {'dt_s': 0.1},
            )
        report = reindex(src, out)
        expected = sum(n for end, n in chunks if end <= cut)
        stages = [s for end, s in metas if end <= cut]
        assert report.messages == expected, cut
        assert report.episode_metadata == bool(stages)
        assert report.episode_metadata_stage == (stages[-1] if stages else '')
        assert report.file_size == cut and 0 <= report.bytes_lost <= cut
        assert report.complete == (cut >= data_end)  # only the summary was cut
        recovered = [raw.msg for raw in iter_messages(out, decode=False)]
        assert recovered == originals[:expected], cut  # the same bytes, in order
        if stages:
            assert read_episode_info(out).seed == 11
            rig = read_episode_info(out).rig
            # The rig: from the closing record, or (a recording killed before it) from the
            # recovered CameraRig message, as the recorder would have written it.
            assert (rig is not None) == (stages[-1] == 'close' or expected > 0), cut
            assert rig is None or rig.digest() == RIG.digest()
    mid = tmp_path / f'fixed_{boundaries[len(boundaries) // 2]}.mcap'
    assert open_with_third_party_readers(mid) == sum(n for _, n in chunks[: len(chunks) // 2 + 1])


def test_a_killed_recording_across_a_reset_reindexes_with_its_rig_and_episode_0(
    tmp_path: Path,
) -> None:
    """What `record` leaves when killed beside a lockstep sim that was reset before its
    first observation reached the recorder: the start metadata (no rig), the latched rig and
    route twice with the same stamp (the start-up episode and the reset), then frames. The
    reindexed file's metadata has the rig the recorder would have added, and its frames are
    episode 0 (the start-up episode has no frame, so no number)."""
    t = Topics()
    raw = tmp_path / 'killed.mcap'
    w = McapEpisodeWriter(raw, chunk_size=4 * 1024)
    w.add_metadata(EPISODE_METADATA_NAME, {**INFO.to_metadata(), 'stage': 'start'})
    route = codecs.route_to_path(Route(T0, np.array([[0.0, 0.0], [100.0, 0.0]])))
    for _ in range(2):  # the start-up episode's latched messages, then the reset's
        write_msg(w, t, t.camera_rig, codecs.rig_to_msg(RIG, T0), T0)
        write_msg(w, t, t.route, route, T0)
    for k in range(12):
        write_tick(w, t, k)
    w.flush()  # what the age limit does: the chunks reach the disk; never closed (killed)
    fixed = reindex(raw, tmp_path / 'fixed.mcap').output
    info = read_episode_info(fixed)
    assert info.rig is not None and info.rig.digest() == RIG.digest()
    assert info.anchor_grid is None  # no action was recorded: nothing to say about it
    frames = list(EpisodeReader(fixed))
    assert frames and {f.episode_index for f in frames} == {0}
    assert frames[0].rig.digest() == RIG.digest()


def test_corrupt_chunk_stops_the_copy_there(tmp_path: Path) -> None:
    full = tmp_path / 'full.mcap'
    write_recording(full)
    chunks, _, _ = layout(full)
    data = bytearray(full.read_bytes())
    at = chunks[2][0] - 100  # inside the third chunk's compressed data
    data[at : at + 16] = b'\xa5' * 16
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(data))
    report = reindex(bad)
    assert report.messages == sum(n for _, n in chunks[:2])
    assert 'corrupt record' in report.damage and report.bytes_lost > 0
    assert report.episode_metadata_stage == 'start'
    assert open_with_third_party_readers(report.output) == report.messages


def test_reader_and_reindex_accept_and_refuse_the_same_damage(tmp_path: Path) -> None:
    """One record scan (`mcap_scan.scan_records`) under both: a damaged data section stops
    the episode reader and the recovery at the same record, for the same reason, with the
    same messages read before it; an intact file passes both."""
    import struct

    from gsdrive_msgs_py.core.mcap_scan import RECORD_SIZE_LIMIT

    full = tmp_path / 'full.mcap'
    write_recording(full)
    chunks, _, _ = layout(full)
    data = full.read_bytes()
    at = chunks[1][0]  # the record after the second chunk: opcode, then its length
    oversized = bytearray(data)
    oversized[at + 1 : at + 9] = struct.pack('<Q', 2 * RECORD_SIZE_LIMIT)
    corrupt = bytearray(data)
    corrupt[chunks[2][0] - 100 : chunks[2][0] - 84] = b'\xa5' * 16
    cases = {
        'intact': data,
        'oversized_record': bytes(oversized),
        'corrupt_chunk': bytes(corrupt),
        'not_mcap': b'not an MCAP at all' * 10,
        **{f'cut_{cut}': data[:cut] for cut in (chunks[2][0], chunks[2][0] - 5, 20)},
    }
    for name, content in cases.items():
        src = tmp_path / f'{name}.mcap'
        src.write_bytes(content)
        try:
            read, reader_error = len(list(iter_messages(src, decode=False))), ''
        except EpisodeReadError as exc:
            read, reader_error = exc.messages_read, str(exc)
        try:
            report = reindex(src, tmp_path / f'{name}.out.mcap')
            recovered, damage = report.messages, report.damage
        except ReindexError as exc:
            recovered, damage = 0, str(exc)
        assert bool(reader_error) == bool(damage), (name, reader_error, damage)
        assert read == recovered, name
        if name == 'oversized_record':  # both refuse the length, neither tries to read it
            assert 'RecordLengthLimitExceeded' in reader_error, reader_error
            assert damage.startswith('corrupt record (RecordLengthLimitExceeded'), damage
            assert recovered == sum(n for _, n in chunks[:2])


def test_reindex_keeps_channels_and_metadata(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    full = tmp_path / 'full.mcap'
    write_recording(full, ticks=6)
    report = reindex(full, tmp_path / 'copy.mcap')
    assert report.complete and report.bytes_lost == 0
    with open(full, 'rb') as a, open(report.output, 'rb') as b:
        sa, sb = make_reader(a).get_summary(), make_reader(b).get_summary()
        metas_b = [dict(m.metadata) for m in make_reader(b).iter_metadata()]
    key = {
        c.topic: (c.message_encoding, c.metadata, sa.schemas[c.schema_id].data)
        for c in sa.channels.values()
    }
    assert key == {
        c.topic: (c.message_encoding, c.metadata, sb.schemas[c.schema_id].data)
        for c in sb.channels.values()
    }
    assert all('offered_qos_profiles' in c.metadata for c in sb.channels.values())
    assert [m['stage'] for m in metas_b] == ['close']  # the last record of the name
    assert report.messages == sa.statistics.message_count == sb.statistics.message_count


def test_reindex_refuses_to_overwrite_and_rejects_non_mcap(tmp_path: Path) -> None:
    src = tmp_path / 'killed.mcap'
    write_recording(src, ticks=4)
    src.write_bytes(src.read_bytes()[:-200])
    taken = tmp_path / 'taken.mcap'
    taken.write_bytes(b'keep me')
    with pytest.raises(ReindexError, match='exists.*--overwrite'):
        reindex(src, taken)
    assert taken.read_bytes() == b'keep me'
    assert reindex(src, taken, overwrite=True).messages > 0
    with pytest.raises(ReindexError, match='is the input'):
        reindex(src, src, overwrite=True)
    assert default_output(src) == tmp_path / 'killed.reindexed.mcap'
    assert reindex(src).output == default_output(src) and default_output(src).is_file()
    junk = tmp_path / 'notes.mcap'
    junk.write_bytes(b'these are not the bytes of an MCAP file' * 10)
    with pytest.raises(ReindexError, match='notes.mcap is not an MCAP file'):
        reindex(junk, tmp_path / 'junk_out.mcap')
    assert not (tmp_path / 'junk_out.mcap').exists()
    assert not list(tmp_path.glob('*.partial'))
    with pytest.raises(FileNotFoundError, match='no input file'):
        reindex(tmp_path / 'missing.mcap')


def test_reindex_command_line(tmp_path: Path) -> None:
    """The installed `reindex` executable: --help, a clear error (no traceback), a report."""
    exe = str(executable('gsdrive_msgs_py', 'reindex'))

    def run(*args: object) -> subprocess.CompletedProcess:
        return subprocess.run([exe, *map(str, args)], capture_output=True, text=True, timeout=60)

    usage = run('--help')
    assert usage.returncode == 0 and '--overwrite' in usage.stdout and 'usage' in usage.stdout
    junk = tmp_path / 'junk.mcap'
    junk.write_bytes(b'\x00' * 100)
    bad = run(junk)
    assert bad.returncode == 2 and 'not an MCAP file' in bad.stderr
    assert 'Traceback' not in bad.stderr + bad.stdout
    src = tmp_path / 'killed.mcap'
    write_recording(src, ticks=6)
    chunks, _, _ = layout(src)
    src.write_bytes(src.read_bytes()[: chunks[1][0] + 5])  # 5 bytes of the third chunk
    ok = run(src, tmp_path / 'fixed.mcap')
    assert ok.returncode == 0, ok.stderr
    assert f'messages: {sum(n for _, n in chunks[:2])} on' in ok.stdout
    assert 'the file ends inside a record' in ok.stdout and '5 bytes lost' in ok.stdout
    assert f'{EPISODE_METADATA_NAME} metadata: found' in ok.stdout
    again = run(src, tmp_path / 'fixed.mcap')
    assert again.returncode == 2 and 'exists' in again.stderr and 'Traceback' not in again.stderr
    assert run(src, tmp_path / 'fixed.mcap', '--overwrite').returncode == 0


def _ticks(text: str) -> list[int]:
    return [int(k) for k in re.findall(r'tick (\d+)', text)]


def _front_ticks(path: Path, topic: str) -> list[int]:
    out = []
    for raw in iter_messages(path, {topic}):
        d = np.asarray(raw.msg.data)
        out.append(int(d[0]) + 256 * int(d[1]))
    return out


@pytest.mark.ros
def test_sigkilled_recorder_loses_only_the_last_chunk(spawn, tmp_path: Path) -> None:
    ns, rate_hz, max_age_s = '/killed', 20.0, 0.5
    slack_s = 1.0  # scheduling on a loaded machine, the timer period, a tick in flight
    raw = tmp_path / 'killed.mcap'
    pub = spawn(
        [
            sys.executable,
            HELPERS / 'sensor_publisher.py',
            '--namespace',
            ns,
            '--rate',
            str(rate_hz),
        ],
        name='pub',
    )
    pub.wait_for_output('publisher ready')
    # A huge chunk size: only the chunk age brings data to the disk before the kill.
    rec = spawn(
        [
            executable('gsdrive_msgs_py', 'record'),
            '--ros-args',
            '-p',
            f'output:={raw}',
            '-r',
            f'__ns:={ns}',
            '-p',
            'source:=test',
            '-p',
            'seed:=9',
            '-p',
            'scene_id:=kill_scene',
            '-p',
            'sim_config_json:=\'{"rate_hz": 20}\'',
            '-p',
            f'max_chunk_age_s:={max_age_s}',
            '-p',
            'chunk_size_bytes:=268435456',
        ],
        name='rec',
    )
    rec.wait_for_output(f'recording {ns}/camera/front/image_raw')
    rec.wait_for_output(f'recording {ns}/camera/back_right/image_raw')
    rec.wait_for_output(f'recording {ns}/ego/odom')
    start = len(_ticks(pub.output()))
    wait_until(lambda: len(_ticks(pub.output())) >= start + 60, 40, 'ticks')
    published = _ticks(pub.output())[-1]
    killed_ns = time.time_ns()
    assert rec.stop(signal.SIGKILL) == -signal.SIGKILL
    assert pub.stop() == 0
    assert 'finished' not in rec.output()

    # The raw file: no summary, but its metadata (written at start) is readable.
    info = read_episode_info(raw)
    assert (info.source, info.scene_id, info.seed, info.sim_config) == (
        'test',
        'kill_scene',
        9,
        {'rate_hz': 20},
    )

    fixed = tmp_path / 'fixed.mcap'
    report = reindex(raw, fixed)
    assert not report.complete and report.episode_metadata
    assert report.episode_metadata_stage == 'start'
    assert open_with_third_party_readers(fixed) == report.messages > 0
    assert read_episode_info(fixed).sim_config == {'rate_hz': 20}

    t = Topics(ns)
    front = _front_ticks(fixed, t.image('front'))
    assert front == list(range(front[0], front[-1] + 1)), 'no gaps in what was recovered'
    # Loss bounded in time: what was received more than ~max_chunk_age_s before the kill
    # is on disk.
    lost_s = (killed_ns - report.last_log_ns) / 1e9
    assert lost_s <= max_age_s + slack_s, f'{lost_s:.2f} s lost'
    assert front[-1] >= published - (max_age_s + slack_s) * rate_hz, (front[-1], published)
    frames = list(EpisodeReader(fixed, topics=t))
    assert len(frames) >= len(front) - 2 and frames[-1].ego is not None
