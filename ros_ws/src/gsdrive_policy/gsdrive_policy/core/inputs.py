"""What the policy node acts on, and what it reports: the pure half of `policy_node`.

The node decodes messages into the shared core types and logs; these classes decide.
`PolicyInputs` joins the route with its road edges, holds an input set until the route
came, assembles the camera rig and one input set's `Observation`; `answer_of` turns the
policy's output into the three outputs the node publishes; `InputHealth` counts answered
and skipped frames and decides what /diagnostics says.

The policy acts only with a route: until the (latched) route came it holds the latest
input set and answers it when the route comes, and /diagnostics lists `route` among the
missing inputs. A node that joined late used to answer its first camera frames with a
made-up straight road, as the route's transient-local delivery can trail the first images;
`require_route=False` keeps that fallback (50 m straight ahead) for camera topics with no
route source. A road-edge policy (`FusionConfig.use_road_edges`) acts only with a route
whose edges came (the three Paths of one publication, `route`, `route/left_edge` and
`route/right_edge`, of one stamp) and lists `route_edges` until they do; other policies
neither subscribe to the edges nor wait for them.

Between episodes (the sim's `sim/step_info` said the episode ended, and no new
observation came) missing inputs are no problem: /diagnostics says it waits, nothing warns.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch

from gsdrive_msgs_py.core import (
    AnchorAction,
    Camera,
    CameraIntrinsics,
    CameraRig,
    Detections,
    EgoState,
    MultiModeTrajectory,
    Route,
)
from gsdrive_msgs_py.core.convert import join_edges
from gsdrive_policy.core.config import PolicyConfig
from gsdrive_policy.core.observation import Observation, observation_from_core
from gsdrive_policy.core.policy import PolicyOutput

logger = logging.getLogger(__name__)

# StepInfo flags that end an episode (gsdrive_sim.core.sim.EPISODE_EVENTS).
EPISODE_END_FLAGS = (
    'collided_dynamic',
    'collided_static',
    'off_road',
    'deviated',
    'wrong_way',
    'route_complete',
    'time_limit',
)
# diagnostic_msgs/DiagnosticStatus levels, as its `level` field holds them.
OK, WARN, ERROR = b'\x00', b'\x01', b'\x02'
STRAIGHT_AHEAD_M = 50.0  # the route assumed without one (require_route=False)
RIG_MISMATCH = (
    'camera rig differs from the one the policy was trained on (intrinsics or extrinsics)'
)


class CameraCalibration(NamedTuple):
    """One camera's CameraInfo, decoded."""

    intrinsics: CameraIntrinsics
    D: np.ndarray  # [K] distortion coefficients
    distortion_model: str
    frame_id: str  # the camera's optical frame


class RouteUpdate(NamedTuple):
    """What a route message changed.

    Attributes:
        held: The input set held for the route (or its edges), to answer now; None when
            none was held or the route is not complete yet.
        error: Why the route's edges could not be joined to it (the three parts are then
            forgotten), else None.
    """

    held: Any | None = None
    error: ValueError | None = None


def straight_ahead(ego: EgoState, stamp_ns: int, length_m: float = STRAIGHT_AHEAD_M) -> Route:
    """A route `length_m` straight ahead of the ego (the fallback without a route source)."""
    return Route(
        stamp_ns,
        np.array(
            [
                [ego.x_m, ego.y_m],
                [
                    ego.x_m + length_m * np.cos(ego.yaw_rad),
                    ego.y_m + length_m * np.sin(ego.yaw_rad),
                ],
            ]
        ),
    )


def join_route_edges(route: Route, left: Route | ValueError, right: Route | ValueError) -> Route:
    """The route with its road edges, each decoded as a polyline of its own (or the error
    that decoding it raised), joined by `gsdrive_msgs_py.core.convert.join_edges`.

    Raises:
        ValueError: an edge that did not decode, or of another frame, stamp or length.
    """
    for edge in (left, right):
        if isinstance(edge, ValueError):
            raise edge
    return join_edges(route, left, right)


