"""The policy node, its route and the road edges (`route/left_edge`, `route/right_edge`).

A road-edge policy (`FusionConfig.use_road_edges`: the `_map` configs) joins the three
Paths of one publication into its route and, until all three came, holds its input set and
lists the edges among its missing inputs; an old policy neither subscribes nor waits. In one
process, the node's callbacks called directly: no DDS traffic, seconds.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray

from gsdrive_msgs_py.core import Detections, EgoState, Route
from gsdrive_msgs_py.core.sync import SyncedSet
from gsdrive_msgs_py.ros import codecs
from gsdrive_policy.core.checkpoint import load_checkpoint, save_checkpoint
from gsdrive_policy.core.config import get_config
from gsdrive_policy.core.observation import observation_from_core
from gsdrive_policy.core.policy import GSDrivePolicy

pytestmark = pytest.mark.ros
T0 = 1_000_000_000  # every episode's route stamp (the sim epoch)
PTS = np.stack([np.arange(0.0, 120.0, 2.0), 0.02 * np.arange(0.0, 120.0, 2.0)], axis=1)


def _route(left_m: float, right_m: float, stamp_ns: int = T0) -> Route:
    return Route(
        stamp_ns, PTS, left_edge_xy=PTS + (0.0, left_m), right_edge_xy=PTS - (0.0, right_m)
    )


@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp('ckpt')
    out = {}
    for name in ('image_free_map', 'image_free'):
        out[name] = root / f'{name}.pt'
        save_checkpoint(out[name], GSDrivePolicy(get_config(name), seed=0), step=0)
    return out


@pytest.fixture
def context() -> Iterator[object]:
    import rclpy

    ctx = rclpy.Context()
    ctx.init()
    try:
        yield ctx
    finally:
        ctx.try_shutdown()


class Node:
    """A policy node whose actions and /diagnostics are collected, not published."""

    def __init__(self, context: object, checkpoint: Path, ns: str, **params: object) -> None:
        from rclpy.parameter import Parameter

        from gsdrive_policy.ros.policy_node import PolicyNode

        self.node = PolicyNode(
            ns,
            context=context,
            parameter_overrides=[
                Parameter('checkpoint', value=str(checkpoint)),
                *(Parameter(k, value=v) for k, v in params.items()),
            ],
        )
        self.actions: list = []
        self.reports: list[DiagnosticArray] = []
        self.node.pub_action.publish = self.actions.append
        self.node.pub_diag.publish = self.reports.append

    def publish(
        self,
        route: Route,
        parts: tuple[str, ...] = ('route', 'left', 'right'),
        edge_stamp_ns: int | None = None,
    ) -> None:
        """The route's messages, in the order given."""
        left, right = codecs.route_edges_to_paths(route)
        msgs = {'route': codecs.route_to_path(route), 'left': left, 'right': right}
        if edge_stamp_ns is not None:
            for side in ('left', 'right'):
                msgs[side].header.stamp = codecs.ns_to_stamp(edge_stamp_ns)
        for part in parts:
            self.node.slow_inputs.route_part(part)(msgs[part])

    def frame(self, k: int) -> tuple[int, EgoState, Detections]:
        """Input set k (odometry and detections): handed to the node as the synchroniser
        would."""
        stamp = T0 + k * 500_000_000
        ego = EgoState(stamp, 2.0 * k, 0.04 * k, 0.02, 4.0, 0.01)
        dets = Detections(
            stamp,
            center_m=[[12.0, 2.5, 0.8]],
            size_m=[[4.5, 1.9, 1.6]],
            yaw_rad=[0.1],
            velocity_mps=[[3.0, 0.0, 0.0]],
            category=['car'],
            track_id=[1],
            score=[1.0],
        )
        self.node._run(
            SyncedSet(
                stamp,
                {'odom': codecs.ego_to_odometry(ego), 'dets': codecs.detections_to_msg(dets)},
                {},
            )
        )
        return stamp, ego, dets

    def missing(self) -> list[str]:
        self.node._report()
        values = {kv.key: kv.value for kv in self.reports[-1].status[0].values}
        return values['missing'].split(',')

    def subscribed(self) -> set[str]:
        return {s.topic_name for s in self.node.subscriptions}

    def destroy(self) -> None:
        self.node.destroy_node()


def _expected(checkpoint: Path, ego: EgoState, route: Route, dets: Detections) -> tuple[int, int]:
    """The anchor indices the policy takes in-process on these inputs (as received)."""
    ck = load_checkpoint(checkpoint)
    ego = codecs.ego_from_odometry(codecs.ego_to_odometry(ego))
    dets = codecs.detections_from_msg(codecs.detections_to_msg(dets))
    out = ck.policy.act(observation_from_core(None, None, ego, route, dets, ck.config))
    return int(out.action_x[0]), int(out.action_y[0])


