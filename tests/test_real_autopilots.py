"""The companion, unchanged, flies the real PX4 v1.16 SIH and ArduCopter 4.5.7 SITL (../shared/autopilots).

``corridor sitl --autopilot px4|ardupilot`` starts the autopilot with its own
physics, ``corridor world`` on its telemetry and ``corridor companion`` on its
companion link; every check reads the autopilot's own position log (the world's
truth.jsonl, from the autopilot's GLOBAL_POSITION_INT) with the same independent
checks as the built-in SITL test. Each test uses its own SITL instance (ports),
so they run side by side.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS
from flights import MAX_GAP_MS, check_flight, run_sitl, truth_rows, wait_mission_time, wait_status

from companion import autopilot_sitl
from companion.flight.autopilots import AutopilotKind

pytestmark = [pytest.mark.sitl, pytest.mark.slow, pytest.mark.autopilot]
KINDS = [
    pytest.param(
        kind,
        marks=pytest.mark.skipif(
            not autopilot_sitl.available(AutopilotKind(kind)), reason=f"{kind} SITL not in ../shared/autopilots"
        ),
    )
    for kind in ("px4", "ardupilot")
]
INSTANCE = {"complete": 1, "stop": 2, "refuse": 3}


def fly(kind: str, out: Path, role: str, *extra: str, during=None, mission: Path = MISSIONS / "reference.toml"):
    return run_sitl(
        out,
        "--autopilot",
        kind,
        "--instance",
        str(INSTANCE[role]),
        *extra,
        during=during,
        mission=mission,
        timeout_s=900.0,
    )


def log_of(out: Path) -> str:
    path = out / "companion.log"
    return path.read_text() if path.exists() else ""


@pytest.mark.parametrize("kind", KINDS)
def test_reference_mission_completes_and_lands(kind: str, tmp_path: Path) -> None:
    out = tmp_path / kind
    code, stdout = fly(kind, out, "complete")
    assert code == 0, stdout + log_of(out)
    summary = check_flight(out)
    assert summary["completed"] and summary["autopilot"] == kind
    assert summary["mission_time_s"] <= 1.5 * summary["lower_bound_s"] * 1.2
    # the companion set the limits the plan needs, and put them back after landing
    limits = summary["autopilot_limits"]
    assert limits["policy"] == "set" and limits["restored"] and not limits["not_restored"]
    speed_param = "MPC_XY_VEL_MAX" if kind == "px4" else "WPNAV_SPEED"
    assert speed_param in limits["restored"]
    # landing at the end: the autopilot's own log ends on the ground, disarmed, at the end point
    rows = truth_rows(out)
    last = rows[-1]
    assert not last["armed"] and last["position_m"][2] < 1.0
    assert np.hypot(last["position_m"][0] - 1000.0, last["position_m"][1] - 200.0) < 5.0


def freeze_companion(out: Path, at_mission_s: float = 15.0, freeze_s: float = 4.0) -> None:
    """SIGSTOP the companion mid-flight (its setpoints stop), SIGCONT it ``freeze_s`` later."""
    assert wait_mission_time(out, at_mission_s)
    pids = subprocess.run(
        ["pgrep", "-f", f"companion.cli companion .*--out {out}"], capture_output=True, text=True
    ).stdout.split()
    assert len(pids) == 1, pids
    pid = int(pids[0])
    t_stop = time.time()
    subprocess.run(["kill", "-STOP", str(pid)], check=True)
    time.sleep(freeze_s)
    subprocess.run(["kill", "-CONT", str(pid)], check=True)
    (out / "freeze.json").write_text(json.dumps({"stop_wall_s": t_stop, "cont_wall_s": time.time()}))


@pytest.mark.parametrize("kind", KINDS)
def test_setpoints_stopping_mid_flight(kind: str, tmp_path: Path) -> None:
    out = tmp_path / kind
    code, stdout = fly(kind, out, "stop", during=freeze_companion)
    freeze = json.loads((out / "freeze.json").read_text())
    rows = truth_rows(out)
    wall = np.array([r["wall_s"] for r in rows])
    pos = np.array([r["position_m"] for r in rows])
    vel = np.array([r["velocity_m_s"] for r in rows])
    during = (wall >= freeze["stop_wall_s"]) & (wall <= freeze["cont_wall_s"])
    modes = [r["mode"] for r, d in zip(rows, during, strict=True) if d]
    assert during.sum() > 50
    alt0 = pos[during][0, 2]
    if kind == "px4":
        # PX4 leaves Offboard for Hold (COM_OBL_RC_ACT = 5, set by the companion) within ~COM_OF_LOSS_T
        first_hold = next(
            w for w, r in zip(wall, rows, strict=True) if w >= freeze["stop_wall_s"] and r["mode"] == "AUTO.LOITER"
        )
        assert first_hold - freeze["stop_wall_s"] < 2.5
    else:
        # ArduPilot stays in Guided, flies on for GUID_TIMEOUT (1 s, set by the companion), then holds
        assert set(modes) == {"GUIDED"}
        assert np.linalg.norm(vel[during][-1]) < 0.6 * np.linalg.norm(vel[during][0]) + 1.0
    # either way it holds its altitude (it does not sink, as PX4's default Position fallback would without RC): the
    # drop is at most the descent it was making, carried on for ~1 s and braked at 2.5 m/s² (ArduCopter flies the
    # last velocity target for GUID_TIMEOUT; CI saw 5.2 m from a descending plan), then it climbs back to the target
    vz0 = min(float(vel[during][0, 2]), 0.0)
    allowed_m = 5.0 + abs(vz0) * 1.0 + vz0**2 / (2 * 2.5)
    assert pos[during][:, 2].min() > alt0 - allowed_m, (alt0, pos[during][:, 2].min(), vz0)
    # the companion noticed, recovered from where the vehicle was and completed with all data
    assert code == 0, stdout + log_of(out)
    summary = check_flight(out, max_gap_ms=(freeze["cont_wall_s"] - freeze["stop_wall_s"]) * 1e3 + MAX_GAP_MS)
    assert summary["recoveries"] >= 1 and summary["completed"]
    assert "recovering" in log_of(out)


@pytest.mark.parametrize("kind", KINDS)
def test_refused_limit_parameter(kind: str, tmp_path: Path) -> None:
    """With ``[autopilot] limits = "refuse"``, the autopilot's default speed limit stops the start, by name."""
    text = (MISSIONS / "reference.toml").read_text().replace("[planner]", '[autopilot]\nlimits = "refuse"\n\n[planner]')
    mission = tmp_path / "reference-refuse.toml"
    mission.write_text(text)
    out = tmp_path / kind
    code, stdout = fly(kind, out, "refuse", mission=mission)
    assert code != 0, stdout
    log = log_of(out)
    param = "MPC_XY_VEL_MAX = 12 m/s" if kind == "px4" else "WPNAV_SPEED = 10 m/s"
    lines = [line for line in log.splitlines() if line.startswith("corridor: refused:")]
    assert len(lines) == 1 and param in lines[0] and "horizontal speed 25 m/s" in lines[0], log
    # nothing was flown: never armed
    rows = truth_rows(out) if (out / "truth.jsonl").exists() else []
    assert not any(r["armed"] for r in rows)