class PolicyInputs:
    """The route (joined with its edges), the input set held for it, the cameras'
    calibration and the observation of one input set.

    Args:
        cameras: Rig camera names, in the policy's order.
        cfg: The policy's config (`use_images`; `fusion.use_road_edges`: wait for edges).
        require_route: Hold input sets until a route came (False: act on 50 m straight
            ahead until one comes); always on for a road-edge policy.
        trained_rig: The rig the policy was trained on (None: not checked).
        device: Device of the observations' tensors.
        on_rig_mismatch: Called once, when the first rig assembled differs from
            `trained_rig` (default: a warning on this module's logger).
    """

    def __init__(
        self,
        cameras: Sequence[str],
        cfg: PolicyConfig,
        require_route: bool = True,
        trained_rig: CameraRig | None = None,
        device: torch.device | str = 'cpu',
        on_rig_mismatch: Callable[[], None] | None = None,
    ) -> None:
        self.cameras, self.cfg, self.device = list(cameras), cfg, device
        self.trained_rig = trained_rig
        self.needs_edges = cfg.fusion.use_road_edges
        self.require_route = bool(require_route) or self.needs_edges
        self.route: Route | None = None  # the latest route; with its edges once they came
        self.calibration: dict[str, CameraCalibration] = {}
        self.extrinsics: dict[str, np.ndarray] = {}  # camera -> T_ego_camera [4, 4]
        # The parts of the publication being joined: 'route', 'left', 'right' -> stamp, part.
        self._parts: dict[str, tuple[int, Route | ValueError]] = {}
        self._held: Any | None = None  # an input set waiting for the route (or its edges)
        self._rig_checked = False
        self._on_rig_mismatch = on_rig_mismatch or (lambda: logger.warning(RIG_MISMATCH))

    # ---- the route ------------------------------------------------------------------------
    def missing(self) -> list[str]:
        """What the policy still waits for ('route', 'route_edges'), else []."""
        if self.route is None:
            return ['route'] if self.require_route else []
        return ['route_edges'] if self.needs_edges and not self.route.has_edges else []

    def hold(self, synced: Any) -> bool:
        """True when the route (or its edges) is missing: `synced` is then held (replacing
        any held before) and answered once they came."""
        if self.missing():
            self._held = synced
            return True
        return False

    def route_came(self, route: Route) -> RouteUpdate:
        """A route (decoded). Each publication (a reset) sends the route and its two edges
        with one stamp, and every episode starts at the same sim time: so any part that
        comes drops the edges in force (they may be the last episode's), and the three
        parts of one stamp are joined once, then forgotten."""
        self.route = route
        if self.needs_edges:
            return self._join('route', route.stamp_ns, route)
        return self._release()

    def edge_came(self, side: str, stamp_ns: int, edge: Route | ValueError) -> RouteUpdate:
        """The `side` ('left' or 'right') road edge of the route stamped `stamp_ns`: its
        polyline, or the error decoding it raised (it still counts as that stamp's part,
        and its join fails with that error)."""
        if side not in ('left', 'right'):
            raise ValueError(f"a road edge is 'left' or 'right', got {side!r}")
        if self.route is not None:
            self.route = Route(self.route.stamp_ns, self.route.points_xy, self.route.frame_id)
        if self.needs_edges:
            return self._join(side, stamp_ns, edge)
        return self._release() if self.route is not None else RouteUpdate()

    def _join(self, part: str, stamp_ns: int, value: Route | ValueError) -> RouteUpdate:
        parts = self._parts
        parts[part] = (stamp_ns, value)
        if len(parts) < 3 or len({stamp for stamp, _ in parts.values()}) > 1:
            return RouteUpdate()
        try:
            self.route = join_route_edges(parts['route'][1], parts['left'][1], parts['right'][1])
        except ValueError as exc:
            return RouteUpdate(error=exc)
        finally:
            parts.clear()
        return self._release()

    def _release(self) -> RouteUpdate:
        held, self._held = self._held, None
        return RouteUpdate(held=held)

    # ---- cameras and the observation ------------------------------------------------------
    def camera_info_came(
        self,
        cam: str,
        intrinsics: CameraIntrinsics,
        D: np.ndarray,
        distortion_model: str,
        frame_id: str,
    ) -> None:
        """Camera `cam`'s CameraInfo, decoded (D: [K] distortion coefficients)."""
        self.calibration[cam] = CameraCalibration(intrinsics, D, distortion_model, frame_id)

    def camera(self, cam: str) -> CameraCalibration:
        """The calibration of camera `cam`; ValueError before its CameraInfo came."""
        if cam not in self.calibration:
            raise ValueError(f'camera {cam}: no CameraInfo yet')
        return self.calibration[cam]

    def rig(self) -> CameraRig:
        """The rig from the cameras' CameraInfo and extrinsics; the first one assembled is
        checked against the trained rig (at the trained rig's image size).

        Raises:
            ValueError: a camera without extrinsics or CameraInfo.
        """
        missing = [c for c in self.cameras if c not in self.extrinsics]
        if missing:
            raise ValueError(
                f'no extrinsics for cameras {missing} (rig topic or calibration_yaml)'
            )
        rig = CameraRig(
            tuple(
                Camera(c, self.camera(c).frame_id, self.camera(c).intrinsics, self.extrinsics[c])
                for c in self.cameras
            )
        )
        if self.trained_rig is not None and not self._rig_checked:
            size = self.trained_rig.cameras[0].intrinsics
            if rig.scaled(size.width, size.height).digest() != self.trained_rig.digest():
                self._on_rig_mismatch()
            self._rig_checked = True
        return rig

    def observation(
        self,
        stamp_ns: int,
        ego: EgoState,
        detections: Detections | None,
        images: Sequence[np.ndarray] | None,
    ) -> Observation:
        """The observation of one input set (stamped `stamp_ns`), with the route in force
        (or, without one, 50 m straight ahead).

        Args:
            images: One [H, W, 3] uint8 RGB image per camera, undistorted, in `cameras`
                order; None for an image-free policy.
        Raises:
            ValueError: inputs the policy cannot take (no extrinsics, wrong sizes, ...).
        """
        route = self.route or straight_ahead(ego, stamp_ns)
        rig = self.rig() if self.cfg.use_images else None
        return observation_from_core(images, rig, ego, route, detections, self.cfg, self.device)


