"""The world's outputs on a clock: radio slots, position reports, ground truth and its recording.

One copy of the world's cadence, shared by the built-in simulator (vehicle
state from its own physics) and ``corridor world`` (vehicle state from an
external autopilot's telemetry): :meth:`WorldFeed.advance` runs every radio slot,
report and truth row that falls due up to a world time, given where the vehicle
is. Transport is the ``publish`` callable passed in; no I/O of its own except
the optional recorder and :meth:`write_truth`.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.flight.recording import JAMMER_COLOR, node_color
from companion.model import bus
from companion.model.mission import Mission
from sim.world.world import build

log = logging.getLogger(__name__)

TRUTH_PERIOD_S = 0.02
LOG_PERIOD_S = 0.1


@dataclass
class VehicleSample:
    """Where the vehicle is at a world time (mission ENU)."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    armed: bool
    mode: str
    energy_j: float | None = None


class WorldFeed:
    """Nodes, jammers, reports and the radio for one mission, advanced on a world clock (s)."""

    def __init__(
        self,
        mission: Mission,
        publish: Callable[[str, dict], None],
        recorder: Any = None,
        epoch_s: float | None = None,
        keep_truth: bool = True,
        wall: Callable[[], float] = time.time,
    ) -> None:
        """``wall``: the clock that stamps reports, radio samples and truth rows (the evaluator's is virtual)."""
        self.mission = mission
        self.publish = publish
        self.recorder = recorder
        self.epoch_s = epoch_s if epoch_s is not None else wall()
        self.keep_truth = keep_truth
        self.wall = wall
        self.world, self.sensing, self.radio = build(mission)
        self.truth: list[dict[str, Any]] = []
        self._truth_written = 0  # rows of self.truth already in the truth file (append_truth)
        #: UNIX time of the companion's mission start (from its status on Zenoh): the ``mission`` timeline's zero
        self.mission_start_wall_s: float | None = None
        self._slot_s = mission.planner.slot_s
        self._report_s = 1.0 / mission.sensing.report_rate_hz
        self._next_slot, self._next_report, self._next_truth, self._next_log = self._slot_s, 0.0, 0.0, 0.0
        self._pending_fault: tuple[float, float] | None = None  # set by request_burst, taken by advance
        self.reports_published = 0

    def request_burst(self, duration_s: float, error_m: float) -> None:
        """A sensor fault (fault injection; safe from a signal handler or another thread): from the next
        report on, every report is ``error_m`` off for ``duration_s``."""
        log.warning("injected fault: reports %.0f m off for %.1f s", error_m, duration_s)
        self._pending_fault = (duration_s, error_m)

    def advance(self, t_s: float, vehicle: VehicleSample) -> None:
        """Run everything due at or before world time ``t_s`` with the vehicle at ``vehicle``."""
        fleet = self.mission.name
        if t_s + 1e-9 >= self._next_slot:
            self._next_slot += self._slot_s
            for sample in self.radio.slot(t_s, vehicle.position_m, self.wall()):
                self.publish(bus.radio_key(fleet, sample.node_id), sample.to_json())
        if self._pending_fault is not None:
            self.sensing.burst(t_s, *self._pending_fault)
            self._pending_fault = None
        if t_s + 1e-9 >= self._next_report:
            self._next_report += self._report_s
            for rep in self.sensing.reports(t_s, self.wall()):
                self.reports_published += 1
                key = bus.node_report_key if rep.kind == "node" else bus.jammer_report_key
                self.publish(key(fleet, rep.id), rep.to_json())
        if self.keep_truth and t_s + 1e-9 >= self._next_truth:
            self._next_truth += TRUTH_PERIOD_S
            self._record_truth(t_s, vehicle)
        if self.recorder is not None and t_s + 1e-9 >= self._next_log:
            self._next_log += LOG_PERIOD_S
            self._log_truth(t_s, vehicle)

    def _record_truth(self, t_s: float, v: VehicleSample) -> None:
        self.truth.append(
            {
                "t_s": t_s,
                "wall_s": self.wall(),
                "position_m": [float(x) for x in v.position_m],
                "velocity_m_s": [float(x) for x in v.velocity_m_s],
                "armed": v.armed,
                "mode": v.mode,
                "bits": self.radio.received_bits.tolist(),
                "nodes_m": self.world.node_positions_m(t_s).tolist(),
                "jammers_m": self.world.jammer_positions_m(t_s).tolist(),
                "energy_j": v.energy_j,
            }
        )

    def _log_truth(self, t_s: float, v: VehicleSample) -> None:
        rec, wall = self.recorder, self.wall()
        start = self.mission_start_wall_s
        rec.time(wall - self.epoch_s, wall, wall - start if start is not None else None)
        velocity = np.asarray(v.velocity_m_s, dtype=float)
        rec.points(
            "world/truth/uav", v.position_m, (0, 90, 200), radius=1.5, velocity_m_s=velocity, t_s=np.array([t_s])
        )
        for k, (node, p) in enumerate(zip(self.mission.nodes, self.world.node_positions_m(t_s), strict=True)):
            rec.points(f"world/truth/node/{node.id}", p, node_color(k), radius=5.0, labels=[node.id])
        for jam, p in zip(self.mission.jammers, self.world.jammer_positions_m(t_s), strict=True):
            rec.points(f"world/truth/jammer/{jam.id}", p, JAMMER_COLOR, radius=5.0, labels=[jam.id])
        for node, bits in zip(self.mission.nodes, self.radio.received_bits, strict=True):
            rec.scalar(f"truth_bits_received/{node.id}", float(bits))

    def on_companion_status(self, status: dict[str, Any]) -> None:
        """The companion's status (``uav/<id>/status``): its mission time dates the mission start."""
        mission_s, stamp_s = status.get("mission_time_s"), status.get("stamp_s")
        if (
            self.mission_start_wall_s is None
            and isinstance(mission_s, int | float)
            and isinstance(stamp_s, int | float)
        ):
            if mission_s > 0.0:
                self.mission_start_wall_s = float(stamp_s) - float(mission_s)

    def append_truth(self, path: Path) -> None:
        """Append the truth rows not yet written to ``path`` (JSON lines), so that a reader on the same disk (the
        compose flight's companion, a crash post-mortem) sees the flight up to the last second; the first call
        starts the file afresh."""
        if self._truth_written == 0:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("", encoding="utf-8")
        rows = self.truth[self._truth_written :]
        if rows:
            with path.open("a", encoding="utf-8") as fh:
                fh.writelines(json.dumps(row) + "\n" for row in rows)
        self._truth_written = len(self.truth)

    def write_truth(self, path: Path) -> None:
        """The remaining truth rows (JSON lines) to ``path`` and the world's counters to ``world.json`` beside it."""
        self.append_truth(path)
        counters = {"reports_published": self.reports_published, "reports_corrupted": self.sensing.burst_reports}
        path.with_name("world.json").write_text(json.dumps(counters, indent=1) + "\n")


