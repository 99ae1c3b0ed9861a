"""Tracking and prediction of nodes and jammers (paper §3.1).

The paper predicts with an unconstrained linear MPC over a linear motion model;
with a quadratic cost and no constraints its prediction is the model's
propagation of the current state estimate. We make the estimate explicit with a
Kalman filter fed by noisy position reports, and predict positions *with their
covariance* over the planning horizon. Two trackers (:class:`TrackerKind`):

* ``CONSTANT_VELOCITY``: one constant-velocity filter with white-acceleration
  process noise (the paper's linear model). Its prediction holds a track still
  whose velocity is noise (``still_sigmas``); with ``velocity_decay_s`` it lets
  the velocity decay minutes ahead (the mean of a velocity that decorrelates:
  a random walk's heading, a loop's corners), which bounds how far a track is
  extrapolated; the covariance stays the filter's.
* ``IMM``: an interacting multiple model bank of three hypotheses
  (:class:`Hypothesis`): constant velocity (low process noise), manoeuvring
  (constant velocity with high process noise: turns at waypoints, a random
  walk's heading) and stationary (velocity zero, position random walk). Between
  reports the modes switch at ``switch_rate_hz``; each report mixes, updates
  every hypothesis and reweighs them by their likelihood. A prediction over the
  horizon keeps the current mode probabilities (no switching ahead: a mode change
  is what the next report tells) and gives the mixture's mean and covariance.

Pure functions on frozen values: no clock, the caller passes times.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from companion.model.mission import Mission, Prediction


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
    modes: Modes | None = None  # the IMM's hypotheses; None for the constant-velocity filter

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


TrackerKind = Prediction  # the mission's [planner] prediction


class Hypothesis(enum.Enum):
    """The IMM's motion hypotheses, in the order of :attr:`Modes.probabilities`."""

    CONSTANT_VELOCITY = "constant_velocity"
    MANOEUVRE = "manoeuvre"
    STATIONARY = "stationary"


HYPOTHESES = tuple(Hypothesis)


@dataclass(frozen=True)
class Modes:
    """The IMM's per-hypothesis estimates: means (M, 6) over [p, v] (m, m/s ENU),
    covariances (M, 6, 6), probabilities (M,), in :data:`HYPOTHESES` order."""

    means: np.ndarray
    covariances: np.ndarray
    probabilities: np.ndarray


@dataclass(frozen=True)
class TrackerConfig:
    """Process noise: white acceleration of spectral density ``accel_psd`` (m²/s³).

    For the IMM also the manoeuvring hypothesis's ``manoeuvre_psd`` (m²/s³), the
    stationary one's position random walk ``stationary_psd`` (m²/s), the rate at
    which modes switch between reports ``switch_rate_hz`` and the prior mode
    probabilities of a new track (constant velocity, manoeuvre, stationary).
    """

    accel_psd: float = 0.01
    ground: bool = True  # ground entities stay at z = 0
    kind: TrackerKind = TrackerKind.CONSTANT_VELOCITY
    manoeuvre_psd: float = 0.3
    stationary_psd: float = 0.05
    switch_rate_hz: float = 0.01
    prior: tuple[float, float, float] = (0.4, 0.3, 0.3)
    #: the constant-velocity prediction holds a track still whose horizontal velocity is within this many σ of
    #: zero (its own velocity covariance; 0: never): see :meth:`TrackPrediction.velocity_m_s`
    still_sigmas: float = 3.0
    #: the predicted velocity decays over this time constant (s; 0, the default: never, constant velocity): see
    #: :meth:`TrackPrediction.displacement_s`. 100 s has the lowest mean error 30–200 s ahead over the random
    #: campaign's nodes and jammers (docs/prediction.md: six times constant velocity's on the ones that move
    #: straight, half on looping ones) and completes random-1-0104, but the timed-order campaign flown with it
    #: completed 195 of 200 against 197 without (README): measured, not the default
    velocity_decay_s: float = 0.0

    @classmethod
    def for_mission(cls, mission: Mission) -> TrackerConfig:
        """The tracker the mission's ``[planner] prediction`` names."""
        return cls(kind=mission.planner.prediction)

    def __post_init__(self) -> None:
        values = (
            self.accel_psd,
            self.manoeuvre_psd,
            self.stationary_psd,
            self.switch_rate_hz,
            self.still_sigmas,
            self.velocity_decay_s,
        )
        if min(values) < 0.0 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"tracker noise and switch rate must be finite and ≥ 0, got {values}")
        if len(self.prior) != len(HYPOTHESES) or min(self.prior) <= 0.0 or abs(sum(self.prior) - 1.0) > 1e-9:
            raise ValueError(f"prior must be {len(HYPOTHESES)} positive probabilities summing to 1, got {self.prior}")


