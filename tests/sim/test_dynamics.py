"""Ego dynamics: hand-computed cases of the waypoint controller and its limits."""

from __future__ import annotations

import math

import pytest
import torch

from gsdrive_sim.core.dynamics import (
    DynamicsConfig,
    EgoKinematics,
    VehicleParams,
    bicycle_step,
    ego_to_world,
    plan_to_waypoint,
    world_to_ego,
)

P = VehicleParams()
C = DynamicsConfig()
POSITION = DynamicsConfig(controller='position')  # the first release's dead-beat controller


def _ego(v: float, steer: float = 0.0, yaw: float = 0.0) -> EgoKinematics:
    def t(x: float) -> torch.Tensor:
        return torch.tensor([x], dtype=torch.float64)

    return EgoKinematics(t(0.0), t(0.0), t(yaw), t(v), t(steer))


def _wp(x: float, y: float) -> torch.Tensor:
    return torch.tensor([[x, y]], dtype=torch.float64)


def test_cruise_reaches_the_waypoint_exactly() -> None:
    out = bicycle_step(_ego(10.0), _wp(5.0, 0.0), P, C)
    assert float(out.state.x_m) == pytest.approx(5.0, abs=1e-12)
    assert float(out.state.y_m) == pytest.approx(0.0, abs=1e-12)
    assert float(out.state.speed_mps) == pytest.approx(10.0)
    assert float(out.accel_mps2[0, 0]) == pytest.approx(0.0, abs=1e-12)


def test_acceleration_limit_from_standstill() -> None:
    # v* = 2.5 / 0.5 = 5 m/s, a* = 5 / 0.5 = 10 m/s^2 -> clipped to 3: v = 1.5, x = 0.375.
    out = bicycle_step(_ego(0.0), _wp(2.5, 0.0), P, C)
    assert float(out.commanded_accel_mps2) == pytest.approx(P.max_accel_mps2)
    assert float(out.state.speed_mps) == pytest.approx(1.5)
    assert float(out.state.x_m) == pytest.approx(0.375)


def test_speed_controller_reaches_the_waypoint_speed_in_one_step() -> None:
    # 10 m/s, waypoint 5.5 m ahead: v* = 11 m/s, a* = 2 m/s^2, x = (10 + 11) / 2 * 0.5.
    out = bicycle_step(_ego(10.0), _wp(5.5, 0.0), P, C)
    assert float(out.commanded_accel_mps2) == pytest.approx(2.0)
    assert float(out.state.speed_mps) == pytest.approx(11.0)
    assert float(out.state.x_m) == pytest.approx(5.25)
    # The first release's controller covers the arc exactly: 5.3 m, a* = 2 x 0.3 / 0.25.
    dead_beat = bicycle_step(_ego(10.0), _wp(5.3, 0.0), P, POSITION)
    assert float(dead_beat.commanded_accel_mps2) == pytest.approx(2.4)
    assert float(dead_beat.state.x_m) == pytest.approx(5.3, abs=1e-9)


def test_holding_speed_with_a_rounded_waypoint_does_not_oscillate() -> None:
    # A waypoint 0.05 m off the cruise one, held for ten steps: the speed controller
    # settles at once (v = 10.1 m/s), the dead-beat one swings around it with no damping.
    for cfg, settles in ((C, True), (POSITION, False)):
        ego = _ego(10.0)
        speeds = []
        for _ in range(10):
            out = bicycle_step(ego, _wp(5.05, 0.0), P, cfg)
            ego = EgoKinematics(
                ego.x_m * 0, ego.y_m * 0, ego.yaw_rad, out.state.speed_mps, out.state.steer_rad
            )
            speeds.append(float(out.state.speed_mps))
        swing = max(speeds[-4:]) - min(speeds[-4:])
        if settles:
            assert speeds[-1] == pytest.approx(10.1) and swing < 1e-9
        else:
            assert swing == pytest.approx(0.2, abs=1e-9)  # 10.0 <-> 10.2 forever


def test_braking_limit_and_no_reversing() -> None:
    out = bicycle_step(_ego(10.0), _wp(0.0, 0.0), P, C)  # a* = -20 -> -8
    assert float(out.state.speed_mps) == pytest.approx(6.0)
    assert float(out.state.x_m) == pytest.approx(4.0)
    stop = bicycle_step(_ego(2.0), _wp(0.0, 0.0), P, C)  # a* = -4: stops at the step's end
    assert float(stop.state.speed_mps) == pytest.approx(0.0, abs=1e-12)
    assert float(stop.state.x_m) == pytest.approx(0.5)
    hard = bicycle_step(_ego(2.0), _wp(0.0, 0.0), P, POSITION)  # -8: stops after 0.25 s, stays
    assert float(hard.state.speed_mps) == 0.0
    assert float(hard.state.x_m) == pytest.approx(0.25)


