"""The simulator service types and codecs across two processes (a small test server)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from conftest import HELPERS, wait_for_services, wait_until
from gsdrive_interfaces.srv import Probe, Reset, Restore, Snapshot, Step
from gsdrive_msgs_py.core import (
    DEFAULT_ANCHOR_GRID,
    AnchorAction,
    AnchorGrid,
    MultiModeTrajectory,
    Topics,
)
from gsdrive_msgs_py.ros import codecs

pytestmark = pytest.mark.ros
NS = '/testsim'


@pytest.fixture
def sim(spawn, rclpy_node):
    proc = spawn(
        [sys.executable, HELPERS / 'sim_test_server.py', '--namespace', NS], name='server'
    )
    proc.wait_for_output('test sim server ready')
    t = Topics(NS)
    clients = {
        name: rclpy_node.create_client(srv, getattr(t, f'srv_{name}'))
        for name, srv in (
            ('reset', Reset),
            ('step', Step),
            ('snapshot', Snapshot),
            ('restore', Restore),
            ('probe', Probe),
        )
    }
    wait_for_services(clients.values())

    def call(name, request):
        future = clients[name].call_async(request)
        wait_until(future.done, 10.0, f'{name} response')
        return future.result()

    yield call
    assert proc.stop() == 0, proc.output()


def action(ix: int, iy: int = 30, stamp_ns: int = 0) -> Step.Request:
    """The anchor pair (ix, iy); iy = 30 is y = 0 (straight ahead)."""
    return Step.Request(
        action=codecs.action_to_msg(
            AnchorAction.from_indices(DEFAULT_ANCHOR_GRID, ix, iy, stamp_ns)
        )
    )


def test_episode_through_services(sim) -> None:
    res = sim('reset', Reset.Request(scene_id='straight', seed=10))
    assert res.success and codecs.stamp_to_ns(res.stamp) == 1_000_000_000
    total, steps = 0.0, 0
    while True:
        r = sim('step', action(60))
        assert r.success, r.message
        steps += 1
        total += r.reward
        assert r.info.step_index == steps and r.info.reward_progress == pytest.approx(r.reward)
        if r.terminated or r.truncated:
            break
    assert steps == 4 and r.truncated and not r.terminated and r.info.time_limit
    assert total == pytest.approx(4 * DEFAULT_ANCHOR_GRID.anchors_x[60])
    again = sim('step', action(60))
    assert not again.success and 'reset' in again.message


def test_snapshot_restore_and_bad_tokens(sim) -> None:
    assert sim('reset', Reset.Request(seed=3)).success
    token = sim('snapshot', Snapshot.Request()).token
    first = [sim('step', action(50)).info.route_progress_m for _ in range(2)]
    assert sim('restore', Restore.Request(token=token)).success
    second = [sim('step', action(50)).info.route_progress_m for _ in range(2)]
    assert first == second
    bad = sim('restore', Restore.Request(token='snap-999'))
    assert not bad.success and 'unknown or evicted' in bad.message
    evicted = token
    for _ in range(2):
        sim('snapshot', Snapshot.Request())
    assert 'evicted' in sim('restore', Restore.Request(token=evicted)).message
    stale = sim('snapshot', Snapshot.Request()).token
    assert sim('reset', Reset.Request(seed=3)).success
    assert 'before a reset' in sim('restore', Restore.Request(token=stale)).message


def test_bad_requests_answer_errors(sim) -> None:
    assert not sim('step', action(10)).success  # before reset
    assert 'not found' in sim('reset', Reset.Request(scene_id='missing_scene')).message
    assert sim('reset', Reset.Request(seed=1)).success
    req = action(20)
    req.action.waypoint_x_m = float('nan')
    assert 'NaN' in sim('step', req).message
    other = AnchorGrid(num_x=11)
    req = Step.Request(action=codecs.action_to_msg(AnchorAction.from_indices(other, 2, 2, 0)))
    assert 'anchor grid' in sim('step', req).message
    req = action(20)
    req.action.header.frame_id = 'map'
    assert "frame 'map'" in sim('step', req).message
    assert sim('step', action(20)).success  # the server is still fine


def test_probe_returns_per_candidate(sim) -> None:
    assert sim('reset', Reset.Request(seed=0)).success
    xs = np.array([np.arange(1, 7) * v for v in (1.0, 2.0, 0.5)], dtype=np.float32)
    pts = np.stack([xs, np.zeros_like(xs)], axis=-1)
    traj = MultiModeTrajectory(0, pts, np.full(3, 1 / 3))
    res = sim(
        'probe',
        Probe.Request(candidates=codecs.trajectory_to_msg(traj), horizon_steps=8, gamma=0.9),
    )
    assert res.success, res.message
    disc = 0.9 ** np.arange(8)
    np.testing.assert_allclose(res.returns, [v * disc.sum() for v in (1.0, 2.0, 0.5)], rtol=1e-6)
    msg = codecs.trajectory_to_msg(traj)
    msg.points_xy[3] = float('nan')
    bad = sim('probe', Probe.Request(candidates=msg, horizon_steps=6, gamma=0.9))
    assert not bad.success and 'NaN' in bad.message
    bad = sim(
        'probe',
        Probe.Request(candidates=codecs.trajectory_to_msg(traj), horizon_steps=6, gamma=1.5),
    )
    assert not bad.success and 'gamma' in bad.message
