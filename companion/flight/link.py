"""The companion's MAVLink link to the autopilot (pymavlink, MAVLink 2).

A thin adapter: non-blocking :meth:`VehicleLink.poll` keeps the latest
telemetry (converted to the mission's ENU frame through :mod:`companion.model.frames`),
commands are sent and their acks collected by command id, setpoints go out as
SET_POSITION_TARGET_LOCAL_NED. The link is opened by :meth:`open`, never in the
constructor. Works with any pymavlink URL (udpin/udpout/tcp/serial with baud),
so the same process flies the simulator or a real PX4.
"""

from __future__ import annotations

import logging
import math
import os
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.flight.autopilots import (
    PROFILES,
    AutopilotKind,
    AutopilotProfile,
    FlightMode,
    profile_for_heartbeat,
)
from companion.model import frames, signing
from companion.model.mission import Mission
from companion.model.signing import SigningKey

log = logging.getLogger(__name__)

DEFAULT_URL = "udpin:0.0.0.0:14540"
#: The companion's own ids: the vehicle's system, the onboard-computer component.
SYSTEM_ID, COMPONENT_ID = 1, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
#: Re-request streams and home this often while they are missing or stale.
STREAM_RETRY_S = 2.0


class ParamError(RuntimeError):
    """A parameter could not be read or set (named in the message)."""


@dataclass
class Telemetry:
    """Latest autopilot state, in the mission's ENU frame."""

    position_m: np.ndarray | None = None
    velocity_m_s: np.ndarray | None = None
    position_stamp_s: float = -math.inf
    heartbeat_s: float = -math.inf
    armed: bool = False
    custom_mode: int = 0
    mode: FlightMode = FlightMode.OTHER
    mode_name: str = "?"
    landed: int = 0  # MAV_LANDED_STATE, 0 unknown
    home_received: bool = False
    position_samples: int = 0
    statustexts: list[str] = field(default_factory=list)

    @property
    def in_offboard(self) -> bool:
        return self.mode is FlightMode.EXTERNAL

    @property
    def in_hold(self) -> bool:
        return self.mode is FlightMode.HOLD

    @property
    def on_ground(self) -> bool:
        return self.landed == mavlink.MAV_LANDED_STATE_ON_GROUND


