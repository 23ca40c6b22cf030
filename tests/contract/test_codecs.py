"""Codecs: core -> ROS message -> core is exact; bad input gets a clear error.

Each round trip runs twice: through the rclpy message object, and through its CDR bytes
decoded by rosbags (the path the MCAP episode reader takes).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from gsdrive_msgs_py.core import (
    DEFAULT_ANCHOR_GRID,
    STEP_REWARD_TERMS,
    AnchorAction,
    AnchorGrid,
    AnchorGridMismatch,
    CameraRig,
    Detections,
    EgoState,
    MultiModeTrajectory,
    Route,
    StepReport,
    nuscenes_rig,
)
from gsdrive_msgs_py.core.mcap_io import TypeRegistry
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.typesupport import import_message_type, typename_of


def via_cdr(msg):
    """The same message, serialised by rclpy and decoded by rosbags."""
    reg = TypeRegistry.shared()
    return reg.deserialize(serialize_message(msg), typename_of(type(msg)))


BOTH = pytest.mark.parametrize('wire', [lambda m: m, via_cdr], ids=['rclpy', 'cdr'])


def rigs_close(a: CameraRig, b: CameraRig) -> bool:
    """Equal but for the rotation, which travels as a quaternion (1e-12)."""
    return (
        a.names == b.names
        and [c.frame_id for c in a.cameras] == [c.frame_id for c in b.cameras]
        and [c.intrinsics for c in a.cameras] == [c.intrinsics for c in b.cameras]
        and np.allclose(a.T_ego_camera, b.T_ego_camera, atol=1e-12, rtol=0)
    )


@BOTH
@pytest.mark.parametrize('size', [(448, 256), (7, 5), (1, 1), (1600, 900)])
def test_image_round_trip_any_size(wire, size) -> None:
    w, h = size
    img = np.random.default_rng(w * h).integers(0, 256, (h, w, 3), dtype=np.uint8)
    msg = codecs.image_to_msg(img, 1_234_567_890_123, 'cam_front_optical')
    assert (msg.encoding, msg.step, msg.header.frame_id) == ('rgb8', 3 * w, 'cam_front_optical')
    back = codecs.image_from_msg(wire(msg))
    assert back.dtype == np.uint8 and np.array_equal(back, img)
    assert codecs.stamp_to_ns(msg.header.stamp) == 1_234_567_890_123


def test_image_bgr8_and_row_padding() -> None:
    img = np.random.default_rng(1).integers(0, 256, (4, 5, 3), dtype=np.uint8)
    msg = codecs.image_to_msg(img, 0, 'f')
    msg.encoding = 'bgr8'
    assert np.array_equal(codecs.image_from_msg(msg), img[:, :, ::-1])
    padded = np.zeros((4, 20), dtype=np.uint8)
    padded[:, :15] = img.reshape(4, 15)
    msg = codecs.image_to_msg(img, 0, 'f')
    msg.step, msg.data = 20, padded.tobytes()
    assert np.array_equal(codecs.image_from_msg(msg), img)


def test_image_errors() -> None:
    img = np.zeros((4, 5, 3), dtype=np.uint8)
    msg = codecs.image_to_msg(img, 0, 'f')
    msg.encoding = 'mono8'
    with pytest.raises(codecs.ImageFormatError, match="encoding 'mono8' not supported"):
        codecs.image_from_msg(msg)
    msg = codecs.image_to_msg(img, 0, 'f')
    msg.height = 5
    with pytest.raises(codecs.ImageFormatError, match='expected step \\* height'):
        codecs.image_from_msg(msg)
    msg = codecs.image_to_msg(img, 0, 'f')
    with pytest.raises(codecs.ImageFormatError, match='expected 448x256'):
        codecs.image_from_msg(msg, expected_size=(448, 256))
    msg.step = 3
    with pytest.raises(codecs.ImageFormatError, match='step 3'):
        codecs.image_from_msg(msg)
    with pytest.raises(codecs.ImageFormatError, match='uint8'):
        codecs.image_to_msg(img.astype(np.float32), 0, 'f')
    with pytest.raises(codecs.ImageFormatError, match='uint8'):
        codecs.image_to_msg(np.zeros((4, 5), dtype=np.uint8), 0, 'f')


@BOTH
def test_camera_info_round_trip(wire) -> None:
    rig = nuscenes_rig()
    for cam in rig.cameras:
        msg = codecs.camera_info_to_msg(cam.intrinsics, 5, cam.frame_id)
        assert msg.distortion_model == 'plumb_bob' and list(msg.d) == [0.0] * 5
        np.testing.assert_array_equal(np.asarray(msg.p).reshape(3, 4)[:, :3], cam.intrinsics.K)
        intr, D = codecs.intrinsics_from_camera_info(wire(msg))
        assert intr == cam.intrinsics and not D.any()


def test_camera_info_errors() -> None:
    msg = codecs.camera_info_to_msg(nuscenes_rig()['front'].intrinsics, 0, 'f')
    msg.k[0] = float('nan')
    with pytest.raises(ValueError, match='9 finite'):
        codecs.intrinsics_from_camera_info(msg)
    msg = codecs.camera_info_to_msg(nuscenes_rig()['front'].intrinsics, 0, 'f')
    msg.distortion_model = 'fisheye_unknown'
    with pytest.raises(ValueError, match='unsupported distortion'):
        codecs.intrinsics_from_camera_info(msg)


@BOTH
def test_rig_round_trip(wire) -> None:
    rig = nuscenes_rig(224, 128)
    back = codecs.rig_from_msg(wire(codecs.rig_to_msg(rig, 9)), expected_frame='base_link')
    assert rigs_close(back, rig) and back.digest() == rig.digest()
    with pytest.raises(codecs.FrameMismatch, match="frame 'map', expected 'base_link'"):
        codecs.rig_from_msg(codecs.rig_to_msg(rig, 9, frame_id='map'), 'base_link')


def _dets(n: int) -> Detections:
    rng = np.random.default_rng(n)
    return Detections(
        stamp_ns=3_000_000_001,
        center_m=rng.normal(size=(n, 3)),
        size_m=rng.uniform(0.5, 5, size=(n, 3)),
        yaw_rad=rng.uniform(-3, 3, n),
        velocity_mps=rng.normal(size=(n, 3)),
        category=tuple(['car', 'pedestrian'] * n)[:n],
        track_id=np.arange(n) + 10,
        score=rng.uniform(0, 1, n).astype(np.float32),
    )


@BOTH
@pytest.mark.parametrize('n', [0, 1, 17])
def test_detections_round_trip(wire, n) -> None:
    dets = _dets(n)
    back = codecs.detections_from_msg(wire(codecs.detections_to_msg(dets)), 'base_link')
    assert back == dets and len(back) == n


def test_detections_errors_and_markers() -> None:
    dets = _dets(3)
    msg = codecs.detections_to_msg(dets)
    msg.detections[1].center.x = float('inf')
    with pytest.raises(ValueError, match='center_m contains NaN/inf'):
        codecs.detections_from_msg(msg)
    with pytest.raises(codecs.FrameMismatch):
        codecs.detections_from_msg(codecs.detections_to_msg(dets), expected_frame='map')
    with pytest.raises(ValueError, match='category has 1 entries, expected 2'):
        Detections(
            0,
            center_m=np.zeros((2, 3)),
            size_m=np.ones((2, 3)),
            yaw_rad=[0, 0],
            velocity_mps=np.zeros((2, 3)),
            category=['car'],
            track_id=[1, 2],
            score=[1, 1],
        )
    markers = codecs.detections_to_markers(dets).markers
    assert markers[0].action == markers[0].DELETEALL
    cubes = [m for m in markers if m.type == m.CUBE]
    assert len(cubes) == 3 and cubes[0].scale.x == pytest.approx(dets.size_m[0, 0])
    assert all(m.header.frame_id == 'base_link' for m in markers)
    assert len({(m.ns, m.id) for m in markers}) == len(markers)


def test_marker_colours_know_every_policy_category() -> None:
    from gsdrive_policy.core.agents import AGENT_CATEGORIES

    cats = [c for c in AGENT_CATEGORIES if c != 'other']
    n = len(cats)
    dets = Detections(
        0,
        center_m=np.zeros((n, 3)),
        size_m=np.ones((n, 3)),
        yaw_rad=np.zeros(n),
        velocity_mps=np.zeros((n, 3)),
        category=cats,
        track_id=np.arange(n),
        score=np.ones(n),
    )
    cubes = [m for m in codecs.detections_to_markers(dets).markers if m.type == m.CUBE]
    grey = [
        c
        for c, m in zip(cats, cubes, strict=True)
        if (m.color.r, m.color.g, m.color.b) == pytest.approx((0.7, 0.7, 0.7))
    ]
    assert not grey, f'categories drawn grey: {grey}'


@BOTH
def test_trajectory_round_trip(wire) -> None:
    rng = np.random.default_rng(0)
    traj = MultiModeTrajectory(
        7,
        rng.normal(size=(5, 6, 2)).astype(np.float32),
        rng.dirichlet(np.ones(5)).astype(np.float32),
        0.5,
        2,
    )
    back = codecs.trajectory_from_msg(wire(codecs.trajectory_to_msg(traj)), 'base_link')
    assert back == traj and back.best_mode() == 2


def test_trajectory_errors() -> None:
    pts = np.zeros((2, 6, 2), dtype=np.float32)
    pts[1, 3, 0] = np.nan
    with pytest.raises(ValueError, match='points_xy contains NaN/inf'):
        MultiModeTrajectory(0, pts, [0.5, 0.5])
    good = MultiModeTrajectory(0, np.zeros((2, 6, 2)), [0.5, 0.5])
    msg = codecs.trajectory_to_msg(good)
    msg.num_points = 5
    with pytest.raises(ValueError, match='expected modes \\* points \\* 2'):
        codecs.trajectory_from_msg(msg)
    msg = codecs.trajectory_to_msg(good)
    msg.points_xy[4] = float('inf')
    with pytest.raises(ValueError, match='NaN/inf'):
        codecs.trajectory_from_msg(msg)
    with pytest.raises(ValueError, match='chosen_mode 2'):
        MultiModeTrajectory(0, np.zeros((2, 6, 2)), [0.5, 0.5], chosen_mode=2)
    with pytest.raises(ValueError, match='shape'):
        MultiModeTrajectory(0, np.zeros((2, 6)), [0.5, 0.5])


@BOTH
def test_plan_path_round_trip(wire) -> None:
    pts = np.array([[1.0, 0.1], [2.5, 0.3], [4.0, 0.2]])
    msg = codecs.plan_to_path(pts, 10_000_000_000)
    assert codecs.stamp_to_ns(msg.poses[2].header.stamp) == 11_500_000_000
    np.testing.assert_array_equal(codecs.plan_from_path(wire(msg), 'base_link'), pts)
    with pytest.raises(ValueError, match='NaN'):
        codecs.plan_to_path(np.array([[np.nan, 0.0]]), 0)


@BOTH
def test_action_round_trip(wire) -> None:
    act = AnchorAction.from_indices(DEFAULT_ANCHOR_GRID, 6, 4, 2_500_000_000)
    back = codecs.action_from_msg(wire(codecs.action_to_msg(act)), 'base_link')
    assert back == act
    back.validate(DEFAULT_ANCHOR_GRID)


def test_action_errors() -> None:
    act = AnchorAction.from_indices(DEFAULT_ANCHOR_GRID, 6, 4, 0)
    msg = codecs.action_to_msg(act)
    msg.waypoint_x_m = float('nan')
    with pytest.raises(ValueError, match='action waypoint has NaN/inf'):
        codecs.action_from_msg(msg)
    with pytest.raises(AnchorGridMismatch):
        act.validate(AnchorGrid(num_x=11))
    msg = codecs.action_to_msg(act)
    msg.anchor_x_index = 140
    with pytest.raises(ValueError, match='outside the 121x61 grid'):
        codecs.action_from_msg(msg).validate(DEFAULT_ANCHOR_GRID)
    msg = codecs.action_to_msg(act)
    msg.waypoint_y_m += 1.0
    with pytest.raises(ValueError, match='does not match anchors'):
        codecs.action_from_msg(msg).validate(DEFAULT_ANCHOR_GRID)


@BOTH
@pytest.mark.parametrize('yaw', [0.0, 0.5, -2.9, math.pi - 1e-9])
def test_odometry_round_trip(wire, yaw) -> None:
    ego = EgoState(4_000_000_000, 105.25, -33.5, yaw, 7.25, -0.125, z_m=0.5)
    msg = codecs.ego_to_odometry(ego)
    assert msg.child_frame_id == 'base_link' and msg.header.frame_id == 'map'
    back = codecs.ego_from_odometry(wire(msg), 'map', 'base_link')
    assert back.yaw_rad == pytest.approx(yaw, abs=1e-12)  # travels as a quaternion
    assert back == EgoState(
        ego.stamp_ns, ego.x_m, ego.y_m, back.yaw_rad, ego.speed_mps, ego.yaw_rate_rps, ego.z_m
    )
    with pytest.raises(codecs.FrameMismatch, match='child frame'):
        codecs.ego_from_odometry(msg, expected_child_frame='odom')


def test_odometry_errors() -> None:
    msg = codecs.ego_to_odometry(EgoState(0, 0, 0, 0, 1, 0))
    msg.twist.twist.linear.x = float('nan')
    with pytest.raises(ValueError, match='ego state has NaN/inf'):
        codecs.ego_from_odometry(msg)
    msg = codecs.ego_to_odometry(EgoState(0, 0, 0, 0, 1, 0))
    msg.pose.pose.orientation.w = 0.0
    msg.pose.pose.orientation.z = 0.0
    with pytest.raises(ValueError, match='invalid quaternion'):
        codecs.transform_to_matrix(
            type(
                'T',
                (),
                {'rotation': msg.pose.pose.orientation, 'translation': msg.pose.pose.position},
            )()
        )
    with pytest.raises(ValueError, match='invalid quaternion'):
        codecs.ego_from_odometry(msg)  # was read as yaw 0
    msg.pose.pose.orientation.w = float('nan')
    with pytest.raises(ValueError, match='invalid quaternion'):
        codecs.ego_from_odometry(msg)


@pytest.mark.parametrize('yaw', [0.3, -2.0, 3.1])
def test_odometry_yaw_of_a_non_unit_quaternion(yaw) -> None:
    """Another stack's odometry may carry a quaternion that is not normalised."""
    msg = codecs.ego_to_odometry(EgoState(0, 0, 0, yaw, 1, 0))
    q = msg.pose.pose.orientation
    q.w, q.z = 3.0 * q.w, 3.0 * q.z
    assert codecs.ego_from_odometry(msg).yaw_rad == pytest.approx(yaw, abs=1e-12)


