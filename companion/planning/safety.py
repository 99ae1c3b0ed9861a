"""The last gate before a plan reaches the vehicle: limits checked on the slot grid.

Independent of the optimizer's constraint code: it looks only at the sampled
trajectory and the mission, with plain numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.model.kinematics import Trajectory
from companion.model.mission import Mission
from companion.planning.obstacles import clearance_m


@dataclass(frozen=True)
class Tolerance:
    speed_m_s: float = 1e-3
    accel_m_s2: float = 1e-3
    position_m: float = 1e-3
    rest_m: float = 0.05
    rest_m_s: float = 0.01


def violations(mission: Mission, traj: Trajectory, check_end: bool = True, tol: Tolerance = Tolerance()) -> list[str]:
    """Every limit the trajectory breaks at its slots, as one-line strings."""
    u = mission.uav
    out: list[str] = []
    if not all(np.all(np.isfinite(x)) for x in (traj.position_m, traj.velocity_m_s, traj.acceleration_m_s2)):
        return ["non-finite values"]
    speed = np.linalg.norm(traj.velocity_m_s, axis=1)
    if speed.max() > u.max_speed_m_s + tol.speed_m_s:
        out.append(f"speed {speed.max():.3f} m/s > {u.max_speed_m_s:g}")
    accel = np.linalg.norm(traj.acceleration_m_s2, axis=1)
    if accel.max() > u.max_accel_m_s2 + tol.accel_m_s2:
        out.append(f"acceleration {accel.max():.3f} m/s² > {u.max_accel_m_s2:g}")
    z = traj.position_m[:, 2]
    if z.min() < u.min_alt_m - tol.position_m or z.max() > u.max_alt_m + tol.position_m:
        out.append(f"altitude [{z.min():.2f}, {z.max():.2f}] m outside [{u.min_alt_m:g}, {u.max_alt_m:g}]")
    (x0, y0), (x1, y1) = u.geofence_m
    xy = traj.position_m[:, :2]
    if (
        xy[:, 0].min() < x0 - tol.position_m
        or xy[:, 0].max() > x1 + tol.position_m
        or xy[:, 1].min() < y0 - tol.position_m
        or xy[:, 1].max() > y1 + tol.position_m
    ):
        out.append("leaves the geofence")
    if mission.obstacles:
        clear = clearance_m(traj.position_m, mission.obstacles, mission.planner.safe_distance_m)
        if clear.min() < -tol.position_m:
            out.append(f"obstacle clearance {clear.min():.3f} m < 0")
    if check_end:
        end_err = float(np.linalg.norm(traj.position_m[-1] - np.asarray(u.end_m)))
        end_v = float(np.linalg.norm(traj.velocity_m_s[-1]))
        if end_err > tol.rest_m or end_v > tol.rest_m_s:
            out.append(f"does not end at rest at end_m (off by {end_err:.3f} m, {end_v:.3f} m/s)")
    return out
