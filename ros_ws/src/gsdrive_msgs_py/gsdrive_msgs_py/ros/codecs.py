"""Codecs between the core types and ROS 2 messages (rclpy message classes).

Encoders live here; decoders are the message-module-free functions of
`gsdrive_msgs_py.core.convert`, re-exported below, so `x == decode(encode(x))` exactly
for every type (tested).
"""

from __future__ import annotations

import array
import math

import numpy as np
from builtin_interfaces.msg import Duration as DurationMsg
from builtin_interfaces.msg import Time
from geometry_msgs.msg import (
    Point,
    Pose,
    PoseStamped,
    Quaternion,
    Transform,
    TransformStamped,
    Vector3,
)
from nav_msgs.msg import Odometry, Path
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from gsdrive_interfaces.msg import AgentDetection, AgentDetectionArray, CameraExtrinsic, StepInfo
from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg
from gsdrive_interfaces.msg import CameraRig as CameraRigMsg
from gsdrive_interfaces.msg import MultiModeTrajectory as MultiModeTrajectoryMsg
from gsdrive_msgs_py.core.convert import (  # noqa: F401  (re-exported decoders)
    FrameMismatch,
    ImageFormatError,
    action_from_msg,
    check_frame,
    compressed_image_from_msg,
    detections_from_msg,
    ego_from_odometry,
    image_from_msg,
    intrinsics_from_camera_info,
    plan_from_path,
    points_from_pointcloud2,
    rig_from_msg,
    route_from_path,
    route_with_edges,
    stamp_to_ns,
    trajectory_from_msg,
    transform_to_matrix,
    undistort_image,
    yaw_from_quaternion,
)
from gsdrive_msgs_py.core.geometry import rotmat_to_quat_wxyz, yaw_to_quat_wxyz
from gsdrive_msgs_py.core.names import EGO_FRAME, WORLD_FRAME
from gsdrive_msgs_py.core.rig import CameraIntrinsics, CameraRig
from gsdrive_msgs_py.core.types import (
    STEP_REWARD_TERMS,
    AnchorAction,
    Detections,
    EgoState,
    MultiModeTrajectory,
    Route,
    StepReport,
    canonical_category,
)


