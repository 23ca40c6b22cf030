"""The policy node's pure half (`gsdrive_policy.core.inputs`, `core.node_config`): the
route joined with its road edges, the input set held until they came, the camera rig and
its trained-rig check, the observation of one input set and what /diagnostics says. No ROS,
no network: core types in, decisions out, milliseconds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core import CAMERA_NAMES, Camera, CameraRig, EgoState, Route, nuscenes_rig
from gsdrive_msgs_py.core.convert import FrameMismatch
from gsdrive_policy.core.config import get_config, small_config
from gsdrive_policy.core.inputs import (
    ERROR,
    OK,
    WARN,
    CameraCalibration,
    InputHealth,
    NonFiniteOutputs,
    PolicyInputs,
    RouteUpdate,
    answer_of,
    straight_ahead,
)
from gsdrive_policy.core.node_config import PolicyNodeConfig
from gsdrive_policy.core.observation import Observation, observation_from_core
from gsdrive_policy.core.policy import PolicyOutput

T0 = 1_000_000_000  # every episode's route stamp (the sim epoch)
PTS = np.stack([np.arange(0.0, 60.0, 2.0), 0.02 * np.arange(0.0, 60.0, 2.0)], axis=1)
EGO = EgoState(T0, 2.0, 0.5, 0.3, 4.0, 0.01)
S = 1_000_000_000  # one second [ns]


def _route(stamp_ns: int = T0, shift_m: float = 0.0) -> Route:
    return Route(stamp_ns, PTS + (0.0, shift_m))


def _edge(offset_m: float, stamp_ns: int = T0) -> Route:
    return Route(stamp_ns, PTS + (0.0, offset_m))


def _assert_same(a: Observation, b: Observation) -> None:
    for name in (
        'images',
        'K',
        'T_ego_camera',
        'detections',
        'detection_mask',
        'ego',
        'route',
        'road_edges',
    ):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            torch.testing.assert_close(x, y, rtol=0, atol=0, msg=name)


# ---- the route and the input set held for it ---------------------------------------------
def test_input_sets_are_held_until_the_route_came_and_the_latest_is_answered() -> None:
    inputs = PolicyInputs([], get_config('image_free'))
    assert inputs.missing() == ['route']
    assert inputs.hold('set 0') and inputs.hold('set 1')  # the second replaces the first
    assert inputs.route_came(_route()) == RouteUpdate(held='set 1')
    assert inputs.missing() == [] and inputs.route == _route()
    assert not inputs.hold('set 2')  # with a route: answered at once, nothing held
    assert inputs.route_came(_route(T0 + S)) == RouteUpdate()  # nothing was held
    # An edge-free policy takes the edges of no route and never waits for them.
    assert inputs.edge_came('left', T0 + S, _edge(4.0, T0 + S)) == RouteUpdate()
    assert not inputs.route.has_edges and inputs.missing() == []


def test_a_road_edge_policy_joins_the_three_parts_of_one_stamp() -> None:
    inputs = PolicyInputs([], get_config('image_free_map'), require_route=False)
    assert inputs.require_route and inputs.missing() == ['route']  # always on with edges
    assert inputs.hold('set 0')
    assert inputs.route_came(_route()) == RouteUpdate()
    assert inputs.missing() == ['route_edges'] and inputs.hold('set 1')
    assert inputs.edge_came('right', T0, _edge(-3.0)) == RouteUpdate()
    assert inputs.missing() == ['route_edges']
    assert inputs.edge_came('left', T0, _edge(4.0)) == RouteUpdate(held='set 1')
    assert inputs.missing() == [] and inputs.route == Route(
        T0, PTS, left_edge_xy=PTS + (0.0, 4.0), right_edge_xy=PTS - (0.0, 3.0)
    )


def test_edges_of_another_stamp_are_not_joined_to_the_route() -> None:
    inputs = PolicyInputs([], get_config('image_free_map'))
    inputs.hold('set')
    inputs.route_came(_route())
    for side in ('left', 'right'):
        assert inputs.edge_came(side, T0 + 1, _edge(4.0, T0 + 1)) == RouteUpdate()
    assert not inputs.route.has_edges and inputs.missing() == ['route_edges']
    # The route of their stamp (the next publication) completes them.
    assert inputs.route_came(_route(T0 + 1)) == RouteUpdate(held='set')
    assert inputs.route.stamp_ns == T0 + 1 and inputs.route.has_edges


def test_a_new_episodes_first_route_part_drops_the_old_edges() -> None:
    inputs = PolicyInputs([], get_config('image_free_map'))
    inputs.route_came(_route())
    inputs.edge_came('left', T0, _edge(4.0))
    inputs.edge_came('right', T0, _edge(-3.0))
    assert inputs.route.has_edges and not inputs.hold('set 0')
    # The next episode's route has the same stamp (the sim epoch): its first part to come,
    # whichever, drops the edges in force, so nothing acts on the old road.
    assert inputs.edge_came('left', T0, _edge(6.5)) == RouteUpdate()
    assert not inputs.route.has_edges and inputs.route.points_xy.shape == PTS.shape
    assert inputs.hold('set 1')
    inputs.route_came(_route(shift_m=1.0))
    assert not inputs.route.has_edges and inputs.hold('set 2')
    assert inputs.edge_came('right', T0, _edge(-4.0)) == RouteUpdate(held='set 2')
    np.testing.assert_array_equal(inputs.route.left_edge_xy, PTS + (0.0, 6.5))
    np.testing.assert_array_equal(inputs.route.points_xy, PTS + (0.0, 1.0))


def test_edges_that_cannot_be_joined_are_reported_and_forgotten() -> None:
    inputs = PolicyInputs([], get_config('image_free_map'))
    inputs.hold('set')
    inputs.route_came(_route())
    inputs.edge_came('left', T0, ValueError('a route needs >= 2 points, got 1'))
    update = inputs.edge_came('right', T0, _edge(-3.0))
    assert update.held is None and 'needs >= 2 points' in str(update.error)
    assert inputs.missing() == ['route_edges']
    # The parts were forgotten: a good left edge alone joins nothing.
    assert inputs.edge_came('left', T0, _edge(4.0)) == RouteUpdate()
    assert inputs.missing() == ['route_edges']
    # An edge of another length or frame than its route is refused too.
    inputs.route_came(_route())
    inputs.edge_came('left', T0, Route(T0, PTS[:5]))
    assert 'left road edge has 5 points, the route 30' in str(
        inputs.edge_came('right', T0, _edge(-3.0)).error
    )
    inputs.route_came(_route())
    inputs.edge_came('left', T0, _edge(4.0))
    error = inputs.edge_came('right', T0, Route(T0, PTS, frame_id='odom')).error
    assert isinstance(error, FrameMismatch) and "'odom'" in str(error)
    with pytest.raises(ValueError, match="'left' or 'right'"):
        inputs.edge_came('centre', T0, _edge(0.0))


# ---- the observation ------------------------------------------------------------------------
def test_the_straight_ahead_fallback_is_only_taken_without_require_route() -> None:
    cfg = get_config('image_free')
    held = PolicyInputs([], cfg)
    assert held.hold('set') and held.missing() == ['route']
    free = PolicyInputs([], cfg, require_route=False)
    assert not free.hold('set') and free.missing() == []
    stamp = T0 + 7
    ahead = straight_ahead(EGO, stamp)
    yaw = EGO.yaw_rad
    np.testing.assert_allclose(
        ahead.points_xy, [[2.0, 0.5], [2.0 + 50 * np.cos(yaw), 0.5 + 50 * np.sin(yaw)]]
    )
    assert ahead.stamp_ns == stamp and not ahead.has_edges
    fallback = free.observation(stamp, EGO, None, None)
    _assert_same(fallback, observation_from_core(None, None, EGO, ahead, None, cfg))
    # Once a route came, it is the one acted on.
    free.route_came(_route())
    obs = free.observation(stamp, EGO, None, None)
    _assert_same(obs, observation_from_core(None, None, EGO, _route(), None, cfg))
    assert not torch.equal(obs.route, fallback.route)


def _camera_inputs(trained: CameraRig | None, calls: list[str]) -> PolicyInputs:
    return PolicyInputs(
        CAMERA_NAMES,
        small_config(),
        trained_rig=trained,
        on_rig_mismatch=lambda: calls.append('differs'),
    )


def _calibrate(inputs: PolicyInputs, rig: CameraRig) -> None:
    for c in rig.cameras:
        inputs.calibration[c.name] = CameraCalibration(
            c.intrinsics, np.zeros(5), 'plumb_bob', c.frame_id
        )
    inputs.extrinsics = {c.name: c.T_ego_camera for c in rig.cameras}


def test_the_rig_comes_from_camera_info_and_extrinsics() -> None:
    rig = nuscenes_rig(448, 256)
    inputs = _camera_inputs(None, [])
    with pytest.raises(ValueError, match='camera front: no CameraInfo yet'):
        inputs.camera('front')
    with pytest.raises(ValueError, match=r"no extrinsics for cameras \['front', "):
        inputs.rig()
    _calibrate(inputs, rig)
    assert inputs.rig().digest() == rig.digest()
    del inputs.extrinsics['back']
    with pytest.raises(ValueError, match=r"no extrinsics for cameras \['back'\]"):
        inputs.rig()


def test_a_rig_unlike_the_trained_one_is_warned_about_once() -> None:
    trained = nuscenes_rig(112, 64)
    calls: list[str] = []
    same = _camera_inputs(trained, calls)
    _calibrate(same, nuscenes_rig(448, 256))  # the trained rig at another image size
    same.rig()
    assert calls == []
    moved = CameraRig(
        tuple(  # the front camera 0.5 m further forward
            Camera(c.name, c.frame_id, c.intrinsics, c.T_ego_camera + _shift(i == 0))
            for i, c in enumerate(nuscenes_rig(448, 256).cameras)
        )
    )
    other = _camera_inputs(trained, calls)
    _calibrate(other, moved)
    for _ in range(3):
        other.rig()
    assert calls == ['differs']  # once, not per frame
    # Checked on the first rig only: a later change goes unremarked (as before).
    calls.clear()
    late = _camera_inputs(trained, calls)
    _calibrate(late, nuscenes_rig(448, 256))
    late.rig()
    _calibrate(late, moved)
    late.rig()
    assert calls == []


def _shift(on: bool) -> np.ndarray:
    """A 0.5 m shift along x of the camera's position, when `on`."""
    out = np.zeros((4, 4))
    out[0, 3] = 0.5 if on else 0.0
    return out


