"""Two stacks on one DDS domain, each moved with the standard `-r __ns:=`: two sim nodes
and two policy nodes drive in lockstep side by side, node names are unique, each policy
answers only its own sim, and TF stays in each namespace when remapped there. In one
process (the nodes get their command lines through `cli_args`, which rcl parses as it
does a process's), so the test takes seconds."""

from __future__ import annotations

import threading
import time

import pytest
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter

from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg
from gsdrive_msgs_py.core import Topics
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import RELIABLE_QOS

pytestmark = pytest.mark.ros
NAMESPACES = ('/sim0', '/sim1')


def test_two_sims_and_two_policies_side_by_side() -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from gsdrive_policy.ros.policy_node import PolicyNode
    from gsdrive_sim.ros.sim_node import SimNode

    ctx = rclpy.Context()
    ctx.init()
    stop = threading.Event()
    thread = None
    try:
        nodes = []
        for i, ns in enumerate(NAMESPACES):
            remaps = [
                '--ros-args',
                '-r',
                f'__ns:={ns}',
                '-r',
                '/tf:=tf',
                '-r',
                '/tf_static:=tf_static',
            ]
            nodes.append(
                SimNode(
                    context=ctx,
                    cli_args=remaps,
                    parameter_overrides=[
                        Parameter('width', value=64),
                        Parameter('height', value=32),
                        Parameter('scenario_seed', value=3 + i),
                        Parameter('lidar_stride', value=8),
                    ],
                )
            )
            nodes.append(PolicyNode(context=ctx, cli_args=['--ros-args', '-r', f'__ns:={ns}']))
        listener = rclpy.create_node('side_by_side', context=ctx)
        odoms: dict[str, list[int]] = {ns: [] for ns in NAMESPACES}
        actions: dict[str, list[int]] = {ns: [] for ns in NAMESPACES}
        for ns in NAMESPACES:
            t = Topics(ns)
            listener.create_subscription(
                Odometry,
                t.odometry,
                lambda m, ns=ns: odoms[ns].append(codecs.stamp_to_ns(m.header.stamp)),
                RELIABLE_QOS,
            )
            listener.create_subscription(
                AnchorActionMsg,
                t.action,
                lambda m, ns=ns: actions[ns].append(codecs.stamp_to_ns(m.header.stamp)),
                RELIABLE_QOS,
            )
        executor = SingleThreadedExecutor(context=ctx)
        for n in [*nodes, listener]:
            executor.add_node(n)

        def spin() -> None:
            while not stop.is_set():
                executor.spin_once(timeout_sec=0.05)

        thread = threading.Thread(target=spin, daemon=True)
        thread.start()
        deadline = time.monotonic() + 240
        while min(len(set(s)) for s in odoms.values()) < 4:
            assert time.monotonic() < deadline, {ns: sorted(set(s)) for ns, s in odoms.items()}
            time.sleep(0.1)

        # Both advanced by their own policy's actions, stamped with their own observations.
        for ns in NAMESPACES:
            assert set(actions[ns]) <= set(odoms[ns]), ns
        # Node names are unique per namespace: what `ros2 node list` shows.
        graph = listener.get_node_names_and_namespaces()
        full = [f'{n_ns.rstrip("/")}/{name}' for name, n_ns in graph]
        assert len(full) == len(set(full)), full
        for ns in NAMESPACES:
            assert {f'{ns}/gsdrive_sim', f'{ns}/gsdrive_policy'} <= set(full), full
        topics = dict(listener.get_topic_names_and_types())
        for ns in NAMESPACES:
            t = Topics(ns)
            for topic in (t.image('front'), t.lidar, t.srv_reset, f'{ns}/tf', f'{ns}/tf_static'):
                if topic == t.srv_reset:
                    services = dict(listener.get_service_names_and_types())
                    assert topic in services, sorted(services)
                else:
                    assert topic in topics, sorted(topics)
        # Remapped into the namespaces: none of these sims publishes the global /tf (another
        # ROS process on the machine may: only ours are asked about).
        global_tf = {
            (i.node_namespace, i.node_name) for i in listener.get_publishers_info_by_topic('/tf')
        }
        for ns in NAMESPACES:
            assert (ns, 'gsdrive_sim') not in global_tf, global_tf
            assert (ns, 'gsdrive_sim') in {
                (i.node_namespace, i.node_name)
                for i in listener.get_publishers_info_by_topic(f'{ns}/tf')
            }

        # The removed parameter is refused, naming the standard form.
        with pytest.raises(ValueError, match='__ns:=/elsewhere'):
            PolicyNode(
                context=ctx, parameter_overrides=[Parameter('namespace', value='/elsewhere')]
            )
    finally:
        stop.set()
        if thread is not None:
            thread.join(timeout=10)
        ctx.try_shutdown()
