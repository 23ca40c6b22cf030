"""The sim node and the policy node outlive bad peers: garbage actions and a policy killed
mid-episode (lockstep and realtime), and a sim that is stopped and started again."""

from __future__ import annotations

import math
import os
import signal

import pytest
from nav_msgs.msg import Odometry

from conftest import executable, wait_for_services, wait_until
from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg
from gsdrive_interfaces.srv import Reset, Step
from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, AnchorAction, Topics
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import RELIABLE_QOS

pytestmark = pytest.mark.ros
GRID = DEFAULT_ANCHOR_GRID
EPOCH_NS = 1_000_000_000  # sim time of every episode's first observation
STEP_NS = 500_000_000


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
            *extra,
        ],
        name='sim',
    )
    proc.wait_for_output('reset: procedural scenario 3', 120)
    return proc


def start_policy(spawn, ns: str):
    """The policy node with the shipped default policy (`image_free_map`)."""
    return spawn(
        [executable('gsdrive_policy', 'policy_node'), '--ros-args', '-r', f'__ns:={ns}'],
        name='policy',
    )


def kill(proc) -> None:
    os.killpg(proc.popen.pid, signal.SIGKILL)
    proc.popen.wait(timeout=30)


def action(stamp_ns: int) -> AnchorActionMsg:
    """A valid action: a few metres straight ahead."""
    ix, iy = GRID.nearest(4.0, 0.0)
    return codecs.action_to_msg(AnchorAction.from_indices(GRID, int(ix), int(iy), stamp_ns))


def garbage(stamp_ns: int) -> list[AnchorActionMsg]:
    """Every kind of bad action for the observation at stamp_ns, those with well-formed
    actions but stamps of no observation (from the future, from before the episode) last."""
    nan, outside, other_grid, other_frame = (action(stamp_ns) for _ in range(4))
    nan.waypoint_x_m = math.nan
    outside.anchor_x_index = GRID.num_x + 3
    other_grid.anchor_grid_hash = 'not-the-grid'
    other_frame.header.frame_id = 'map'
    return [nan, outside, other_grid, other_frame, action(stamp_ns + 10 * STEP_NS), action(0)]


class Stamps:
    """Odometry the sim publishes: (stamp, speed) per observation."""

    def __init__(self, node, ns: str) -> None:
        self.seen: list[tuple[int, float]] = []
        node.create_subscription(Odometry, Topics(ns).odometry, self._on, RELIABLE_QOS)

    def _on(self, msg: Odometry) -> None:
        self.seen.append((codecs.stamp_to_ns(msg.header.stamp), msg.twist.twist.linear.x))

    def since(self, mark: int) -> list[int]:
        return [s for s, _ in self.seen[mark:]]


def call(node, ns: str, srv, name: str, request):
    client = node.create_client(srv, getattr(Topics(ns), f'srv_{name}'))
    wait_for_services([client])
    future = client.call_async(request)
    wait_until(future.done, 60, f'{name} response')
    return future.result()


def send_garbage(node, ns: str, sim, stamp_ns: int) -> None:
    pub = node.create_publisher(AnchorActionMsg, Topics(ns).action, RELIABLE_QOS)
    wait_until(lambda: pub.get_subscription_count() > 0, 30, 'sim subscribes to actions')
    for msg in garbage(stamp_ns):
        pub.publish(msg)
    wait_until(lambda: 'rejected action' in sim.output(), 30, 'the sim rejecting garbage')
    wait_until(
        lambda: 'ignoring action for stamp' in sim.output(),
        30,
        'the sim ignoring actions that answer no observation',
    )
    node.destroy_publisher(pub)


@pytest.mark.timeout(300)
def test_lockstep_sim_outlives_garbage_and_a_killed_policy(spawn, rclpy_node) -> None:
    ns = '/res_lock'
    odom = Stamps(rclpy_node, ns)
    sim = start_sim(spawn, ns, '-p', 'mode:=lockstep', '-p', 'lockstep_republish_s:=0.5')
    wait_until(lambda: odom.seen, 30, 'the first observation')
    send_garbage(rclpy_node, ns, sim, EPOCH_NS)
    assert max(odom.since(0)) == EPOCH_NS  # nothing of it moved the sim

    policy = start_policy(spawn, ns)
    wait_until(lambda: max(odom.since(0)) >= EPOCH_NS + 2 * STEP_NS, 60, 'the policy driving')
    kill(policy)  # mid-episode, maybe with an observation in flight
    # The sim still serves: a reset and a step by service both succeed.
    res = call(rclpy_node, ns, Reset, 'reset', Reset.Request(scene_id='3', seed=1))
    assert res.success, res.message
    res = call(rclpy_node, ns, Step, 'step', Step.Request(action=action(EPOCH_NS)))
    assert res.success, res.message
    # A new policy drives on: the sim republishes the observation nobody answered.
    mark = len(odom.seen)
    policy = start_policy(spawn, ns)
    wait_until(
        lambda: any(s >= EPOCH_NS + 3 * STEP_NS for s in odom.since(mark)),
        60,
        'the new policy driving',
    )
    assert sim.popen.poll() is None
    assert policy.stop() == 0, policy.output()
    assert sim.stop() == 0, sim.output()


