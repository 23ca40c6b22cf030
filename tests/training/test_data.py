"""IL samples from episode MCAPs: expert futures, actions, resizing."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gsdrive_msgs_py.core import (
    DEFAULT_ANCHOR_GRID,
    AnchorAction,
    EgoState,
    Route,
    Topics,
    nuscenes_rig,
)
from gsdrive_msgs_py.core.mcap_io import EpisodeInfo
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.episode_writer import RosEpisodeWriter
from training.data import DatasetConfig, episode_samples, world_to_ego

T0, DT = 1_000_000_000, 500_000_000
R, W = 40.0, 0.1  # arc radius [m], yaw rate [rad/s]


def arc_ego(k: int) -> EgoState:
    t = k * 0.5
    return EgoState(
        T0 + k * DT, R * math.sin(W * t) + 3.0, R * (1 - math.cos(W * t)) - 2.0, W * t, R * W, W
    )


def write_arc(
    path: Path,
    ticks: int,
    skip: set[int] = frozenset(),
    actions: bool = True,
    topics: Topics | None = None,
    info: EpisodeInfo | None = None,
) -> None:
    rig = nuscenes_rig(64, 32)
    with RosEpisodeWriter(path, info or EpisodeInfo(source='test'), topics) as w:
        w.write_static(rig, Route(T0, np.array([[0.0, 0.0], [100.0, 0.0]])), T0)
        for k in range(ticks):
            if k in skip:
                continue
            s = T0 + k * DT
            imgs = {
                c: np.full((32, 64, 3), 10 * i + k, dtype=np.uint8)
                for i, c in enumerate(rig.names)
            }
            w.write_observation(s, rig, imgs, arc_ego(k), None)
            if actions:
                w.write_msg(
                    w.topics.action,
                    codecs.action_to_msg(
                        AnchorAction.from_indices(DEFAULT_ANCHOR_GRID, 5, k % 9, s)
                    ),
                    s,
                )


def test_future_trajectory_is_the_ego_frame_arc(tmp_path: Path) -> None:
    path = tmp_path / 'arc.mcap'
    write_arc(path, 12)
    samples = episode_samples(path, DatasetConfig(image_width=32, image_height=16))
    assert len(samples) == 12 - 6
    for k, s in enumerate(samples):
        assert s.stamp_ns == T0 + k * DT and s.action_xy == (5, k % 9)
        # Relative motion on a circle: the same in every ego frame.
        t = np.arange(1, 7) * 0.5
        expected = np.stack([R * np.sin(W * t), R * (1 - np.cos(W * t))], axis=-1)
        np.testing.assert_allclose(s.future_xy, expected, atol=1e-4)
        assert s.images['front'].shape == (16, 32, 3) and s.images['back'][0, 0, 0] == 30 + k
        assert s.intrinsics['front'].width == 32 and s.intrinsics['front'].fx == pytest.approx(
            nuscenes_rig(64, 32)['front'].intrinsics.fx / 2
        )
        assert s.rig is not None and len(s.detections) == 0


def test_gaps_drop_the_samples_that_need_them_and_actions_derive(tmp_path: Path) -> None:
    path = tmp_path / 'gap.mcap'
    write_arc(path, 14, skip={9}, actions=False)
    samples = episode_samples(path, DatasetConfig(image_width=0, image_height=0))
    # Frame k needs k+1..k+6: frames 3..8 need 9 (missing), 9 is missing, 8+ run out.
    assert [(s.stamp_ns - T0) // DT for s in samples] == [0, 1, 2]
    assert all(s.images == {} for s in samples)
    first = samples[0].future_xy[0]
    ix, iy = DEFAULT_ANCHOR_GRID.nearest(first[0], first[1])
    assert samples[0].action_xy == (int(ix), int(iy))


def test_world_to_ego_and_config_errors() -> None:
    ego = EgoState(0, 10.0, 5.0, math.pi / 2, 0.0, 0.0)
    np.testing.assert_allclose(
        world_to_ego(np.array([[10.0, 7.0], [9.0, 5.0]]), ego),
        [[2.0, 0.0], [0.0, 1.0]],
        atol=1e-12,
    )
    with pytest.raises(ValueError, match='0x0 for none'):
        DatasetConfig(image_width=10, image_height=0)


def test_damaged_files_stop_loading_or_are_skipped_by_name(tmp_path: Path, caplog) -> None:
    from gsdrive_msgs_py.core.episode import EpisodeReadError
    from training.data import load_samples

    good, bad = tmp_path / 'good.mcap', tmp_path / 'bad.mcap'
    write_arc(good, 10)
    write_arc(bad, 10)
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])  # truncated mid-file
    cfg = DatasetConfig(image_width=32, image_height=16)
    with pytest.raises(EpisodeReadError, match='bad.mcap') as err:
        load_samples([good, bad], cfg)
    assert '--skip-damaged' in str(err.value)  # the way out, named
    assert err.value.__cause__ is None and err.value.__suppress_context__  # one traceback
    with caplog.at_level('WARNING', logger='training.data'):
        samples = load_samples([bad, good], cfg, skip_damaged=True)
    assert len(samples) == 10 - 6  # every sample of the good file, none of the bad one
    assert 'skipping damaged episode' in caplog.text and str(bad) in caplog.text


def line_ego(k: int) -> EgoState:
    """Episode 2 of a file: straight north from (100, -20) at 6 m/s."""
    return EgoState(T0 + k * DT, 100.0, -20.0 + 3.0 * k, math.pi / 2, 6.0, 0.0)


def test_two_episode_file_gives_samples_of_each_without_crossing(tmp_path: Path) -> None:
    """A recording across `sim/reset`: the stamps restart, so by stamp alone the futures of
    the first episode's last frames would be the second episode's poses."""
    path = tmp_path / 'two.mcap'
    rig = nuscenes_rig(64, 32)
    ticks = (8, 9)
    with RosEpisodeWriter(path, EpisodeInfo(source='live')) as w:
        for e, (n, ego) in enumerate(zip(ticks, (arc_ego, line_ego), strict=True)):
            w.write_static(rig, Route(T0, np.array([[0.0, 0.0], [100.0, 10.0 * e]])), T0)
            for k in range(n):
                imgs = {
                    c: np.full((32, 64, 3), 10 * i + k + 100 * e, dtype=np.uint8)
                    for i, c in enumerate(rig.names)
                }
                w.write_observation(T0 + k * DT, rig, imgs, ego(k), None)
    samples = episode_samples(path, DatasetConfig(image_width=0, image_height=0))
    assert [(s.episode_index, (s.stamp_ns - T0) // DT) for s in samples] == [
        (0, 0),
        (0, 1),
        (1, 0),
        (1, 1),
        (1, 2),
    ]
    t = np.arange(1, 7) * 0.5
    arc = np.stack([R * np.sin(W * t), R * (1 - np.cos(W * t))], axis=-1)
    line = np.stack([6.0 * t, np.zeros_like(t)], axis=-1)
    for s in samples:
        np.testing.assert_allclose(s.future_xy, arc if s.episode_index == 0 else line, atol=1e-4)
        assert s.route.points_xy[-1, 1] == 10.0 * s.episode_index
        assert (
            s.ego.x_m
            == (arc_ego if s.episode_index == 0 else line_ego)((s.stamp_ns - T0) // DT).x_m
        )


def test_files_recorded_under_another_namespace_read_and_empty_files_say_why(
    tmp_path: Path, caplog
) -> None:
    """`make demo` records under /gsdrive_demo: its files give their samples (the reader
    takes the namespace from the metadata); a file that gives none is named with why."""
    from gsdrive_msgs_py.core.episode import EpisodeNamespaceError, EpisodeReader
    from training.data import load_samples

    demo, short = tmp_path / 'demo.mcap', tmp_path / 'short.mcap'
    write_arc(demo, 10, topics=Topics('/gsdrive_demo'))
    write_arc(short, 4)
    cfg = DatasetConfig(image_width=0, image_height=0)
    assert EpisodeReader(demo).topics == Topics('/gsdrive_demo')
    assert len(list(EpisodeReader(demo))) == 10
    with pytest.raises(EpisodeNamespaceError, match=r"recorded under \['/gsdrive_demo'\]"):
        list(EpisodeReader(demo, topics=Topics()))
    with caplog.at_level('WARNING', logger='training.data'):
        assert len(load_samples([demo, short], cfg)) == 10 - 6
    assert f'{short} gave no samples: 4 frames, but no frame has the 6 future' in caplog.text
    with pytest.raises(
        ValueError,
        match=r'no samples in 1 episode file\(s\).*short.mcap: 4 '
        'frames',
    ):
        load_samples([short], cfg)


def test_a_file_without_namespace_metadata_is_read_under_its_one_namespace(tmp_path: Path) -> None:
    """Files from before the metadata named the namespace: read under the one their topics
    are in, or refused with a message naming them when there are several."""
    from gsdrive_msgs_py.core.episode import EpisodeNamespaceError, EpisodeReader

    rig = nuscenes_rig(64, 32)
    for name, namespaces in (('old', ('/car',)), ('mixed', ('/a', '/b'))):
        with RosEpisodeWriter(tmp_path / f'{name}.mcap', EpisodeInfo(source='test')) as w:
            for ns in namespaces:
                t = Topics(ns)
                w.write_msg(t.camera_rig, codecs.rig_to_msg(rig, T0), T0)
                for k in range(3):
                    for cam in rig.cameras:
                        w.write_msg(
                            t.image(cam.name),
                            codecs.image_to_msg(
                                np.zeros((32, 64, 3), np.uint8), T0 + k * DT, cam.frame_id
                            ),
                            T0 + k * DT,
                        )
                    w.write_msg(t.odometry, codecs.ego_to_odometry(arc_ego(k)), T0 + k * DT)
            w.info = EpisodeInfo(source='test')  # the closing record without a namespace
    old = EpisodeReader(tmp_path / 'old.mcap')
    assert old.info.namespace is None and old.topics == Topics('/car')
    assert len(list(old)) == 3
    with pytest.raises(EpisodeNamespaceError, match=r"under 2: \['/a', '/b'\]"):
        _ = EpisodeReader(tmp_path / 'mixed.mcap').topics
