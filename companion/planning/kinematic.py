"""The obstacle-aware kinematic limit: the fastest rest-to-rest flight, data ignored.

A free-final-time double integrator (|v| ≤ max_speed, |a| ≤ max_accel, Euclidean
norms; min_alt ≤ z ≤ max_alt; geofence) from a start at rest to end_m at rest,
outside every obstacle's cylinder inflated by the safe distance (horizontally:
flying over is not considered, so the limit is conservative only where an
overflight would be faster). Piecewise-constant acceleration on N equal intervals
of length T/N with exact discretisation; minimise T with IPOPT, from one guess per
homotopy class (each obstacle near the straight line passed on the left or the
right), and keep the best. No mission time can beat it whatever the radio, so a
plan's time is judged against it (``kinematic_limit_s``) beside the straight-line
``lower_bound_s``.

A double integrator can change acceleration instantly; the planner's jerk-driven
triple integrator cannot, so the limit is a true lower bound for its plans.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from companion.model.kinematics import rest_to_rest_time_s
from companion.model.mission import Mission

log = logging.getLogger(__name__)

INTERVALS = 50
#: Obstacles whose inflated disc lies within this of the straight segment spawn two homotopies.
NEAR_M = 60.0
MAX_HOMOTOPIES = 8
#: Bump when the problem below changes: cached limits of another formulation are not reused.
FORMULATION = 2
#: IPOPT's Hessian regularisation stops at 1e6 (its default is 1e20). On this problem's indefinite
#: iterates it otherwise climbs to 1e10-1e13, each step another factorisation: single homotopies took
#: 20-35 s, and the limit from hard-five-nodes' start 168 s; bounded, 1-2.5 s each, same limits.
_BOUNDED = {"max_hessian_perturbation": 1e6}


@dataclass(frozen=True)
class KinematicLimit:
    """time_s: the fastest flight (s); path_m: (INTERVALS+1, 3) ENU positions at t_k = k·T/N."""

    time_s: float
    path_m: np.ndarray
    homotopies: int
    straight_line_s: float

    def position_at(self, t_s: np.ndarray) -> np.ndarray:
        """Positions (T, 3) m ENU along the fastest path at times (T,) s from its start."""
        tk = np.linspace(0.0, self.time_s, self.path_m.shape[0])
        t = np.clip(np.atleast_1d(t_s), 0.0, self.time_s)
        return np.stack([np.interp(t, tk, self.path_m[:, i]) for i in range(3)], axis=1)


def _guesses(mission: Mission, start: np.ndarray, end: np.ndarray) -> list[np.ndarray]:
    """One waypoint polyline (M, 3) per homotopy: each near obstacle passed left or right."""
    safe = mission.planner.safe_distance_m
    d = end[:2] - start[:2]
    length = float(np.linalg.norm(d))
    unit = d / length if length > 0 else np.array([1.0, 0.0])
    normal = np.array([-unit[1], unit[0]])
    near = []
    for ob in mission.obstacles:
        c = np.asarray(ob.center_m, dtype=float)
        s = float(np.clip((c - start[:2]) @ unit, 0.0, length))
        off = float((c - start[:2]) @ normal)
        if abs(off) < ob.radius_m + safe + NEAR_M:
            near.append((s, c, ob.radius_m + safe, off))
    near.sort(key=lambda x: x[0])
    sides = list(itertools.product((-1.0, 1.0), repeat=len(near)))[:MAX_HOMOTOPIES] if near else [()]
    out = [np.array([start, end])]  # the straight line, whatever it crosses
    for combo in sides if near else []:
        pts = [start]
        for (_s, c, r, _off), side in zip(near, combo, strict=True):
            p = c + side * normal * (r * 1.3 + 5.0)
            pts.append(np.array([p[0], p[1], 0.5 * (start[2] + end[2])]))
        pts.append(end)
        out.append(np.array(pts))
    return out


def _resample(poly: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(q, s, poly[:, i]) for i in range(3)], axis=1)


@lru_cache(maxsize=16)
def _problem(mission: Mission, n: int) -> tuple[object, dict]:
    """The NLP, built once per mission (SX, IPOPT): variables [T, p (3, n+1), v (3, n+1), a (3, n)]."""
    import casadi as ca

    u = mission.uav
    safe = mission.planner.safe_distance_m
    total = ca.SX.sym("T")
    p = ca.SX.sym("p", 3, n + 1)
    v = ca.SX.sym("v", 3, n + 1)
    a = ca.SX.sym("a", 3, n)
    ends = ca.SX.sym("ends", 6)
    h = total / n
    g, lbg, ubg = [], [], []

    def add(expr: object, lo: float, hi: float) -> None:
        expr = ca.vec(expr)
        g.append(expr)
        lbg.extend([lo] * expr.shape[0])
        ubg.extend([hi] * expr.shape[0])

    add(p[:, 0] - ends[:3], 0.0, 0.0)
    add(p[:, n] - ends[3:], 0.0, 0.0)
    add(v[:, 0], 0.0, 0.0)
    add(v[:, n], 0.0, 0.0)
    add(p[:, 1:] - (p[:, :-1] + v[:, :-1] * h + 0.5 * a * h**2), 0.0, 0.0)
    add(v[:, 1:] - (v[:, :-1] + a * h), 0.0, 0.0)
    add(ca.sum1(a**2), -ca.inf, u.max_accel_m_s2**2)
    add(ca.sum1(v**2), -ca.inf, u.max_speed_m_s**2)
    mid = p[:2, :-1] + 0.5 * v[:2, :-1] * h + 0.125 * a[:2, :] * h**2
    for ob in mission.obstacles:
        c = np.asarray(ob.center_m, dtype=float)
        r2 = (ob.radius_m + safe) ** 2
        add(ca.sum1((mid - c) ** 2), r2, ca.inf)
        add(ca.sum1((p[:2, 1:] - c) ** 2), r2, ca.inf)
    x = ca.vertcat(total, ca.vec(p), ca.vec(v), ca.vec(a))
    nlp = {"x": x, "f": total, "g": ca.vertcat(*g), "p": ends}
    opts = {
        "print_time": False,
        "ipopt": {"print_level": 0, "max_iter": 300, "sb": "yes", "mu_strategy": "adaptive", **_BOUNDED},
    }
    solver = ca.nlpsol("kinematic_limit", "ipopt", nlp, opts)
    (x0, y0), (x1, y1) = u.geofence_m
    lo_p = np.tile([[x0], [y0], [u.min_alt_m]], (1, n + 1))
    hi_p = np.tile([[x1], [y1], [u.max_alt_m]], (1, n + 1))
    big = 1e4
    lbx = np.concatenate([[1.0], lo_p.ravel(order="F"), -big * np.ones(3 * (n + 1)), -big * np.ones(3 * n)])
    ubx = np.concatenate([[3600.0], hi_p.ravel(order="F"), big * np.ones(3 * (n + 1)), big * np.ones(3 * n)])
    return solver, {"lbx": lbx, "ubx": ubx, "lbg": np.array(lbg), "ubg": np.array(ubg)}


def _solve(mission: Mission, start: np.ndarray, end: np.ndarray, guess_m: np.ndarray) -> tuple[float, np.ndarray]:
    """IPOPT from a guess path (n+1, 3) flown at constant speed; raises RuntimeError when it never converges.

    The guess is given a duration of 1.3× (then 1.7×) its rest-to-rest time, so its
    constant speed is well within the limit and IPOPT starts near-feasible.
    """
    u = mission.uav
    n = guess_m.shape[0] - 1
    solver, bounds = _problem(mission, n)
    dist = float(np.sum(np.linalg.norm(np.diff(guess_m, axis=0), axis=1)))
    status = "not run"
    for factor in (1.3, 1.7):
        t_guess = max(rest_to_rest_time_s(dist, u.max_speed_m_s, u.max_accel_m_s2) * factor, 1.0)
        vel = np.gradient(guess_m, t_guess / n, axis=0)
        vel[0] = vel[-1] = 0.0
        x0 = np.concatenate([[t_guess], guess_m.T.ravel(order="F"), vel.T.ravel(order="F"), np.zeros(3 * n)])
        res = solver(x0=x0, p=np.concatenate([start, end]), **bounds)
        status = solver.stats()["return_status"]
        if solver.stats()["success"]:
            x = np.asarray(res["x"]).ravel()
            return float(x[0]), x[1 : 1 + 3 * (n + 1)].reshape(n + 1, 3)
    raise RuntimeError(status)


#: Limits computed (or restored) in this process, by :func:`cache_key`.
_LIMITS: dict[str, KinematicLimit] = {}


def cache_key(mission: Mission, start_m: np.ndarray | None = None) -> str:
    """A digest of everything the limit from ``start_m`` depends on (stable across processes)."""
    start = np.asarray(mission.uav.start_m if start_m is None else start_m, dtype=float)
    parts = (
        mission.uav,
        mission.planner.safe_distance_m,
        mission.obstacles,
        tuple(round(float(x), 9) for x in start),
        INTERVALS,
        NEAR_M,
        MAX_HOMOTOPIES,
        FORMULATION,
    )
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:32]


def kinematic_limit(mission: Mission, start_m: np.ndarray | None = None) -> KinematicLimit:
    """The fastest rest-to-rest flight from ``start_m`` (default the mission's) to end_m."""
    start = np.asarray(mission.uav.start_m if start_m is None else start_m, dtype=float)
    key = cache_key(mission, start)
    if key not in _LIMITS:
        _LIMITS[key] = _compute(mission, tuple(float(x) for x in start))
    return _LIMITS[key]


def known(key: str) -> KinematicLimit | None:
    """The limit of :func:`cache_key` ``key`` if this process has it."""
    return _LIMITS.get(key)


def remember(key: str, limit: KinematicLimit) -> None:
    """Adopt a limit computed elsewhere (e.g. restored from a disk cache) under its :func:`cache_key`."""
    _LIMITS[key] = limit


def forget() -> None:
    """Drop every limit this process has, as a new process starts (benchmarks of the build)."""
    _LIMITS.clear()


def _compute(mission: Mission, start: tuple[float, float, float]) -> KinematicLimit:
    u = mission.uav
    s, e = np.array(start), np.asarray(u.end_m, dtype=float)
    straight = rest_to_rest_time_s(float(np.linalg.norm(e - s)), u.max_speed_m_s, u.max_accel_m_s2)
    guesses = _guesses(mission, s, e)
    best: tuple[float, np.ndarray] | None = None
    for poly in guesses:
        try:
            t, path = _solve(mission, s, e, _resample(poly, INTERVALS))
        except RuntimeError as exc:  # IPOPT did not converge from this homotopy
            log.debug("kinematic limit: a homotopy failed (%s)", exc)
            continue
        if best is None or t < best[0]:
            best = (t, path)
    if best is None:
        log.warning("kinematic limit: no homotopy solved; using the straight-line bound")
        return KinematicLimit(straight, _resample(np.array([s, e]), INTERVALS), len(guesses), straight)
    return KinematicLimit(max(best[0], straight), best[1], len(guesses), straight)


def kinematic_limit_s(mission: Mission) -> float:
    """The mission's obstacle-aware kinematic limit, s (see :func:`kinematic_limit`)."""
    return kinematic_limit(mission).time_s
