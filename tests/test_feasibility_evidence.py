"""The feasibility bound's reasons say what was found, with no made-up position."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import MISSIONS

from companion.model.mission import Mission
from companion.model.motion import ConstantVelocity, Static
from companion.planning.feasibility import (
    FEASIBILITY_HORIZON_S,
    GRID_HALF_M,
    evidence,
    infeasible_reasons,
    moves,
    node_bounds,
)
from companion.planning.prediction import Track, TrackPrediction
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


@pytest.mark.slow
def test_a_jammer_that_moves_is_no_evidence_for_good_and_one_that_stays_is() -> None:
    """A failed first plan ends the flight on evidence. A 5 W jammer beside a 1 mW node is evidence when it stays
    (parked, or a track whose velocity is noise); when it moves with the node, the evidence is its being there now
    (random-1-0146: a looping jammer passing a node), and none is given: the flight asks again."""
    mission = Mission.from_file(MISSIONS / "hard-jammed-node.toml")
    req = PlanRequest.initial(mission)
    node_m = np.asarray(mission.nodes[0].position_m, dtype=float)
    jammer_m = np.asarray(mission.jammers[0].position_m, dtype=float)
    assert evidence(req) and evidence(req)[0].startswith("n1: the best achievable rate")
    along = (3.0, 0.0, 0.0)
    together = replace(req, nodes=(ConstantVelocity(node_m, along),), jammers=(ConstantVelocity(jammer_m, along),))
    assert infeasible_reasons(together, FEASIBILITY_HORIZON_S)  # the prediction shows it, with the jammer
    assert evidence(together) == []
    noise = TrackPrediction(Track(jammer_m, np.array([0.05, -0.03, 0.0]), np.diag([4.0] * 3 + [0.09] * 3), 0.0, 40))
    assert not moves(noise, 0.0, FEASIBILITY_HORIZON_S) and moves(together.jammers[0], 0.0, 10.0)
    assert evidence(replace(req, jammers=(noise,)))
