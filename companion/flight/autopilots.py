"""What differs between autopilots, one profile per autopilot (PX4, ArduPilot Copter).

The flight loop speaks in :class:`FlightMode` and asks the link to arm, take
off, hold, land and stream setpoints; the link asks the vehicle's profile how
each is done on that autopilot: mode numbers and how to enter them, whether a
mode must be set before arming, the take-off altitude reference, which
telemetry streams to request, the setpoint type mask, how landing is commanded,
which parameters bound speed, acceleration and tilt (and their units), what the
autopilot does when setpoints stop, and how its parameter values are encoded.

Sources: PX4 ``px4_custom_mode.h``, ``commander`` and ``mc_pos_control`` parameters
(v1.16); ArduCopter ``mode.h``, ``mode_guided.cpp``, ``AC_WPNav`` and
``AC_PosControl`` parameters (4.5). Both verified against the SITL binaries in
``../shared/autopilots``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Protocol, runtime_checkable

from pymavlink.dialects.v20 import common as mavlink

from companion.model.mission import LinkLoss

G_M_S2 = 9.80665


class AutopilotKind(Enum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"


class FlightMode(Enum):
    """The modes the loop distinguishes; every other autopilot mode is OTHER."""

    EXTERNAL = "external"  # PX4 Offboard, ArduPilot Guided: the companion's setpoints fly the vehicle
    HOLD = "hold"  # PX4 Hold (Auto.Loiter), ArduPilot Brake
    TAKEOFF = "takeoff"
    LAND = "land"
    RETURN = "return"
    OTHER = "other"


class Limit(Enum):
    """Which of the mission's limits an autopilot parameter bounds."""

    HORIZONTAL_SPEED = "horizontal speed"
    CLIMB_SPEED = "climb speed"
    DESCENT_SPEED = "descent speed"
    HORIZONTAL_ACCEL = "horizontal acceleration"
    TILT = "tilt"


@dataclass(frozen=True)
class LimitParam:
    """An autopilot parameter that bounds a limit; SI value = raw value × ``scale``."""

    name: str
    limit: Limit
    scale: float = 1.0

    def si(self, raw: float) -> float:
        return raw * self.scale

    def raw(self, si: float) -> float:
        return si / self.scale


@dataclass(frozen=True)
class RequiredParam:
    """A parameter the companion's own loss behaviour depends on (checked or set before flight)."""

    name: str
    value: float
    why: str


@dataclass(frozen=True)
class FenceParams:
    """The autopilot's own geofence and offboard-loss parameters, which can fight a plan (``corridor preflight``).

    The fence acts when ``enable`` (if the autopilot has one) is non-zero and ``action`` is not one of
    ``passive_actions`` (none, warn/report only); ``horizontal_m`` (radius from home) and ``vertical_m`` (height
    above home) are off at 0. ``offboard_loss_s``: how long the setpoint stream may pause before the autopilot
    leaves the external mode."""

    action: str
    passive_actions: frozenset[float]
    horizontal_m: str
    vertical_m: str
    enable: str | None = None
    offboard_loss_s: str | None = None

    def names(self) -> tuple[str, ...]:
        return tuple(
            n for n in (self.enable, self.action, self.horizontal_m, self.vertical_m, self.offboard_loss_s) if n
        )


@runtime_checkable
class AutopilotProfile(Protocol):
    """The plug-in boundary between the loop and an autopilot."""

    kind: AutopilotKind
    #: MAV_AUTOPILOT value in its HEARTBEAT.
    heartbeat_autopilot: int
    #: MAV_CMD_NAV_TAKEOFF param7 is AMSL (PX4) or relative to home (ArduPilot).
    takeoff_amsl: bool
    #: NAV_TAKEOFF params 1–6: NaN ("current", PX4) or 0 (ArduPilot SITL traps on NaN).
    takeoff_unused: float
    #: Setpoints must stream this long before the external mode is accepted.
    prestream_s: float
    #: PARAM_VALUE carries integers bytewise (PX4) or C-cast to float (ArduPilot).
    param_bytewise: bool
    #: MAVLink message ids and rates (Hz) the companion requests with SET_MESSAGE_INTERVAL.
    streams: tuple[tuple[int, float], ...]
    #: SET_POSITION_TARGET_LOCAL_NED frame and type_mask (ArduPilot ignores a group unless all three axes are set).
    setpoint_frame: int
    setpoint_mask: int
    limit_params: tuple[LimitParam, ...]
    #: Its geofence and offboard-loss parameters.
    fence: FenceParams
    #: What the autopilot does when the setpoint stream stops (for logs and docs).
    on_setpoint_loss: str

    def mode(self, custom_mode: int) -> FlightMode: ...

    def set_mode_params(self, mode: FlightMode) -> tuple[float, float, float]:
        """MAV_CMD_DO_SET_MODE params 1–3 that enter ``mode``."""
        ...

    def mode_name(self, custom_mode: int) -> str: ...

    #: Mode to enter before arming (ArduPilot takes off only from Guided), or None.
    arm_in: FlightMode | None
    #: Land by entering the LAND mode (ArduPilot) rather than MAV_CMD_NAV_LAND (PX4).
    land_by_mode: bool

    def required_params(self, link_loss: LinkLoss) -> tuple[RequiredParam, ...]:
        """The parameters the companion's loss behaviour depends on, for the mission's ``link_loss`` action."""
        ...


