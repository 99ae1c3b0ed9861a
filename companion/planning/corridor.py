"""The communication flight corridor and the initial path (paper §3.2, Algorithm 1).

The corridor Ω_CFC of node n is the set of UAV positions where its expected rate
clears the demodulation threshold despite the jammers (constraint 25). For each
node that still has data, the path runs w1 (where the UAV is) → w2 (entry into
the corridor on the way to the node) → w3 (above the node) → w4 (exit from the
corridor on the way onward) → w5 (the next node's w2, or the end). Transit legs
follow the rest-to-rest trapezoidal profile (eqs. 36–38); the collection legs
w2→w3→w4 get K2 + K3 = Q / (r_min δ) slots split by length (eqs. 40–42), or the
trapezoid's slots where that is more (the paper's max rule).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from companion.model import radio
from companion.model.kinematics import rest_to_rest_time_s, trapezoid_distance_m
from companion.model.mission import VisitingOrder
from companion.planning.scene import PlanRequest


class LegKind(Enum):
    TRANSIT = "transit"
    COLLECT = "collect"


@dataclass(frozen=True)
class Leg:
    """A polyline leg (P, 3) m ENU flown in ``slots`` slots."""

    kind: LegKind
    points_m: np.ndarray
    slots: int
    node: int | None = None

    @property
    def length_m(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.points_m, axis=0), axis=1)))


@dataclass(frozen=True)
class InitialPath:
    """The initial path: its legs and the dense positions (K+1, 3) at the slots."""

    legs: tuple[Leg, ...]
    position_m: np.ndarray
    slot_s: float
    order: tuple[int, ...]

    @property
    def slots(self) -> int:
        return self.position_m.shape[0] - 1


def in_corridor(req: PlanRequest, node: int, uav_m: np.ndarray, t_s: np.ndarray | float) -> np.ndarray:
    """Whether positions (K, 3) are in node's corridor at times t (scalar or (K,))."""
    return corridor_rate_bps(req, node, uav_m, t_s) >= req.channel.min_rate_bps


def corridor_rate_bps(req: PlanRequest, node: int, uav_m: np.ndarray, t_s: np.ndarray | float) -> np.ndarray:
    uav_m = np.atleast_2d(uav_m)
    t = np.broadcast_to(np.asarray(t_s, dtype=float), (uav_m.shape[0],))
    node_m = req.node_positions_m(t)[:, node, :]
    jam_m = req.jammer_positions_m(t)
    return radio.expected_rate_bps(req.channel, uav_m, node_m, req.node_power_w[node], jam_m, req.jammer_power_w)


def _boundary(req: PlanRequest, node: int, a: np.ndarray, b: np.ndarray, t_s: float, entering: bool) -> np.ndarray:
    """First point from a towards b where membership changes (entering or leaving)."""
    s = np.linspace(0.0, 1.0, 201)
    pts = a + s[:, None] * (b - a)
    inside = in_corridor(req, node, pts, t_s)
    want = inside if entering else ~inside
    idx = np.flatnonzero(want)
    if idx.size == 0:
        return b.copy()
    i = int(idx[0])
    if i == 0:
        return a.copy()
    lo, hi = s[i - 1], s[i]
    for _ in range(30):  # bisection to ~1e-9 of the segment
        mid = 0.5 * (lo + hi)
        hit = bool(in_corridor(req, node, (a + mid * (b - a))[None, :], t_s)[0])
        if hit == entering:
            hi = mid
        else:
            lo = mid
    return a + hi * (b - a)


def collection_altitude_m(req: PlanRequest) -> float:
    """Altitude of w3 above a node: low (rate grows as d^-α), clear of the floor."""
    u = req.mission.uav
    return float(np.clip(u.min_alt_m + 10.0, u.min_alt_m, u.max_alt_m))


def visit_order(start_m: np.ndarray, targets_m: np.ndarray, end_m: np.ndarray) -> tuple[int, ...]:
    """Order of targets (T, 3) minimising the start → targets → end path length.

    Exhaustive for up to 7 targets, nearest neighbour beyond.
    """
    n = len(targets_m)
    if n == 0:
        return ()

    def length(order: tuple[int, ...]) -> float:
        pts = np.vstack([start_m, targets_m[list(order)], end_m])
        return float(np.sum(np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)))

    if n <= 7:
        return min(itertools.permutations(range(n)), key=length)
    order, here, left = [], start_m, set(range(n))
    while left:
        nxt = min(left, key=lambda i: float(np.linalg.norm(targets_m[i, :2] - here[:2])))
        order.append(nxt)
        left.remove(nxt)
        here = targets_m[nxt]
    return tuple(order)