INSTANCE |= {"outage": 6, "kill": 7}


@pytest.mark.parametrize("kind", KINDS)
def test_mavlink_outage_on_the_real_autopilot(kind: str, tmp_path: Path) -> None:
    """5 s of nothing either way through the relay: PX4 leaves Offboard for Hold, ArduCopter's Guided stops at
    GUID_TIMEOUT; the companion recovers from where the vehicle is and completes."""
    out = tmp_path / kind
    code, stdout = fly(kind, out, "outage", "--fault", "mavlink-outage@20s:5s")
    assert code == 0, stdout + log_of(out)
    summary = check_flight(out, max_gap_ms=5000.0)
    (fault,) = summary["faults"]
    assert fault["relay"]["dropped"] > 100 and fault["response"]["link_losses"] == 1
    assert fault["response"]["recoveries"] >= 1 and all(v == 0.0 for v in fault["bits_lost"].values())
    if kind == "px4":  # its failsafe, seen in its own telemetry
        start = json.loads((out / "companion.json").read_text())["mission_start_wall_s"]
        modes = {r["mode"] for r in truth_rows(out) if start + 22.5 <= r["wall_s"] <= start + 25.0}
        assert any("LOITER" in m for m in modes), modes


@pytest.mark.parametrize("kind", KINDS)
def test_companion_kill_on_the_real_autopilot(kind: str, tmp_path: Path) -> None:
    """SIGKILL at 25 s, restart 2 s later with --resume: attached in the air, no second take-off, completes."""
    out = tmp_path / kind
    code, stdout = fly(kind, out, "kill", "--fault", "companion-kill@25s")
    assert code == 0, stdout + log_of(out)
    summary = check_flight(out)
    (fault,) = summary["faults"]
    assert fault["response"]["resumed"] and fault["response"]["attached_in_air"]
    rows = truth_rows(out)
    armed = np.array([r["armed"] for r in rows], dtype=int)
    assert np.count_nonzero(np.diff(armed) == 1) <= 1  # armed once
    # the parameters changed by the first companion are restored by the second, to their values before it
    limits = summary["autopilot_limits"]
    assert limits["restored"] and not limits["not_restored"]


