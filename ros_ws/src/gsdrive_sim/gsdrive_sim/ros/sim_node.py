"""`ros2 run gsdrive_sim sim_node`: the GSDrive simulator as a ROS 2 node.

Publishes what the offline episode writer records (`gsdrive_sim.ros.publishing`: cameras,
rig, route and road edges, detections, odometry, `lidar/points`, `clock`, `/tf`,
`/tf_static`). Serves reset / step / snapshot / restore / probe: a request that fails, for
any reason, is answered with `success: false` and the reason, and the node keeps serving.

Names are relative: the node starts in `/gsdrive`, and `--ros-args -r __ns:=/sim1` moves it
(node, topics, services). TF stays global, as tf2 wants it; several sims on one domain each
keep theirs with `-r /tf:=tf -r /tf_static:=tf_static` (nav2's multi-robot form).

Modes (`mode`; the rules are `gsdrive_sim.core.action_gate`'s): lockstep (default) steps
when an action answering the latest observation arrives on `<ns>/policy/action` (or a
trainer calls `step`); realtime steps at `rate_hz` with the latest action, and brakes
after `stale_action_timeout_s` without one. The base reward is the parameters
`reward.<field>`, one double per `RewardConfig` field (`reward_parameter_args`).

    ros2 run gsdrive_sim sim_node --ros-args -p scenario_seed:=3 -p mode:=lockstep
    ros2 run gsdrive_sim sim_node --ros-args -r __ns:=/sim1       # a second one beside it
"""

from __future__ import annotations

import time

import numpy as np
from rclpy.node import Node

from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg
from gsdrive_interfaces.srv import Probe, Reset, Restore, Snapshot, Step
from gsdrive_msgs_py.core import StepReport, nuscenes_rig
from gsdrive_msgs_py.ros import codecs, contract
from gsdrive_msgs_py.ros.spin import run_node
from gsdrive_sim.core.action_gate import ActionGate, Decision, Do
from gsdrive_sim.core.node_config import SIM_NODE_PARAMETERS, SimNodeConfig
from gsdrive_sim.core.node_report import episode_end_message
from gsdrive_sim.core.session import SimSession, SimSessionError, release_freed_memory
from gsdrive_sim.core.snapshots import SnapshotError, SnapshotStore
from gsdrive_sim.ros import requests
from gsdrive_sim.ros.publishing import SimOutbox


