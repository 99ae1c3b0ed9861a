"""What planning computes once per mission and start, kept on disk between starts.

The obstacle-aware kinematic limit (:mod:`companion.planning.kinematic`) takes
seconds of IPOPT and depends only on the mission and the start position, so the
companion restores it from ``$CORRIDOR_CACHE`` (default
``$XDG_CACHE_HOME/corridor``, else ``~/.cache/corridor``; ``off`` disables it)
before it prepares the planner and keeps it there after. A file that cannot be
read is logged and recomputed, never trusted.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.model.files import write_whole
from companion.model.mission import Mission
from companion.planning import kinematic
from companion.planning.kinematic import KinematicLimit
from companion.planning.scene import PlanRequest

log = logging.getLogger(__name__)

CACHE_ENV = "CORRIDOR_CACHE"


def cache_dir() -> Path | None:
    """The cache directory, or None when ``$CORRIDOR_CACHE`` is ``off``."""
    env = os.environ.get(CACHE_ENV)
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "corridor"


def _file(key: str) -> Path | None:
    d = cache_dir()
    return None if d is None else d / f"kinematic-{key}.json"


def restore_kinematic(req: PlanRequest) -> bool:
    """Adopt the kinematic limit from ``req``'s start from disk, if it is there and sound."""
    return _restore(req.mission, req.start.position_m)


def _restore(mission: Mission, start_m: np.ndarray) -> bool:
    key = kinematic.cache_key(mission, start_m)
    path = _file(key)
    if kinematic.known(key) is not None or path is None or not path.exists():
        return False
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        limit = KinematicLimit(
            float(data["time_s"]),
            np.asarray(data["path_m"], dtype=float).reshape(-1, 3),
            int(data["homotopies"]),
            float(data["straight_line_s"]),
        )
        if not (np.isfinite(limit.time_s) and limit.time_s > 0 and np.all(np.isfinite(limit.path_m))):
            raise ValueError("not finite")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("plan cache: ignoring %s (%s)", path, exc)
        return False
    kinematic.remember(key, limit)
    return True


def keep_kinematic(req: PlanRequest) -> None:
    """Write the limit this process computed for ``req``'s start (atomically; errors are logged)."""
    _keep(req.mission, req.start.position_m)


def kinematic_limit(mission: Mission, start_m: np.ndarray | None = None) -> KinematicLimit:
    """:func:`companion.planning.kinematic.kinematic_limit` through the disk cache: a process that scores a flight
    (``corridor sitl``, the evaluator) reads the limit the companion computed rather than re-solving it."""
    start = np.asarray(mission.uav.start_m if start_m is None else start_m, dtype=float)
    _restore(mission, start)
    limit = kinematic.kinematic_limit(mission, start)
    _keep(mission, start)
    return limit


def _keep(mission: Mission, start_m: np.ndarray) -> None:
    key = kinematic.cache_key(mission, start_m)
    limit, path = kinematic.known(key), _file(key)
    if limit is None or path is None or path.exists():
        return
    record: dict[str, Any] = {
        "time_s": limit.time_s,
        "path_m": limit.path_m.tolist(),
        "homotopies": limit.homotopies,
        "straight_line_s": limit.straight_line_s,
    }
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_whole(path, json.dumps(record))
    except OSError as exc:
        log.warning("plan cache: cannot write %s (%s)", path, exc)


def build_deferred(planner: Any) -> float:
    """Every build ``planner`` deferred to its idle time (``build_deferred``), now, as the companion's planner
    thread does them while the vehicle arms and climbs; returns the seconds spent."""
    t0 = time.perf_counter()
    while hasattr(planner, "build_deferred") and planner.build_deferred():
        pass
    return time.perf_counter() - t0


def prepare(planner: Any, req: PlanRequest) -> float:
    """``planner.prepare(req)`` with the disk cache around it; returns the seconds spent."""
    t0 = time.perf_counter()
    if not hasattr(planner, "prepare"):
        return 0.0
    restore_kinematic(req)
    planner.prepare(req)
    keep_kinematic(req)
    return time.perf_counter() - t0
