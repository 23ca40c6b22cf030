"""The record and replay executables, run the way `ros2 run` runs them."""

from __future__ import annotations

import re
import signal
import sys
from pathlib import Path

import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy

from conftest import HELPERS, SRC_DIR, executable, wait_until
from gsdrive_msgs_py.core import Topics
from gsdrive_msgs_py.core.episode import EpisodeReader, iter_messages, read_episode_info
from gsdrive_msgs_py.ros.contract import CLOCK_QOS, LATCHED_QOS

pytestmark = pytest.mark.ros


def declared_executables() -> list[tuple[str, str]]:
    """(package, executable) for every console_scripts entry of every ament_python package."""
    out = []
    for setup in sorted(SRC_DIR.glob('*/setup.py')):
        pkg = setup.parent.name
        out += [(pkg, m) for m in re.findall(r"'([\w-]+)\s*=\s*[\w.]+:\w+'", setup.read_text())]
    return out


# Every executable needs a test here that runs it (checked below).
# (reindex: tests/contract/test_recovery.py runs the installed executable)
SMOKE_TESTED = {
    ('gsdrive_msgs_py', 'record'),
    ('gsdrive_msgs_py', 'replay'),
    ('gsdrive_msgs_py', 'reindex'),
    ('gsdrive_policy', 'policy_node'),
    ('gsdrive_sim', 'sim_node'),
}


def test_every_executable_is_installed_and_smoke_tested() -> None:
    exes = declared_executables()
    assert ('gsdrive_msgs_py', 'record') in exes
    for pkg, exe in exes:
        path = executable(pkg, exe)
        assert path.is_file() and path.stat().st_mode & 0o111, f'{path} missing'
        assert (pkg, exe) in SMOKE_TESTED, f'{pkg}/{exe} has no smoke test'
    for pkg in {p.parent.name for p in SRC_DIR.glob('*/package.xml')}:
        xml = (SRC_DIR / pkg / 'package.xml').read_text()
        assert '<package format="3">' in xml, pkg


def test_launch_files_are_installed_and_compile() -> None:
    from conftest import INSTALL

    launch = sorted(SRC_DIR.glob('*/launch/*.launch.py'))
    assert launch
    for f in launch:
        compile(f.read_text(), str(f), 'exec')
        pkg = f.parents[1].name
        assert (INSTALL / pkg / 'share' / pkg / 'launch' / f.name).exists(), f


def _ticks_in(path: Path, topic: str) -> list[int]:
    out = []
    for raw in iter_messages(path, {topic}):
        d = np.asarray(raw.msg.data)
        out.append(int(d[0]) + 256 * int(d[1]))
    return out


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_recorder_killed_keeps_everything(spawn, tmp_path: Path, sig) -> None:
    ns = '/rec'
    out = tmp_path / 'live.mcap'
    pub = spawn(
        [sys.executable, HELPERS / 'sensor_publisher.py', '--namespace', ns, '--rate', '20'],
        name='pub',
    )
    pub.wait_for_output('publisher ready')
    rec = spawn(
        [
            executable('gsdrive_msgs_py', 'record'),
            '--ros-args',
            '-p',
            f'output:={out}',
            '-r',
            f'__ns:={ns}',
            '-p',
            'source:=test',
            '-p',
            'seed:=5',
            '-p',
            'sim_config_json:=\'{"rate_hz": 20}\'',
        ],
        name='rec',
    )
    rec.wait_for_output(f'recording {ns}/camera/front/image_raw')
    rec.wait_for_output(f'recording {ns}/camera/back_right/image_raw')
    start = len(re.findall(r'tick (\d+)', pub.output()))
    wait_until(lambda: len(re.findall(r'tick', pub.output())) >= start + 20, 20, 'ticks')
    published = [int(k) for k in re.findall(r'tick (\d+)', pub.output())]
    assert rec.stop(sig) == 0, rec.output()
    assert pub.stop() == 0
    assert 'finished' in rec.output()

    t = Topics(ns)
    front = _ticks_in(out, t.image('front'))
    assert front, 'nothing recorded'
    # No gaps, and nothing published before the signal is missing (one tick in flight).
    assert front == list(range(front[0], front[-1] + 1))
    assert front[-1] >= published[-1] - 1
    for cam in ('front_left', 'back'):  # the same, up to the tick in flight at the signal
        ticks = _ticks_in(out, t.image(cam))
        assert ticks == list(range(ticks[0], ticks[-1] + 1))
        assert abs(ticks[-1] - front[-1]) <= 1 and ticks[-1] >= published[-1] - 1
    from rosbags.highlevel import AnyReader

    with AnyReader([out]) as reader:
        topics = {c.topic for c in reader.connections}
        assert {t.camera_rig, t.route, t.detections, t.odometry, t.clock} <= topics
        n = sum(1 for _ in reader.messages())
    assert n == sum(1 for _ in iter_messages(out))
    info = read_episode_info(out)
    assert (info.source, info.seed, info.sim_config) == ('test', 5, {'rate_hz': 20})
    assert info.rig is not None and len(info.rig) == 6
    frames = list(EpisodeReader(out, topics=t))
    assert len(frames) >= len(front) - 2 and frames[-1].ego is not None
    if sig == signal.SIGINT:  # what `record` writes, `replay` plays (its offered QoS too)
        rep = spawn(
            [
                executable('gsdrive_msgs_py', 'replay'),
                '--ros-args',
                '-p',
                f'input:={out}',
                '-p',
                'rate:=8.0',
                '-r',
                f'__ns:={ns}',
            ],
            name='replay',
        )
        assert rep.popen.wait(timeout=60) == 0, rep.output()
        assert 'replayed' in rep.output()


