"""A live drive records what an offline episode holds: the sim node publishes /tf_static,
/tf and lidar/points as the episode writer writes them, so a recording of the live sim has
the offline file's topics (and types), and `reconstruct fit` runs on it. In one process
(sim node, recorder and a stand-in policy on one context): seconds, not a launch."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter

from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg
from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, AnchorAction, Topics
from gsdrive_msgs_py.core.episode import EpisodeReader, summary_topics
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import RELIABLE_QOS
from gsdrive_sim.core.sim import SimConfig
from gsdrive_sim.ros.record_scenario import record_scenario

pytestmark = pytest.mark.ros
SEED, STEPS, W, H = 0, 6, 64, 32


def _types(path: Path) -> dict[str, str]:
    from mcap.reader import make_reader

    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
    return {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}


def record_live(out: Path, ns: str) -> None:
    """Drive scenario SEED for STEPS lockstep steps, a stand-in policy answering each
    observation with a straight-ahead action, while the recorder records `ns`."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from gsdrive_msgs_py.ros.record import Recorder
    from gsdrive_sim.ros.sim_node import SimNode

    ctx = rclpy.Context()
    ctx.init()
    stop = threading.Event()
    thread = None
    try:
        sim = SimNode(
            ns,
            context=ctx,
            parameter_overrides=[
                Parameter('width', value=W),
                Parameter('height', value=H),
                Parameter('scenario_seed', value=SEED),
                Parameter('lidar_stride', value=2),
                Parameter('time_limit_steps', value=STEPS),
            ],
        )
        rec = Recorder(
            ns,
            context=ctx,
            parameter_overrides=[
                Parameter('output', value=str(out)),
                Parameter('source', value='sim'),
                Parameter('seed', value=SEED),
                Parameter('scene_id', value=''),
            ],
        )
        policy = rclpy.create_node('stand_in_policy', context=ctx)
        t = Topics(ns)
        pub = policy.create_publisher(AnchorActionMsg, t.action, RELIABLE_QOS)
        stamps: list[int] = []
        policy.create_subscription(
            Odometry,
            t.odometry,
            lambda m: stamps.append(codecs.stamp_to_ns(m.header.stamp)),
            RELIABLE_QOS,
        )
        executor = SingleThreadedExecutor(context=ctx)
        for n in (sim, rec, policy):
            executor.add_node(n)

        def spin() -> None:
            while not stop.is_set():
                executor.spin_once(timeout_sec=0.02)

        thread = threading.Thread(target=spin, daemon=True)
        thread.start()
        wanted = {
            topic
            for topic, _ in sim.get_topic_names_and_types()
            if t.owns(topic) or topic in (t.tf, t.tf_static)
        } - {t.action}
        deadline = time.monotonic() + 120
        # Every stream subscribed before the drive, so the recording has no ragged start.
        while not wanted <= set(rec._subs) or not stamps:
            assert time.monotonic() < deadline, sorted(wanted - set(rec._subs))
            time.sleep(0.05)
        time.sleep(1.0)  # the subscriptions matched
        ix, iy = DEFAULT_ANCHOR_GRID.nearest(np.array(4.0), np.array(0.0))
        answered = set()
        while not sim.session.done:
            assert time.monotonic() < deadline, 'the lockstep drive stalled'
            stamp = stamps[-1]
            if stamp not in answered and stamp == sim.session.stamp_ns():
                answered.add(stamp)
                pub.publish(
                    codecs.action_to_msg(
                        AnchorAction.from_indices(DEFAULT_ANCHOR_GRID, int(ix), int(iy), stamp)
                    )
                )
            time.sleep(0.02)
        time.sleep(1.0)  # the last observation reaches the recorder
        stop.set()
        thread.join(timeout=10)
        rec.finish()
    finally:
        stop.set()
        ctx.try_shutdown()


def test_a_live_recording_has_the_offline_topics_and_reconstructs(tmp_path: Path) -> None:
    from training.reconstruct import main

    live, offline = tmp_path / 'live.mcap', tmp_path / 'offline.mcap'
    record_live(live, '/live')
    record_scenario(
        SEED, offline, W, H, sim_config=SimConfig(time_limit_steps=STEPS), lidar_stride=2
    )

    def relative(types: dict[str, str], ns: str) -> dict[str, str]:
        return {topic.removeprefix(ns): name for topic, name in types.items()}

    assert relative(_types(live), '/live') == relative(_types(offline), '/gsdrive')
    assert summary_topics(live) >= {'/tf', '/tf_static', '/live/lidar/points'}
    frames = list(EpisodeReader(live))  # the namespace comes from the file's metadata
    assert len(frames) >= STEPS and all(f.points is not None for f in frames)
    assert {f.episode_index for f in frames} == {0}
    out = tmp_path / 'live_scene.npz'
    main(
        [
            'fit',
            '--episode',
            str(live),
            '--out',
            str(out),
            '--recon.iterations',
            '4',
            '--max-points',
            '1000',
            '--eval-every',
            '0',
            '--threads',
            '1',
        ]
    )
    assert out.is_file()