def _f_q(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition (6, 6) and white-acceleration process noise (6, 6) of a constant-velocity state over dt s."""
    f = np.eye(6)
    qm = np.zeros((6, 6))
    pp, pv, vv = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
    for i in range(3):
        f[i, i + 3] = dt
        qm[i, i], qm[i, i + 3], qm[i + 3, i], qm[i + 3, i + 3] = pp, pv, pv, vv
    return f, qm


_STATIONARY_VELOCITY_VAR = 1e-4  # m²/s²: keeps the stationary hypothesis's covariance positive definite


def _hypothesis_f_q(hyp: Hypothesis, dt: float, config: TrackerConfig) -> tuple[np.ndarray, np.ndarray]:
    if hyp is Hypothesis.CONSTANT_VELOCITY:
        return _f_q(dt, config.accel_psd)
    if hyp is Hypothesis.MANOEUVRE:
        return _f_q(dt, config.manoeuvre_psd)
    f = np.diag([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    qm = np.diag([config.stationary_psd * dt] * 3 + [_STATIONARY_VELOCITY_VAR] * 3)
    return f, qm


def _mixture(means: np.ndarray, covs: np.ndarray, probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (…, d) and covariance (…, d, d) of a Gaussian mixture over the first axis of means/covs."""
    mean = np.einsum("m,m...->...", probs, means)
    diff = means - mean
    cov = np.einsum("m,m...ij->...ij", probs, covs + diff[..., :, None] * diff[..., None, :])
    return mean, cov


def _combined(modes: Modes, stamp_s: float, updates: int, ground: bool) -> Track:
    mean, cov = _mixture(modes.means, modes.covariances, modes.probabilities)
    cov = 0.5 * (cov + cov.T)
    if ground:
        mean[2] = mean[5] = 0.0
    return Track(mean[:3], mean[3:], cov, stamp_s, updates, modes)


def _modes_of(track: Track, config: TrackerConfig) -> Modes:
    """The track's IMM modes; a track from the constant-velocity filter (or a new one) starts at the prior."""
    if track.modes is not None:
        return track.modes
    x = np.concatenate([track.position_m, track.velocity_m_s])
    m = len(HYPOTHESES)
    return Modes(np.tile(x, (m, 1)), np.tile(track.covariance, (m, 1, 1)), np.asarray(config.prior, dtype=float))


def _predict_modes(modes: Modes, dt: float, config: TrackerConfig) -> Modes:
    f, qm = _stacked_f_q(dt, config)
    means = np.einsum("jab,jb->ja", f, modes.means)
    covs = f @ modes.covariances @ f.transpose(0, 2, 1) + qm
    return Modes(means, covs, modes.probabilities)


def propagate(track: Track, stamp_s: float, config: TrackerConfig = TrackerConfig()) -> Track:
    """The track predicted forward to ``stamp_s`` (no measurement)."""
    dt = max(float(stamp_s) - track.stamp_s, 0.0)
    stamp = max(float(stamp_s), track.stamp_s)
    if config.kind is TrackerKind.IMM:
        return _combined(_predict_modes(_modes_of(track, config), dt, config), stamp, track.updates, config.ground)
    f, qm = _f_q(dt, config.accel_psd)
    x = np.concatenate([track.position_m, track.velocity_m_s])
    x = f @ x
    cov = f @ track.covariance @ f.T + qm
    return Track(x[:3], x[3:], cov, stamp, track.updates)


def _stacked_f_q(dt: float, config: TrackerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Transition and process noise of every hypothesis: (M, 6, 6) each."""
    pairs = [_hypothesis_f_q(hyp, dt, config) for hyp in HYPOTHESES]
    return np.array([f for f, _ in pairs]), np.array([q for _, q in pairs])


def _horizontal_mahalanobis2(s2: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared Mahalanobis distance eᵀ S⁻¹ e and det S of innovations e (..., 2) m with covariances S (..., 2, 2) m²,
    in closed form (2 × 2: cheaper than a solve for every report)."""
    a, b, c, d = s2[..., 0, 0], s2[..., 0, 1], s2[..., 1, 0], s2[..., 1, 1]
    e0, e1 = e[..., 0], e[..., 1]
    det = a * d - b * c
    return (d * e0 * e0 - (b + c) * e0 * e1 + a * e1 * e1) / det, det


def _imm_update(
    track: Track, position_m: np.ndarray, position_sigma_m: float, stamp_s: float, config: TrackerConfig
) -> Track:
    """One IMM cycle (mix, predict, update, reweigh), every hypothesis at once on stacked arrays."""
    modes = _modes_of(track, config)
    m = len(HYPOTHESES)
    dt = max(float(stamp_s) - track.stamp_s, 0.0)
    stay = math.exp(-config.switch_rate_hz * dt)
    pi = np.full((m, m), (1.0 - stay) / (m - 1))
    np.fill_diagonal(pi, stay)
    c = pi.T @ modes.probabilities  # (M,) predicted mode probabilities
    mix = pi * modes.probabilities[:, None] / np.maximum(c, 1e-300)[None, :]  # mix[i, j] = μ_{i|j}
    x0 = mix.T @ modes.means  # (M, 6): the mixed start of each hypothesis j
    d = modes.means[None, :, :] - x0[:, None, :]  # (j, i, 6)
    p0 = np.einsum("ij,iab->jab", mix, modes.covariances) + np.einsum("ij,jia,jib->jab", mix, d, d)
    f, qm = _stacked_f_q(dt, config)
    x = np.einsum("jab,jb->ja", f, x0)
    p = f @ p0 @ f.transpose(0, 2, 1) + qm
    s = p[:, :3, :3] + np.eye(3) * max(position_sigma_m, 1e-3) ** 2  # (M, 3, 3)
    y = np.asarray(position_m, dtype=float)[None, :] - x[:, :3]  # (M, 3)
    gain = np.linalg.solve(s, p[:, :3, :]).transpose(0, 2, 1)  # (M, 6, 3)
    x = x + np.einsum("jab,jb->ja", gain, y)
    p = p - gain @ p[:, :3, :]
    p = 0.5 * (p + p.transpose(0, 2, 1))
    if config.ground:
        x[:, 2] = x[:, 5] = 0.0
    maha, det = _horizontal_mahalanobis2(s[:, :2, :2], y[:, :2])  # ground entities: the horizontal likelihood
    w = np.log(np.maximum(c, 1e-300)) - 0.5 * (maha + np.log((2.0 * math.pi) ** 2 * det))
    probs = np.exp(w - w.max())
    probs = np.maximum(probs / probs.sum(), 1e-6)  # no hypothesis dies for good
    probs = probs / probs.sum()
    return _combined(Modes(x, p, probs), stamp_s, track.updates + 1, config.ground)


def update(
    track: Track,
    position_m: np.ndarray,
    position_sigma_m: float,
    stamp_s: float,
    config: TrackerConfig = TrackerConfig(),
) -> Track:
    """Fuse one position report (3,) m ENU with standard deviation σ (m)."""
    if config.kind is TrackerKind.IMM:
        return _imm_update(track, position_m, position_sigma_m, max(float(stamp_s), track.stamp_s), config)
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


def track_of_reports(
    positions_m: np.ndarray, stamps_s: np.ndarray, position_sigma_m: float, config: TrackerConfig = TrackerConfig()
) -> Track:
    """The track that a sequence of position reports (N, 3) m ENU at times (N,) s, each with standard deviation σ
    (m), builds: the first starts it, every later one is fused by :func:`update`."""
    if len(positions_m) == 0:
        raise ValueError("a track needs at least one report")
    track = Track.start(positions_m[0], float(stamps_s[0]), position_sigma_m=position_sigma_m)
    for z, t in zip(positions_m[1:], stamps_s[1:], strict=True):
        track = update(track, z, position_sigma_m, float(t), config)
    return track


def innovation_distance(
    track: Track,
    position_m: np.ndarray,
    position_sigma_m: float,
    stamp_s: float,
    config: TrackerConfig = TrackerConfig(),
) -> float:
    """Mahalanobis distance of a report from the track's prediction (horizontal).

    From the prediction's closed-form moments (:meth:`TrackPrediction.moments`), which equal :func:`propagate`'s
    (but for a velocity held still, :meth:`TrackPrediction.velocity_m_s`: between two reports a few centimetres):
    the ingest gates every report with it, a flood of them included, so it stays cheap."""
    mean, cov = TrackPrediction(track, config).moments(np.array([float(stamp_s)]))  # (no earlier than the track)
    s2 = cov[0, :2, :2] + np.eye(2) * max(position_sigma_m, 1e-3) ** 2
    maha, _ = _horizontal_mahalanobis2(s2, np.asarray(position_m, dtype=float)[:2] - mean[0, :2])
    return float(math.sqrt(max(float(maha), 0.0)))


class TrackPrediction:
    """A track's linear prediction as a :class:`~companion.motion.MotionModel`."""

    def __init__(self, track: Track, config: TrackerConfig = TrackerConfig()) -> None:
        self.track = track
        self.config = config

    def _per_hypothesis(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position means (M, T, 3) and covariances (M, T, 3, 3) of each hypothesis, and their weights (M,)."""
        dt = np.clip(np.atleast_1d(np.asarray(t_s, dtype=float)) - self.track.stamp_s, 0.0, None)
        tr, cfg = self.track, self.config
        if cfg.kind is TrackerKind.IMM:
            modes = _modes_of(tr, cfg)
            hyps, means, covs, probs = HYPOTHESES, modes.means, modes.covariances, modes.probabilities
        else:
            x = np.concatenate([tr.position_m, self.velocity_m_s()])
            hyps, means, covs, probs = (Hypothesis.CONSTANT_VELOCITY,), x[None], tr.covariance[None], np.ones(1)
        i3, d = np.eye(3), dt[:, None, None]
        g = self.displacement_s(dt)[:, None]
        pos, cov = [], []
        for hyp, x, c in zip(hyps, means, covs, strict=True):
            if hyp is Hypothesis.STATIONARY:
                pos.append(np.broadcast_to(x[:3], (dt.size, 3)))
                cov.append(c[:3, :3] + d * cfg.stationary_psd * i3)
                continue
            q = cfg.accel_psd if hyp is Hypothesis.CONSTANT_VELOCITY else cfg.manoeuvre_psd
            p_pp, p_pv, p_vv = c[:3, :3], c[:3, 3:], c[3:, 3:]
            pos.append(x[:3] + g * x[3:])
            # [I dt·I] P [I dt·I]ᵀ + the white-acceleration process noise's position block (see _f_q): the
            # constant-velocity filter's, for a decaying mean too (it is no more certain for being bounded)
            cov.append(p_pp + d * (p_pv + p_pv.T) + d**2 * p_vv + d**3 / 3.0 * q * i3)
        return np.array(pos), np.array(cov), probs

    def displacement_s(self, dt_s: np.ndarray) -> np.ndarray:
        """How far the track's velocity carries it in ``dt_s`` (T,) s, in seconds of that velocity (T,): ``dt`` at
        constant velocity, ``τ (1 − e^(−dt/τ))`` with ``velocity_decay_s`` τ > 0, the mean of a velocity that
        decorrelates over τ (an Ornstein–Uhlenbeck velocity; a random walk's turning and a loop's corners do).
        It bounds a prediction's reach at v τ: a node looping on waypoints, extrapolated at constant velocity, is
        hundreds of metres off the loop minutes ahead."""
        tau = self.config.velocity_decay_s
        dt = np.asarray(dt_s, dtype=float)
        return dt if tau <= 0.0 else tau * -np.expm1(-dt / tau)

    def velocity_m_s(self) -> np.ndarray:
        """The constant-velocity prediction's velocity (3,) m/s ENU: the track's, or zero where its horizontal part
        is within ``still_sigmas`` of zero by its own covariance (squared Mahalanobis distance below k², two degrees
        of freedom: k = 3 is a 1.1 % chance that a still entity's noise looks like a velocity).

        A still node's or jammer's track carries a velocity that is noise (its σ 0.23 m/s after 13 s of reports at
        2 Hz with 2 m noise), and the plan extrapolates it over the whole horizon: 200 s ahead, the median of 50
        such tracks was 24 m off, enough to move a jammer onto a node's corridor; held still, 0.7 m
        (``tests/test_motion_models.py``). The covariance is kept, so the plan's uncertainty (the
        margin, the feasibility evidence) still grows with the velocity's. A velocity that clears k σ is the
        track's, unchanged.
        """
        v = self.track.velocity_m_s
        k = self.config.still_sigmas
        if k <= 0.0:
            return v
        maha2, det = _horizontal_mahalanobis2(self.track.covariance[3:5, 3:5], v[:2])
        if det > 0.0 and maha2 < k * k:
            return np.zeros(3)
        return v

    def moments(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted position (T, 3) m ENU and its covariance (T, 3, 3) m² at mission times t (T,) s."""
        pos, cov, probs = self._per_hypothesis(t_s)
        if probs.size == 1:
            return pos[0], cov[0]
        return _mixture(pos, cov, probs)

    def position_m(self, t_s: np.ndarray) -> np.ndarray:
        """Predicted position at mission times t: (T,) → (T, 3) m ENU (the mixture's mean for the IMM)."""
        pos, _, probs = self._per_hypothesis(t_s)
        return np.einsum("m,mtd->td", probs, pos)

    def covariance_m2(self, t_s: np.ndarray) -> np.ndarray:
        """Position covariance at times t: (T,) → (T, 3, 3) m² (the mixture's for the IMM)."""
        return self.moments(t_s)[1]