def test_replay_timing_offset_remap_and_clock(spawn, rclpy_node, tmp_path: Path) -> None:
    from nav_msgs.msg import Path as PathMsg
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image

    from gsdrive_msgs_py.core import Route, nuscenes_rig
    from gsdrive_msgs_py.core.mcap_io import EpisodeInfo
    from gsdrive_msgs_py.ros import codecs
    from gsdrive_msgs_py.ros.episode_writer import RosEpisodeWriter

    t = Topics('/rp')
    rig = nuscenes_rig(16, 8)
    path = tmp_path / 'ep.mcap'
    t0, dt = 5_000_000_000, 100_000_000
    with RosEpisodeWriter(path, EpisodeInfo(source='test'), topics=t) as w:
        w.write_static(rig, Route(t0, np.array([[0.0, 0], [9.0, 0]])), t0)
        for k in range(20):
            img = np.zeros((8, 16, 3), dtype=np.uint8)
            img[0, 0, 0] = k
            w.write_msg(t.image('front'), codecs.image_to_msg(img, t0 + k * dt, 'f'), t0 + k * dt)
            w.write_msg(t.clock, codecs.clock_msg(t0 + k * dt), t0 + k * dt)

    got, clocks, routes = [], [], []
    best_effort = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
    rclpy_node.create_subscription(
        Image, '/remapped/front', lambda m: got.append(int(m.data[0])), QoSProfile(depth=100)
    )
    rclpy_node.create_subscription(Image, t.image('front'), lambda m: got.append(-1), best_effort)
    rclpy_node.create_subscription(
        Clock, t.clock, lambda m: clocks.append(m.clock.sec * 10**9 + m.clock.nanosec), CLOCK_QOS
    )
    rclpy_node.create_subscription(PathMsg, t.route, routes.append, LATCHED_QOS)
    rep = spawn(
        [
            executable('gsdrive_msgs_py', 'replay'),
            '--ros-args',
            '-p',
            f'input:={path}',
            '-p',
            'rate:=4.0',
            '-p',
            'start_offset_s:=0.5',
            '-r',
            '__ns:=/rp',
            '-p',
            'delay_s:=0.3',
            '-p',
            f'remap:=["{t.image("front")}:=/remapped/front"]',
            '-p',
            'wait_for_topics:=["/remapped/front", "/rp/clock"]',
        ],
        name='replay',
    )
    assert rep.popen.wait(timeout=60) == 0, rep.output()
    wait_until(lambda: got and got[-1] == 19, 5, 'replayed images')
    # The offset of 0.5 s skips ticks 0-4, the remap moves the topic, order is kept (the
    # first images can be lost while the subscription is still matching).
    assert got == sorted(set(got)) and got[0] >= 5 and len(got) >= 10, got
    # The clock comes from the log (generated once per message; recorded clock not resent).
    assert clocks and clocks == sorted(clocks) and clocks[-1] == t0 + 19 * dt
    assert set(clocks) <= {t0 + k * dt for k in range(20)}
    assert 'replayed' in rep.output()