#: The rate a node must keep on the visiting timeline, as a multiple of the threshold, to count as reached in time:
#: the timeline's collection lasts the node's data at the rate on arrival, a rough estimate
REACH_MARGIN = 1.25
#: The most pending nodes whose visiting orders are searched against the timeline (beyond, the shortest tour stands)
TIMED_ORDER_MAX_NODES = 6


@dataclass(frozen=True)
class Timeline:
    """A visiting order flown on a rough timeline: straight rest-to-rest hops, collection at the arrival rate.

    ``late`` counts the nodes whose rate above them (inside the geofence) does not clear REACH_MARGIN times the
    threshold on arrival or when their data is in; ``end_s`` is the mission time the last collection ends.
    """

    order: tuple[int, ...]
    late: int
    end_s: float


def _above(req: PlanRequest, node: int, t_s: float, z_m: float, fenced: bool = False) -> np.ndarray:
    """The point (3,) m ENU at z_m above the node's predicted position at t (``fenced``: clamped into the geofence)."""
    p = req.node_positions_m(np.array([t_s]))[0, node].copy()  # every node: a random walk extends as it is asked
    if fenced:
        (x0, y0), (x1, y1) = req.mission.uav.geofence_m
        p[0], p[1] = min(max(p[0], x0), x1), min(max(p[1], y0), y1)
    p[2] = z_m
    return p


def meet(
    req: PlanRequest, node: int, here_m: np.ndarray, t_s: float, z_m: float, fenced: bool = False
) -> tuple[np.ndarray, float]:
    """Where (3,) m ENU, at z_m above the moving node, and when (s) a rest-to-rest hop from here_m at t_s meets it:
    three fixed-point rounds of "fly to where the node will be when the hop ends"."""
    u = req.mission.uav
    t_arr = t_s
    for _ in range(3):
        w = _above(req, node, t_arr, z_m, fenced)
        t_arr = t_s + rest_to_rest_time_s(float(np.linalg.norm(w - here_m)), u.max_speed_m_s, u.max_accel_m_s2)
    return w, t_arr


def _hop(req: PlanRequest, node: int, here_m: np.ndarray, t_s: float, z_m: float) -> tuple[bool, np.ndarray, float]:
    """Fly from here at t to above the node and collect its data: (in time, where it ends, when it ends)."""
    w, t_arr = meet(req, node, here_m, t_s, z_m, fenced=True)
    need_bps = REACH_MARGIN * req.channel.min_rate_bps
    rate = float(corridor_rate_bps(req, node, w, t_arr)[0])
    t_done = t_arr + req.remaining_bits[node] / max(rate, req.channel.min_rate_bps)
    w_done = _above(req, node, t_done, z_m, fenced=True)
    ok = rate >= need_bps and float(corridor_rate_bps(req, node, w_done, t_done)[0]) >= need_bps
    return ok, w_done, t_done


def timeline(req: PlanRequest, order: tuple[int, ...], here_m: np.ndarray, t_s: float) -> Timeline:
    """The rough timeline of visiting nodes in order from here_m (3,) m ENU at mission time t_s."""
    z_c = collection_altitude_m(req)
    late = 0
    for n in order:
        ok, here_m, t_s = _hop(req, n, here_m, t_s, z_c)
        late += not ok
    return Timeline(order, late, t_s)


def timed_order(req: PlanRequest, shortest: tuple[int, ...], here_m: np.ndarray, t_s: float) -> tuple[int, ...]:
    """The shortest tour, unless it comes too late for a node that another order reaches in time.

    The shortest tour is blind to time: a node that drives out of reach (out of the geofence, or into a
    jammer's range) is visited where it falls in the tour. When the shortest tour's timeline is late for a
    node, the orders of up to TIMED_ORDER_MAX_NODES nodes are searched (depth first, pruned on the best so
    far) for the fewest late nodes and, among those, the earliest end.
    """
    first = timeline(req, shortest, here_m, t_s)
    if first.late == 0 or len(shortest) > TIMED_ORDER_MAX_NODES:
        return shortest
    z_c = collection_altitude_m(req)
    best = first

    def search(prefix: tuple[int, ...], left: frozenset[int], here: np.ndarray, t: float, late: int) -> None:
        nonlocal best
        if late > best.late or (late == best.late and t >= best.end_s):
            return
        if not left:
            best = Timeline(prefix, late, t)
            return
        for n in sorted(left):
            ok, w, t_done = _hop(req, n, here, t, z_c)
            search((*prefix, n), left - {n}, w, t_done, late + (not ok))

    search((), frozenset(shortest), here_m, t_s, 0)
    return best.order


