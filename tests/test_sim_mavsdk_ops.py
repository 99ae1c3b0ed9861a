"""MAVSDK 4.x (asyncio API), unmodified, uses the simulator's go-to, missions, geofence, return and body-frame offboard.

Each operation is checked on the simulator's ground truth (truth.jsonl), not on
what MAVSDK reports back.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS
from mavsdk_util import first as _first
from simproc import SimProcess

from companion.model import frames
from companion.model.mission import Mission

pytestmark = pytest.mark.sitl

pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.geofence import GeofenceAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission import MissionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw, VelocityBodyYawspeed  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402
from mavsdk.plugins.geofence import Circle, FenceType, GeofenceData, Point, Polygon  # noqa: E402
from mavsdk.plugins.mission import MissionItem, MissionPlan  # noqa: E402

MISSION = Mission.from_file(MISSIONS / "reference.toml")
ALT = 20.0


def geo(north_m: float, east_m: float, up_m: float = 0.0) -> tuple[float, float, float]:
    """(lat, lon, alt AMSL) of a point given north/east/up of home."""
    return frames.enu_to_geodetic(MISSION.origin, (east_m, north_m, up_m))


async def _airborne(port: int):
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    sdk = Mavsdk(cfg)
    await sdk.__aenter__()
    await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = await sdk.first_autopilot(timeout_s=15.0)
    tel = TelemetryAsync(system)
    await _first(tel.subscribe_health(), lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable)
    action = ActionAsync(system)
    await action.arm()
    await action.set_takeoff_altitude(ALT)
    await action.takeoff()
    await _first(tel.subscribe_position(), lambda p: p.relative_altitude_m > ALT - 0.5)
    return sdk, system, action, tel


def _truth_ned(sim: SimProcess) -> tuple[np.ndarray, np.ndarray, list[str]]:
    rows = sim.truth()
    wall = np.array([r["wall_s"] for r in rows])
    ned = frames.enu_to_ned(np.array([r["position_m"] for r in rows]))
    return wall, ned, [r["mode"] for r in rows]


async def _goto_and_return(port: int) -> dict:
    sdk, _system, action, tel = await _airborne(port)
    lat, lon, alt = geo(60.0, -40.0, 30.0)
    await action.goto_location(lat, lon, alt, 0.0)
    await _first(
        tel.subscribe_position(),
        lambda p: math.dist((p.latitude_deg * 1e5, p.longitude_deg * 1e5), (lat * 1e5, lon * 1e5)) < 0.5,
    )
    await asyncio.sleep(3.0)
    mode_after_goto = await tel.flight_mode()
    await action.return_to_launch()
    mode_rtl = await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.RETURN_TO_LAUNCH, 5.0)
    await _first(tel.subscribe_in_air(), lambda a: not a, 120.0)
    await sdk.__aexit__(None, None, None)
    return {"goto_mode": mode_after_goto, "rtl_mode": mode_rtl}


def test_goto_then_return_to_launch(tmp_path: Path) -> None:
    with SimProcess(MISSIONS / "reference.toml", tmp_path, truth=True) as sim:
        out = asyncio.run(_goto_and_return(sim.mavlink_port))
    assert out["goto_mode"] == FlightMode.HOLD and out["rtl_mode"] == FlightMode.RETURN_TO_LAUNCH
    _wall, ned, modes = _truth_ned(sim)
    # it went where it was sent (60 m north, 40 m west, 30 m up) and held there
    d = np.linalg.norm(ned - np.array([60.0, -40.0, -30.0]), axis=1)
    assert d.min() < 1.0
    # then came home and landed there
    assert np.linalg.norm(ned[-1, :2]) < 2.0 and ned[-1, 2] > -0.5
    assert "RTL" in modes and modes[-1] in ("LAND", "RTL", "HOLD")


async def _mission(port: int) -> dict:
    sdk, system, _action, tel = await _airborne(port)
    mission = MissionAsync(system)
    legs = [(50.0, 0.0), (50.0, 50.0), (0.0, 50.0)]
    items = [
        MissionItem(
            latitude_deg=geo(n, e)[0],
            longitude_deg=geo(n, e)[1],
            relative_altitude_m=25.0,
            speed_m_s=8.0,
            is_fly_through=True,
            acceptance_radius_m=1.0,
        )
        for n, e in legs
    ]
    await mission.upload_mission(MissionPlan(items))
    downloaded = await mission.download_mission()
    await mission.start_mission()
    await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.MISSION, 5.0)
    await _first(mission.subscribe_mission_progress(), lambda p: p.current >= 1)
    await mission.pause_mission()  # PX4: Hold where it is
    paused = await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5.0)
    await asyncio.sleep(3.0)
    speed_paused = np.linalg.norm([(await tel.velocity_ned()).north_m_s, (await tel.velocity_ned()).east_m_s])
    await mission.start_mission()  # resumes at the current item
    progress = []
    async for p in mission.subscribe_mission_progress():
        progress.append((p.current, p.total))
        if p.current == p.total:
            break
    finished = await mission.is_mission_finished()
    await mission.clear_mission()
    after_clear = await mission.download_mission()
    await sdk.__aexit__(None, None, None)
    return {
        "down": downloaded,
        "progress": progress,
        "finished": finished,
        "cleared": after_clear,
        "legs": legs,
        "paused": paused,
        "speed_paused": speed_paused,
    }


def test_mission_upload_download_start_progress_clear(tmp_path: Path) -> None:
    with SimProcess(MISSIONS / "reference.toml", tmp_path, truth=True) as sim:
        out = asyncio.run(_mission(sim.mavlink_port))
    got = out["down"].mission_items
    assert len(got) == 3
    for item, (n, e) in zip(got, out["legs"], strict=True):
        lat, lon, _ = geo(n, e)
        assert item.latitude_deg == pytest.approx(lat, abs=1e-6) and item.longitude_deg == pytest.approx(lon, abs=1e-6)
        assert item.relative_altitude_m == pytest.approx(25.0, abs=0.01)
    assert out["finished"] and out["progress"][-1] == (3, 3)
    assert out["paused"] == FlightMode.HOLD and out["speed_paused"] < 0.5  # paused: holding still
    assert not out["cleared"].mission_items
    _wall, ned, modes = _truth_ned(sim)
    assert "MISSION" in modes
    # every waypoint was flown through on ground truth, at 25 m above home
    for n, e in out["legs"]:
        assert np.linalg.norm(ned - np.array([n, e, -25.0]), axis=1).min() < 1.5


async def _geofence(port: int) -> dict:
    sdk, system, _action, tel = await _airborne(port)
    fence = GeofenceAsync(system)
    corners = [(-30.0, -30.0), (-30.0, 30.0), (30.0, 30.0), (30.0, -30.0)]
    polygon = Polygon([Point(*geo(n, e)[:2]) for n, e in corners], FenceType.INCLUSION)
    keep_out = Circle(Point(*geo(200.0, 200.0)[:2]), 20.0, FenceType.EXCLUSION)
    await fence.upload_geofence(GeofenceData([polygon], [keep_out]))
    downloaded = await fence.download_geofence()
    offboard = OffboardAsync(system)
    await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -ALT, 0.0))
    await offboard.start()
    await offboard.set_position_ned(PositionNedYaw(80.0, 0.0, -ALT, 0.0))  # out through the north side
    mode = await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 30.0)
    await asyncio.sleep(4.0)
    await sdk.__aexit__(None, None, None)
    return {"mode": mode, "down": downloaded}


def test_geofence_upload_and_action(tmp_path: Path) -> None:
    with SimProcess(MISSIONS / "reference.toml", tmp_path, truth=True) as sim:
        out = asyncio.run(_geofence(sim.mavlink_port))
    assert out["mode"] == FlightMode.HOLD  # GF_ACTION = 2: Hold
    assert len(out["down"].polygons) == 1 and len(out["down"].polygons[0].points) == 4
    assert len(out["down"].circles) == 1 and out["down"].circles[0].radius == pytest.approx(20.0)
    _wall, ned, modes = _truth_ned(sim)
    # the vehicle was stopped at the fence (GF_PREDICT: on its braking point), far from the 80 m it was sent to
    assert 20.0 < ned[:, 0].max() < 30.0 + 5.0
    assert modes[-1] == "HOLD"


async def _body(port: int) -> dict:
    sdk, system, _action, tel = await _airborne(port)
    offboard = OffboardAsync(system)
    await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -ALT, 90.0))  # face east
    await offboard.start()
    await asyncio.sleep(4.0)
    heading = (await tel.heading()).heading_deg
    await offboard.set_velocity_body(VelocityBodyYawspeed(5.0, 0.0, 0.0, 0.0))  # forward: east
    await asyncio.sleep(5.0)
    await offboard.set_velocity_body(VelocityBodyYawspeed(0.0, -3.0, 0.0, 0.0))  # left: north
    await asyncio.sleep(4.0)
    await offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 30.0))  # turn right, 30°/s
    await asyncio.sleep(3.0)
    heading_after_turn = (await tel.heading()).heading_deg
    await offboard.stop()
    await sdk.__aexit__(None, None, None)
    return {"heading": heading, "heading_after": heading_after_turn}


def test_offboard_velocity_in_the_body_frame(tmp_path: Path) -> None:
    with SimProcess(MISSIONS / "reference.toml", tmp_path, truth=True) as sim:
        out = asyncio.run(_body(sim.mavlink_port))
    assert out["heading"] == pytest.approx(90.0, abs=3.0)
    assert out["heading_after"] == pytest.approx(180.0, abs=15.0)
    rows = sim.truth()
    vel = frames.enu_to_ned(np.array([r["velocity_m_s"] for r in rows]))
    # forward at 5 m/s while facing east: east velocity ≈ 5, north ≈ 0; then left: north ≈ 3
    east_phase = vel[np.abs(vel[:, 1] - 5.0) < 0.3]
    north_phase = vel[np.abs(vel[:, 0] - 3.0) < 0.3]
    assert len(east_phase) > 50 and np.abs(east_phase[:, 0]).max() < 0.6
    assert len(north_phase) > 50 and np.abs(north_phase[:, 1]).max() < 0.6