def test_the_observation_of_a_camera_set_uses_the_assembled_rig() -> None:
    cfg, rig = small_config(), nuscenes_rig(448, 256)
    inputs = _camera_inputs(None, [])
    _calibrate(inputs, rig)
    inputs.route_came(_route())
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (256, 448, 3), dtype=np.uint8) for _ in rig.cameras]
    _assert_same(
        inputs.observation(T0, EGO, None, images),
        observation_from_core(images, rig, EGO, _route(), None, cfg),
    )
    inputs.extrinsics = {}
    with pytest.raises(ValueError, match='no extrinsics'):
        inputs.observation(T0, EGO, None, images)


# ---- the outputs ---------------------------------------------------------------------------
def _output(trajectories: torch.Tensor, probs: list[float], ix: int, iy: int) -> PolicyOutput:
    z = torch.zeros(1)
    return PolicyOutput(
        trajectories,
        torch.tensor([probs]),
        z,
        z,
        z,
        z,
        z,
        z,
        torch.tensor([ix]),
        torch.tensor([iy]),
        z,
    )


def test_the_answer_is_the_most_probable_mode_and_the_anchor_action() -> None:
    cfg = get_config('image_free')
    traj = torch.arange(3 * 6 * 2, dtype=torch.float64).reshape(1, 3, 6, 2) / 10
    answer = answer_of(_output(traj, [0.2, 0.5, 0.3], 4, 2), T0, cfg)
    assert answer.trajectories.chosen_mode == 1 and answer.trajectories.stamp_ns == T0
    np.testing.assert_allclose(answer.plan_xy, traj[0, 1].numpy(), rtol=1e-6)
    assert (answer.action.index_x, answer.action.index_y) == (4, 2)
    assert (answer.action.waypoint_x_m, answer.action.waypoint_y_m) == cfg.grid.waypoint(4, 2)
    with pytest.raises(ValueError):  # an anchor index off the grid
        answer_of(_output(traj, [0.2, 0.5, 0.3], 10_000, 2), T0, cfg)
    traj[0, 2, 3, 0] = float('nan')
    with pytest.raises(
        NonFiniteOutputs,
        match=f'policy output at {T0} has NaN/inf '
        r'trajectories and mode probabilities \(is the checkpoint broken\?\): '
        'nothing published',
    ):
        answer_of(_output(traj, [0.2, float('inf'), 0.3], 4, 2), T0, cfg)