@BOTH
def test_route_round_trip(wire) -> None:
    route = Route(1, np.array([[0.0, 0.0], [10.0, 0.5], [20.0, 3.0]]))
    back = codecs.route_from_path(wire(codecs.route_to_path(route)), 'map')
    assert back == route
    with pytest.raises(ValueError, match='>= 2 points'):
        Route(0, np.zeros((1, 2)))
    with pytest.raises(codecs.FrameMismatch):
        codecs.route_from_path(codecs.route_to_path(route), 'base_link')


def _step_report(**changes: object) -> StepReport:
    terms = {name: 0.125 * (i + 1) for i, name in enumerate(STEP_REWARD_TERMS)}
    fields = dict(
        reward=sum(terms.values()),
        terminated=True,
        truncated=False,
        terms=terms,
        collided_dynamic=False,
        collided_static=True,
        off_road=False,
        deviated=True,
        wrong_way=False,
        route_complete=True,
        time_limit=False,
        progress_m=1.5,
        route_progress_m=42.25,
        lateral_offset_m=-0.75,
        heading_error_rad=0.0625,
        step_index=17,
    )
    return StepReport(**(fields | changes))


@BOTH
def test_step_report_to_msg(wire) -> None:
    report = _step_report()
    msg = wire(codecs.step_report_to_msg(report, 8_500_000_000))
    assert codecs.stamp_to_ns(msg.stamp) == 8_500_000_000
    assert {name: getattr(msg, f'reward_{name}') for name in STEP_REWARD_TERMS} == report.terms
    for name in (
        'collided_dynamic',
        'collided_static',
        'off_road',
        'deviated',
        'wrong_way',
        'route_complete',
        'time_limit',
        'progress_m',
        'route_progress_m',
        'lateral_offset_m',
        'heading_error_rad',
        'step_index',
    ):
        assert getattr(msg, name) == getattr(report, name), name
    # Every reward field of the message is a term of the report.
    from gsdrive_interfaces.msg import StepInfo

    rewards = {
        f.removeprefix('reward_')
        for f in StepInfo.get_fields_and_field_types()
        if f.startswith('reward_')
    }
    assert rewards == set(STEP_REWARD_TERMS)