class PolicyAnswer(NamedTuple):
    """What the node publishes for one input set."""

    trajectories: MultiModeTrajectory
    plan_xy: np.ndarray  # [T, 2] the chosen mode's waypoints, ego frame [m]
    action: AnchorAction


class NonFiniteOutputs(ValueError):
    """The policy's output has NaN/inf; the message says which and that nothing goes out."""


def answer_of(out: PolicyOutput, stamp_ns: int, cfg: PolicyConfig) -> PolicyAnswer:
    """The outputs of one policy step (batch 1), stamped with its input set's stamp; the
    chosen mode is the most probable one.

    Raises:
        NonFiniteOutputs: trajectories or mode probabilities with NaN/inf.
        ValueError: outputs that make no valid trajectory or action.
    """
    traj = out.trajectories[0].float().cpu().numpy()  # [M, T, 2]
    probs = out.mode_probs[0].float().cpu().numpy()  # [M]
    bad = [
        name
        for name, v in (('trajectories', traj), ('mode probabilities', probs))
        if not np.isfinite(v).all()
    ]
    if bad:
        raise NonFiniteOutputs(
            f'policy output at {stamp_ns} has NaN/inf {" and ".join(bad)} '
            '(is the checkpoint broken?): nothing published'
        )
    best = int(probs.argmax())
    return PolicyAnswer(
        MultiModeTrajectory(stamp_ns, traj, probs, cfg.spec.dt_s, best),
        traj[best],
        AnchorAction.from_indices(cfg.grid, int(out.action_x[0]), int(out.action_y[0]), stamp_ns),
    )