def tour(
    req: PlanRequest, pending: list[int], here_m: np.ndarray, t_s: float, targets_m: np.ndarray
) -> tuple[int, ...]:
    """The visiting order of the pending nodes from here_m (3,) m ENU at mission time t_s.

    The shortest tour through targets_m (N, 3) m ENU (the nodes where the caller expects to meet them) to the
    end; with ``[planner] visiting_order = "timed"``, unless it comes too late for a node (:func:`timed_order`).
    """
    if not pending:
        return ()
    sub = visit_order(here_m, targets_m[pending], np.asarray(req.mission.uav.end_m, dtype=float))
    shortest = tuple(pending[i] for i in sub)
    if req.mission.planner.visiting_order is VisitingOrder.SHORTEST:
        return shortest
    return timed_order(req, shortest, here_m, t_s)


def transit_slots(length_m: float, req: PlanRequest) -> int:
    u, dt = req.mission.uav, req.mission.planner.slot_s
    return max(1, math.ceil(rest_to_rest_time_s(length_m, u.max_speed_m_s, u.max_accel_m_s2) / dt - 1e-9))


def build_legs(req: PlanRequest) -> tuple[list[Leg], tuple[int, ...]]:
    """Algorithm 1 over every node with data outstanding, in the best visiting order."""
    mission = req.mission
    dt = mission.planner.slot_s
    here = np.asarray(req.start.position_m, dtype=float)
    end = np.asarray(mission.uav.end_m, dtype=float)
    u = mission.uav
    z_c = collection_altitude_m(req)
    pending = [n for n in range(len(mission.nodes)) if req.remaining_bits[n] > 0.0]
    # predicted node positions at a rough arrival time, for the ordering
    t_guess = req.t0_s + np.array(
        [
            rest_to_rest_time_s(float(np.linalg.norm(p - here)), u.max_speed_m_s, u.max_accel_m_s2)
            for p in req.node_positions_m(np.array([req.t0_s]))[0]
        ]
    )
    guess = np.array([req.node_positions_m(np.array([t_guess[n]]))[0, n] for n in range(len(mission.nodes))])
    order = tour(req, pending, here, req.t0_s, guess)
    legs: list[Leg] = []
    t_here = req.t0_s
    for k, n in enumerate(order):
        w3, t_arr = meet(req, n, here, t_here, z_c)  # above the node where it is predicted when the UAV arrives
        nxt = guess[order[k + 1]].copy() if k + 1 < len(order) else end
        if k + 1 < len(order):
            nxt[2] = z_c
        w2 = _boundary(req, n, here, w3, t_arr, entering=True)
        w4 = _boundary(req, n, w3, nxt, t_arr, entering=False)
        d2, d3 = float(np.linalg.norm(w3 - w2)), float(np.linalg.norm(w4 - w3))
        k_data = math.ceil(req.remaining_bits[n] / (mission.radio.min_rate_bps * dt) - 1e-9)
        share2 = d2 / (d2 + d3) if d2 + d3 > 0 else 0.5
        k2 = max(math.ceil(k_data * share2), transit_slots(d2, req) if d2 > 0 else 0)
        k3 = max(k_data - math.ceil(k_data * share2), transit_slots(d3, req) if d3 > 0 else 0)
        if float(np.linalg.norm(w2 - here)) > 1e-6:
            legs.append(
                Leg(LegKind.TRANSIT, np.array([here, w2]), transit_slots(float(np.linalg.norm(w2 - here)), req))
            )
        legs.append(Leg(LegKind.COLLECT, np.array([w2, w3]), max(k2, 1), n))
        legs.append(Leg(LegKind.COLLECT, np.array([w3, w4]), max(k3, 1), n))
        t_here = t_arr + (k2 + k3) * dt
        here = w4
    legs.append(Leg(LegKind.TRANSIT, np.array([here, end]), transit_slots(float(np.linalg.norm(end - here)), req)))
    return legs, order