def test_step_report_refuses_other_terms() -> None:
    with pytest.raises(ValueError, match='terms'):
        _step_report(terms={'survival': 1.0})


@BOTH
def test_clock_and_stamps(wire) -> None:
    msg = codecs.clock_msg(12_000_000_007)
    assert codecs.stamp_to_ns(wire(msg).clock) == 12_000_000_007
    with pytest.raises(ValueError, match='>= 0'):
        codecs.ns_to_stamp(-1)


def test_tf_messages_decode_with_rosbags() -> None:
    rig = nuscenes_rig()
    reg = TypeRegistry.shared()
    data = reg.tf_message([(5, 'base_link', c.frame_id, c.T_ego_camera) for c in rig.cameras])
    tf = reg.deserialize(data, 'tf2_msgs/msg/TFMessage')
    assert [t.child_frame_id for t in tf.transforms] == [c.frame_id for c in rig.cameras]
    for t, cam in zip(tf.transforms, rig.cameras, strict=True):
        np.testing.assert_allclose(
            codecs.transform_to_matrix(t.transform), cam.T_ego_camera, atol=1e-12
        )
    # The rclpy TransformStamped list and the rosbags one agree.
    live = codecs.rig_transforms(rig, 5)
    assert [t.child_frame_id for t in live] == [t.child_frame_id for t in tf.transforms]


