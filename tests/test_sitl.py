"""End to end: ``corridor sitl`` flies the reference mission over real Zenoh and MAVLink.

Everything asserted here is recomputed from the simulator's ground truth
(truth.jsonl) with independent code, and the recordings are read back.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import MISSIONS
from flights import check_flight, check_recordings, check_report, run_sitl

from companion.model import bus
from companion.model.mission import Mission
from companion.planning.planners import make_planner
from companion.planning.scene import PlanRequest

pytestmark = [pytest.mark.sitl, pytest.mark.slow]
REFERENCE = MISSIONS / "reference.toml"


def test_sitl_reference_mission_completes(tmp_path: Path) -> None:
    out = tmp_path / "flight"
    code, stdout = run_sitl(out)
    assert code == 0, stdout + (out / "companion.log").read_text()
    assert "completed" in stdout and "phase" in stdout  # progress while flying
    summary = check_flight(out)
    fields = {
        "mission",
        "planner",
        "completed",
        "exit",
        "mission_time_s",
        "lower_bound_s",
        "bits_required",
        "bits_collected",
        "min_obstacle_clearance_m",
        "max_speed_m_s",
        "max_accel_m_s2",
        "altitude_range_m",
        "energy",
        "replans",
        "replan_ms",
        "setpoint_rate_hz",
        "rejected_reports",
    }
    assert fields <= set(summary) and summary["completed"] and summary["exit"] == "completed"
    assert summary["replans"] >= 10
    # within 1.5 × the oracle plan's time for the same mission
    mission = Mission.from_file(REFERENCE)
    oracle = make_planner("cfc-sca-fast", mission).plan(PlanRequest.initial(mission, oracle=True))
    assert summary["mission_time_s"] <= 1.5 * oracle.mission_time_s
    check_recordings(out, summary)
    check_report(out, summary, tmp_path)


def test_report_refuses_what_is_not_a_recording(tmp_path: Path) -> None:
    bogus = tmp_path / "flight.rrd"
    bogus.write_bytes(b"not a recording")
    for target in (bogus, tmp_path / "empty"):
        (tmp_path / "empty").mkdir(exist_ok=True)
        run = subprocess.run(
            [sys.executable, "-m", "companion.cli", "report", str(target), "--out", str(tmp_path / "r")],
            capture_output=True,
            text=True,
            check=False,
        )
        assert run.returncode == 2, run.stderr
        assert run.stderr.count("\n") == 1 and str(target) in run.stderr


FLOOD = 10_000


def hostile(out: Path) -> None:
    """While the UAV flies: 1 000 malformed reports, then a flood of 10 000 at up to 2 000 reports/s."""
    import zenoh

    cfg = out / "zenoh-hub.json5"
    end = time.monotonic() + 60
    while not cfg.exists() and time.monotonic() < end:
        time.sleep(0.1)
    port = json.loads(cfg.read_text())["listen"]["endpoints"][0].rsplit(":", 1)[1]
    session = zenoh.open(bus.config(bus.Role.PEER, endpoint=f"tcp/127.0.0.1:{port}"))
    status: list = []
    sub = session.declare_subscriber("corridor/reference/uav/*/status", lambda s: status.append(s))
    while not any(json.loads(s.payload.to_bytes()).get("phase") == "fly" for s in status):
        time.sleep(0.2)
        if time.monotonic() > end + 120:
            return
    node = session.declare_publisher(bus.node_report_key("reference", "n1"), encoding=zenoh.Encoding.APPLICATION_JSON)
    jam = session.declare_publisher(bus.jammer_report_key("reference", "j1"), encoding=zenoh.Encoding.APPLICATION_JSON)
    bad = [
        b"{not json",
        b"[]",
        b'{"id": "n1"}',
        b'{"id": "n1", "stamp_s": 1e300, "position_m": [0, 0, 0]}',
        json.dumps({"id": "n1", "stamp_s": time.time(), "position_m": [math.nan, 0, 0]}).encode(),
        json.dumps({"id": "nX", "stamp_s": time.time(), "position_m": [0, 0, 0]}).encode(),
        json.dumps({"id": "n1", "stamp_s": time.time() - 60, "position_m": [450, 350, 0]}).encode(),
        json.dumps({"id": "n1", "stamp_s": time.time(), "position_m": [1e9, 0, 0]}).encode(),
    ]
    for i in range(1000):
        node.put(bad[i % len(bad)])
    k = 0
    while k < FLOOD:  # at most 2 000 reports per second (fewer on a loaded host): plausible JSON, wrong places
        for _ in range(20):
            payload = {"id": "n1" if k % 2 else "j1", "stamp_s": time.time(), "position_m": [900.0 + k % 50, 50.0, 0.0]}
            (node if k % 2 else jam).put(json.dumps(payload).encode())
            k += 1
        time.sleep(0.01)
    sub.undeclare()
    session.close()
    (out / "hostile.json").write_text(json.dumps({"malformed": 1000, "flood": k}))


def test_sitl_survives_malformed_reports_and_a_flood(tmp_path: Path) -> None:
    out = tmp_path / "hostile"
    code, stdout = run_sitl(out, during=hostile)
    assert code == 0, stdout + (out / "companion.log").read_text()
    sent = json.loads((out / "hostile.json").read_text())
    assert sent["flood"] == FLOOD
    summary = check_flight(out)
    assert summary["rejected_reports"] >= sent["malformed"] + 0.95 * sent["flood"]
