"""Can a mission be completed at all? An upper bound on what each node can deliver.

Independent of the planner: for each node, the best expected rate that any
position of the flight envelope could see at each time of the horizon — a grid
of positions around the node (every altitude band, outside the obstacles'
inflated cylinders unless above them, inside the geofence) masked by when the
UAV could first be there (the straight-line time from the start at full
acceleration, arriving at any speed: a bound no path beats). Summing the best rate over the horizon's slots (only
where it clears r_min) bounds the data a node can deliver. A node whose best
rate never clears r_min, or whose bound is below its data, makes the mission
infeasible, and the verdict says which, when and where, with the numbers.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from companion.model import radio
from companion.model.motion import MotionModel, Static
from companion.planning.scene import DEFAULT_MAX_DURATION_S, PlanRequest

log = logging.getLogger(__name__)

GRID_HALF_M = 200.0
GRID_STEP_M = 10.0
ALT_STEP_M = 10.0
TIME_STEP_S = 1.0


@dataclass(frozen=True)
class NodeBound:
    """The best a node can do over the horizon: rate (bps) at its best time and place, data bound (bits)."""

    node_id: str
    best_rate_bps: float
    best_t_s: float
    #: ENU m; None when no point near the node was inside the envelope and reachable in time at any step
    best_position_m: tuple[float, float, float] | None
    max_bits: float
    required_bits: float
    min_rate_bps: float

    @property
    def feasible(self) -> bool:
        return self.best_rate_bps >= self.min_rate_bps and self.max_bits >= self.required_bits

    def reason(self) -> str:
        if self.best_position_m is None:
            return (
                f"{self.node_id}: no point within {GRID_HALF_M:.0f} m of its position is inside the geofence, "
                "clear of the obstacles and reachable in time at any step of the horizon"
            )
        x, y, z = self.best_position_m
        where = f"at t = {self.best_t_s:.0f} s, ({x:.0f}, {y:.0f}, {z:.0f}) m"
        if self.best_rate_bps < self.min_rate_bps:
            return (
                f"{self.node_id}: the best achievable rate over the horizon is {self.best_rate_bps:.0f} bps "
                f"({where}), below r_min {self.min_rate_bps:.0f} bps"
            )
        return (
            f"{self.node_id}: at most {self.max_bits / 1e3:.1f} kbit can be delivered over the horizon "
            f"(best rate {self.best_rate_bps:.0f} bps {where}), {self.required_bits / 1e3:.1f} kbit required"
        )


def earliest_arrival_s(distance_m: np.ndarray, max_speed_m_s: float, max_accel_m_s2: float) -> np.ndarray:
    """The least time (s) to cover each distance (m) from rest, arriving at any speed (no stop)."""
    d = np.asarray(distance_m, dtype=float)
    ramp_m = max_speed_m_s**2 / (2.0 * max_accel_m_s2)
    return np.where(
        d <= ramp_m,
        np.sqrt(2.0 * d / max_accel_m_s2),
        max_speed_m_s / max_accel_m_s2 + (d - ramp_m) / max_speed_m_s,
    )


def node_bounds(req: PlanRequest, horizon_s: float) -> list[NodeBound]:
    """One :class:`NodeBound` per node still owed data, from ``req.t0_s`` over ``horizon_s``."""
    m = req.mission
    u = m.uav
    safe = m.planner.safe_distance_m
    times = req.t0_s + np.arange(0.0, horizon_s + 1e-9, TIME_STEP_S)
    nodes_t = req.node_positions_m(times)  # (T, N, 3)
    jams_t = req.jammer_positions_m(times)  # (T, J, 3)
    offsets = np.arange(-GRID_HALF_M, GRID_HALF_M + 1e-9, GRID_STEP_M)
    alts = np.arange(u.min_alt_m, u.max_alt_m + 1e-9, ALT_STEP_M)
    ox, oy, oz = np.meshgrid(offsets, offsets, alts, indexing="ij")
    grid = np.stack([ox.ravel(), oy.ravel(), oz.ravel()], axis=1)  # (G, 3) offsets from the node's ground point
    (x0, y0), (x1, y1) = u.geofence_m
    start = req.start.position_m
    out = []
    for i, node in enumerate(m.nodes):
        need = float(req.remaining_bits[i])
        if need <= 0.0:
            continue
        best: tuple[float, float, tuple[float, float, float] | None] = (-1.0, 0.0, None)
        total_bits = 0.0
        for k, t in enumerate(times):
            w = grid + np.array([nodes_t[k, i, 0], nodes_t[k, i, 1], 0.0])
            ok = (w[:, 0] >= x0) & (w[:, 0] <= x1) & (w[:, 1] >= y0) & (w[:, 1] <= y1)
            for ob in m.obstacles:
                inside = np.hypot(w[:, 0] - ob.center_m[0], w[:, 1] - ob.center_m[1]) < ob.radius_m + safe
                ok &= ~inside | (w[:, 2] >= ob.height_m + safe)
            reach = earliest_arrival_s(np.linalg.norm(w[ok] - start, axis=1), u.max_speed_m_s, u.max_accel_m_s2)
            cand = w[ok][reach <= t - req.t0_s]
            if cand.size == 0:
                continue
            node_m = np.broadcast_to(nodes_t[k, i], cand.shape)
            jams = np.broadcast_to(jams_t[k], (cand.shape[0], *jams_t[k].shape))
            rate = radio.expected_rate_bps(req.channel, cand, node_m, req.node_power_w[i], jams, req.jammer_power_w)
            j = int(np.argmax(rate))
            if rate[j] > best[0]:
                best = (float(rate[j]), float(t), tuple(float(x) for x in cand[j]))
            if rate[j] >= m.radio.min_rate_bps:
                total_bits += float(rate[j]) * TIME_STEP_S
        out.append(NodeBound(node.id, max(best[0], 0.0), best[1], best[2], total_bits, need, m.radio.min_rate_bps))
    return out


def infeasible_reasons(req: PlanRequest, horizon_s: float) -> list[str]:
    """Why the mission cannot be completed from ``req`` within ``horizon_s`` (empty: not shown infeasible)."""
    return [b.reason() for b in node_bounds(req, horizon_s) if not b.feasible]


#: How far ahead a failed plan looks for evidence that the mission cannot be done: the companion's default time
#: limit, not the time a flight has left (``PlanRequest.max_duration_s``). The evidence is on the predicted
#: motion, and a shorter look on a constant-velocity extrapolation showed a node short of data that the flight
#: could have reached (random-1-0042 over 300 s: "n4: at most 165.5 kbit"; feasible on the true motion), and the
#: flight ended on it.
FEASIBILITY_HORIZON_S = DEFAULT_MAX_DURATION_S
#: Where a jammer that moves is put (ENU m) to ask whether the evidence against a mission is its doing alone.
AWAY_M = (1.0e9, 1.0e9, 0.0)


def evidence(req: PlanRequest) -> list[str]:
    """Why the mission cannot be done from ``req`` (empty: not shown), on the predicted motion and, when that
    shows it, on every node and jammer held where it is predicted now too: a failed first plan ends the flight
    on this, and a constant-velocity extrapolation over the horizon can carry a node out of reach that the flight
    would find (random-1-0042: "n1: the best achievable rate over the horizon is 0 bps"; feasible on the true
    motion). Evidence that holds both ways is kept."""
    horizon_s = max(req.max_duration_s, FEASIBILITY_HORIZON_S)
    why = infeasible_reasons(req, horizon_s)
    if not why:
        return why
    now = np.array([req.t0_s])
    held = replace(
        req,
        nodes=tuple(Static(m.position_m(now)[0]) for m in req.nodes),
        jammers=tuple(Static(m.position_m(now)[0]) for m in req.jammers),
    )
    if not infeasible_reasons(held, horizon_s):
        log.info("no evidence with the world held as it is now: %s on the prediction alone", "; ".join(why))
        return []
    # a jammer that moves leaves: evidence it alone makes is for now, not for good (random-1-0146: "n5: the best
    # achievable rate over the horizon is 536 bps" while the looping jammer j2 passed n5, 107-179 s; on the true
    # motion n5 cleared r_min before and after)
    moving = [moves(m, req.t0_s, horizon_s) for m in req.jammers]
    if any(moving):
        away = tuple(Static(AWAY_M) if go else m for m, go in zip(held.jammers, moving, strict=True))
        if not infeasible_reasons(replace(held, jammers=away), horizon_s):
            log.info("no evidence without the jammers that move: %s while they are where they are", "; ".join(why))
            return []
    return why


def moves(model: MotionModel, t0_s: float, horizon_s: float) -> bool:
    """Whether a node's or jammer's motion model moves over ``horizon_s`` from ``t0_s``: its predicted position
    leaves a metre of where it is now, and (a track) its own 3 σ horizontal uncertainty there too (a static jammer's
    track has a velocity estimate that is noise)."""
    t = t0_s + np.linspace(0.0, horizon_s, 31)
    pos = model.position_m(t)
    gone_m = np.linalg.norm(pos[:, :2] - pos[0, :2], axis=1)
    if hasattr(model, "covariance_m2"):
        cov = model.covariance_m2(t)[:, :2, :2]
        sigma_m = np.sqrt(np.linalg.eigvalsh(cov)[:, -1])
        return bool(np.any((gone_m > 1.0) & (gone_m > 3.0 * sigma_m)))
    return bool(np.any(gone_m > 1.0))