def test_replay_loop_and_no_clock(spawn, rclpy_node, tmp_path: Path) -> None:
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image

    from gsdrive_msgs_py.core.mcap_io import EpisodeInfo
    from gsdrive_msgs_py.ros import codecs
    from gsdrive_msgs_py.ros.episode_writer import RosEpisodeWriter

    t = Topics('/lp')
    path = tmp_path / 'loop.mcap'
    with RosEpisodeWriter(path, EpisodeInfo(source='test'), topics=t) as w:
        for k in range(5):
            img = np.zeros((2, 2, 3), dtype=np.uint8)
            img[0, 0, 0] = k
            w.write_msg(t.image('front'), codecs.image_to_msg(img, k * 10**8, 'f'), k * 10**8)
    got, clocks = [], []
    rclpy_node.create_subscription(
        Image, t.image('front'), lambda m: got.append(int(m.data[0])), QoSProfile(depth=100)
    )
    rclpy_node.create_subscription(Clock, t.clock, clocks.append, CLOCK_QOS)
    rep = spawn(
        [
            executable('gsdrive_msgs_py', 'replay'),
            '--ros-args',
            '-p',
            f'input:={path}',
            '-p',
            'loop:=true',
            '-p',
            'rate:=5.0',
            '-p',
            'publish_clock:=false',
            '-r',
            '__ns:=/lp',
            '-p',
            'delay_s:=0.2',
            '-p',
            f'wait_for_topics:=["{t.image("front")}"]',
        ],
        name='loop',
    )
    wait_until(lambda: len(got) >= 12, 30, 'two loops')
    assert rep.stop(signal.SIGINT) == 0, rep.output()
    assert got[:10] == [0, 1, 2, 3, 4] * 2 and not clocks


def test_replay_moves_the_recorded_stack_into_its_namespace(
    spawn, rclpy_node, tmp_path: Path
) -> None:
    """A drive recorded under /rec replays, with the standard `-r __ns:=/moved`, on
    /moved/... (as a sim there would publish); the removed `namespace` parameter is refused
    with the remap named."""
    from sensor_msgs.msg import Image

    from gsdrive_msgs_py.core.episode import read_episode_info
    from gsdrive_msgs_py.core.mcap_io import EpisodeInfo
    from gsdrive_msgs_py.ros import codecs
    from gsdrive_msgs_py.ros.episode_writer import RosEpisodeWriter

    rec, moved = Topics('/rec'), Topics('/moved')
    path = tmp_path / 'rec.mcap'
    with RosEpisodeWriter(path, EpisodeInfo(source='test'), topics=rec) as w:
        for k in range(5):
            img = np.zeros((2, 2, 3), dtype=np.uint8)
            img[0, 0, 0] = k
            w.write_msg(rec.image('front'), codecs.image_to_msg(img, k * 10**8, 'f'), k * 10**8)
    assert read_episode_info(path).namespace == '/rec'
    got: list[int] = []
    rclpy_node.create_subscription(
        Image, moved.image('front'), lambda m: got.append(int(m.data[0])), QoSProfile(depth=100)
    )
    rep = spawn(
        [
            executable('gsdrive_msgs_py', 'replay'),
            '--ros-args',
            '-p',
            f'input:={path}',
            '-p',
            'rate:=5.0',
            '-r',
            '__ns:=/moved',
            '-p',
            'delay_s:=0.2',
            '-p',
            f'wait_for_topics:=["{moved.image("front")}"]',
        ],
        name='moved',
    )
    assert rep.popen.wait(timeout=60) == 0, rep.output()
    wait_until(lambda: len(got) == 5, 10, 'the moved images')
    assert 'recorded under /rec: replaying under /moved' in rep.output()
    bad = spawn(
        [
            executable('gsdrive_msgs_py', 'replay'),
            '--ros-args',
            '-p',
            f'input:={path}',
            '-p',
            'namespace:=/moved',
        ],
        name='refused',
    )
    assert bad.popen.wait(timeout=30) == 2
    assert '--ros-args -r __ns:=/moved' in bad.output(), bad.output()


def test_replay_bad_input_fails_clearly(spawn, tmp_path: Path) -> None:
    rep = spawn(
        [
            executable('gsdrive_msgs_py', 'replay'),
            '--ros-args',
            '-p',
            f'input:={tmp_path / "nope.mcap"}',
        ],
        name='bad',
    )
    assert rep.popen.wait(timeout=30) == 2
    assert 'no episode file' in rep.output()
    rep = spawn(
        [
            executable('gsdrive_msgs_py', 'replay'),
            '--ros-args',
            '-p',
            f'input:={tmp_path / "nope.mcap"}',
            '-p',
            'remap:=["broken"]',
        ],
        name='bad2',
    )
    assert rep.popen.wait(timeout=30) == 2
    assert 'must look like /from/topic:=/to/topic' in rep.output()


def test_recorder_refuses_an_existing_output(spawn, tmp_path: Path) -> None:
    out = tmp_path / 'taken.mcap'
    out.write_bytes(b'an earlier episode' * 1000)
    rec = spawn(
        [
            executable('gsdrive_msgs_py', 'record'),
            '--ros-args',
            '-p',
            f'output:={out}',
            '-r',
            '__ns:=/refuse',
        ],
        name='rec',
    )
    assert rec.popen.wait(timeout=30) == 2
    assert 'exists' in rec.output() and 'overwrite:=true' in rec.output()
    assert out.read_bytes() == b'an earlier episode' * 1000  # untouched