def direct_legs(req: PlanRequest) -> tuple[list[Leg], tuple[int, ...]]:
    """The "low and early" path: straight to above each node at the floor, dwell there, then on.

    The dwell lasts the node's remaining data at the expected rate on arrival
    (with a 30 % margin; at the threshold rate where that rate does not clear it).
    It serves the nodes whose corridor is low and closing, which the corridor
    path of Algorithm 1 (collection timed at the threshold rate) reaches too late.
    """
    mission = req.mission
    dt = mission.planner.slot_s
    u = mission.uav
    here = np.asarray(req.start.position_m, dtype=float)
    end = np.asarray(u.end_m, dtype=float)
    _, order = build_legs(req)
    legs: list[Leg] = []
    t_here = req.t0_s
    for n in order:
        w, t_arr = meet(req, n, here, t_here, u.min_alt_m + 1.0)
        rate = float(corridor_rate_bps(req, n, w, t_arr)[0])
        rate = rate if rate >= req.channel.min_rate_bps else req.channel.min_rate_bps
        k_dwell = max(1, math.ceil(1.3 * req.remaining_bits[n] / (rate * dt)))
        legs.append(Leg(LegKind.TRANSIT, np.array([here, w]), transit_slots(float(np.linalg.norm(w - here)), req)))
        legs.append(Leg(LegKind.COLLECT, np.array([w, w]), k_dwell, n))
        t_here = t_arr + k_dwell * dt
        here = w
    legs.append(Leg(LegKind.TRANSIT, np.array([here, end]), transit_slots(float(np.linalg.norm(end - here)), req)))
    return legs, order


def direct_initial_path(req: PlanRequest) -> InitialPath:
    """The "low and early" path of :func:`direct_legs` (not corrected for obstacles)."""
    legs, order = direct_legs(req)
    return InitialPath(tuple(legs), densify(legs, req), req.mission.planner.slot_s, order)


def densify(legs: list[Leg], req: PlanRequest) -> np.ndarray:
    """Positions (K+1, 3) at every slot: trapezoid on transit legs, uniform on collection."""
    u, dt = req.mission.uav, req.mission.planner.slot_s
    out = [legs[0].points_m[0]]
    for leg in legs:
        seg = np.linalg.norm(np.diff(leg.points_m, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        total = cum[-1]
        k = np.arange(1, leg.slots + 1)
        if leg.kind is LegKind.TRANSIT:
            t_need = rest_to_rest_time_s(total, u.max_speed_m_s, u.max_accel_m_s2)
            s = trapezoid_distance_m(k * dt * t_need / (leg.slots * dt), total, u.max_speed_m_s, u.max_accel_m_s2)
        else:
            s = total * k / leg.slots
        if total <= 0.0:
            pts = np.repeat(leg.points_m[:1], leg.slots, axis=0)
        else:
            pts = np.stack([np.interp(s, cum, leg.points_m[:, i]) for i in range(3)], axis=1)
        out.extend(pts)
    return np.array(out)


def initial_path(req: PlanRequest) -> InitialPath:
    """Algorithm 1, without obstacle correction (see :mod:`companion.planning.obstacles`)."""
    legs, order = build_legs(req)
    return InitialPath(tuple(legs), densify(legs, req), req.mission.planner.slot_s, order)


def boundary_at_altitude(
    req: PlanRequest,
    node: int,
    altitude_m: float,
    t_s: float,
    angles: int = 72,
    max_radius_m: float = 1500.0,
    samples: int = 300,
) -> np.ndarray:
    """The corridor's first boundary around the node's predicted position at an altitude.

    Along ``angles`` rays from above the node, the first radius where the rate
    drops below the threshold (resolution max_radius / samples). Returns
    (angles, 3) m ENU; empty (0, 3) when the point above the node is outside.
    """
    center = req.node_positions_m(np.array([t_s]))[0, node].copy()
    center[2] = altitude_m
    theta = np.linspace(0.0, 2.0 * np.pi, angles, endpoint=False)
    radii = np.linspace(0.0, max_radius_m, samples)
    dirs = np.stack([np.cos(theta), np.sin(theta), np.zeros(angles)], axis=1)
    pts = center + radii[None, :, None] * dirs[:, None, :]
    inside = in_corridor(req, node, pts.reshape(-1, 3), t_s).reshape(angles, samples)
    if not inside[:, 0].all():
        return np.zeros((0, 3))
    first_out = np.where(~inside, np.arange(samples)[None, :], samples - 1).min(axis=1)
    r = radii[np.maximum(first_out - 1, 0)]
    return center + r[:, None] * dirs
