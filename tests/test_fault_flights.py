"""Each fault of ``corridor sitl --fault`` flown on the reference mission through the real processes.

Every flight must complete with all data, no obstacle or geofence incursion
(checked on the simulator's truth by ``flights.check_flight``) and no setpoint
gap beyond the fault's own; each test then checks, on the truth and the
companion's summary, that the fault really happened and how it was met.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS
from flights import MAX_GAP_MS, check_flight, run_sitl, truth_rows

from companion.model.faults import FaultSpec

pytestmark = [pytest.mark.sitl, pytest.mark.slow]
REFERENCE = MISSIONS / "reference.toml"


def fly(tmp_path: Path, *faults: str, mission: Path = REFERENCE) -> tuple[Path, dict]:
    out = tmp_path / "flight"
    code, stdout = run_sitl(out, *[a for f in faults for a in ("--fault", f)], mission=mission)
    log = (out / "companion.log").read_text() if (out / "companion.log").exists() else ""
    assert code == 0, stdout + log
    summary = json.loads((out / "summary.json").read_text())
    assert [f["spec"] for f in summary["faults"]] == [FaultSpec.parse(f).text for f in faults]
    for f in summary["faults"]:
        assert f["started_s"] is not None and f["completed"] and all(v == 0.0 for v in f["bits_lost"].values())
    return out, summary


def jump_context(out: Path, summary: dict) -> str:
    """What a failed jump assertion needs: the loop's counts and the companion's log around the jump."""
    keys = ("setpoint_rejoins", "setpoint_max_rejoin_m", "replans_from_measured", "recoveries")
    counts = {k: summary.get(k) for k in keys}
    counts["jump_mission_s"] = json.loads((out / "companion.json").read_text()).get("setpoint_max_jump_mission_s")
    log = (out / "companion.log").read_text().splitlines() if (out / "companion.log").exists() else []
    return f"{counts}\n" + "\n".join(line for line in log if "WARN" in line or "plan" in line)[-6000:]


def modes_between(out: Path, summary: dict, t0: float, t1: float) -> set[str]:
    start = json.loads((out / "companion.json").read_text())["mission_start_wall_s"]
    return {r["mode"] for r in truth_rows(out) if start + t0 <= r["wall_s"] <= start + t1}


def test_mavlink_outage_holds_then_recovers(tmp_path: Path) -> None:
    out, summary = fly(tmp_path, "mavlink-outage@20s:5s")
    check_flight(out, max_gap_ms=5000.0)
    fault = summary["faults"][0]
    assert fault["relay"]["dropped"] > 100  # both directions, for 5 s
    assert fault["response"]["link_losses"] == 1 and fault["response"]["link_outages_s"][0] >= 4.0
    assert fault["response"]["recoveries"] >= 1
    # the autopilot's own failsafe held it during the outage (the simulator's Hold, as PX4's)
    assert "HOLD" in modes_between(out, summary, 22.0, 25.0)


def test_zenoh_outage_flies_on_predictions(tmp_path: Path) -> None:
    out, summary = fly(tmp_path, "zenoh-outage@15s:10s")
    check_flight(out)
    fault = summary["faults"][0]
    assert fault["relay"]["connections_cut"] >= 1
    assert fault["response"]["report_max_gap_s"] >= 8.0  # nothing came for most of the 10 s
    # radio totals after the outage are not counted twice: the companion's count is the radio's
    rows = truth_rows(out)
    companion = json.loads((out / "companion.json").read_text())
    assert companion["bits_received"]["n1"] <= rows[-1]["bits"][0] + 1e-6


def test_planner_errors_keep_the_plan(tmp_path: Path) -> None:
    out, summary = fly(tmp_path, "planner-error@10s")
    check_flight(out)
    response = summary["faults"][0]["response"]
    assert response["planner_errors"] == 3 and len(response["injected_faults"]) == 3
    assert summary["setpoint_max_jump_m"] < 0.5, jump_context(out, summary)  # it kept following the plan


def test_planner_stall_is_re_anchored(tmp_path: Path) -> None:
    out, summary = fly(tmp_path, "planner-stall@12s:2s")
    check_flight(out)
    response = summary["faults"][0]["response"]
    (stall,) = response["injected_faults"]
    assert stall["stalled_s"] > 0.5
    # the late plan joined the stream; a plan from the vehicle's measured state (a vehicle that fell behind on a
    # loaded machine) moves the setpoint back to the vehicle on purpose and is counted apart, as a rejoin
    assert summary["setpoint_max_jump_m"] < 0.5, jump_context(out, summary)


def test_companion_killed_and_restarted_carries_on(tmp_path: Path) -> None:
    out, summary = fly(tmp_path, "companion-kill@25s")
    check_flight(out, max_gap_ms=MAX_GAP_MS)  # (the restarted companion's own stream)
    response = summary["faults"][0]["response"]
    assert response["resumed"] and response["attached_in_air"]
    assert response["journal"]["resumed_records"] > 10
    rows = truth_rows(out)
    armed = np.array([r["armed"] for r in rows])
    assert np.count_nonzero(np.diff(armed.astype(int)) == 1) <= 1  # armed once: no re-arm, no second take-off
    companion = json.loads((out / "companion.json").read_text())
    start, done = companion["mission_start_wall_s"], companion["completed_wall_s"]
    z = np.array([r["position_m"][2] for r in rows if start <= r["wall_s"] <= done])
    assert z.min() > 10.0  # stayed in the air from the mission's start to its end
    assert "HOLD" in modes_between(out, summary, 26.5, 27.0)  # the autopilot held without its companion
    # nothing collected twice: the restarted companion's count is the radio's
    assert companion["bits_received"]["n1"] == pytest.approx(min(rows[-1]["bits"][0], 200e3), rel=0.02)


def test_report_noise_burst_does_not_drag_the_tracks(tmp_path: Path) -> None:
    out, summary = fly(tmp_path, "report-noise@18s:5s")
    check_flight(out)
    response = summary["faults"][0]["response"]
    corrupted = response["reports_corrupted"]
    assert corrupted >= 20  # 5 s × 2 Hz × 3 entities, less dropouts
    assert response["rejected_by_kind"].get("outlier", 0) >= corrupted - 2  # (at most two taken in)
    assert summary["recoveries"] == 0


@pytest.mark.parametrize(("action", "mode"), [("land", "LAND"), ("return", "RTL")])
def test_a_link_that_does_not_come_back(tmp_path: Path, action: str, mode: str) -> None:
    mission = tmp_path / "mission.toml"
    text = REFERENCE.read_text()
    assert "[autopilot]" not in text
    mission.write_text(text + f'\n[autopilot]\nlink_loss = "{action}"\nlink_loss_timeout_s = 10\n')
    out = tmp_path / "flight"
    code, stdout = run_sitl(out, "--fault", "mavlink-outage@12s:600s", mission=mission)
    assert code == 1, stdout
    companion = json.loads((out / "companion.json").read_text())
    assert companion["exit"] == "link lost" and companion["link_losses"] == 1
    after = modes_between(out, {}, 14.0, 30.0)
    assert mode in after and "OFFBOARD" not in after, after
