"""The policy node, run as `ros2 run gsdrive_policy policy_node` runs it."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from conftest import executable, wait_until
from gsdrive_interfaces.msg import AgentDetectionArray, AnchorAction, MultiModeTrajectory
from gsdrive_interfaces.msg import CameraRig as RigMsg
from gsdrive_msgs_py.core import (
    DEFAULT_ANCHOR_GRID,
    AnchorGrid,
    Detections,
    EgoState,
    Route,
    Topics,
    nuscenes_rig,
)
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import CAMERA_PUB_QOS, LATCHED_QOS, RELIABLE_QOS
from gsdrive_policy.core.checkpoint import save_checkpoint
from gsdrive_policy.core.config import get_config
from gsdrive_policy.core.policy import GSDrivePolicy

pytestmark = pytest.mark.ros
RIG = nuscenes_rig(64, 32)
T0 = 1_000_000_000


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp('ckpt') / 'small.pt'
    with torch.random.fork_rng():
        torch.manual_seed(0)
        save_checkpoint(
            path, GSDrivePolicy(get_config('small')), step=0, rig=nuscenes_rig(112, 64)
        )
    return path


class Inputs:
    """Publishes the policy's inputs and collects its outputs."""

    def __init__(self, node, ns: str, compressed: bool = False) -> None:
        self.t = t = Topics(ns)
        self.node, self.compressed = node, compressed
        self.img_type = CompressedImage if compressed else Image
        self.imgs = {
            c: node.create_publisher(
                self.img_type, t.compressed_image(c) if compressed else t.image(c), CAMERA_PUB_QOS
            )
            for c in RIG.names
        }
        self.infos = {
            c: node.create_publisher(CameraInfo, t.camera_info(c), CAMERA_PUB_QOS)
            for c in RIG.names
        }
        self.odom = node.create_publisher(Odometry, t.odometry, RELIABLE_QOS)
        self.dets = node.create_publisher(AgentDetectionArray, t.detections, RELIABLE_QOS)
        self.rig = node.create_publisher(RigMsg, t.camera_rig, LATCHED_QOS)
        self.route = node.create_publisher(PathMsg, t.route, LATCHED_QOS)
        self.actions, self.trajs, self.plans = [], [], []
        self.lock = threading.Lock()
        node.create_subscription(AnchorAction, t.action, self.actions.append, RELIABLE_QOS)
        node.create_subscription(
            MultiModeTrajectory, t.trajectories, self.trajs.append, RELIABLE_QOS
        )
        node.create_subscription(PathMsg, t.plan, self.plans.append, RELIABLE_QOS)
        self.rig.publish(codecs.rig_to_msg(RIG, T0))
        self.route.publish(codecs.route_to_path(Route(T0, np.array([[0.0, 0], [200.0, 0]]))))

    def wait_matched(self, detections: bool = True) -> None:
        pubs = [
            *self.imgs.values(),
            *self.infos.values(),
            self.odom,
            *([self.dets] if detections else []),
        ]
        wait_until(
            lambda: all(p.get_subscription_count() > 0 for p in pubs),
            30,
            'policy node subscriptions',
        )

    def frame(self, k: int, skip: str | None = None, encoding: dict | None = None) -> int:
        stamp = T0 + k * 500_000_000
        rng = np.random.default_rng(k)
        for cam in RIG.cameras:
            self.infos[cam.name].publish(
                codecs.camera_info_to_msg(cam.intrinsics, stamp, cam.frame_id)
            )
            if cam.name == skip:
                continue
            img = rng.integers(0, 256, (32, 64, 3), dtype=np.uint8)
            if self.compressed:
                msg = codecs.compressed_image_to_msg(img, stamp, cam.frame_id, 'jpeg')
            else:
                msg = codecs.image_to_msg(img, stamp, cam.frame_id)
                if encoding and cam.name in encoding:
                    msg.encoding = encoding[cam.name]
            self.imgs[cam.name].publish(msg)
        dets = Detections(
            stamp,
            center_m=[[10.0, 3.0, 0.8]],
            size_m=[[4.5, 1.9, 1.6]],
            yaw_rad=[0.0],
            velocity_mps=[[2.0, 0, 0]],
            category=['car'],
            track_id=[1],
            score=[1.0],
        )
        self.dets.publish(codecs.detections_to_msg(dets))
        self.odom.publish(codecs.ego_to_odometry(EgoState(stamp, 2.0 * k, 0.0, 0.0, 5.0, 0)))
        return stamp

    def stamps(self) -> list[int]:
        return [codecs.stamp_to_ns(a.header.stamp) for a in self.actions]

    def until_answered(self, k: int, what: str, proc=None, **kwargs) -> int:
        """Publish frames k, k + 1, ... until one is answered; returns its stamp (best-effort
        inputs may be lost while the node's readers are still matching). A node that is
        answering, but slower than a frame a second (a loaded machine), gets 10 s for the
        frame just sent instead of a new frame it would fall behind on. `proc` (the node's
        process) puts its output in the error."""
        sent: list[int] = []
        for attempt in range(30):
            stamp = self.frame(k + attempt, **kwargs)
            sent.append(stamp)
            for patience in (1.0, 10.0):
                try:
                    wait_until(lambda s=stamp: s in self.stamps(), patience, what)
                    return stamp
                except AssertionError:
                    if not set(sent) & set(self.stamps()):
                        break  # nothing of these answered: the frame was lost, send another
        tail = '' if proc is None else f'; node output:\n{proc.output()[-3000:]}'
        raise AssertionError(
            f'no action for frames {k}..{k + 29} ({what}); answered stamps '
            f'{self.stamps()[-5:]}{tail}'
        )


