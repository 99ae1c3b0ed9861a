"""Every MotionModel implementation against the protocol, and known answers."""

from __future__ import annotations

import numpy as np
import pytest

from companion.model import motion
from companion.planning.prediction import (
    HYPOTHESES,
    Hypothesis,
    Track,
    TrackerConfig,
    TrackerKind,
    TrackPrediction,
    propagate,
    track_of_reports,
    update,
)

IMM = TrackerConfig(kind=TrackerKind.IMM)


def implementations() -> dict[str, motion.MotionModel]:
    track = Track(np.array([10.0, 20.0, 0.0]), np.array([1.0, -0.5, 0.0]), np.eye(6), stamp_s=0.0)
    return {
        "static": motion.Static((1.0, 2.0, 0.0)),
        "constant_velocity": motion.ConstantVelocity((0.0, 0.0, 0.0), (2.0, -1.0, 0.0)),
        "waypoints": motion.Waypoints((0.0, 0.0, 0.0), ((30.0, 0.0, 0.0), (30.0, 40.0, 0.0)), 3.0, True),
        "waypoints_once": motion.Waypoints((0.0, 0.0, 0.0), ((30.0, 0.0, 0.0),), 3.0, False),
        "random_walk": motion.RandomWalk((5.0, 5.0, 0.0), 2.0, 0.3, np.random.default_rng(1)),
        "track_prediction": TrackPrediction(track),
        "imm_prediction": TrackPrediction(
            _tracked(motion.ConstantVelocity((0.0, 0.0, 0.0), (1.0, 0.5, 0.0)), IMM), IMM
        ),
    }


def _tracked(truth: motion.MotionModel, config: TrackerConfig, seconds: float = 30.0, seed: int = 0) -> Track:
    """A track fed 2 Hz reports of ``truth`` with 2 m noise."""
    rng = np.random.default_rng(seed)
    track = None
    for k in range(int(2 * seconds)):
        t = 0.5 * k
        z = truth.position_m(np.array([t]))[0] + np.r_[rng.normal(0, 2.0, 2), 0.0]
        track = Track.start(z, t) if track is None else update(track, z, 2.0, t, config)
    assert track is not None
    return track


def _prediction_rms_m(
    truth: motion.MotionModel, config: TrackerConfig, ahead_s: float, seconds: float = 120.0
) -> float:
    """RMS horizontal error of the prediction ``ahead_s`` ahead, over a run of 2 Hz reports (after 20 s)."""
    rng = np.random.default_rng(1)
    track, errs = None, []
    for k in range(int(2 * seconds)):
        t = 0.5 * k
        z = truth.position_m(np.array([t]))[0] + np.r_[rng.normal(0, 2.0, 2), 0.0]
        track = Track.start(z, t) if track is None else update(track, z, 2.0, t, config)
        if t > 20.0:
            e = (
                TrackPrediction(track, config).position_m(np.array([t + ahead_s]))[0]
                - truth.position_m(np.array([t + ahead_s]))[0]
            )
            errs.append(float(np.hypot(e[0], e[1])))
    return float(np.sqrt(np.mean(np.square(errs))))


def test_imm_picks_the_hypothesis_that_fits() -> None:
    still = _tracked(motion.Static((5.0, 5.0, 0.0)), IMM)
    moving = _tracked(motion.ConstantVelocity((0.0, 0.0, 0.0), (2.0, -1.0, 0.0)), IMM)
    assert still.modes is not None and moving.modes is not None
    p_still = dict(zip(HYPOTHESES, still.modes.probabilities, strict=True))
    p_moving = dict(zip(HYPOTHESES, moving.modes.probabilities, strict=True))
    assert p_still[Hypothesis.STATIONARY] > 0.5
    assert p_moving[Hypothesis.STATIONARY] < 0.05
    np.testing.assert_allclose(moving.velocity_m_s[:2], [2.0, -1.0], atol=0.35)
    assert abs(sum(still.modes.probabilities) - 1.0) < 1e-12
    # the mixture's covariance is at least each hypothesis's weighted spread: positive definite
    assert np.all(np.linalg.eigvalsh(TrackPrediction(moving, IMM).covariance_m2(np.array([40.0, 60.0]))) > 0)


def test_imm_predicts_turning_and_stopped_nodes_better_than_constant_velocity() -> None:
    cv = TrackerConfig()
    loop = motion.Waypoints((450.0, 300.0, 0.0), ((400.0, 350.0, 0.0), (350.0, 250.0, 0.0)), 3.0, True)
    walk = motion.RandomWalk((0.0, 0.0, 0.0), 2.0, 0.3, np.random.default_rng(3))
    still = motion.Static((5.0, 5.0, 0.0))
    for truth in (loop, still):
        assert _prediction_rms_m(truth, IMM, 1.0) < 0.8 * _prediction_rms_m(truth, cv, 1.0)
    assert _prediction_rms_m(walk, IMM, 5.0) < _prediction_rms_m(walk, cv, 5.0)
    straight = motion.ConstantVelocity((0.0, 0.0, 0.0), (2.0, -1.0, 0.0))
    assert _prediction_rms_m(straight, IMM, 10.0) < 1.5 * _prediction_rms_m(straight, cv, 10.0)  # what it costs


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
    reports, stamps = [], []
    for k in range(60):  # 30 s of 2 Hz reports with 2 m noise
        t = 0.5 * k
        z = truth.position_m(np.array([t]))[0] + np.r_[rng.normal(0, 2.0, 2), 0.0]
        track = Track.start(z, t) if track is None else update(track, z, 2.0, t)
        reports.append(z)
        stamps.append(t)
    assert track is not None
    # the same reports folded by track_of_reports give the same track
    folded = track_of_reports(np.array(reports), np.array(stamps), 2.0)
    np.testing.assert_array_equal(folded.position_m, track.position_m)
    np.testing.assert_array_equal(folded.covariance, track.covariance)
    assert folded.updates == track.updates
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


