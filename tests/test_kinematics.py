"""The triple integrator against closed-form constant-jerk motion."""

from __future__ import annotations

import numpy as np
import pytest

from companion.model.kinematics import (
    KinematicState,
    rest_to_rest_time_s,
    rollout,
    step,
    transition,
    trapezoid_distance_m,
)


def closed_form(p0, v0, a0, j, t):
    return p0 + v0 * t + a0 * t**2 / 2 + j * t**3 / 6, v0 + a0 * t + j * t**2 / 2, a0 + j * t


def test_rollout_matches_closed_form_constant_jerk() -> None:
    p0, v0, a0, j = (
        np.array([1.0, -2.0, 50.0]),
        np.array([3.0, 0.5, -1.0]),
        np.array([0.2, -0.1, 0.0]),
        np.array([0.05, -0.02, 0.01]),
    )
    traj = rollout(KinematicState(p0, v0, a0), np.tile(j, (100, 1)), 0.1)
    p, v, a = closed_form(p0, v0, a0, j, 10.0)
    np.testing.assert_allclose(traj.position_m[-1], p, atol=1e-9)
    np.testing.assert_allclose(traj.velocity_m_s[-1], v, atol=1e-9)
    np.testing.assert_allclose(traj.acceleration_m_s2[-1], a, atol=1e-12)
    # and between slots, sampling is exact too
    s = traj.sample(4.37)
    p, v, a = closed_form(p0, v0, a0, j, 4.37)
    np.testing.assert_allclose(s.position_m, p, atol=1e-9)
    np.testing.assert_allclose(s.velocity_m_s, v, atol=1e-9)


def test_rollout_equals_step_after_step_for_varying_jerks() -> None:
    """The running-sum rollout against :func:`step` applied slot after slot, for jerks that change every slot."""
    rng = np.random.default_rng(7)
    jerks = rng.normal(0.0, 5.0, (600, 3))
    state = KinematicState(rng.normal(0.0, 100.0, 3), rng.normal(0.0, 10.0, 3), rng.normal(0.0, 2.0, 3))
    traj = rollout(state, jerks, 0.1)
    assert traj.slots == 600 and traj.position_m.shape == (601, 3)
    for k, jerk in enumerate(jerks, start=1):
        state = step(state, jerk, 0.1)
        np.testing.assert_allclose(traj.position_m[k], state.position_m, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(traj.velocity_m_s[k], state.velocity_m_s, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(traj.acceleration_m_s2[k], state.acceleration_m_s2, rtol=1e-12, atol=1e-12)


def test_sample_many_equals_sample_at_every_time() -> None:
    """Trajectory.sample_many against sample one time at a time: inside slots, on slot boundaries, at the ends and
    clamped beyond them, and on a trajectory with no slots."""
    rng = np.random.default_rng(3)
    start = KinematicState(rng.normal(0.0, 50.0, 3), rng.normal(0.0, 5.0, 3), rng.normal(0.0, 1.0, 3))
    traj = rollout(start, rng.normal(0.0, 3.0, (40, 3)), 0.1)
    times = np.concatenate([[-1.0, 0.0, 4.0, 5.0], rng.uniform(0.0, 4.0, 50), np.arange(41) * 0.1])
    many = traj.sample_many(times)
    for i, t in enumerate(times):
        one = traj.sample(float(t))
        np.testing.assert_allclose(many.position_m[i], one.position_m, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(many.velocity_m_s[i], one.velocity_m_s, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(many.acceleration_m_s2[i], one.acceleration_m_s2, rtol=1e-12, atol=1e-12)
    still = rollout(start, np.zeros((0, 3)), 0.1)
    np.testing.assert_array_equal(still.sample_many(np.array([0.0, 2.0])).position_m, [start.position_m] * 2)


def test_transition_matrix_equals_step() -> None:
    a_mat, b_vec = transition(0.3)
    state = KinematicState(np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3]), np.array([-1.0, 0.0, 1.0]))
    jerk = np.array([0.5, -0.5, 2.0])
    nxt = step(state, jerk, 0.3)
    for axis in range(3):
        x = np.array([state.position_m[axis], state.velocity_m_s[axis], state.acceleration_m_s2[axis]])
        want = a_mat @ x + b_vec * jerk[axis]
        got = [nxt.position_m[axis], nxt.velocity_m_s[axis], nxt.acceleration_m_s2[axis]]
        np.testing.assert_allclose(got, want, atol=1e-12)


def test_rest_to_rest_bound() -> None:
    assert rest_to_rest_time_s(1000.0, 25.0, 5.0) == pytest.approx(45.0)  # 40 s cruise + 5 s
    assert rest_to_rest_time_s(50.0, 25.0, 5.0) == pytest.approx(2 * np.sqrt(10.0))  # never reaches 25 m/s
    assert rest_to_rest_time_s(0.0, 25.0, 5.0) == 0.0


def test_trapezoid_profile() -> None:
    d = 1000.0
    assert trapezoid_distance_m(np.array([5.0]), d, 25.0, 5.0)[0] == pytest.approx(62.5)  # end of ramp
    assert trapezoid_distance_m(np.array([22.5]), d, 25.0, 5.0)[0] == pytest.approx(500.0)  # half way
    assert trapezoid_distance_m(np.array([45.0, 60.0]), d, 25.0, 5.0).tolist() == pytest.approx([d, d])
    s = trapezoid_distance_m(np.linspace(0, 45, 451), d, 25.0, 5.0)
    speed = np.diff(s) / 0.1
    assert speed.max() <= 25.0 + 1e-9 and np.all(np.diff(s) >= 0)