def follow_companion(session: Any, feed: WorldFeed) -> Any:
    """Subscribe ``feed`` to the companion's status (every UAV of the mission); returns the subscriber."""

    def on_status(sample: Any) -> None:
        try:
            status = json.loads(sample.payload.to_bytes())
        except ValueError:
            log.debug("unreadable companion status on %s", sample.key_expr)
            return
        if isinstance(status, dict):
            feed.on_companion_status(status)

    return session.declare_subscriber(bus.uav_key(feed.mission.name, "*", "status"), on_status)


def zenoh_publish(session: Any) -> Callable[[str, dict], None]:
    """A ``publish(key, payload)`` on a Zenoh session, one declared publisher per key."""
    import zenoh

    publishers: dict[str, Any] = {}

    def publish(key: str, payload: dict) -> None:
        if key not in publishers:
            publishers[key] = session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON)
        publishers[key].put(bus.encode(payload))

    return publish


def open_recorder(path: Path | None, recording_id: str | None, mission: Mission) -> Any:
    """The world's Rerun recorder (the companion's schema and blueprint), opened, or None without a path."""
    if path is None:
        return None
    from companion.flight.recording import Recorder

    recorder = Recorder(path, recording_id or "sim")
    recorder.open()
    recorder.mission(mission)
    return recorder
