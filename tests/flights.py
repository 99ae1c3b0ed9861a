"""Flying ``corridor sitl`` from tests, and the independent checks of a flight (truth.jsonl, recordings)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS, mission_dict

REFERENCE = MISSIONS / "reference.toml"


#: How far a vehicle following a plan may stray past the altitude band, m (the autopilot's tracking, not the plan).
ALT_TRACKING_M = 0.5
#: The longest gap allowed in the setpoint stream, ms: half the shortest stream-loss timeout of the autopilots
#: flown (PX4's COM_OF_LOSS_T, 1 s by default; ArduPilot's GUID_TIMEOUT is 3 s), so neither ever sees the stream
#: lost. The stream has a thread of its own (companion.flight.stream), but on a host loaded past its cores (two
#: flights side by side on two cores) it still waits for a CPU: 0.34 s was seen under three flights' load.
MAX_GAP_MS = 500.0


def run_sitl(
    out: Path, *extra: str, during=None, mission: Path = REFERENCE, timeout_s: float = 600.0
) -> tuple[int, str]:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "companion.cli",
            "sitl",
            str(mission),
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
    stdout, _ = proc.communicate(timeout=timeout_s)
    if worker is not None:
        worker.join(60)
    return proc.returncode, stdout


def truth_rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "truth.jsonl").read_text().splitlines()]


#: How far an autopilot's truth may sit beyond the companion's arrival radius (2 m) when it calls the mission complete:
#: the estimate it decides on and the truth differ by centimetres. PX4 SIH, passing the end at 4 m/s and braking,
#: drifting out at 0.16 m/s, was 1.99 m off by its truth 4 ms before the companion's call, 2.002 m 15 ms after
#: it (CI, 2026-12-25).
TRUTH_TOLERANCE_M = 0.1


def check_flight(out: Path, mission_path: Path = REFERENCE, max_gap_ms: float = MAX_GAP_MS) -> dict:
    """Data, end point, obstacles, geofence, altitude and the setpoint stream, from truth.jsonl."""
    mission = mission_dict(mission_path)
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
    # (within 0.3 s after: an external autopilot's truth is its 10 Hz GLOBAL_POSITION_INT, later than the
    # companion's 50 Hz local position; ArduCopter's showed 0.51 m/s at the instant, 0.02 m/s 0.2 s on), and within
    # the companion's 2 m by TRUTH_TOLERANCE_M: it decides on the autopilot's estimate, not on the truth
    k0, k1 = int(np.searchsorted(wall, done)), int(np.searchsorted(wall, done + 0.3))
    at_end = [
        np.linalg.norm(pos[k] - mission["uav"]["end_m"]) <= 2.0 + TRUTH_TOLERANCE_M and np.linalg.norm(vel[k]) < 0.5
        for k in range(k0, max(k1, k0 + 1))
    ]
    assert any(at_end)
    # no obstacle incursion over the whole flight, no geofence or altitude violation in the mission
    safe = mission["planner"]["safe_distance_m"]
    for ob in mission["obstacles"]:
        horiz = np.hypot(pos[:, 0] - ob["center_m"][0], pos[:, 1] - ob["center_m"][1])
        assert not np.any((horiz < ob["radius_m"] + safe) & (pos[:, 2] < ob["height_m"] + safe)), ob["id"]
    p = pos[window]
    (x0, y0), (x1, y1) = mission["uav"]["geofence_m"]
    assert np.all((p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1))
    # the altitude band, to the autopilot's vertical tracking: plans may fly at the floor (collection low and early),
    # and PX4 SIH following one after a recovery dipped 0.19 m below it in CI (its own controller, which also strays
    # 3-5 m laterally, where the companion replans from the vehicle; the plans themselves are checked exactly)
    zlo, zhi = mission["uav"]["min_alt_m"] - ALT_TRACKING_M, mission["uav"]["max_alt_m"] + ALT_TRACKING_M
    assert zlo <= p[:, 2].min() and p[:, 2].max() <= zhi, (p[:, 2].min(), p[:, 2].max())
    # the setpoint stream
    assert summary["setpoint_rate_hz"] >= 20.0
    assert summary["setpoint_max_gap_ms"] <= max_gap_ms
    return summary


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
    assert {"sim", "wall", "mission"} <= timelines  # the viewer opens on mission time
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


def _report(recordings: Path, out: Path) -> dict:
    """``corridor report RECORDINGS --out OUT`` as a user runs it; its summary.json."""
    run = subprocess.run(
        [sys.executable, "-m", "companion.cli", "report", str(recordings), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    return json.loads((out / "summary.json").read_text())


def check_report(out: Path, summary: dict, scratch: Path) -> dict:
    """``corridor report`` on the flight's .rrd files alone (copied to ``scratch``, nothing else) agrees with
    summary.json: the same completion, mission time within 0.1 s, data within 0.1 %, and the flight's limits."""
    import shutil

    alone = scratch / "recordings"
    alone.mkdir(parents=True)
    for rrd in out.glob("*.rrd"):
        shutil.copy(rrd, alone / rrd.name)
    report = scratch / "report"
    rebuilt = _report(alone, report)
    assert rebuilt["completed"] == summary["completed"] and rebuilt["exit"] == summary["exit"]
    assert abs(rebuilt["mission_time_s"] - summary["mission_time_s"]) <= 0.1
    for node, bits in summary["bits_collected"].items():
        assert abs(rebuilt["bits_collected"][node] - bits) <= 1e-3 * max(bits, 1.0), node
    # from 10 Hz recorded truth against 50 Hz truth.jsonl
    assert abs(rebuilt["min_obstacle_clearance_m"] - summary["min_obstacle_clearance_m"]) <= 0.5
    assert abs(rebuilt["max_speed_m_s"] - summary["max_speed_m_s"]) <= 0.02 * summary["max_speed_m_s"]
    assert rebuilt["altitude_range_m"] == pytest.approx(summary["altitude_range_m"], abs=0.5)
    assert rebuilt["replans"] == summary["replans"] and rebuilt["planner"] == summary["planner"]
    for fig in ("fig4_7_paths.png", "fig5_remaining_data.png", "fig6_rate.png", "fig9_speed.png"):
        assert (report / fig).stat().st_size > 10_000, fig
    assert rebuilt["report"]["positions_from"].startswith("ground truth")
    # a real vehicle's recording: the companion's alone, no ground truth (its own telemetry and counted bits)
    (alone / "sim.rrd").unlink()
    alone_summary = _report(alone / "companion.rrd", scratch / "report-companion")
    assert alone_summary["report"]["positions_from"].startswith("the companion's telemetry")
    assert alone_summary["completed"] == summary["completed"]
    assert abs(alone_summary["mission_time_s"] - summary["mission_time_s"]) <= 0.1
    for node, bits in summary["bits_collected"].items():  # what the companion counted from the radio's reports
        assert abs(alone_summary["bits_collected"][node] - bits) <= 0.02 * bits, node
    assert abs(alone_summary["max_speed_m_s"] - summary["max_speed_m_s"]) <= 0.05 * summary["max_speed_m_s"]
    return rebuilt