def ns_to_stamp(stamp_ns: int) -> Time:
    if stamp_ns < 0:
        raise ValueError(f'stamps must be >= 0 ns, got {stamp_ns}')
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def header(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


def image_to_msg(image: np.ndarray, stamp_ns: int, frame_id: str) -> Image:
    """[H, W, 3] uint8 RGB -> sensor_msgs/Image rgb8 (one memcpy)."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ImageFormatError(
            f'image must be [H, W, 3] uint8, got {list(image.shape)} {image.dtype}'
        )
    h, w, _ = image.shape
    return Image(
        header=header(stamp_ns, frame_id),
        height=h,
        width=w,
        encoding='rgb8',
        is_bigendian=0,
        step=3 * w,
        data=array.array('B', np.ascontiguousarray(image).tobytes()),
    )


def points_to_pointcloud2(
    points: np.ndarray,  # [P, 3]
    stamp_ns: int,
    frame_id: str = EGO_FRAME,
) -> PointCloud2:
    """[P, 3] x, y, z [m] -> an unorganised sensor_msgs/PointCloud2 of float32 x, y, z."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f'points must be [P, 3], got {list(pts.shape)}')
    if not np.isfinite(pts).all():
        raise ValueError('points hold NaN/inf')
    pts = np.ascontiguousarray(pts, dtype='<f4')
    fields = [
        PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
        for i, n in enumerate('xyz')
    ]
    return PointCloud2(
        header=header(stamp_ns, frame_id),
        height=1,
        width=pts.shape[0],
        fields=fields,
        is_bigendian=False,
        point_step=12,
        row_step=12 * pts.shape[0],
        data=array.array('B', pts.tobytes()),
        is_dense=True,
    )


def compressed_image_to_msg(
    image: np.ndarray, stamp_ns: int, frame_id: str, fmt: str = 'jpeg', jpeg_quality: int = 90
) -> CompressedImage:
    """[H, W, 3] uint8 RGB -> sensor_msgs/CompressedImage ('jpeg' or 'png')."""
    import cv2

    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ImageFormatError(
            f'image must be [H, W, 3] uint8, got {list(image.shape)} {image.dtype}'
        )
    if fmt not in ('jpeg', 'png'):
        raise ImageFormatError(f'compressed format must be jpeg or png, got {fmt!r}')
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if fmt == 'jpeg' else []
    ok, buf = cv2.imencode(
        '.jpg' if fmt == 'jpeg' else '.png', np.ascontiguousarray(image[:, :, ::-1]), params
    )
    if not ok:
        raise ImageFormatError(f'cv2 could not encode a {fmt} image')
    return CompressedImage(
        header=header(stamp_ns, frame_id), format=fmt, data=array.array('B', buf.tobytes())
    )


def camera_info_to_msg(intr: CameraIntrinsics, stamp_ns: int, frame_id: str) -> CameraInfo:
    """Pinhole intrinsics -> CameraInfo (plumb_bob, D = 0, R = I, P = [K | 0])."""
    K = intr.K
    P = np.zeros((3, 4))
    P[:, :3] = K
    return CameraInfo(
        header=header(stamp_ns, frame_id),
        height=intr.height,
        width=intr.width,
        distortion_model='plumb_bob',
        d=[0.0] * 5,
        k=K.reshape(-1).tolist(),
        r=np.eye(3).reshape(-1).tolist(),
        p=P.reshape(-1).tolist(),
    )


def _quaternion(wxyz: tuple[float, float, float, float]) -> Quaternion:
    return Quaternion(w=wxyz[0], x=wxyz[1], y=wxyz[2], z=wxyz[3])


def yaw_to_quaternion(yaw_rad: float) -> Quaternion:
    return _quaternion(yaw_to_quat_wxyz(yaw_rad))


def matrix_to_transform(T: np.ndarray) -> Transform:
    """[4, 4] homogeneous matrix -> geometry_msgs/Transform."""
    return Transform(
        translation=Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        rotation=_quaternion(rotmat_to_quat_wxyz(np.asarray(T)[:3, :3])),
    )


def rig_to_msg(rig: CameraRig, stamp_ns: int, frame_id: str = EGO_FRAME) -> CameraRigMsg:
    return CameraRigMsg(
        header=header(stamp_ns, frame_id),
        cameras=[
            CameraExtrinsic(
                name=c.name,
                frame_id=c.frame_id,
                transform_ego_camera=matrix_to_transform(c.T_ego_camera),
                width=c.intrinsics.width,
                height=c.intrinsics.height,
                k=c.intrinsics.K.reshape(-1).tolist(),
            )
            for c in rig.cameras
        ],
    )


def detections_to_msg(dets: Detections) -> AgentDetectionArray:
    out = []
    for i in range(len(dets)):
        c, s, v = dets.center_m[i], dets.size_m[i], dets.velocity_mps[i]
        out.append(
            AgentDetection(
                center=Point(x=float(c[0]), y=float(c[1]), z=float(c[2])),
                size=Vector3(x=float(s[0]), y=float(s[1]), z=float(s[2])),
                yaw_rad=float(dets.yaw_rad[i]),
                velocity=Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2])),
                category=dets.category[i],
                track_id=int(dets.track_id[i]),
                score=float(dets.score[i]),
            )
        )
    return AgentDetectionArray(header=header(dets.stamp_ns, dets.frame_id), detections=out)


# Marker colour per category (`canonical_category`: aliases take their class's colour).
_CATEGORY_RGB = {
    'car': (0.2, 0.6, 1.0),
    'truck': (0.1, 0.3, 0.9),
    'bus': (0.5, 0.2, 0.9),
    'pedestrian': (1.0, 0.6, 0.1),
    'bicycle': (1.0, 0.9, 0.1),
    'motorcycle': (0.9, 0.8, 0.3),
    'barrier': (0.8, 0.2, 0.2),
    'cone': (1.0, 0.4, 0.4),
    'other': (0.7, 0.7, 0.7),
}


