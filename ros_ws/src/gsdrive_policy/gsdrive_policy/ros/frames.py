"""One frame of the policy node, message side: an input set decoded into core types, the
slow inputs' callbacks (camera info, rig, route and its edges), the messages that answer a
frame, the /diagnostics message, and the log of a frame left unanswered.

The decisions (hold for the route, which mode, what /diagnostics says) are
`gsdrive_policy.core.inputs`'; this module only converts and logs.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Path
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage

from gsdrive_interfaces.msg import CameraRig as CameraRigMsg
from gsdrive_msgs_py.core import EGO_FRAME, WORLD_FRAME, Detections, EgoState
from gsdrive_msgs_py.core.sync import SyncedSet
from gsdrive_msgs_py.ros import codecs
from gsdrive_policy.core.config import PolicyConfig
from gsdrive_policy.core.inputs import (
    HealthReport,
    InputHealth,
    NonFiniteOutputs,
    PolicyInputs,
    answer_of,
)
from gsdrive_policy.core.policy import PolicyOutput


def decode_image(inputs: PolicyInputs, cam: str, msg: object) -> np.ndarray:
    """Camera `cam`'s Image or CompressedImage, checked against its CameraInfo size and
    undistorted: [H, W, 3] uint8 rgb.

    Raises:
        ValueError: An image that does not decode or is not of its CameraInfo's size;
            the message names the camera.
    """
    intr, D, model, _ = inputs.camera(cam)
    try:
        decode = (
            codecs.compressed_image_from_msg
            if isinstance(msg, CompressedImage)
            else codecs.image_from_msg
        )
        img = decode(msg, expected_size=(intr.width, intr.height))
    except ValueError as exc:
        raise ValueError(f'camera {cam}: {exc}') from exc
    return codecs.undistort_image(img, intr, D, model)


def decode_input_set(
    items: Mapping[str, object], cameras: Sequence[str], inputs: PolicyInputs, use_images: bool
) -> tuple[EgoState, Detections | None, list[np.ndarray] | None]:
    """A synchronised set's odometry (`odom`), detections (`dets`, if any) and, for a
    policy that uses them, images (`cam:<name>`, in `cameras` order).

    Raises:
        ValueError: A message that does not decode (a bad frame, an image of the wrong size).
    """
    ego = codecs.ego_from_odometry(items['odom'], expected_frame=WORLD_FRAME)
    dets = items.get('dets')
    dets = codecs.detections_from_msg(dets) if dets is not None else None
    images = [decode_image(inputs, c, items[f'cam:{c}']) for c in cameras] if use_images else None
    return ego, dets, images


def answer_messages(out: PolicyOutput, stamp_ns: int, cfg: PolicyConfig) -> list[object]:
    """The trajectories, the plan (nav_msgs/Path) and the action answering the input set at
    `stamp_ns` (`core.inputs.answer_of`), in publishing order; all built before any goes
    out (all of a frame or nothing).

    Raises:
        NonFiniteOutputs: An output with NaN/inf.
        ValueError: Outputs that make no valid message; the message says nothing went out.
    """
    try:
        answer = answer_of(out, stamp_ns, cfg)
        return [
            codecs.trajectory_to_msg(answer.trajectories),
            codecs.plan_to_path(answer.plan_xy, stamp_ns, dt_s=cfg.spec.dt_s),
            codecs.action_to_msg(answer.action),
        ]
    except NonFiniteOutputs:
        raise  # its message says it all
    except ValueError as exc:
        raise ValueError(
            f'policy output at {stamp_ns} is invalid: {exc}: nothing published'
        ) from exc


def diagnostics_message(rep: HealthReport, node_name: str) -> DiagnosticArray:
    """The node's /diagnostics status `<node_name>: inputs`, stamped now (wall clock)."""
    status = DiagnosticStatus(
        name=f'{node_name}: inputs',
        hardware_id=node_name,
        level=rep.level,
        message=rep.message,
        values=[KeyValue(key=k, value=v) for k, v in rep.values],
    )
    return DiagnosticArray(header=codecs.header(time.time_ns(), ''), status=[status])


