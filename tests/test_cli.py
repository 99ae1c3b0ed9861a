"""The command line as a user runs it."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

from checks import violations
from conftest import MISSIONS, mission_dict

from companion import bench
from companion.model.mission import Mission

PLAN_FIELDS = {
    "mission",
    "planner",
    "status",
    "slot_s",
    "t_s",
    "position_m",
    "velocity_m_s",
    "acceleration_m_s2",
    "jerk_m_s3",
    "expected_bits",
    "initial_path_m",
    "iterations",
    "solve_time_s",
    "mission_time_s",
    "lower_bound_s",
}


def corridor(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True, text=True)


def test_plan_writes_the_design_json(tmp_path: Path) -> None:
    out = tmp_path / "plan.json"
    proc = corridor(
        "plan",
        str(MISSIONS / "reference.toml"),
        "--planner",
        "cfc-sca-fast",
        "--node-power-mw",
        "200",
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    assert "× lower bound" in proc.stdout and "n1:" in proc.stdout
    assert "kinematic    limit" in proc.stdout and "search       " in proc.stdout
    plan = json.loads(out.read_text())
    assert PLAN_FIELDS <= set(plan)
    assert plan["search"] and all({"horizon_s", "grid_s", "feasible"} <= set(p) for p in plan["search"])
    assert plan["kinematic_limit_s"] <= plan["mission_time_s"]
    k = len(plan["jerk_m_s3"])
    assert len(plan["t_s"]) == len(plan["position_m"]) == k + 1
    assert plan["status"] in ("optimal", "feasible")
    # without --oracle the planner only knew the initial positions: the plan meets
    # the limits, and its data claim is for static nodes/jammers
    truth = mission_dict(MISSIONS / "reference.toml", 200.0)
    static = json.loads(json.dumps(truth))
    for entity in static["nodes"] + static["jammers"]:
        entity["motion"] = {"kind": "static"}
    assert violations(static, plan) == []


def test_plan_that_cannot_be_made_exits_1(tmp_path: Path) -> None:
    proc = corridor("plan", str(MISSIONS / "reference.toml"), "--planner", "cfc-sca-fast", "--node-power-mw", "0.0001")
    assert proc.returncode == 1
    assert "failed" in proc.stdout


def test_missing_file_is_exit_2() -> None:
    proc = corridor("plan", "no/such/mission.toml")
    assert proc.returncode == 2 and "cannot read" in proc.stderr and "Traceback" not in proc.stderr


def test_bench_reports_cold_and_warm() -> None:
    result = bench.run(Mission.from_file(MISSIONS / "reference.toml"), "cfc-sca-fast", max_replans=3)
    assert result["status"] in ("optimal", "feasible")
    assert result["warm_replans"] == 3
    assert all(math.isfinite(result["warm_ms"][k]) and result["warm_ms"][k] > 0 for k in ("p50", "p95", "max"))
    assert result["K"] < result["paper_K"] and result["cold_s"] > 0
    assert sum(result["warm_status"].values()) == 3


def test_the_bench_replans_until_the_vehicle_is_at_the_end_not_after() -> None:
    """dwa's plans dock over 3 s from wherever they start, so a plan from the end point still has time left:
    the bench's replans stop at arrival, as the flight loop's mission does (they ran on to max_replans)."""
    result = bench.run(Mission.from_file(MISSIONS / "reference.toml"), "dwa", max_replans=200)
    assert result["status"] == "feasible"
    assert 0 < result["warm_replans"] < 200
    # the last plan flown ends where the first did, give or take the replans' changes: no replans after the end
    assert result["final_mission_time_s"] <= result["mission_time_s"] + 10.0


def test_bad_fault_key_or_journal_is_one_line(tmp_path: Path) -> None:
    mission = str(MISSIONS / "reference.toml")
    r = corridor("sitl", mission, "--out", str(tmp_path / "a"), "--fault", "mavlink-outage@soon")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "mavlink-outage@soon" in r.stderr
    key = tmp_path / "key"
    key.write_bytes(bytes(32))
    key.chmod(0o644)
    r = corridor("sitl", mission, "--out", str(tmp_path / "b"), "--signing-key", str(key))
    assert r.returncode == 2 and "readable by others" in r.stderr and str(key) in r.stderr
    r = corridor("companion", mission, "--out", str(tmp_path / "c"), "--resume", "--link-wait-s", "1")
    assert r.returncode == 2 and "no journal" in r.stderr and r.stderr.strip().count("\n") == 0
    for name in ("a", "b"):
        assert not (tmp_path / name / "summary.json").exists()  # refused before anything started
    mission_file = tmp_path / "m.toml"
    mission_file.write_text((MISSIONS / "reference.toml").read_text() + '\n[autopilot]\nlink_loss = "drop"\n')
    r = corridor("plan", str(mission_file))
    assert r.returncode == 2 and "link_loss" in r.stderr and "m.toml" in r.stderr


def test_an_unknown_planner_is_one_line_and_nothing_is_flown(tmp_path: Path) -> None:
    reference = str(MISSIONS / "reference.toml")
    runs = [
        ("eval", reference, "--planners", "cfc-sca-fast,teleport", "--seeds", "1", "--out", str(tmp_path / "e")),
        ("campaign", "random", "--missions", "1", "--planners", "teleport", "--out", str(tmp_path / "r")),
        ("campaign", "perception", reference, "--planner", "teleport", "--out", str(tmp_path / "p")),
    ]
    for args in runs:
        run = corridor(*args)
        lines = run.stderr.strip().splitlines()
        assert run.returncode == 2, (args, run.stderr)
        assert lines == [lines[-1]] and "unknown planner 'teleport'" in lines[-1] and "cfc-sca-fast" in lines[-1]
        out = Path(args[-1])
        assert not out.exists() or not any(out.rglob("*.json")), args