INSTANCE |= {"land": 8}
#: The autopilot's landing mode, as its telemetry (truth.jsonl) names it.
LAND_MODE = {"px4": "AUTO.LAND", "ardupilot": "LAND"}


def land_during_the_climb(kind: str, out: Path, at_m: float = 10.0) -> None:
    """Once the companion's status shows the climb ``at_m`` up, switch the autopilot to its landing from a second,
    ground-station link, as its own failsafe would (PX4: NAV_LAND to its GCS port, as system instance + 1;
    ArduCopter: mode LAND on SERIAL2)."""
    from pymavlink import mavutil

    def climbing(status: dict) -> bool:
        return status.get("phase") == "takeoff" and (status.get("position_m") or [0.0, 0.0, 0.0])[2] > at_m

    assert wait_status(out, climbing, timeout_s=300.0)
    instance = INSTANCE["land"]
    if kind == "px4":
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{18570 + instance}", source_system=255)
        target, command, params = instance + 1, mavutil.mavlink.MAV_CMD_NAV_LAND, [0.0] * 7
    else:
        gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{5763 + 10 * instance}", source_system=255)
        target, command = 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE
        params = [float(mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 9.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # LAND
    try:
        for _ in range(5):  # UDP: said a few times (the mode is idempotent)
            gcs.mav.command_long_send(target, 1, command, 0, *params)
            time.sleep(0.5)
    finally:
        gcs.close()
    (out / "land.json").write_text(json.dumps({"sent_wall_s": time.time()}))


@pytest.mark.parametrize("kind", KINDS)
def test_an_autopilot_landing_during_the_climb_ends_the_mission(kind: str, tmp_path: Path) -> None:
    """The autopilot switches to its landing 10 m into the climb (PX4's sensor-timeout failsafe did so in CI): the
    companion ends the mission as a failed takeoff that names the mode, lets the autopilot land, never takes the
    vehicle back, and restores its parameters on the ground."""
    out = tmp_path / kind
    code, stdout = fly(kind, out, "land", during=lambda o: land_during_the_climb(kind, o))
    assert code != 0, stdout
    assert (out / "land.json").exists(), stdout + log_of(out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit"] == "takeoff failed" and not summary["completed"], summary["exit"]
    failed = [line for line in log_of(out).splitlines() if "takeoff failed: the autopilot switched to" in line]
    assert failed and LAND_MODE[kind] in failed[0], log_of(out)
    rows = truth_rows(out)
    armed = [r for r in rows if r["armed"]]
    first_land = next(k for k, r in enumerate(armed) if r["mode"] == LAND_MODE[kind])
    assert all(r["mode"] == LAND_MODE[kind] for r in armed[first_land:])  # its landing, not taken back
    # the climb to 60 m was not carried on (ArduCopter, climbing at 5 m/s, brakes by 27 m after the switch at 10 m)
    assert max(r["position_m"][2] for r in rows) < 45.0
    assert not rows[-1]["armed"] and rows[-1]["position_m"][2] < 1.0  # landed and disarmed, and the log ends there
    limits = summary["autopilot_limits"]
    assert limits["restored"] and not limits["not_restored"]
