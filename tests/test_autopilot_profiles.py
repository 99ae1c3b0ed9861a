"""Every autopilot profile against the Protocol, and the limit policy's arithmetic, with known answers."""

from __future__ import annotations

import math
import struct
from dataclasses import replace

import pytest
from conftest import MISSIONS

from companion.flight import limits
from companion.flight.autopilots import (
    PROFILES,
    AutopilotKind,
    AutopilotProfile,
    FlightMode,
    Limit,
    profile_for_heartbeat,
)
from companion.flight.link import VehicleLink
from companion.model.mission import LimitPolicy, LinkLoss, Mission, MissionError

MISSION = Mission.from_file(MISSIONS / "reference.toml")


@pytest.mark.parametrize("kind", list(AutopilotKind))
def test_every_profile_keeps_the_protocol(kind: AutopilotKind) -> None:
    p = PROFILES[kind]
    assert isinstance(p, AutopilotProfile) and p.kind is kind
    assert profile_for_heartbeat(p.heartbeat_autopilot) is p
    # every mode the loop enters decodes back to itself (the custom_mode the autopilot will report)
    for mode in (FlightMode.EXTERNAL, FlightMode.HOLD, FlightMode.LAND, FlightMode.RETURN):
        flags, a, b = p.set_mode_params(mode)
        custom = (int(a) << 16) | (int(b) << 24) if kind is AutopilotKind.PX4 else int(a)
        assert flags == 1.0 and p.mode(custom) is mode, mode
        assert p.mode_name(custom)
    # each limit the planner has is bounded by exactly one parameter per quantity
    assert {lp.limit for lp in p.limit_params} == set(Limit)
    assert all(r.why for loss in LinkLoss for r in p.required_params(loss))
    assert p.on_setpoint_loss


def test_known_modes_and_heartbeats() -> None:
    px4, ap = PROFILES[AutopilotKind.PX4], PROFILES[AutopilotKind.ARDUPILOT]
    assert profile_for_heartbeat(12) is px4 and profile_for_heartbeat(3) is ap and profile_for_heartbeat(8) is None
    assert px4.mode(6 << 16) is FlightMode.EXTERNAL and px4.mode_name((4 << 16) | (3 << 24)) == "AUTO.LOITER"
    assert px4.mode(3 << 16) is FlightMode.OTHER  # POSCTL: what PX4 falls back to without COM_OBL_RC_ACT
    assert ap.mode(4) is FlightMode.EXTERNAL and ap.mode(17) is FlightMode.HOLD and ap.mode(9) is FlightMode.LAND
    assert ap.mode(5) is FlightMode.OTHER and ap.mode_name(4) == "GUIDED"
    assert px4.takeoff_amsl and not ap.takeoff_amsl and ap.arm_in is FlightMode.EXTERNAL and ap.land_by_mode


def test_px4_integer_parameters_decode_bytewise_ardupilot_c_cast() -> None:
    link = VehicleLink("udpin:127.0.0.1:1", MISSION, autopilot=AutopilotKind.PX4)
    raw = struct.unpack("<f", struct.pack("<i", 5))[0]  # 7.0e-45: PX4's COM_OBL_RC_ACT = 5 as it arrives
    assert link._decode_param(raw, 6) == 5.0 and link._decode_param(12.0, 9) == 12.0
    assert link._encode_param(5.0, 6) == raw
    ardu = VehicleLink("udpin:127.0.0.1:1", MISSION, autopilot=AutopilotKind.ARDUPILOT)
    assert ardu._decode_param(3000.0, 4) == 3000.0 and ardu._encode_param(4556.0, 4) == 4556.0


PX4_DEFAULTS = {
    "MPC_XY_VEL_MAX": 12.0,
    "MPC_Z_VEL_MAX_UP": 3.0,
    "MPC_Z_VEL_MAX_DN": 1.5,
    "MPC_ACC_HOR_MAX": 5.0,
    "MPC_TILTMAX_AIR": 45.0,
    "COM_OBL_RC_ACT": 0.0,
}
AP_DEFAULTS = {
    "WPNAV_SPEED": 1000.0,
    "WPNAV_SPEED_UP": 250.0,
    "WPNAV_SPEED_DN": 150.0,
    "WPNAV_ACCEL": 250.0,
    "ANGLE_MAX": 3000.0,
    "GUID_TIMEOUT": 3.0,
}


