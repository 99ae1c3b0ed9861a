"""Every MotionModel implementation against the protocol, and known answers."""

from __future__ import annotations

import numpy as np
import pytest

from companion.model import motion
from companion.planning.prediction import Track, TrackerConfig, TrackPrediction, propagate, update


def implementations() -> dict[str, motion.MotionModel]:
    track = Track(np.array([10.0, 20.0, 0.0]), np.array([1.0, -0.5, 0.0]), np.eye(6), stamp_s=0.0)
    return {
        "static": motion.Static((1.0, 2.0, 0.0)),
        "constant_velocity": motion.ConstantVelocity((0.0, 0.0, 0.0), (2.0, -1.0, 0.0)),
        "waypoints": motion.Waypoints((0.0, 0.0, 0.0), ((30.0, 0.0, 0.0), (30.0, 40.0, 0.0)), 3.0, True),
        "waypoints_once": motion.Waypoints((0.0, 0.0, 0.0), ((30.0, 0.0, 0.0),), 3.0, False),
        "random_walk": motion.RandomWalk((5.0, 5.0, 0.0), 2.0, 0.3, np.random.default_rng(1)),
        "track_prediction": TrackPrediction(track),
    }


@pytest.mark.parametrize("name", list(implementations()))
def test_protocol(name: str) -> None:
    model = implementations()[name]
    assert isinstance(model, motion.MotionModel)
    t = np.linspace(0.0, 60.0, 601)
    p = model.position_m(t)
    assert p.shape == (601, 3) and np.all(np.isfinite(p))
    # continuous: no jump larger than a ground vehicle could make in 0.1 s
    assert np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) < 1.0
    # queries are pure: asking again, or in another order, gives the same answer
    np.testing.assert_allclose(model.position_m(t[::-1])[::-1], p)
    np.testing.assert_allclose(model.position_m(np.array([30.0]))[0], p[300])


def test_known_answers() -> None:
    cv = motion.ConstantVelocity((0.0, 0.0, 0.0), (2.0, -1.0, 0.0))
    np.testing.assert_allclose(cv.position_m(np.array([10.0]))[0], [20.0, -10.0, 0.0])
    wp = motion.Waypoints((0.0, 0.0, 0.0), ((30.0, 0.0, 0.0), (30.0, 40.0, 0.0)), 3.0, True)
    # legs 30, 40, 50 m (closing the loop) at 3 m/s: 40 s round
    np.testing.assert_allclose(
        wp.position_m(np.array([10.0, 20.0, 40.0, 45.0])),
        [[30.0, 0.0, 0.0], [30.0, 30.0, 0.0], [0.0, 0.0, 0.0], [15.0, 0.0, 0.0]],
        atol=1e-9,
    )
    once = motion.Waypoints((0.0, 0.0, 0.0), ((30.0, 0.0, 0.0),), 3.0, False)
    np.testing.assert_allclose(once.position_m(np.array([100.0]))[0], [30.0, 0.0, 0.0])


def test_random_walk_is_seeded() -> None:
    a = motion.RandomWalk((0.0, 0.0, 0.0), 2.0, 0.3, np.random.default_rng(5)).position_m(np.arange(100.0))
    b = motion.RandomWalk((0.0, 0.0, 0.0), 2.0, 0.3, np.random.default_rng(5)).position_m(np.arange(100.0))
    c = motion.RandomWalk((0.0, 0.0, 0.0), 2.0, 0.3, np.random.default_rng(6)).position_m(np.arange(100.0))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    speed = np.linalg.norm(np.diff(a, axis=0), axis=1)
    assert speed.max() <= 2.0 + 1e-9


def test_kalman_tracker_recovers_constant_velocity() -> None:
    rng = np.random.default_rng(0)
    truth = motion.ConstantVelocity((450.0, 350.0, 0.0), (2.0, -1.0, 0.0))
    track = None
    for k in range(60):  # 30 s of 2 Hz reports with 2 m noise
        t = 0.5 * k
        z = truth.position_m(np.array([t]))[0] + np.r_[rng.normal(0, 2.0, 2), 0.0]
        track = Track.start(z, t) if track is None else update(track, z, 2.0, t)
    assert track is not None
    np.testing.assert_allclose(track.velocity_m_s[:2], [2.0, -1.0], atol=0.35)  # ≈ 3σ at q = 0.01
    pred = TrackPrediction(track)
    future = pred.position_m(np.array([track.stamp_s + 20.0]))[0]
    err = np.linalg.norm(future - truth.position_m(np.array([track.stamp_s + 20.0]))[0])
    assert err < 8.0
    cov = pred.covariance_m2(np.array([track.stamp_s, track.stamp_s + 20.0]))
    assert np.trace(cov[1]) > np.trace(cov[0])  # uncertainty grows along the horizon


def test_propagate_without_time_is_identity() -> None:
    track = Track.start((1.0, 2.0, 0.0), 5.0)
    same = propagate(track, 5.0, TrackerConfig())
    np.testing.assert_allclose(same.position_m, track.position_m)
    np.testing.assert_allclose(same.covariance, track.covariance)
