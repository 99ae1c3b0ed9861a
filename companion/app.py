"""The companion process: wires MAVLink, Zenoh and Rerun around the flight loop."""

from __future__ import annotations

import json
import logging
import math
import sys
import threading
import time
import uuid
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.flight import journal, limits
from companion.flight.autopilots import AutopilotKind
from companion.flight.ingest import Inbox, Ingest
from companion.flight.link import VehicleLink
from companion.flight.loop import EVENT_LOG_LEVELS, FlightLoop
from companion.flight.loopconfig import ExitReason, LoopConfig, Resume
from companion.flight.recording import JAMMER_COLOR, MIN_FREE_BYTES, PLAN_COLOR, Recorder, node_color
from companion.model import bus
from companion.model.faults import FaultSpec
from companion.model.mission import Mission
from companion.model.signing import SigningKey
from companion.planning.corridor import boundary_at_altitude
from companion.planning.faulty import PLANNER_FAULTS, FaultyPlanner
from companion.planning.planners import make_planner
from companion.planning.prediction import TrackPrediction

log = logging.getLogger(__name__)

UAV_ID = "uav1"


#: How often the loop's series (speed, data, rates, tracks, counters) are recorded, s; the vehicle's telemetry is
#: recorded at every sample (``world/uav/pose``).
SERIES_PERIOD_S = 0.4
#: How long the process waits, once its outputs are written, for the planner thread to end what it was doing (a
#: deferred build or a solve cannot be cut short, and a process that exits under one aborts in CasADi).
PLANNER_WAIT_S = 30.0


