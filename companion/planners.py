"""Planners: the plug-in boundary :class:`Planner` and the CFC-guided SCA planners.

``cfc-sca`` is the paper's method on the paper's grid (one control interval per
slot). ``cfc-sca-fast`` is the same method on a coarse grid (0.5 s intervals of
piecewise-constant jerk), checked at interval ends and midpoints with small
margins, and its result is sampled exactly onto the slot grid.

Both go beyond the paper's fixed K (taken from the initial path): they bisect
for the smallest number of intervals for which the SCA finds a plan that passes
the independent check (:mod:`companion.safety`) and collects every node's data
under the true expected-rate model, keeping the paper's K as the upper end.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from typing import Protocol, runtime_checkable

import numpy as np

from companion.corridor import initial_path
from companion.kinematics import KinematicState, Trajectory, rest_to_rest_time_s, rollout
from companion.mission import Mission
from companion.obstacles import correct
from companion.plan import Plan, expected_bits
from companion.safety import violations
from companion.sca import ConvexSubproblem, ScaConfig, SolveStatus, SubSolution, Subproblem, intervals_for
from companion.scene import PlanRequest

log = logging.getLogger(__name__)


class PlannerError(RuntimeError):
    """A planner cannot be built for this mission."""


@runtime_checkable
class Planner(Protocol):
    """Plans from a request; replans warm-started from its previous plan."""

    name: str

    def plan(self, req: PlanRequest) -> Plan:
        """A plan from ``req.start`` at ``req.t0_s``, or one whose status says it failed."""
        ...

    def replan(self, req: PlanRequest, previous: Plan) -> Plan:
        """A new plan from ``req`` warm-started from ``previous`` (same planner)."""
        ...


@dataclass
class _Attempt:
    feasible: bool
    converged: bool
    trajectory: Trajectory
    bits: np.ndarray
    iterations: int
    objective: float
    solution: SubSolution | None
    reason: str


def _remaining_lower_bound_s(req: PlanRequest) -> float:
    u = req.mission.uav
    d = float(np.linalg.norm(np.asarray(u.end_m) - req.start.position_m))
    return rest_to_rest_time_s(d, u.max_speed_m_s, u.max_accel_m_s2)


class CfcScaPlanner:
    """CFC initial path → obstacle correction → SCA, with a minimum-time search."""

    def __init__(self, mission: Mission, name: str = "cfc-sca", config: ScaConfig = ScaConfig(),
                 warm_iterations: int = 2) -> None:  # fmt: skip
        self.name = name
        self.mission = mission
        self.config = config
        self.warm_iterations = warm_iterations
        self._problems: dict[int, ConvexSubproblem] = {}

    # ---------------------------------------------------------------- helpers
    @property
    def interval_s(self) -> float:
        return self.config.interval_slots * self.mission.planner.slot_s

    def problem(self, intervals: int) -> ConvexSubproblem:
        """A built subproblem with at least ``intervals`` intervals (cached)."""
        fits = [n for n in self._problems if n >= intervals]
        if fits and min(fits) <= 1.6 * intervals + 10:
            return self._problems[min(fits)]
        size = int(math.ceil(intervals * 1.15)) + 2
        prob = ConvexSubproblem(self.mission, size, self.config)
        log.debug("built %s subproblem with %d intervals in %.3f s", self.name, size, prob.build_time_s)
        self._problems[size] = prob
        return prob

    def _subproblem(self, req: PlanRequest, prob: ConvexSubproblem, active: int, ref: np.ndarray) -> Subproblem:
        t = req.t0_s + prob.point_times_s()
        return Subproblem(
            start=req.start,
            end_m=np.asarray(self.mission.uav.end_m, dtype=float),
            active=active,
            ref_m=ref,
            node_m=req.node_positions_m(t),
            jammer_m=req.jammer_positions_m(t),
            node_power_w=req.node_power_w,
            jammer_power_w=req.jammer_power_w,
            remaining_bits=np.maximum(req.remaining_bits, 0.0),
        )

    def _reference(self, prob: ConvexSubproblem, active: int, path_m: np.ndarray,
                   path_dt_s: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Check-point reference (P, 3) and a state guess (n+1, 9) from a path.

        The path (K+1, 3), sampled every ``path_dt_s``, is time-scaled uniformly
        to ``active`` intervals; padding points sit at the end.
        """
        end = np.asarray(self.mission.uav.end_m, dtype=float)
        k_path = path_m.shape[0] - 1
        horizon = active * prob.h_s
        grid = np.arange(k_path + 1) / max(k_path, 1)

        def at(t: np.ndarray) -> np.ndarray:
            frac = np.clip(t / horizon, 0.0, 1.0)
            pts = np.stack([np.interp(frac, grid, path_m[:, i]) for i in range(3)], axis=1)
            pts[t > horizon + 1e-9] = end
            return pts

        ref = at(prob.point_times_s())
        tb = np.arange(prob.n + 1) * prob.h_s
        pos = at(tb)
        vel = np.gradient(pos, prob.h_s, axis=0)
        vel[tb >= horizon] = 0.0
        vel[0] = 0.0
        states = np.hstack([pos, vel, np.zeros_like(pos)])
        return ref, states

    def _fine(self, req: PlanRequest, sol: SubSolution, active: int) -> Trajectory:
        jerks = np.repeat(sol.jerks[:active], self.config.interval_slots, axis=0)
        return rollout(req.start, jerks, self.mission.planner.slot_s)

    def _sca(self, req: PlanRequest, prob: ConvexSubproblem, active: int, ref: np.ndarray,
             guess: np.ndarray, max_iterations: int,
             warm: SubSolution | None = None) -> _Attempt:  # fmt: skip
        """Algorithm 3 at a fixed number of active intervals."""
        cfg = self.config
        best: _Attempt | None = None
        last: _Attempt | None = None
        x0 = guess
        lam = (warm.lam_g, warm.lam_x) if warm is not None and warm.x.shape == guess.shape else (None, None)
        prev_obj, prev_slack = math.inf, math.inf
        stall = 0
        for it in range(1, max_iterations + 1):
            sp = self._subproblem(req, prob, active, ref)
            sol = prob.solve(sp, x0, *lam)
            if not sol.ok:
                reason = f"subproblem {sol.status}"
                if last is None:
                    last = _Attempt(False, False, rollout(req.start, np.zeros((0, 3)), 1.0), np.zeros(0), it,
                                    math.inf, None, reason)  # fmt: skip
                last.reason = reason
                break
            traj = self._fine(req, sol, active)
            bits = expected_bits(req, traj)
            bad = violations(self.mission, traj)
            short = np.flatnonzero(bits < req.remaining_bits * (1 - 1e-9))
            feasible = not bad and short.size == 0
            converged = abs(prev_obj - sol.objective) <= cfg.tolerance * max(1.0, abs(sol.objective))
            reason = "; ".join(bad) if bad else (
                f"data short for {', '.join(self.mission.nodes[i].id for i in short)}" if short.size else "")  # fmt: skip
            last = _Attempt(feasible, converged, traj, bits, it, sol.objective, sol, reason)
            if feasible and (best is None or sol.objective < best.objective):
                best = last
            if feasible and converged:
                break
            slack = float(np.sum(sol.slack))
            stall = stall + 1 if slack > 1e-3 and slack > 0.98 * prev_slack else 0
            if stall >= 2:
                break
            prev_obj, prev_slack = sol.objective, slack
            ref = prob.check_point_positions(sol.states, sol.jerks)
            x0, lam = sol.x, (sol.lam_g, sol.lam_x)
        out = best if best is not None else last
        assert out is not None
        return out

    def _result(self, req: PlanRequest, att: _Attempt, status: SolveStatus, t_start: float, iterations: int,
                path_m: np.ndarray, paper_slots: int, detail: str,
                probes: tuple[tuple[int, bool], ...]) -> Plan:  # fmt: skip
        return Plan(
            planner=self.name,
            status=status,
            trajectory=att.trajectory,
            t0_s=req.t0_s,
            expected_bits=att.bits if att.bits.size else np.zeros(len(self.mission.nodes)),
            required_bits=np.maximum(req.remaining_bits, 0.0),
            initial_path_m=path_m,
            iterations=iterations,
            solve_time_s=time.perf_counter() - t_start,
            lower_bound_s=_remaining_lower_bound_s(req),
            paper_slots=paper_slots,
            detail=detail,
            probes=probes,
        )

    # ------------------------------------------------------------------- API
    def plan(self, req: PlanRequest) -> Plan:
        t_start = time.perf_counter()
        cfg = self.config
        path = correct(initial_path(req), req)
        paper_slots = path.slots
        n_hi = intervals_for(paper_slots * self.mission.planner.slot_s, self.mission, cfg)
        n_lo = max(1, int(math.floor(_remaining_lower_bound_s(req) / self.interval_s)) - 1)
        total_iter = 0
        probes: list[tuple[int, bool]] = []
        best: _Attempt | None = None
        best_n = n_hi
        last: _Attempt | None = None
        # the paper's K first (widened if the SCA cannot meet it)
        for grow in (1.0, 1.3, 1.7):
            n = int(math.ceil(n_hi * grow))
            prob = self.problem(n)
            ref, states = self._reference(prob, n, path.position_m, path.slot_s)
            att = self._sca(req, prob, n, ref, prob.guess(states, np.zeros((prob.n, 3))), cfg.max_iterations)
            total_iter += att.iterations
            probes.append((n, att.feasible))
            last = att
            if att.feasible:
                best, best_n = att, n
                break
        if best is None:
            assert last is not None
            log.warning("%s: no feasible plan (%s)", self.name, last.reason)
            return self._result(req, last, SolveStatus.FAILED, t_start, total_iter, path.position_m, paper_slots,
                                last.reason, tuple(probes))  # fmt: skip
        lo, hi = n_lo, best_n
        while hi - lo > 1:
            mid = (lo + hi) // 2
            prob = self.problem(best_n)
            ref, states = self._reference(prob, mid, best.trajectory.position_m, self.mission.planner.slot_s)
            att = self._sca(req, prob, mid, ref, prob.guess(states, np.zeros((prob.n, 3))), cfg.max_iterations)
            total_iter += att.iterations
            probes.append((mid, att.feasible))
            if att.feasible:
                hi, best = mid, att
            else:
                lo = mid
        status = SolveStatus.OPTIMAL if best.converged else SolveStatus.FEASIBLE
        return self._result(req, best, status, t_start, total_iter, path.position_m, paper_slots, "",
                            tuple(probes))  # fmt: skip

    def replan(self, req: PlanRequest, previous: Plan) -> Plan:
        """Warm replan: the previous plan, shifted to ``req.t0_s``, as reference and guess.

        Keeps the previous arrival time (a few SCA iterations); if that fails,
        falls back to a cold plan; if that fails too, returns the previous plan
        with status ``fallback``.
        """
        t_start = time.perf_counter()
        dt = self.mission.planner.slot_s
        elapsed = req.t0_s - previous.t0_s
        remaining_s = previous.trajectory.duration_s - elapsed
        active = max(1, intervals_for(max(remaining_s, self.interval_s), self.mission, self.config))
        prob = self.problem(active)
        t_prev = elapsed + np.arange(active * self.config.interval_slots + 1) * dt
        shifted = np.array([previous.trajectory.sample(t).position_m for t in t_prev])
        ref, states = self._reference(prob, active, shifted, dt)
        # guess: previous states sampled at the new interval boundaries
        tb = elapsed + np.arange(prob.n + 1) * prob.h_s
        for k, t in enumerate(tb):
            s = previous.trajectory.sample(t)
            states[k] = np.concatenate([s.position_m, s.velocity_m_s, s.acceleration_m_s2])
        att = self._sca(req, prob, active, ref, prob.guess(states, np.zeros((prob.n, 3))), self.warm_iterations)
        if att.feasible:
            return self._result(req, att, SolveStatus.FEASIBLE, t_start, att.iterations, previous.initial_path_m,
                                previous.paper_slots, "warm", ((active, True),))  # fmt: skip
        log.info("%s: warm replan infeasible (%s); planning cold", self.name, att.reason)
        cold = self.plan(req)
        if cold.usable:
            return replace(cold, solve_time_s=time.perf_counter() - t_start)
        return fallback(previous, req, time.perf_counter() - t_start, cold.detail)


