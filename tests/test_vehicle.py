"""The simulator's physics and controller (pure, no MAVLink)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.model.kinematics import rest_to_rest_time_s, trapezoid_distance_m
from sim.px4.vehicle import (
    GRAVITY_M_S2,
    ControllerState,
    Limits,
    Setpoint,
    ThrustCommand,
    VehicleParams,
    VehicleState,
    control,
    idle,
    limit_thrust,
    step,
)

DT = 1.0 / 250.0
PARAMS = VehicleParams()


def hovering(z: float = 50.0) -> VehicleState:
    return VehicleState(np.array([0.0, 0.0, z]), np.zeros(3), np.array([0.0, 0.0, GRAVITY_M_S2]), on_ground=False)


def fly(setpoint_at, limits: Limits, seconds: float, state: VehicleState | None = None):
    s, c = state or hovering(), ControllerState()
    pos, vel = [], []
    for k in range(int(seconds / DT)):
        cmd, c = control(s, setpoint_at(k * DT), limits, c, PARAMS, DT)
        s = step(s, cmd, PARAMS, DT)
        pos.append(s.position_m)
        vel.append(s.velocity_m_s)
    return np.array(pos), np.array(vel)


def test_step_setpoint_respects_speed_and_acceleration_limits() -> None:
    lim = Limits(25.0, 5.0)
    pos, vel = fly(lambda t: Setpoint(position_m=np.array([500.0, 0.0, 50.0])), lim, 40.0)
    speed = np.linalg.norm(vel, axis=1)
    accel = np.linalg.norm(np.diff(vel, axis=0), axis=1) / DT
    assert speed.max() <= 25.0 * 1.001
    assert accel.max() <= 5.0 * 1.001
    assert speed.max() > 24.9  # it does use the limit
    np.testing.assert_allclose(pos[-1], [500.0, 0.0, 50.0], atol=0.05)


def test_straight_leg_at_max_speed_within_5_percent_of_the_bound() -> None:
    bound = rest_to_rest_time_s(500.0, 25.0, 5.0)

    def profile(t: float) -> Setpoint:
        d = trapezoid_distance_m(np.array([t, t + 1e-3, t + 2e-3]), 500.0, 25.0, 5.0)
        v, a = (d[1] - d[0]) / 1e-3, (d[2] - 2 * d[1] + d[0]) / 1e-6
        return Setpoint(np.array([d[0], 0.0, 50.0]), np.array([v, 0.0, 0.0]), np.array([a, 0.0, 0.0]))

    pos, vel = fly(profile, Limits(27.5, 7.0), 35.0)
    arrived = np.flatnonzero(
        (np.linalg.norm(pos - [500.0, 0.0, 50.0], axis=1) < 1.0) & (np.linalg.norm(vel, axis=1) < 0.5)
    )
    assert arrived.size
    t_arrive = (arrived[0] + 1) * DT
    assert t_arrive <= 1.05 * bound


def test_thrust_limits() -> None:
    f = limit_thrust(np.array([100.0, 0.0, 9.81]), PARAMS)
    assert np.degrees(np.arctan2(np.hypot(f[0], f[1]), f[2])) == pytest.approx(45.0)
    f = limit_thrust(np.array([0.0, 0.0, 1e3]), PARAMS)
    assert f[2] == pytest.approx(PARAMS.thrust_to_weight * GRAVITY_M_S2)


def test_ground_contact_and_idle() -> None:
    s = VehicleState.landed((10.0, 20.0, 60.0))
    assert s.position_m[2] == 0.0 and s.on_ground
    for _ in range(100):
        s = step(s, idle(), PARAMS, DT)
    assert s.on_ground and s.position_m[2] == 0.0 and np.all(s.velocity_m_s == 0.0)
    s = step(s, ThrustCommand(np.array([0.0, 0.0, 15.0])), PARAMS, DT)
    for _ in range(100):
        s = step(s, ThrustCommand(np.array([0.0, 0.0, 15.0])), PARAMS, DT)
    assert not s.on_ground and s.position_m[2] > 0.0


def test_battery_drains_with_thrust() -> None:
    hover, climb = hovering(), hovering()
    for _ in range(250):
        hover = step(hover, ThrustCommand(np.array([0.0, 0.0, GRAVITY_M_S2])), PARAMS, DT)
        climb = step(climb, ThrustCommand(np.array([0.0, 0.0, 1.8 * GRAVITY_M_S2])), PARAMS, DT)
    assert 0.0 < hover.energy_used_j < climb.energy_used_j
    assert hover.energy_used_j == pytest.approx(PARAMS.hover_power_w + 5.0, rel=0.05)  # ≈ 1 s of hover power


def test_hover_attitude_is_level_and_tilt_follows_acceleration() -> None:
    roll, pitch, _ = hovering().attitude_ned_rad()
    assert roll == pytest.approx(0.0) and pitch == pytest.approx(0.0)
    north = VehicleState(
        np.zeros(3), np.zeros(3), np.array([0.0, 3.0, GRAVITY_M_S2]), yaw_rad=np.pi / 2, on_ground=False
    )
    _, pitch, yaw = north.attitude_ned_rad()
    assert yaw == pytest.approx(0.0) and pitch < -0.2  # nose down to accelerate north
