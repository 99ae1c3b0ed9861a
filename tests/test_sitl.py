"""End to end: ``corridor sitl`` flies the reference mission over real Zenoh and MAVLink.

Everything asserted here is recomputed from the simulator's ground truth
(truth.jsonl) with independent code, and the recordings are read back.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS, mission_dict

from companion.model import bus
from companion.model.mission import Mission
from companion.planning.planners import make_planner
from companion.planning.scene import PlanRequest

pytestmark = [pytest.mark.sitl, pytest.mark.slow]
REFERENCE = MISSIONS / "reference.toml"


def run_sitl(out: Path, *extra: str, during=None) -> tuple[int, str]:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "companion.cli",
            "sitl",
            str(REFERENCE),
            "--out",
            str(out),
            "--time-limit-s",
            "240",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    worker = None
    if during is not None:
        worker = threading.Thread(target=during, args=(out,), daemon=True)
        worker.start()
    stdout, _ = proc.communicate(timeout=600)
    if worker is not None:
        worker.join(60)
    return proc.returncode, stdout


def truth_rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "truth.jsonl").read_text().splitlines()]


def check_flight(out: Path) -> dict:
    mission = mission_dict(REFERENCE)
    summary = json.loads((out / "summary.json").read_text())
    companion = json.loads((out / "companion.json").read_text())
    rows = truth_rows(out)
    wall = np.array([r["wall_s"] for r in rows])
    pos = np.array([r["position_m"] for r in rows])
    vel = np.array([r["velocity_m_s"] for r in rows])
    start, done = companion["mission_start_wall_s"], companion["completed_wall_s"]
    window = (wall >= start) & (wall <= done)
    # every node's data, by the simulator's radio
    bits = rows[-1]["bits"]
    for node, got in zip(mission["nodes"], bits, strict=True):
        assert got >= node["data_bits"]
    # at end_m, at rest, when the companion called it complete
    k = int(np.searchsorted(wall, done))
    assert np.linalg.norm(pos[k] - mission["uav"]["end_m"]) <= 2.0 and np.linalg.norm(vel[k]) < 0.5
    # no obstacle incursion over the whole flight, no geofence or altitude violation in the mission
    safe = mission["planner"]["safe_distance_m"]
    for ob in mission["obstacles"]:
        horiz = np.hypot(pos[:, 0] - ob["center_m"][0], pos[:, 1] - ob["center_m"][1])
        assert not np.any((horiz < ob["radius_m"] + safe) & (pos[:, 2] < ob["height_m"] + safe)), ob["id"]
    p = pos[window]
    (x0, y0), (x1, y1) = mission["uav"]["geofence_m"]
    assert np.all((p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1))
    assert p[:, 2].min() >= mission["uav"]["min_alt_m"] and p[:, 2].max() <= mission["uav"]["max_alt_m"]
    # the setpoint stream
    assert summary["setpoint_rate_hz"] >= 20.0
    assert summary["setpoint_max_gap_ms"] <= 200.0
    return summary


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


def check_recordings(out: Path, summary: dict) -> None:
    from rerun.chunk import RrdReader

    ids = set()
    entities: dict[str, dict[str, int]] = {}
    timelines: set[str] = set()
    for name in ("companion.rrd", "sim.rrd"):
        reader = RrdReader(str(out / name))
        (store,) = [s for s in reader.recordings()]
        ids.add(store.recording_id)
        rows: dict[str, int] = {}
        for chunk in reader.stream().to_chunks():
            rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
            timelines |= set(chunk.timeline_names)
        entities[name] = rows
    assert len(ids) == 1  # one recording id for the flight
    assert {"sim", "wall"} <= timelines
    comp = entities["companion.rrd"]
    for entity in (
        "/world/obstacles/o1",
        "/world/obstacles/o2",
        "/world/obstacles/o3",
        "/world/mission/start_end",
        "/world/uav/pose",
        "/world/uav/path",
        "/world/plan",
        "/world/initial_path",
        "/world/corridor/n1",
        "/world/reports/node/n1",
        "/world/tracks/node/n1",
        "/world/predictions/node/n1",
        "/world/predictions/jammer/j1",
        "/series/speed_m_s",
        "/series/altitude_m",
        "/series/energy",
        "/series/replan_ms",
        "/series/remaining_bits/n1",
        "/series/rate_bps/n1",
        "/events",
    ):
        assert comp.get(entity, 0) > 0, entity
    samples = summary["telemetry_samples"]
    assert comp["/world/uav/pose"] == pytest.approx(samples, rel=0.05)
    sim = entities["sim.rrd"]
    for entity in ("/world/truth/uav", "/world/truth/node/n1", "/world/truth/jammer/j1", "/world/truth/jammer/j2"):
        assert sim.get(entity, 0) > 0, entity


def hostile(out: Path) -> None:
    """While the UAV flies: 1 000 malformed reports, then 2 000 reports/s for 5 s."""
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
    t_end = time.monotonic() + 5.0
    k = 0
    while time.monotonic() < t_end:  # 2 000 reports per second: plausible JSON, wrong places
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
    assert sent["flood"] >= 8000
    summary = check_flight(out)
    assert summary["rejected_reports"] >= sent["malformed"] + 0.95 * sent["flood"]
