"""A road-edge (`_map`) policy over ROS: the sim node publishes the route's edges
(`route/left_edge`, `route/right_edge`, latched), the policy node joins them to the route,
and the lockstep drive takes the in-process actions of `policy_driver(..., wire=True)`, to
the bit, in its first episode and after a `sim/reset` to another street (whose route and
edges carry the first one's stamp: the node must not join the old edges to the new
route); the live
recording of that drive holds both edge topics, and `EpisodeReader` gives the sim's edges
back. In one process (sim node, policy node and recorder on one context):
seconds, not a launch."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy

from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg
from gsdrive_msgs_py.core import Topics, nuscenes_rig
from gsdrive_msgs_py.core.episode import EpisodeReader, summary_topics
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import RELIABLE_QOS
from gsdrive_policy.core.checkpoint import load_checkpoint, save_checkpoint
from gsdrive_policy.core.config import get_config
from gsdrive_policy.core.policy import GSDrivePolicy
from gsdrive_sim.core.scenario import cached_scenario
from gsdrive_sim.core.sim import SimConfig, Simulator
from training.closed_loop import policy_driver

pytestmark = pytest.mark.ros
SEED, STEPS, W, H = 3, 5, 64, 32  # scenario 3: parked cars and cones beside its route
NS = '/edges_loop'
# (scene, reset seed): the first episode starts by itself, the second through sim/reset.
EPISODES = ((SEED, 0), (0, 1))


Episode = tuple[dict[int, tuple[int, int]], dict[int, tuple[float, float]]]


def drive_over_ros(checkpoint: Path, recording: Path) -> list[Episode]:
    """Lockstep drives of EPISODES (STEPS steps at most) by the policy node, with the
    recorder on; returns each episode's actions (anchor indices) and odometry (x, y) by
    stamp."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from gsdrive_interfaces.srv import Reset
    from gsdrive_msgs_py.ros.record import Recorder
    from gsdrive_policy.ros.policy_node import PolicyNode
    from gsdrive_sim.ros.sim_node import SimNode

    ctx = rclpy.Context()
    ctx.init()
    stop = threading.Event()
    thread = None
    try:
        sim = SimNode(
            NS,
            context=ctx,
            parameter_overrides=[
                Parameter('width', value=W),
                Parameter('height', value=H),
                Parameter('scenario_seed', value=SEED),
                Parameter('lidar_stride', value=0),
                Parameter('time_limit_steps', value=STEPS),
                Parameter('lockstep_republish_s', value=0.3),
            ],
        )
        rec = Recorder(
            NS,
            context=ctx,
            parameter_overrides=[
                Parameter('output', value=str(recording)),
                Parameter('source', value='sim'),
                Parameter('seed', value=SEED),
            ],
        )
        watch = rclpy.create_node('edges_watch', context=ctx)
        t = Topics(NS)
        episodes: list[Episode] = [({}, {})]
        watch.create_subscription(
            AnchorActionMsg,
            t.action,
            lambda m: episodes[-1][0].setdefault(
                codecs.stamp_to_ns(m.header.stamp), (m.anchor_x_index, m.anchor_y_index)
            ),
            RELIABLE_QOS,
        )
        watch.create_subscription(
            Odometry,
            t.odometry,
            lambda m: episodes[-1][1].setdefault(
                codecs.stamp_to_ns(m.header.stamp),
                (m.pose.pose.position.x, m.pose.pose.position.y),
            ),
            RELIABLE_QOS,
        )
        reset = watch.create_client(Reset, t.srv_reset)
        executor = SingleThreadedExecutor(context=ctx)
        for n in (sim, rec, watch):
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
        assert {t.route_left_edge, t.route_right_edge} <= wanted
        deadline = time.monotonic() + 120
        while not wanted <= set(rec._subs) or not episodes[0][1]:  # the recording is whole
            assert time.monotonic() < deadline, sorted(wanted - set(rec._subs))
            time.sleep(0.05)
        time.sleep(0.5)
        # The policy comes late: the edges reach it latched, the observation republished.
        policy = PolicyNode(
            NS, context=ctx, parameter_overrides=[Parameter('checkpoint', value=str(checkpoint))]
        )
        executor.add_node(policy)
        for k, (scene, seed) in enumerate(EPISODES):
            if k:
                episodes.append(({}, {}))
                future = reset.call_async(Reset.Request(scene_id=str(scene), seed=seed))
                while not future.done():
                    assert time.monotonic() < deadline, 'no reset response'
                    time.sleep(0.02)
                assert future.result().success, future.result().message
            while not sim.session.done:
                assert time.monotonic() < deadline, f'the drive stalled: {episodes[-1][0]}'
                time.sleep(0.02)
            time.sleep(0.5)  # the last observation (and its answer) reach everyone
        rel = sim.topics
        for topic in (rel.route, rel.route_left_edge, rel.route_right_edge):
            assert sim._pubs[topic].qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
        assert policy.skipped == {'bad_inputs': 0, 'nonfinite_outputs': 0, 'step_errors': 0}
        stop.set()
        thread.join(timeout=10)
        rec.finish()
        return episodes
    finally:
        stop.set()
        ctx.try_shutdown()


