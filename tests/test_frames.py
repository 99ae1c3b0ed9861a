"""ENU ↔ NED and geodetic round trips (the one frames module)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.model import frames
from companion.model.mission import Origin

ORIGIN = Origin(32.06, 118.79, 10.0)


def test_enu_ned_axes() -> None:
    np.testing.assert_array_equal(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(frames.ned_to_enu([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])


def test_enu_ned_round_trip_batch() -> None:
    rng = np.random.default_rng(0)
    v = rng.normal(0, 500, (100, 3))
    np.testing.assert_allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_allclose(frames.enu_to_ned(frames.ned_to_enu(v)), v)


@pytest.mark.parametrize("yaw", [0.0, 0.3, math.pi / 2, -2.0, 3.0])
def test_yaw_round_trip(yaw: float) -> None:
    back = frames.yaw_ned_to_enu(frames.yaw_enu_to_ned(yaw))
    assert math.isclose(math.cos(back), math.cos(yaw), abs_tol=1e-12)
    assert math.isclose(math.sin(back), math.sin(yaw), abs_tol=1e-12)


def test_yaw_known_answers() -> None:
    assert frames.yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)  # facing east
    assert frames.yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)  # facing north


@pytest.mark.parametrize("p", [(0.0, 0.0, 0.0), (1000.0, 200.0, 60.0), (-200.0, 900.0, 5.0), (5e4, -3e4, 100.0)])
def test_geodetic_round_trip(p: tuple[float, float, float]) -> None:
    lat, lon, alt = frames.enu_to_geodetic(ORIGIN, p)
    np.testing.assert_allclose(frames.geodetic_to_enu(ORIGIN, lat, lon, alt), p, atol=1e-6)


def test_geodetic_known_answer() -> None:
    lat, lon, alt = frames.enu_to_geodetic(ORIGIN, (0.0, 1000.0, 50.0))  # 1 km north
    assert lat - ORIGIN.lat_deg == pytest.approx(math.degrees(1000.0 / frames.EARTH_RADIUS_M), rel=1e-9)
    assert lon == pytest.approx(ORIGIN.lon_deg, abs=1e-12)
    assert alt == 60.0
    _, lon_e, _ = frames.enu_to_geodetic(ORIGIN, (1000.0, 0.0, 0.0))  # 1 km east, scaled by cos(lat)
    expected = math.degrees(1000.0 / (frames.EARTH_RADIUS_M * math.cos(math.radians(ORIGIN.lat_deg))))
    assert lon_e - ORIGIN.lon_deg == pytest.approx(expected, rel=1e-6)


def test_quaternion_of_yaw() -> None:
    w, x, y, z = frames.euler_to_quaternion(0.0, 0.0, math.pi / 2)
    assert (w, x, y, z) == pytest.approx((math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)))