@pytest.mark.timeout(300)
def test_realtime_sim_outlives_garbage_and_a_killed_policy(spawn, rclpy_node) -> None:
    ns = '/res_rt'
    t = Topics(ns)
    odom = Stamps(rclpy_node, ns)
    actions: list[int] = []
    rclpy_node.create_subscription(
        AnchorActionMsg,
        t.action,
        lambda m: actions.append(codecs.stamp_to_ns(m.header.stamp)),
        RELIABLE_QOS,
    )
    # Reactive agents yield to a stopping ego (logged ones could rear-end it); auto_reset
    # keeps it ticking whatever the policy does to the episode.
    sim = start_sim(
        spawn,
        ns,
        '-p',
        'mode:=realtime',
        '-p',
        'rate_hz:=4.0',
        '-p',
        'stale_action_timeout_s:=0.5',
        '-p',
        'reactive_agents:=true',
        '-p',
        'auto_reset:=true',
    )
    wait_until(lambda: odom.seen, 30, 'the first observation')
    send_garbage(rclpy_node, ns, sim, odom.seen[-1][0])

    policy = start_policy(spawn, ns)
    # The policy answers the sim's observations (those answers are what the sim steps with).
    wait_until(lambda: len(set(actions) & set(odom.since(0))) >= 3, 60, 'the policy acting')
    braked = sim.output().count('braking')  # before the kill: the warning may come at once
    kill(policy)
    mark = len(odom.seen)
    # Without actions it keeps ticking, brakes to a stop and says so (the warning is
    # throttled to one per 2 s, so one from a hiccup just before the kill can hold it back).
    wait_until(
        lambda: (
            len(odom.seen) >= mark + 8
            and odom.seen[-1][1] < 0.5
            and sim.output().count('braking') > braked
        ),
        60,
        'ticks that brake to a stop, and the warning',
    )
    # A new policy acts on it again.
    mark = len(odom.seen)
    policy = start_policy(spawn, ns)
    wait_until(lambda: len(set(actions) & set(odom.since(mark))) >= 3, 60, 'the new policy acting')
    assert sim.popen.poll() is None
    assert policy.stop() == 0, policy.output()
    assert sim.stop() == 0, sim.output()


@pytest.mark.timeout(300)
def test_policy_outlives_a_sim_restart(spawn, rclpy_node) -> None:
    ns = '/res_restart'
    t = Topics(ns)
    # What the policy answered (stamps): its publisher outlives the sims, so nothing of it is
    # lost while a new sim is being discovered (the policy may drive a whole short episode
    # before this test's odometry subscription matches a new sim).
    answered: list[int] = []
    rclpy_node.create_subscription(
        AnchorActionMsg,
        t.action,
        lambda m: answered.append(codecs.stamp_to_ns(m.header.stamp)),
        RELIABLE_QOS,
    )
    policy = start_policy(spawn, ns)
    policy.wait_for_output('ready', 60)
    # No checkpoint given: the default that ships with the package (its route edges come
    # from the sim).
    assert "policy 'image_free_map' from " in policy.output()
    assert 'models/dagger_image_free_map.pt' in policy.output()
    wait_until(lambda: rclpy_node.count_publishers(t.action) > 0, 30, 'the policy node')
    first_steps = {EPOCH_NS + k * STEP_NS for k in range(3)}
    sim_args = ('-p', 'mode:=lockstep', '-p', 'lockstep_republish_s:=0.5')
    sim = start_sim(spawn, ns, *sim_args)
    wait_until(lambda: first_steps <= set(answered), 60, 'the policy driving the first sim')
    assert sim.stop(signal.SIGTERM) == 0, sim.output()
    mark = len(answered)
    sim = start_sim(spawn, ns, *sim_args)
    # The new sim's time starts at 1 s again: the policy notices and drives it.
    wait_until(
        lambda: first_steps <= set(answered[mark:]), 60, 'the policy driving the restarted sim'
    )
    assert 'input time jumped back' in policy.output()
    assert policy.popen.poll() is None
    assert policy.stop() == 0, policy.output()
    assert sim.stop() == 0, sim.output()
