"""The in-process evaluator: fly planners on a virtual clock, deterministically.

The same pieces as SITL without the transports: the simulator's vehicle,
autopilot (in Offboard), world, sensing noise and radio; the companion's
ingest (reports and radio counts go through the same JSON validation), tracks,
planners, hand-over and safety gate. Plans are adopted at their hand-over time
whatever the solve took (the solve time is measured and reported, but does not
change the flight), so a run is a function of the mission and its seed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from companion.flight.ingest import Ingest
from companion.flight.metrics import flight_metrics
from companion.model import bus
from companion.model.kinematics import KinematicState
from companion.model.mission import Mission
from companion.planning.plan import Plan, lower_bound_s
from companion.planning.planners import make_planner
from companion.planning.safety import violations
from companion.planning.scene import PlanRequest
from sim.autopilot import Autopilot, Mode
from sim.vehicle import GRAVITY_M_S2, Setpoint, VehicleState
from sim.world import build

PHYSICS_HZ = 250.0
SETPOINT_HZ = 30.0
HANDOVER_S = 0.3
SERIES_HZ = 10.0


@dataclass
class Run:
    """One flight: its summary (summary.json fields) and series for the figures."""

    planner: str
    node_power_mw: float
    seed: int
    summary: dict[str, Any]
    series: dict[str, np.ndarray] = field(default_factory=dict)
    wall_s: float = 0.0


def fly(mission: Mission, planner_name: str, seed: int, time_limit_s: float = 300.0) -> Run:
    """Fly one mission with one planner and one seed on the virtual clock."""
    wall0 = time.perf_counter()
    mission = replace(mission, seed=int(seed))
    world, sensing, radio = build(mission)
    ingest = Ingest(mission)
    planner = make_planner(planner_name, mission)
    truth_nodes, truth_jammers = world.models()
    oracle = bool(getattr(planner, "wants_truth", False))
    ap = Autopilot(mission)
    start = np.asarray(mission.uav.start_m, dtype=float)
    ap.state = VehicleState(start.copy(), np.zeros(3), np.array([0.0, 0.0, GRAVITY_M_S2]), on_ground=False)
    ap.armed, ap.mode, ap.has_flown = True, Mode.OFFBOARD, True
    dt = 1.0 / PHYSICS_HZ
    slot, report_s, period = (
        mission.planner.slot_s,
        1.0 / mission.sensing.report_rate_hz,
        mission.planner.replan_period_s,
    )

    def feed_reports(t: float) -> None:
        for rep in sensing.reports(t, t):
            ingest.report(rep.kind, bus.encode(rep.to_json()), t)

    def request(state: KinematicState, t0: float) -> PlanRequest:
        nodes, jammers = (truth_nodes, truth_jammers) if oracle else ingest.models()
        return PlanRequest(mission, state, t0, tuple(nodes), tuple(jammers), ingest.remaining_bits())

    feed_reports(0.0)
    solve_ms: list[float] = []
    t0w = time.perf_counter()
    plan: Plan = planner.plan(request(KinematicState.at_rest(start), 0.0))
    first_plan_s = time.perf_counter() - t0w
    if not plan.usable or violations(mission, plan.trajectory, check_end=False):
        return _failed(mission, planner_name, seed, f"no first plan: {plan.detail}", wall0)
    if hasattr(planner, "prepare_replans"):
        planner.prepare_replans(plan)
    next_plan: Plan | None = None
    t, next_sp, next_slot, next_report, next_replan, next_series = 0.0, 0.0, slot, report_s, period, 0.0
    rows: dict[str, list] = {k: [] for k in ("t", "p", "v", "bits", "rate")}
    last_rates = np.zeros(len(mission.nodes))
    replans = rejected_plans = 0
    done_t: float | None = None
    while t < time_limit_s:
        t += dt
        if next_plan is not None and t >= next_plan.t0_s:
            plan, next_plan = next_plan, None
        if t + 1e-9 >= next_report:
            next_report += report_s
            feed_reports(t)
        if t + 1e-9 >= next_slot:
            next_slot += slot
            for i, sample in enumerate(radio.slot(t, ap.state.position_m, t)):
                last_rates[i] = sample.rate_bps
                ingest.radio(bus.encode(sample.to_json()), t)
        if t + 1e-9 >= next_replan and next_plan is None:
            next_replan += period
            t_h = t + HANDOVER_S
            state = plan.trajectory.sample(t_h - plan.t0_s)
            w0 = time.perf_counter()
            new = planner.replan(request(state, t_h), plan)
            solve_ms.append((time.perf_counter() - w0) * 1e3)
            replans += 1
            if new.usable and not violations(mission, new.trajectory, check_end=False):
                next_plan = new
            else:
                rejected_plans += 1
        if t + 1e-9 >= next_sp:
            next_sp += 1.0 / SETPOINT_HZ
            s = plan.trajectory.sample(t - plan.t0_s)
            ap.offboard_setpoint(Setpoint(s.position_m, s.velocity_m_s, s.acceleration_m_s2), t)
        ap.tick(t, dt)
        if t + 1e-9 >= next_series:
            next_series += 1.0 / SERIES_HZ
            rows["t"].append(t)
            rows["p"].append(ap.state.position_m.copy())
            rows["v"].append(ap.state.velocity_m_s.copy())
            rows["bits"].append(radio.received_bits.copy())
            rows["rate"].append(last_rates.copy())
            p, v = ap.state.position_m, ap.state.velocity_m_s
            end = np.asarray(mission.uav.end_m)
            if ingest.remaining_bits().max() <= 0.0 and np.linalg.norm(p - end) <= 2.0 and np.linalg.norm(v) < 0.5:
                done_t = t
                break
    series = {k: np.array(v) for k, v in rows.items()}
    summary = _summary(mission, planner_name, series, done_t, replans, solve_ms, ingest, rejected_plans)
    summary["first_plan_s"] = first_plan_s
    return Run(planner_name, mission.nodes[0].power_mw, int(seed), summary, series, time.perf_counter() - wall0)


def _summary(
    mission: Mission,
    planner: str,
    s: dict,
    done_t: float | None,
    replans: int,
    solve_ms: list[float],
    ingest: Ingest,
    rejected_plans: int,
) -> dict[str, Any]:
    ms = np.asarray(solve_ms)
    return {
        "mission": mission.name,
        "planner": planner,
        "completed": done_t is not None,
        "exit": "completed" if done_t is not None else "timeout",
        "mission_time_s": done_t,
        "lower_bound_s": lower_bound_s(mission),
        "bits_required": {n.id: n.data_bits for n in mission.nodes},
        "bits_collected": {n.id: float(b) for n, b in zip(mission.nodes, s["bits"][-1], strict=True)},
        **flight_metrics(mission, s["t"], s["p"], s["v"]),
        "replans": replans,
        "replans_rejected": rejected_plans,
        "replan_ms": {"p50": float(np.percentile(ms, 50)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())}
        if ms.size
        else None,
        "solve_times_ms": [round(x, 3) for x in solve_ms],
        "setpoint_rate_hz": SETPOINT_HZ,
        "rejected_reports": ingest.counters.rejected_total,
    }


def _failed(mission: Mission, planner: str, seed: int, why: str, wall0: float) -> Run:
    summary = {
        "mission": mission.name,
        "planner": planner,
        "completed": False,
        "exit": why,
        "mission_time_s": None,
        "lower_bound_s": lower_bound_s(mission),
    }
    return Run(planner, mission.nodes[0].power_mw, seed, summary, {}, time.perf_counter() - wall0)


#: Fields that are wall-clock measurements, not part of the flight (excluded from determinism).
TIMING_FIELDS = ("replan_ms", "solve_times_ms", "first_plan_s")