def test_shortfalls_of_the_defaults_against_the_papers_uav() -> None:
    px4 = limits.assess(PROFILES[AutopilotKind.PX4], PX4_DEFAULTS, MISSION.uav)
    assert [s.name for s in px4] == ["MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN", "MPC_TILTMAX_AIR"]
    assert px4[0].line() == "MPC_XY_VEL_MAX = 12 m/s is below the plan's horizontal speed 25 m/s"
    # tilt for twice the plan's 5 m/s²: atan(10 / 9.80665) = 45.56°
    assert px4[3].needed_si == pytest.approx(math.degrees(math.atan(10.0 / 9.80665)))
    ap = limits.assess(PROFILES[AutopilotKind.ARDUPILOT], AP_DEFAULTS, MISSION.uav)
    assert [s.name for s in ap] == ["WPNAV_SPEED", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN", "WPNAV_ACCEL", "ANGLE_MAX"]
    assert ap[0].value_si == pytest.approx(10.0) and ap[3].value_si == pytest.approx(2.5)  # cm/s, cm/s²
    assert ap[4].value_si == pytest.approx(30.0)  # centidegrees
    assert [r.name for r in limits.wrong_required(PROFILES[AutopilotKind.PX4], PX4_DEFAULTS)] == ["COM_OBL_RC_ACT"]


def test_clamp_plans_within_the_stricter_limits() -> None:
    uav = limits.clamped_uav(PROFILES[AutopilotKind.ARDUPILOT], AP_DEFAULTS, MISSION.uav)
    # the slowest speed limit (descent 1.5 m/s) bounds the one speed the planner has; WPNAV_ACCEL 2.5 m/s²
    assert uav.max_speed_m_s == pytest.approx(1.5) and uav.max_accel_m_s2 == pytest.approx(2.5)
    fast = dict(AP_DEFAULTS, WPNAV_SPEED_UP=2000.0, WPNAV_SPEED_DN=2000.0, WPNAV_ACCEL=1000.0)
    uav = limits.clamped_uav(PROFILES[AutopilotKind.ARDUPILOT], fast, MISSION.uav)
    # tilt 30° allows half of g·tan(30°) = 2.83 m/s² by the same "twice the acceleration" rule
    assert uav.max_speed_m_s == pytest.approx(10.0)
    assert uav.max_accel_m_s2 == pytest.approx(0.5 * 9.80665 * math.tan(math.radians(30.0)))
    # nothing to clamp when the autopilot allows more than the mission asks
    roomy = {k: v * 100 for k, v in PX4_DEFAULTS.items()}
    assert limits.clamped_uav(PROFILES[AutopilotKind.PX4], roomy, MISSION.uav) == MISSION.uav


def test_set_raises_to_what_the_plan_needs_with_headroom() -> None:
    by_name = {p.name: p for p in PROFILES[AutopilotKind.ARDUPILOT].limit_params}
    assert limits.target_raw(by_name["WPNAV_SPEED"], MISSION.uav) == pytest.approx(2750.0)  # 25 m/s × 1.1 in cm/s
    assert limits.target_raw(by_name["WPNAV_ACCEL"], MISSION.uav) == pytest.approx(500.0)


def test_the_policy_is_read_from_the_mission_file(tmp_path) -> None:
    text = (MISSIONS / "reference.toml").read_text()
    assert Mission.from_file(MISSIONS / "reference.toml").autopilot.limits is LimitPolicy.SET
    path = tmp_path / "m.toml"
    path.write_text(text.replace("[planner]", '[autopilot]\nlimits = "clamp"\n\n[planner]'))
    assert Mission.from_file(path).autopilot.limits is LimitPolicy.CLAMP
    path.write_text(text.replace("[planner]", '[autopilot]\nlimits = "ignore"\n\n[planner]'))
    with pytest.raises(MissionError, match=r"m\.toml: autopilot\.limits: expected one of set, clamp, refuse"):
        Mission.from_file(path)
    assert replace(MISSION).autopilot == MISSION.autopilot
