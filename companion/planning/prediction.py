"""Tracking and prediction of nodes and jammers (paper §3.1).

The paper predicts with an unconstrained linear MPC over a linear motion model;
with a quadratic cost and no constraints its prediction is the model's
propagation of the current state estimate. We make the estimate explicit with a
constant-velocity Kalman filter fed by noisy position reports, and predict
positions *with their covariance* over the planning horizon. Pure functions on
frozen values: no clock, the caller passes times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Track:
    """Constant-velocity estimate at ``stamp_s``.

    position_m, velocity_m_s: (3,) ENU. covariance: (6, 6) over [p, v] (m², m²/s²).
    """

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    covariance: np.ndarray
    stamp_s: float
    updates: int = 0

    @classmethod
    def start(
        cls,
        position_m: np.ndarray | tuple[float, ...],
        stamp_s: float,
        position_sigma_m: float = 2.0,
        velocity_sigma_m_s: float = 3.0,
    ) -> Track:
        """A track at a first position with zero velocity and broad velocity prior."""
        cov = np.diag([position_sigma_m**2] * 3 + [velocity_sigma_m_s**2] * 3)
        return cls(np.asarray(position_m, dtype=float), np.zeros(3), cov, float(stamp_s), 1)


@dataclass(frozen=True)
class TrackerConfig:
    """Process noise: white acceleration of spectral density ``accel_psd`` (m²/s³)."""

    accel_psd: float = 0.01
    ground: bool = True  # ground entities stay at z = 0


def _f_q(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    f = np.eye(6)
    f[:3, 3:] = dt * np.eye(3)
    i3 = np.eye(3)
    qm = np.block([[dt**3 / 3.0 * i3, dt**2 / 2.0 * i3], [dt**2 / 2.0 * i3, dt * i3]]) * q
    return f, qm


def propagate(track: Track, stamp_s: float, config: TrackerConfig = TrackerConfig()) -> Track:
    """The track predicted forward to ``stamp_s`` (no measurement)."""
    dt = max(float(stamp_s) - track.stamp_s, 0.0)
    f, qm = _f_q(dt, config.accel_psd)
    x = np.concatenate([track.position_m, track.velocity_m_s])
    x = f @ x
    cov = f @ track.covariance @ f.T + qm
    return Track(x[:3], x[3:], cov, max(float(stamp_s), track.stamp_s), track.updates)


def update(
    track: Track,
    position_m: np.ndarray,
    position_sigma_m: float,
    stamp_s: float,
    config: TrackerConfig = TrackerConfig(),
) -> Track:
    """Fuse one position report (3,) m ENU with standard deviation σ (m)."""
    pred = propagate(track, stamp_s, config)
    x = np.concatenate([pred.position_m, pred.velocity_m_s])
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    r = np.eye(3) * max(position_sigma_m, 1e-3) ** 2
    s = h @ pred.covariance @ h.T + r
    gain = np.linalg.solve(s, h @ pred.covariance).T
    x = x + gain @ (np.asarray(position_m, dtype=float) - h @ x)
    cov = (np.eye(6) - gain @ h) @ pred.covariance
    cov = 0.5 * (cov + cov.T)
    if config.ground:
        x[2] = 0.0
        x[5] = 0.0
    return Track(x[:3], x[3:], cov, pred.stamp_s, track.updates + 1)


def innovation_distance(
    track: Track,
    position_m: np.ndarray,
    position_sigma_m: float,
    stamp_s: float,
    config: TrackerConfig = TrackerConfig(),
) -> float:
    """Mahalanobis distance of a report from the track's prediction (horizontal)."""
    pred = propagate(track, stamp_s, config)
    s = pred.covariance[:2, :2] + np.eye(2) * max(position_sigma_m, 1e-3) ** 2
    e = np.asarray(position_m, dtype=float)[:2] - pred.position_m[:2]
    return float(np.sqrt(e @ np.linalg.solve(s, e)))


class TrackPrediction:
    """A track's linear prediction as a :class:`~companion.motion.MotionModel`."""

    def __init__(self, track: Track, config: TrackerConfig = TrackerConfig()) -> None:
        self.track = track
        self.config = config

    def position_m(self, t_s: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, dtype=float)) - self.track.stamp_s
        return self.track.position_m + np.clip(t, 0.0, None)[:, None] * self.track.velocity_m_s

    def covariance_m2(self, t_s: np.ndarray) -> np.ndarray:
        """Position covariance at times t: (T,) → (T, 3, 3) m²."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        return np.array([propagate(self.track, ti, self.config).covariance[:3, :3] for ti in t])
