"""Flight metrics of summary.json, from a sampled flight (ground truth or simulation)."""

from __future__ import annotations

from typing import Any

import numpy as np

from companion.flight.plancache import kinematic_limit
from companion.model.mission import Mission
from companion.planning.obstacles import clearance_m
from companion.planning.plan import lower_bound_s


def flight_metrics(
    mission: Mission,
    t_s: np.ndarray,
    position_m: np.ndarray,
    velocity_m_s: np.ndarray,
    clearance_position_m: np.ndarray | None = None,
) -> dict[str, Any]:
    """Speed, acceleration, altitude range, energy ∫|a|dt, clearance and geofence of a flight.

    t_s: (T,) s; position_m, velocity_m_s: (T, 3) ENU. Acceleration is the finite
    difference of the velocity. ``clearance_position_m`` (default the positions)
    is where obstacle clearance is measured — e.g. the whole flight, take-off included.
    """
    t, p, v = np.asarray(t_s), np.asarray(position_m), np.asarray(velocity_m_s)
    out: dict[str, Any] = {}
    pts = p if clearance_position_m is None else np.asarray(clearance_position_m)
    out["min_obstacle_clearance_m"] = (
        float(clearance_m(pts, mission.obstacles, mission.planner.safe_distance_m).min()) if mission.obstacles else None
    )
    if len(t) < 2:
        return out
    a = np.diff(v, axis=0) / np.diff(t)[:, None]
    (x0, y0), (x1, y1) = mission.uav.geofence_m
    # how far outside the fence the flight went (m, horizontal; 0 inside, the fence's edge included): a report
    # can tell a tracking overshoot at a plan along the fence from a flight that left it
    excess_m = float(
        np.hypot(
            np.maximum.reduce([x0 - p[:, 0], p[:, 0] - x1, np.zeros(len(p))]),
            np.maximum.reduce([y0 - p[:, 1], p[:, 1] - y1, np.zeros(len(p))]),
        ).max()
    )
    out.update(
        max_speed_m_s=float(np.linalg.norm(v, axis=1).max()),
        max_accel_m_s2=float(np.linalg.norm(a, axis=1).max()),
        altitude_range_m=[float(p[:, 2].min()), float(p[:, 2].max())],
        energy=float(np.sum(np.linalg.norm(a, axis=1) * np.diff(t))),
        geofence_ok=excess_m == 0.0,
        geofence_excess_m=excess_m,
        end_error_m=float(np.linalg.norm(p[-1] - np.asarray(mission.uav.end_m))),
    )
    return out


def summarize(mission: Mission, truth: list[dict], companion: dict) -> dict[str, Any]:
    """summary.json from ground truth and the flight loop's own record.

    ``truth`` rows (SITL: the simulator's truth.jsonl; evaluation: the in-process
    vehicle) hold ``wall_s`` on the loop's clock, ``t_s``, ``position_m``,
    ``velocity_m_s`` and ``bits`` (the radio's delivered bits per node); metrics
    are taken between the loop's mission start and completion (none when the
    mission never started), obstacle clearance over the whole flight.
    ``companion`` is :meth:`FlightLoop.summary` (plus ``planner``).
    """
    start = companion.get("mission_start_wall_s")
    end = companion.get("completed_wall_s")
    wall = np.array([r["wall_s"] for r in truth]) if truth else np.zeros(0)
    # no mission start (no first plan before the time limit): no mission to measure, only the take-off
    window = wall >= start if start is not None else np.zeros(len(truth), dtype=bool)
    if end is not None:
        window &= wall <= end
    rows = [r for r, w in zip(truth, window, strict=True) if w]
    out: dict[str, Any] = {
        "mission": mission.name,
        "planner": companion.get("planner"),
        "completed": False,
        "exit": companion.get("exit"),
        "mission_time_s": companion.get("mission_time_s"),
        "lower_bound_s": lower_bound_s(mission),
        "kinematic_limit_s": kinematic_limit(mission).time_s,
        "bits_required": {n.id: n.data_bits for n in mission.nodes},
        "bits_collected": {n.id: 0.0 for n in mission.nodes},
    }
    if truth:
        last = truth[-1]["bits"]
        out["bits_collected"] = {n.id: float(b) for n, b in zip(mission.nodes, last, strict=True)}
        whole_flight = np.array([r["position_m"] for r in truth])
        t = np.array([r["t_s"] for r in rows])
        p = np.array([r["position_m"] for r in rows]).reshape(-1, 3)
        v = np.array([r["velocity_m_s"] for r in rows]).reshape(-1, 3)
        out.update(flight_metrics(mission, t, p, v, clearance_position_m=whole_flight))
    for key in (
        "replans",
        "replans_adopted",
        "replans_improved",
        "replans_late",
        "replans_reanchored",
        "replans_rejected",
        "cold_replans",
        "replans_from_measured",
        "planner_errors",
        "recoveries",
        "stale_plans",
        "link_losses",
        "first_plan_s",
        "replan_ms",
        "setpoint_rate_hz",
        "setpoint_max_gap_ms",
        "setpoint_max_jump_m",
        "setpoint_rejoins",
        "setpoint_max_rejoin_m",
        "setpoint_jitter_p99_ms",
        "report_to_plan_ms_p95",
        "rejected_reports",
        "rejected_by_kind",
        "telemetry_samples",
        "infeasible",
    ):
        out[key] = companion.get(key)
    delivered = all(out["bits_collected"][n.id] >= n.data_bits - 1e-6 for n in mission.nodes)
    out["completed"] = bool(companion.get("completed")) and delivered
    return out


def companion_fields(companion: dict[str, Any], autopilot: str | None = None) -> dict[str, Any]:
    """summary.json's fields that only the companion knows: the autopilot it flew (``autopilot`` if it never
    said), the limits it set and restored, MAVLink signing and the unsigned messages it dropped."""
    return {
        "autopilot": companion.get("autopilot", autopilot),
        "autopilot_limits": companion.get("autopilot_limits"),
        "mavlink_signing": companion.get("mavlink_signing", False),
        "unsigned_rejected": companion.get("unsigned_rejected", 0),
    }
