"""An independent feasibility screen: can a mission be completed at all, whatever the planner does?

Not the planner's code and not its bound (``companion/planning/feasibility.py``):
it grid-searches the expected rate from the ground truth. At each second of the
time limit, for each node, the best rate over UAV positions at the altitude floor
(directly above the node and on rings of 25, 50, 100 and 200 m round it, inside
the geofence, outside every obstacle's safety cylinder) bounds what that node can
deliver. A mission is labelled infeasible when, for some node:

- the best rate never reaches r_min over the time limit, or
- hovering at the best position all the time (counting only seconds at r_min or
  above) delivers less than the node's data within the time limit;

or when the kinematic lower bound (straight start → end at full speed) exceeds
the time limit. Otherwise it is ``feasible``: completion is possible, not
guaranteed (a verdict for campaigns to count failures against, never a success).
"""

from __future__ import annotations

import numpy as np

from companion.model.mission import Mission
from companion.model.radio import Channel, expected_rate_bps
from companion.planning.plan import lower_bound_s
from sim.world.world import World

RINGS_M = (25.0, 50.0, 100.0, 200.0)
DIRECTIONS = 12
STEP_S = 1.0


def _offsets() -> np.ndarray:
    angles = np.linspace(0.0, 2 * np.pi, DIRECTIONS, endpoint=False)
    rings = [np.zeros((1, 2))] + [r * np.stack([np.cos(angles), np.sin(angles)], axis=1) for r in RINGS_M]
    return np.concatenate(rings)


def best_rates_bps(mission: Mission, time_limit_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(T,) mission times (s) and (T, N) the best expected rate of each node at them (bit/s)."""
    world = World(mission)
    channel = Channel.from_mission(mission)
    t = np.arange(0.0, time_limit_s + 1e-9, STEP_S)
    offsets = _offsets()
    (x0, y0), (x1, y1) = mission.uav.geofence_m
    z = mission.uav.min_alt_m
    safe = mission.planner.safe_distance_m
    jam_power_w = np.array([j.power_mw * 1e-3 for j in mission.jammers])
    best = np.zeros((t.size, len(mission.nodes)))
    for k, tk in enumerate(t):
        nodes, jams = world.node_positions_m(tk), world.jammer_positions_m(tk)
        for i, node in enumerate(mission.nodes):
            xy = nodes[i, :2] + offsets
            xy[:, 0] = np.clip(xy[:, 0], x0, x1)
            xy[:, 1] = np.clip(xy[:, 1], y0, y1)
            ok = np.ones(len(xy), dtype=bool)
            for ob in mission.obstacles:
                inside = np.hypot(xy[:, 0] - ob.center_m[0], xy[:, 1] - ob.center_m[1]) < ob.radius_m + safe
                ok &= ~(inside & (z < ob.height_m + safe))
            if not ok.any():
                continue
            uav = np.column_stack([xy[ok], np.full(int(ok.sum()), z)])
            rate = expected_rate_bps(channel, uav, nodes[i], node.power_mw * 1e-3, jams, jam_power_w)
            best[k, i] = float(rate.max())
    return t, best


def screen(mission: Mission, time_limit_s: float) -> bool | str:
    """True, or the reason the mission cannot be completed within ``time_limit_s`` (one line)."""
    bound = lower_bound_s(mission)
    if bound > time_limit_s:
        return f"the kinematic lower bound {bound:.0f} s exceeds the time limit {time_limit_s:.0f} s"
    _, best = best_rates_bps(mission, time_limit_s)
    r_min = mission.radio.min_rate_bps
    for i, node in enumerate(mission.nodes):
        peak = float(best[:, i].max())
        if peak < r_min:
            return (
                f"{node.id}: the best achievable rate over {time_limit_s:.0f} s is {peak:.0f} bps, "
                f"below r_min {r_min:g}"
            )
        at_best = float(np.sum(np.where(best[:, i] >= r_min, best[:, i], 0.0)) * STEP_S)
        if at_best < node.data_bits:
            return (
                f"{node.id}: at most {at_best / 1e3:.0f} kbit in {time_limit_s:.0f} s at the best rate, "
                f"needs {node.data_bits / 1e3:.0f} kbit"
            )
    return True