class SimNode(Node):
    """A shell around `SimSession` and `ActionGate`: parameters, publishers, services, timers."""

    def __init__(self, namespace: str = contract.DEFAULT_NAMESPACE, **node_kwargs: object) -> None:
        """`namespace`: the default one (`-r __ns:=` overrides it); `node_kwargs` go to rclpy's
        Node (a `context`, `parameter_overrides`: how a test builds one in-process)."""
        super().__init__('gsdrive_sim', namespace=namespace, **node_kwargs)
        contract.refuse_namespace_parameter(self)
        params = contract.declare_startup_parameters(self, SIM_NODE_PARAMETERS)
        self.config = c = SimNodeConfig.from_parameters(params)
        self.topics = t = contract.Topics.relative_names()
        self.rig = nuscenes_rig(c.width, c.height)
        self.session = SimSession(c.session, self.rig)
        if n := len(c.session.preload_scenes):  # before any service: not ready until built
            self.get_logger().info(f'preloaded {n} scenes in {self.session.preload():.1f} s')
        self.snapshots: SnapshotStore = SnapshotStore(c.max_snapshots)
        self.gate = ActionGate(c.gate, time.monotonic())
        self.out = SimOutbox.for_node(self, self.session, self.gate, self.rig, t, c.lidar_stride)
        self.guard = g = requests.CallbackGuard(self)
        for srv, name, handler in (
            (Reset, t.srv_reset, self._on_reset),
            (Step, t.srv_step, self._on_step),
            (Snapshot, t.srv_snapshot, self._on_snapshot),
            (Restore, t.srv_restore, self._on_restore),
            (Probe, t.srv_probe, self._on_probe),
        ):
            self.create_service(srv, name, g.wrap(name, handler, srv))
        qos = contract.publisher_qos(t, t.action)
        self.create_subscription(AnchorActionMsg, t.action, g.wrap(t.action, self._on_action), qos)
        self._scene_id = ''  # the scene of the last reset (auto_reset repeats it)
        # The first episode starts from a timer: no heavy work in __init__.
        self._start_timer = self.create_timer(0.0, self._start)
        if c.gate.mode == 'realtime':
            self.create_timer(1.0 / c.rate_hz, g.wrap('tick', self._on_tick))
        elif c.gate.republish_s > 0:
            self.create_timer(min(c.gate.republish_s, 0.25), g.wrap('republish', self._on_idle))
        self.get_logger().info(f'sim node in {c.gate.mode} mode under {self.get_namespace()}')

    # The gate's stamps and the publishers by topic (tests read them here).
    _observed_ns = property(lambda self: self.gate.observed_ns)
    _previous_ns = property(lambda self: self.gate.previous_ns)
    _pubs = property(lambda self: self.out.publishers.by_topic)

    # ---- episode control -----------------------------------------------------------------
    def _start(self) -> None:
        self._start_timer.cancel()
        try:
            self._reset('', 0)
        except SimSessionError as exc:
            self.get_logger().error(f'could not start the first episode: {exc}')

    def _reset(self, scene_id: str, seed: int) -> str:
        summary = self.session.reset(scene_id, seed)
        self._scene_id = scene_id
        release_freed_memory()  # the last episode's heap: a long run's RSS stays flat
        self.snapshots.new_episode()
        self.gate.new_timeline(time.monotonic())
        self.out.static()
        self.out.observation()
        self.get_logger().info(f'reset: {summary}')
        return summary

    def _advance(self, waypoint_xy: np.ndarray) -> StepReport:
        out = self.session.step(waypoint_xy)
        self.out.step_report(out)
        self.out.observation()
        if out.terminated or out.truncated:
            t, auto_reset = self.topics, self.config.auto_reset
            self.get_logger().info(episode_end_message(out, t.step_info, t.srv_reset, auto_reset))
            if self.config.auto_reset:  # the scene of the last reset, with the next seed
                try:
                    self._reset(self._scene_id, self.session.seed + 1)
                except SimSessionError as exc:
                    self.get_logger().error(f'auto_reset failed: {exc}')
        return out

    # ---- services --------------------------------------------------------------------------
    def _on_reset(self, req: Reset.Request, res: Reset.Response) -> Reset.Response:
        try:
            res.message = self._reset(req.scene_id, int(req.seed))
        except SimSessionError as exc:
            self.get_logger().error(f'reset failed: {exc}')
            return requests.refused(res, exc)
        res.success, res.stamp = True, codecs.ns_to_stamp(self.session.stamp_ns())
        return res

    def _on_step(self, req: Step.Request, res: Step.Response) -> Step.Response:
        try:
            out = self._advance(requests.action_waypoint(requests.validated_action(req.action)))
        except (ValueError, SimSessionError) as exc:
            return requests.refused(res, exc)
        return requests.step_answered(res, out, self.session.stamp_ns())

    def _on_snapshot(self, req: Snapshot.Request, res: Snapshot.Response) -> Snapshot.Response:
        if not self.session.ready:
            return requests.refused(res, 'no episode: call reset first')
        res.success, res.token = True, self.snapshots.put(self.session.state)
        return res

    def _on_restore(self, req: Restore.Request, res: Restore.Response) -> Restore.Response:
        try:
            self.session.restore(self.snapshots.get(req.token))
        except SnapshotError as exc:
            return requests.refused(res, exc)
        self.gate.new_timeline(time.monotonic())
        self.out.observation()
        res.success, res.stamp = True, codecs.ns_to_stamp(self.session.stamp_ns())
        return res

    def _on_probe(self, req: Probe.Request, res: Probe.Response) -> Probe.Response:
        try:
            res.returns = self.session.probe(*requests.probe_request(req)).tolist()
        except (ValueError, SimSessionError) as exc:
            return requests.refused(res, exc)
        res.success = True
        return res

    # ---- actions -----------------------------------------------------------------------------
    def _on_action(self, msg: AnchorActionMsg) -> None:
        try:
            action = requests.validated_action(msg)
        except ValueError as exc:
            self.get_logger().warning(f'rejected action: {exc}', throttle_duration_sec=2.0)
            return
        decision = self.gate.on_action(action, self.session.running_stamp_ns(), time.monotonic())
        try:
            self._execute(decision)
        except SimSessionError as exc:
            self.get_logger().warning(str(exc), throttle_duration_sec=2.0)

    def _on_idle(self) -> None:
        self._execute(self.gate.on_idle(self.session.running_stamp_ns(), time.monotonic()))

    def _on_tick(self) -> None:
        running = self.session.running_stamp_ns() is not None
        self._execute(self.gate.on_tick(running, time.monotonic()))

    def _execute(self, d: Decision) -> None:
        """Log what the gate says, then do what it decided."""
        waypoint = self.session.braking_waypoint() if d.do is Do.BRAKE else d.waypoint_xy
        if d.warning is not None:
            self.get_logger().warning(d.warning)
        if d.info is not None:
            self.get_logger().info(d.info)
        if d.do in (Do.STEP, Do.BRAKE):
            self._advance(waypoint)
        elif d.do is Do.RESEND:
            self.out.send(d.messages)  # the same messages: nothing to render again
        elif d.do is Do.PUBLISH:
            self.out.observation()


def main(args: list[str] | None = None) -> None:
    run_node(SimNode, args, 'gsdrive_sim')


if __name__ == '__main__':
    main()
