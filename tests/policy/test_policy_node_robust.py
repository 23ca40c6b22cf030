"""The policy node keeps running on inputs and checkpoints that cannot be answered: cameras
of different resolutions (resized, answered), a CameraInfo that contradicts its images and a
checkpoint whose network outputs NaN (skipped, reported on /diagnostics)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

from conftest import HELPERS, executable, wait_until
from gsdrive_interfaces.msg import AnchorAction, MultiModeTrajectory
from gsdrive_msgs_py.core import Camera, CameraRig, EgoState, Route, Topics, nuscenes_rig
from gsdrive_msgs_py.ros.contract import RELIABLE_QOS
from gsdrive_policy.core.config import small_config
from gsdrive_policy.core.observation import observation_from_core


def test_observation_resizes_each_camera_with_its_own_intrinsics() -> None:
    cfg = small_config()
    base = nuscenes_rig(448, 256)
    odd = base.cameras[3].intrinsics.scaled(320, 180)
    rig = CameraRig(
        tuple(
            Camera(c.name, c.frame_id, odd, c.T_ego_camera) if i == 3 else c
            for i, c in enumerate(base.cameras)
        )
    )
    rng = np.random.default_rng(0)
    images = [
        rng.integers(0, 256, (c.intrinsics.height, c.intrinsics.width, 3), dtype=np.uint8)
        for c in rig.cameras
    ]
    images[3][:] = 200  # a flat image stays flat through the resize
    ego = EgoState(0, 0.0, 0.0, 0.0, 4.0, 0.0)
    route = Route(0, np.array([[0.0, 0.0], [80.0, 0.0]]))
    obs = observation_from_core(images, rig, ego, route, None, cfg)
    assert obs.images.shape == (1, 6, 3, cfg.image_height, cfg.image_width)
    torch.testing.assert_close(obs.images[0, 3], torch.full_like(obs.images[0, 3], 200 / 255))
    np.testing.assert_allclose(obs.K[0].numpy(), rig.scaled(112, 64).K, rtol=1e-6)
    assert not np.allclose(obs.K[0, 3].numpy(), obs.K[0, 2].numpy())  # its own K
    images[3] = images[3][:, :300]
    with pytest.raises(ValueError, match="camera 'back': image 300x180 but intrinsics 320x180"):
        observation_from_core(images, rig, ego, route, None, cfg)


@pytest.mark.ros
def test_a_policy_step_that_raises_is_skipped_logged_once_and_reported(capfd) -> None:
    import rclpy

    from gsdrive_msgs_py.core.sync import SyncedSet
    from gsdrive_policy.ros.policy_node import PolicyNode

    errors = [
        RuntimeError('CUDA error: an illegal memory access'),
        TypeError('a bug'),
        RuntimeError('again'),
        ValueError('camera back: bad image'),
    ]

    def act(synced: SyncedSet) -> None:
        exc = errors.pop(0)
        if isinstance(exc, ValueError):  # what _act does with bad inputs
            node._skip('bad_inputs', DiagnosticStatus.WARN, str(exc))
            return
        raise exc

    rclpy.init(args=['--ros-args', '-r', '__ns:=/robust_unit'])
    node = None
    try:
        node = PolicyNode()
        node._act = act
        reports: list[DiagnosticArray] = []
        node.pub_diag.publish = reports.append
        for k in range(2):
            node._run(SyncedSet(k, {}, {}))
        node._report()
        for k in range(2, 4):  # an ERROR call site, then a WARN one: both still log
            node._run(SyncedSet(k, {}, {}))
        node._report()
        node._report()
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    assert node.skipped == {'bad_inputs': 1, 'nonfinite_outputs': 0, 'step_errors': 3}
    first, second, third = (r.status[0] for r in reports)
    assert first.level == DiagnosticStatus.ERROR and 'TypeError: a bug' in first.message
    assert second.level == DiagnosticStatus.ERROR and 'RuntimeError: again' in second.message
    assert values(second)['skipped_frames'] == '4' and values(second)['step_errors'] == '3'
    assert third.level == DiagnosticStatus.OK  # nothing skipped since the last report
    log = capfd.readouterr().err
    assert log.count('Traceback') == 2  # once per kind: RuntimeError, TypeError
    assert 'raised builtins.RuntimeError' in log and 'raised builtins.TypeError' in log


@pytest.mark.ros
def test_missing_inputs_are_no_warning_while_no_episode_runs() -> None:
    """After the sim's step report says the episode ended (and its last observation came),
    inputs stop until the next reset: /diagnostics says it waits, nothing warns every 5 s.
    Inputs that stop mid-episode still warn, and the next episode's first input ends the
    wait."""
    import time

    import rclpy
    from rclpy.parameter import Parameter

    from gsdrive_interfaces.msg import StepInfo
    from gsdrive_msgs_py.ros import codecs
    from gsdrive_policy.ros.policy_node import PolicyNode

    class Log:
        def __init__(self) -> None:
            self.warnings: list[str] = []

        def __getattr__(self, level: str):
            return lambda text, **_: (
                self.warnings.append(text) if level in ('warning', 'warn') else None
            )

    ctx = rclpy.Context()
    ctx.init()
    try:
        node = PolicyNode(
            context=ctx, parameter_overrides=[Parameter('stale_after_s', value=0.05)]
        )
        log, reports = Log(), []
        node.get_logger = lambda: log
        node.pub_diag.publish = reports.append
        time.sleep(0.1)
        node._report()  # mid-episode, nothing comes: a warning
        assert log.warnings and reports[-1].status[0].level == DiagnosticStatus.WARN
        log.warnings.clear()
        end = StepInfo(stamp=codecs.ns_to_stamp(5_000_000_000), route_complete=True)
        node._on_step_info(end)
        odom = codecs.ego_to_odometry(EgoState(5_000_000_000, 0.0, 0.0, 0.0, 3.0, 0.0))
        node._pusher('odom')(odom)  # the episode's last observation
        time.sleep(0.1)
        for _ in range(3):
            node._report()
        assert not log.warnings, log.warnings
        status = reports[-1].status[0]
        assert status.level == DiagnosticStatus.OK and 'episode ended' in status.message
        assert status.hardware_id == '/gsdrive/gsdrive_policy'
        # The next episode's first observation (time jumps back): inputs are expected again.
        node._pusher('odom')(codecs.ego_to_odometry(EgoState(1_000_000_000, 0, 0, 0, 0, 0)))
        time.sleep(0.1)
        node._report()
        assert log.warnings and reports[-1].status[0].level == DiagnosticStatus.WARN
        node.destroy_node()
    finally:
        ctx.try_shutdown()


class Outputs:
    """The policy node's actions, trajectories and its /diagnostics statuses."""

    def __init__(self, node, ns: str) -> None:
        t = Topics(ns)
        self.actions: list[AnchorAction] = []
        self.trajs: list[MultiModeTrajectory] = []
        self.statuses: list[DiagnosticStatus] = []
        node.create_subscription(AnchorAction, t.action, self.actions.append, RELIABLE_QOS)
        node.create_subscription(
            MultiModeTrajectory, t.trajectories, self.trajs.append, RELIABLE_QOS
        )
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, RELIABLE_QOS)

    def _on_diag(self, msg: DiagnosticArray) -> None:
        self.statuses += [s for s in msg.status if s.hardware_id.endswith('/gsdrive_policy')]

    def status(self, level: bytes, text: str = '') -> DiagnosticStatus | None:
        """The latest status at `level` whose message contains `text`."""
        found = [s for s in self.statuses if s.level == level and text in s.message]
        return found[-1] if found else None


