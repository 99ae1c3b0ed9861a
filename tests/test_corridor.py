"""Algorithm 1 (initial path in the corridor) and Algorithm 2 (obstacle correction)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from companion.model.mission import Mission
from companion.planning.corridor import LegKind, build_legs, initial_path, transit_slots
from companion.planning.obstacles import correct_points
from companion.planning.scene import PlanRequest


def single_jammer_mission(start=(-500.0, 0.0, 20.0), end=(0.0, 600.0, 20.0), data_bits=24e3, obstacles=()) -> Mission:
    return Mission.from_dict(
        {
            "name": "apollonius",
            "uav": {
                "start_m": list(start),
                "end_m": list(end),
                "max_speed_m_s": 25.0,
                "max_accel_m_s2": 5.0,
                "min_alt_m": 10.0,
                "max_alt_m": 200.0,
                "geofence_m": [[-1000.0, -1000.0], [1000.0, 1000.0]],
            },
            "radio": {
                "bandwidth_hz": 10e3,
                "noise_psd_dbm_hz": -250.0,
                "carrier_hz": 2e9,
                "path_loss_exponent": 2.0,
                "rician_k_db": 10.0,
                "min_rate_bps": 2400.0,
            },
            "nodes": [{"id": "n", "position_m": [0.0, 0.0, 0.0], "power_mw": 100.0, "data_bits": data_bits}],
            "jammers": [{"id": "j", "position_m": [150.0, 0.0, 0.0], "power_mw": 1000.0}],
            "obstacles": [dict(o) for o in obstacles],
        }
    )


def apollonius() -> tuple[np.ndarray, float]:
    """The corridor boundary with noise ≈ 0 and α = 2: d_n / d_j = k, a sphere."""
    gamma = 2 ** (2400 / 10e3) - 1
    k = math.sqrt(0.1 / (gamma * 1.0))
    node, jam = np.zeros(3), np.array([150.0, 0.0, 0.0])
    center = (node - k**2 * jam) / (1 - k**2)
    radius = k * float(np.linalg.norm(jam - node)) / abs(1 - k**2)
    return center, radius


def test_corridor_entry_and_exit_lie_on_the_apollonius_sphere() -> None:
    req = PlanRequest.initial(single_jammer_mission())
    legs, order = build_legs(req)
    assert order == (0,)
    kinds = [leg.kind for leg in legs]
    assert kinds == [LegKind.TRANSIT, LegKind.COLLECT, LegKind.COLLECT, LegKind.TRANSIT]
    w2, w3, w4 = legs[1].points_m[0], legs[1].points_m[-1], legs[2].points_m[-1]
    center, radius = apollonius()
    assert np.linalg.norm(w2 - center) == pytest.approx(radius, rel=1e-6)
    assert np.linalg.norm(w4 - center) == pytest.approx(radius, rel=1e-6)
    np.testing.assert_allclose(w3, [0.0, 0.0, 20.0])  # above the node at the collection altitude
    # w2 on the segment start → w3, w4 on w3 → end
    start, end = np.array([-500.0, 0.0, 20.0]), np.array([0.0, 600.0, 20.0])
    assert np.linalg.norm(np.cross(w2 - start, w3 - start)) == pytest.approx(0.0, abs=1e-6)
    assert np.linalg.norm(np.cross(w4 - w3, end - w3)) == pytest.approx(0.0, abs=1e-6)


def test_collection_slots_follow_the_threshold_rate() -> None:
    req = PlanRequest.initial(single_jammer_mission(data_bits=240e3))  # 1000 slots at r_min
    legs, _ = build_legs(req)
    k2, k3 = legs[1].slots, legs[2].slots
    assert k2 + k3 == 1000
    d2, d3 = legs[1].length_m, legs[2].length_m
    assert k2 / (k2 + k3) == pytest.approx(d2 / (d2 + d3), abs=2e-3)  # split by length (eqs. 41–42)


def test_trapezoid_slot_counts_match_the_paper() -> None:
    req = PlanRequest.initial(single_jammer_mission())
    vmax, amax, dt, d = 25.0, 5.0, 0.1, 1000.0
    k11 = round(vmax / (amax * dt))
    k12 = round(d / (vmax * dt) - vmax / (amax * dt))
    assert transit_slots(d, req) == 2 * k11 + k12 == 450
    path = initial_path(req)
    steps = np.linalg.norm(np.diff(path.position_m, axis=0), axis=1) / dt
    assert steps.max() <= vmax + 1e-6


def test_uav_already_inside_the_corridor_skips_the_approach() -> None:
    req = PlanRequest.initial(single_jammer_mission(start=(-60.0, 0.0, 20.0)))
    legs, _ = build_legs(req)
    assert legs[0].kind is LegKind.COLLECT
    np.testing.assert_allclose(legs[0].points_m[0], [-60.0, 0.0, 20.0])


def test_data_done_flies_straight_to_the_end() -> None:
    req = PlanRequest.initial(single_jammer_mission())
    done = PlanRequest(req.mission, req.start, 0.0, req.nodes, req.jammers, np.zeros(1))
    legs, order = build_legs(done)
    assert order == () and len(legs) == 1 and legs[0].kind is LegKind.TRANSIT
    np.testing.assert_allclose(legs[0].points_m, [[-500.0, 0.0, 20.0], [0.0, 600.0, 20.0]])


def _min_horizontal_clearance(poly: np.ndarray, center: np.ndarray, n: int = 2000) -> float:
    pts = np.concatenate([np.linspace(a, b, n) for a, b in itertools.pairwise(poly)])
    return float(np.min(np.linalg.norm(pts[:, :2] - center, axis=1)))


@pytest.mark.parametrize("offset", [0.0, 5.0, -30.0])
def test_obstacle_correction_clears_a_blocking_cylinder(offset: float) -> None:
    m = single_jammer_mission(obstacles=[{"id": "o", "center_m": [200.0, offset], "radius_m": 40.0, "height_m": 100.0}])
    poly = np.array([[0.0, 0.0, 50.0], [400.0, 0.0, 50.0]])
    fixed = correct_points(poly, m.obstacles, 10.0)
    assert len(fixed) > 2
    assert _min_horizontal_clearance(fixed, np.array([200.0, offset])) >= 50.0 - 1e-6
    np.testing.assert_allclose(fixed[0], poly[0])
    np.testing.assert_allclose(fixed[-1], poly[-1])


def test_obstacle_correction_leaves_clear_and_overflying_paths_alone() -> None:
    m = single_jammer_mission(obstacles=[{"id": "o", "center_m": [200.0, 0.0], "radius_m": 40.0, "height_m": 100.0}])
    high = np.array([[0.0, 0.0, 150.0], [400.0, 0.0, 150.0]])
    np.testing.assert_array_equal(correct_points(high, m.obstacles, 10.0), high)
    aside = np.array([[0.0, 100.0, 50.0], [400.0, 100.0, 50.0]])
    np.testing.assert_array_equal(correct_points(aside, m.obstacles, 10.0), aside)


def test_waypoint_inside_an_obstacle_is_pushed_out() -> None:
    m = single_jammer_mission(obstacles=[{"id": "o", "center_m": [200.0, 0.0], "radius_m": 40.0, "height_m": 100.0}])
    poly = np.array([[0.0, 0.0, 50.0], [210.0, 5.0, 50.0], [400.0, 0.0, 50.0]])
    fixed = correct_points(poly, m.obstacles, 10.0)
    assert _min_horizontal_clearance(fixed, np.array([200.0, 0.0])) >= 50.0 - 1e-6
