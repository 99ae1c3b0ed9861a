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
from dataclasses import dataclass, field
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.model import frames
from companion.model.mission import Mission

log = logging.getLogger(__name__)

DEFAULT_URL = "udpin:0.0.0.0:14540"
#: The companion's own ids: the vehicle's system, the onboard-computer component.
SYSTEM_ID, COMPONENT_ID = 1, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
#: type_mask: position, velocity and acceleration used; yaw and yaw rate ignored.
MASK_POS_VEL_ACC = 0x0C00
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 4, 6
PX4_SUB_LOITER, PX4_SUB_TAKEOFF, PX4_SUB_LAND = 3, 2, 6


@dataclass
class Telemetry:
    """Latest autopilot state, in the mission's ENU frame."""

    position_m: np.ndarray | None = None
    velocity_m_s: np.ndarray | None = None
    position_stamp_s: float = -math.inf
    heartbeat_s: float = -math.inf
    armed: bool = False
    px4_main: int = 0
    px4_sub: int = 0
    landed: int = 0  # MAV_LANDED_STATE, 0 unknown
    home_received: bool = False
    position_samples: int = 0
    statustexts: list[str] = field(default_factory=list)

    @property
    def in_offboard(self) -> bool:
        return self.px4_main == PX4_MAIN_OFFBOARD

    @property
    def in_hold(self) -> bool:
        return self.px4_main == PX4_MAIN_AUTO and self.px4_sub == PX4_SUB_LOITER

    @property
    def on_ground(self) -> bool:
        return self.landed == mavlink.MAV_LANDED_STATE_ON_GROUND


class VehicleLink:
    def __init__(
        self, url: str, mission: Mission, system_id: int = SYSTEM_ID, component_id: int = COMPONENT_ID
    ) -> None:
        if (system_id, component_id) in ((245, 190), (255, 190), (1, 1)):
            raise ValueError(f"MAVLink ids {system_id}/{component_id} are reserved for a GCS or the autopilot")
        self.url = url
        self.mission = mission
        self.system_id, self.component_id = system_id, component_id
        self.conn: Any = None
        self.target_system = 1
        self.telemetry = Telemetry()
        self.acks: dict[int, int] = {}
        self.offset_m = np.zeros(3)  # mission ENU minus the autopilot's local ENU
        self.setpoints_sent = 0
        self.bad_messages = 0
        self.on_position: Any = None  # called with (position_m, velocity_m_s, now_s) on every sample

    def open(self) -> None:
        self.conn = mavutil.mavlink_connection(
            self.url,
            source_system=self.system_id,
            source_component=self.component_id,
            dialect="common",
            autoreconnect=True,
        )

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    # -------------------------------------------------------------- receiving
    def poll(self, now_s: float, limit: int = 1000) -> None:
        """Read every waiting message (non-blocking); bad ones are counted and dropped."""
        for _ in range(limit):
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError, TypeError, IndexError, KeyError, mavlink.MAVError) as exc:
                self.bad_messages += 1
                log.debug("MAVLink receive error: %s", exc)
                continue
            if msg is None:
                return
            try:
                self._handle(msg, now_s)
            except (ValueError, TypeError, AttributeError, OverflowError) as exc:
                self.bad_messages += 1
                log.debug("dropped malformed %s: %s", msg.get_type(), exc)

    def _handle(self, msg: Any, now_s: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.bad_messages += 1
            return
        if msg.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1 and kind != "COMMAND_ACK":
            return
        t = self.telemetry
        if kind == "HEARTBEAT":
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return
            self.target_system = msg.get_srcSystem()
            t.heartbeat_s = now_s
            t.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            t.px4_main, t.px4_sub = (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF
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
                home_mission = frames.geodetic_to_enu(self.mission.origin, lat, lon, alt)
                self.offset_m = home_mission - frames.ned_to_enu((msg.x, msg.y, msg.z))
                t.home_received = True
        elif kind == "COMMAND_ACK":
            if msg.target_system in (0, self.system_id) and msg.target_component in (0, self.component_id):
                self.acks[msg.command] = msg.result
        elif kind == "STATUSTEXT":
            t.statustexts.append(str(msg.text))

    def connected(self, now_s: float, timeout_s: float = 3.0) -> bool:
        return now_s - self.telemetry.heartbeat_s <= timeout_s

    # ---------------------------------------------------------------- sending
    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
        )

    def command(self, command: int, *params: float) -> None:
        """Send COMMAND_LONG (unused params NaN); its ack lands in ``acks[command]``."""
        self.acks.pop(command, None)
        p = [*params] + [math.nan] * (7 - len(params))
        self.conn.mav.command_long_send(self.target_system, mavlink.MAV_COMP_ID_AUTOPILOT1, command, 0, *p)

    def arm(self) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def takeoff(self, altitude_m: float) -> None:
        """Take off to ``altitude_m`` in the mission's ENU frame (PX4 wants AMSL)."""
        self.command(
            mavlink.MAV_CMD_NAV_TAKEOFF,
            math.nan,
            math.nan,
            math.nan,
            math.nan,
            math.nan,
            math.nan,
            self.mission.origin.alt_m + altitude_m,
        )

    def set_mode(self, main: int, sub: int = 0) -> None:
        self.command(
            mavlink.MAV_CMD_DO_SET_MODE, float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)
        )

    def hold(self) -> None:
        self.set_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER)

    def offboard(self) -> None:
        self.set_mode(PX4_MAIN_OFFBOARD)

    def land(self) -> None:
        self.command(mavlink.MAV_CMD_NAV_LAND)

    def setpoint(
        self, position_m: np.ndarray, velocity_m_s: np.ndarray, acceleration_m_s2: np.ndarray, time_boot_ms: int = 0
    ) -> None:
        """Position, velocity and acceleration feed-forward, mission ENU → the autopilot's NED."""
        p = frames.enu_to_ned(np.asarray(position_m) - self.offset_m)
        v = frames.enu_to_ned(velocity_m_s)
        a = frames.enu_to_ned(acceleration_m_s2)
        self.conn.mav.set_position_target_local_ned_send(
            time_boot_ms & 0xFFFFFFFF,
            self.target_system,
            mavlink.MAV_COMP_ID_AUTOPILOT1,
            mavlink.MAV_FRAME_LOCAL_NED,
            MASK_POS_VEL_ACC,
            *p,
            *v,
            *a,
            0.0,
            0.0,
        )
        self.setpoints_sent += 1