def test_type_hashes_agree_with_rclpy() -> None:
    """rosbags' RIHS01 for our custom types equals the one rosidl generated."""
    import json
    import os
    from pathlib import Path

    reg = TypeRegistry.shared()
    for prefix in os.environ['AMENT_PREFIX_PATH'].split(':'):
        f = Path(prefix) / 'share/gsdrive_interfaces/msg/AgentDetectionArray.json'
        if f.exists():
            generated = json.loads(f.read_text())['type_hashes'][0]['hash_string']
            break
    else:
        pytest.fail('AgentDetectionArray.json not installed')
    assert reg.type_hash('gsdrive_interfaces/msg/AgentDetectionArray') == generated
    assert (
        import_message_type('gsdrive_interfaces/msg/AgentDetectionArray').__name__
        == 'AgentDetectionArray'
    )
    with pytest.raises(ImportError, match='not installed'):
        import_message_type('tf2_msgs_missing/msg/TFMessage')
    with pytest.raises(ValueError, match='pkg/msg/Type'):
        import_message_type('sensor_msgs/Image')


@BOTH
def test_compressed_images(wire) -> None:
    y, x = np.mgrid[0:32, 0:48]
    img = np.stack([x * 5, y * 7, (x + y) * 2], axis=-1).astype(np.uint8)
    png = codecs.compressed_image_to_msg(img, 3, 'f', fmt='png')
    assert np.array_equal(codecs.compressed_image_from_msg(wire(png)), img)
    jpg = codecs.compressed_image_to_msg(img, 3, 'f', fmt='jpeg', jpeg_quality=95)
    back = codecs.compressed_image_from_msg(wire(jpg), expected_size=(48, 32))
    assert np.abs(back.astype(int) - img).mean() < 3.0  # lossy, but RGB order kept
    bad = codecs.compressed_image_to_msg(img, 3, 'f', fmt='png')
    bad.format = 'theora'
    with pytest.raises(codecs.ImageFormatError, match="'theora' not supported"):
        codecs.compressed_image_from_msg(bad)
    bad = codecs.compressed_image_to_msg(img, 3, 'f', fmt='png')
    bad.data = bytes(bad.data[:40])
    with pytest.raises(codecs.ImageFormatError, match='cannot decode'):
        codecs.compressed_image_from_msg(bad)
    with pytest.raises(codecs.ImageFormatError, match='expected 64x32'):
        codecs.compressed_image_from_msg(png, expected_size=(64, 32))


