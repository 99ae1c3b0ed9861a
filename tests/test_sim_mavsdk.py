"""MAVSDK (4.x, asyncio API), unmodified, flies the simulator like a PX4 SITL."""

from __future__ import annotations

import asyncio
import math
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS
from mavsdk_util import first as _first
from simproc import SimProcess

from companion.model import frames
from companion.model.mission import Mission

pytestmark = pytest.mark.sitl

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

CORNERS = [(40.0, 0.0), (40.0, 40.0), (0.0, 40.0), (0.0, 0.0)]
ALT = 15.0


async def _fly(port: int) -> dict:
    out: dict = {"samples": [], "modes": []}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None
        action, offboard, tel = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
        health = await _first(
            tel.subscribe_health(), lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable
        )
        assert health is not None
        out["home"] = await tel.home()
        out["battery_start"] = (await tel.battery()).remaining_percent
        out["modes"].append(await tel.flight_mode())
        await action.arm()
        out["armed"] = await _first(tel.subscribe_armed(), lambda a: a, 5.0)
        await action.set_takeoff_altitude(ALT)
        await action.takeoff()
        await _first(tel.subscribe_position(), lambda p: p.relative_altitude_m > ALT - 0.5, 30.0)
        await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -ALT, 0.0))
        await offboard.start()
        out["modes"].append(await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5.0))
        out["corners"] = []
        for north, east in CORNERS:
            await offboard.set_position_ned(PositionNedYaw(north, east, -ALT, 0.0))
            end = time.monotonic() + 20.0
            while time.monotonic() < end:
                pv = await tel.position_velocity_ned()
                out["samples"].append(
                    (
                        time.time(),
                        pv.position.north_m,
                        pv.position.east_m,
                        pv.position.down_m,
                        pv.velocity.north_m_s,
                        pv.velocity.east_m_s,
                        pv.velocity.down_m_s,
                    )
                )
                err = math.hypot(pv.position.north_m - north, pv.position.east_m - east)
                speed = math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s)
                if err < 0.3 and speed < 0.3:
                    break
                await asyncio.sleep(0.05)
            await asyncio.sleep(1.0)
            pv = await tel.position_velocity_ned()
            out["corners"].append((pv.position.north_m, pv.position.east_m, pv.position.down_m))
        out["attitude"] = await tel.attitude_euler()
        await offboard.stop()
        out["modes"].append(await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5.0))
        await action.land()
        await _first(tel.subscribe_in_air(), lambda a: not a, 40.0)
        out["disarmed"] = await _first(tel.subscribe_armed(), lambda a: not a, 10.0) is False
        out["battery_end"] = (await tel.battery()).remaining_percent
    return out


def test_mavsdk_square_flight(tmp_path: Path) -> None:
    mission = Mission.from_file(MISSIONS / "reference.toml")
    with SimProcess(MISSIONS / "reference.toml", tmp_path, truth=True) as sim:
        result = asyncio.run(_fly(sim.mavlink_port))
        assert sim.alive()
    truth = sim.truth()
    # every corner reached within 1 m
    for (north, east), got in zip(CORNERS, result["corners"], strict=True):
        assert math.dist((north, east, -ALT), got) < 1.0
    # modes, arming
    assert result["modes"] == [FlightMode.HOLD, FlightMode.OFFBOARD, FlightMode.HOLD]
    assert result["armed"] is True and result["disarmed"] is True
    # home is the spawn point on the ground under start_m
    lat, lon, alt = frames.enu_to_geodetic(mission.origin, (mission.uav.start_m[0], mission.uav.start_m[1], 0.0))
    home = result["home"]
    assert home.latitude_deg == pytest.approx(lat, abs=1e-6) and home.longitude_deg == pytest.approx(lon, abs=1e-6)
    assert home.absolute_altitude_m == pytest.approx(alt, abs=0.05)
    # battery drains
    assert 0.0 < result["battery_end"] < result["battery_start"] <= 100.0
    # hovering at the last corner: level
    assert abs(result["attitude"].roll_deg) < 3.0 and abs(result["attitude"].pitch_deg) < 3.0
    # telemetry matches the simulator's ground truth (interpolated at the sample times)
    wall = np.array([r["wall_s"] for r in truth])
    pos = frames.enu_to_ned(np.array([r["position_m"] for r in truth]))
    vel = frames.enu_to_ned(np.array([r["velocity_m_s"] for r in truth]))
    samples = np.array(result["samples"])
    assert len(samples) > 50
    for col, ref in ((1, pos), (4, vel)):
        for axis in range(3):
            tol = 0.6 if col == 1 else 1.0  # one 30 Hz telemetry period at ~10 m/s, plus the thread hop
            # a sample is the truth of when it was sent, stamped when MAVSDK's thread handed it over: up to
            # 100 ms later on a loaded machine; the best lag in that window must match everywhere
            err = min(
                np.max(np.abs(samples[:, col + axis] - np.interp(samples[:, 0] - lag, wall, ref[:, axis])))
                for lag in np.arange(0.0, 0.101, 0.01)
            )
            assert err < tol
