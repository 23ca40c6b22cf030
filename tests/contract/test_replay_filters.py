"""Which recorded topics `replay` publishes: the topics / exclude filters and the default that
leaves the recorded policy outputs to a live policy node."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rclpy.qos import QoSProfile

from conftest import executable, wait_until
from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, AnchorAction, Topics
from gsdrive_msgs_py.ros.replay import POLICY_OUTPUT, TopicFilter

NS = '/rf'
T = Topics(NS)
FILE_TOPICS = [T.image('front'), T.odometry, T.detections, T.action, T.plan, T.clock]


def test_everything_but_the_policy_outputs_by_default() -> None:
    f = TopicFilter(policy_prefix=f'{NS}/policy/')
    assert [t for t in FILE_TOPICS if f.skip_reason(t) is None] == [
        T.image('front'),
        T.odometry,
        T.detections,
        T.clock,
    ]
    assert f.skip_reason(T.action) == POLICY_OUTPUT
    assert f.skip_reason('/other/policy/action') is None  # another namespace's
    assert all(TopicFilter(policy_prefix=None).skip_reason(t) is None for t in FILE_TOPICS)


def test_include_exclude_rule() -> None:
    # Empty strings (the ROS string-array default ['']) mean nothing.
    assert TopicFilter([''], ['']).skip_reason(T.odometry) is None
    f = TopicFilter([T.image('front'), T.odometry, T.action], policy_prefix=f'{NS}/policy/')
    assert f.skip_reason(T.detections) == 'not in topics'
    assert f.skip_reason(T.odometry) is None
    assert f.skip_reason(T.action) is None  # named in topics: the policy default gives way
    assert f.skip_reason(T.plan) == 'not in topics'
    # An exclude entry is a regex over the whole name; a plain name matches just itself.
    f = TopicFilter(exclude=[T.odometry, r'.*/camera/.*'])
    assert f.skip_reason(T.odometry) == f'excluded by {T.odometry!r}'
    assert f.skip_reason(T.odometry + '_raw') is None  # whole-name match, not a prefix
    assert f.skip_reason(T.image('front')).startswith('excluded by')
    assert f.skip_reason(T.detections) is None
    # Exclusion wins over topics.
    assert TopicFilter([T.odometry], [T.odometry]).skip_reason(T.odometry).startswith('excl')


def test_bad_filters_are_value_errors() -> None:
    with pytest.raises(ValueError, match=r"exclude pattern '\(unclosed' is not a valid"):
        TopicFilter(exclude=['(unclosed'])
    with pytest.raises(ValueError, match='absolute topic names'):
        TopicFilter(['rf/ego/odom'])
    TopicFilter([T.odometry]).check_available(FILE_TOPICS)
    with pytest.raises(ValueError, match=r"\['/rf/no/such'\] are not in the episode file"):
        TopicFilter([T.odometry, '/rf/no/such']).check_available(FILE_TOPICS)


@pytest.fixture
def episode(tmp_path: Path) -> Path:
    """Ten ticks of a front image, odometry and the policy's action answering each."""
    from gsdrive_msgs_py.core import EgoState
    from gsdrive_msgs_py.core.mcap_io import EpisodeInfo
    from gsdrive_msgs_py.ros import codecs
    from gsdrive_msgs_py.ros.episode_writer import RosEpisodeWriter

    path = tmp_path / 'drive.mcap'
    t0, dt = 1_000_000_000, 100_000_000
    with RosEpisodeWriter(path, EpisodeInfo(source='test'), topics=T) as w:
        for k in range(10):
            stamp = t0 + k * dt
            img = np.zeros((8, 16, 3), dtype=np.uint8)
            img[0, 0, 0] = k
            w.write_msg(T.image('front'), codecs.image_to_msg(img, stamp, 'f'), stamp)
            w.write_msg(T.odometry, codecs.ego_to_odometry(EgoState(stamp, k, 0, 0, 5, 0)), stamp)
            w.write_msg(
                T.action,
                codecs.action_to_msg(AnchorAction.from_indices(DEFAULT_ANCHOR_GRID, 3, 2, stamp)),
                stamp,
            )
    return path


def test_replay_leaves_actions_to_the_live_policy(spawn, rclpy_node, episode: Path) -> None:
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import Image

    from gsdrive_interfaces.msg import AnchorAction as AnchorActionMsg

    got: dict[str, list] = {'image': [], 'odom': [], 'action': []}
    qos = QoSProfile(depth=100)
    rclpy_node.create_subscription(Image, T.image('front'), got['image'].append, qos)
    rclpy_node.create_subscription(Odometry, T.odometry, got['odom'].append, qos)
    rclpy_node.create_subscription(AnchorActionMsg, T.action, got['action'].append, qos)

    def replay(*params: str):
        proc = spawn(
            [
                executable('gsdrive_msgs_py', 'replay'),
                '--ros-args',
                '-p',
                f'input:={episode}',
                '-r',
                f'__ns:={NS}',
                '-p',
                'rate:=4.0',
                '-p',
                'delay_s:=0.3',
                '-p',
                'publish_clock:=false',
                '-p',
                f'wait_for_topics:=["{T.image("front")}", "{T.odometry}"]',
                *params,
            ],
            name='replay',
        )
        assert proc.popen.wait(timeout=60) == 0, proc.output()
        return proc

    # Default: the sensors go out, the recorded actions do not (a live policy answers).
    rep = replay()
    wait_until(lambda: len(got['image']) == 10 and len(got['odom']) == 10, 10, 'sensors')
    assert not got['action'] and rclpy_node.count_publishers(T.action) == 0
    assert f"not replaying the recorded policy outputs ['{T.action}']" in rep.output()
    assert 'include_policy_outputs:=true' in rep.output()

    # Policy outputs back on, the camera excluded by a regex: actions and odometry only.
    for v in got.values():
        v.clear()
    rep = replay(
        '-p',
        'include_policy_outputs:=true',
        '-p',
        'exclude:=[".*/camera/.*"]',
        '-p',
        f'wait_for_topics:=["{T.odometry}", "{T.action}"]',
    )
    wait_until(lambda: len(got['action']) == 10 and len(got['odom']) == 10, 10, 'actions')
    assert not got['image']
    assert f"not replaying ['{T.image('front')}'] (topics / exclude)" in rep.output()


@pytest.mark.parametrize(
    'params, message',
    [
        (['topics:=["/rf/ego/odom", "/rf/no/such"]'], "['/rf/no/such'] are not in the episode"),
        (['exclude:=["[bad"]'], "exclude pattern '[bad' is not a valid regular expression"),
    ],
    ids=['unknown-topic', 'bad-regex'],
)
def test_bad_filters_fail_at_start_up(
    spawn, episode: Path, params: list[str], message: str
) -> None:
    argv = [
        executable('gsdrive_msgs_py', 'replay'),
        '--ros-args',
        '-p',
        f'input:={episode}',
        '-r',
        f'__ns:={NS}',
    ]
    for p in params:
        argv += ['-p', p]
    rep = spawn(argv, name='bad')
    assert rep.popen.wait(timeout=30) == 2, rep.output()
    assert message in rep.output()
