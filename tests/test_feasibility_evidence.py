"""The feasibility bound's reasons say what was found, with no made-up position."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from conftest import MISSIONS

from companion.model.mission import Mission
from companion.model.motion import Static
from companion.planning.feasibility import GRID_HALF_M, infeasible_reasons, node_bounds
from companion.planning.scene import PlanRequest


def test_a_node_predicted_out_of_reach_is_said_to_be_out_of_reach_not_given_a_rate_at_the_origin() -> None:
    mission = Mission.from_file(MISSIONS / "reference.toml")
    req = PlanRequest.initial(mission, oracle=True)
    _, (x1, y1) = mission.uav.geofence_m
    far_m = np.array([x1 + 2.0 * GRID_HALF_M, y1 + 2.0 * GRID_HALF_M, 0.0])  # every grid point outside the fence
    (bound,) = node_bounds(replace(req, nodes=(Static(far_m),)), 60.0)
    assert not bound.feasible and bound.best_position_m is None
    assert bound.reason() == (
        f"n1: no point within {GRID_HALF_M:.0f} m of its position is inside the geofence, "
        "clear of the obstacles and reachable in time at any step of the horizon"
    )
    # a node in reach keeps its best rate, time and place
    (near,) = node_bounds(req, 600.0)
    assert near.best_position_m is not None and near.feasible
    assert infeasible_reasons(req, 600.0) == []