def detections_to_markers(dets: Detections, lifetime_s: float = 0.6) -> MarkerArray:
    """A MarkerArray mirror of detections (a box and a label per agent) for RViz/Foxglove.

    The first marker is DELETEALL so agents that left the scene disappear.
    """
    hdr = header(dets.stamp_ns, dets.frame_id)
    life_ns = int(round(lifetime_s * 1e9))
    life = DurationMsg(sec=life_ns // 1_000_000_000, nanosec=life_ns % 1_000_000_000)
    markers = [Marker(header=hdr, ns='gsdrive_agents', id=0, action=Marker.DELETEALL)]
    for i in range(len(dets)):
        c, s = dets.center_m[i], dets.size_m[i]
        r, g, b = _CATEGORY_RGB[canonical_category(dets.category[i])]
        pose = Pose(
            position=Point(x=float(c[0]), y=float(c[1]), z=float(c[2])),
            orientation=yaw_to_quaternion(float(dets.yaw_rad[i])),
        )
        tid = int(dets.track_id[i])
        markers.append(
            Marker(
                header=hdr,
                ns='gsdrive_agents',
                id=2 * tid + 1,
                type=Marker.CUBE,
                action=Marker.ADD,
                pose=pose,
                scale=Vector3(
                    x=max(float(s[0]), 1e-3), y=max(float(s[1]), 1e-3), z=max(float(s[2]), 1e-3)
                ),
                color=ColorRGBA(r=r, g=g, b=b, a=0.5),
                lifetime=life,
            )
        )
        label_pose = Pose(
            position=Point(x=float(c[0]), y=float(c[1]), z=float(c[2] + 0.5 * s[2] + 0.5))
        )
        markers.append(
            Marker(
                header=hdr,
                ns='gsdrive_agent_labels',
                id=2 * tid + 2,
                type=Marker.TEXT_VIEW_FACING,
                action=Marker.ADD,
                pose=label_pose,
                scale=Vector3(x=0.0, y=0.0, z=0.8),
                color=ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0),
                text=f'{dets.category[i]} {tid}',
                lifetime=life,
            )
        )
    return MarkerArray(markers=markers)


def trajectory_to_msg(traj: MultiModeTrajectory) -> MultiModeTrajectoryMsg:
    return MultiModeTrajectoryMsg(
        header=header(traj.stamp_ns, traj.frame_id),
        num_points=traj.num_points,
        dt_s=float(traj.dt_s),
        points_xy=array.array('f', traj.points_xy.astype(np.float32).tobytes()),
        mode_scores=array.array('f', traj.mode_scores.astype(np.float32).tobytes()),
        chosen_mode=int(traj.chosen_mode),
    )


def plan_to_path(
    points_xy: np.ndarray, stamp_ns: int, frame_id: str = EGO_FRAME, dt_s: float = 0.5
) -> Path:
    """[T, 2] waypoints -> nav_msgs/Path; pose i is stamped stamp + (i + 1) * dt_s and
    oriented along the segment that reaches it."""
    pts = np.asarray(points_xy, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f'plan must be [T, 2], got {list(pts.shape)}')
    if not np.isfinite(pts).all():
        raise ValueError('plan contains NaN/inf')
    prev = np.vstack([np.zeros((1, 2)), pts[:-1]])
    return Path(
        header=header(stamp_ns, frame_id),
        poses=[
            PoseStamped(
                header=header(stamp_ns + int(round((i + 1) * dt_s * 1e9)), frame_id),
                pose=Pose(
                    position=Point(x=float(p[0]), y=float(p[1]), z=0.0),
                    orientation=yaw_to_quaternion(math.atan2(p[1] - q[1], p[0] - q[0])),
                ),
            )
            for i, (p, q) in enumerate(zip(pts, prev, strict=True))
        ],
    )