def start(spawn, checkpoint: Path | None, ns: str, *extra: str):
    """The node with `checkpoint`, or with none given (the shipped default policy)."""
    given = ['-p', f'checkpoint:={checkpoint}'] if checkpoint is not None else []
    proc = spawn(
        [
            executable('gsdrive_policy', 'policy_node'),
            '--ros-args',
            *given,
            '-r',
            f'__ns:={ns}',
            *extra,
        ],
        name='policy',
    )
    proc.wait_for_output('ready', 60)
    return proc


def test_policy_node_drives_and_survives_bad_inputs(spawn, rclpy_node, checkpoint) -> None:
    node = start(spawn, checkpoint, '/pn')
    io = Inputs(rclpy_node, '/pn')
    io.wait_matched()
    s1 = io.until_answered(1, 'first action', proc=node)
    a = io.actions[-1]
    assert a.anchor_grid_hash == DEFAULT_ANCHOR_GRID.hash and a.header.frame_id == 'base_link'
    grid = DEFAULT_ANCHOR_GRID
    assert 0 <= a.anchor_x_index < grid.num_x and 0 <= a.anchor_y_index < grid.num_y
    assert (a.waypoint_x_m, a.waypoint_y_m) == pytest.approx(
        DEFAULT_ANCHOR_GRID.waypoint(a.anchor_x_index, a.anchor_y_index)
    )
    wait_until(lambda: io.trajs and io.plans, 10, 'trajectories and plan')
    traj = codecs.trajectory_from_msg(io.trajs[-1])
    assert traj.stamp_ns == s1 and traj.num_points == 6 and traj.num_modes >= 2
    assert len(io.plans[-1].poses) == 6 and codecs.stamp_to_ns(io.plans[-1].header.stamp) == s1
    np.testing.assert_allclose(
        codecs.plan_from_path(io.plans[-1]), traj.points_xy[traj.chosen_mode], atol=1e-5
    )

    io.until_answered(100, 'action for a bgr8 camera', proc=node, encoding={'back': 'bgr8'})
    s3 = io.frame(200, skip='front_left')  # a missing camera: no action for that stamp
    bad = []
    for k in range(201, 231):  # a wrong encoding: reported and skipped (inputs may be lost)
        bad.append(io.frame(k, encoding={'front': 'mono16'}))
        try:
            wait_until(lambda: "encoding 'mono16' not supported" in node.output(), 0.5, 'warn')
            break
        except AssertionError:
            continue
    assert "encoding 'mono16' not supported" in node.output()
    io.until_answered(300, 'action after bad inputs', proc=node)  # and it resumes
    assert s3 not in io.stamps() and not set(bad) & set(io.stamps())
    # Time jumps back (a sim reset: the next episode starts at 1 s again): it keeps acting.
    io.until_answered(40, 'action after time jumped back', proc=node)
    assert 'input time jumped back' in node.output()
    assert node.popen.poll() is None
    assert node.stop() == 0, node.output()


def test_shipped_camera_policy_with_compressed_images_without_detections(
    spawn, rclpy_node
) -> None:
    from gsdrive_policy.ros.share import default_checkpoint

    camera_policy = default_checkpoint().with_name('il_small.pt')  # it decodes the images
    node = start(
        spawn,
        camera_policy,
        '/pc',
        '-p',
        'image_transport:=compressed',
        '-p',
        'use_detections:=false',
    )
    assert "policy 'small' from " in node.output() and 'models/il_small.pt' in node.output()
    io = Inputs(rclpy_node, '/pc', compressed=True)
    io.wait_matched(detections=False)
    io.until_answered(7, 'action from jpeg inputs', proc=node)
    assert node.stop() == 0


def test_refuses_a_checkpoint_of_another_grid(spawn, tmp_path: Path) -> None:
    from dataclasses import replace

    path = tmp_path / 'other_grid.pt'
    cfg = replace(get_config('image_free'), grid=AnchorGrid(num_x=11))
    with torch.random.fork_rng():
        save_checkpoint(path, GSDrivePolicy(cfg), step=0)
    proc = spawn(
        [executable('gsdrive_policy', 'policy_node'), '--ros-args', '-p', f'checkpoint:={path}'],
        name='bad',
    )
    assert proc.popen.wait(timeout=60) == 2
    assert 'anchor grid' in proc.output() and 'other_grid.pt' in proc.output()
