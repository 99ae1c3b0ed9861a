"""PX4's automatic flight for the built-in simulator: mission items, geofences, the mission protocol's transfers.

Pure data and geometry, no I/O: :class:`MissionItem` (a MISSION_ITEM_INT, with
its position converted to the mission's ENU frame by :mod:`companion.model.frames`),
:class:`Geofence` (inclusion/exclusion polygons and circles, as PX4's
``geofence`` module reads them from a fence upload), and :class:`Transfer` (one
upload in progress: which sequence number is due from whom, and by when).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.model import frames
from companion.model.mission import Origin

# MAV_CMD values used by missions and fences.
NAV_WAYPOINT, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF, DO_CHANGE_SPEED = 16, 20, 21, 22, 178
FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION = 5001, 5002
FENCE_CIRCLE_INCLUSION, FENCE_CIRCLE_EXCLUSION = 5003, 5004
# MAV_MISSION_TYPE
MISSION, FENCE, RALLY = 0, 1, 2
# MAV_FRAME values of global positions: AMSL or relative to home, degrees (float items) or 1e7 (INT items)
GLOBAL_AMSL = {0, 5}
GLOBAL_RELATIVE = {3, 6}
GLOBAL_TERRAIN = {10, 11}
#: Seconds an upload may wait for the client's next item before it is abandoned (PX4 uses ~5 s per retry).
TRANSFER_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT (x, y as received: 1e7 degrees for global frames)."""

    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    autocontinue: int = 1
    mission_type: int = MISSION

    def position_m(self, origin: Origin, home_m: np.ndarray) -> np.ndarray | None:
        """ENU position (3,) of a global item; None for items without a position (or x = y = 0)."""
        if self.frame not in GLOBAL_AMSL | GLOBAL_RELATIVE | GLOBAL_TERRAIN or (self.x == 0 and self.y == 0):
            return None
        lat, lon = self.x * 1e-7, self.y * 1e-7
        if self.frame in GLOBAL_AMSL:
            alt = self.z
        else:  # relative to home (terrain frames treated as relative: the world is flat)
            alt = origin.alt_m + float(home_m[2]) + self.z
        return frames.geodetic_to_enu(origin, lat, lon, alt)


@dataclass
class Transfer:
    """An upload in progress: items arrive one by one, each requested by sequence number."""

    mission_type: int
    count: int
    partner: tuple[int, int]
    deadline_s: float
    items: list[MissionItem] = field(default_factory=list)

    @property
    def next_seq(self) -> int:
        return len(self.items)

    @property
    def done(self) -> bool:
        return len(self.items) >= self.count


def _inside_polygon(x: float, y: float, poly: np.ndarray) -> bool:
    inside = False
    n = len(poly)
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


@dataclass(frozen=True)
class Geofence:
    """Inclusion and exclusion areas in the horizontal ENU plane (m)."""

    include_polygons: tuple[np.ndarray, ...] = ()
    exclude_polygons: tuple[np.ndarray, ...] = ()
    include_circles: tuple[tuple[float, float, float], ...] = ()  # (x, y, radius)
    exclude_circles: tuple[tuple[float, float, float], ...] = ()

    @classmethod
    def from_items(cls, items: list[MissionItem], origin: Origin) -> Geofence:
        """Polygons are runs of vertices (param1 = vertex count); circles have param1 = radius."""
        inc, exc, cinc, cexc = [], [], [], []
        i = 0
        while i < len(items):
            it = items[i]
            xy = frames.geodetic_to_enu(origin, it.x * 1e-7, it.y * 1e-7, origin.alt_m)[:2]
            if it.command in (FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION):
                n = max(int(it.param1), 3)
                run = items[i : i + n]
                poly = np.array([frames.geodetic_to_enu(origin, v.x * 1e-7, v.y * 1e-7, origin.alt_m)[:2] for v in run])
                (inc if it.command == FENCE_POLYGON_INCLUSION else exc).append(poly)
                i += n
                continue
            if it.command == FENCE_CIRCLE_INCLUSION:
                cinc.append((float(xy[0]), float(xy[1]), float(it.param1)))
            elif it.command == FENCE_CIRCLE_EXCLUSION:
                cexc.append((float(xy[0]), float(xy[1]), float(it.param1)))
            i += 1
        return cls(tuple(inc), tuple(exc), tuple(cinc), tuple(cexc))

    @property
    def empty(self) -> bool:
        return not (self.include_polygons or self.exclude_polygons or self.include_circles or self.exclude_circles)

    def breached(self, position_m: np.ndarray) -> bool:
        """Outside every inclusion area (when there is one) or inside any exclusion area."""
        x, y = float(position_m[0]), float(position_m[1])
        includes = [_inside_polygon(x, y, p) for p in self.include_polygons] + [
            math.hypot(x - cx, y - cy) <= r for cx, cy, r in self.include_circles
        ]
        if includes and not any(includes):
            return True
        if any(_inside_polygon(x, y, p) for p in self.exclude_polygons):
            return True
        return any(math.hypot(x - cx, y - cy) <= r for cx, cy, r in self.exclude_circles)
