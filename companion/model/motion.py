"""Motion models for nodes and jammers: the plug-in boundary :class:`MotionModel`.

Ground-truth models (from the mission's ``motion`` tables) move the world in the
simulator and feed the planner in ``--oracle`` mode; a tracker's prediction
(:mod:`companion.planning.prediction`) implements the same protocol for the online planner.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from companion.model.mission import Mission, Motion, MotionKind


@runtime_checkable
class MotionModel(Protocol):
    """Where an entity is at given times."""

    def position_m(self, t_s: np.ndarray) -> np.ndarray:
        """Positions at times t: (T,) s (mission time) → (T, 3) m ENU."""
        ...


class Static:
    def __init__(self, position_m: np.ndarray | tuple[float, ...]) -> None:
        self._p = np.asarray(position_m, dtype=float)

    def position_m(self, t_s: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self._p, (np.size(t_s), 3)).copy()


class ConstantVelocity:
    """p(t) = p0 + v·(t − t0)."""

    def __init__(
        self,
        position_m: np.ndarray | tuple[float, ...],
        velocity_m_s: np.ndarray | tuple[float, ...],
        t0_s: float = 0.0,
    ) -> None:
        self._p = np.asarray(position_m, dtype=float)
        self._v = np.asarray(velocity_m_s, dtype=float)
        self._t0 = float(t0_s)

    def position_m(self, t_s: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, dtype=float)) - self._t0
        return self._p + t[:, None] * self._v


class Waypoints:
    """Straight legs at constant speed through the waypoints; optionally looping."""

    def __init__(
        self, position_m: tuple[float, ...], waypoints_m: tuple[tuple[float, ...], ...], speed_m_s: float, loop: bool
    ) -> None:
        pts = [np.asarray(position_m, dtype=float)] + [np.asarray(w, dtype=float) for w in waypoints_m]
        if loop:
            pts.append(pts[0])
        self._pts = np.array(pts)
        seg = np.linalg.norm(np.diff(self._pts, axis=0), axis=1)
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])
        self._speed = float(speed_m_s)
        self._loop = loop

    def position_m(self, t_s: np.ndarray) -> np.ndarray:
        s = np.atleast_1d(np.asarray(t_s, dtype=float)) * self._speed
        total = self._cum[-1]
        if total <= 0.0:
            return np.broadcast_to(self._pts[0], (s.size, 3)).copy()
        s = np.mod(s, total) if self._loop else np.clip(s, 0.0, total)
        return np.stack([np.interp(s, self._cum, self._pts[:, i]) for i in range(3)], axis=1)


class RandomWalk:
    """Constant speed with a heading that random-walks (σ rad/√s), on the ground plane.

    The path is drawn on a 0.1 s grid from the generator passed in and extended on
    demand, so the same generator seed gives the same path whatever the queries.
    """

    DT_S = 0.1

    def __init__(
        self, position_m: tuple[float, ...], speed_m_s: float, turn_sigma_rad_s: float, rng: np.random.Generator
    ) -> None:
        self._rng = rng
        self._speed = float(speed_m_s)
        self._sigma = float(turn_sigma_rad_s)
        self._path = np.asarray(position_m, dtype=float)[None, :]
        self._heading = float(rng.uniform(0.0, 2.0 * np.pi))

    def _extend(self, n: int) -> None:
        turns = self._rng.standard_normal(n) * self._sigma * np.sqrt(self.DT_S)
        headings = self._heading + np.cumsum(turns)
        self._heading = float(headings[-1])
        steps = self._speed * self.DT_S * np.stack([np.cos(headings), np.sin(headings), np.zeros(n)], axis=1)
        self._path = np.vstack([self._path, self._path[-1] + np.cumsum(steps, axis=0)])

    def position_m(self, t_s: np.ndarray) -> np.ndarray:
        t = np.clip(np.atleast_1d(np.asarray(t_s, dtype=float)), 0.0, None)
        need = int(np.ceil(t.max() / self.DT_S)) + 2 if t.size else 0
        if need > len(self._path):
            self._extend(need - len(self._path))
        grid = np.arange(len(self._path)) * self.DT_S
        return np.stack([np.interp(t, grid, self._path[:, i]) for i in range(3)], axis=1)


class TimeShifted:
    """A model queried on another clock: position at t is the model's at t − offset."""

    def __init__(self, model: MotionModel, offset_s: float) -> None:
        self.model, self.offset_s = model, float(offset_s)

    def position_m(self, t_s: np.ndarray) -> np.ndarray:
        return self.model.position_m(np.atleast_1d(np.asarray(t_s, dtype=float)) - self.offset_s)


def from_mission(position_m: tuple[float, ...], motion: Motion, rng: np.random.Generator) -> MotionModel:
    """The ground-truth model of a mission entity."""
    if motion.kind is MotionKind.STATIC:
        return Static(position_m)
    if motion.kind is MotionKind.CONSTANT_VELOCITY:
        return ConstantVelocity(position_m, motion.velocity_m_s)
    if motion.kind is MotionKind.WAYPOINTS:
        return Waypoints(position_m, motion.waypoints_m, motion.speed_m_s, motion.loop)
    return RandomWalk(position_m, motion.speed_m_s, motion.turn_sigma_rad_s, rng)


def truth_models(mission: Mission) -> tuple[list[MotionModel], list[MotionModel]]:
    """Ground-truth models of every node and jammer, seeded from the mission.

    Each entity gets its own child generator of the mission's seed, so adding a
    jammer does not change a node's random walk.
    """
    children = mission.rng().spawn(len(mission.nodes) + len(mission.jammers))
    nodes = [from_mission(n.position_m, n.motion, children[i]) for i, n in enumerate(mission.nodes)]
    off = len(mission.nodes)
    jammers = [from_mission(j.position_m, j.motion, children[off + i]) for i, j in enumerate(mission.jammers)]
    return nodes, jammers
