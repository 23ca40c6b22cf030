"""The policy node's pure configuration beside its parameters: the streams one input set
joins, and the options it acts with (no ROS needed)."""

from __future__ import annotations

from gsdrive_policy.core.node_config import PolicyNodeConfig


def test_sync_streams_are_the_cameras_the_odometry_and_the_detections_when_used() -> None:
    cfg = PolicyNodeConfig(cameras=['front', 'back'])
    assert cfg.sync_streams() == ['cam:front', 'cam:back', 'odom', 'dets']
    assert PolicyNodeConfig(cameras=['front'], use_detections=False).sync_streams() == [
        'cam:front',
        'odom',
    ]


def test_act_options_zero_means_the_checkpoint_config() -> None:
    assert PolicyNodeConfig().act_options() == {'cfg_scale': None, 'ode_steps': None}
    assert PolicyNodeConfig(cfg_scale=1.5, ode_steps=4).act_options() == {
        'cfg_scale': 1.5,
        'ode_steps': 4,
    }
