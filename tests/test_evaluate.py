"""The evaluator: deterministic per seed, different seeds draw different noise."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import MISSIONS

from companion.flight.executor import Latency
from companion.model.mission import Mission
from companion.planning.plan import Plan
from companion.planning.planners import Planner
from companion.planning.scene import PlanRequest
from sim.evaluation.evaluate import TIMING_FIELDS, fly
from sim.evaluation.report import evaluate, figures, results_json, simulated_s, table

pytestmark = pytest.mark.slow


def strip(results: dict) -> dict:
    return {**results, "runs": [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in results["runs"]]}


def test_same_seed_same_results_serial_in_processes_and_on_dask_and_seeds_differ(tmp_path: Path) -> None:
    """The same flights give the same results.json flown one after the other, in two local worker processes
    and on a Dask LocalCluster of two workers (deterministic latency: the plan timing is not the machine's)."""
    pytest.importorskip("distributed")
    mission = Mission.from_file(MISSIONS / "reference.toml")
    det = Latency.DETERMINISTIC
    serial = results_json(mission, evaluate(mission, ["dwa"], [200.0], 2, progress=False, latency=det))
    pooled = results_json(mission, evaluate(mission, ["dwa"], [200.0], 2, progress=False, latency=det, workers=2))
    dask = results_json(
        mission, evaluate(mission, ["dwa"], [200.0], 2, progress=False, latency=det, workers=2, scheduler="local")
    )
    expected = json.dumps(strip(serial), sort_keys=True)
    assert json.dumps(strip(pooled), sort_keys=True) == expected
    assert json.dumps(strip(dask), sort_keys=True) == expected
    run0, run1 = serial["runs"]
    assert run0["seed"] != run1["seed"]
    assert run0["completed"] and run1["completed"]
    assert (run0["mission_time_s"], run0["energy"]) != (run1["mission_time_s"], run1["energy"])


def test_an_unreachable_scheduler_is_a_clear_error() -> None:
    pytest.importorskip("distributed")
    from sim.evaluation.pool import Flight, PoolError, run_flights

    mission = Mission.from_file(MISSIONS / "reference.toml")
    with pytest.raises(PoolError, match=r"127\.0\.0\.1:9"):
        run_flights([Flight(mission, "dwa", 1)], scheduler="tcp://127.0.0.1:9", connect_timeout_s=1.0)


def test_a_run_flies_the_same_physics_and_radio_as_sitl(tmp_path: Path) -> None:
    mission = Mission.from_file(MISSIONS / "reference.toml")
    run = fly(mission, "cfc-sca-fast", 7)
    s = run.summary
    assert s["completed"] and s["bits_collected"]["n1"] >= 200e3
    assert s["min_obstacle_clearance_m"] > 0 and s["replans"] >= 10
    assert s["max_speed_m_s"] <= 25.0 * 1.05 and 10.0 <= s["altitude_range_m"][0]
    assert s["latency"] == "measured" and s["planner_errors"] == 0
    assert s["replans_adopted"] >= s["replans"] - s["replans_rejected"] - s["replans_reanchored"]
    assert 29.0 <= s["setpoint_rate_hz"] <= 31.0
    md = table([run])
    assert "cfc-sca-fast" in md and "yes" in md
    paths = figures(mission, [run], tmp_path)
    assert {p.name for p in paths} == {
        "fig4_7_paths.png",
        "fig5_remaining_data.png",
        "fig6_rate.png",
        "fig8_energy.png",
        "fig9_speed.png",
        "fig10_altitude.png",
    }
    assert all(p.stat().st_size > 10_000 for p in paths)


class NeverPlans:
    """A real planner whose every plan request raises: the flight never gets a first plan."""

    def __init__(self, inner: Planner) -> None:
        self.inner, self.name = inner, inner.name

    def __getattr__(self, name: str):  # prepare, prepare_replans, wants_truth
        return getattr(self.inner, name)

    def plan(self, req: PlanRequest) -> Plan:
        raise RuntimeError("test: no plan")


def test_a_flight_that_never_got_a_first_plan_is_reported_and_drawn(tmp_path: Path) -> None:
    """Its series are empty (the mission never started, the loop's limit ran out in the hold): the table says
    so and the figures are drawn from the flights that did start (a re-flight of random-1-0018 ended
    `corridor eval` in an IndexError here)."""
    mission = Mission.from_file(MISSIONS / "reference.toml")
    stuck = fly(mission, "cfc-sca-fast", 1, time_limit_s=5.0, latency=Latency.DETERMINISTIC, wrap_planner=NeverPlans)
    s = stuck.summary
    assert s["exit"] == "timeout" and not s["completed"] and s["mission_time_s"] is None
    assert s["planner_errors"] >= 1 and len(stuck.series["t"]) == 0
    assert "timeout" in table([stuck])
    assert simulated_s([stuck]) == s["virtual_time_s"] >= 5.0  # eval's "× real time" counts it
    paths = figures(mission, [stuck], tmp_path)
    assert len(paths) == 6 and all(p.stat().st_size > 0 for p in paths)
