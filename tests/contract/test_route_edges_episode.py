"""Road edges in episode files: `RosEpisodeWriter.write_static` writes `route/left_edge`
and `route/right_edge` beside a route that has them, and `EpisodeReader` joins them to
`Frame.route`; edges that do not fit their route are left off it (logged), and a file
without them reads as before."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from gsdrive_msgs_py.core import EgoState, Route, Topics, nuscenes_rig
from gsdrive_msgs_py.core.episode import EpisodeReader, summary_topics
from gsdrive_msgs_py.core.mcap_io import EpisodeInfo
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.episode_writer import RosEpisodeWriter

T0, DT = 1_000_000_000, 500_000_000
RIG = nuscenes_rig(32, 16)
PTS = np.stack([np.arange(0.0, 60.0, 3.0), 0.1 * np.arange(0.0, 60.0, 3.0)], axis=1)
ROUTE = Route(T0, PTS, left_edge_xy=PTS + (0.0, 4.25), right_edge_xy=PTS - (0.0, 3.5))


def _write(path: Path, route: Route, extra: list[tuple[str, object]] = ()) -> None:
    with RosEpisodeWriter(path, EpisodeInfo(source='test')) as w:
        w.write_static(RIG, route, T0)
        for topic, msg in extra:
            w.write_msg(topic, msg, T0)
        for k in range(3):
            stamp = T0 + k * DT
            w.write_observation(
                stamp,
                RIG,
                {c: np.zeros((16, 32, 3), np.uint8) for c in RIG.names},
                EgoState(stamp, 2.0 * k, 0.0, 0.0, 4.0, 0.0),
                None,
            )


def test_written_edges_read_back_on_the_route(tmp_path: Path) -> None:
    path = tmp_path / 'edges.mcap'
    _write(path, ROUTE)
    t = Topics()
    assert {t.route, t.route_left_edge, t.route_right_edge} <= summary_topics(path)
    frames = list(EpisodeReader(path))
    assert len(frames) == 3
    for f in frames:
        assert f.route == ROUTE
        np.testing.assert_array_equal(f.route.left_edge_xy, ROUTE.left_edge_xy)
        np.testing.assert_array_equal(f.route.right_edge_xy, ROUTE.right_edge_xy)


def test_a_route_without_edges_reads_as_before(tmp_path: Path) -> None:
    path = tmp_path / 'plain.mcap'
    plain = Route(T0, PTS)
    _write(path, plain)
    assert Topics().route_left_edge not in summary_topics(path)
    assert all(f.route == plain and not f.route.has_edges for f in EpisodeReader(path))


def test_edges_that_do_not_fit_the_route_are_left_off(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / 'short.mcap'
    short = Route(
        T0, PTS[:-1], left_edge_xy=PTS[:-1] + (0.0, 4.0), right_edge_xy=PTS[:-1] - (0.0, 3.0)
    )
    t = Topics()
    left, right = codecs.route_edges_to_paths(short)
    _write(path, Route(T0, PTS), [(t.route_left_edge, left), (t.route_right_edge, right)])
    with caplog.at_level(logging.WARNING):
        frames = list(EpisodeReader(path))
    assert frames and all(f.route == Route(T0, PTS) for f in frames)
    assert 'road edges left off the route' in caplog.text and 'points' in caplog.text
