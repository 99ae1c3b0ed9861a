"""The one place where frames change: ENU inside, NED at the MAVLink edge.

Local frames share an origin: ENU is (x east, y north, z up); MAVLink's local
NED is (north, east, down). Geodetic ↔ local uses the azimuthal equidistant
projection around the mission's origin (as PX4's ``map_projection``), with the
local origin at the origin's altitude.

Yaw: ENU yaw is measured from east, counter-clockwise; NED yaw from north,
clockwise. ``yaw_ned = π/2 − yaw_enu``.
"""

from __future__ import annotations

import math

import numpy as np

from companion.model.mission import Origin

EARTH_RADIUS_M = 6_371_000.0


def enu_to_ned(v: np.ndarray | tuple[float, ...]) -> np.ndarray:
    """(…, 3) ENU → (…, 3) NED (a position or any vector)."""
    a = np.asarray(v, dtype=float)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def ned_to_enu(v: np.ndarray | tuple[float, ...]) -> np.ndarray:
    """(…, 3) NED → (…, 3) ENU (a position or any vector)."""
    a = np.asarray(v, dtype=float)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    return _wrap(math.pi / 2.0 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    return _wrap(math.pi / 2.0 - yaw_ned_rad)


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def enu_to_geodetic(origin: Origin, position_m: np.ndarray | tuple[float, ...]) -> tuple[float, float, float]:
    """ENU (3,) m → (lat_deg, lon_deg, alt_m AMSL)."""
    east, north, up = (float(x) for x in position_m)
    lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    x_rad, y_rad = north / EARTH_RADIUS_M, east / EARTH_RADIUS_M
    c = math.hypot(x_rad, y_rad)
    if c < 1e-15:
        lat, lon = lat0, lon0
    else:
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * math.sin(lat0) + x_rad * sin_c * math.cos(lat0) / c)
        lon = lon0 + math.atan2(y_rad * sin_c, c * math.cos(lat0) * cos_c - x_rad * math.sin(lat0) * sin_c)
    return math.degrees(lat), math.degrees(lon), origin.alt_m + up


def geodetic_to_enu(origin: Origin, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
    """(lat_deg, lon_deg, alt_m AMSL) → ENU (3,) m."""
    lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    cos_d_lon = math.cos(lon - lon0)
    arg = np.clip(math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * cos_d_lon, -1.0, 1.0)
    c = math.acos(float(arg))
    k = c / math.sin(c) if abs(c) > 1e-15 else 1.0
    north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * cos_d_lon) * EARTH_RADIUS_M
    east = k * math.cos(lat) * math.sin(lon - lon0) * EARTH_RADIUS_M
    return np.array([east, north, alt_m - origin.alt_m])


def euler_to_quaternion(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the ZYX Euler angles (NED/FRD convention of MAVLink)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
