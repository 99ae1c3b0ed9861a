"""Rerun recording of a flight (rerun-sdk 0.41).

One recording id per flight, shared by the companion and the simulator; each
process saves its own ``.rrd`` and the viewer merges files of one recording id
(``rerun DIR/*.rrd``). Timelines: ``sim`` (mission time, a duration) and
``wall`` (UNIX timestamp). Entities:

- ``world/mission``: start, end, geofence; ``world/obstacles/<id>`` cylinders
- ``world/truth/...``: ground truth (logged by the simulator)
- ``world/reports/<kind>/<id>``, ``world/predictions/<kind>/<id>``
- ``world/uav/pose``: every telemetry sample; ``world/uav/path``: the path flown
- ``world/plan``, ``world/initial_path``, ``world/corridor/<node>``
- ``series/<name>``: rate and remaining data per node, speed, altitude, energy,
  replan latency
- ``events``: mode changes, replans, rejected reports, failsafes
- ``mission/file`` (the mission TOML), ``flight/settings`` and ``flight/counters`` (JSON, static) and
  ``flight/markers`` (mission start, mission complete, exit): what ``corridor report`` rebuilds a
  flight's summary from, with the simulator's ``world/truth/uav`` (position, ``velocity_m_s``)
"""

from __future__ import annotations

import logging
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from companion.model.mission import Mission

log = logging.getLogger(__name__)

#: Free space below which a recording stops (closed cleanly, the flight goes on), bytes.
MIN_FREE_BYTES = 200 * 1024 * 1024
#: How many ``time()`` calls (one per logged sample) between two free-space checks.
DISK_CHECK_EVERY = 250
#: Telemetry samples go to the recording in batches of columns at most this old, s (one log call per sample
#: cost the companion's loop more than anything else it did).
POSE_BATCH_S = 0.5


class _Stopped:
    """Stands in for the RecordingStream once a recording has stopped: every call is a no-op."""

    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


#: Colours, chosen to stay apart on the viewer's dark background (RGB).
UAV_COLOR = (30, 144, 255)
PLAN_COLOR = (255, 215, 0)
NODE_COLORS = ((0, 229, 255), (118, 255, 3), (255, 64, 129), (255, 171, 64), (179, 136, 255))
JAMMER_COLOR = (255, 82, 82)
LIMIT_COLOR = (255, 255, 255)


def node_color(k: int) -> tuple[int, int, int]:
    return NODE_COLORS[k % len(NODE_COLORS)]


def blueprint() -> Any:
    """The viewer's layout: the 3-D world beside one time-series panel per quantity and unit, on mission time."""
    import rerun.blueprint as rrb

    def series(name: str, *entities: str) -> Any:
        return rrb.TimeSeriesView(name=name, origin="/series", contents=[f"+ /series/{e}" for e in entities])

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="world", origin="/world"),
            rrb.Vertical(
                series("data (bit): remaining, received", "remaining_bits/**", "truth_bits_received/**"),
                series("rate (bit/s) and r_min", "rate_bps/**", "r_min_bps"),
                series("speed (m/s) and its limit", "speed_m_s", "speed_limit_m_s"),
                series("altitude (m) and its band", "altitude_m", "altitude_min_m", "altitude_max_m"),
                series("replan latency (ms)", "replan_ms"),
                rrb.TextLogView(name="events", origin="/events"),
                row_shares=[2, 2, 2, 2, 1, 1],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="mission"),
        collapse_panels=True,
    )


