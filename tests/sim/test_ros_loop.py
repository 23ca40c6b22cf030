"""The ROS loop as a user runs it: the sim node and the policy node (the shipped default
policy) started by hand in either order, in lockstep, driving through a reset and a
restore, with the recorder on; the recording reads clean."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rosbags.highlevel import AnyReader

from conftest import executable, wait_for_services, wait_until
from gsdrive_interfaces.srv import Reset, Restore, Snapshot
from gsdrive_msgs_py.core import Topics
from gsdrive_msgs_py.core.episode import EpisodeReader
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import RELIABLE_QOS

pytestmark = pytest.mark.ros
EPOCH_S = 1.0  # sim time of every episode's first observation


@pytest.mark.timeout(600)
@pytest.mark.parametrize('sim_first', [True, False], ids=['sim-first', 'policy-first'])
def test_lockstep_starts_by_itself_and_keeps_going_after_a_reset(
    spawn, rclpy_node, tmp_path: Path, sim_first: bool
) -> None:
    ns = '/loop_a' if sim_first else '/loop_b'
    sim_cmd = [
        executable('gsdrive_sim', 'sim_node'),
        '--ros-args',
        '-r',
        f'__ns:={ns}',
        '-p',
        'width:=112',
        '-p',
        'height:=64',
        '-p',
        'scenario_seed:=3',
        '-p',
        'mode:=lockstep',
        '-p',
        'lockstep_republish_s:=1.0',
    ]
    policy_cmd = [executable('gsdrive_policy', 'policy_node'), '--ros-args', '-r', f'__ns:={ns}']
    odoms: list[float] = []
    rclpy_node.create_subscription(
        Odometry,
        Topics(ns).odometry,
        lambda m: odoms.append(codecs.stamp_to_ns(m.header.stamp) / 1e9),
        RELIABLE_QOS,
    )
    recording = tmp_path / 'loop.mcap'
    recorder = spawn(
        [
            executable('gsdrive_msgs_py', 'record'),
            '--ros-args',
            '-p',
            f'output:={recording}',
            '-r',
            f'__ns:={ns}',
        ],
        name='record',
    )
    recorder.wait_for_output('recording to', 60)
    if sim_first:
        sim = spawn(sim_cmd, name='sim')
        sim.wait_for_output('reset: procedural scenario 3', 120)
        time.sleep(2.0)  # the first observation is long gone when the policy arrives
        policy = spawn(policy_cmd, name='policy')
    else:
        policy = spawn(policy_cmd, name='policy')
        policy.wait_for_output('ready', 60)
        sim = spawn(sim_cmd, name='sim')
    # Lockstep starts by itself: the sim advances on the policy's actions alone.
    wait_until(lambda: odoms and max(odoms) >= EPOCH_S + 2.0, 120, 'four lockstep steps')
    client = rclpy_node.create_client(Reset, Topics(ns).srv_reset)
    wait_for_services([client])
    snap = rclpy_node.create_client(Snapshot, Topics(ns).srv_snapshot)
    restore = rclpy_node.create_client(Restore, Topics(ns).srv_restore)
    wait_for_services([snap, restore])
    mark = len(odoms)
    future = client.call_async(Reset.Request(scene_id='3', seed=1))
    wait_until(future.done, 60, 'reset response')
    assert future.result().success, future.result().message
    future = snap.call_async(Snapshot.Request())  # within the new episode's first steps
    wait_until(future.done, 60, 'snapshot response')
    assert future.result().success, future.result().message
    token = future.result().token
    # The next episode starts at 1 s again; the policy notices and keeps acting.
    wait_until(
        lambda: any(t >= EPOCH_S + 2.0 for t in odoms[mark + 1 :]),
        120,
        'four steps of the second episode',
    )
    assert min(odoms[mark:]) == pytest.approx(EPOCH_S)
    assert 'input time jumped back' in policy.output()
    # The restore sends time back to the snapshot; the policy keeps acting from there.
    before, mark = max(odoms[mark:]), len(odoms)
    future = restore.call_async(Restore.Request(token=token))
    wait_until(future.done, 60, 'restore response')
    assert future.result().success, future.result().message
    wait_until(lambda: len(set(odoms[mark:])) >= 4, 120, 'three steps after the restore')
    assert min(odoms[mark:]) <= before - 1.0
    assert sim.popen.poll() is None and policy.popen.poll() is None
    assert policy.stop() == 0, policy.output()
    assert sim.stop() == 0, sim.output()
    assert recorder.stop() == 0, recorder.output()
    # The recording reads clean: three stretches of time (episode 1, episode 2 up to the
    # restore, after it), each with increasing stamps and one odometry per frame.
    reader = EpisodeReader(recording, Topics(ns))
    frames = list(reader)
    assert reader.episodes == 3, reader.episodes
    for e in range(3):
        stamps = [f.stamp_ns for f in frames if f.episode_index == e]
        assert len(stamps) >= 3 and np.all(np.diff(stamps) > 0), (e, stamps)
    assert all(f.ego is not None and f.ego.stamp_ns == f.stamp_ns for f in frames)
    with AnyReader([recording]) as bag:  # another reader opens it too
        assert sum(1 for _ in bag.messages()) == bag.message_count > 0