class HealthReport(NamedTuple):
    """What /diagnostics says now.

    Attributes:
        level: A DiagnosticStatus level (OK, WARN, ERROR).
        message: The status message.
        warn: The node's output is stale: log `message` as a warning too.
        values: The status's key-value pairs, in order.
    """

    level: bytes
    message: str
    warn: bool
    values: tuple[tuple[str, str], ...]


class InputHealth:
    """Counters of answered and skipped frames and the decision of what /diagnostics says.

    Times are monotonic seconds (`now_s`), arrival times monotonic nanoseconds.

    Args:
        stale_after_ns: Outputs (and inputs) missing this long are reported.
        now_s: The start.
    """

    def __init__(self, stale_after_ns: int, now_s: float) -> None:
        self.stale_after_ns = int(stale_after_ns)
        self.outputs = 0
        # Frames not answered, by reason; the worst problem since the last report.
        self.skipped = {'bad_inputs': 0, 'nonfinite_outputs': 0, 'step_errors': 0}
        self._problem: tuple[bytes, str] | None = None
        self.last_output_s = self.last_input_s = now_s
        self.episode_over = False  # the sim said the episode ended; no input came since
        self.episode_end_ns = -1  # the stamp of that episode's last observation

    def input_came(self, stamp_ns: int, now_s: float) -> None:
        """An input message stamped `stamp_ns`: one of another stamp than the ended
        episode's last observation is the next episode's."""
        self.last_input_s = now_s
        if self.episode_over and stamp_ns != self.episode_end_ns:
            self.episode_over = False

    def episode_ended(self, stamp_ns: int) -> None:
        """The sim's step report at `stamp_ns` ended the episode: inputs stop until the next
        reset (lockstep without auto_reset), which is no missing input."""
        self.episode_over, self.episode_end_ns = True, stamp_ns

    def answered(self, now_s: float) -> None:
        self.last_output_s = now_s
        self.outputs += 1

    def skip(self, reason: str, level: bytes, message: str) -> str:
        """Count a frame left unanswered and remember it for the next report (the worst of
        them wins); returns the text to log."""
        self.skipped[reason] += 1
        if self._problem is None or level >= self._problem[0]:
            self._problem = (level, message)
        return f'{message} ({reason}: {self.skipped[reason]} frames so far)'

    def report(
        self,
        now_s: float,
        missing: list[str],
        last_arrival_ns: dict[str, int],
        dropped_sets: int,
        time_jumps: int,
    ) -> HealthReport:
        """The status now; forgets the skips reported.

        Args:
            missing: Inputs never received (the synchronizer's streams, the route).
            last_arrival_ns: Stream -> when its last message came [ns, monotonic].
            dropped_sets, time_jumps: The synchronizer's counters.
        """
        stale = now_s - self.last_output_s > self.stale_after_ns / 1e9
        late = [s for s, t in last_arrival_ns.items() if now_s * 1e9 - t > self.stale_after_ns]
        level, message = OK, 'ok'
        # No episode runs: the last one ended and nothing arrived since its last observation.
        if self.episode_over and now_s - self.last_input_s > self.stale_after_ns / 1e9:
            stale, message = False, 'episode ended: waiting for the next one'
        if stale:
            level = WARN
            message = (
                f'no output for {now_s - self.last_output_s:.1f} s; missing {missing or late}'
            )
        problem, self._problem = self._problem, None  # the worst skip since the last report
        if problem is not None and problem[0] >= level:
            level, message = problem
        values = (
            ('outputs', str(self.outputs)),
            ('skipped_frames', str(sum(self.skipped.values()))),
            *((k, str(v)) for k, v in self.skipped.items()),
            ('dropped_sets', str(dropped_sets)),
            ('time_jumps', str(time_jumps)),
            ('missing', ','.join(missing)),
            ('late', ','.join(late)),
        )
        return HealthReport(level, message, stale, values)