class VehicleLink:
    """The MAVLink link to one autopilot, flown through that autopilot's profile.

    ``autopilot`` forces a profile; otherwise it is recognised from the first
    autopilot HEARTBEAT (MAV_AUTOPILOT_PX4 or MAV_AUTOPILOT_ARDUPILOTMEGA).
    """

    def __init__(
        self,
        url: str,
        mission: Mission,
        system_id: int = SYSTEM_ID,
        component_id: int = COMPONENT_ID,
        autopilot: AutopilotKind | None = None,
        signing_key: SigningKey | None = None,
    ) -> None:
        if (system_id, component_id) in ((245, 190), (255, 190), (1, 1)):
            raise ValueError(f"MAVLink ids {system_id}/{component_id} are reserved for a GCS or the autopilot")
        self.url = url
        self.mission = mission
        self.system_id, self.component_id = system_id, component_id
        self.profile: AutopilotProfile | None = PROFILES[autopilot] if autopilot else None
        self._forced = autopilot is not None
        self.conn: Any = None
        self.target_system = 1
        self.telemetry = Telemetry()
        self.acks: dict[int, int] = {}
        self.params: dict[str, float] = {}  # decoded PARAM_VALUEs by name
        self.param_types: dict[str, int] = {}  # their MAV_PARAM_TYPE
        self.offset_m = np.zeros(3)  # mission ENU minus the autopilot's local ENU
        self.home_m: np.ndarray | None = None  # the autopilot's home in the mission's ENU frame
        self.setpoints_sent = 0
        self.bad_messages = 0
        self.foreign_heartbeats = 0
        self._next_streams = -math.inf
        self.on_position: Any = None  # called with (position_m, velocity_m_s, now_s) on every sample
        self.on_message: Any = None  # called with (msg, now_s) on every message received (corridor preflight)
        self.signing_key = signing_key  # MAVLink 2 signing: sign all, accept only signed messages
        self.unsigned_rejected = 0
        self._next_persist = -math.inf
        # the flight loop's setpoint thread sends beside the loop (heartbeats, commands): one message at a time,
        # or two writers would interleave pymavlink's sequence numbers and signing timestamps
        self.send_lock = threading.Lock()

    def open(self, timeout_s: float = 30.0) -> None:
        """Open the connection; a TCP server that is not listening yet is retried for ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.conn = mavutil.mavlink_connection(
                    self.url,
                    source_system=self.system_id,
                    source_component=self.component_id,
                    dialect="common",
                    autoreconnect=True,
                )
                if self.signing_key is not None:
                    signing.setup(self.conn, self.signing_key, time.time(), link_id=1)
                return
            except OSError as exc:
                if time.monotonic() >= deadline:
                    raise ConnectionError(f"cannot open MAVLink {self.url}: {exc}") from None
                time.sleep(0.5)

    def close(self) -> None:
        if self.conn is not None:
            if self.signing_key is not None:
                signing.persist_timestamp(self.signing_key, self.conn)
            self.conn.close()
            self.conn = None

    # -------------------------------------------------------------- receiving
    def poll(self, now_s: float, limit: int = 5000) -> None:
        """Read every waiting message (non-blocking); bad ones are counted and dropped."""
        for _ in range(limit):
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError, TypeError, IndexError, KeyError, mavlink.MAVError) as exc:
                self.bad_messages += 1
                log.debug("MAVLink receive error: %s", exc)
                continue
            if msg is None:
                break
            try:
                if self.on_message is not None:
                    self.on_message(msg, now_s)
                self._handle(msg, now_s)
            except (ValueError, TypeError, AttributeError, OverflowError) as exc:
                self.bad_messages += 1
                log.debug("dropped malformed %s: %s", msg.get_type(), exc)
        self._keep_streams(now_s)
        if self.signing_key is not None and now_s >= self._next_persist:
            self._next_persist = now_s + 10.0
            signing.persist_timestamp(self.signing_key, self.conn)

    def _keep_streams(self, now_s: float) -> None:
        """Ask for the telemetry the loop needs while it is missing or stale (after a link outage too)."""
        t = self.telemetry
        if self.profile is None or now_s < self._next_streams or not self.connected(now_s):
            return
        stale = now_s - t.position_stamp_s > STREAM_RETRY_S
        if not stale and t.home_received:
            return
        self._next_streams = now_s + STREAM_RETRY_S
        if stale:
            for msg_id, hz in self.profile.streams:
                self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), 1e6 / hz)
        if not t.home_received:
            self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, float(mavlink.MAVLINK_MSG_ID_HOME_POSITION))

    def _handle(self, msg: Any, now_s: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.bad_messages += 1
            if "signature" in str(getattr(msg, "reason", "")):
                self.unsigned_rejected += 1
                if self.unsigned_rejected in (1, 10, 100, 1000):
                    log.warning("dropped %d unsigned or wrongly signed MAVLink messages", self.unsigned_rejected)
            return
        if msg.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1 and kind != "COMMAND_ACK":
            return
        t = self.telemetry
        if kind == "HEARTBEAT":
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return
            if self.profile is None:
                self.profile = profile_for_heartbeat(msg.autopilot)
                if self.profile is None:
                    self.foreign_heartbeats += 1
                    log.warning("HEARTBEAT from autopilot type %d, which corridor does not fly", msg.autopilot)
                    return
                log.info("autopilot recognised from its HEARTBEAT: %s", self.profile.kind.value)
            elif not self._forced and msg.autopilot != self.profile.heartbeat_autopilot:
                self.foreign_heartbeats += 1
                return
            self.target_system = msg.get_srcSystem()
            t.heartbeat_s = now_s
            t.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            t.custom_mode = int(msg.custom_mode)
            t.mode = self.profile.mode(t.custom_mode)
            t.mode_name = self.profile.mode_name(t.custom_mode)
        elif kind == "LOCAL_POSITION_NED":
            values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if all(math.isfinite(v) for v in values):
                t.position_m = frames.ned_to_enu(values[:3]) + self.offset_m
                t.velocity_m_s = frames.ned_to_enu(values[3:])
                t.position_stamp_s = now_s
                t.position_samples += 1
                if self.on_position is not None:
                    self.on_position(t.position_m, t.velocity_m_s, now_s)
        elif kind == "EXTENDED_SYS_STATE":
            t.landed = msg.landed_state
        elif kind == "HOME_POSITION":
            lat, lon, alt = msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3
            if all(math.isfinite(v) for v in (lat, lon, alt, msg.x, msg.y, msg.z)):
                self.home_m = frames.geodetic_to_enu(self.mission.origin, lat, lon, alt)
                self.offset_m = self.home_m - frames.ned_to_enu((msg.x, msg.y, msg.z))
                t.home_received = True
        elif kind == "COMMAND_ACK":
            if msg.target_system in (0, self.system_id) and msg.target_component in (0, self.component_id):
                self.acks[msg.command] = msg.result
        elif kind == "PARAM_VALUE":
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else str(msg.param_id)
            self.param_types[name] = int(msg.param_type)
            self.params[name] = self._decode_param(float(msg.param_value), int(msg.param_type))
        elif kind == "STATUSTEXT":
            t.statustexts.append(str(msg.text))

    def _decode_param(self, value: float, param_type: int) -> float:
        if self.profile is not None and self.profile.param_bytewise and param_type != mavlink.MAV_PARAM_TYPE_REAL32:
            fmt = {
                mavlink.MAV_PARAM_TYPE_UINT8: "<B3x",
                mavlink.MAV_PARAM_TYPE_INT8: "<b3x",
                mavlink.MAV_PARAM_TYPE_UINT16: "<H2x",
                mavlink.MAV_PARAM_TYPE_INT16: "<h2x",
                mavlink.MAV_PARAM_TYPE_UINT32: "<I",
                mavlink.MAV_PARAM_TYPE_INT32: "<i",
            }.get(param_type, "<i")
            return float(struct.unpack(fmt, struct.pack("<f", value))[0])
        return value

    def _encode_param(self, value: float, param_type: int) -> float:
        if self.profile is not None and self.profile.param_bytewise and param_type != mavlink.MAV_PARAM_TYPE_REAL32:
            return float(struct.unpack("<f", struct.pack("<i", round(value)))[0])
        return value

    def connected(self, now_s: float, timeout_s: float = 3.0) -> bool:
        return now_s - self.telemetry.heartbeat_s <= timeout_s

    # ------------------------------------------------------------- parameters
    def request_param(self, name: str) -> None:
        self.params.pop(name, None)
        with self.send_lock:
            self.conn.mav.param_request_read_send(self.target_system, mavlink.MAV_COMP_ID_AUTOPILOT1, name.encode(), -1)

    def send_param(self, name: str, value: float, param_type: int) -> None:
        """PARAM_SET; the autopilot answers with PARAM_VALUE (its value after the set)."""
        self.params.pop(name, None)
        with self.send_lock:
            self.conn.mav.param_set_send(
                self.target_system,
                mavlink.MAV_COMP_ID_AUTOPILOT1,
                name.encode(),
                self._encode_param(value, param_type),
                param_type,
            )

    # ---------------------------------------------------------------- sending
    def heartbeat(self) -> None:
        with self.send_lock:
            self.conn.mav.heartbeat_send(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
            )

    def command(self, command: int, *params: float) -> None:
        """Send COMMAND_LONG (unused params 0); its ack lands in ``acks[command]``."""
        self.acks.pop(command, None)
        p = [*params] + [0.0] * (7 - len(params))  # ArduPilot SITL traps on NaN where PX4 would ignore it
        with self.send_lock:
            self.conn.mav.command_long_send(self.target_system, mavlink.MAV_COMP_ID_AUTOPILOT1, command, 0, *p)

    def _profile(self) -> AutopilotProfile:
        if self.profile is None:
            raise RuntimeError("no autopilot recognised yet (no HEARTBEAT)")
        return self.profile

    def arm(self) -> None:
        """Arm, entering first the mode the autopilot wants to arm in (ArduPilot: Guided)."""
        p = self._profile()
        if p.arm_in is not None and self.telemetry.mode is not p.arm_in:
            self.set_mode(p.arm_in)
        else:
            self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def takeoff(self, altitude_m: float) -> None:
        """Take off to ``altitude_m`` in the mission's ENU frame (PX4 wants AMSL, ArduPilot above home)."""
        p = self._profile()
        if p.takeoff_amsl:
            param7 = self.mission.origin.alt_m + altitude_m
        else:
            param7 = altitude_m - (float(self.home_m[2]) if self.home_m is not None else 0.0)
        self.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([p.takeoff_unused] * 6), param7)

    def set_mode(self, mode: FlightMode) -> None:
        self.command(mavlink.MAV_CMD_DO_SET_MODE, *self._profile().set_mode_params(mode))

    def hold(self) -> None:
        self.set_mode(FlightMode.HOLD)

    def offboard(self) -> None:
        self.set_mode(FlightMode.EXTERNAL)

    def land(self) -> None:
        if self._profile().land_by_mode:
            self.set_mode(FlightMode.LAND)
        else:
            self.command(mavlink.MAV_CMD_NAV_LAND)

    def setpoint(
        self, position_m: np.ndarray, velocity_m_s: np.ndarray, acceleration_m_s2: np.ndarray, time_boot_ms: int = 0
    ) -> None:
        """Position, velocity and acceleration feed-forward, mission ENU → the autopilot's NED."""
        profile = self._profile()
        p = frames.enu_to_ned(np.asarray(position_m) - self.offset_m)
        v = frames.enu_to_ned(velocity_m_s)
        a = frames.enu_to_ned(acceleration_m_s2)
        with self.send_lock:
            self.conn.mav.set_position_target_local_ned_send(
                time_boot_ms & 0xFFFFFFFF,
                self.target_system,
                mavlink.MAV_COMP_ID_AUTOPILOT1,
                profile.setpoint_frame,
                profile.setpoint_mask,
                *p,
                *v,
                *a,
                0.0,
                0.0,
            )
        self.setpoints_sent += 1
