"""Missions of the classes that used to break, flown through the one flight loop.

Each feasible one must complete with all data, no incursion; the one built to be
infeasible must fail with the evidence (the node's best achievable rate), before
flying anywhere, not with "data short".
"""

from __future__ import annotations

import pytest
from conftest import MISSIONS

from companion.flight.executor import Latency
from companion.model.mission import Mission
from companion.planning.feasibility import node_bounds
from companion.planning.planners import make_planner
from companion.planning.scene import PlanRequest
from sim.evaluation.evaluate import fly

pytestmark = pytest.mark.slow

FEASIBLE = ["hard-closing-corridor", "hard-node-under-obstacle", "hard-fleeing-node", "hard-five-nodes"]


@pytest.mark.parametrize("name", FEASIBLE)
def test_a_hard_but_feasible_mission_is_flown_to_completion(name: str) -> None:
    mission = Mission.from_file(MISSIONS / f"{name}.toml")
    assert all(b.feasible for b in node_bounds(PlanRequest.initial(mission, oracle=True), 600.0))
    s = fly(mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC).summary
    assert s["completed"], s["exit"]
    assert all(s["bits_collected"][k] >= v for k, v in s["bits_required"].items())
    clearance = s["min_obstacle_clearance_m"]
    assert (clearance is None or clearance > 0.0) and s["geofence_ok"]
    assert s["max_speed_m_s"] <= mission.uav.max_speed_m_s * 1.1


def test_an_infeasible_mission_says_why_with_evidence() -> None:
    mission = Mission.from_file(MISSIONS / "hard-jammed-node.toml")
    (bound,) = node_bounds(PlanRequest.initial(mission, oracle=True), 600.0)
    assert not bound.feasible and bound.best_rate_bps < mission.radio.min_rate_bps
    plan = make_planner("cfc-sca-fast", mission).plan(PlanRequest.initial(mission, oracle=True))
    assert not plan.usable
    assert plan.detail.startswith("infeasible: n1: the best achievable rate over the horizon is ")
    assert f"below r_min {mission.radio.min_rate_bps:.0f} bps" in plan.detail
    s = fly(mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC).summary
    assert not s["completed"] and s["exit"] == "planning failed"
    assert s["infeasible"].startswith("infeasible: n1")
