"""``corridor world``: the simulator's world around an external autopilot.

Node and jammer truth, their Zenoh reports (noise, dropout) and the Rician
radio, as the built-in simulator runs them (:class:`sim.world.feed.WorldFeed`), with
the vehicle's position taken from an autopilot's MAVLink telemetry
(GLOBAL_POSITION_INT, converted to the mission's ENU frame by
:mod:`companion.model.frames`): ArduPilot SITL's second port, PX4's
ground-station link, or a real vehicle's telemetry on a hardware-in-the-loop
bench. Between telemetry samples the position is carried forward with the
reported velocity (at most 0.2 s). The world's clock starts when the vehicle
first reports armed (before that nodes and jammers stay at their initial
positions and no radio slot runs), so its mission is the same whatever the
autopilot's boot time.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.flight.autopilots import profile_for_heartbeat
from companion.model import bus, frames
from companion.model.mission import Mission
from sim.world.feed import VehicleSample, WorldFeed, follow_companion, open_recorder, zenoh_publish

log = logging.getLogger(__name__)

#: The world listens like a ground station (system 255), on its own component.
SYSTEM_ID, COMPONENT_ID = 255, 158
POSITION_HZ = 50.0
EXTRAPOLATE_MAX_S = 0.2
STEP_S = 0.005


class TelemetryTap:
    """The vehicle's position and mode from an autopilot's telemetry (opened in :meth:`open`)."""

    def __init__(self, url: str, mission: Mission) -> None:
        self.url, self.mission = url, mission
        self.conn: Any = None
        self.position_m: np.ndarray | None = None
        self.velocity_m_s = np.zeros(3)
        self.stamp_s = -math.inf
        self.armed = False
        self.mode = "?"
        self.samples = 0
        self.bad = 0
        self._profile: Any = None
        self._next_request = -math.inf
        self._next_heartbeat = -math.inf

    def open(self, stop: threading.Event, timeout_s: float = 120.0) -> None:
        """Open the connection, retrying a TCP port that is not open yet (ArduPilot opens SERIAL1 late)."""
        deadline = time.monotonic() + timeout_s
        while not stop.is_set():
            try:
                self.conn = mavutil.mavlink_connection(
                    self.url, source_system=SYSTEM_ID, source_component=COMPONENT_ID, autoreconnect=True
                )
                return
            except OSError as exc:
                if time.monotonic() >= deadline:
                    raise ConnectionError(f"cannot open the vehicle's telemetry {self.url}: {exc}") from None
                time.sleep(0.5)

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()

    def poll(self, now_s: float) -> None:
        for _ in range(500):
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError, TypeError, IndexError, KeyError, mavlink.MAVError):
                self.bad += 1
                continue
            if msg is None:
                break
            try:
                self._handle(msg, now_s)
            except (ValueError, TypeError, AttributeError, OverflowError):
                self.bad += 1
        if now_s >= self._next_heartbeat:  # PX4's UDP links answer the address that last wrote to them
            self._next_heartbeat = now_s + 1.0
            self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        if now_s - self.stamp_s > 1.0 and now_s >= self._next_request and self._profile is not None:
            self._next_request = now_s + 2.0
            self.conn.mav.command_long_send(
                self.conn.target_system or 1,
                mavlink.MAV_COMP_ID_AUTOPILOT1,
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                0,
                mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                1e6 / POSITION_HZ,
                0,
                0,
                0,
                0,
                0,
            )

    def _handle(self, msg: Any, now_s: float) -> None:
        kind = msg.get_type()
        if msg.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1:
            return
        if kind == "HEARTBEAT":
            profile = profile_for_heartbeat(msg.autopilot)
            if profile is None:
                return
            self._profile = profile
            self.conn.target_system = msg.get_srcSystem()
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.mode = profile.mode_name(int(msg.custom_mode))
        elif kind == "GLOBAL_POSITION_INT":
            if msg.lat == 0 and msg.lon == 0:
                return  # no position yet
            p = frames.geodetic_to_enu(self.mission.origin, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            v = frames.ned_to_enu((msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01))
            if np.all(np.isfinite(p)) and np.all(np.isfinite(v)):
                self.position_m, self.velocity_m_s, self.stamp_s = p, v, now_s
                self.samples += 1

    def sample(self, now_s: float) -> VehicleSample | None:
        if self.position_m is None:
            return None
        dt = min(max(now_s - self.stamp_s, 0.0), EXTRAPOLATE_MAX_S)
        return VehicleSample(self.position_m + self.velocity_m_s * dt, self.velocity_m_s, self.armed, self.mode)


class ExternalWorld:
    """The world on the wall clock around the vehicle behind ``vehicle_url``."""

    def __init__(
        self,
        mission: Mission,
        vehicle_url: str,
        zenoh_config: str | None = None,
        truth_out: str | Path | None = None,
        rerun_out: str | Path | None = None,
        recording_id: str | None = None,
        epoch_s: float | None = None,
    ) -> None:
        self.mission = mission
        self.vehicle_url = vehicle_url
        self.zenoh_config = zenoh_config
        self.truth_out = Path(truth_out) if truth_out else None
        self.rerun_out = Path(rerun_out) if rerun_out else None
        self.recording_id, self.epoch_s = recording_id, epoch_s
        self.feed: WorldFeed | None = None

    def run(self, stop: threading.Event) -> None:
        import zenoh

        tap = TelemetryTap(self.vehicle_url, self.mission)
        tap.open(stop)
        if tap.conn is None:
            return
        session = zenoh.open(bus.config(bus.Role.PEER, self.zenoh_config))
        publish = zenoh_publish(session)
        recorder = open_recorder(self.rerun_out, self.recording_id, self.mission)
        feed = self.feed = WorldFeed(
            self.mission, publish, recorder, self.epoch_s, keep_truth=self.truth_out is not None
        )
        follow_companion(session, feed)
        log.info("world up: vehicle telemetry on %s", self.vehicle_url)
        world_t0: float | None = None
        waiting_logged = False
        try:
            while not stop.is_set():
                now = time.monotonic()
                tap.poll(now)
                if world_t0 is None:
                    if tap.armed and tap.position_m is not None:
                        world_t0 = now
                        log.info("vehicle armed: world clock started")
                    elif not waiting_logged and tap.position_m is not None:
                        waiting_logged = True
                        log.info("vehicle position received; the world starts when it arms")
                if world_t0 is not None:
                    sample = tap.sample(now)
                    if sample is not None:
                        feed.advance(now - world_t0, sample)
                time.sleep(STEP_S)
        finally:
            tap.close()
            session.close()
            if recorder is not None:
                recorder.close()
            if self.truth_out is not None:
                feed.write_truth(self.truth_out)
            log.info("world stopped: %d telemetry samples, %d bad messages", tap.samples, tap.bad)
