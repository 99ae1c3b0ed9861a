"""Obstacle correction of the initial path (paper §3.2, Algorithm 2).

Obstacles are vertical cylinders. A point is safe when its horizontal distance
to the axis is at least radius + safe distance, or when it is at least the
height + safe distance above the ground (DESIGN.md). The correction works on the
waypoints of each leg: a waypoint inside an inflated cylinder is pushed out
radially; a segment that cuts one gets a detour point on the perpendicular from
the axis, pushed outward by the search step λ until both new segments clear it
(the while loop of Algorithm 2).
"""

from __future__ import annotations

import numpy as np

from companion.model.mission import Obstacle
from companion.planning.corridor import InitialPath, Leg, LegKind, densify, transit_slots
from companion.planning.scene import PlanRequest


def clearance_m(points_m: np.ndarray, obstacles: tuple[Obstacle, ...], safe_distance_m: float) -> np.ndarray:
    """Signed clearance of each point (K, 3) to the nearest inflated obstacle, m.

    Positive is safe. For each obstacle it is the larger of the horizontal margin
    (distance − radius − safe) and the vertical margin (z − height − safe).
    Returns (K,), +inf where there are no obstacles.
    """
    pts = np.atleast_2d(points_m)
    return clearance_xyz_m(pts[:, 0], pts[:, 1], pts[:, 2], obstacles, safe_distance_m)


def clearance_xyz_m(
    x_m: np.ndarray, y_m: np.ndarray, z_m: np.ndarray, obstacles: tuple[Obstacle, ...], safe_distance_m: float
) -> np.ndarray:
    """:func:`clearance_m` of points given as their ENU coordinates, three arrays of one shape (any), m; returns
    that shape. For callers that hold coordinates as planes (dwa's candidates, (C, H) each)."""
    out = np.full(np.shape(x_m), np.inf)
    for ob in obstacles:
        horiz = np.hypot(x_m - ob.center_m[0], y_m - ob.center_m[1]) - ob.radius_m - safe_distance_m
        vert = z_m - ob.height_m - safe_distance_m
        out = np.minimum(out, np.maximum(horiz, vert))
    return out


def _segment_distance(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[float, np.ndarray]:
    """Horizontal distance from c (2,) to segment ab (2,) and the closest point."""
    ab = b - a
    denom = float(ab @ ab)
    s = 0.0 if denom == 0.0 else float(np.clip((c - a) @ ab / denom, 0.0, 1.0))
    q = a + s * ab
    return float(np.linalg.norm(q - c)), q


def _blocks(ob: Obstacle, a: np.ndarray, b: np.ndarray, safe: float) -> bool:
    if min(a[2], b[2]) >= ob.height_m + safe:
        return False
    d, _ = _segment_distance(a[:2], b[:2], np.asarray(ob.center_m))
    return d < ob.radius_m + safe


def correct_points(
    points_m: np.ndarray,
    obstacles: tuple[Obstacle, ...],
    safe_distance_m: float,
    margin_m: float = 2.0,
    step_m: float = 1.0,
    max_passes: int = 50,
) -> np.ndarray:
    """A polyline (P, 3) corrected to clear every inflated cylinder (Algorithm 2)."""
    pts = [np.asarray(p, dtype=float).copy() for p in points_m]
    need = safe_distance_m + margin_m
    for i, p in enumerate(pts):  # waypoints inside an inflated cylinder: push radially out
        for ob in obstacles:
            c = np.asarray(ob.center_m)
            d = float(np.linalg.norm(p[:2] - c))
            if p[2] < ob.height_m + safe_distance_m and d < ob.radius_m + need:
                direction = (p[:2] - c) / d if d > 1e-9 else np.array([0.0, 1.0])
                pts[i][:2] = c + direction * (ob.radius_m + need)
    for _ in range(max_passes):
        changed = False
        i = 0
        while i < len(pts) - 1:
            a, b = pts[i], pts[i + 1]
            hit = next((ob for ob in obstacles if _blocks(ob, a, b, safe_distance_m)), None)
            if hit is None:
                i += 1
                continue
            c = np.asarray(hit.center_m)
            _, q = _segment_distance(a[:2], b[:2], c)
            ab = (b - a)[:2]
            normal = np.array([-ab[1], ab[0]]) / max(float(np.linalg.norm(ab)), 1e-9)
            if float(normal @ (q - c)) < 0.0:
                normal = -normal
            w = np.array([q[0], q[1], 0.5 * (a[2] + b[2])])
            w[:2] = c + normal * (hit.radius_m + need)
            for _ in range(10_000):  # the search of Algorithm 2, step λ outward
                if not (
                    _blocks(hit, a, w, safe_distance_m - margin_m) or _blocks(hit, w, b, safe_distance_m - margin_m)
                ):
                    break
                w[:2] += normal * step_m
            pts.insert(i + 1, w)
            changed = True
            i += 1
        if not changed:
            break
    return np.array(pts)


def correct(path: InitialPath, req: PlanRequest) -> InitialPath:
    """The initial path with every leg's polyline corrected, re-densified."""
    m = req.mission
    legs = []
    for leg in path.legs:
        pts = correct_points(leg.points_m, m.obstacles, m.planner.safe_distance_m)
        slots = leg.slots
        if leg.kind is LegKind.TRANSIT:
            length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
            slots = max(slots, transit_slots(length, req))
        legs.append(Leg(leg.kind, pts, slots, leg.node))
    return InitialPath(tuple(legs), densify(legs, req), path.slot_s, path.order)
