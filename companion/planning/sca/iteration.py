"""Algorithm 3 at a fixed horizon: one SCA run and the independent check of its iterates.

Each iteration solves the convex subproblem (:mod:`companion.planning.sca.convex`) linearised at the previous
iterate, fatrop first and IPOPT where it gives up, and checks the result on the slot grid with the true model
(:func:`check`: the limits of :mod:`companion.planning.safety` and every node's data, at the worst case of the
uncertainty margin). The minimum-time search (:mod:`companion.planning.sca.planner`) runs it at each horizon it
probes.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from companion.model.kinematics import Trajectory, rollout
from companion.model.mission import Mission
from companion.planning import uncertainty
from companion.planning.plan import expected_bits
from companion.planning.safety import violations
from companion.planning.sca import horizons
from companion.planning.sca.convex import ConvexSubproblem, Subproblem, SubSolution
from companion.planning.scene import PlanRequest

log = logging.getLogger(__name__)


@dataclass
class Attempt:
    """One SCA run at a fixed horizon: its best verified iterate, or its last."""

    feasible: bool
    converged: bool
    trajectory: Trajectory
    bits: np.ndarray
    iterations: int
    objective: float
    solution: SubSolution | None
    reason: str
    shortfall_bits: float = math.inf  # data still missing over all nodes, as the check counts it (bit)


class Check(NamedTuple):
    """What the independent check of a solution found (see :func:`check`)."""

    trajectory: Trajectory  # on the slot grid, by the true model
    feasible: bool  # no limit broken and every node's data counted in
    bits: np.ndarray  # (N,) expected bits per node
    violations: list[str]  # the limits it breaks
    counted_bits: np.ndarray  # (N,) the bits it is checked on (with the uncertainty margin, the worst case)
    short: np.ndarray  # indices of the nodes short of data


def subproblem_for(req: PlanRequest, prob: ConvexSubproblem, active: int, ref: np.ndarray, sigmas: float) -> Subproblem:
    """The subproblem's values for ``req`` at ``active`` intervals, linearised at the check points ``ref`` (P, 3)
    ENU m, with the predictions' ``sigmas`` σ uncertainty margin (none for exact positions)."""
    t = req.t0_s + prob.point_times_s()
    node_shift = uncertainty.shifts_m(req.nodes, t, sigmas, req.t0_s)
    jammer_shift = uncertainty.shifts_m(req.jammers, t, sigmas, req.t0_s)
    if not (np.any(node_shift > 0) or np.any(jammer_shift > 0)):  # exact positions (the oracle)
        node_shift = jammer_shift = None
    return Subproblem(
        start=req.start,
        end_m=np.asarray(req.mission.uav.end_m, dtype=float),
        active=active,
        ref_m=ref,
        node_m=req.node_positions_m(t),
        jammer_m=req.jammer_positions_m(t),
        node_power_w=req.node_power_w,
        jammer_power_w=req.jammer_power_w,
        remaining_bits=np.maximum(req.remaining_bits, 0.0),
        node_shift_m=node_shift,
        jammer_shift_m=jammer_shift,
    )


