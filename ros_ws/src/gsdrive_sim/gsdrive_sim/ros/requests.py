"""The sim node's inbound side: requests and actions decoded, callbacks that never end it.

No request, message or tick may end the node: `CallbackGuard` wraps each callback so that
an exception no check foresaw is logged (the first of each kind with its traceback) and a
service answers it as `success: false` with the reason, as it answers a refused request.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from rclpy.node import Node

from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg
from gsdrive_interfaces.srv import Probe, Step
from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, EGO_FRAME, AnchorAction, StepReport
from gsdrive_msgs_py.ros import codecs
from gsdrive_sim.core.node_report import FailureLog
from gsdrive_sim.core.session import MAX_PROBE_CANDIDATES, SimSessionError


def refused(res: Any, why: Exception | str) -> Any:
    """`res` (a service response) answering a refused request: `success: false` and why."""
    res.success, res.message = False, str(why)
    return res


def validated_action(msg: AnchorActionMsg) -> AnchorAction:
    """An action message in the ego frame, on the sim's anchor grid (ValueError if not)."""
    action = codecs.action_from_msg(msg, expected_frame=EGO_FRAME)
    action.validate(DEFAULT_ANCHOR_GRID)
    return action


def action_waypoint(action: AnchorAction) -> np.ndarray:
    """The waypoint an action names, ego frame [m]."""
    return np.array([action.waypoint_x_m, action.waypoint_y_m])  # [2]


def probe_request(req: Probe.Request) -> tuple[np.ndarray, int, float]:
    """A probe request's candidate trajectories (ego frame [m], [K, T, 2]), horizon [steps]
    and discount.

    Raises:
        SimSessionError: More than `MAX_PROBE_CANDIDATES` (refused before decoding them).
        ValueError: A malformed trajectory message.
    """
    if len(req.candidates.mode_scores) > MAX_PROBE_CANDIDATES:
        raise SimSessionError(
            f'probe takes at most {MAX_PROBE_CANDIDATES} candidates, '
            f'got {len(req.candidates.mode_scores)}'
        )
    traj = codecs.trajectory_from_msg(req.candidates, expected_frame=EGO_FRAME)
    return traj.points_xy, int(req.horizon_steps), float(req.gamma)


def step_answered(res: Step.Response, out: StepReport, stamp_ns: int) -> Step.Response:
    """`res` answering a step that went to the observation at `stamp_ns` with `out`."""
    res.success = True
    res.reward, res.terminated, res.truncated = out.reward, out.terminated, out.truncated
    res.info = codecs.step_report_to_msg(out, stamp_ns)
    return res


class CallbackGuard:
    """Wraps a node's callbacks so that no exception ends the node."""

    def __init__(self, node: Node) -> None:
        self._node = node  # its logger is looked up at each failure
        self._failures = FailureLog()

    def unexpected(self, where: str, exc: Exception) -> str:
        """Log an exception no check foresaw (the first of each kind with its traceback);
        returns the one-line reason a response carries."""
        reason, trace = self._failures.report(where, exc)
        if trace is not None:
            self._node.get_logger().error(f'{reason} (the node keeps serving):\n' + trace)
        else:
            self._node.get_logger().error(reason, throttle_duration_sec=2.0)
        return reason

    def wrap(self, where: str, callback: Callable, srv: type | None = None) -> Callable:
        """`callback` with its unforeseen exceptions logged, not fatal; with `srv` (a
        service type) they are answered as `success: false` with the reason."""

        def run(*args):
            try:
                return callback(*args)
            except Exception as exc:  # noqa: BLE001 (no request, message or tick may end the node)
                reason = self.unexpected(where, exc)
                if srv is None:
                    return None
                out = srv.Response()
                out.success, out.message = False, reason
                return out

        return run