def fallback(previous: Plan, req: PlanRequest, solve_time_s: float, why: str) -> Plan:
    """The previous plan from ``req.t0_s`` on, flagged ``fallback``."""
    elapsed = req.t0_s - previous.t0_s
    k0 = int(round(elapsed / previous.trajectory.slot_s)) if previous.trajectory.slots else 0
    k0 = min(max(k0, 0), previous.trajectory.slots)
    tr = previous.trajectory
    shifted = Trajectory(tr.t_s[k0:] - tr.t_s[k0], tr.position_m[k0:], tr.velocity_m_s[k0:],
                         tr.acceleration_m_s2[k0:], tr.jerk_m_s3[k0:])  # fmt: skip
    return replace(previous, status=SolveStatus.FALLBACK, trajectory=shifted, t0_s=previous.t0_s + tr.t_s[k0],
                   solve_time_s=solve_time_s, detail=f"kept previous plan: {why}")  # fmt: skip


PLANNERS = ("cfc-sca", "cfc-sca-fast")


def make_planner(name: str, mission: Mission) -> Planner:
    """A planner by name (see :data:`PLANNERS`)."""
    if name == "cfc-sca":
        return CfcScaPlanner(mission, name, ScaConfig())
    if name == "cfc-sca-fast":
        cfg = ScaConfig(interval_slots=5, midpoints=True, speed_margin_m_s=0.25, obstacle_margin_m=0.6,
                        rate_margin=0.03, data_margin=0.02)  # fmt: skip
        return CfcScaPlanner(mission, name, cfg)
    raise PlannerError(f"unknown planner {name!r} (expected one of {', '.join(PLANNERS)})")


__all__ = ["CfcScaPlanner", "KinematicState", "PLANNERS", "Planner", "PlannerError", "fallback", "make_planner"]