class SkipLog:
    """Frames left unanswered: counted in `InputHealth` and logged, throttled.

    rclpy throttles per call site and refuses a call site that changes severity, so each
    severity logs from its own line here; an exception out of a policy step is logged once
    per kind with its traceback (a programming error is not swallowed), later ones only
    counted.
    """

    def __init__(self, node: Node, health: InputHealth) -> None:
        self._node, self._health = node, health  # the node's logger: looked up at each log
        self._tracebacks_logged: set[str] = set()

    def skip(self, reason: str, level: bytes, message: str) -> None:
        """Count, log (throttled) and remember for /diagnostics a frame left unanswered."""
        text = self._health.skip(reason, level, message)
        if level == DiagnosticStatus.ERROR:
            self._node.get_logger().error(text, throttle_duration_sec=2.0)
        else:
            self._node.get_logger().warning(text, throttle_duration_sec=2.0)

    def step_error(self, stamp_ns: int, exc: Exception) -> None:
        """An exception out of a policy step (torch's RuntimeError, or a bug): skipped and
        reported; the first of each kind with its traceback."""
        kind = f'{type(exc).__module__}.{type(exc).__qualname__}'
        if kind not in self._tracebacks_logged:
            self._tracebacks_logged.add(kind)
            self._node.get_logger().error(
                f'policy step at {stamp_ns} raised {kind} (frame skipped; later ones are only '
                'counted):\n' + ''.join(traceback.format_exception(exc))
            )
        self.skip(
            'step_errors',
            DiagnosticStatus.ERROR,
            f'policy step at {stamp_ns} failed: {kind}: {exc}',
        )


class SlowInputs:
    """The callbacks of the inputs that are not synchronised by stamp: each camera's
    CameraInfo, the camera rig, the route and its two edges. Each decodes its message and
    hands it to `PolicyInputs`; a bad one is logged (throttled) and dropped, never raised.
    `run` answers an input set that was held for the route once the route has come."""

    def __init__(self, node: Node, inputs: PolicyInputs, run: Callable[[SyncedSet], None]):
        self._node, self._inputs, self._run = node, inputs, run

    def _warn(self, text: str) -> None:
        self._node.get_logger().warning(text, throttle_duration_sec=5.0)

    def camera_info(self, cam: str) -> Callable[[CameraInfo], None]:
        def on_info(msg: CameraInfo) -> None:
            try:
                intrinsics = codecs.intrinsics_from_camera_info(msg)
                self._inputs.camera_info_came(
                    cam, *intrinsics, msg.distortion_model, msg.header.frame_id
                )
            except ValueError as exc:
                self._warn(f'camera {cam}: bad CameraInfo: {exc}')

        return on_info

    def rig(self, msg: CameraRigMsg) -> None:
        try:
            rig = codecs.rig_from_msg(msg, expected_frame=EGO_FRAME)
        except ValueError as exc:
            self._warn(f'bad camera rig message: {exc}')
            return
        self._inputs.extrinsics = {c.name: c.T_ego_camera for c in rig.cameras}

    def route_part(self, part: str) -> Callable[[Path], None]:
        """The route ('route') or one of its edges ('left', 'right'), decoded; the core
        joins the three parts of one stamp."""

        def on_part(msg: Path) -> None:
            try:
                route = codecs.route_from_path(msg, expected_frame=WORLD_FRAME)
            except ValueError as exc:
                if part == 'route':
                    self._warn(f'bad route: {exc}')
                    return
                route = exc  # a bad edge still counts as its stamp's part: the join fails
            if part == 'route':
                update = self._inputs.route_came(route)
            else:
                stamp = codecs.stamp_to_ns(msg.header.stamp)
                update = self._inputs.edge_came(part, stamp, route)
            if update.error is not None:
                self._warn(f'bad route edges: {update.error}')
            if update.held is not None:  # the input set held for the route is answered now
                self._run(update.held)

        return on_part