def test_reverse_waypoint_backs_up() -> None:
    # v* = -0.6 m/s, a* = -1.2: x = -0.6 / 2 * 0.5; the dead-beat one covers -0.3 exactly.
    out = bicycle_step(_ego(0.0), _wp(-0.3, 0.0), P, C)
    assert float(out.state.speed_mps) == pytest.approx(-0.6)
    assert float(out.state.x_m) == pytest.approx(-0.15, abs=1e-9)
    back = bicycle_step(_ego(0.0), _wp(-0.3, 0.0), P, POSITION)
    assert float(back.state.x_m) == pytest.approx(-0.3, abs=1e-9)  # a* = -2.4 within limits


def test_substep_poses_end_at_the_state() -> None:
    out = bicycle_step(_ego(10.0, 0.1), _wp(5.0, 0.8), P, C)
    assert out.substep_xy_m.shape == (1, C.substeps, 2)
    assert float(out.substep_xy_m[0, -1, 0]) == float(out.state.x_m[0])
    assert float(out.substep_yaw_rad[0, -1]) == float(out.state.yaw_rad[0])
    step = (out.substep_xy_m[0, 1:] - out.substep_xy_m[0, :-1]).norm(dim=-1)
    assert float(step.min()) > 0.4 and float(step.max()) < 0.6  # ~10 m/s x 0.05 s


def test_steady_turn_follows_the_circle() -> None:
    # Already steering for curvature k: the car drives the circle through the waypoint.
    k = 0.05
    steer = math.atan(P.wheelbase_m * k)
    arc = 5.0  # at 10 m/s over 0.5 s
    wx, wy = math.sin(k * arc) / k, (1 - math.cos(k * arc)) / k
    kappa, s = plan_to_waypoint(_wp(wx, wy))
    assert float(kappa) == pytest.approx(k)
    assert float(s) == pytest.approx(arc)
    out = bicycle_step(_ego(10.0, steer), _wp(wx, wy), P, C)
    assert float(out.state.x_m) == pytest.approx(wx, abs=1e-9)
    assert float(out.state.y_m) == pytest.approx(wy, abs=1e-9)
    assert float(out.state.yaw_rad) == pytest.approx(k * arc, abs=1e-9)
    assert float(out.yaw_rate_rps) == pytest.approx(10.0 * k, abs=1e-9)
    assert float(out.accel_mps2[0, 1]) == pytest.approx(100.0 * k, abs=1e-9)  # v^2 k


def test_steering_rate_and_angle_limits() -> None:
    out = bicycle_step(_ego(5.0), _wp(1.0, 3.0), P, C)  # asks for a very sharp left
    # It steers left as fast as the rate limit allows for the whole step.
    assert float(out.state.steer_rad) == pytest.approx(P.max_steer_rate_rps * C.dt_s)
    full = bicycle_step(_ego(5.0, P.max_steer_rad), _wp(1.0, 3.0), P, C)
    assert float(full.state.steer_rad) == pytest.approx(P.max_steer_rad)


def test_speed_limit() -> None:
    out = bicycle_step(_ego(P.max_speed_mps), _wp(20.0, 0.0), P, C)
    assert float(out.state.speed_mps) == pytest.approx(P.max_speed_mps)


def test_batched_and_frames_round_trip() -> None:
    g = torch.Generator().manual_seed(0)
    xy = torch.rand(4, 7, 2, generator=g, dtype=torch.float64) * 20 - 10
    e_xy = torch.rand(4, 2, generator=g, dtype=torch.float64)
    e_yaw = torch.rand(4, generator=g, dtype=torch.float64) * 6
    back = ego_to_world(world_to_ego(xy, e_xy, e_yaw), e_xy, e_yaw)
    torch.testing.assert_close(back, xy)
    ego = EgoKinematics(*(torch.full((3,), v, dtype=torch.float64) for v in (0, 0, 0, 8, 0)))
    wps = torch.tensor([[4.0, 0.0], [4.0, 0.5], [3.0, -0.5]], dtype=torch.float64)
    out = bicycle_step(ego, wps, P, C)
    for i in range(3):
        one = bicycle_step(EgoKinematics(*(t[i : i + 1] for t in ego)), wps[i : i + 1], P, C)
        torch.testing.assert_close(one.state.x_m, out.state.x_m[i : i + 1])
        torch.testing.assert_close(one.state.y_m, out.state.y_m[i : i + 1])


def test_params_validate() -> None:
    with pytest.raises(ValueError, match='max_steer_rad'):
        VehicleParams(max_steer_rad=-1.0)
    with pytest.raises(ValueError, match='substeps'):
        DynamicsConfig(substeps=0)
    with pytest.raises(ValueError, match='controller'):
        DynamicsConfig(controller='pid')
