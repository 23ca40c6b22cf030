"""The paper's closed-loop metrics on hand-made episodes with hand-computed values."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from gsdrive_msgs_py.core import EgoState, Route, nuscenes_rig
from gsdrive_msgs_py.core.mcap_io import EpisodeInfo
from gsdrive_msgs_py.ros.episode_writer import RosEpisodeWriter
from training.driving_metrics import (
    PAPER_METRICS,
    ComfortThresholds,
    EpisodeLog,
    EpisodeMetrics,
    MetricsConfig,
    aggregate,
    count_lane_changes,
    episode_log_from_mcap,
    episode_metrics,
    lateral_runs,
    project_on_route,
)


def rollout(
    speed_mps: np.ndarray,  # [T]
    yaw_rate_rps: np.ndarray | float,  # [T] or scalar
    dt_s: float,
    x0: float = 0.0,
    y0: float = 0.0,
    yaw0: float = 0.0,
    **kwargs,
) -> EpisodeLog:
    """Integrate speed and yaw rate (mid-point rule) into a logged episode."""
    v = np.asarray(speed_mps, dtype=np.float64)
    w = np.broadcast_to(np.asarray(yaw_rate_rps, dtype=np.float64), v.shape)
    n = v.shape[0]
    x, y, yaw = np.full(n, x0), np.full(n, y0), np.full(n, yaw0)
    for k in range(1, n):
        vm, wm = 0.5 * (v[k - 1] + v[k]), 0.5 * (w[k - 1] + w[k])
        mid = yaw[k - 1] + 0.5 * wm * dt_s
        x[k] = x[k - 1] + vm * dt_s * math.cos(mid)
        y[k] = y[k - 1] + vm * dt_s * math.sin(mid)
        yaw[k] = yaw[k - 1] + wm * dt_s
    return EpisodeLog(
        t_s=np.arange(n) * dt_s, x_m=x, y_m=y, yaw_rad=yaw, speed_mps=v, yaw_rate_rps=w, **kwargs
    )


def lateral_log(offset_m: np.ndarray, speed_mps: float = 10.0, dt_s: float = 0.1) -> EpisodeLog:
    """Driving along +x at `speed_mps` with lateral offset `offset_m` [T] from the x axis."""
    n = offset_m.shape[0]
    x = np.arange(n) * speed_mps * dt_s
    yaw = np.arctan2(np.gradient(offset_m), np.gradient(x))
    return EpisodeLog(
        t_s=np.arange(n) * dt_s,
        x_m=x,
        y_m=offset_m,
        yaw_rad=yaw,
        speed_mps=np.full(n, speed_mps),
        route_xy=np.array([[-10.0, 0.0], [x[-1] + 10.0, 0.0]]),
    )


def lane_change(
    amplitude_m: float, n: int = 80, there_and_back: bool = False
) -> np.ndarray:  # [n]
    """A smooth (cosine) lateral move of `amplitude_m`, and back again if asked."""
    u = np.linspace(0.0, 1.0, n)
    if there_and_back:
        return amplitude_m * 0.5 * (1.0 - np.cos(2.0 * np.pi * u))
    return amplitude_m * 0.5 * (1.0 - np.cos(np.pi * u))


def test_constant_speed_straight_line_off_axis() -> None:
    # Heading 0.7 rad: the world-frame atan2 of the motion would read 0.7, the ego frame 0.
    v, dt, n, yaw = 10.0, 0.1, 21, 0.7
    d = np.arange(n) * v * dt
    route = np.array([[-5.0, 0.0], [300.0, 0.0]]) @ np.array(
        [[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]]
    )
    ep = EpisodeLog(
        t_s=np.arange(n) * dt,
        x_m=d * math.cos(yaw),
        y_m=d * math.sin(yaw),
        yaw_rad=np.full(n, yaw),
        speed_mps=np.full(n, v),
        yaw_rate_rps=np.zeros(n),
        route_xy=route,
    )
    m = episode_metrics(ep)
    assert m.num_samples == n and m.duration_s == pytest.approx(2.0)
    assert m.mean_speed_mps == pytest.approx(v)
    assert m.max_abs_accel_mps2 == 0.0 and m.max_abs_jerk_mps3 == 0.0
    assert m.lane_changes == 0
    assert m.msa_motion_rad == pytest.approx(0.0, abs=1e-12)
    assert m.max_yaw_rate_rps == 0.0 and m.max_abs_lat_accel_mps2 == 0.0
    assert m.max_lon_accel_mps2 == 0.0 and m.min_lon_accel_mps2 == 0.0
    assert m.comfortable is True and m.yaw_rate_source == 'logged'
    # No events, rewards or steering: named as unavailable, not guessed.
    assert m.episode_reward is None and m.max_steer_rad is None
    assert m.collided is m.off_road is m.route_complete is m.time_limit is m.success is None
    names = {u.split(':')[0] for u in m.unavailable}
    assert names == {
        'episode_reward',
        'max_steer_rad',
        'collided',
        'off_road',
        'route_complete',
        'time_limit',
        'success',
    }


def test_constant_acceleration() -> None:
    a, v0, dt, n = 2.0, 5.0, 0.5, 9
    t = np.arange(n) * dt
    ep = EpisodeLog(
        t_s=t,
        x_m=v0 * t + 0.5 * a * t**2,
        y_m=np.zeros(n),
        yaw_rad=np.zeros(n),
        speed_mps=v0 + a * t,
        yaw_rate_rps=np.zeros(n),
    )
    m = episode_metrics(ep)
    assert m.max_abs_accel_mps2 == pytest.approx(a)
    assert m.max_lon_accel_mps2 == pytest.approx(a) and m.min_lon_accel_mps2 == pytest.approx(a)
    assert m.max_abs_jerk_mps3 == pytest.approx(0.0, abs=1e-12)  # forward differences: no ends
    assert m.mean_speed_mps == pytest.approx(v0 + a * 2.0)  # v at the mean time, 2 s
    assert m.msa_motion_rad == pytest.approx(0.0, abs=1e-12)
    assert m.comfortable is True  # 2.0 <= 2.40
    assert m.lane_changes is None and 'lane_changes: no route' in m.unavailable
    braking = EpisodeLog(
        t_s=t, x_m=ep.x_m, y_m=ep.y_m, yaw_rad=ep.yaw_rad, speed_mps=20.0 - 3.0 * t
    )
    mb = episode_metrics(braking)
    assert mb.min_lon_accel_mps2 == pytest.approx(-3.0) and mb.max_abs_accel_mps2 == pytest.approx(
        3.0
    )


def test_known_jerk_uniform_and_uneven_steps() -> None:
    j = 3.0
    t = np.array([0.0, 0.5, 1.0, 1.5])
    ep = EpisodeLog(
        t_s=t, x_m=j * t**3 / 6, y_m=np.zeros(4), yaw_rad=np.zeros(4), speed_mps=0.5 * j * t**2
    )
    m = episode_metrics(ep)
    # a_t = j (t_t + t_{t+1}) / 2 = 0.75, 2.25, 3.75; every jerk is j.
    assert m.max_abs_jerk_mps3 == pytest.approx(j)
    assert m.max_abs_accel_mps2 == pytest.approx(3.75)
    assert m.min_lon_accel_mps2 == pytest.approx(0.75)
    assert m.mean_speed_mps == pytest.approx(np.mean(0.5 * j * t**2))
    assert m.comfortable is False  # 3.75 > 2.40
    # Uneven steps: the jerk divides by the spacing of the accelerations' midpoints.
    t = np.array([0.0, 0.5, 1.5, 1.75, 2.75])
    uneven = EpisodeLog(
        t_s=t, x_m=t, y_m=np.zeros(5), yaw_rad=np.zeros(5), speed_mps=0.5 * j * t**2
    )
    assert episode_metrics(uneven).max_abs_jerk_mps3 == pytest.approx(j)
    # Two samples: no jerk, so no comfort verdict either.
    short = episode_metrics(
        EpisodeLog(
            t_s=[0.0, 1.0],
            x_m=[0.0, 1.0],
            y_m=[0.0, 0.0],
            yaw_rad=[0.0, 0.0],
            speed_mps=[1.0, 1.0],
        )
    )
    assert short.max_abs_jerk_mps3 is None and short.comfortable is None
    assert any(u.startswith('max_abs_jerk_mps3:') for u in short.unavailable)


@pytest.mark.parametrize('logged_yaw_rate', [True, False])
def test_circular_arc(logged_yaw_rate: bool) -> None:
    radius, v, dt, n = 20.0, 5.0, 0.5, 25
    w = v / radius  # 0.25 rad/s
    t = np.arange(n) * dt
    yaw = w * t
    arc = np.linspace(0.0, 3.5, 400)  # the route: the same circle, finely sampled
    ep = EpisodeLog(
        t_s=t,
        x_m=radius * np.sin(yaw),
        y_m=radius * (1.0 - np.cos(yaw)),
        yaw_rad=yaw,
        speed_mps=np.full(n, v),
        yaw_rate_rps=np.full(n, w) if logged_yaw_rate else None,
        route_xy=np.stack([radius * np.sin(arc), radius * (1 - np.cos(arc))], -1),
    )
    m = episode_metrics(ep)
    assert m.yaw_rate_source == ('logged' if logged_yaw_rate else 'yaw')
    assert m.max_yaw_rate_rps == pytest.approx(w)
    assert m.max_abs_lat_accel_mps2 == pytest.approx(v**2 / radius)
    # The chord of a step leaves at half the heading change (atan2 of the chord).
    assert m.msa_motion_rad == pytest.approx(w * dt / 2)
    assert m.max_abs_accel_mps2 == 0.0 and m.lane_changes == 0 and m.comfortable is True
    proj = project_on_route(ep.x_m, ep.y_m, ep.route_xy)
    assert np.abs(proj.offset_m).max() < 2e-3
    np.testing.assert_allclose(proj.arc_m, radius * yaw, atol=1e-3)


def test_msa_skips_standstill_and_folds_reversing_and_reads_true_steer() -> None:
    # Still, then backing straight up along -x while facing +x, with a steering log.
    t = np.arange(5) * 0.5
    x = np.array([0.0, 0.0, -0.5, -1.0, -1.5])
    ep = EpisodeLog(
        t_s=t,
        x_m=x,
        y_m=np.zeros(5),
        yaw_rad=np.zeros(5),
        speed_mps=np.array([0.0, 0.0, -1.0, -1.0, -1.0]),
        steer_rad=np.array([0.0, -0.3, 0.1, 0.2, 0.0]),
    )
    m = episode_metrics(ep)
    assert m.msa_motion_rad == pytest.approx(0.0, abs=1e-12)  # not pi
    assert m.max_steer_rad == pytest.approx(0.3)
    assert m.mean_speed_mps == pytest.approx(-0.6)  # signed
    still = EpisodeLog(
        t_s=t, x_m=np.zeros(5), y_m=np.zeros(5), yaw_rad=np.zeros(5), speed_mps=np.zeros(5)
    )
    ms = episode_metrics(still)
    assert ms.msa_motion_rad is None and any(
        u.startswith('msa_motion_rad:') for u in ms.unavailable
    )
    # A sideways slip of 1 m per 1 m forward reads 45 degrees.
    slip = EpisodeLog(
        t_s=[0.0, 1.0], x_m=[0.0, 1.0], y_m=[0.0, 1.0], yaw_rad=[0.0, 0.0], speed_mps=[1.0, 1.0]
    )
    assert episode_metrics(slip).msa_motion_rad == pytest.approx(math.pi / 4)


@pytest.mark.parametrize(
    ('amplitude', 'there_and_back', 'expected'),
    [
        (0.55, False, 0),
        (0.65, False, 1),
        (3.5, False, 1),
        (3.5, True, 2),
        (0.65, True, 2),
        (0.55, True, 0),
        (-3.5, False, 1),
    ],
)
def test_lane_changes(amplitude: float, there_and_back: bool, expected: int) -> None:
    offset = lane_change(amplitude, there_and_back=there_and_back)
    m = episode_metrics(lateral_log(offset))
    assert m.lane_changes == expected


def test_lateral_runs_hysteresis() -> None:
    # Noise under the deadband neither ends a run nor starts one.
    rng = np.random.default_rng(0)
    offset = lane_change(3.5, n=200) + rng.uniform(-0.02, 0.02, 200)
    assert count_lane_changes(offset) == 1
    assert count_lane_changes(rng.uniform(-0.02, 0.02, 200)) == 0
    runs = lateral_runs(np.array([0.0, 0.3, 0.7, 0.68, 0.75, 0.0, -0.1]))
    np.testing.assert_allclose(runs, [0.75, -0.85])  # extreme to extreme
    # A lateral wiggle of 0.2 m steps, each reversing: no run reaches 0.6 m.
    assert count_lane_changes(np.tile([0.0, 0.2], 20)) == 0
    # The same displacement slower (10x the samples) is still one lane change.
    assert count_lane_changes(lane_change(0.65, n=2000)) == 1
    assert count_lane_changes(lane_change(0.65), threshold_m=0.7) == 0


def test_route_projection_signs_ends_and_hairpin() -> None:
    route = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])  # right, then a left turn
    proj = project_on_route(
        np.array([2.0, 5.0, 12.0, 9.0]), np.array([1.0, -2.0, 5.0, 5.0]), route
    )
    np.testing.assert_allclose(proj.offset_m, [1.0, -2.0, -2.0, 1.0])
    np.testing.assert_allclose(proj.arc_m, [2.0, 5.0, 15.0, 15.0])
    # Past the ends the offset stays perpendicular to the end segments.
    ends = project_on_route(np.array([-3.0]), np.array([0.5]), route)
    assert ends.offset_m[0] == pytest.approx(0.5) and ends.arc_m[0] == pytest.approx(-3.0)
    # On the outside of the corner the side comes from the mean direction.
    corner = project_on_route(np.array([11.0]), np.array([-1.0]), route)
    assert corner.offset_m[0] == pytest.approx(-math.sqrt(2.0))
    # Hairpin: out along y = 0, back along y = 4. The ego drifts to y = 2.6 on the way out,
    # nearer the return leg; the projection stays on the outbound leg.
    hairpin = np.array([[0.0, 0.0], [50.0, 0.0], [52.0, 2.0], [50.0, 4.0], [0.0, 4.0]])
    x = np.linspace(0.0, 40.0, 81)
    y = np.where(x < 10.0, 0.0, np.minimum((x - 10.0) * 0.26, 2.6))
    proj = project_on_route(x, y, hairpin)
    np.testing.assert_allclose(proj.offset_m, y, atol=1e-9)
    assert (np.diff(proj.arc_m) > 0).all()
    yaw = np.arctan2(np.gradient(y), np.gradient(x))
    ep = EpisodeLog(
        t_s=np.arange(81) * 0.1,
        x_m=x,
        y_m=y,
        yaw_rad=yaw,
        speed_mps=np.full(81, 5.0),
        route_xy=hairpin,
    )
    assert episode_metrics(ep).lane_changes == 1


@pytest.mark.parametrize(
    ('speeds', 'yaw_rate', 'dt', 'comfortable'),
    [
        ([0.0, 1.2, 2.4], 0.0, 0.5, True),  # a = 2.40: the upper boundary
        ([0.0, 1.21, 2.42], 0.0, 0.5, False),  # a = 2.42
        ([8.1, 4.05, 0.0], 0.0, 1.0, True),  # a = -4.05: the lower boundary
        ([8.2, 4.1, 0.0], 0.0, 1.0, False),  # a = -4.10
        ([2.065, 0.0, 2.065], 0.0, 1.0, True),  # a = -2.065, 2.065: jerk 4.13
        ([2.07, 0.0, 2.07], 0.0, 1.0, False),  # jerk 4.14
        ([9.78, 9.78, 9.78], 0.5, 0.5, True),  # lateral 9.78 x 0.5 = 4.89
        ([9.78, 9.78, 9.78], 0.51, 0.5, False),  # lateral 4.99
        ([1.0, 1.0, 1.0], 0.95, 0.5, True),  # yaw rate 0.95
        ([1.0, 1.0, 1.0], 0.96, 0.5, False),  # yaw rate 0.96
    ],
)
def test_comfort_boundaries(
    speeds: list[float], yaw_rate: float, dt: float, comfortable: bool
) -> None:
    m = episode_metrics(rollout(np.array(speeds), yaw_rate, dt))
    assert m.comfortable is comfortable


def test_comfort_thresholds_are_configurable_and_validated() -> None:
    ep = rollout(np.array([0.0, 1.2, 2.4]), 0.0, 0.5)
    loose = MetricsConfig(comfort=ComfortThresholds(max_lon_accel_mps2=3.0))
    strict = MetricsConfig(comfort=ComfortThresholds(max_lon_accel_mps2=2.0))
    assert episode_metrics(ep, loose).comfortable and not episode_metrics(ep, strict).comfortable
    with pytest.raises(ValueError, match='min_lon_accel_mps2'):
        ComfortThresholds(min_lon_accel_mps2=3.0)
    with pytest.raises(ValueError, match='max_abs_jerk_mps3'):
        ComfortThresholds(max_abs_jerk_mps3=0.0)
    with pytest.raises(ValueError, match='lane_change_threshold_m'):
        MetricsConfig(lane_change_threshold_m=float('nan'))


def events_log(**events) -> EpisodeLog:
    return rollout(np.full(5, 3.0), 0.0, 0.5, reward=np.array([1.0, 1.0, 0.5, -5.0]), **events)


F4 = np.zeros(4, dtype=bool)


def last(value: bool = True) -> np.ndarray:  # [4] the event in the last transition only
    out = F4.copy()
    out[-1] = value
    return out


@pytest.mark.parametrize(
    ('events', 'success', 'collided'),
    [
        (dict(collided=F4, off_road=F4, route_complete=last(), time_limit=F4), True, False),
        (dict(collided=last(), off_road=F4, route_complete=last(), time_limit=F4), False, True),
        (dict(collided=F4, off_road=last(), route_complete=F4, time_limit=F4), False, False),
        (dict(collided=F4, off_road=F4, route_complete=F4, time_limit=last()), False, False),
        (dict(collided=False, off_road=False, route_complete=True, time_limit=False), True, False),
        (
            dict(collided=np.array([0, 1, 0, 0]), off_road=0, route_complete=1, time_limit=0),
            False,
            True,
        ),
        # Partly logged: decided where a known event settles it, else None.
        (dict(route_complete=F4), False, None),
        (dict(collided=last()), False, True),
        (dict(route_complete=last(), collided=F4), None, False),
    ],
)
def test_success_and_collision(events: dict, success: bool | None, collided: bool | None) -> None:
    m = episode_metrics(events_log(**events))
    assert m.success is success and m.collided is collided
    assert m.episode_reward == pytest.approx(-2.5)
    names = {u.split(':')[0] for u in m.unavailable}
    assert ('success' in names) == (success is None)
    assert ('collided' in names) == (collided is None)


def test_aggregate_skips_none_and_counts() -> None:
    full = dict(collided=F4, off_road=F4, time_limit=F4)
    ok = episode_metrics(events_log(route_complete=last(), **full))
    crash = episode_metrics(
        events_log(route_complete=F4, collided=last(), off_road=F4, time_limit=F4)
    )
    real = episode_metrics(rollout(np.full(5, 6.0), 0.0, 0.5))  # a real drive: no events
    agg = aggregate([ok, crash, real])
    assert agg['n_episodes'] == 3
    assert agg['success_rate'] == pytest.approx(0.5) and agg['success_rate_n'] == 2
    assert agg['collision_rate'] == pytest.approx(0.5) and agg['collision_rate_n'] == 2
    assert agg['episode_reward'] == pytest.approx(-2.5) and agg['episode_reward_n'] == 2
    assert agg['mean_speed_mps'] == pytest.approx(4.0) and agg['mean_speed_mps_n'] == 3
    assert agg['comfortable_fraction'] == 1.0 and agg['comfortable_fraction_n'] == 3
    assert agg['lane_changes'] is None and agg['lane_changes_n'] == 0
    assert agg['max_steer_rad'] is None
    assert set(PAPER_METRICS.values()) <= set(agg)
    assert aggregate([])['n_episodes'] == 0 and aggregate([])['success_rate'] is None
    json.dumps(agg)
    d = ok.to_dict()
    assert json.loads(json.dumps(d))['unavailable'] == list(ok.unavailable)
    assert set(d) == {f for f in EpisodeMetrics.__dataclass_fields__}


def good_fields(n: int = 4) -> dict:
    return dict(
        t_s=np.arange(n) * 0.1,
        x_m=np.arange(n, dtype=float),
        y_m=np.zeros(n),
        yaw_rad=np.zeros(n),
        speed_mps=np.full(n, 10.0),
    )


@pytest.mark.parametrize(
    ('change', 'match'),
    [
        (dict(x_m=np.zeros(3)), r'x_m: expected shape \[4\]'),
        (dict(speed_mps=np.array([1.0, np.nan, 1.0, 1.0])), 'speed_mps: NaN/inf at index 1'),
        (dict(yaw_rate_rps=np.zeros(5)), 'yaw_rate_rps'),
        (dict(steer_rad=np.array([0.0, 0.0, np.inf, 0.0])), 'steer_rad'),
        (dict(t_s=np.array([0.0, 0.1, 0.1, 0.2])), 't_s: must be strictly increasing'),
        (
            dict(t_s=np.array([0.0]), x_m=[0.0], y_m=[0.0], yaw_rad=[0.0], speed_mps=[0.0]),
            't_s: expected shape',
        ),
        (dict(reward=np.zeros(4)), r'reward: expected shape \[3\]'),
        (dict(reward=np.array([0.0, np.nan, 0.0])), 'reward: NaN'),
        (dict(collided=np.array([0, 2, 0])), 'collided: expected booleans'),
        (dict(off_road=np.array([0.0, np.nan, 0.0])), 'off_road: NaN'),
        (dict(time_limit=np.zeros(2, dtype=bool)), 'time_limit: expected shape'),
        (dict(route_complete=np.array(['yes', 'no', 'no'])), 'route_complete: expected numbers'),
        (dict(route_xy=np.zeros((3, 3))), r'route_xy: expected shape \[R, 2\]'),
        (dict(route_xy=np.ones((3, 2))), 'route_xy: all points coincide'),
        (dict(route_xy=np.array([[0.0, 0.0], [np.nan, 1.0]])), 'route_xy: has NaN'),
    ],
)
def test_bad_inputs_name_the_field(change: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        EpisodeLog(**{**good_fields(), **change})


def test_log_is_read_only_copy() -> None:
    fields = good_fields()
    ep = EpisodeLog(**fields)
    fields['x_m'][0] = 99.0
    assert ep.x_m[0] == 0.0
    with pytest.raises(ValueError):
        ep.x_m[0] = 1.0


T0, DT = 1_000_000_000, 500_000_000


def write_arc(
    path: Path, speed: float, yaw_rate: float, ticks: int, step_infos: list | None = None
) -> None:
    rig = nuscenes_rig(32, 16)
    with RosEpisodeWriter(path, EpisodeInfo(source='test')) as w:
        w.write_static(rig, Route(T0, np.array([[-10.0, 0.0], [200.0, 0.0]])), T0)
        for k in range(ticks):
            t, stamp = 0.5 * k, T0 + k * DT
            r = speed / yaw_rate
            yaw = yaw_rate * t
            imgs = {c: np.zeros((16, 32, 3), dtype=np.uint8) for c in rig.names}
            w.write_observation(
                stamp,
                rig,
                imgs,
                EgoState(stamp, r * math.sin(yaw), r * (1 - math.cos(yaw)), yaw, speed, yaw_rate),
                None,
            )
            if step_infos is not None and k > 0:
                w.write_msg('/gsdrive/sim/step_info', step_infos[k - 1], stamp)


def test_mcap_without_step_info(tmp_path: Path) -> None:
    path = tmp_path / 'arc.mcap'
    v, w = 6.0, 0.2
    write_arc(path, v, w, 12)
    ep = episode_log_from_mcap(path)
    assert ep.num_samples == 12 and ep.t_s[-1] == pytest.approx(5.5)
    assert ep.route_xy is not None and ep.reward is None and ep.collided is None
    m = episode_metrics(ep)
    assert m.mean_speed_mps == pytest.approx(v) and m.max_yaw_rate_rps == pytest.approx(w)
    assert m.max_abs_lat_accel_mps2 == pytest.approx(v * w)
    assert m.msa_motion_rad == pytest.approx(w * 0.5 / 2, rel=1e-6)
    assert m.max_abs_accel_mps2 == pytest.approx(0.0, abs=1e-9)
    # Circling away from the straight route: one long leftward run.
    assert m.lane_changes == 1
    assert m.episode_reward is None and m.success is None and m.collided is None


def test_mcap_with_step_info(tmp_path: Path) -> None:
    from gsdrive_interfaces.msg import StepInfo

    n = 8
    infos = [
        StepInfo(step_index=k, reward_survival=1.0, reward_progress=0.25, reward_comfort=-0.05)
        for k in range(n - 1)
    ]
    infos[-1].collided_static = True
    infos[-1].reward_collision_static = -5.0
    path = tmp_path / 'steps.mcap'
    write_arc(path, 4.0, 0.1, n, infos)
    m = episode_metrics(episode_log_from_mcap(path))
    assert m.episode_reward == pytest.approx(7 * 1.2 - 5.0)
    assert m.collided is True and m.off_road is False and m.time_limit is False
    assert m.route_complete is False and m.success is False
    assert not any(
        u.split(':')[0] in ('collided', 'success', 'episode_reward') for u in m.unavailable
    )


def test_mcap_of_two_episodes(tmp_path: Path) -> None:
    """A recording across a reset: each episode on its own, never one log of both."""
    from gsdrive_interfaces.msg import StepInfo
    from gsdrive_msgs_py.ros import codecs

    rig = nuscenes_rig(32, 16)
    path = tmp_path / 'two.mcap'
    imgs = {c: np.zeros((16, 32, 3), dtype=np.uint8) for c in rig.names}
    speeds, ticks = (4.0, 8.0), (6, 9)
    log_ns = 0
    with RosEpisodeWriter(path, EpisodeInfo(source='test')) as w:
        for e, (v, n) in enumerate(zip(speeds, ticks, strict=True)):
            w.write_static(rig, Route(T0, np.array([[-10.0, 0.0], [200.0, 0.0]])), log_ns)
            for k in range(n):
                stamp, log_ns = T0 + k * DT, log_ns + DT  # sim time restarts, log time not
                w.write_observation(
                    stamp,
                    rig,
                    imgs,
                    EgoState(stamp, 100.0 * e + v * 0.5 * k, 0.0, 0.0, v, 0.0),
                    None,
                )
                if k > 0:
                    info = StepInfo(
                        step_index=k, stamp=codecs.ns_to_stamp(stamp), reward_survival=1.0 + e
                    )
                    w.write_msg('/gsdrive/sim/step_info', info, log_ns)
    with pytest.raises(ValueError, match='holds 2 episodes'):
        episode_log_from_mcap(path)
    for e, (v, n) in enumerate(zip(speeds, ticks, strict=True)):
        ep = episode_log_from_mcap(path, episode=e)
        assert ep.num_samples == n
        assert ep.x_m[0] == pytest.approx(100.0 * e)
        assert ep.speed_mps == pytest.approx(np.full(n, v))
        assert episode_metrics(ep).episode_reward == pytest.approx((n - 1) * (1.0 + e))
    with pytest.raises(ValueError, match='no episode 2'):
        episode_log_from_mcap(path, episode=2)


def test_mcap_that_starts_with_the_last_episodes_latched_topics(tmp_path: Path) -> None:
    """A recorder started between episodes gets the previous episode's latched rig and route
    before the reset republishes them: one episode, not two."""
    rig = nuscenes_rig(32, 16)
    path = tmp_path / 'late.mcap'
    imgs = {c: np.zeros((16, 32, 3), dtype=np.uint8) for c in rig.names}
    route = Route(T0, np.array([[-10.0, 0.0], [200.0, 0.0]]))
    with RosEpisodeWriter(path, EpisodeInfo(source='test')) as w:
        w.write_static(rig, route, 0)  # the last episode's, latched
        w.write_static(rig, route, DT)  # the reset's
        for k in range(5):
            stamp = T0 + k * DT
            w.write_observation(
                stamp, rig, imgs, EgoState(stamp, 2.0 * k, 0.0, 0.0, 4.0, 0.0), None
            )
    ep = episode_log_from_mcap(path)
    assert ep.num_samples == 5 and ep.x_m[-1] == pytest.approx(8.0)


def test_mcap_of_a_recorded_scenario(tmp_path: Path) -> None:
    from gsdrive_sim.core.sim import SimConfig
    from gsdrive_sim.ros.record_scenario import record_scenario

    path = tmp_path / 'sim.mcap'
    res = record_scenario(
        0, path, 64, 32, sim_config=SimConfig(scene_n_gaussians=5_000), max_steps=12
    )
    ep = episode_log_from_mcap(path)
    assert ep.num_samples == res.steps + 1 and ep.route_xy is not None
    m = episode_metrics(ep)
    for name in (
        'mean_speed_mps',
        'max_abs_accel_mps2',
        'max_abs_jerk_mps3',
        'msa_motion_rad',
        'max_yaw_rate_rps',
        'max_abs_lat_accel_mps2',
    ):
        value = getattr(m, name)
        assert value is not None and math.isfinite(value), name
    assert m.mean_speed_mps > 0.0 and m.lane_changes is not None
    assert m.max_steer_rad is None  # odometry has no steering angle
    # The recorder writes each step's StepInfo: rewards and events are there too.
    assert ep.collided is not None and m.collided is False and m.off_road is False
    assert m.episode_reward is not None and m.episode_reward > 0.0
    # 12 of the episode's steps: the route is not complete yet, so no success.
    assert m.route_complete is False and m.success is False
