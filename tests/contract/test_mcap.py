"""Episode MCAPs: written in-process, read back as frames and by third-party readers;
truncated and corrupt files give a clear error and keep their readable part."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from rclpy.qos import QoSProfile

from gsdrive_msgs_py.core import (
    DEFAULT_ANCHOR_GRID,
    AnchorAction,
    Detections,
    EgoState,
    Route,
    Topics,
    nuscenes_rig,
)
from gsdrive_msgs_py.core.episode import (
    EpisodeReader,
    EpisodeReadError,
    iter_messages,
    read_episode_info,
    split_msgdef,
)
from gsdrive_msgs_py.core.mcap_io import EPISODE_METADATA_NAME, EpisodeInfo, McapEpisodeWriter
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.episode_writer import RosEpisodeWriter
from gsdrive_msgs_py.ros.qos import qos_from_yaml

T0 = 1_000_000_000
DT = 500_000_000
RIG = nuscenes_rig(64, 32)


def smooth_image(k: int, cam: int) -> np.ndarray:
    """A compressible but unique image per (tick, camera)."""
    y, x = np.mgrid[0:32, 0:64]
    return np.stack(
        [(x * 4 + k) % 256, (y * 8 + cam * 40) % 256, (x + y + 7 * k) % 256], axis=-1
    ).astype(np.uint8)


def lidar_points(k: int) -> np.ndarray:  # [k + 2, 3]
    return np.column_stack([np.arange(k + 2), np.full(k + 2, k), np.ones(k + 2)]).astype(
        np.float32
    )


def write_episode(path: Path, ticks: int = 8, with_actions: bool = True) -> EpisodeInfo:
    info = EpisodeInfo(
        source='sim',
        scene_id='straight_3lane',
        seed=42,
        rig=RIG,
        anchor_grid=DEFAULT_ANCHOR_GRID,
        sim_config={'dt_s': 0.5},
    )
    with RosEpisodeWriter(path, info, chunk_size=32 * 1024) as w:
        w.write_static(RIG, Route(T0, np.array([[0.0, 0.0], [50.0, 0.0], [80.0, 10.0]])), T0)
        for k in range(ticks):
            s = T0 + k * DT
            imgs = {c: smooth_image(k, i) for i, c in enumerate(RIG.names)}
            dets = Detections(
                s,
                center_m=[[10.0 - k, 3.5, 0.8]],
                size_m=[[4.5, 1.9, 1.6]],
                yaw_rad=[0.0],
                velocity_mps=[[2.0, 0, 0]],
                category=['car'],
                track_id=[3],
                score=[1.0],
            )
            w.write_observation(s, RIG, imgs, EgoState(s, 2.0 * k, 0.0, 0.0, 4.0, 0.0), dets)
            w.write_points(s, lidar_points(k))
            if with_actions:
                act = AnchorAction.from_indices(DEFAULT_ANCHOR_GRID, 4, k % 9, s)
                w.write_msg(w.topics.action, codecs.action_to_msg(act), s + 50_000_000)
    return info


@pytest.fixture(scope='module')
def episode(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp('ep') / 'episode.mcap'
    write_episode(path)
    return path


def test_frames_read_back_exactly(episode: Path) -> None:
    reader = EpisodeReader(episode)
    frames = list(reader)
    assert len(frames) == 8 and reader.frames_dropped == 0
    for k, f in enumerate(frames):
        assert f.stamp_ns == T0 + k * DT
        assert set(f.images) == set(RIG.names)
        for i, c in enumerate(RIG.names):
            assert np.array_equal(f.images[c], smooth_image(k, i))
            assert f.intrinsics[c] == RIG[c].intrinsics
        assert f.ego.x_m == 2.0 * k and f.ego.stamp_ns == f.stamp_ns
        assert len(f.detections) == 1 and f.detections.center_m[0, 0] == 10.0 - k
        assert f.action.index_y == k % 9 and f.action.stamp_ns == f.stamp_ns
        assert f.rig.digest() == RIG.digest() and f.route.points_xy.shape == (3, 2)
        assert np.array_equal(f.points, lidar_points(k))
    info = reader.info
    assert (info.source, info.scene_id, info.seed) == ('sim', 'straight_3lane', 42)
    assert info.rig == RIG and info.anchor_grid == DEFAULT_ANCHOR_GRID
    assert info.sim_config == {'dt_s': 0.5}


def test_third_party_readers(episode: Path) -> None:
    from mcap_ros2.reader import read_ros2_messages
    from rosbags.highlevel import AnyReader

    expected = sum(1 for _ in iter_messages(episode))
    with AnyReader([episode]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        n = 0
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            n += 1
            if conn.msgtype == 'gsdrive_interfaces/msg/AgentDetectionArray':
                assert msg.detections[0].category == 'car'
    assert n == expected
    assert topics['/tf_static'] == topics['/tf'] == 'tf2_msgs/msg/TFMessage'
    assert topics['/gsdrive/camera/rig'] == 'gsdrive_interfaces/msg/CameraRig'
    names = [m.channel.topic for m in read_ros2_messages(str(episode))]
    assert len(names) == expected


def test_schemas_channels_and_metadata(episode: Path) -> None:
    from mcap.reader import make_reader

    with open(episode, 'rb') as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
    assert header.profile == 'ros2'
    assert summary.statistics.message_count == sum(1 for _ in iter_messages(episode))
    assert {c.compression for c in summary.chunk_indexes} == {'zstd'}
    schemas = {s.name: s for s in summary.schemas.values()}
    assert all(s.encoding == 'ros2msg' for s in schemas.values())
    text = schemas['gsdrive_interfaces/msg/AgentDetectionArray'].data.decode()
    parts = dict(split_msgdef('gsdrive_interfaces/msg/AgentDetectionArray', text))
    assert 'gsdrive_interfaces/msg/AgentDetection' in parts
    assert 'float64 yaw_rad' in parts['gsdrive_interfaces/msg/AgentDetection']
    assert 'std_msgs/msg/Header' in parts and 'builtin_interfaces/msg/Time' in parts
    for ch in summary.channels.values():
        assert ch.message_encoding == 'cdr'
        assert ch.metadata['topic_type_hash'].startswith('RIHS01_')
        profiles = yaml.safe_load(ch.metadata['offered_qos_profiles'])
        assert profiles and 'reliability' in profiles[0]
        qos = qos_from_yaml(ch.metadata['offered_qos_profiles'])[0]
        if ch.topic in ('/gsdrive/camera/rig', '/gsdrive/route', '/tf_static'):
            assert qos.durability.name == 'TRANSIENT_LOCAL'
        if ch.topic.endswith('image_raw'):
            assert qos.depth == 2 and qos.reliability.name == 'RELIABLE'
    assert read_episode_info(episode).seed == 42


def test_truncated_file_error_keeps_readable_part(episode: Path, tmp_path: Path) -> None:
    data = episode.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[: int(len(data) * 0.6)])
    reader = EpisodeReader(cut)
    frames = []
    with pytest.raises(EpisodeReadError) as err:
        for f in reader:
            frames.append(f)
    e = err.value
    assert str(cut) in str(e) and 'readable up to log time' in str(e)
    assert 0 < e.messages_read and 0 < e.byte_offset <= e.file_size == len(data) * 6 // 10
    assert frames, 'frames before the damage are yielded'
    for k, f in enumerate(frames):
        assert np.array_equal(f.images['front'], smooth_image(k, 0))
    # The same file in 'stop' mode just ends after the readable part.
    assert len(list(EpisodeReader(cut, on_error='stop'))) >= len(frames)
    # The writer puts the metadata first too, so the cut file still says what it holds;
    # one cut before that record cannot.
    assert read_episode_info(cut).seed == 42
    head = tmp_path / 'head.mcap'  # only the magic and part of the header
    head.write_bytes(data[:40])
    with pytest.raises(EpisodeReadError, match='head.mcap'):
        read_episode_info(head)


def test_corrupt_bytes_and_garbage(episode: Path, tmp_path: Path) -> None:
    data = bytearray(episode.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = b'\xff' * 64
    bad = tmp_path / 'corrupt.mcap'
    bad.write_bytes(bytes(data))
    with pytest.raises(EpisodeReadError, match='corrupt.mcap'):
        for _ in iter_messages(bad):
            pass
    junk = tmp_path / 'junk.mcap'
    junk.write_bytes(b'not an mcap at all')
    with pytest.raises(EpisodeReadError, match='junk.mcap.*no message'):
        list(EpisodeReader(junk))
    with pytest.raises(FileNotFoundError, match='no episode file'):
        list(EpisodeReader(tmp_path / 'missing.mcap'))


def test_missing_camera_frames_are_dropped(tmp_path: Path) -> None:
    path = tmp_path / 'partial.mcap'
    info = EpisodeInfo(source='test')
    with RosEpisodeWriter(path, info) as w:
        for k in range(3):
            s = T0 + k * DT
            for i, cam in enumerate(RIG.cameras):
                if k == 1 and cam.name == 'back':
                    continue
                w.write_msg(
                    w.topics.image(cam.name),
                    codecs.image_to_msg(smooth_image(k, i), s, cam.frame_id),
                    s,
                )
    reader = EpisodeReader(path)
    assert [f.stamp_ns for f in reader] == [T0, T0 + 2 * DT] and reader.frames_dropped == 1
    frames = list(EpisodeReader(path, require_all_cameras=False))
    assert len(frames) == 3 and 'back' not in frames[1].images
    assert frames[0].ego is None and len(frames[0].detections) == 0


def test_stamps_within_tolerance_group_into_one_frame(tmp_path: Path) -> None:
    """Real cameras are not triggered together: stamps a few ms apart form one frame."""
    path = tmp_path / 'jitter.mcap'
    with RosEpisodeWriter(path, EpisodeInfo(source='test')) as w:
        for k in range(4):
            for i, cam in enumerate(RIG.cameras):
                s = T0 + k * 100_000_000 + i * 3_000_000
                w.write_msg(
                    w.topics.image(cam.name),
                    codecs.image_to_msg(smooth_image(k, i), s, cam.frame_id),
                    s,
                )
    frames = list(EpisodeReader(path, tolerance_ns=20_000_000, window_ns=50_000_000))
    assert len(frames) == 4
    assert all(
        np.array_equal(f.images['back_right'], smooth_image(k, 5)) for k, f in enumerate(frames)
    )


EPISODE_Y_M = (0.0, 50.0)  # ego y of each episode of a two-episode file


def episode_tick(topics, e: int, k: int) -> list[tuple[str, object]]:
    """(topic, message) of tick k of episode e: the stamps restart with every episode."""
    s = T0 + k * DT
    out: list[tuple[str, object]] = []
    for i, cam in enumerate(RIG.cameras):
        out.append(
            (
                topics.image(cam.name),
                codecs.image_to_msg(smooth_image(k + 10 * e, i), s, cam.frame_id),
            )
        )
        out.append(
            (
                topics.camera_info(cam.name),
                codecs.camera_info_to_msg(cam.intrinsics, s, cam.frame_id),
            )
        )
    dets = Detections(
        s,
        center_m=[[10.0 + 100 * e - k, 3.5, 0.8]],
        size_m=[[4.5, 1.9, 1.6]],
        yaw_rad=[0.0],
        velocity_mps=[[2.0, 0, 0]],
        category=['car'],
        track_id=[3],
        score=[1.0],
    )
    out.append((topics.detections, codecs.detections_to_msg(dets)))
    out.append(
        (
            topics.odometry,
            codecs.ego_to_odometry(EgoState(s, 2.0 * k, EPISODE_Y_M[e], 0.0, 4.0, 0.0)),
        )
    )
    act = AnchorAction.from_indices(DEFAULT_ANCHOR_GRID, 4 + e, k % 9, s)
    out.append((topics.action, codecs.action_to_msg(act)))
    return out


def episode_route(e: int) -> Route:
    return Route(T0, np.array([[0.0, EPISODE_Y_M[e]], [50.0 + 10 * e, EPISODE_Y_M[e]]]))


def write_two_episodes(path: Path, ticks: tuple[int, int], live: bool) -> None:
    """Two episodes in one file, the second's stamps starting again at T0.

    live: as `record` writes a recording across `sim/reset` (log time runs on; at the
    boundary the topics interleave: the second episode's rig, route and first messages
    arrive before the first episode's last 'back' image). Else as an in-process writer
    would (log time = stamp, so it restarts too).
    """
    with RosEpisodeWriter(path, EpisodeInfo(source='live')) as w:
        t = w.topics
        if not live:
            for e, n in enumerate(ticks):
                w.write_static(RIG, episode_route(e), T0)
                for k in range(n):
                    for topic, msg in episode_tick(t, e, k):
                        w.write_msg(topic, msg, T0 + k * DT)
            return
        seq: list[tuple[str, object]] = []
        for e, n in enumerate(ticks):
            static = [
                (t.camera_rig, codecs.rig_to_msg(RIG, T0)),
                (t.route, codecs.route_to_path(episode_route(e))),
            ]
            for k in range(n):
                tick = episode_tick(t, e, k)
                if e == 1 and k == 0:  # the reset overtakes the last image of episode 0
                    late = [m for m in seq[-len(tick) :] if '/back/' in m[0]]
                    seq = [m for m in seq if all(m is not x for x in late)]
                    seq += static + tick[:2] + [m for m in tick if m[0] == t.odometry]
                    seq += late + [m for m in tick[2:] if m[0] != t.odometry]
                else:
                    seq += (static if k == 0 else []) + tick
        for i, (topic, msg) in enumerate(seq):
            w.write_msg(topic, msg, 100 * 10**9 + i * 10_000_000)  # 10 ms apart


@pytest.mark.parametrize('live', [True, False], ids=['live', 'in_process'])
def test_two_episode_file_is_split_where_the_stamps_restart(tmp_path: Path, live: bool) -> None:
    path = tmp_path / 'two.mcap'
    ticks = (6, 5)
    write_two_episodes(path, ticks, live)
    reader = EpisodeReader(path)
    frames = list(reader)
    assert reader.episodes == 2 and reader.frames_dropped == 0
    assert [(f.episode_index, (f.stamp_ns - T0) // DT) for f in frames] == [
        (e, k) for e, n in enumerate(ticks) for k in range(n)
    ]
    for f in frames:
        e, k = f.episode_index, (f.stamp_ns - T0) // DT
        assert f.ego.y_m == EPISODE_Y_M[e] and f.ego.x_m == 2.0 * k, (e, k)
        assert f.detections.center_m[0, 0] == 10.0 + 100 * e - k
        assert (f.action.index_x, f.action.index_y) == (4 + e, k % 9)
        assert f.route.points_xy[-1, 0] == 50.0 + 10 * e
        for i, c in enumerate(RIG.names):
            assert np.array_equal(f.images[c], smooth_image(k + 10 * e, i)), (e, k, c)
        assert f.rig.digest() == RIG.digest() and f.intrinsics['back'] == RIG['back'].intrinsics


def test_republished_images_are_one_frame(tmp_path: Path) -> None:
    """The lockstep sim republishes an unanswered observation with the same stamp: that is
    neither a new frame nor a new episode."""
    path = tmp_path / 'republished.mcap'
    with RosEpisodeWriter(path, EpisodeInfo(source='test')) as w:
        log_ns = T0
        for k in (0, 1, 1, 1, 2):
            for topic, msg in episode_tick(w.topics, 0, k):
                w.write_msg(topic, msg, log_ns)
            log_ns += DT
    reader = EpisodeReader(path)
    frames = list(reader)
    assert [(f.episode_index, f.stamp_ns) for f in frames] == [(0, T0 + k * DT) for k in range(3)]
    assert reader.images_repeated == 2 * len(RIG.cameras) and reader.episodes == 1


@pytest.mark.parametrize('late', ['cameras', 'odometry'])
def test_a_recorder_stall_inside_a_frame_loses_nothing(tmp_path: Path, late: str) -> None:
    """A loaded recorder logs part of a frame 0.7 s late (log time): the last three
    cameras, or the odometry (after the policy's action). The frame still has every camera
    and its odometry: the streams have not moved past its stamp yet."""
    path = tmp_path / 'stalled.mcap'
    with RosEpisodeWriter(path, EpisodeInfo(source='test')) as w:
        log_ns = T0
        for k in range(4):
            act = AnchorAction.from_indices(DEFAULT_ANCHOR_GRID, 4, k % 9, T0 + k * DT)
            msgs = episode_tick(w.topics, 0, k) + [(w.topics.action, codecs.action_to_msg(act))]
            if k in (1, 2):
                if late == 'cameras':
                    third = [t for t, _ in msgs].index(w.topics.image(RIG.names[2]))
                    on_time, delayed = msgs[: third + 1], msgs[third + 1 :]
                else:
                    on_time = [m for m in msgs if m[0] != w.topics.odometry]
                    delayed = [on_time.pop(), *[m for m in msgs if m[0] == w.topics.odometry]]
            else:
                on_time, delayed = msgs, []
            for i, (topic, msg) in enumerate(on_time + delayed):
                if i == len(on_time):
                    log_ns += 700_000_000
                w.write_msg(topic, msg, log_ns)
                log_ns += 1_000_000
            log_ns += 100_000_000
    reader = EpisodeReader(path)
    frames = list(reader)
    assert [f.stamp_ns for f in frames] == [T0 + k * DT for k in range(4)]
    assert reader.frames_dropped == 0
    for k, f in enumerate(frames):
        assert f.ego is not None and f.ego.stamp_ns == f.stamp_ns, k
        assert f.action is not None and f.action.index_y == k % 9, k
        assert len(f.detections) == 1 and set(f.images) == set(RIG.names), k


def test_a_stream_that_stops_does_not_lose_later_frames(tmp_path: Path) -> None:
    """Odometry stops after tick 1 (its node left): the frames after it wait for it at most
    `window_ns` of log time and then come without it, in order."""
    path = tmp_path / 'stopped.mcap'
    with RosEpisodeWriter(path, EpisodeInfo(source='test')) as w:
        for k in range(6):
            for topic, msg in episode_tick(w.topics, 0, k):
                if topic != w.topics.odometry or k <= 1:
                    w.write_msg(topic, msg, T0 + k * DT)
    frames = list(EpisodeReader(path, window_ns=600_000_000))
    assert [f.stamp_ns for f in frames] == [T0 + k * DT for k in range(6)]
    assert [f.ego is not None for f in frames] == [True, True, False, False, False, False]
    assert all(len(f.detections) == 1 for f in frames)


def test_metadata_written_at_start_and_close_reads_the_last(tmp_path: Path) -> None:
    """`record` writes the episode metadata twice; readers take the last complete one."""
    from rclpy.serialization import serialize_message

    from gsdrive_msgs_py.ros.qos import offered_qos_yaml
    from gsdrive_msgs_py.ros.typesupport import typename_of

    path = tmp_path / 'twice.mcap'
    with McapEpisodeWriter(path) as w:
        w.add_metadata(EPISODE_METADATA_NAME, EpisodeInfo(source='live', seed=0).to_metadata())
        for topic, msg in episode_tick(Topics(), 0, 0):
            w.add_channel(topic, typename_of(type(msg)), offered_qos_yaml([QoSProfile(depth=1)]))
            w.write(topic, serialize_message(msg), T0)
        w.add_metadata(EPISODE_METADATA_NAME, EpisodeInfo(source='live', seed=1).to_metadata())
    assert read_episode_info(path).seed == 1
    reader = EpisodeReader(path)
    list(reader)
    assert reader.info.seed == 1


def test_point_clouds_outside_the_ego_frame_are_skipped(tmp_path: Path) -> None:
    path = tmp_path / 'lidar_frame.mcap'
    info = EpisodeInfo(
        source='sim', scene_id='x', seed=0, rig=RIG, anchor_grid=DEFAULT_ANCHOR_GRID, sim_config={}
    )
    with RosEpisodeWriter(path, info) as w:
        w.write_static(RIG, None, T0)
        for k in range(3):
            s = T0 + k * DT
            w.write_observation(
                s,
                RIG,
                {c: smooth_image(k, i) for i, c in enumerate(RIG.names)},
                EgoState(s, 0.0, 0.0, 0.0, 0.0, 0.0),
                None,
            )
            w.write_points(s, lidar_points(k), frame_id='lidar_top' if k == 1 else 'base_link')
    reader = EpisodeReader(path)
    frames = list(reader)
    assert [f.points is None for f in frames] == [False, True, False]
    assert reader.points_skipped == 1


def write_late_topic(
    path: Path, ticks: tuple[int, ...], late: str, start_tick: int, lag: bool
) -> None:
    """A live recording whose `late` camera topic is first recorded at `start_tick` of the
    first episode (its subscription matched late; `start_tick` = ticks[0] means at the
    first tick of the second episode, logged before every other topic's restart). `lag`:
    each of its images is logged after the next tick's other messages."""
    with RosEpisodeWriter(path, EpisodeInfo(source='live')) as w:
        t = w.topics
        seq: list[tuple[str, object]] = []
        held: list[tuple[str, object]] = []
        tick_no = 0
        for e, n in enumerate(ticks):
            for k in range(n):
                tick = episode_tick(t, e, k)
                mine = [m for m in tick if f'/{late}/' in m[0]]
                others = [m for m in tick if f'/{late}/' not in m[0]]
                seen = tick_no >= start_tick
                tick_no += 1
                if not seen:
                    seq += others
                elif lag:
                    seq += others + held
                    held = mine
                else:
                    seq += mine + others  # its images first, then the others (restart)
        seq += held
        for i, (topic, msg) in enumerate(seq):
            w.write_msg(topic, msg, 100 * 10**9 + i * 10_000_000)  # 10 ms apart


@pytest.mark.parametrize('require_all', [True, False], ids=['require_all', 'keep_partial'])
def test_a_topic_first_recorded_at_an_episode_boundary_joins_the_new_episode(
    tmp_path: Path, require_all: bool
) -> None:
    """The recorder's 'back' subscription matched while the first episode ran out: its
    first image is the second episode's, logged before any other topic restarted. Its
    images belong to the second episode (they were once attached to the first episode's
    frames of equal stamps, and every frame of the second was dropped for missing them)."""
    path = tmp_path / 'late.mcap'
    ticks = (4, 5)
    write_late_topic(path, ticks, 'back', start_tick=ticks[0], lag=False)
    reader = EpisodeReader(path, require_all_cameras=require_all)
    frames = list(reader)
    first = [(0, k) for k in range(ticks[0])]
    second = [(1, k) for k in range(ticks[1])]
    got = [(f.episode_index, (f.stamp_ns - T0) // DT) for f in frames]
    assert got == (second if require_all else first + second)
    assert reader.frames_dropped == (ticks[0] if require_all else 0)
    back = RIG.names.index('back')
    for f in frames:
        e, k = f.episode_index, (f.stamp_ns - T0) // DT
        assert ('back' in f.images) == (e == 1), (e, k)
        if e == 1:
            assert np.array_equal(f.images['back'], smooth_image(k + 10, back)), k
        assert f.ego.y_m == EPISODE_Y_M[e] and f.ego.x_m == 2.0 * k


def test_a_topic_that_starts_late_and_lags_stays_in_its_episode(tmp_path: Path) -> None:
    """A single episode whose 'front' camera is first recorded at tick 2, each image logged
    after the next tick's other messages: behind every other stream, but no restart comes,
    so after half the window its images join the frames of their own stamps."""
    path = tmp_path / 'lagging.mcap'
    write_late_topic(path, (9,), 'front', start_tick=2, lag=True)
    reader = EpisodeReader(path)
    frames = list(reader)
    assert [(f.episode_index, (f.stamp_ns - T0) // DT) for f in frames] == [
        (0, k) for k in range(2, 9)
    ]
    assert reader.frames_dropped == 2 and reader.episodes == 1
    front = RIG.names.index('front')
    for f in frames:
        k = (f.stamp_ns - T0) // DT
        assert np.array_equal(f.images['front'], smooth_image(k, front)), k