def _track_of(truth: motion.MotionModel, seed: int, seconds: float = 13.0) -> Track:
    """A constant-velocity track of ``truth`` from 2 Hz reports with 2 m noise over ``seconds``."""
    rng = np.random.default_rng(seed)
    t_s = 0.5 * np.arange(int(seconds * 2.0) + 1)
    noise = rng.normal(0.0, 2.0, (t_s.size, 2))
    return track_of_reports(truth.position_m(t_s) + np.c_[noise, np.zeros(t_s.size)], t_s, 2.0)


def test_a_velocity_within_three_sigma_of_zero_is_held_still_and_a_clear_one_is_not() -> None:
    cov = np.diag([4.0] * 3 + [0.09] * 3)  # σ_v 0.3 m/s
    noise = Track(np.array([5.0, 5.0, 0.0]), np.array([0.5, -0.4, 0.0]), cov, 0.0, 26)  # 2.1 σ
    moving = Track(np.array([5.0, 5.0, 0.0]), np.array([1.0, -0.5, 0.0]), cov, 0.0, 26)  # 3.7 σ
    ahead = np.array([0.0, 200.0])
    cv = TrackerConfig(velocity_decay_s=0.0)
    np.testing.assert_allclose(TrackPrediction(noise, cv).position_m(ahead), [[5.0, 5.0, 0.0]] * 2)
    np.testing.assert_allclose(TrackPrediction(moving, cv).position_m(ahead)[1], [205.0, -95.0, 0.0])
    never = TrackerConfig(still_sigmas=0.0, velocity_decay_s=0.0)
    np.testing.assert_allclose(TrackPrediction(noise, never).position_m(ahead)[1], [105.0, -75.0, 0.0])
    # the covariance is the track's either way: a still prediction is no more certain for being held
    np.testing.assert_allclose(
        TrackPrediction(noise, cv).covariance_m2(ahead), TrackPrediction(noise, never).covariance_m2(ahead)
    )


def test_still_entities_are_predicted_where_they_are_and_moving_ones_keep_their_velocity() -> None:
    still = motion.Static((300.0, -200.0, 0.0))
    slow = motion.ConstantVelocity((300.0, -200.0, 0.0), (1.1, -0.2, 0.0))
    t_ahead = 13.0 + 200.0
    held, errors_m, drift_m = 0, [], []
    for seed in range(50):
        track = _track_of(still, seed)
        p = TrackPrediction(track).position_m(np.array([t_ahead]))[0]
        q = TrackPrediction(track, TrackerConfig(still_sigmas=0.0)).position_m(np.array([t_ahead]))[0]
        held += bool(np.allclose(p[:2], track.position_m[:2]))
        errors_m.append(np.linalg.norm(p - still.position_m(np.array([t_ahead]))[0]))
        drift_m.append(np.linalg.norm(q - still.position_m(np.array([t_ahead]))[0]))
        moving = _track_of(slow, seed)
        v = TrackPrediction(moving).velocity_m_s()
        np.testing.assert_array_equal(v, moving.velocity_m_s)  # 1.1 m/s is far beyond 3 σ after 13 s
    assert held >= 45  # k = 3: a still entity looks moving in about 1 % of tracks
    assert np.median(errors_m) < 2.0 < np.median(drift_m)  # its noise velocity, extrapolated, is metres off


def test_a_decaying_velocity_bounds_the_reach_and_predicts_loops_better_than_constant_velocity() -> None:
    cov = np.diag([4.0] * 3 + [0.01] * 3)
    track = Track(np.array([10.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0]), cov, 0.0, 60)
    cv, decay = TrackerConfig(velocity_decay_s=0.0), TrackerConfig(velocity_decay_s=100.0)
    ahead = np.array([0.0, 1.0, 100.0, 1e6])
    # known answers: x + v τ (1 − e^(−t/τ)); about v t at first, v τ = 200 m at most
    np.testing.assert_allclose(
        TrackPrediction(track, decay).position_m(ahead)[:, 0],
        [10.0, 10.0 + 200.0 * (1.0 - np.exp(-0.01)), 10.0 + 200.0 * (1.0 - np.exp(-1.0)), 210.0],
        rtol=1e-12,
    )
    np.testing.assert_allclose(TrackPrediction(track, cv).position_m(ahead)[:3, 0], [10.0, 12.0, 210.0])
    # the covariance is the constant-velocity filter's: a bounded mean is no more certain
    np.testing.assert_allclose(
        TrackPrediction(track, decay).covariance_m2(ahead), TrackPrediction(track, cv).covariance_m2(ahead)
    )
    # a node looping on waypoints, a minute and more ahead: the decaying velocity stays near the loop
    loop = motion.Waypoints((450.0, 300.0, 0.0), ((400.0, 350.0, 0.0), (350.0, 250.0, 0.0)), 3.0, True)
    t_ahead = 13.0 + np.array([60.0, 100.0, 200.0])
    errors = {0.0: [], 100.0: []}
    for seed in range(20):
        tr = _track_of(loop, seed)
        for tau, e in errors.items():
            p = TrackPrediction(tr, TrackerConfig(velocity_decay_s=tau)).position_m(t_ahead)
            e.append(np.linalg.norm(p - loop.position_m(t_ahead), axis=1))
    assert np.all(np.mean(errors[100.0], axis=0) < np.array([0.9, 0.7, 0.5]) * np.mean(errors[0.0], axis=0))
    with pytest.raises(ValueError):
        TrackerConfig(velocity_decay_s=-1.0)