def action_to_msg(action: AnchorAction) -> AnchorActionMsg:
    return AnchorActionMsg(
        header=header(action.stamp_ns, action.frame_id),
        anchor_x_index=int(action.index_x),
        anchor_y_index=int(action.index_y),
        waypoint_x_m=float(action.waypoint_x_m),
        waypoint_y_m=float(action.waypoint_y_m),
        anchor_grid_hash=action.grid_hash,
    )


def step_report_to_msg(report: StepReport, stamp_ns: int) -> StepInfo:
    """A step's report as gsdrive_interfaces/StepInfo, stamped with the state it led to
    (its reward, terminated and truncated travel beside it, in the step service's answer).
    """
    return StepInfo(
        stamp=ns_to_stamp(stamp_ns),
        step_index=report.step_index,
        **{f'reward_{name}': report.terms[name] for name in STEP_REWARD_TERMS},
        collided_dynamic=report.collided_dynamic,
        collided_static=report.collided_static,
        off_road=report.off_road,
        deviated=report.deviated,
        wrong_way=report.wrong_way,
        route_complete=report.route_complete,
        time_limit=report.time_limit,
        progress_m=report.progress_m,
        route_progress_m=report.route_progress_m,
        lateral_offset_m=report.lateral_offset_m,
        heading_error_rad=report.heading_error_rad,
    )


def ego_to_odometry(ego: EgoState, child_frame_id: str = EGO_FRAME) -> Odometry:
    """EgoState -> nav_msgs/Odometry: pose in the world frame, twist in the ego frame."""
    msg = Odometry(header=header(ego.stamp_ns, ego.frame_id), child_frame_id=child_frame_id)
    msg.pose.pose = Pose(
        position=Point(x=ego.x_m, y=ego.y_m, z=ego.z_m), orientation=yaw_to_quaternion(ego.yaw_rad)
    )
    msg.twist.twist.linear.x = float(ego.speed_mps)
    msg.twist.twist.angular.z = float(ego.yaw_rate_rps)
    return msg


def route_to_path(route: Route) -> Path:
    pts = route.points_xy
    nxt = np.vstack([pts[1:], 2 * pts[-1:] - pts[-2:-1]])
    return Path(
        header=header(route.stamp_ns, route.frame_id),
        poses=[
            PoseStamped(
                header=header(route.stamp_ns, route.frame_id),
                pose=Pose(
                    position=Point(x=float(p[0]), y=float(p[1]), z=0.0),
                    orientation=yaw_to_quaternion(math.atan2(n[1] - p[1], n[0] - p[0])),
                ),
            )
            for p, n in zip(pts, nxt, strict=True)
        ],
    )


def route_edges_to_paths(route: Route) -> tuple[Path, Path]:
    """The route's road edges as two nav_msgs/Path (left, right), stamped and framed as
    the route (`Topics.route_left_edge`, `route_right_edge`; `route_with_edges` decodes).

    Raises:
        ValueError: the route has no edges.
    """
    if not route.has_edges:
        raise ValueError('the route carries no road edges')
    return (
        route_to_path(Route(route.stamp_ns, route.left_edge_xy, route.frame_id)),
        route_to_path(Route(route.stamp_ns, route.right_edge_xy, route.frame_id)),
    )


def clock_msg(stamp_ns: int) -> Clock:
    return Clock(clock=ns_to_stamp(stamp_ns))


def rig_transforms(
    rig: CameraRig, stamp_ns: int, parent_frame: str = EGO_FRAME
) -> list[TransformStamped]:
    """Static transforms ego -> each camera's optical frame (for /tf_static)."""
    return [
        TransformStamped(
            header=header(stamp_ns, parent_frame),
            child_frame_id=c.frame_id,
            transform=matrix_to_transform(c.T_ego_camera),
        )
        for c in rig.cameras
    ]


def ego_transform(ego: EgoState, child_frame_id: str = EGO_FRAME) -> TransformStamped:
    """World -> ego transform (for /tf)."""
    return TransformStamped(
        header=header(ego.stamp_ns, ego.frame_id or WORLD_FRAME),
        child_frame_id=child_frame_id,
        transform=matrix_to_transform(ego.T_world_ego),
    )
