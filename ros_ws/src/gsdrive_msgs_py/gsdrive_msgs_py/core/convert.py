"""Decode ROS 2 messages into the core types, without importing any message module.

These functions read fields by their ROS names, so they take rclpy message objects (live
nodes), rosbags dataclasses (the MCAP episode reader) and mcap_ros2 decoded objects alike:
one decoder per type for the whole stack. The encoders (core -> rclpy message) live in
`gsdrive_msgs_py.ros.codecs`, which re-exports these.

Every decoder validates what it reads and raises `ValueError` (or the subclasses below)
naming the problem: wrong encoding, size mismatch, NaN/inf, wrong frame.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gsdrive_msgs_py.core.geometry import quat_wxyz_to_rotmat, quat_wxyz_to_yaw
from gsdrive_msgs_py.core.rig import Camera, CameraIntrinsics, CameraRig
from gsdrive_msgs_py.core.types import (
    AnchorAction,
    Detections,
    EgoState,
    MultiModeTrajectory,
    Route,
)


class FrameMismatch(ValueError):
    """A message arrived in another frame than the one its consumer works in."""


class ImageFormatError(ValueError):
    """An image message has an unsupported encoding or inconsistent size fields."""


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def check_frame(msg: Any, expected_frame: str | None, what: str) -> None:
    """Raise FrameMismatch when msg.header.frame_id differs from `expected_frame`."""
    if expected_frame is not None and msg.header.frame_id != expected_frame:
        raise FrameMismatch(
            f'{what} is in frame {msg.header.frame_id!r}, expected {expected_frame!r}'
        )


def _bytes_view(data: Any) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8)
    return np.frombuffer(memoryview(data), dtype=np.uint8)


SUPPORTED_ENCODINGS = ('rgb8', 'bgr8')


def image_from_msg(msg: Any, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """sensor_msgs/Image (rgb8 or bgr8) -> [H, W, 3] uint8 RGB (a copy).

    Args:
        msg: The Image message.
        expected_size: (width, height) the consumer needs; a different size is an error.
    Returns:
        [H, W, 3] uint8 array in RGB order.
    """
    enc = msg.encoding
    if enc not in SUPPORTED_ENCODINGS:
        raise ImageFormatError(f'image encoding {enc!r} not supported (use {SUPPORTED_ENCODINGS})')
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise ImageFormatError(f'image has empty size {w}x{h}')
    if step < 3 * w:
        raise ImageFormatError(f'image step {step} is smaller than 3 * width = {3 * w}')
    data = _bytes_view(msg.data)
    if data.size != step * h:
        raise ImageFormatError(
            f'image data has {data.size} bytes, expected step * height = {step} * {h} = {step * h}'
        )
    if expected_size is not None and (w, h) != tuple(expected_size):
        raise ImageFormatError(f'image is {w}x{h}, expected {expected_size[0]}x{expected_size[1]}')
    img = data.reshape(h, step)[:, : 3 * w].reshape(h, w, 3)
    if enc == 'bgr8':
        img = img[:, :, ::-1]
    return np.ascontiguousarray(img)


def intrinsics_from_camera_info(msg: Any) -> tuple[CameraIntrinsics, np.ndarray]:
    """sensor_msgs/CameraInfo -> (intrinsics, distortion coefficients D).

    A consumer that cannot undistort should check that D is all zeros.
    """
    K = np.asarray(msg.k, dtype=np.float64)
    if K.shape != (9,) or not np.isfinite(K).all():
        raise ValueError(f'CameraInfo.k must be 9 finite numbers, got {K.tolist()}')
    D = np.asarray(msg.d, dtype=np.float64).reshape(-1)
    if not np.isfinite(D).all():
        raise ValueError('CameraInfo.d contains NaN/inf')
    if D.size and msg.distortion_model not in ('plumb_bob', 'rational_polynomial', 'equidistant'):
        raise ValueError(f'unsupported distortion model {msg.distortion_model!r}')
    return CameraIntrinsics.from_K(K, int(msg.width), int(msg.height)), D


def transform_to_matrix(t: Any) -> np.ndarray:  # [4, 4]
    """geometry_msgs/Transform -> homogeneous matrix."""
    T = np.eye(4)
    q = t.rotation
    T[:3, :3] = quat_wxyz_to_rotmat(float(q.w), float(q.x), float(q.y), float(q.z))
    T[:3, 3] = (float(t.translation.x), float(t.translation.y), float(t.translation.z))
    if not np.isfinite(T).all():
        raise ValueError('transform has NaN/inf')
    return T


def yaw_from_quaternion(q: Any) -> float:
    return quat_wxyz_to_yaw(float(q.w), float(q.x), float(q.y), float(q.z))


def rig_from_msg(msg: Any, expected_frame: str | None = None) -> CameraRig:
    """gsdrive_interfaces/CameraRig -> CameraRig."""
    check_frame(msg, expected_frame, 'camera rig')
    cams = []
    for c in msg.cameras:
        intr = CameraIntrinsics.from_K(
            np.asarray(c.k, dtype=np.float64), int(c.width), int(c.height)
        )
        cams.append(Camera(c.name, c.frame_id, intr, transform_to_matrix(c.transform_ego_camera)))
    return CameraRig(tuple(cams))


def detections_from_msg(msg: Any, expected_frame: str | None = None) -> Detections:
    """gsdrive_interfaces/AgentDetectionArray -> Detections."""
    check_frame(msg, expected_frame, 'detections')
    dets = msg.detections
    n = len(dets)
    return Detections(
        stamp_ns=stamp_to_ns(msg.header.stamp),
        frame_id=msg.header.frame_id,
        center_m=np.array(
            [(d.center.x, d.center.y, d.center.z) for d in dets], dtype=np.float64
        ).reshape(n, 3),
        size_m=np.array([(d.size.x, d.size.y, d.size.z) for d in dets], dtype=np.float64).reshape(
            n, 3
        ),
        yaw_rad=np.array([d.yaw_rad for d in dets], dtype=np.float64),
        velocity_mps=np.array(
            [(d.velocity.x, d.velocity.y, d.velocity.z) for d in dets], dtype=np.float64
        ).reshape(n, 3),
        category=tuple(d.category for d in dets),
        track_id=np.array([d.track_id for d in dets], dtype=np.uint32),
        score=np.array([d.score for d in dets], dtype=np.float32),
    )


def trajectory_from_msg(msg: Any, expected_frame: str | None = None) -> MultiModeTrajectory:
    """gsdrive_interfaces/MultiModeTrajectory -> MultiModeTrajectory."""
    check_frame(msg, expected_frame, 'trajectory')
    scores = np.asarray(msg.mode_scores, dtype=np.float32)
    pts = np.asarray(msg.points_xy, dtype=np.float32)
    m, t = scores.shape[0], int(msg.num_points)
    if m == 0 or t == 0 or pts.size != m * t * 2:
        raise ValueError(
            f'trajectory has {pts.size} coordinates, expected modes * points * 2 = {m} * {t} * 2'
        )
    return MultiModeTrajectory(
        stamp_ns=stamp_to_ns(msg.header.stamp),
        points_xy=pts.reshape(m, t, 2),
        mode_scores=scores,
        dt_s=float(msg.dt_s),
        chosen_mode=int(msg.chosen_mode),
        frame_id=msg.header.frame_id,
    )


def action_from_msg(msg: Any, expected_frame: str | None = None) -> AnchorAction:
    """gsdrive_interfaces/AnchorAction -> AnchorAction (validate it against a grid next)."""
    check_frame(msg, expected_frame, 'action')
    return AnchorAction(
        stamp_ns=stamp_to_ns(msg.header.stamp),
        index_x=int(msg.anchor_x_index),
        index_y=int(msg.anchor_y_index),
        waypoint_x_m=float(msg.waypoint_x_m),
        waypoint_y_m=float(msg.waypoint_y_m),
        grid_hash=str(msg.anchor_grid_hash),
        frame_id=msg.header.frame_id,
    )


def ego_from_odometry(
    msg: Any, expected_frame: str | None = None, expected_child_frame: str | None = None
) -> EgoState:
    """nav_msgs/Odometry -> EgoState (speed = twist.linear.x, yaw rate = twist.angular.z)."""
    check_frame(msg, expected_frame, 'odometry')
    if expected_child_frame is not None and msg.child_frame_id != expected_child_frame:
        raise FrameMismatch(
            f'odometry child frame is {msg.child_frame_id!r}, expected {expected_child_frame!r}'
        )
    p = msg.pose.pose.position
    return EgoState(
        stamp_ns=stamp_to_ns(msg.header.stamp),
        x_m=float(p.x),
        y_m=float(p.y),
        z_m=float(p.z),
        yaw_rad=yaw_from_quaternion(msg.pose.pose.orientation),
        speed_mps=float(msg.twist.twist.linear.x),
        yaw_rate_rps=float(msg.twist.twist.angular.z),
        frame_id=msg.header.frame_id,
    )


def route_from_path(msg: Any, expected_frame: str | None = None) -> Route:
    """nav_msgs/Path -> Route (the x, y of every pose)."""
    check_frame(msg, expected_frame, 'route')
    pts = np.array(
        [(ps.pose.position.x, ps.pose.position.y) for ps in msg.poses], dtype=np.float64
    ).reshape(-1, 2)
    return Route(
        stamp_ns=stamp_to_ns(msg.header.stamp), points_xy=pts, frame_id=msg.header.frame_id
    )


def route_with_edges(route: Route, left_msg: Any, right_msg: Any) -> Route:
    """A route with its road edges from the two edge Paths (`Topics.route_left_edge`,
    `route_right_edge`), which must carry the route's stamp, frame and vertex count.

    Raises:
        ValueError: an edge Path of another stamp, frame or length than the route.
    """
    return join_edges(
        route,
        route_from_path(left_msg, expected_frame=route.frame_id),
        route_from_path(right_msg, expected_frame=route.frame_id),
    )


def join_edges(route: Route, left: Route, right: Route) -> Route:
    """A route with its road edges, each already decoded as a polyline (`route_from_path`);
    they must carry the route's frame, stamp and vertex count.

    Raises:
        FrameMismatch: an edge in another frame; ValueError: of another stamp or length.
    """
    edges = []
    for side, edge in (('left', left), ('right', right)):
        if edge.frame_id != route.frame_id:
            raise FrameMismatch(
                f'route is in frame {edge.frame_id!r}, expected {route.frame_id!r}'
            )
        if edge.stamp_ns != route.stamp_ns:
            raise ValueError(
                f'{side} road edge stamped {edge.stamp_ns}, the route {route.stamp_ns}'
            )
        if edge.points_xy.shape != route.points_xy.shape:
            raise ValueError(
                f'{side} road edge has {edge.points_xy.shape[0]} points, the '
                f'route {route.points_xy.shape[0]}'
            )
        edges.append(edge.points_xy)
    return Route(route.stamp_ns, route.points_xy, route.frame_id, edges[0], edges[1])


def plan_from_path(msg: Any, expected_frame: str | None = None) -> np.ndarray:  # [T, 2]
    """nav_msgs/Path of the chosen plan -> [T, 2] waypoints."""
    check_frame(msg, expected_frame, 'plan')
    pts = np.array(
        [(ps.pose.position.x, ps.pose.position.y) for ps in msg.poses], dtype=np.float64
    ).reshape(-1, 2)
    if not np.isfinite(pts).all():
        raise ValueError('plan contains NaN/inf')
    return pts


def compressed_image_from_msg(
    msg: Any, expected_size: tuple[int, int] | None = None
) -> np.ndarray:
    """sensor_msgs/CompressedImage (jpeg or png) -> [H, W, 3] uint8 RGB.

    The `format` field may be 'jpeg', 'png' or image_transport's 'bgr8; jpeg compressed
    bgr8' form; the payload itself is what cv2 decodes.
    """
    import cv2

    fmt = str(msg.format).lower()
    if not any(k in fmt for k in ('jpeg', 'jpg', 'png')):
        raise ImageFormatError(
            f'compressed image format {msg.format!r} not supported (jpeg or png)'
        )
    data = _bytes_view(msg.data)
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if bgr is None:
        raise ImageFormatError(f'cannot decode {data.size} bytes of {msg.format!r} image data')
    h, w = bgr.shape[:2]
    if expected_size is not None and (w, h) != tuple(expected_size):
        raise ImageFormatError(f'image is {w}x{h}, expected {expected_size[0]}x{expected_size[1]}')
    return np.ascontiguousarray(bgr[:, :, ::-1])


def undistort_image(
    image: np.ndarray,
    intrinsics: CameraIntrinsics,
    D: np.ndarray,
    distortion_model: str = 'plumb_bob',
) -> np.ndarray:
    """Remove lens distortion, keeping the pinhole intrinsics K (what the policy assumes).

    Args:
        image: [H, W, 3] uint8.
        intrinsics: The camera's K and size.
        D: Distortion coefficients (plumb_bob: 5, rational_polynomial: 8, equidistant: 4).
        distortion_model: CameraInfo.distortion_model.
    Returns:
        [H, W, 3] uint8, undistorted; the input itself when D is all zeros.
    """
    import cv2

    D = np.asarray(D, dtype=np.float64).reshape(-1)
    if not D.any():
        return image
    if image.shape[:2] != (intrinsics.height, intrinsics.width):
        raise ImageFormatError(
            f'image is {image.shape[1]}x{image.shape[0]}, its CameraInfo '
            f'says {intrinsics.width}x{intrinsics.height}'
        )
    K = intrinsics.K
    if distortion_model == 'equidistant':
        if D.size != 4:
            raise ValueError(f'equidistant distortion needs 4 coefficients, got {D.size}')
        return cv2.fisheye.undistortImage(image, K, D, Knew=K)
    if distortion_model not in ('plumb_bob', 'rational_polynomial'):
        raise ValueError(f'unsupported distortion model {distortion_model!r}')
    return cv2.undistort(image, K, D)


# sensor_msgs/PointField datatype codes and the numpy types they name.
POINT_FIELD_DTYPES = {
    1: np.int8,
    2: np.uint8,
    3: np.int16,
    4: np.uint16,
    5: np.int32,
    6: np.uint32,
    7: np.float32,
    8: np.float64,
}


def points_from_pointcloud2(
    msg: Any,
    expected_frame: str | None = None,
) -> np.ndarray:  # [P, 3] float32
    """sensor_msgs/PointCloud2 -> [P, 3] float32 x, y, z in the message's frame (a copy).

    Any field layout with x, y and z fields of one float type (float32 or float64) reads,
    organised (height > 1) or not, padded rows included; points with a NaN/inf coordinate
    are dropped (a LiDAR's no-return). Big-endian clouds are refused.
    """
    check_frame(msg, expected_frame, 'point cloud')
    if bool(msg.is_bigendian):
        raise ValueError('point cloud is big-endian; only little-endian clouds are supported')
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in ('x', 'y', 'z') if n not in fields]
    if missing:
        raise ValueError(f'point cloud has no field(s) {missing}; fields are {sorted(fields)}')
    kinds = {POINT_FIELD_DTYPES.get(int(fields[n].datatype)) for n in ('x', 'y', 'z')}
    if len(kinds) != 1 or kinds.pop() not in (np.float32, np.float64):
        raise ValueError(
            'point cloud x, y, z must share one float type (PointField FLOAT32 '
            f'or FLOAT64), got datatypes '
            f'{[int(fields[n].datatype) for n in ("x", "y", "z")]}'
        )
    dtype = POINT_FIELD_DTYPES[int(fields['x'].datatype)]
    width, height = int(msg.width), int(msg.height)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    size = np.dtype(dtype).itemsize
    for n in ('x', 'y', 'z'):
        if int(fields[n].offset) + size > point_step:
            raise ValueError(
                f'point cloud field {n!r} at offset {int(fields[n].offset)} does '
                f'not fit the point step {point_step}'
            )
    if row_step < width * point_step:
        raise ValueError(
            f'point cloud row_step {row_step} < width {width} x point_step {point_step}'
        )
    data = _bytes_view(msg.data)
    if data.size != row_step * height:
        raise ValueError(
            f'point cloud holds {data.size} bytes, expected row_step {row_step} x '
            f'height {height} = {row_step * height}'
        )
    if width * height == 0:
        return np.zeros((0, 3), np.float32)
    rows = data.reshape(height, row_step)[:, : width * point_step].reshape(-1, point_step)
    out = np.stack(
        [
            rows[:, int(fields[n].offset) : int(fields[n].offset) + size].copy().view(dtype)[:, 0]
            for n in ('x', 'y', 'z')
        ],
        axis=1,
    ).astype(np.float32)
    return out[np.isfinite(out).all(axis=1)]