#: type_mask: position, velocity and acceleration used (all three axes of each); yaw and yaw rate ignored.
MASK_POS_VEL_ACC = 0x0C00
_STREAMS = (
    (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0),
    (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10.0),
    (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0),
    (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 1.0),
)

# PX4 custom_mode: main mode in bits 16–23, sub mode in bits 24–31.
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL = 4, 6, 3
PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_MISSION, PX4_SUB_RTL, PX4_SUB_LAND = 2, 3, 4, 5, 6
_PX4_MODES = {
    (PX4_MAIN_OFFBOARD, 0): FlightMode.EXTERNAL,
    (PX4_MAIN_AUTO, PX4_SUB_LOITER): FlightMode.HOLD,
    (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF): FlightMode.TAKEOFF,
    (PX4_MAIN_AUTO, PX4_SUB_LAND): FlightMode.LAND,
    (PX4_MAIN_AUTO, PX4_SUB_RTL): FlightMode.RETURN,
}
_PX4_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
_PX4_SUB_NAMES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW"}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Px4Profile:
    kind: AutopilotKind = AutopilotKind.PX4
    heartbeat_autopilot: int = mavlink.MAV_AUTOPILOT_PX4
    takeoff_amsl: bool = True
    takeoff_unused: float = math.nan
    prestream_s: float = 1.0
    param_bytewise: bool = True
    streams: tuple[tuple[int, float], ...] = _STREAMS
    setpoint_frame: int = mavlink.MAV_FRAME_LOCAL_NED
    setpoint_mask: int = MASK_POS_VEL_ACC
    limit_params: tuple[LimitParam, ...] = (
        LimitParam("MPC_XY_VEL_MAX", Limit.HORIZONTAL_SPEED),
        LimitParam("MPC_Z_VEL_MAX_UP", Limit.CLIMB_SPEED),
        LimitParam("MPC_Z_VEL_MAX_DN", Limit.DESCENT_SPEED),
        LimitParam("MPC_ACC_HOR_MAX", Limit.HORIZONTAL_ACCEL),
        LimitParam("MPC_TILTMAX_AIR", Limit.TILT),
    )
    # GF_ACTION: 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land
    fence: FenceParams = FenceParams(
        "GF_ACTION", frozenset({0.0, 1.0}), "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST", offboard_loss_s="COM_OF_LOSS_T"
    )
    on_setpoint_loss: str = (
        "leaves Offboard after COM_OF_LOSS_T (1 s) for COM_OBL_RC_ACT (5 Hold, 4 Land, 3 Return, from link_loss)"
    )
    arm_in: FlightMode | None = None
    land_by_mode: bool = False

    def required_params(self, link_loss: LinkLoss) -> tuple[RequiredParam, ...]:
        value = {LinkLoss.HOLD: 5.0, LinkLoss.LAND: 4.0, LinkLoss.RETURN: 3.0}[link_loss]
        return (
            RequiredParam(
                "COM_OBL_RC_ACT",
                value,
                f"on a lost setpoint stream PX4 falls back to Position mode, which without RC it cannot hold; "
                f"{value:g} = {link_loss.value} (autopilot.link_loss)",
            ),
        )

    def mode(self, custom_mode: int) -> FlightMode:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return _PX4_MODES.get((main, sub if main == PX4_MAIN_AUTO else 0), FlightMode.OTHER)

    def set_mode_params(self, mode: FlightMode) -> tuple[float, float, float]:
        main, sub = {
            FlightMode.EXTERNAL: (PX4_MAIN_OFFBOARD, 0),
            FlightMode.HOLD: (PX4_MAIN_AUTO, PX4_SUB_LOITER),
            FlightMode.LAND: (PX4_MAIN_AUTO, PX4_SUB_LAND),
            FlightMode.RETURN: (PX4_MAIN_AUTO, PX4_SUB_RTL),
            FlightMode.TAKEOFF: (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF),
        }[mode]
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)

    def mode_name(self, custom_mode: int) -> str:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = _PX4_NAMES.get(main, str(main))
        return f"{name}.{_PX4_SUB_NAMES.get(sub, str(sub))}" if main == PX4_MAIN_AUTO else name