def test_undistort_matches_opencv_projection() -> None:
    """A distorted image of a smooth pattern undistorts back to the pinhole view."""
    import cv2

    intr = nuscenes_rig(160, 96)['front'].intrinsics
    D = np.array([-0.25, 0.08, 0.001, -0.001, 0.0])
    y, x = np.mgrid[0:96, 0:160]
    ideal = np.stack([127 + 100 * np.sin(x / 6.0) * np.cos(y / 6.0)] * 3, axis=-1).astype(np.uint8)
    # Synthesize the distorted view: for each distorted pixel, sample the ideal image.
    pts = np.stack([x.ravel(), y.ravel()], axis=-1).astype(np.float64)[:, None, :]
    und = cv2.undistortPoints(pts, intr.K, D, P=intr.K).reshape(96, 160, 2).astype(np.float32)
    distorted = cv2.remap(ideal, und[..., 0], und[..., 1], cv2.INTER_LINEAR)
    fixed = codecs.undistort_image(distorted, intr, D)
    inner = (slice(20, 76), slice(30, 130))
    err_fixed = np.abs(fixed[inner].astype(int) - ideal[inner]).mean()
    err_raw = np.abs(distorted[inner].astype(int) - ideal[inner]).mean()
    assert err_fixed < 0.3 * err_raw
    assert codecs.undistort_image(ideal, intr, np.zeros(5)) is ideal
    with pytest.raises(ValueError, match='unsupported distortion model'):
        codecs.undistort_image(ideal, intr, D, 'weird')
    with pytest.raises(codecs.ImageFormatError, match='its CameraInfo says'):
        codecs.undistort_image(ideal[:50], intr, D)


