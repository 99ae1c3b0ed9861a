"""The paper's A* baseline initial path (§4.1), for planner ``astar-sca``.

A* on a horizontal grid around the inflated obstacles from the start to the
predicted node position to the end; the path is flown on the trapezoidal
profile at the start altitude; the slots whose rate meets r_min are found and,
while the data volume is not met, extra points are inserted where the rate is
highest (the UAV dwells there). The result feeds the same SCA as ``cfc-sca``.
"""

from __future__ import annotations

import heapq
import itertools
import math

import numpy as np

from companion.model import radio
from companion.model.mission import Obstacle
from companion.planning.corridor import InitialPath, Leg, LegKind, densify, tour, transit_slots
from companion.planning.scene import PlanRequest

GRID_M = 10.0


def blocked_grid(
    obstacles: tuple[Obstacle, ...], inflate_m: float, x0: float, y0: float, nx: int, ny: int, cell_m: float
) -> np.ndarray:
    """(nx, ny) bool: cells whose centre lies within radius + inflate of an obstacle axis."""
    xs = x0 + cell_m * np.arange(nx)
    ys = y0 + cell_m * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    out = np.zeros((nx, ny), dtype=bool)
    for ob in obstacles:
        out |= np.hypot(gx - ob.center_m[0], gy - ob.center_m[1]) < ob.radius_m + inflate_m
    return out


def astar(blocked: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]] | None:
    """Shortest 8-connected path on a grid of free cells (None if there is none)."""
    nx, ny = blocked.shape
    if blocked[start] or blocked[goal]:
        return None
    steps = [(dx, dy, math.hypot(dx, dy)) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]
    g = {start: 0.0}
    parent: dict[tuple[int, int], tuple[int, int]] = {}
    heap = [(math.dist(start, goal), 0.0, start)]
    closed: set[tuple[int, int]] = set()
    while heap:
        _, cost, cell = heapq.heappop(heap)
        if cell == goal:
            path = [cell]
            while cell in parent:
                cell = parent[cell]
                path.append(cell)
            return path[::-1]
        if cell in closed:
            continue
        closed.add(cell)
        for dx, dy, length in steps:
            nxt = (cell[0] + dx, cell[1] + dy)
            if not (0 <= nxt[0] < nx and 0 <= nxt[1] < ny) or blocked[nxt]:
                continue
            if dx and dy and (blocked[cell[0] + dx, cell[1]] or blocked[cell[0], cell[1] + dy]):
                continue  # no corner cutting
            new = cost + length
            if new < g.get(nxt, math.inf):
                g[nxt] = new
                parent[nxt] = cell
                heapq.heappush(heap, (new + math.dist(nxt, goal), new, nxt))
    return None


def _simplify(points: np.ndarray) -> np.ndarray:
    """Drop collinear grid points (keeps the corners of the A* path)."""
    if len(points) < 3:
        return points
    keep = [points[0]]
    for a, b, c in zip(points[:-2], points[1:-1], points[2:], strict=True):
        d1, d2 = b - a, c - b
        if abs(d1[0] * d2[1] - d1[1] * d2[0]) > 1e-9:
            keep.append(b)
    keep.append(points[-1])
    return np.array(keep)


def astar_initial_path(req: PlanRequest) -> InitialPath:
    """The A* initial path with dwell points inserted until the data volume is met."""
    m = req.mission
    u = m.uav
    (x0, y0), (x1, y1) = u.geofence_m
    nx, ny = int((x1 - x0) / GRID_M) + 1, int((y1 - y0) / GRID_M) + 1
    blocked = blocked_grid(m.obstacles, m.planner.safe_distance_m + GRID_M, x0, y0, nx, ny, GRID_M)
    z = float(req.start.position_m[2])

    def cell(p: np.ndarray) -> tuple[int, int]:
        c = (round((p[0] - x0) / GRID_M), round((p[1] - y0) / GRID_M))
        c = (min(max(c[0], 0), nx - 1), min(max(c[1], 0), ny - 1))
        if blocked[c]:  # nearest free cell
            free = np.argwhere(~blocked)
            c = tuple(free[np.argmin(np.hypot(free[:, 0] - c[0], free[:, 1] - c[1]))])
        return c

    here = np.asarray(req.start.position_m, dtype=float)
    end = np.asarray(u.end_m, dtype=float)
    pending = [i for i in range(len(m.nodes)) if req.remaining_bits[i] > 0]
    nodes_now = req.node_positions_m(np.array([req.t0_s]))[0]
    order = tour(req, pending, here, req.t0_s, nodes_now)
    waypoints = [here] + [nodes_now[i] for i in order] + [end]
    poly = [here]
    for a, b in itertools.pairwise(waypoints):
        path = astar(blocked, cell(a), cell(b))
        if path is None:
            pts = np.array([a, b])
        else:
            pts = np.array([[x0 + GRID_M * i, y0 + GRID_M * j, z] for i, j in path])
            pts[0], pts[-1] = np.r_[a[:2], z], np.r_[b[:2], z]
        poly.extend(_simplify(pts)[1:])
    poly[-1] = end
    poly_arr = np.array(poly)
    poly_arr[1:-1, 2] = z
    length = float(np.sum(np.linalg.norm(np.diff(poly_arr, axis=0), axis=1)))
    leg = Leg(LegKind.TRANSIT, poly_arr, transit_slots(length, req))
    dense = densify([leg], req)
    dense = _insert_dwell(req, dense)
    return InitialPath((leg,), dense, m.planner.slot_s, order)


def _insert_dwell(req: PlanRequest, dense: np.ndarray) -> np.ndarray:
    """Repeat the best-rate point of each node's stretch until its data volume is met."""
    dt = req.mission.planner.slot_s
    out = dense
    for i in range(len(req.mission.nodes)):
        need = req.remaining_bits[i]
        if need <= 0:
            continue
        for _ in range(3):  # the dwell shifts later slots in time; re-evaluate a few times
            t = req.t0_s + dt * np.arange(1, len(out))
            node = req.node_positions_m(t)[:, i, :]
            jams = req.jammer_positions_m(t)
            rate = radio.expected_rate_bps(req.channel, out[1:], node, req.node_power_w[i], jams, req.jammer_power_w)
            got = float(np.sum(radio.counted_bits(req.channel, rate)))
            if got >= need:
                break
            k = int(np.argmax(rate)) + 1
            best = max(float(rate[k - 1]), req.channel.min_rate_bps)
            extra = math.ceil((need - got) / (best * dt))
            out = np.vstack([out[:k], np.repeat(out[k : k + 1], extra, axis=0), out[k:]])
    return out
