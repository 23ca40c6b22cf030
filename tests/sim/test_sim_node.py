"""The sim node, driven from another process through its services and its action topic,
recorded with the recorder; and realtime mode braking without actions."""

from __future__ import annotations

import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient

from conftest import executable, wait_for_services, wait_until
from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg
from gsdrive_interfaces.msg import StepInfo
from gsdrive_interfaces.srv import Probe, Reset, Restore, Snapshot, Step
from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, AnchorAction, MultiModeTrajectory, Topics
from gsdrive_msgs_py.core.episode import EpisodeReader, read_episode_info
from gsdrive_msgs_py.core.rig import CAMERA_NAMES
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import RELIABLE_QOS

pytestmark = pytest.mark.ros
GRID = DEFAULT_ANCHOR_GRID


def start_sim(spawn, ns: str, *extra: str):
    proc = spawn(
        [
            executable('gsdrive_sim', 'sim_node'),
            '--ros-args',
            '-r',
            f'__ns:={ns}',
            '-p',
            'width:=64',
            '-p',
            'height:=32',
            '-p',
            'scenario_seed:=3',
            '-p',
            'max_snapshots:=3',
            *extra,
        ],
        name='sim',
    )
    proc.wait_for_output('reset: procedural scenario 3', 120)
    return proc


class Client:
    def __init__(self, node, ns: str) -> None:
        t = Topics(ns)
        self.clients = {
            n: node.create_client(s, getattr(t, f'srv_{n}'))
            for n, s in (
                ('reset', Reset),
                ('step', Step),
                ('snapshot', Snapshot),
                ('restore', Restore),
                ('probe', Probe),
            )
        }
        wait_for_services(self.clients.values())

    def __call__(self, name: str, request):
        future = self.clients[name].call_async(request)
        wait_until(future.done, 60.0, f'{name} response')
        return future.result()


def action(x: float, y: float, stamp_ns: int = 0) -> AnchorActionMsg:
    ix, iy = GRID.nearest(np.array(x), np.array(y))
    return codecs.action_to_msg(AnchorAction.from_indices(GRID, int(ix), int(iy), stamp_ns))


def candidates(speed: float) -> MultiModeTrajectory:
    """Straight ahead at three speeds, and gentle left / right drifts."""
    t = np.arange(1, 7) * 0.5
    modes = [
        np.stack([v * t, d * t], -1)
        for v, d in (
            (speed, 0.0),
            (speed + 2, 0.0),
            (max(speed - 2, 1), 0.0),
            (speed, 0.6),
            (speed, -0.6),
        )
    ]
    return MultiModeTrajectory(0, np.stack(modes), np.full(len(modes), 0.2))