@BOTH
@pytest.mark.parametrize('n', [0, 1, 257])
def test_point_cloud_round_trip(wire, n) -> None:
    pts = np.random.default_rng(n).normal(0.0, 20.0, (n, 3)).astype(np.float32)
    msg = wire(codecs.points_to_pointcloud2(pts, 5_000_000_123, 'base_link'))
    assert codecs.stamp_to_ns(msg.header.stamp) == 5_000_000_123
    back = codecs.points_from_pointcloud2(msg, 'base_link')
    assert back.dtype == np.float32 and np.array_equal(back, pts)


def test_point_cloud_other_layouts_and_errors() -> None:
    from sensor_msgs.msg import PointCloud2, PointField

    # A LiDAR layout: float64 z before x, y, an intensity, padded rows; a NaN is a no-return.
    rec = np.zeros(
        (2, 3), dtype=[('z', '<f8'), ('i', '<f4'), ('x', '<f8'), ('y', '<f8'), ('pad', 'u1', (4,))]
    )
    rec['x'], rec['y'], rec['z'] = np.arange(6).reshape(2, 3), 7.0, -1.0
    rec['x'][1, 2] = np.nan
    step = rec.dtype.itemsize
    rows = np.zeros((2, 3 * step + 5), np.uint8)
    rows[:, : 3 * step] = rec.view(np.uint8).reshape(2, -1)
    fields = [
        PointField(name='z', offset=0, datatype=PointField.FLOAT64, count=1),
        PointField(name='i', offset=8, datatype=PointField.FLOAT32, count=1),
        PointField(name='x', offset=12, datatype=PointField.FLOAT64, count=1),
        PointField(name='y', offset=20, datatype=PointField.FLOAT64, count=1),
    ]
    msg = PointCloud2(
        height=2,
        width=3,
        fields=fields,
        is_bigendian=False,
        point_step=step,
        row_step=3 * step + 5,
        data=rows.tobytes(),
        is_dense=False,
    )
    msg.header.frame_id = 'lidar'
    pts = codecs.points_from_pointcloud2(via_cdr(msg))
    assert pts.shape == (5, 3) and np.array_equal(pts[:, 0], [0, 1, 2, 3, 4])
    assert (pts[:, 1] == 7.0).all() and (pts[:, 2] == -1.0).all()
    with pytest.raises(codecs.FrameMismatch, match='lidar'):
        codecs.points_from_pointcloud2(msg, 'base_link')
    bad = codecs.points_to_pointcloud2(np.zeros((4, 3), np.float32), 0)
    bad.fields = bad.fields[:2]
    with pytest.raises(ValueError, match=r"no field\(s\) \['z'\]"):
        codecs.points_from_pointcloud2(bad)
    bad = codecs.points_to_pointcloud2(np.zeros((4, 3), np.float32), 0)
    bad.fields[1].datatype = PointField.UINT16
    with pytest.raises(ValueError, match='one float type'):
        codecs.points_from_pointcloud2(bad)
    bad = codecs.points_to_pointcloud2(np.zeros((4, 3), np.float32), 0)
    bad.width = 5
    with pytest.raises(ValueError, match='row_step 48 < width 5'):
        codecs.points_from_pointcloud2(bad)
    bad.width, bad.row_step = 5, 60
    with pytest.raises(ValueError, match='holds 48 bytes, expected'):
        codecs.points_from_pointcloud2(bad)
    bad = codecs.points_to_pointcloud2(np.zeros((4, 3), np.float32), 0)
    bad.is_bigendian = True
    with pytest.raises(ValueError, match='big-endian'):
        codecs.points_from_pointcloud2(bad)
    with pytest.raises(ValueError, match=r'\[P, 3\]'):
        codecs.points_to_pointcloud2(np.zeros((4, 2)), 0)
    with pytest.raises(ValueError, match='NaN'):
        codecs.points_to_pointcloud2(np.full((1, 3), np.nan), 0)
