"""Planner latency benchmark: one cold plan, then warm replans along the flight.

The warm loop is what the companion does in flight: the vehicle is advanced
along the current plan by ``replan_period_s``, nodes and jammers move by their
true motion, the data each node delivered along the flown stretch (expected
model) is subtracted, and the planner replans warm-started from the shifted
previous plan.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from companion.flight import plancache
from companion.flight.loop import at_end
from companion.model.kinematics import Trajectory
from companion.model.mission import Mission
from companion.planning.plan import Plan, expected_bits
from companion.planning.planners import make_planner
from companion.planning.scene import PlanRequest


def segment(plan: Plan, t_from_s: float, t_to_s: float) -> Trajectory:
    """The slots of a plan between two mission times, times from ``t_from_s``."""
    tr = plan.trajectory
    k0 = min(max(round((t_from_s - plan.t0_s) / tr.slot_s), 0), tr.slots)
    k1 = min(max(round((t_to_s - plan.t0_s) / tr.slot_s), k0), tr.slots)
    sl = slice(k0, k1 + 1)
    return Trajectory(
        tr.t_s[sl] - tr.t_s[k0], tr.position_m[sl], tr.velocity_m_s[sl], tr.acceleration_m_s2[sl], tr.jerk_m_s3[k0:k1]
    )


def _percentiles_ms(values_s: list[float]) -> dict[str, float]:
    if not values_s:
        return {"p50": float("nan"), "p95": float("nan"), "max": float("nan")}
    ms = np.asarray(values_s) * 1e3
    return {"p50": float(np.percentile(ms, 50)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())}


def run(
    mission: Mission,
    planner_name: str = "cfc-sca-fast",
    max_replans: int = 200,
    mark: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Benchmark a planner on a mission; returns the JSON-ready result. ``mark`` (a profiler's) is told where
    each part begins: "build", "cold", "build", "warm", then "end"."""
    say = mark or (lambda _part: None)
    planner = make_planner(planner_name, mission)
    req = PlanRequest.initial(mission, oracle=True)
    t0 = time.perf_counter()
    say("build")
    build_s = plancache.prepare(planner, req)
    build_s += plancache.build_deferred(planner)
    say("cold")
    plan = planner.plan(req)
    cold_total_s = time.perf_counter() - t0
    say("build")
    if hasattr(planner, "prepare_replans") and plan.usable:
        build_s += planner.prepare_replans(plan)
    say("warm")
    cold = plan
    period = mission.planner.replan_period_s
    warm_s: list[float] = []
    warm_iters: list[int] = []
    statuses: dict[str, int] = {}
    current = plan
    remaining = req.remaining_bits.copy()
    t_now = 0.0
    end_m = np.asarray(mission.uav.end_m, dtype=float)
    while current.usable and len(warm_s) < max_replans:
        t_next = t_now + period
        if current.mission_time_s - t_next < 2.0 * period:
            break
        flown = segment(current, t_now, t_next)
        here = flown.state(0)
        if remaining.max() <= 0.0 and at_end(here.position_m, here.velocity_m_s, end_m):
            # arrived, as the flight loop ends the mission: a dwa plan from here still docks over 3 s, so without
            # this its loop ran to max_replans, and 132 of its 200 replans on the reference mission were docks
            # at the end (their p50 was 0.9 ms)
            break
        seg_req = replace(req, start=here, t0_s=t_now, remaining_bits=remaining)
        remaining = np.maximum(remaining - expected_bits(seg_req, flown), 0.0)
        state = current.trajectory.sample(t_next - current.t0_s)
        t_now = t_next
        new_req = replace(req, start=state, t0_s=t_now, remaining_bits=remaining)
        t1 = time.perf_counter()
        new = planner.replan(new_req, current)
        if not new.usable:  # as the flight loop does: a failed warm replan is followed by a cold one
            new = planner.plan(new_req)
        warm_s.append(time.perf_counter() - t1)
        warm_iters.append(new.iterations)
        statuses[new.status.value] = statuses.get(new.status.value, 0) + 1
        current = new if new.usable else current
    say("end")
    return {
        "mission": mission.name,
        "planner": planner_name,
        "status": cold.status.value,
        "build_s": build_s,
        "cold_s": cold.solve_time_s,
        "cold_with_build_s": cold_total_s,
        "iterations": cold.iterations,
        "K": cold.trajectory.slots,
        "paper_K": cold.paper_slots,
        "mission_time_s": cold.mission_time_s,
        "lower_bound_s": cold.lower_bound_s,
        "warm_ms": _percentiles_ms(warm_s),
        "warm_replans": len(warm_s),
        "warm_iterations_mean": float(np.mean(warm_iters)) if warm_iters else 0.0,
        "warm_status": statuses,
        "final_mission_time_s": current.mission_time_s,
    }