def values(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def start(spawn, ns: str, *extra: str):
    """The policy node with the shipped camera policy (`il_small.pt`: these tests are about
    its images) unless extra names a checkpoint."""
    from gsdrive_policy.ros.share import default_checkpoint

    given = (
        []
        if any(x.startswith('checkpoint:=') for x in extra)
        else ['-p', f'checkpoint:={default_checkpoint().with_name("il_small.pt")}']
    )
    return spawn(
        [
            executable('gsdrive_policy', 'policy_node'),
            '--ros-args',
            '-r',
            f'__ns:={ns}',
            *given,
            *extra,
        ],
        name='policy',
    )


def sensors(spawn, ns: str, *extra: str):
    """Six 64x32 cameras at 4 Hz, forever (`extra`: sensor_publisher size options)."""
    return spawn(
        [
            sys.executable,
            HELPERS / 'sensor_publisher.py',
            '--namespace',
            ns,
            '--rate',
            '4',
            *extra,
        ],
        name='sensors',
    )


@pytest.mark.ros
def test_bad_camera_info_is_reported_then_a_mixed_rig_is_answered(spawn, rclpy_node) -> None:
    ns = '/robust_mix'
    out = Outputs(rclpy_node, ns)
    node = start(spawn, ns)
    # The back camera's CameraInfo says 48x24 while its images are 64x32: skipped, reported.
    pub = sensors(spawn, ns, '--info-size', 'back=48x24')
    node.wait_for_output('ready', 60)
    wait_until(
        lambda: out.status(DiagnosticStatus.WARN, 'camera back'),
        60,
        'a WARN diagnostic naming the camera',
    )
    bad = out.status(DiagnosticStatus.WARN, 'camera back')
    assert 'image is 64x32, expected 48x24' in bad.message, bad.message
    assert int(values(bad)['skipped_frames']) >= 1 and int(values(bad)['bad_inputs']) >= 1
    assert not out.actions and node.popen.poll() is None
    assert pub.stop() == 0
    # The back camera really at 48x24 (its CameraInfo agrees): resized, answered.
    sensors(spawn, ns, '--camera-size', 'back=48x24')
    wait_until(lambda: len(out.actions) >= 3, 60, 'actions from a mixed-resolution rig')
    mark = len(out.statuses)
    wait_until(
        lambda: any(
            s.level == DiagnosticStatus.OK and int(values(s)['outputs']) > 0
            for s in out.statuses[mark:]
        ),
        30,
        'an OK diagnostic',
    )
    assert 'stack expects' not in node.output() and 'Traceback' not in node.output()
    assert node.stop() == 0, node.output()


@pytest.mark.ros
def test_nan_checkpoint_publishes_nothing_and_keeps_running(
    spawn, rclpy_node, tmp_path: Path
) -> None:
    from gsdrive_policy.core.checkpoint import load_checkpoint, save_checkpoint
    from gsdrive_policy.ros.share import default_checkpoint

    shipped = load_checkpoint(default_checkpoint().with_name('il_small.pt'))
    with torch.no_grad():
        next(shipped.policy.parameters()).fill_(float('nan'))
    path = tmp_path / 'nan.pt'
    save_checkpoint(path, shipped.policy, step=shipped.step, rig=shipped.rig)

    ns = '/robust_nan'
    out = Outputs(rclpy_node, ns)
    node = start(spawn, ns, '-p', f'checkpoint:={path}')
    sensors(spawn, ns)
    node.wait_for_output('ready', 60)
    wait_until(
        lambda: out.status(DiagnosticStatus.ERROR, 'NaN/inf'),
        60,
        'an ERROR diagnostic about NaN outputs',
    )
    wait_until(
        lambda: (
            int(values(out.status(DiagnosticStatus.ERROR, 'NaN/inf'))['nonfinite_outputs']) >= 3
        ),
        30,
        'three skipped frames',
    )
    status = out.status(DiagnosticStatus.ERROR, 'NaN/inf')
    assert 'nothing published' in status.message and int(values(status)['outputs']) == 0
    assert not out.actions and not out.trajs
    assert 'has NaN/inf trajectories' in node.output() and node.popen.poll() is None
    assert node.stop() == 0, node.output()