# ---- /diagnostics ---------------------------------------------------------------------------
def _values(report: object) -> dict[str, str]:
    return dict(report.values)


def test_health_is_ok_then_stale_when_outputs_stop() -> None:
    health = InputHealth(2 * S, now_s=100.0)
    rep = health.report(101.0, [], {'odom': int(100.5 * S)}, 0, 0)
    assert (rep.level, rep.message, rep.warn) == (OK, 'ok', False)
    health.answered(101.0)
    rep = health.report(103.5, ['cam:front'], {'odom': int(101.0 * S)}, 2, 1)
    assert rep.level == WARN and rep.warn
    assert rep.message == "no output for 2.5 s; missing ['cam:front']"
    assert _values(rep) == {
        'outputs': '1',
        'skipped_frames': '0',
        'bad_inputs': '0',
        'nonfinite_outputs': '0',
        'step_errors': '0',
        'dropped_sets': '2',
        'time_jumps': '1',
        'missing': 'cam:front',
        'late': 'odom',
    }
    rep = health.report(103.5, [], {'odom': int(101.0 * S), 'dets': int(103 * S)}, 0, 0)
    assert rep.message == "no output for 2.5 s; missing ['odom']"  # none missing: the late


def test_health_waits_quietly_between_episodes() -> None:
    health = InputHealth(2 * S, now_s=0.0)
    health.episode_ended(5 * S)
    health.input_came(5 * S, now_s=1.0)  # the episode's last observation
    rep = health.report(2.5, [], {}, 0, 0)  # not yet quiet for stale_after_s: stale
    assert rep.level == WARN and rep.warn
    rep = health.report(3.5, ['route'], {}, 0, 0)
    assert (rep.level, rep.message, rep.warn) == (
        OK,
        'episode ended: waiting for the next one',
        False,
    )
    assert _values(rep)['missing'] == 'route'
    health.input_came(T0, now_s=4.0)  # the next episode's first observation
    rep = health.report(6.5, [], {}, 0, 0)
    assert rep.level == WARN and rep.warn and rep.message.startswith('no output for 6.5 s')