def wait_status(out: Path, until, timeout_s: float = 400.0, name: str = "reference") -> bool:
    """Block until one of the companion's Zenoh status messages (a dict) satisfies ``until``; False on timeout."""
    import zenoh

    from companion.model import bus

    cfg = out / "zenoh-hub.json5"
    end = time.monotonic() + timeout_s
    while not cfg.exists() and time.monotonic() < end:
        time.sleep(0.1)
    if not cfg.exists():
        return False
    port = json.loads(cfg.read_text())["listen"]["endpoints"][0].rsplit(":", 1)[1]
    session = zenoh.open(bus.config(bus.Role.PEER, endpoint=f"tcp/127.0.0.1:{port}"))
    seen = threading.Event()

    def on(sample) -> None:
        if until(json.loads(sample.payload.to_bytes())):
            seen.set()

    sub = session.declare_subscriber(f"corridor/{name}/uav/*/status", on)
    try:
        return seen.wait(max(0.0, end - time.monotonic()))
    finally:
        sub.undeclare()
        session.close()


def wait_mission_time(out: Path, mission_time_s: float, timeout_s: float = 400.0, name: str = "reference") -> bool:
    """Block until the companion's Zenoh status says the mission has run ``mission_time_s``."""

    def flown(status: dict) -> bool:
        return status.get("phase") == "fly" and float(status.get("mission_time_s") or 0.0) >= mission_time_s

    return wait_status(out, flown, timeout_s, name)