def test_episode_through_services_recorded(spawn, rclpy_node, tmp_path: Path) -> None:
    ns = '/simsrv'
    sim = start_sim(spawn, ns)
    out = tmp_path / 'episode.mcap'
    rec = spawn(
        [
            executable('gsdrive_msgs_py', 'record'),
            '--ros-args',
            '-p',
            f'output:={out}',
            '-r',
            f'__ns:={ns}',
            '-p',
            'source:=sim',
            '-p',
            'seed:=3',
        ],
        name='rec',
    )
    # Every frame's streams subscribed and receiving (the lockstep sim republishes its
    # start-up observation each second), so the recording has no ragged start.
    for topic in [Topics(ns).image(c) for c in CAMERA_NAMES] + [Topics(ns).odometry]:
        rec.wait_for_output(f'first message on {topic}\n', 60)
    call = Client(rclpy_node, ns)
    odoms = []
    rclpy_node.create_subscription(Odometry, Topics(ns).odometry, odoms.append, RELIABLE_QOS)
    infos = []
    rclpy_node.create_subscription(StepInfo, Topics(ns).step_info, infos.append, RELIABLE_QOS)

    assert call('reset', Reset.Request(scene_id='3', seed=1)).success
    # Snapshot, 3 steps, restore, the same 3 steps: identical outcomes.
    token = call('snapshot', Snapshot.Request()).token

    def three() -> list:
        out = [call('step', Step.Request(action=action(4.0, 0.3))) for _ in range(3)]
        return [
            (r.success, r.reward, r.terminated, r.truncated, r.info.route_progress_m) for r in out
        ]

    first = three()
    # Every step is published on sim/step_info too, as the service answered it.
    wait_until(lambda: len(infos) >= 3, 10.0, 'step info messages')
    assert [i.route_progress_m for i in infos[:3]] == [f[4] for f in first]
    assert call('restore', Restore.Request(token=token)).success
    assert three() == first
    # From the snapshot again, drive the episode to its end, each step chosen by probing.
    assert call('restore', Restore.Request(token=token)).success
    steps, speed, res = 0, 4.0, None
    for _ in range(120):
        probe = call(
            'probe',
            Probe.Request(
                candidates=codecs.trajectory_to_msg(candidates(speed)), horizon_steps=6, gamma=0.9
            ),
        )
        assert probe.success and len(probe.returns) == 5, probe.message
        best = candidates(speed).points_xy[int(np.argmax(probe.returns))]
        res = call('step', Step.Request(action=action(float(best[0, 0]), float(best[0, 1]))))
        assert res.success, res.message
        steps += 1
        speed = max(2.0, 2.0 * float(best[0, 0]))
        if res.terminated or res.truncated:
            break
    assert res.terminated or res.truncated
    # The end of an episode is said, with its outcome (realtime users see it too).
    wait_until(lambda: 'episode ended at step' in sim.output(), 10.0, 'the end-of-episode log')
    info = res.info
    assert info.step_index == steps and (
        info.route_complete
        or info.time_limit
        or info.off_road
        or info.collided_dynamic
        or info.collided_static
    )
    # Bad requests answer errors; the node keeps running.
    after = call('step', Step.Request(action=action(4.0, 0.0)))
    assert not after.success and 'reset' in after.message
    nan = action(4.0, 0.0)
    nan.waypoint_x_m = math.nan
    assert call('reset', Reset.Request(seed=2)).success
    assert 'NaN' in call('step', Step.Request(action=nan)).message
    assert 'not found' in call('reset', Reset.Request(scene_id='/no/such/scene.npz')).message
    assert 'before the last reset' in call('restore', Restore.Request(token=token)).message
    assert 'unknown' in call('restore', Restore.Request(token='bogus')).message
    tokens = [call('snapshot', Snapshot.Request()).token for _ in range(4)]
    assert 'evicted' in call('restore', Restore.Request(token=tokens[0])).message
    bad = codecs.trajectory_to_msg(candidates(4.0))
    bad.points_xy[0] = math.inf
    assert (
        'NaN/inf'
        in call('probe', Probe.Request(candidates=bad, horizon_steps=6, gamma=0.9)).message
    )
    huge = codecs.trajectory_to_msg(candidates(4.0))
    assert (
        'horizon in [1, 64]'
        in call('probe', Probe.Request(candidates=huge, horizon_steps=100_000, gamma=0.9)).message
    )
    assert 'seed must be in' in call('reset', Reset.Request(scene_id='3', seed=2**63)).message
    assert call('step', Step.Request(action=action(4.0, 0.0))).success
    # Parameters are read at start-up: setting one is refused, not silently ignored.
    params = AsyncParameterClient(rclpy_node, f'{ns}/gsdrive_sim')  # unique per namespace
    assert params.wait_for_services(10.0)
    future = params.set_parameters([Parameter('mode', value='realtime')])
    wait_until(future.done, 10.0, 'set_parameters response')
    result = future.result().results[0]
    assert not result.successful and 'read-only' in result.reason
    assert sim.popen.poll() is None
    time.sleep(0.5)  # let the last observation reach the recorder
    assert rec.stop() == 0, rec.output()
    assert sim.stop() == 0, sim.output()

    from rosbags.highlevel import AnyReader

    with AnyReader([out]) as reader:
        counts = {}
        for conn, _, _ in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    t = Topics(ns)
    # Every observation is recorded (the last one may be cut by the stop: one tick).
    assert counts[t.image('front')] >= steps and counts[t.odometry] >= steps
    assert abs(counts[t.image('front')] - counts[t.odometry]) <= 1
    assert counts[t.camera_rig] >= 1 and counts[t.route] >= 1
    reader = EpisodeReader(out, topics=t)
    frames = list(reader)
    assert len(frames) >= steps - 2, (
        len(frames),
        steps,
        reader.frames_dropped,
        reader.episodes,
        counts,
    )
    assert frames[-1].images['front'].shape == (32, 64, 3)
    assert read_episode_info(out).source == 'sim'


def test_lockstep_follows_stamped_actions(spawn, rclpy_node) -> None:
    ns = '/simlock'
    sim = start_sim(spawn, ns)
    t = Topics(ns)
    odoms: list[Odometry] = []
    rclpy_node.create_subscription(Odometry, t.odometry, odoms.append, RELIABLE_QOS)
    pub = rclpy_node.create_publisher(AnchorActionMsg, t.action, RELIABLE_QOS)
    Client(rclpy_node, ns)('reset', Reset.Request(seed=0))
    wait_until(lambda: odoms, 30, 'first observation')
    wait_until(lambda: pub.get_subscription_count() > 0, 30, 'sim subscribes to actions')
    stamp = codecs.stamp_to_ns(odoms[-1].header.stamp)
    pub.publish(action(4.0, 0.0, stamp - 500_000_000))  # stale: ignored
    pub.publish(action(4.0, 0.0, stamp))
    wait_until(
        lambda: codecs.stamp_to_ns(odoms[-1].header.stamp) == stamp + 500_000_000,
        30,
        'the step the action asked for',
    )
    wait_until(lambda: 'ignoring action for stamp' in sim.output(), 10, 'stale action log')
    assert sim.stop(signal.SIGTERM) == 0, sim.output()


