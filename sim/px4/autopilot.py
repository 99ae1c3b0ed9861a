"""A PX4-flavoured autopilot state machine around the vehicle model.

No I/O and no clock: the MAVLink adapter (:mod:`sim.px4.mavlink_server`) calls the
command methods, feeds offboard setpoints with their arrival time, and calls
:meth:`Autopilot.tick` with the simulation time. Results use MAVLink's
MAV_RESULT values; messages for the operator are queued in ``statustexts``.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from companion.model.mission import Mission
from sim.px4.auto import (
    DO_CHANGE_SPEED,
    NAV_LAND,
    NAV_RETURN_TO_LAUNCH,
    NAV_TAKEOFF,
    NAV_WAYPOINT,
    Geofence,
    MissionItem,
)
from sim.px4.vehicle import (
    ControllerState,
    Limits,
    Setpoint,
    VehicleParams,
    VehicleState,
    control,
    idle,
    power_w,
    step,
)


class Result(enum.IntEnum):
    """MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class Mode(enum.Enum):
    """Flight modes with their PX4 (main, sub) custom mode numbers."""

    HOLD = (4, 3)  # AUTO.LOITER
    TAKEOFF = (4, 2)  # AUTO.TAKEOFF
    LAND = (4, 6)  # AUTO.LAND
    MISSION = (4, 4)  # AUTO.MISSION
    RTL = (4, 5)  # AUTO.RTL
    OFFBOARD = (6, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_px4(cls, main: int, sub: int) -> Mode | None:
        for mode in cls:
            if mode.value[0] == main and (mode is cls.OFFBOARD or mode.value[1] == sub):
                return mode
        return None


class Severity(enum.IntEnum):
    """MAV_SEVERITY."""

    CRITICAL = 2
    WARNING = 4
    NOTICE = 5
    INFO = 6


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


FORCE_DISARM_MAGIC = 21196.0
#: COM_OBL_RC_ACT values the simulator acts on (PX4's numbering); any other holds.
OBL_RETURN, OBL_LAND, OBL_HOLD = 3, 4, 5
#: Parameter defaults (PX4 names where PX4 has one).
DEFAULT_PARAMS = {
    "MIS_TAKEOFF_ALT": 10.0,
    "COM_OF_LOSS_T": 1.0,
    "COM_DISARM_LAND": 2.0,
    "COM_DISARM_PRFLT": 10.0,
    "MPC_TKO_SPEED": 3.0,
    "MPC_LAND_SPEED": 1.0,
    "MPC_LAND_ALT2": 10.0,
    "MPC_Z_V_AUTO_DN": 3.0,
    "MPC_XY_VEL_MAX": 27.5,
    "MPC_ACC_HOR_MAX": 7.0,
    "MPC_Z_VEL_MAX_UP": 27.5,
    "MPC_Z_VEL_MAX_DN": 27.5,
    "MPC_TILTMAX_AIR": 60.0,
    "COM_OBL_RC_ACT": 5.0,  # on a lost offboard stream: 3 return, 4 land, 5 hold (others: hold)
    "BAT_CRIT_THR": 0.07,
    "MPC_XY_CRUISE": 10.0,  # speed of the automatic modes (mission, go-to, return)
    "NAV_ACC_RAD": 2.0,  # a waypoint is reached within this horizontal distance
    "RTL_RETURN_ALT": 30.0,  # return at least this high above home
    "GF_ACTION": 2.0,  # on a geofence breach: 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land
    "GF_PREDICT": 1.0,  # act on where the vehicle would stop braking now, not where it is
    "GF_MAX_HOR_DIST": 0.0,  # breach beyond this horizontal distance from home, m (0: off)
    "GF_MAX_VER_DIST": 0.0,  # breach above this height over home, m (0: off)
}


@dataclass
class Autopilot:
    """The vehicle, its controller and the flight-mode logic (mutable, no I/O)."""

    mission: Mission
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    params: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_PARAMS))

    def __post_init__(self) -> None:
        u = self.mission.uav
        self.params["MPC_XY_VEL_MAX"] = u.max_speed_m_s * 1.1
        self.params["MPC_ACC_HOR_MAX"] = u.max_accel_m_s2 * 1.4
        self.params["MPC_Z_VEL_MAX_UP"] = self.params["MPC_Z_VEL_MAX_DN"] = u.max_speed_m_s * 1.1
        self.state = VehicleState.landed(u.start_m, 0.0)
        self.home_m = self.state.position_m.copy()
        self.ctrl = ControllerState()
        self.mode = Mode.HOLD
        self.armed = False
        self.time_s = 0.0
        self.hold_m = self.home_m.copy()
        self.takeoff_target_z_m = 0.0
        self.offboard_sp: Setpoint | None = None
        self.offboard_stamp_s = -math.inf
        self.ground_since_s: float | None = None
        self.has_flown = False
        self.statustexts: list[tuple[Severity, str]] = []
        self.events: list[str] = []  # mode and arming changes, for the adapter to announce at once
        self.mission_items: list[MissionItem] = []
        self.mission_current = 0
        self.reached: list[int] = []  # mission items reached, for MISSION_ITEM_REACHED
        self.fence = Geofence()
        self.fence_breached = False
        self.cruise_m_s = self.params["MPC_XY_CRUISE"]
        self._rtl_climbed = False

    # ----------------------------------------------------------------- status
    @property
    def in_air(self) -> bool:
        return not self.state.on_ground

    @property
    def landed_state(self) -> LandedState:
        if not self.in_air:
            return LandedState.ON_GROUND
        if self.mode is Mode.TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode is Mode.LAND:
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def battery_fraction(self) -> float:
        return max(0.0, 1.0 - self.state.energy_used_j / (self.vehicle.battery_wh * 3600.0))

    @property
    def battery_voltage_v(self) -> float:
        cells = self.vehicle.battery_cells
        return cells * (3.5 + 0.7 * self.battery_fraction)

    @property
    def battery_current_a(self) -> float:
        return (power_w(self.state, self.vehicle) if self.armed else 2.0) / self.battery_voltage_v

    def offboard_fresh(self, now_s: float) -> bool:
        return now_s - self.offboard_stamp_s <= self.params["COM_OF_LOSS_T"]

    def _say(self, severity: Severity, text: str) -> None:
        self.statustexts.append((severity, text[:50]))

    def _set_mode(self, mode: Mode) -> None:
        if mode is not self.mode:
            self.mode = mode
            self.events.append(f"mode {mode.name}")
        if mode is Mode.HOLD:
            self.hold_m = self.state.position_m.copy()

    # --------------------------------------------------------------- commands
    def arm(self) -> Result:
        if self.armed:
            return Result.ACCEPTED
        if self.in_air:
            return Result.DENIED
        if self.battery_fraction < self.params["BAT_CRIT_THR"]:
            self._say(Severity.CRITICAL, "Arming denied: battery critical")
            return Result.DENIED
        if self.mode is Mode.OFFBOARD and not self.offboard_fresh(self.time_s):
            return Result.TEMPORARILY_REJECTED
        self.armed = True
        self.has_flown = False
        self.ground_since_s = self.time_s
        self.ctrl = ControllerState()
        self.events.append("armed")
        self._say(Severity.INFO, "Armed by external command")
        return Result.ACCEPTED

    def disarm(self, force: bool = False) -> Result:
        if not self.armed:
            return Result.ACCEPTED
        if self.in_air and not force:
            self._say(Severity.WARNING, "Disarming denied: not landed")
            return Result.DENIED
        self.armed = False
        self.events.append("disarmed")
        self._say(Severity.INFO, "Disarmed by external command")
        return Result.ACCEPTED

    def takeoff(self, altitude_m: float = math.nan) -> Result:
        """Climb to ``altitude_m`` above home (NaN: MIS_TAKEOFF_ALT)."""
        if not self.armed:
            self._say(Severity.WARNING, "Takeoff denied: disarmed")
            return Result.TEMPORARILY_REJECTED
        alt = self.params["MIS_TAKEOFF_ALT"] if not math.isfinite(altitude_m) else altitude_m
        if not (0.5 <= alt <= self.mission.uav.max_alt_m):
            return Result.DENIED
        self.takeoff_target_z_m = self.home_m[2] + alt
        self.hold_m = np.array([self.state.position_m[0], self.state.position_m[1], self.takeoff_target_z_m])
        if self.mode is not Mode.TAKEOFF:
            self.mode = Mode.TAKEOFF
            self.events.append("mode TAKEOFF")
            self._say(Severity.INFO, f"Takeoff to {alt:.1f} m above home")
        return Result.ACCEPTED

    def land(self) -> Result:
        if not self.armed:
            return Result.TEMPORARILY_REJECTED
        self._set_mode(Mode.LAND)
        self.hold_m = self.state.position_m.copy()
        return Result.ACCEPTED

    def goto(self, position_m: np.ndarray) -> Result:
        """MAV_CMD_DO_REPOSITION: fly to ``position_m`` (ENU) and hold there (PX4 switches to Hold)."""
        if not self.armed or not self.in_air:
            self._say(Severity.WARNING, "Reposition denied: not flying")
            return Result.TEMPORARILY_REJECTED
        self._set_mode(Mode.HOLD)
        self.hold_m = np.asarray(position_m, dtype=float).copy()
        return Result.ACCEPTED

    def start_mission(self, first: int | None = None) -> Result:
        if not self.mission_items:
            self._say(Severity.WARNING, "Mission rejected: no mission")
            return Result.DENIED
        if not self.armed:
            return Result.TEMPORARILY_REJECTED
        if first is not None:
            self.mission_current = min(max(first, 0), len(self.mission_items) - 1)
        elif self.mission_current >= len(self.mission_items):
            self.mission_current = 0
        self._set_mode(Mode.MISSION)
        return Result.ACCEPTED

    def set_mission(self, items: list[MissionItem]) -> None:
        self.mission_items = list(items)
        self.mission_current = 0

    def return_to_launch(self) -> Result:
        if not self.armed:
            return Result.TEMPORARILY_REJECTED
        self._rtl_climbed = False
        self._set_mode(Mode.RTL)
        return Result.ACCEPTED

    def set_px4_mode(self, main: int, sub: int) -> Result:
        mode = Mode.from_px4(main, sub)
        if mode is None:
            self._say(Severity.WARNING, f"Mode {main}.{sub} not supported")
            return Result.DENIED
        if mode is Mode.OFFBOARD:
            if not self.armed:  # PX4 takes Offboard on the ground as the intended mode; arming then needs a stream
                self._set_mode(mode)
                return Result.ACCEPTED
            if not self.offboard_fresh(self.time_s):
                self._say(Severity.WARNING, "Offboard denied: no setpoint stream")
                return Result.TEMPORARILY_REJECTED
            self._set_mode(mode)
            return Result.ACCEPTED
        if mode is Mode.TAKEOFF:
            return self.takeoff()
        if mode is Mode.LAND:
            return self.land()
        if mode is Mode.MISSION:
            return self.start_mission()
        if mode is Mode.RTL:
            return self.return_to_launch()
        self._set_mode(mode)
        return Result.ACCEPTED

    # ------------------------------------------------------- automatic modes
    def _mission_step(self) -> None:
        """Advance through the mission: fly to each item's position, act on commands, Hold after the last."""
        items = self.mission_items
        while self.mission_current < len(items):
            item = items[self.mission_current]
            if item.command == DO_CHANGE_SPEED:
                if item.param2 > 0:
                    self.cruise_m_s = float(item.param2)
                self._reach(item.seq)
                continue
            if item.command == NAV_RETURN_TO_LAUNCH:
                self._reach(item.seq)
                self.return_to_launch()
                return
            target = item.position_m(self.mission.origin, self.home_m)
            here = self.state.position_m
            if item.command == NAV_TAKEOFF:
                z = self.home_m[2] + item.z if target is None else target[2]
                self.hold_m = np.array([here[0], here[1], z])
                if abs(here[2] - z) < 0.5:
                    self._reach(item.seq)
                    continue
                return
            if target is None:  # an item this simulator does not fly: skip it, as PX4 skips unsupported ones
                self._reach(item.seq)
                continue
            if item.command == NAV_LAND:
                self.hold_m = np.array([target[0], target[1], here[2]])
                if np.hypot(*(here[:2] - target[:2])) < self.params["NAV_ACC_RAD"]:
                    self._reach(item.seq)
                    self.land()
                return
            self.hold_m = target
            if item.command == NAV_WAYPOINT and (
                np.hypot(*(here[:2] - target[:2])) < (item.param2 if item.param2 > 0 else self.params["NAV_ACC_RAD"])
                and abs(here[2] - target[2]) < 1.0
            ):
                self._reach(item.seq)
                continue
            return
        self._say(Severity.INFO, "Mission finished, loitering")
        self._set_mode(Mode.HOLD)

    def _reach(self, seq: int) -> None:
        self.reached.append(seq)
        self.mission_current += 1

    def _rtl_step(self) -> None:
        """Climb to RTL_RETURN_ALT above home if lower, fly home at that height, then land."""
        here, home = self.state.position_m, self.home_m
        z = max(here[2], home[2] + self.params["RTL_RETURN_ALT"]) if not self._rtl_climbed else self.hold_m[2]
        if not self._rtl_climbed:
            self.hold_m = np.array([here[0], here[1], z])
            if abs(here[2] - z) < 1.0:
                self._rtl_climbed = True
                self.hold_m = np.array([home[0], home[1], z])
            return
        self.hold_m = np.array([home[0], home[1], z])
        if np.hypot(*(here[:2] - home[:2])) < self.params["NAV_ACC_RAD"]:
            self._say(Severity.INFO, "RTL: landing at home")
            self.land()
            self.hold_m = np.array([home[0], home[1], here[2]])  # descend onto home, not where RTL got within range

    def _check_fence(self) -> None:
        """GF_ACTION on a breach of the uploaded geofence (once per breach)."""
        max_hor, max_ver = self.params["GF_MAX_HOR_DIST"], self.params["GF_MAX_VER_DIST"]
        if (self.fence.empty and max_hor <= 0 and max_ver <= 0) or not self.in_air:
            return
        p, v = self.state.position_m, self.state.velocity_m_s
        if self.params["GF_PREDICT"] >= 1.0:
            p = p + v * float(np.linalg.norm(v)) / (2.0 * self.params["MPC_ACC_HOR_MAX"])
        from_home = p - self.home_m
        breached = (not self.fence.empty and self.fence.breached(p)) or bool(
            (max_hor > 0 and np.hypot(from_home[0], from_home[1]) > max_hor) or (max_ver > 0 and from_home[2] > max_ver)
        )
        if breached and not self.fence_breached:
            action = int(self.params["GF_ACTION"])
            self._say(Severity.CRITICAL, "Geofence violated")
            if action == 2:
                self._set_mode(Mode.HOLD)
            elif action == 3:
                self.return_to_launch()
            elif action == 4:
                self.disarm(force=True)
            elif action == 5:
                self.land()
        self.fence_breached = breached

    def set_param(self, name: str, value: float) -> bool:
        if name not in self.params or not math.isfinite(value):
            return False
        if name in ("COM_OF_LOSS_T", "MPC_TKO_SPEED", "MPC_LAND_SPEED", "MPC_XY_VEL_MAX", "MPC_ACC_HOR_MAX") and (
            value <= 0.0
        ):
            return False
        self.params[name] = float(value)
        return True

    def offboard_setpoint(self, sp: Setpoint, now_s: float) -> None:
        self.offboard_sp = sp
        self.offboard_stamp_s = now_s

    # ------------------------------------------------------------------- tick
    def _limits(self) -> Limits:
        return Limits(self.params["MPC_XY_VEL_MAX"], self.params["MPC_ACC_HOR_MAX"])

    def tick(self, now_s: float, dt_s: float) -> None:
        """Advance to ``now_s`` by one step of ``dt_s``: failsafes, control, physics."""
        self.time_s = now_s
        if not self.armed:
            self.state = step(self.state, idle(), self.vehicle, dt_s)
            return
        if self.mode is Mode.OFFBOARD and not self.offboard_fresh(now_s):
            action = int(self.params["COM_OBL_RC_ACT"])
            if action == OBL_RETURN:
                self.return_to_launch()
                self._say(Severity.CRITICAL, "Failsafe: offboard lost, returning")
            elif action == OBL_LAND:
                self.land()
                self._say(Severity.CRITICAL, "Failsafe: offboard lost, landing")
            else:
                self._set_mode(Mode.HOLD)
                self._say(Severity.CRITICAL, "Failsafe: offboard lost, holding")
        self._check_fence()
        lim = self._limits()
        if self.mode in (Mode.MISSION, Mode.RTL) or (self.mode is Mode.HOLD and self.in_air):
            lim = Limits(min(self.cruise_m_s, lim.max_speed_m_s), lim.max_accel_m_s2)
        if self.mode is Mode.MISSION:
            self._mission_step()
        if self.mode is Mode.RTL:
            self._rtl_step()
        if self.mode is Mode.OFFBOARD and self.offboard_sp is not None:
            sp = self.offboard_sp
        elif self.mode is Mode.TAKEOFF:
            sp = Setpoint(position_m=self.hold_m)
            lim = Limits(
                lim.max_speed_m_s, lim.max_accel_m_s2, self.params["MPC_TKO_SPEED"], self.params["MPC_LAND_SPEED"]
            )
            if abs(self.state.position_m[2] - self.takeoff_target_z_m) < 0.3:
                self._set_mode(Mode.HOLD)
                self.hold_m = np.array([self.hold_m[0], self.hold_m[1], self.takeoff_target_z_m])
        elif self.mode is Mode.LAND:
            target = np.array([self.hold_m[0], self.hold_m[1], self.state.ground_z_m - 1.0])
            sp = Setpoint(position_m=target)
            height = self.state.position_m[2] - self.state.ground_z_m
            descent = self.params["MPC_Z_V_AUTO_DN" if height > self.params["MPC_LAND_ALT2"] else "MPC_LAND_SPEED"]
            lim = Limits(lim.max_speed_m_s, lim.max_accel_m_s2, self.params["MPC_TKO_SPEED"], descent)
        elif self.mode in (Mode.MISSION, Mode.RTL):
            sp = Setpoint(position_m=self.hold_m)
            if self.mode is Mode.MISSION and self.state.position_m[2] < self.hold_m[2] - 1.0 and not self.in_air:
                lim = Limits(lim.max_speed_m_s, lim.max_accel_m_s2, self.params["MPC_TKO_SPEED"])
        else:
            sp = Setpoint(position_m=self.hold_m)
        if not self.in_air and self.mode in (Mode.HOLD,) and self.hold_m[2] <= self.state.ground_z_m + 0.1:
            command = idle()  # armed on the ground in Hold: spin at idle
        else:
            command, self.ctrl = control(self.state, sp, lim, self.ctrl, self.vehicle, dt_s)
        self.state = step(self.state, command, self.vehicle, dt_s)
        # auto-disarm after landing (COM_DISARM_LAND) or when never taking off (COM_DISARM_PRFLT)
        if self.in_air:
            self.has_flown = True
            self.ground_since_s = None
            return
        if self.ground_since_s is None:
            self.ground_since_s = now_s
        wait = self.params["COM_DISARM_LAND"] if self.has_flown else self.params["COM_DISARM_PRFLT"]
        if self.mode is not Mode.TAKEOFF and now_s - self.ground_since_s >= wait:
            self.armed = False
            self.events.append("disarmed")
            self._say(Severity.INFO, "Landing detected, disarmed" if self.has_flown else "Disarmed: no takeoff")
