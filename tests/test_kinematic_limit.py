"""The obstacle-aware kinematic limit (the search is measured against it in test_planners)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import MISSIONS

from companion.model.kinematics import rest_to_rest_time_s
from companion.model.mission import Mission
from companion.planning.kinematic import KinematicLimit, kinematic_limit


def assert_clear_of_obstacles(mission: Mission, limit: KinematicLimit) -> None:
    """Independent of the solver: the sampled clearance of the returned path to every inflated obstacle."""
    p = limit.position_at(np.linspace(0.0, limit.time_s, 400))
    for ob in mission.obstacles:
        d = np.linalg.norm(p[:, :2] - np.asarray(ob.center_m), axis=1)
        assert d.min() >= ob.radius_m + mission.planner.safe_distance_m - 0.5


def test_without_obstacles_the_limit_is_the_straight_line_time() -> None:
    mission = dataclasses.replace(Mission.from_file(MISSIONS / "reference.toml"), obstacles=())
    limit = kinematic_limit(mission)
    u = mission.uav
    straight = rest_to_rest_time_s(float(np.linalg.norm(np.subtract(u.end_m, u.start_m))), 25.0, 5.0)
    assert limit.time_s == pytest.approx(straight, rel=0.01)


def test_the_limit_goes_around_the_obstacles_within_the_limits() -> None:
    mission = Mission.from_file(MISSIONS / "reference.toml")
    limit = kinematic_limit(mission)
    assert limit.straight_line_s < limit.time_s < 1.05 * limit.straight_line_s
    assert_clear_of_obstacles(mission, limit)
    step = np.linalg.norm(np.diff(limit.path_m, axis=0), axis=1) / (limit.time_s / (len(limit.path_m) - 1))
    assert step.max() <= mission.uav.max_speed_m_s * 1.001


def test_the_limit_from_a_hold_point_mid_mission_is_a_flyable_bound() -> None:
    """A restarted or recovering companion seeds its first plan with the limit from where the vehicle holds:
    from there some homotopies are hard for IPOPT (its Hessian regularisation ran away on them before it was
    bounded); the limit must still be a path within the limits, clear of obstacles, to end_m."""
    mission = Mission.from_file(MISSIONS / "reference.toml")
    hold = np.array([600.0, 100.0, 60.0])
    limit = kinematic_limit(mission, hold)
    u = mission.uav
    straight = rest_to_rest_time_s(float(np.linalg.norm(np.subtract(u.end_m, hold))), 25.0, 5.0)
    assert straight <= limit.time_s < 1.1 * straight
    assert np.allclose(limit.path_m[0], hold, atol=1e-6) and np.allclose(limit.path_m[-1], u.end_m, atol=1e-6)
    assert_clear_of_obstacles(mission, limit)