# ArduCopter mode numbers (mode.h).
AP_STABILIZE, AP_AUTO, AP_GUIDED, AP_LOITER, AP_RTL, AP_LAND, AP_BRAKE = 0, 3, 4, 5, 6, 9, 17
_AP_MODES = {
    AP_GUIDED: FlightMode.EXTERNAL,
    AP_BRAKE: FlightMode.HOLD,
    AP_LAND: FlightMode.LAND,
    AP_RTL: FlightMode.RETURN,
}
_AP_NAMES = {0: "STABILIZE", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 9: "LAND", 17: "BRAKE"}


@dataclass(frozen=True)
class ArduPilotProfile:
    kind: AutopilotKind = AutopilotKind.ARDUPILOT
    heartbeat_autopilot: int = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    takeoff_amsl: bool = False
    takeoff_unused: float = 0.0
    prestream_s: float = 0.0
    param_bytewise: bool = False
    streams: tuple[tuple[int, float], ...] = _STREAMS
    setpoint_frame: int = mavlink.MAV_FRAME_LOCAL_NED
    setpoint_mask: int = MASK_POS_VEL_ACC
    limit_params: tuple[LimitParam, ...] = (
        LimitParam("WPNAV_SPEED", Limit.HORIZONTAL_SPEED, 0.01),
        LimitParam("WPNAV_SPEED_UP", Limit.CLIMB_SPEED, 0.01),
        LimitParam("WPNAV_SPEED_DN", Limit.DESCENT_SPEED, 0.01),
        LimitParam("WPNAV_ACCEL", Limit.HORIZONTAL_ACCEL, 0.01),
        LimitParam("ANGLE_MAX", Limit.TILT, 0.01),
    )
    # FENCE_ACTION: 0 report only, 1 RTL or land, 2 land, 3 SmartRTL, 4 brake, 5 SmartRTL or land
    fence: FenceParams = FenceParams(
        "FENCE_ACTION", frozenset({0.0}), "FENCE_RADIUS", "FENCE_ALT_MAX", enable="FENCE_ENABLE"
    )
    on_setpoint_loss: str = (
        "stays in Guided; after GUID_TIMEOUT (set to 1 s by the companion) it zeroes the velocity and "
        "acceleration targets and holds the last position target"
    )
    arm_in: FlightMode | None = FlightMode.EXTERNAL
    land_by_mode: bool = True

    def required_params(self, link_loss: LinkLoss) -> tuple[RequiredParam, ...]:
        guided = RequiredParam(
            "GUID_TIMEOUT",
            1.0,
            "on a lost setpoint stream Guided flies the last velocity and acceleration targets for GUID_TIMEOUT "
            "(3 s by default, 75 m at 25 m/s) before holding; 1 s",
        )
        # Land or return: ArduPilot's GCS failsafe, on the companion's own heartbeat (system id 1)
        action = {LinkLoss.HOLD: 0.0, LinkLoss.LAND: 5.0, LinkLoss.RETURN: 1.0}[link_loss]
        gcs = RequiredParam(
            "FS_GCS_ENABLE",
            action,
            f"{action:g}: {'no GCS failsafe, Guided holds' if not action else link_loss.value} "
            "when the companion's heartbeat stops (autopilot.link_loss)",
        )
        if link_loss is LinkLoss.HOLD:
            return (guided, gcs)
        return (guided, gcs, RequiredParam("SYSID_MYGCS", 1.0, "the GCS failsafe watches the companion's system id"))

    def mode(self, custom_mode: int) -> FlightMode:
        return _AP_MODES.get(custom_mode, FlightMode.OTHER)

    def set_mode_params(self, mode: FlightMode) -> tuple[float, float, float]:
        number = {
            FlightMode.EXTERNAL: AP_GUIDED,
            FlightMode.HOLD: AP_BRAKE,
            FlightMode.LAND: AP_LAND,
            FlightMode.RETURN: AP_RTL,
            FlightMode.TAKEOFF: AP_GUIDED,
        }[mode]
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(number), 0.0

    def mode_name(self, custom_mode: int) -> str:
        return _AP_NAMES.get(custom_mode, str(custom_mode))


PROFILES: dict[AutopilotKind, AutopilotProfile] = {
    AutopilotKind.PX4: Px4Profile(),
    AutopilotKind.ARDUPILOT: ArduPilotProfile(),
}


def profile_for_heartbeat(autopilot: int) -> AutopilotProfile | None:
    """The profile for a HEARTBEAT's ``autopilot`` field, or None for one the companion does not fly."""
    for profile in PROFILES.values():
        if profile.heartbeat_autopilot == autopilot:
            return profile
    return None