def test_realtime_brakes_without_actions(spawn, rclpy_node) -> None:
    ns = '/simrt'
    # Reactive agents yield to the stopping ego (replayed ones could rear-end it and end
    # the episode early).
    sim = start_sim(
        spawn,
        ns,
        '-p',
        'mode:=realtime',
        '-p',
        'rate_hz:=8.0',
        '-p',
        'stale_action_timeout_s:=0.2',
        '-p',
        'reactive_agents:=true',
    )
    odoms: list[Odometry] = []
    rclpy_node.create_subscription(Odometry, Topics(ns).odometry, odoms.append, RELIABLE_QOS)
    wait_until(
        lambda: len(odoms) >= 8 and odoms[-1].twist.twist.linear.x < 0.5,
        60,
        'realtime steps that brake to a stop',
    )
    speeds = [o.twist.twist.linear.x for o in odoms]
    assert speeds[-1] < 0.5 and speeds[-1] <= speeds[0]
    assert 'braking' in sim.output()
    assert sim.stop() == 0, sim.output()


def test_lockstep_republishes_the_sent_messages_without_rendering_again() -> None:
    """An unanswered observation goes out again as it was sent: an idle lockstep node (an RL
    env during the PPO update) renders nothing."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    from gsdrive_msgs_py.ros.contract import publisher_qos
    from gsdrive_sim.ros.sim_node import SimNode

    ctx = rclpy.Context()
    ctx.init()
    try:
        ns = '/republish_inproc'
        node = SimNode(
            ns,
            context=ctx,
            parameter_overrides=[
                Parameter('width', value=32),
                Parameter('height', value=16),
                Parameter('scenario_seed', value=3),
                Parameter('lockstep_republish_s', value=0.2),
            ],
        )
        renders = []
        render = node.session.render_sensors
        node.session.render_sensors = lambda stride: renders.append(1) or render(stride)
        listener = rclpy.create_node('republish_listener', context=ctx)
        t = Topics(ns)
        topic = t.image(node.rig.cameras[0].name)
        got: list[tuple[int, bytes]] = []
        listener.create_subscription(
            Image,
            topic,
            lambda m: got.append((codecs.stamp_to_ns(m.header.stamp), bytes(m.data))),
            publisher_qos(t, topic),
        )
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        executor.add_node(listener)
        deadline = time.monotonic() + 120
        while len(got) < 4 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert len(got) >= 4, 'the first observation and three republished copies'
        assert len(set(got)) == 1  # one stamp, one image
        assert len(renders) == 1  # the first observation's render, nothing since
        executor.shutdown()
        listener.destroy_node()
        node.destroy_node()
    finally:
        ctx.try_shutdown()


def test_preload_scenes_parameter_builds_them_before_the_services() -> None:
    """`preload_scenes` takes a list with ranges or one integer; the scenes are cached by
    the time the node exists (its services with them); a bad list stops it at start-up."""
    import rclpy

    from gsdrive_sim.ros.sim_node import SimNode

    ctx = rclpy.Context()
    ctx.init()
    try:
        for value, seeds in (('3-4,6', [3, 4, 6]), (7, [7])):
            node = SimNode(
                '/preload',
                context=ctx,
                parameter_overrides=[
                    Parameter('width', value=32),
                    Parameter('height', value=16),
                    Parameter('max_cached_scenes', value=3),
                    Parameter('preload_scenes', value=value),
                ],
            )
            assert sorted(node.session._sims) == seeds
            assert not node.session.ready  # the first episode still starts from a timer
            node.destroy_node()
        for value, match in (('3,x', 'bad scene seed'), ('0-9', 'more than max_cached')):
            with pytest.raises(ValueError, match=match):
                SimNode(
                    '/preload_bad',
                    context=ctx,
                    parameter_overrides=[
                        Parameter('max_cached_scenes', value=3),
                        Parameter('preload_scenes', value=value),
                    ],
                )
    finally:
        ctx.try_shutdown()


def test_reward_parameters_set_the_base_reward(spawn, rclpy_node) -> None:
    """RAD's event reward through the node's `reward.<field>` parameters: a clean step earns
    exactly 0 (penalties only), where the default reward pays survival and progress; a bad
    value stops the node at start-up, naming the field."""
    from gsdrive_sim.core.reward import reward_parameter_args
    from training.rl.baselines import rad_reward_config

    ns = '/simreward'
    sim = start_sim(spawn, ns, *reward_parameter_args(rad_reward_config()))
    call = Client(rclpy_node, ns)
    assert call('reset', Reset.Request(scene_id='3', seed=1)).success
    res = call('step', Step.Request(action=action(4.0, 0.0)))
    assert res.success and not res.terminated, res.message
    assert res.reward == 0.0 and res.info.route_progress_m > 0
    assert sim.stop() == 0, sim.output()

    bad = spawn(
        [
            executable('gsdrive_sim', 'sim_node'),
            '--ros-args',
            '-r',
            '__ns:=/simreward_bad',
            '-p',
            'reward.collision_penalty:=-1.0',
        ],
        name='sim_bad',
    )
    assert bad.popen.wait(timeout=120) == 2
    assert 'collision_penalty' in bad.output()
