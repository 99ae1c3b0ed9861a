"""The autopilot on MAVLink 2, as PX4 presents itself to MAVSDK, pymavlink and GCSs.

System 1, component 1. Translates messages into :class:`sim.px4.autopilot.Autopilot`
calls (NED ↔ ENU through :mod:`companion.model.frames` only), acks every command to
its sender, and streams telemetry at PX4-like rates. Bad input is counted,
logged at a bounded rate and dropped; it never raises out of :meth:`handle`.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.model import frames, signing
from companion.model.signing import SigningKey
from sim.px4.autopilot import Autopilot, Mode, Result, Severity
from sim.px4.mission_protocol import MissionProtocol
from sim.px4.vehicle import Setpoint

log = logging.getLogger(__name__)

SYSTEM_ID, COMPONENT_ID = 1, 1
MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4 = 2, 12
MAV_STATE_STANDBY, MAV_STATE_ACTIVE = 3, 4
MODE_FLAG_CUSTOM, MODE_FLAG_AUTO, MODE_FLAG_GUIDED, MODE_FLAG_STABILIZE, MODE_FLAG_ARMED = 1, 4, 8, 16, 128
MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED = 1, 8, 9
# SET_POSITION_TARGET type_mask bits
IGNORE_POS, IGNORE_VEL, IGNORE_ACC = 0x007, 0x038, 0x1C0
FORCE_SET, IGNORE_YAW, IGNORE_YAW_RATE = 0x200, 0x400, 0x800
# SYS_STATUS sensors: gyro, accel, mag, baro, GPS; and the pre-arm check bit MAVSDK reads as "armable"
SENSORS = 0x01 | 0x02 | 0x04 | 0x08 | 0x20
PREARM_CHECK = 0x10000000
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
#: Default stream rates, Hz (PX4's onboard/normal profile ballpark).
DEFAULT_RATES_HZ = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 30.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 30.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 1.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
}
SETPOINT_LIMITS = {"position_m": 1e6, "velocity_m_s": 200.0, "acceleration_m_s2": 100.0}


class Link:
    """One pymavlink connection (udpin/udpout/tcp/serial URL). Opened by :meth:`open`."""

    def __init__(self, url: str, signing_key: SigningKey | None = None) -> None:
        self.url = url
        self.signing_key = signing_key
        self.conn: Any = None

    def open(self) -> None:
        self.conn = mavutil.mavlink_connection(
            self.url, source_system=SYSTEM_ID, source_component=COMPONENT_ID, dialect="common", autoreconnect=True
        )
        self.conn.mav.robust_parsing = True
        if self.signing_key is not None:  # as PX4 and ArduPilot: HEARTBEAT and RADIO_STATUS may come unsigned
            signing.setup(self.conn, self.signing_key, time.time(), signing.AUTOPILOT_UNSIGNED_IDS)

    def poll(self, limit: int = 500) -> list[Any]:
        out = []
        for _ in range(limit):
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError, TypeError, IndexError, KeyError, mavlink.MAVError) as exc:
                log.debug("receive error on %s: %s", self.url, exc)
                continue
            if msg is None:
                break
            out.append(msg)
        return out

    def send(self, msg: Any) -> None:
        try:
            self.conn.mav.send(msg)
        except OSError as exc:  # peer not there yet (udpout before the client listens)
            log.debug("send on %s failed: %s", self.url, exc)

    def close(self) -> None:
        if self.conn is not None:
            if self.signing_key is not None:
                signing.persist_timestamp(self.signing_key, self.conn)
            self.conn.close()
            self.conn = None


@dataclass
class Counters:
    received: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def reject(self, kind: str) -> int:
        self.rejected[kind] = self.rejected.get(kind, 0) + 1
        return self.rejected[kind]


def _finite(*xs: float) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


def _int(x: float, default: int = 0) -> int:
    return int(x) if _finite(x) and abs(x) < 2**31 else default


class MavlinkServer:
    """Messages in, autopilot calls, acks and streams out."""

    def __init__(self, autopilot: Autopilot, links: list[Link]) -> None:
        self.ap = autopilot
        self.links = links
        self.intervals_s = {mid: 1.0 / hz for mid, hz in DEFAULT_RATES_HZ.items()}
        self.next_due: dict[int, float] = {}
        self.counters = Counters()
        self._warned: dict[str, float] = {}
        self._mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self.missions = MissionProtocol(autopilot, self._mav, SYSTEM_ID, COMPONENT_ID)
        self._boot_wall = time.time()

    # -------------------------------------------------------------- receiving
    def poll(self, now_s: float) -> None:
        for link in self.links:
            for msg in link.poll():
                self.handle(link, msg, now_s)
        self.flush_events(now_s)

    def _reject(self, kind: str, text: str, now_s: float) -> None:
        n = self.counters.reject(kind)
        if now_s - self._warned.get(kind, -math.inf) >= 1.0:
            self._warned[kind] = now_s
            log.warning("%s (%d so far)", text, n)
            self.ap.statustexts.append((Severity.WARNING, text[:50]))

    def handle(self, link: Link, msg: Any, now_s: float) -> None:
        """Act on one message. Never raises: a bad message is counted and dropped."""
        self.counters.received += 1
        kind = msg.get_type()
        try:
            if kind == "BAD_DATA":
                unsigned = "signature" in str(getattr(msg, "reason", ""))
                if unsigned:
                    self._reject("unsigned", "dropped an unsigned or wrongly signed message", now_s)
                else:
                    self.counters.reject("bad_data")
            elif kind in ("COMMAND_LONG", "COMMAND_INT"):
                self._command(link, msg, now_s)
            elif kind == "SET_POSITION_TARGET_LOCAL_NED":
                self._setpoint(msg, now_s)
            elif kind == "SET_MODE":
                if msg.target_system == SYSTEM_ID:
                    main, sub = (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF
                    result = self.ap.set_px4_mode(main, sub)
                    self._ack(link, msg, mavlink.MAV_CMD_DO_SET_MODE, result)
            elif kind in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
                self._param(link, msg, kind, now_s)
            elif kind.startswith("MISSION_"):
                self.missions.handle(link, msg, now_s)
            elif kind == "PING":
                if msg.target_system == 0:
                    link.send(
                        self._mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())
                    )
            elif kind == "TIMESYNC":
                if msg.tc1 == 0:
                    link.send(self._mav.timesync_encode(time.time_ns(), msg.ts1))
        except (ValueError, TypeError, OverflowError, AttributeError, KeyError, IndexError, mavlink.MAVError) as exc:
            self._reject(f"malformed {kind}", f"Ignored malformed {kind}: {type(exc).__name__}", now_s)

    def _ack(self, link: Link, msg: Any, command: int, result: Result) -> None:
        link.send(self._mav.command_ack_encode(command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _command(self, link: Link, msg: Any, now_s: float) -> None:
        if msg.target_system not in (0, SYSTEM_ID) or msg.target_component not in (0, COMPONENT_ID):
            return
        cmd = msg.command
        frame = mavlink.MAV_FRAME_GLOBAL
        if msg.get_type() == "COMMAND_LONG":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        else:  # COMMAND_INT: x, y are degrees × 1e7 in global frames
            frame = msg.frame
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z]
        result = Result.UNSUPPORTED
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                result = self.ap.arm()
            elif p[0] == 0.0:
                result = self.ap.disarm(force=p[1] == 21196.0)
            else:
                result = Result.DENIED
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            alt = math.nan
            if _finite(p[6]):  # PX4: param7 is AMSL
                alt = p[6] - self.ap.mission.origin.alt_m - self.ap.home_m[2]
            result = self.ap.takeoff(alt)
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            result = self.ap.land()
        elif cmd == mavlink.MAV_CMD_DO_REPOSITION:
            result = self._reposition(p, frame)
        elif cmd == mavlink.MAV_CMD_MISSION_START:
            result = self.ap.start_mission(_int(p[0]) if _finite(p[0]) and p[0] > 0 else None)
        elif cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = self.ap.return_to_launch()
        elif cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            if _finite(p[0]) and 0 <= p[0] < len(self.ap.mission_items):
                self.ap.mission_current = _int(p[0])
                result = Result.ACCEPTED
            else:
                result = Result.DENIED
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if _finite(p[0], p[1]) and _int(p[0]) & MODE_FLAG_CUSTOM:
                result = self.ap.set_px4_mode(_int(p[1]), _int(p[2]) if _finite(p[2]) else 0)
            else:
                result = Result.DENIED
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid = _int(p[0], -1)
            if mid in DEFAULT_RATES_HZ and _finite(p[1]):
                us = p[1]
                if us < 0:
                    self.intervals_s[mid] = math.inf
                elif us == 0:
                    self.intervals_s[mid] = 1.0 / DEFAULT_RATES_HZ[mid]
                else:
                    self.intervals_s[mid] = max(us * 1e-6, 0.005)
                self.next_due[mid] = now_s
                result = Result.ACCEPTED
            else:
                result = Result.DENIED if mid in DEFAULT_RATES_HZ else Result.UNSUPPORTED
        elif cmd in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_GET_HOME_POSITION):
            mid = mavlink.MAVLINK_MSG_ID_HOME_POSITION if cmd == mavlink.MAV_CMD_GET_HOME_POSITION else _int(p[0], -1)
            reply = self._message(mid, now_s)
            result = Result.ACCEPTED if reply is not None else Result.UNSUPPORTED
            self._ack(link, msg, cmd, result)
            if reply is not None:
                link.send(reply)
            return
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(link, msg, cmd, Result.ACCEPTED)
            link.send(self._message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now_s))
            return
        self._ack(link, msg, cmd, result)

    def _reposition(self, p: list[float], frame: int) -> Result:
        """DO_REPOSITION: lat/lon (NaN: stay), altitude AMSL or relative to home by ``frame`` (NaN: keep)."""
        here = self.ap.state.position_m
        lat0, lon0, alt0 = frames.enu_to_geodetic(self.ap.mission.origin, here)
        lat = p[4] if _finite(p[4]) else lat0
        lon = p[5] if _finite(p[5]) else lon0
        if not _finite(p[6]):
            alt = alt0
        elif frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt = self.ap.mission.origin.alt_m + self.ap.home_m[2] + p[6]
        else:
            alt = p[6]
        if not _finite(lat, lon, alt) or not (-90 <= lat <= 90 and -180 <= lon <= 180):
            return Result.DENIED
        return self.ap.goto(frames.geodetic_to_enu(self.ap.mission.origin, lat, lon, alt))

    def _setpoint(self, msg: Any, now_s: float) -> None:
        if msg.target_system not in (0, SYSTEM_ID):
            return
        body = msg.coordinate_frame in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED)
        if msg.coordinate_frame != MAV_FRAME_LOCAL_NED and not body:
            self._reject("setpoint_frame", f"Setpoint frame {msg.coordinate_frame} unsupported", now_s)
            return
        mask = msg.type_mask
        use_pos, use_vel, use_acc = not mask & IGNORE_POS, not mask & IGNORE_VEL, not mask & IGNORE_ACC
        partial = any(0 < (mask & group) != group for group in (IGNORE_POS, IGNORE_VEL, IGNORE_ACC))
        if mask & FORCE_SET or partial or not (use_pos or use_vel or use_acc):
            self._reject("setpoint_mask", f"Setpoint type_mask 0x{mask:04X} unsupported", now_s)
            return
        pos = np.array([msg.x, msg.y, msg.z]) if use_pos else None
        vel = np.array([msg.vx, msg.vy, msg.vz]) if use_vel else None
        acc = np.array([msg.afx, msg.afy, msg.afz]) if use_acc else None
        yaw = None if mask & IGNORE_YAW else msg.yaw
        yaw_rate = None if mask & IGNORE_YAW_RATE else msg.yaw_rate
        if body:  # PX4: body-frame (forward, right, down) vectors turned by the vehicle's heading
            psi = frames.yaw_enu_to_ned(self.ap.state.yaw_rad)
            turn = np.array([[math.cos(psi), -math.sin(psi), 0.0], [math.sin(psi), math.cos(psi), 0.0], [0, 0, 1.0]])
            if pos is not None:  # BODY_OFFSET_NED / BODY_NED positions are offsets from the vehicle
                pos = frames.enu_to_ned(self.ap.state.position_m) + turn @ pos
            vel = None if vel is None else turn @ vel
            acc = None if acc is None else turn @ acc
        for name, value in (("position_m", pos), ("velocity_m_s", vel), ("acceleration_m_s2", acc)):
            if value is not None and (not np.all(np.isfinite(value)) or np.abs(value).max() > SETPOINT_LIMITS[name]):
                self._reject("setpoint_value", "Setpoint with non-finite or out-of-range values", now_s)
                return
        if yaw_rate is not None and not _finite(yaw_rate):
            yaw_rate = None
        if yaw is not None and not _finite(yaw):
            self._reject("setpoint_value", "Setpoint with non-finite yaw", now_s)
            return
        sp = Setpoint(
            position_m=None if pos is None else frames.ned_to_enu(pos),
            velocity_m_s=None if vel is None else frames.ned_to_enu(vel),
            acceleration_m_s2=None if acc is None else frames.ned_to_enu(acc),
            yaw_rad=None if yaw is None else frames.yaw_ned_to_enu(yaw),
            yaw_rate_rad_s=None if yaw_rate is None else -float(yaw_rate),  # NED yaw rate is clockwise
        )
        self.ap.offboard_setpoint(sp, now_s)

    def _param(self, link: Link, msg: Any, kind: str, now_s: float) -> None:
        if msg.target_system not in (0, SYSTEM_ID):
            return
        names = list(self.ap.params)
        if kind == "PARAM_REQUEST_LIST":
            for i, name in enumerate(names):
                link.send(self._param_value(name, i))
            return
        name = _param_name(msg.param_id)
        if kind == "PARAM_REQUEST_READ":
            if not name and 0 <= msg.param_index < len(names):
                name = names[msg.param_index]
            if name in self.ap.params:
                link.send(self._param_value(name, names.index(name)))
            return
        if name in self.ap.params and self.ap.set_param(name, float(msg.param_value)):
            link.send(self._param_value(name, names.index(name)))
        else:
            self._reject("param_set", f"PARAM_SET {name or '?'} refused", now_s)
            if name in self.ap.params:  # answer with the unchanged value, as PX4 does
                link.send(self._param_value(name, names.index(name)))

    def _param_value(self, name: str, index: int) -> Any:
        return self._mav.param_value_encode(
            name.encode(), self.ap.params[name], mavlink.MAV_PARAM_TYPE_REAL32, len(self.ap.params), index
        )

    # ---------------------------------------------------------------- sending
    def broadcast(self, msg: Any) -> None:
        for link in self.links:
            link.send(msg)

    def flush_events(self, now_s: float) -> None:
        """Heartbeat at once on a mode or arming change; queued STATUSTEXTs."""
        if self.ap.events:
            self.ap.events.clear()
            self.broadcast(self._message(mavlink.MAVLINK_MSG_ID_HEARTBEAT, now_s))
            self.next_due[mavlink.MAVLINK_MSG_ID_HEARTBEAT] = now_s + self.intervals_s[mavlink.MAVLINK_MSG_ID_HEARTBEAT]
        for msg in self.missions.reached():
            self.broadcast(msg)
        self.missions.expire(now_s)
        for severity, text in self.ap.statustexts:
            self.broadcast(self._mav.statustext_encode(int(severity), text.encode()[:50]))
        self.ap.statustexts.clear()

    def stream(self, now_s: float) -> None:
        """Send every stream whose interval has elapsed."""
        for mid, interval in self.intervals_s.items():
            if not math.isfinite(interval):
                continue
            due = self.next_due.get(mid, now_s)
            if now_s + 1e-9 >= due:
                msg = self._message(mid, now_s)
                if msg is not None:
                    self.broadcast(msg)
                self.next_due[mid] = max(due + interval, now_s)

    def _message(self, mid: int, now_s: float) -> Any | None:
        ap, st = self.ap, self.ap.state
        boot_ms = int(now_s * 1000) & 0xFFFFFFFF
        ned = frames.enu_to_ned(st.position_m)
        vel_ned = frames.enu_to_ned(st.velocity_m_s)
        roll, pitch, yaw = st.attitude_ned_rad()
        lat, lon, alt = frames.enu_to_geodetic(ap.mission.origin, st.position_m)
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            base = MODE_FLAG_CUSTOM | MODE_FLAG_STABILIZE | MODE_FLAG_GUIDED
            if ap.mode is not Mode.OFFBOARD:
                base |= MODE_FLAG_AUTO
            if ap.armed:
                base |= MODE_FLAG_ARMED
            status = MAV_STATE_ACTIVE if ap.armed else MAV_STATE_STANDBY
            return self._mav.heartbeat_encode(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base, ap.mode.custom_mode, status)
        if mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return self._mav.local_position_ned_encode(boot_ms, *ned, *vel_ned)
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            return self._mav.attitude_encode(boot_ms, roll, pitch, yaw, 0.0, 0.0, 0.0)
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return self._mav.attitude_quaternion_encode(boot_ms, *frames.euler_to_quaternion(roll, pitch, yaw), 0, 0, 0)
        if mid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            rel = st.position_m[2] - ap.home_m[2]
            hdg = int(math.degrees(yaw) % 360 * 100)
            return self._mav.global_position_int_encode(
                boot_ms,
                int(lat * 1e7),
                int(lon * 1e7),
                int(alt * 1000),
                int(rel * 1000),
                *(int(v * 100) for v in vel_ned),
                hdg,
            )
        if mid == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
            speed = float(np.hypot(vel_ned[0], vel_ned[1]))
            cog = int(math.degrees(math.atan2(vel_ned[1], vel_ned[0])) % 360 * 100) if speed > 0.1 else 0
            return self._mav.gps_raw_int_encode(
                int(now_s * 1e6), 3, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 80, 120, int(speed * 100), cog, 14
            )
        if mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            health = SENSORS | (PREARM_CHECK if ap.battery_fraction > ap.params["BAT_CRIT_THR"] else 0)
            present = SENSORS | PREARM_CHECK
            return self._mav.sys_status_encode(
                present,
                present,
                health,
                200,
                int(ap.battery_voltage_v * 1000),
                int(ap.battery_current_a * 100),
                int(ap.battery_fraction * 100),
                0,
                0,
                0,
                0,
                0,
                0,
            )
        if mid == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
            cells = [int(ap.battery_voltage_v / ap.vehicle.battery_cells * 1000)] * ap.vehicle.battery_cells
            voltages = cells + [65535] * (10 - len(cells))
            used_mah = int(ap.state.energy_used_j / ap.battery_voltage_v / 3.6)
            return self._mav.battery_status_encode(
                0,
                1,
                1,
                32767,
                voltages,
                int(ap.battery_current_a * 100),
                used_mah,
                int(ap.state.energy_used_j / 100),
                int(ap.battery_fraction * 100),
            )
        if mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return self._mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, int(ap.landed_state))
        if mid == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            hlat, hlon, halt = frames.enu_to_geodetic(ap.mission.origin, ap.home_m)
            hned = frames.enu_to_ned(ap.home_m)
            return self._mav.home_position_encode(
                int(hlat * 1e7),
                int(hlon * 1e7),
                int(halt * 1000),
                *hned,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                int(now_s * 1e6),
            )
        if mid == mavlink.MAVLINK_MSG_ID_VFR_HUD:
            return self._mav.vfr_hud_encode(
                float(np.linalg.norm(st.velocity_m_s)),
                float(np.linalg.norm(vel_ned[:2])),
                int(math.degrees(yaw) % 360),
                50 if ap.armed else 0,
                alt,
                -vel_ned[2],
            )
        if mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            sw = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0 release
            return self._mav.autopilot_version_encode(
                CAPABILITIES, sw, sw, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x1234
            )
        if mid == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            return self.missions.current()
        if mid == mavlink.MAVLINK_MSG_ID_PROTOCOL_VERSION:
            return None
        return None


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0].strip()
