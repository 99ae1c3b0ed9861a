"""Flight metrics of summary.json, from a sampled flight (ground truth or simulation)."""

from __future__ import annotations

from typing import Any

import numpy as np

from companion.model.mission import Mission
from companion.planning.obstacles import clearance_m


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
    out.update(
        max_speed_m_s=float(np.linalg.norm(v, axis=1).max()),
        max_accel_m_s2=float(np.linalg.norm(a, axis=1).max()),
        altitude_range_m=[float(p[:, 2].min()), float(p[:, 2].max())],
        energy=float(np.sum(np.linalg.norm(a, axis=1) * np.diff(t))),
        geofence_ok=bool(np.all((p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1))),
        end_error_m=float(np.linalg.norm(p[-1] - np.asarray(mission.uav.end_m))),
    )
    return out
