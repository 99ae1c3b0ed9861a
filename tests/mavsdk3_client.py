"""A MAVSDK-Python < 4 script (gRPC ``System()`` API, mavsdk_server), as most existing user scripts are written.

Run by tests/test_sim_mavsdk3.py with the Python of a separate environment that has
``mavsdk<4`` (it cannot share one with mavsdk 4). Flies: take-off, go-to, a
mission, body-frame offboard velocity, return to launch; prints one JSON line of
what MAVSDK reported, for the test to check against ground truth.

Usage: python mavsdk3_client.py PORT GRPC_PORT LAT0 LON0 ALT0

PORT is the simulator's MAVLink port, GRPC_PORT a free TCP port for the mavsdk_server this script starts (its
default, 50051, may be taken by another process), LAT0 LON0 ALT0 home's geodetic position.
"""

import asyncio
import json
import math
import sys

from mavsdk import System
from mavsdk.mission import MissionItem, MissionPlan
from mavsdk.offboard import PositionNedYaw, VelocityBodyYawspeed
from mavsdk.telemetry import FlightMode
from mavsdk_util import first  # beside this script; needs only asyncio

M_PER_DEG = 111_319.49


def offset(lat0, lon0, north_m, east_m):
    return lat0 + north_m / M_PER_DEG, lon0 + east_m / (M_PER_DEG * math.cos(math.radians(lat0)))


async def main(port, grpc_port, lat0, lon0, alt0):
    out = {}
    drone = System(port=grpc_port)
    await drone.connect(system_address=f"udpin://127.0.0.1:{port}")
    await first(drone.core.connection_state(), lambda s: s.is_connected, 20.0)
    await first(drone.telemetry.health(), lambda h: h.is_global_position_ok and h.is_home_position_ok)
    await drone.action.arm()
    await drone.action.set_takeoff_altitude(15.0)
    await drone.action.takeoff()
    await first(drone.telemetry.position(), lambda p: p.relative_altitude_m > 14.5)
    lat, lon = offset(lat0, lon0, 40.0, 30.0)
    await drone.action.goto_location(lat, lon, alt0 + 25.0, 0.0)
    await first(
        drone.telemetry.position(),
        lambda p: (
            abs(p.relative_altitude_m - 25.0) < 0.5
            and math.hypot((p.latitude_deg - lat) * M_PER_DEG, (p.longitude_deg - lon) * M_PER_DEG * 0.85) < 1.0
        ),
    )
    out["goto_mode"] = str(await first(drone.telemetry.flight_mode(), lambda m: True))
    items = []
    for n, e in ((40.0, -30.0), (0.0, -30.0)):
        la, lo = offset(lat0, lon0, n, e)
        items.append(
            MissionItem(
                la,
                lo,
                20.0,
                8.0,
                True,
                float("nan"),
                float("nan"),
                MissionItem.CameraAction.NONE,
                float("nan"),
                float("nan"),
                1.0,
                float("nan"),
                float("nan"),
                MissionItem.VehicleAction.NONE,
            )
        )
    await drone.mission.upload_mission(MissionPlan(items))
    out["downloaded"] = len((await drone.mission.download_mission()).mission_items)
    await drone.mission.start_mission()
    await first(drone.mission.mission_progress(), lambda p: p.current == p.total, 90.0)
    out["mission_finished"] = await drone.mission.is_mission_finished()
    await drone.offboard.set_position_ned(PositionNedYaw(0.0, -30.0, -20.0, 0.0))
    await drone.offboard.start()
    await asyncio.sleep(2.0)
    await drone.offboard.set_velocity_body(VelocityBodyYawspeed(4.0, 0.0, 0.0, 0.0))  # facing north: forward = north
    await asyncio.sleep(4.0)
    await drone.offboard.stop()
    await drone.action.return_to_launch()
    out["rtl_mode"] = str(await first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.RETURN_TO_LAUNCH, 5.0))
    await first(drone.telemetry.in_air(), lambda a: not a, 120.0)
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    asyncio.run(main(int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])))