def _indices(msg: object) -> tuple[int, int]:
    return msg.anchor_x_index, msg.anchor_y_index


def test_a_road_edge_policy_waits_for_the_edges_of_its_route(context, checkpoints) -> None:
    path = checkpoints['image_free_map']
    node = Node(context, path, '/edges_map')
    try:
        assert {'/edges_map/route/left_edge', '/edges_map/route/right_edge'} <= node.subscribed()
        node.frame(0)  # no route at all: held, and /diagnostics says what is missing
        assert not node.actions and 'route' in node.missing()
        first = _route(4.0, 3.0)
        node.publish(first, ('route', 'left'))
        stamp, ego, dets = node.frame(1)  # replaces the held set of frame 0
        assert not node.actions and 'route_edges' in node.missing()
        node.publish(first, ('right',))  # the edges came: the held set is answered
        assert [codecs.stamp_to_ns(a.header.stamp) for a in node.actions] == [stamp]
        assert node.node.route == first and 'route_edges' not in node.missing()
        assert _indices(node.actions[-1]) == _expected(path, ego, first, dets)
        stamp, ego, dets = node.frame(2)
        assert len(node.actions) == 2 and _indices(node.actions[-1]) == _expected(
            path, ego, first, dets
        )
        # The next episode's route, stamped as the last one (the sim epoch): its first
        # part to come drops the old edges, so nothing acts on the old road.
        wider = _route(6.5, 5.0)
        node.publish(wider, ('left',))
        assert not node.node.route.has_edges
        node.frame(1)
        assert len(node.actions) == 2
        node.publish(wider, ('right', 'route'))
        assert len(node.actions) == 3 and node.node.route == wider
        np.testing.assert_array_equal(node.node.route.left_edge_xy, wider.left_edge_xy)
        # Edges of another stamp than the route's are not joined to it.
        node.publish(first, edge_stamp_ns=T0 + 1)
        node.frame(3)
        assert len(node.actions) == 3 and 'route_edges' in node.missing()
    finally:
        node.destroy()


def test_an_old_policy_neither_subscribes_to_the_edges_nor_waits(context, checkpoints) -> None:
    path = checkpoints['image_free']
    node = Node(context, path, '/edges_old')
    try:
        assert not {t for t in node.subscribed() if t.endswith('_edge')}
        route = _route(4.0, 3.0)
        node.publish(route, ('route',))
        stamp, ego, dets = node.frame(1)
        assert [codecs.stamp_to_ns(a.header.stamp) for a in node.actions] == [stamp]
        assert 'route_edges' not in node.missing() and not node.node.route.has_edges
        plain = Route(route.stamp_ns, route.points_xy)
        assert _indices(node.actions[-1]) == _expected(path, ego, plain, dets)
        with torch.no_grad():  # and the edges would change nothing for it
            assert _expected(path, ego, route, dets) == _expected(path, ego, plain, dets)
    finally:
        node.destroy()


def test_a_policy_holds_its_first_input_set_until_the_route_came(context, checkpoints) -> None:
    """A node that joins late can get the sim's images and odometry before the latched
    route: it answers them with the route once it came, never with a made-up road (a
    race `make demo` once showed as a different first action)."""
    path = checkpoints['image_free']
    node = Node(context, path, '/route_wait')
    try:
        node.frame(0)
        stamp, ego, dets = node.frame(1)  # replaces the held set of frame 0
        assert not node.actions and 'route' in node.missing()
        node.publish(_route(4.0, 3.0), ('route',))
        assert [codecs.stamp_to_ns(a.header.stamp) for a in node.actions] == [stamp]
        assert _indices(node.actions[-1]) == _expected(path, ego, Route(T0, PTS), dets)
        assert 'route' not in node.missing()
    finally:
        node.destroy()
    # Opted out (camera topics with no route source): it acts at once on 50 m straight ahead.
    node = Node(context, path, '/route_free', require_route=False)
    try:
        stamp, ego, dets = node.frame(1)
        assert [codecs.stamp_to_ns(a.header.stamp) for a in node.actions] == [stamp]
        assert 'route' not in node.missing()
        ahead = Route(
            stamp,
            np.array(
                [
                    [ego.x_m, ego.y_m],
                    [ego.x_m + 50 * np.cos(ego.yaw_rad), ego.y_m + 50 * np.sin(ego.yaw_rad)],
                ]
            ),
        )
        assert _indices(node.actions[-1]) == _expected(path, ego, ahead, dets)
    finally:
        node.destroy()