class Sink:
    """Turns loop notifications into Rerun rows and Zenoh status/plan messages."""

    def __init__(
        self,
        mission: Mission,
        recorder: Recorder,
        ingest: Ingest,
        publish: Any,
        epoch_s: float,
        writer: journal.Journal | None = None,
    ) -> None:
        self.mission, self.rec, self.ingest, self.publish = mission, recorder, ingest, publish
        self.journal = writer
        self.epoch_s = epoch_s
        self._next_series = 0.0
        self._energy = 0.0
        self._last_vel: tuple[float, np.ndarray] | None = None
        self._speed = 0.0
        self._altitude = math.nan
        self._mode: tuple[int, bool] | None = None
        self._rejected_logged = 0
        self.track_sigma_peak_m = 0.0  # the largest 1σ of any track's prediction in flight
        self._statustexts_seen = 0
        self._marked: set[str] = set()  # the flight/markers already logged
        self.mission_start_s: float | None = None  # UNIX time of the first plan: the ``mission`` timeline's zero
        self._cleared: set[str] = set()  # corridors whose node's data is in, taken out of the view

    def _time(self, now: float) -> None:
        start = self.mission_start_s
        self.rec.time(now - self.epoch_s, now, now - start if start is not None else None)

    def on_position(self, position_m: np.ndarray, velocity_m_s: np.ndarray, now: float) -> None:
        start = self.mission_start_s
        self.rec.uav_pose(position_m, velocity_m_s, now - self.epoch_s, now, now - start if start is not None else None)
        if self._last_vel is not None:
            dt = now - self._last_vel[0]
            if 0.0 < dt < 1.0:
                self._energy += float(np.linalg.norm(velocity_m_s - self._last_vel[1]))  # ∫|a|dt ≈ Σ|Δv|
        self._last_vel = (now, velocity_m_s.copy())
        self._speed = float(np.linalg.norm(velocity_m_s))
        self._altitude = float(position_m[2])

    def __call__(self, what: str, **v: Any) -> None:
        now = time.time()
        self._time(now)
        if what == "event":
            level = v.get("level", "INFO")
            self.rec.event(v["text"], level)
            log.log(EVENT_LOG_LEVELS.get(level, logging.INFO), "%s", v["text"])
        elif what == "series":
            self.rec.scalar(v["name"], v["value"])
        elif what == "plan":
            self._plan(v["plan"], v["request"])
        elif what == "status":
            self._status(v["loop"], v["now"])
        elif what == "tick" and now >= self._next_series:
            self._next_series = now + SERIES_PERIOD_S
            self._series(v["loop"])

    def _series(self, loop: FlightLoop) -> None:
        self.rec.scalar("speed_m_s", self._speed)
        self.rec.scalar("altitude_m", self._altitude)
        self.rec.scalar("energy", self._energy)
        u = self.mission.uav
        self.rec.scalar("speed_limit_m_s", u.max_speed_m_s)
        self.rec.scalar("altitude_min_m", u.min_alt_m)
        self.rec.scalar("altitude_max_m", u.max_alt_m)
        self.rec.scalar("r_min_bps", self.mission.radio.min_rate_bps)
        for node, remaining in zip(self.mission.nodes, self.ingest.remaining_bits(), strict=True):
            self.rec.scalar(f"remaining_bits/{node.id}", remaining)
            self.rec.scalar(f"rate_bps/{node.id}", self.ingest.rate_bps[node.id])
            if remaining <= 0 and node.id not in self._cleared:  # its data is in: its corridor no longer matters
                self._cleared.add(node.id)
                self.rec.clear(f"world/corridor/{node.id}")
        for key, position in self.ingest.last_report_m.items():
            color = (255, 235, 59) if key.startswith("node") else (255, 138, 101)  # reports: lighter than truth
            self.rec.points(f"world/reports/{key}", position, color, radius=4.0)
        for key, track in self.ingest.tracks.items():
            self.rec.points(f"world/tracks/{key}", track.position_m, (255, 255, 255), radius=2.0)
            # the prediction's horizontal 1σ now (m): it grows while no report comes (an outage)
            cov = TrackPrediction(track, self.ingest.tracker).covariance_m2(np.array([time.time()]))[0, :2, :2]
            sigma_m = float(np.sqrt(np.linalg.eigvalsh(cov).max()))
            self.rec.scalar(f"track_sigma_m/{key}", sigma_m)
            if loop.stats.mission_start_s is not None:
                self.track_sigma_peak_m = max(self.track_sigma_peak_m, sigma_m)
        rejected = self.ingest.counters.rejected_total
        self.rec.scalar("rejected_reports", rejected)
        if rejected > self._rejected_logged:
            kinds = ", ".join(f"{k} {v}" for k, v in sorted(self.ingest.counters.rejected.items()))
            self.rec.event(f"rejected {rejected - self._rejected_logged} reports (so far: {kinds})", "WARN")
            self._rejected_logged = rejected
        t = loop.link.telemetry
        mode = (t.custom_mode, t.armed)
        if mode != self._mode and t.heartbeat_s > 0:
            self.rec.event(f"autopilot mode {t.mode_name}, {'armed' if t.armed else 'disarmed'}")
            self._mode = mode
        for text in t.statustexts[self._statustexts_seen :]:
            self.rec.event(f"autopilot: {text}", "WARN" if "ailsafe" in text else "INFO")
        self._statustexts_seen = len(t.statustexts)

    def _plan(self, plan: Any, req: Any) -> None:
        traj = plan.trajectory
        self.rec.line("world/plan", traj.position_m, PLAN_COLOR)
        self.rec.line("world/initial_path", plan.initial_path_m, (160, 160, 160))
        t = req.t0_s + traj.t_s[:: max(1, traj.slots // 50)]
        nodes, jams = req.node_positions_m(t), req.jammer_positions_m(t)
        for i, node in enumerate(self.mission.nodes):
            self.rec.line(f"world/predictions/node/{node.id}", nodes[:, i, :], node_color(i))
        for j, jam in enumerate(self.mission.jammers):
            self.rec.line(f"world/predictions/jammer/{jam.id}", jams[:, j, :], JAMMER_COLOR)
        altitude = float(traj.position_m[0, 2])
        for i, node in enumerate(self.mission.nodes):
            if req.remaining_bits[i] > 0 and node.id not in self._cleared:
                self.rec.corridor(node.id, boundary_at_altitude(req, i, altitude, req.t0_s))
        self.publish(bus.uav_key(self.mission.name, UAV_ID, "plan"), plan.to_json(self.mission))

    def mark(self, text: str, wall_s: float | None) -> None:
        if wall_s is not None and text not in self._marked:
            self._marked.add(text)
            if text == "mission start":
                self.mission_start_s = wall_s
            start = self.mission_start_s
            self.rec.marker(text, wall_s, wall_s - self.epoch_s, wall_s - start if start is not None else None)
            if text == "mission complete":  # what guided the flight is stale now
                for entity in ("world/plan", "world/initial_path", "world/corridor", "world/predictions"):
                    self.rec.clear(entity)

    def _status(self, loop: FlightLoop, now: float) -> None:
        self.mark("mission start", loop.stats.mission_start_s)
        self.mark("mission complete", loop.stats.completed_s)
        if self.journal is not None:
            self.journal.progress(now, loop.stats.mission_start_s, dict(self.ingest.bits_received), loop.phase.value)
        t = loop.link.telemetry
        status = {
            "stamp_s": now,
            "phase": loop.phase.value,
            "mode": t.mode_name,
            "armed": t.armed,
            "mission_time_s": loop.mission_time(now),
            "remaining_bits": {
                n.id: float(b) for n, b in zip(self.mission.nodes, self.ingest.remaining_bits(), strict=True)
            },
            "position_m": t.position_m.tolist() if t.position_m is not None else None,
            "replans": loop.stats.replans,
            "rejected_reports": self.ingest.counters.rejected_total,
        }
        self.publish(bus.uav_key(self.mission.name, UAV_ID, "status"), status)


def run(
    mission: Mission,
    mavlink_url: str,
    zenoh_config: str | None,
    out_dir: Path,
    planner_name: str,
    stop: threading.Event,
    recording_id: str | None = None,
    epoch_s: float | None = None,
    time_limit_s: float = 600.0,
    link_wait_s: float = 30.0,
    autopilot: AutopilotKind | None = None,
    resume: bool = False,
    faults: tuple[FaultSpec, ...] = (),
    signing_key: SigningKey | None = None,
    recording_min_free_mb: float = MIN_FREE_BYTES / 2**20,
) -> tuple[ExitReason, dict]:
    """Fly the mission; returns the exit reason and the loop's summary (also written to out_dir).

    Before flying, waits up to ``link_wait_s`` for the autopilot (recognised from
    its HEARTBEAT unless ``autopilot`` says) and applies the mission's limit policy
    (:mod:`companion.flight.limits`; raises :class:`LimitsRefused`); after the
    loop, restores any parameter it changed. Progress goes to ``out_dir``'s
    journal; with ``resume`` a restarted companion reads it first (raises
    :class:`JournalError`), attaches to a vehicle still in the air and carries on.
    ``faults``: planner faults to inject (``planner-error``, ``planner-stall``).
    """
    import zenoh

    # the setpoint thread waits for the interpreter's lock while the loop and the planner run Python: switch
    # every 1 ms rather than 5 so its wait stays short (companion.flight.stream)
    sys.setswitchinterval(min(sys.getswitchinterval(), 0.001))
    out_dir.mkdir(parents=True, exist_ok=True)
    journal_path = out_dir / journal.FILE_NAME
    resumed: journal.JournalState | None = None
    if resume:
        resumed = journal.read(journal_path)
        if resumed.ended is not None:
            raise journal.JournalError(
                f"{journal_path}: the mission already ended ({resumed.ended}); nothing to resume"
            )
        if resumed.mission not in (None, mission.name):
            raise journal.JournalError(
                f"{journal_path}: a journal of mission {resumed.mission!r}, not {mission.name!r}"
            )
    elif journal_path.exists():
        journal_path.unlink()  # a new flight into this directory: a new journal
    epoch = epoch_s if epoch_s is not None else time.time()
    rrd = out_dir / ("companion.resumed.rrd" if resume else "companion.rrd")
    recorder = Recorder(rrd, recording_id or str(uuid.uuid4()), min_free_bytes=int(recording_min_free_mb * 2**20))
    writer = journal.Journal(journal_path)
    link = VehicleLink(mavlink_url, mission, autopilot=autopilot, signing_key=signing_key)
    session = None
    inbox = Inbox(mission.name)
    recorder.open()
    writer.open()
    try:
        recorder.mission(mission)
        source = Path(mission.source)
        if source.is_file():
            recorder.document("mission/file", source.read_text(encoding="utf-8"))
        settings = {"planner": planner_name, "node_power_mw": [n.power_mw for n in mission.nodes], "epoch_s": epoch}
        recorder.document("flight/settings", json.dumps(settings))
        link.open()
        session = zenoh.open(bus.config(bus.Role.HUB, zenoh_config))
        inbox.subscribe(session)
        publishers: dict[str, Any] = {}

        def publish(key: str, payload: dict) -> None:
            if key not in publishers:
                publishers[key] = session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON)
            try:
                publishers[key].put(bus.encode(payload))
            except ValueError:  # NaN in a payload: not sent
                log.debug("payload for %s not encodable", key)

        try:
            prepared = limits.prepare(link, mission, time.time, time.sleep, timeout_s=link_wait_s)
        except limits.NoAutopilot as exc:
            log.error("%s", exc)
            summary = {"mission": mission.name, "planner": planner_name, "exit": ExitReason.LINK_LOST.value}
            summary["completed"] = False
            (out_dir / "companion.json").write_text(json.dumps(summary, indent=1) + "\n")
            return ExitReason.LINK_LOST, summary
        if resumed is not None:  # the values before the first companion changed them, not the ones found now
            prepared = replace(prepared, restore={**prepared.restore, **resumed.restore})
            prepared.notes.append(
                f"resumed from {journal_path}: {resumed.records} records ({resumed.skipped} unreadable), "
                f"mission started at {resumed.mission_start_wall_s}, bits so far {resumed.bits_received}"
            )
        writer.prepared(mission.name, prepared.restore)
        for note in prepared.notes:
            recorder.event(note)
        mission = prepared.mission
        ingest = Ingest(mission)
        if resumed is not None:
            for node, bits in resumed.bits_received.items():
                if node in ingest.bits_received:
                    ingest.bits_received[node] = max(ingest.bits_received[node], bits)
        sink = Sink(mission, recorder, ingest, publish, epoch, writer)
        link.on_position = sink.on_position
        holder: list[FlightLoop] = []
        planner = make_planner(planner_name, mission)
        faulty = None
        if any(f.kind in PLANNER_FAULTS for f in faults):
            faulty = FaultyPlanner(planner, faults, lambda: holder[0].stats.mission_start_s if holder else None)
        start_s = resumed.mission_start_wall_s if resumed is not None else None
        loop = FlightLoop(
            mission,
            faulty or planner,
            link,
            ingest,
            inbox.drain,
            sink,
            LoopConfig(time_limit_s=time_limit_s, link_wait_s=link_wait_s),
            truth_epoch_s=epoch,
            resume=Resume(start_s) if resumed is not None else None,
        )
        holder.append(loop)
        reason = loop.run(stop)
        sink.mark("mission start", loop.stats.mission_start_s)
        sink.mark("mission complete", loop.stats.completed_s)
        sink.mark(f"exit {reason.value}", time.time())
        writer.end(reason.value)
        unrestored = limits.restore(link, prepared, time.time, time.sleep) if link.connected(time.time()) else []
        assert link.profile is not None
        summary = {
            "mission": mission.name,
            "planner": planner_name,
            "autopilot": link.profile.kind.value,
            "autopilot_limits": {
                "policy": mission.autopilot.limits.value,
                "notes": prepared.notes,
                "planned_max_speed_m_s": mission.uav.max_speed_m_s,
                "planned_max_accel_m_s2": mission.uav.max_accel_m_s2,
                "restored": sorted(set(prepared.restore) - set(unrestored)),
                "not_restored": unrestored,
            },
            **loop.summary(),
            "resumed": resumed is not None,
            "journal": {"file": str(journal_path), "records_written": writer.written}
            | ({"resumed_records": resumed.records, "resumed_skipped": resumed.skipped} if resumed else {}),
            "injected_faults": faulty.injected if faulty is not None else [],
            "track_sigma_peak_m": sink.track_sigma_peak_m,
            "mavlink_signing": signing_key is not None,
            "unsigned_rejected": link.unsigned_rejected,
            "recording_stopped_low_disk": recorder.stopped_low_disk,
        }
        recorder.document("flight/counters", json.dumps(summary, default=str))
        (out_dir / "companion.json").write_text(json.dumps(summary, indent=1) + "\n")
        loop.executor.wait(PLANNER_WAIT_S)
        return reason, summary
    finally:
        writer.close()
        inbox.close()
        if session is not None:
            session.close()
        link.close()
        recorder.close()
