"""Jerk-driven triple integrator with exact discretisation (paper eqs. 12–14).

One model serves the optimizer (its transition matrices), the plan sampler
(setpoints between slots) and the tests. Everything is per axis and identical
for x, y, z (ENU).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class KinematicState:
    """Position (m), velocity (m/s), acceleration (m/s²): each (3,) ENU."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray

    @classmethod
    def at_rest(cls, position_m: np.ndarray | tuple[float, ...]) -> KinematicState:
        return cls(np.asarray(position_m, dtype=float), np.zeros(3), np.zeros(3))


def transition(dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis exact transition over dt for constant jerk.

    Returns (A, B), A (3, 3) and B (3,), with [p, v, a]' = A [p, v, a] + B j.
    """
    a = np.array([[1.0, dt_s, 0.5 * dt_s**2], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
    b = np.array([dt_s**3 / 6.0, 0.5 * dt_s**2, dt_s])
    return a, b


def step(state: KinematicState, jerk_m_s3: np.ndarray, dt_s: float | np.ndarray) -> KinematicState:
    """Advance the state by dt under constant jerk (3,) m/s³ (paper eqs. 12–14).

    Also for many states at once: (T, 3) arrays in the state and the jerk, and dt (T, 1)."""
    j = np.asarray(jerk_m_s3, dtype=float)
    p, v, a = state.position_m, state.velocity_m_s, state.acceleration_m_s2
    return KinematicState(
        p + v * dt_s + 0.5 * a * dt_s**2 + j * dt_s**3 / 6.0,
        v + a * dt_s + 0.5 * j * dt_s**2,
        a + j * dt_s,
    )


@dataclass(frozen=True)
class Trajectory:
    """Piecewise-constant-jerk trajectory on a uniform grid of K slots.

    t_s: (K+1,) s from the trajectory start. position_m, velocity_m_s,
    acceleration_m_s2: (K+1, 3) ENU. jerk_m_s3: (K, 3), constant over each slot.
    """

    t_s: np.ndarray
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray
    jerk_m_s3: np.ndarray

    @property
    def slot_s(self) -> float:
        return float(self.t_s[1] - self.t_s[0]) if len(self.t_s) > 1 else 0.0

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    @property
    def slots(self) -> int:
        return int(self.jerk_m_s3.shape[0])

    def state(self, k: int) -> KinematicState:
        return KinematicState(self.position_m[k].copy(), self.velocity_m_s[k].copy(), self.acceleration_m_s2[k].copy())

    def sample(self, t_s: float) -> KinematicState:
        """Exact state at time t (s from start); clamped to [0, duration]."""
        if self.slots == 0 or t_s <= 0.0:
            return self.state(0)
        if t_s >= self.duration_s:
            return self.state(self.slots)
        dt = self.slot_s
        k = min(int(t_s / dt), self.slots - 1)
        return step(self.state(k), self.jerk_m_s3[k], t_s - self.t_s[k])

    def sample_many(self, t_s: np.ndarray) -> KinematicState:
        """:meth:`sample` at each of the times (T,) s from the start, clamped to [0, duration]: a state whose
        position, velocity and acceleration are (T, 3) each (ENU), exact (:func:`step` from each time's slot)."""
        t = np.clip(np.asarray(t_s, dtype=float).reshape(-1), 0.0, self.duration_s)
        if self.slots == 0:
            k = np.zeros(t.shape[0], dtype=int)
        else:
            k = np.minimum((t / self.slot_s).astype(int), self.slots)  # the end's own state at the duration
        inside = k < self.slots
        jerk = self.jerk_m_s3[np.minimum(k, max(self.slots - 1, 0))] * inside[:, None] if self.slots else 0.0
        tau = np.where(inside, t - self.t_s[k], 0.0)[:, None]
        here = KinematicState(self.position_m[k], self.velocity_m_s[k], self.acceleration_m_s2[k])
        return step(here, jerk, tau)


def rollout(start: KinematicState, jerk_m_s3: np.ndarray, slot_s: float) -> Trajectory:
    """Integrate (K, 3) jerks from ``start`` exactly; returns the K-slot trajectory.

    :func:`step` slot after slot, written as running sums over the slots (the same increments, summed by numpy
    rather than by a Python loop: a warm replan's rollouts of its 500-slot plans took a quarter of its time)."""
    jerk = np.asarray(jerk_m_s3, dtype=float).reshape(-1, 3)
    k = jerk.shape[0]
    dt = slot_s
    a = np.empty((k + 1, 3))
    v = np.empty((k + 1, 3))
    p = np.empty((k + 1, 3))
    a[0], v[0], p[0] = start.acceleration_m_s2, start.velocity_m_s, start.position_m
    np.cumsum(jerk * dt, axis=0, out=a[1:])
    a[1:] += a[0]
    np.cumsum(a[:-1] * dt + 0.5 * jerk * dt**2, axis=0, out=v[1:])
    v[1:] += v[0]
    np.cumsum(v[:-1] * dt + 0.5 * a[:-1] * dt**2 + jerk * dt**3 / 6.0, axis=0, out=p[1:])
    p[1:] += p[0]
    return Trajectory(np.arange(k + 1) * slot_s, p, v, a, jerk)


def rest_to_rest_time_s(distance_m: float, max_speed_m_s: float, max_accel_m_s2: float) -> float:
    """Minimum time to cover a straight distance from rest to rest (bang-coast-bang)."""
    d = max(float(distance_m), 0.0)
    if d * max_accel_m_s2 >= max_speed_m_s**2:
        return d / max_speed_m_s + max_speed_m_s / max_accel_m_s2
    return 2.0 * math.sqrt(d / max_accel_m_s2)


def trapezoid_distance_m(t_s: np.ndarray, distance_m: float, max_speed_m_s: float, max_accel_m_s2: float) -> np.ndarray:
    """Arc length reached at times t on the rest-to-rest trapezoidal profile."""
    d, vm, am = max(float(distance_m), 0.0), max_speed_m_s, max_accel_m_s2
    total = rest_to_rest_time_s(d, vm, am)
    t = np.clip(np.asarray(t_s, dtype=float), 0.0, total)
    t_acc = min(vm / am, total / 2.0)
    v_peak = am * t_acc
    s = np.where(
        t < t_acc,
        0.5 * am * t**2,
        np.where(
            t <= total - t_acc,
            0.5 * am * t_acc**2 + v_peak * (t - t_acc),
            d - 0.5 * am * (total - t) ** 2,
        ),
    )
    return np.minimum(s, d)