def reference(
    mission: Mission, prob: ConvexSubproblem, active: int, path_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Check-point reference (P, 3) and a state guess (n+1, 9) from a path.

    The path (K+1, 3) on the slot grid is re-timed to ``active`` intervals by
    :func:`horizons.warp` (slow stretches shortened first, so the guess stays within
    the speed limit where it can) and held in the subproblem's box (geofence
    and altitude band); padding points sit at the end.
    """
    dt = mission.planner.slot_s
    end = np.asarray(mission.uav.end_m, dtype=float)
    horizon = active * prob.h_s
    t_new, pos_new = horizons.warp(path_m, dt, horizon, 0.9 * mission.uav.max_speed_m_s)

    def at(t: np.ndarray) -> np.ndarray:
        pts = np.stack([np.interp(t, t_new, pos_new[:, i]) for i in range(3)], axis=1)
        pts[t > horizon + 1e-9] = end
        # held in the geofence and the altitude band: a corridor path follows a node's prediction, which can
        # leave the geofence (random-1-0076's followed n5, a random walk, out by up to 282 m), and a guess
        # that far outside the subproblem's box cost fatrop and IPOPT their iteration limits on its first solve
        return np.clip(pts, prob.box_lo_m, prob.box_hi_m)

    ref = at(prob.point_times_s())
    tb = np.arange(prob.n + 1) * prob.h_s
    pos = at(tb)
    vel = np.gradient(pos, prob.h_s, axis=0)
    vel[tb >= horizon] = 0.0
    vel[0] = 0.0
    speed = np.linalg.norm(vel, axis=1)
    vmax = 0.95 * mission.uav.max_speed_m_s
    vel *= np.minimum(1.0, vmax / np.maximum(speed, 1e-9))[:, None]
    states = np.hstack([pos, vel, np.zeros_like(pos)])
    return ref, states


def fine(req: PlanRequest, prob: ConvexSubproblem, sol: SubSolution, active: int) -> Trajectory:
    """A solution's first ``active`` intervals rolled out on the slot grid from the request's start."""
    jerks = np.repeat(sol.jerks[:active], prob.config.interval_slots, axis=0)
    return rollout(req.start, jerks, req.mission.planner.slot_s)


def run(
    name: str,
    req: PlanRequest,
    prob: ConvexSubproblem,
    active: int,
    ref: np.ndarray,
    guess: np.ndarray,
    max_iterations: int,
    stop_when_feasible: bool,
    sigmas: float,
    robust: bool = True,
    improve_only: bool = False,
) -> Attempt:
    """Algorithm 3 at a fixed number of active intervals (``name``: the planner's, for its log lines; ``sigmas``: the
    uncertainty margin the plan is made and checked with).

    Each iteration solves the subproblem linearised at the previous iterate and
    checks the result on the slot grid with the true model; the best verified
    iterate is kept. Stops on convergence, on the first verified iterate when
    asked, or when the data slack stalls (the horizon is too short). ``robust``:
    IPOPT takes over where fatrop gives up; ``improve_only`` (a try that can only
    improve a plan in hand), IPOPT with its shorter cap (``ScaConfig.improve_max_iter``).
    """
    cfg = prob.config
    best: Attempt | None = None
    last: Attempt | None = None
    x0 = guess
    prev_obj, prev_slack = math.inf, math.inf
    stall = 0
    for it in range(1, max_iterations + 1):
        sp = subproblem_for(req, prob, active, ref, sigmas)
        # where fatrop gives up on an iterate that passes the check (its line search stalls short of the
        # subproblem's optimum), the iterate is kept as this iteration's, and IPOPT (up to 8× the solve) takes
        # over only where it does not verify (reference warm replans: fatrop gave up on 9 of 49); a kept
        # iterate is not the subproblem's optimum, so the SCA is not called converged on it
        sol = prob.solve(sp, x0, prob.solvers[:1])
        checked: Check | None = None
        finite = bool(np.all(np.isfinite(sol.x)))  # fatrop's last iterate: checked, or IPOPT's start
        if not sol.ok and finite:
            probe = check(req, prob, sol, active, sigmas)
            if probe.feasible:
                log.debug("%s: kept fatrop's last iterate (%s), verified", name, sol.status)
                sol = replace(sol, ok=True, status=f"{sol.status}, iterate verified", verified_iterate=True)
                checked = probe
        fallback = prob.fallback(improve_only) if robust else []
        if not sol.ok and fallback:
            # IPOPT starts from fatrop's last iterate, not from this iteration's guess: over random-1-0104's first
            # plan and 12 of its flight's cold replans, 16 of 29 IPOPT solves converged against 12, in 1460
            # iterations against 1779 (33 → 21, 42 → 28, 51 → 22 where both converged)
            start = sol.x if finite else x0
            sol = prob.solve(sp, start, fallback)
        if not sol.ok:
            if last is None:
                last = Attempt(
                    False,
                    False,
                    rollout(req.start, np.zeros((0, 3)), 1.0),
                    np.zeros(0),
                    it,
                    math.inf,
                    None,
                    f"subproblem {sol.status}",
                )
            else:
                last.reason = f"subproblem {sol.status}"
            break
        traj, feasible, bits, bad, counted, short = checked or check(req, prob, sol, active, sigmas)
        change = abs(prev_obj - sol.objective)
        converged = not sol.verified_iterate and change <= cfg.tolerance * max(1.0, abs(sol.objective))
        if bad:
            reason = "; ".join(bad)
        elif short.size:
            reason = f"data short for {', '.join(req.mission.nodes[i].id for i in short)}"
        else:
            reason = ""
        last = Attempt(feasible, converged, traj, bits, it, sol.objective, sol, reason, shortfall(req, counted))
        if feasible and (best is None or sol.objective < best.objective):
            best = last
        if feasible and (converged or stop_when_feasible):
            break
        slack = float(np.sum(sol.slack))
        stall = stall + 1 if slack > 1e-3 and slack > 0.9 * prev_slack else 0
        if stall >= 2:
            break
        prev_obj, prev_slack = sol.objective, slack
        ref = prob.check_point_positions(sol.states, sol.jerks)
        x0 = sol.x
    out = best if best is not None else last
    assert out is not None
    return out


def check(req: PlanRequest, prob: ConvexSubproblem, sol: SubSolution, active: int, sigmas: float) -> Check:
    """The independent check of a solution on the slot grid with the true model (see :class:`Check`)."""
    traj = fine(req, prob, sol, active)
    bits = expected_bits(req, traj)
    bad = violations(req.mission, traj)
    # with the uncertainty margin the data must be in even at the worst case (see uncertainty.py)
    counted = counted_bits(req, traj, sigmas, bits)
    short = np.flatnonzero(counted < req.remaining_bits * (1 - 1e-9))
    return Check(traj, not bad and short.size == 0, bits, bad, counted, short)


def counted_bits(req: PlanRequest, traj: Trajectory, sigmas: float, bits: np.ndarray | None = None) -> np.ndarray:
    """The bits per node (N,) a plan is checked on: with the uncertainty margin, at the worst case (see
    uncertainty.py); else ``bits`` (the expected bits, computed when not given)."""
    if sigmas > 0.0 and uncertain(req):
        return expected_bits(req, traj, sigmas)
    return expected_bits(req, traj) if bits is None else bits


def shortfall(req: PlanRequest, counted: np.ndarray) -> float:
    """The data still missing (bit) over all nodes when each collects ``counted`` (N,) bit."""
    return float(np.sum(np.maximum(req.remaining_bits - counted, 0.0)))


def uncertain(req: PlanRequest) -> bool:
    """Whether any node or jammer is a prediction with a covariance (a track), not an exact position."""
    return any(hasattr(m, "covariance_m2") for m in (*req.nodes, *req.jammers))
