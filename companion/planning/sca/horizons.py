"""Horizons of the minimum-time search, in intervals of a grid, and a path re-timed onto one.

How many intervals a cold plan may search (the time the flight has left, landed on a ladder size where that gives
up little), where it starts (the remaining lower bound), which probes IPOPT may take over, the attempts of a warm
replan capped at the time left, and :func:`warp`, which re-times an initial path to a horizon for the SCA's
reference.
"""

from __future__ import annotations

import math

import numpy as np

from companion.planning.plan import remaining_lower_bound_s
from companion.planning.sca.convex import ScaConfig, intervals_for, ladder_size, ladder_sizes
from companion.planning.scene import PlanRequest

#: The largest subproblem (intervals) on which IPOPT takes over from fatrop in a probe that can only improve a plan
#: the search holds already (the other seed below it, the polish). On small ones it is cheap and finds what fatrop
#: misses (the reference mission's direct seed: 51 s, not 52, for 2 s of solving); on larger ones it costs more than
#: it gains: multi-node (121 intervals) 25 s of a first plan for 1 s of horizon (99 s, not 100), random-1-0016 (297
#: intervals, five nodes) 63 s for none (13 s to build IPOPT, 12–17 s a solve).
FALLBACK_MAX_INTERVALS = 90
#: The share of the time left a cold plan's longest horizon may give up to land on a ladder size (see :func:`longest`).
LONGEST_SLACK = 0.02


def lowest(req: PlanRequest, cfg: ScaConfig) -> int:
    """The search's lower end in intervals of ``cfg``: one below the remaining lower bound (no probe goes lower)."""
    return max(0, math.floor(remaining_lower_bound_s(req) / (cfg.interval_slots * req.mission.planner.slot_s)) - 1)


def cheap_fallback(intervals: int) -> bool:
    """Whether IPOPT takes over a probe of ``intervals`` that can only improve a plan in hand (see
    :data:`FALLBACK_MAX_INTERVALS`)."""
    return ladder_size(intervals) <= FALLBACK_MAX_INTERVALS


def longest(req: PlanRequest, cfg: ScaConfig) -> int:
    """The most intervals a cold plan from ``req`` searches: the time the flight has left, or the ladder size below
    it when that gives up at most :data:`LONGEST_SLACK` of it. A horizon just past a ladder size is solved on the
    next, 35 % larger: random-1-0016's first plan probed the 300 intervals left on a build of 401, 59 s of building
    (with IPOPT's) for 3 s of horizon."""
    n = intervals_for(req.max_duration_s, req.mission, cfg)
    below = [size for size in ladder_sizes(n) if size <= n]
    return below[-1] if below and below[-1] >= (1.0 - LONGEST_SLACK) * n else n


def within_time_left(req: PlanRequest, cfg: ScaConfig) -> int:
    """The most whole intervals of grid ``cfg`` that end within the time the flight has left (at least one)."""
    return max(1, math.floor(req.max_duration_s / (cfg.interval_slots * req.mission.planner.slot_s) + 1e-9))


def capped(attempts: list[tuple[int, int]], cap: int) -> list[tuple[int, int]]:
    """A warm replan's attempts (intervals, SCA steps) with their horizons capped at ``cap``; attempts that the cap
    makes the same horizon become one, in the first one's place, with the most steps of them."""
    out: dict[int, int] = {}
    for active, steps in attempts:
        n = min(active, cap)
        out[n] = max(out.get(n, 0), steps)
    return list(out.items())


def warp(path_m: np.ndarray, dt_s: float, duration_s: float, speed_m_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Re-time a path (K+1, 3) sampled every dt to last ``duration_s``.

    Each slot's duration is scaled by f_k = max(|v_k| / speed, c) (capped at 1
    when shrinking), with c found by bisection so the durations sum to the new
    duration: slow stretches (collection, turns) give up time first and fast
    ones keep ≤ ``speed``. Longer durations scale uniformly. Returns the new
    times (K+1,) and the same positions.
    """
    k = path_m.shape[0] - 1
    old = k * dt_s
    if k == 0:
        return np.array([0.0]), path_m.copy()
    if duration_s >= old:
        return np.arange(k + 1) * dt_s * duration_s / old, path_m
    step = np.linalg.norm(np.diff(path_m, axis=0), axis=1) / dt_s
    need = np.minimum(step / speed_m_s, 1.0)
    if float(np.sum(need)) * dt_s >= duration_s:  # cannot keep the speed: scale uniformly
        return np.arange(k + 1) * dt_s * duration_s / old, path_m
    lo, hi = 0.0, 1.0
    for _ in range(50):
        c = 0.5 * (lo + hi)
        if float(np.sum(np.maximum(need, c))) * dt_s > duration_s:
            hi = c
        else:
            lo = c
    f = np.maximum(need, lo)
    t = np.concatenate([[0.0], np.cumsum(f * dt_s)])
    return t * duration_s / t[-1], path_m