class Recorder:
    """A RecordingStream object (never the global stream), saving to ``path``."""

    def __init__(
        self,
        path: str | Path,
        recording_id: str,
        application_id: str = "corridor",
        min_free_bytes: int = MIN_FREE_BYTES,
        free_bytes: Any = None,
    ) -> None:
        """``min_free_bytes``: below this much free space on the recording's disk the recording is flushed, closed
        and stops (``stopped_low_disk``), so a full disk never ends a flight or corrupts the file; ``free_bytes``
        (a callable of the folder, default :func:`shutil.disk_usage`'s free) is for tests."""
        self.path = Path(path)
        self.recording_id = recording_id
        self.application_id = application_id
        self.min_free_bytes = min_free_bytes
        self._free_bytes = free_bytes or (lambda folder: shutil.disk_usage(folder).free)
        self.rec: Any = None
        self.stopped_low_disk = False
        self._ticks = 0
        self._path_flown: list[np.ndarray] = []
        self._poses: list[tuple[float, float, float | None, np.ndarray, np.ndarray]] = []  # waiting to be sent

    def open(self) -> None:
        import rerun as rr

        self.rr = rr
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
        self.rec.save(str(self.path), default_blueprint=blueprint())

    def close(self) -> None:
        if self.rec is not None and not isinstance(self.rec, _Stopped):
            self.flush_poses()
            self.rec.flush()
            self.rec.disconnect()
        self.rec = None

    def _check_disk(self) -> None:
        free = self._free_bytes(self.path.parent)
        if free < self.min_free_bytes:
            log.warning(
                "recording %s stopped: %.0f MB free on its disk, below %.0f MB (the flight goes on)",
                self.path,
                free / 1e6,
                self.min_free_bytes / 1e6,
            )
            self.close()
            self.rec = _Stopped()
            self.stopped_low_disk = True

    def time(self, mission_s: float, wall_s: float, since_start_s: float | None = None) -> None:
        """Stamp what follows: ``sim`` (s since the process's epoch), ``wall`` (UNIX s) and, once the mission has
        started (its first plan), ``mission`` (s since then, the timeline the viewer opens on)."""
        if self._ticks % DISK_CHECK_EVERY == 0 and not self.stopped_low_disk:
            self._check_disk()
        self._ticks += 1
        self.rec.set_time("sim", duration=max(mission_s, 0.0))
        self.rec.set_time("wall", timestamp=wall_s)
        if since_start_s is not None:
            self.rec.set_time("mission", duration=since_start_s)

    # ------------------------------------------------------------- geometry
    def mission(self, mission: Mission) -> None:
        rr = self.rr
        u = mission.uav
        self.rec.log(
            "world/mission/start_end",
            rr.Points3D([u.start_m, u.end_m], radii=4.0, labels=["start", "end"], colors=[[255, 0, 0]]),
            static=True,
        )
        (x0, y0), (x1, y1) = u.geofence_m
        fence = [[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x0, y0, 0]]
        self.rec.log("world/mission/geofence", rr.LineStrips3D([fence], colors=[[200, 200, 200]]), static=True)
        self._series_styles(mission)
        for ob in mission.obstacles:
            self.rec.log(
                f"world/obstacles/{ob.id}",
                rr.Cylinders3D(
                    lengths=[ob.height_m],
                    radii=[ob.radius_m],
                    centers=[[ob.center_m[0], ob.center_m[1], ob.height_m / 2]],
                    colors=[[120, 120, 140, 160]],
                    fill_mode="solid",
                ),
                static=True,
            )

    def _series_styles(self, mission: Mission) -> None:
        """A name and a colour per series, so that lines of one panel stay apart and say what they are."""
        styles: dict[str, tuple[tuple[int, int, int], str, float]] = {
            "r_min_bps": (LIMIT_COLOR, "r_min (demodulation threshold)", 1.0),
            "speed_m_s": (UAV_COLOR, "speed", 2.0),
            "speed_limit_m_s": (LIMIT_COLOR, "speed limit", 1.0),
            "altitude_m": (UAV_COLOR, "altitude", 2.0),
            "altitude_min_m": (LIMIT_COLOR, "floor", 1.0),
            "altitude_max_m": (LIMIT_COLOR, "ceiling", 1.0),
            "replan_ms": (PLAN_COLOR, "replan latency", 1.5),
        }
        for k, node in enumerate(mission.nodes):
            styles[f"remaining_bits/{node.id}"] = (node_color(k), f"{node.id} remaining (companion)", 2.0)
            light = tuple(c + (255 - c) * 3 // 5 for c in node_color(k))  # the same hue, paler: the truth
            styles[f"truth_bits_received/{node.id}"] = (light, f"{node.id} received (truth)", 1.0)
            styles[f"rate_bps/{node.id}"] = (node_color(k), f"{node.id} rate", 1.5)
        for name, (color, label, width) in styles.items():
            self.rec.log(
                f"series/{name}", self.rr.SeriesLines(colors=[color], names=[label], widths=[width]), static=True
            )

    def clear(self, entity: str) -> None:
        """Take an entity (and its children) out of the view from now on: a corridor whose data is in, the plan
        after completion."""
        self.rec.log(entity, self.rr.Clear(recursive=True))

    def points(
        self,
        entity: str,
        positions_m: np.ndarray,
        color: tuple[int, int, int],
        radius: float = 3.0,
        labels: list[str] | None = None,
        **values: np.ndarray,
    ) -> None:
        """Points (m ENU) and, in the same row, any named arrays beside them (``values``)."""
        extra = [self.rr.AnyValues(**values)] if values else []
        points = self.rr.Points3D(np.atleast_2d(positions_m), radii=radius, colors=[color], labels=labels)
        self.rec.log(entity, points, *extra)

    def line(self, entity: str, points_m: np.ndarray, color: tuple[int, int, int], static: bool = False) -> None:
        if len(points_m) >= 2:
            self.rec.log(entity, self.rr.LineStrips3D([np.asarray(points_m)], colors=[color]), static=static)

    # ------------------------------------------------------------------- UAV
    def uav_pose(
        self,
        position_m: np.ndarray,
        velocity_m_s: np.ndarray,
        sim_s: float,
        wall_s: float,
        mission_s: float | None = None,
    ) -> None:
        """The vehicle as the companion hears it (m, m/s ENU) at its own times (``sim``, ``wall`` and once the
        mission started ``mission``, s): a real flight's only record of where it flew. One row per sample on
        ``world/uav/pose``, sent in batches (:data:`POSE_BATCH_S`)."""
        self._poses.append((sim_s, wall_s, mission_s, np.array(position_m, float), np.array(velocity_m_s, float)))
        if wall_s - self._poses[0][1] >= POSE_BATCH_S:
            self.flush_poses()

    def flush_poses(self) -> None:
        """Send the waiting telemetry samples as columns (the samples before the mission's start without the
        ``mission`` timeline), and the path flown so far, re-logged at every 2 m (it ends at the vehicle)."""
        poses, self._poses = self._poses, []
        if not poses or self.rec is None:
            return
        rr = self.rr
        for timed in (False, True):
            rows = [p for p in poses if (p[2] is not None) is timed]
            if not rows:
                continue
            indexes = [
                rr.TimeColumn("sim", duration=[max(r[0], 0.0) for r in rows]),
                rr.TimeColumn("wall", timestamp=[r[1] for r in rows]),
            ]
            if timed:
                indexes.append(rr.TimeColumn("mission", duration=[r[2] for r in rows]))
            n = len(rows)
            columns = [
                *rr.Points3D.columns(
                    positions=np.array([r[3] for r in rows]), radii=np.full(n, 2.0), colors=np.tile(UAV_COLOR, (n, 1))
                ),
                *rr.AnyValues.columns(velocity_m_s=np.concatenate([r[4] for r in rows])).partition([3] * n),
            ]
            self.rec.send_columns("world/uav/pose", indexes=indexes, columns=columns)
        moved = False
        for r in poses:
            if not self._path_flown or np.linalg.norm(r[3] - self._path_flown[-1]) > 2.0:
                self._path_flown.append(r[3].copy())
                moved = True
        if moved:
            self.line("world/uav/path", np.array(self._path_flown), UAV_COLOR)

    def scalar(self, name: str, value: float) -> None:
        if math.isfinite(value):
            self.rec.log(f"series/{name}", self.rr.Scalars(float(value)))

    def event(self, text: str, level: str = "INFO") -> None:
        self.rec.log("events", self.rr.TextLog(text, level=level))

    def document(self, entity: str, text: str) -> None:
        """A static text (the mission file, the flight's settings, its final counters) for post-flight analysis."""
        self.rec.log(entity, self.rr.TextDocument(text), static=True)

    def marker(self, text: str, wall_s: float, mission_s: float, since_start_s: float | None = None) -> None:
        """A flight milestone on ``flight/markers`` (``mission start``, ``mission complete``, ``exit <reason>``),
        stamped at the instant it happened (UNIX ``wall_s``) rather than when it is logged."""
        self.time(mission_s, wall_s, since_start_s)
        self.rec.log("flight/markers", self.rr.TextLog(text))

    def corridor(self, node_id: str, boundary_m: np.ndarray) -> None:
        if len(boundary_m) >= 3:
            loop = np.vstack([boundary_m, boundary_m[:1]])
            self.rec.log(f"world/corridor/{node_id}", self.rr.LineStrips3D([loop], colors=[[60, 200, 90]]))