def test_skipped_frames_are_counted_and_the_worst_is_reported_once() -> None:
    health = InputHealth(2 * S, now_s=0.0)
    assert health.skip('step_errors', ERROR, 'boom') == 'boom (step_errors: 1 frames so far)'
    assert health.skip('bad_inputs', WARN, 'bad') == 'bad (bad_inputs: 1 frames so far)'
    rep = health.report(1.0, [], {}, 0, 0)
    assert (rep.level, rep.message, rep.warn) == (ERROR, 'boom', False)  # the worst
    assert _values(rep)['skipped_frames'] == '2' and _values(rep)['step_errors'] == '1'
    assert health.report(1.5, [], {}, 0, 0)[:2] == (OK, 'ok')  # reported: forgotten
    health.skip('bad_inputs', WARN, 'bad again')
    rep = health.report(3.0, [], {}, 0, 0)  # a skip as bad as staleness wins the message
    assert (rep.level, rep.message, rep.warn) == (WARN, 'bad again', True)
    assert health.skipped == {'bad_inputs': 2, 'nonfinite_outputs': 0, 'step_errors': 1}


# ---- the node's parameters ------------------------------------------------------------------
def test_the_node_config_names_its_topics_and_refuses_bad_ones() -> None:
    cfg = PolicyNodeConfig()
    assert cfg.image_topic_names()[0] == 'camera/front/image_raw'
    assert cfg.info_topic_names()[-1] == 'camera/back_right/camera_info'
    assert (
        PolicyNodeConfig(image_transport='compressed').image_topic_names()[0]
        == 'camera/front/image_raw/compressed'
    )
    assert PolicyNodeConfig(
        cameras=['a'], image_topics=['x'], camera_info_topics=['y']
    ).image_topic_names() == ['x']
    assert (cfg.sync_tolerance_ns, cfg.stale_after_ns) == (30_000_000, 2 * S)
    names = [name for name, _, _ in PolicyNodeConfig.parameters()]
    assert names[:3] == ['checkpoint', 'cameras', 'image_topics'] and 'require_route' in names
    assert dict((n, d) for n, d, _ in PolicyNodeConfig.parameters())['cameras'] == list(
        CAMERA_NAMES
    )
    with pytest.raises(ValueError, match=r'per camera \(6\); got 2 and 6'):
        PolicyNodeConfig(image_topics=['a', 'b'])
    with pytest.raises(
        ValueError, match="image_transport must be 'raw' or 'compressed', got 'foo'"
    ):
        PolicyNodeConfig(image_transport='foo')
