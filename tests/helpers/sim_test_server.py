"""A small stand-in simulator serving the gsdrive_interfaces services (tests only).

Its "world" is a point moving along x: a step moves it to the action's waypoint x, the
reward is the progress made. It validates requests the way the real sim node must (NaN
action, wrong anchor grid, unknown or stale snapshot token, step after termination) so the
types and codecs are exercised across two processes. The driving-simulation issue puts
the real implementation into gsdrive_sim's sim node.

    python sim_test_server.py --namespace /testsim
"""

from __future__ import annotations

import argparse
import faulthandler
import itertools
import signal
from collections import OrderedDict

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from gsdrive_interfaces.srv import Probe, Reset, Restore, Snapshot, Step
from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, Topics
from gsdrive_msgs_py.ros import codecs

STEP_NS = 500_000_000
EPISODE_STEPS = 4


class TestSimServer(Node):
    def __init__(self, namespace: str, max_snapshots: int) -> None:
        super().__init__('sim_test_server')
        t = Topics(namespace)
        self.create_service(Reset, t.srv_reset, self.reset)
        self.create_service(Step, t.srv_step, self.step)
        self.create_service(Snapshot, t.srv_snapshot, self.snapshot)
        self.create_service(Restore, t.srv_restore, self.restore)
        self.create_service(Probe, t.srv_probe, self.probe)
        self.max_snapshots = max_snapshots
        self.tokens = itertools.count()
        self.episode = 0
        self.state = None  # (x_m, step_index)
        self.snapshots: OrderedDict[str, tuple[int, tuple[float, int]]] = OrderedDict()
        self.get_logger().info('test sim server ready')

    def stamp_ns(self) -> int:
        return 1_000_000_000 + self.state[1] * STEP_NS

    def reset(self, req: Reset.Request, res: Reset.Response) -> Reset.Response:
        if req.scene_id.startswith('missing'):
            res.success, res.message = False, f'scene {req.scene_id!r} not found'
            return res
        self.episode += 1
        self.state = (float(req.seed % 7), 0)
        res.success, res.message = True, f'episode {self.episode}'
        res.stamp = codecs.ns_to_stamp(self.stamp_ns())
        return res

    def step(self, req: Step.Request, res: Step.Response) -> Step.Response:
        if self.state is None:
            res.success, res.message = False, 'no episode: call reset first'
            return res
        if self.state[1] >= EPISODE_STEPS:
            res.success, res.message = False, 'episode is over: call reset'
            return res
        try:
            action = codecs.action_from_msg(req.action, expected_frame='base_link')
            action.validate(DEFAULT_ANCHOR_GRID)
        except ValueError as exc:
            res.success, res.message = False, f'bad action: {exc}'
            return res
        x, k = self.state
        progress = max(action.waypoint_x_m, 0.0)
        self.state = (x + progress, k + 1)
        res.success, res.reward = True, progress
        res.truncated = self.state[1] >= EPISODE_STEPS
        res.info.step_index = self.state[1]
        res.info.reward_progress = progress
        res.info.progress_m = progress
        res.info.route_progress_m = self.state[0]
        res.info.time_limit = res.truncated
        res.info.stamp = codecs.ns_to_stamp(self.stamp_ns())
        return res

    def snapshot(self, req: Snapshot.Request, res: Snapshot.Response) -> Snapshot.Response:
        if self.state is None:
            res.success, res.message = False, 'no episode: call reset first'
            return res
        token = f'snap-{next(self.tokens)}'
        self.snapshots[token] = (self.episode, self.state)
        while len(self.snapshots) > self.max_snapshots:
            self.snapshots.popitem(last=False)
        res.success, res.token = True, token
        return res

    def restore(self, req: Restore.Request, res: Restore.Response) -> Restore.Response:
        entry = self.snapshots.get(req.token)
        if entry is None:
            res.success, res.message = False, f'unknown or evicted snapshot token {req.token!r}'
        elif entry[0] != self.episode:
            res.success, res.message = False, f'token {req.token!r} is from before a reset'
        else:
            self.state = entry[1]
            res.success = True
            res.stamp = codecs.ns_to_stamp(self.stamp_ns())
        return res

    def probe(self, req: Probe.Request, res: Probe.Response) -> Probe.Response:
        try:
            traj = codecs.trajectory_from_msg(req.candidates, expected_frame='base_link')
        except ValueError as exc:
            res.success, res.message = False, f'bad candidates: {exc}'
            return res
        if req.horizon_steps == 0 or not 0.0 < req.gamma <= 1.0:
            res.success = False
            res.message = f'horizon {req.horizon_steps} and gamma {req.gamma} must be > 0, (0, 1]'
            return res
        # Progress per step along x, constant velocity beyond the last point.
        x = np.concatenate([np.zeros((traj.num_modes, 1)), traj.points_xy[:, :, 0]], axis=1)
        steps = np.diff(x, axis=1)
        h = int(req.horizon_steps)
        if h > steps.shape[1]:
            steps = np.concatenate([steps, np.repeat(steps[:, -1:], h - steps.shape[1], 1)], 1)
        disc = req.gamma ** np.arange(h)
        res.returns = [float(v) for v in (steps[:, :h] * disc).sum(axis=1)]
        res.success = True
        return res


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument('--namespace', default='/gsdrive')
    parser.add_argument('--max-snapshots', type=int, default=2)
    args, ros_args = parser.parse_known_args()
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # conftest's Proc.stop on a hang
    rclpy.init(args=ros_args)
    node = TestSimServer(args.namespace, args.max_snapshots)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