def test_a_map_policy_drives_over_ros_as_in_process_and_the_recording_has_the_edges(
    tmp_path: Path,
) -> None:
    checkpoint, recording = tmp_path / 'map.pt', tmp_path / 'live.mcap'
    save_checkpoint(checkpoint, GSDrivePolicy(get_config('image_free_map'), seed=0), step=0)
    episodes = drive_over_ros(checkpoint, recording)

    ck = load_checkpoint(checkpoint)
    assert ck.config.fusion.use_road_edges
    drive = policy_driver(ck.policy, nuscenes_rig(W, H), wire=True)
    assert len(episodes) == len(EPISODES)
    routes = []
    for (actions, odom), (scene, seed) in zip(episodes, EPISODES, strict=True):
        sim = Simulator(cached_scenario(scene), SimConfig(time_limit_steps=STEPS))
        grid = sim.config.anchor_grid
        state = sim.reset(seed)
        routes.append(sim.route(state))
        local_actions, local_odom = {}, {}
        while True:
            stamp = sim.stamp_ns(state)
            local_odom[stamp] = tuple(state.ego_xy_m[0].tolist())
            if bool(state.done[0]):
                break
            wp = drive(sim, state)
            ix, iy = grid.nearest(wp[:, 0].numpy(), wp[:, 1].numpy())
            local_actions[stamp] = (int(ix[0]), int(iy[0]))
            state, _ = sim.step(state, wp)
        # The same actions at the same stamps, and so the same path to the bit (the node
        # also answers the episode's last observation, which the sim no longer takes).
        assert len(local_actions) >= 2, seed
        assert set(actions) - set(local_actions) <= {stamp}, seed
        assert {s: a for s, a in actions.items() if s in local_actions} == local_actions, seed
        assert odom == local_odom, seed

    # Two streets, one stamp (the sim epoch): only the publication tells their edges apart.
    assert all(r.has_edges for r in routes) and routes[0] != routes[1]
    assert routes[0].stamp_ns == routes[1].stamp_ns
    t = Topics(NS)
    assert {t.route, t.route_left_edge, t.route_right_edge} <= summary_topics(recording)
    frames = list(EpisodeReader(recording))
    assert [sum(f.episode_index == e for f in frames) for e in range(len(episodes))] == [
        len(odom) for _, odom in episodes
    ]
    for f in frames:
        route = routes[f.episode_index]
        assert f.route == route  # points, stamp and both edges
        np.testing.assert_array_equal(f.route.left_edge_xy, route.left_edge_xy)
        np.testing.assert_array_equal(f.route.right_edge_xy, route.right_edge_xy)
