"""The evaluator: deterministic per seed, different seeds draw different noise."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import MISSIONS

from companion.flight.executor import Latency
from companion.model.mission import Mission
from sim.evaluate import TIMING_FIELDS, fly
from sim.report import evaluate, figures, results_json, table

pytestmark = pytest.mark.slow


def strip(results: dict) -> dict:
    return {**results, "runs": [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in results["runs"]]}


def test_same_seed_same_results_and_seeds_differ(tmp_path: Path) -> None:
    mission = Mission.from_file(MISSIONS / "reference.toml")
    det = Latency.DETERMINISTIC
    a = results_json(mission, evaluate(mission, ["dwa"], [200.0], 2, progress=False, latency=det))
    b = results_json(mission, evaluate(mission, ["dwa"], [200.0], 2, progress=False, latency=det))
    assert json.dumps(strip(a), sort_keys=True) == json.dumps(strip(b), sort_keys=True)
    run0, run1 = a["runs"]
    assert run0["seed"] != run1["seed"]
    assert run0["completed"] and run1["completed"]
    assert (run0["mission_time_s"], run0["energy"]) != (run1["mission_time_s"], run1["energy"])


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
