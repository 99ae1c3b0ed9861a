"""``corridor preflight``: the go/no-go table from what the autopilot and the sensing network say.

The assessment is checked on hand-built observations (known answers); the whole
command against the built-in simulator (go, and no-go for a mission whose origin
is 5 km from the autopilot's home) and against the real PX4 SITL, whose default
COM_OBL_RC_ACT would fight the plan.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS

from companion import autopilot_sitl
from companion.flight.autopilots import PROFILES, AutopilotKind
from companion.model.frames import enu_to_geodetic
from companion.model.mission import Mission
from companion.preflight import Observation, Status, assess, go
from companion.sitl import free_port
from sim.missionfile import dumps

REFERENCE = MISSIONS / "reference.toml"
SIM = [sys.executable, "-m", "companion.cli", "sim"]


def healthy(mission: Mission, kind: AutopilotKind = AutopilotKind.PX4) -> Observation:
    """What a ready PX4 on the reference mission's start says."""
    obs = Observation(listen_s=5.0, profile=PROFILES[kind], autopilot_version=(1, 16, 0), messages=600, lost=0)
    obs.home_geodetic = enu_to_geodetic(mission.origin, (0.0, 0.0, 0.0))
    obs.gps_fix, obs.satellites = 3, 12
    obs.sensors = (0xFFFF, 0xFFFF, 0xFFFF)
    obs.params = {
        "COM_OBL_RC_ACT": 5.0,
        "GF_ACTION": 2.0,
        "GF_MAX_HOR_DIST": 0.0,
        "GF_MAX_VER_DIST": 0.0,
        "COM_OF_LOSS_T": 1.0,
        "MPC_XY_VEL_MAX": 30.0,
        "MPC_Z_VEL_MAX_UP": 30.0,
        "MPC_Z_VEL_MAX_DN": 30.0,
        "MPC_ACC_HOR_MAX": 7.0,
        "MPC_TILTMAX_AIR": 60.0,
    }
    obs.timesync_rtt_ms = 1.0
    obs.zenoh_open, obs.zenoh_peers = True, 1
    obs.report_age_s = {"node/n1": 0.1, "jammer/j1": 0.2, "jammer/j2": 0.3}
    obs.free_bytes = 10**10
    return obs


def rows(checks) -> dict[str, tuple[Status, str]]:
    return {c.name: (c.status, c.value + " " + c.detail) for c in checks}


def test_a_ready_vehicle_is_go() -> None:
    mission = Mission.from_file(REFERENCE)
    checks = assess(mission, healthy(mission))
    assert go(checks), [c for c in checks if c.status is not Status.GO]
    assert all(c.status is Status.GO for c in checks)


def test_each_fault_is_named() -> None:
    mission = Mission.from_file(REFERENCE)
    far = healthy(mission)
    far.home_geodetic = enu_to_geodetic(mission.origin, (5000.0, 0.0, 0.0))
    status, text = rows(assess(mission, far))["home"]
    assert status is Status.NO_GO and "5000 m" in text and "outside the mission's geofence" in text

    obs = healthy(mission)
    obs.params["COM_OBL_RC_ACT"] = 0.0  # PX4's default: Position mode on a lost offboard stream
    status, text = rows(assess(mission, obs))["COM_OBL_RC_ACT"]
    assert status is Status.WARN and "would fight the plan" in text  # limits = set: the companion sets it
    strict = Mission.from_dict({**tomllib.loads(REFERENCE.read_text()), "autopilot": {"limits": "refuse"}})
    assert rows(assess(strict, obs))["COM_OBL_RC_ACT"][0] is Status.NO_GO

    obs = healthy(mission)
    obs.params["GF_MAX_HOR_DIST"] = 500.0  # the geofence's far corner is 1 km from home
    status, text = rows(assess(mission, obs))["GF_MAX_HOR_DIST"]
    assert status is Status.NO_GO and "would fight the plan" in text
    obs.params["GF_ACTION"] = 1.0  # warning only: the fence does not act
    assert rows(assess(mission, obs))["GF_MAX_HOR_DIST"][0] is Status.GO

    obs = healthy(mission)
    obs.params["GF_MAX_VER_DIST"] = 40.0  # below the 60 m ceiling
    assert rows(assess(mission, obs))["GF_MAX_VER_DIST"][0] is Status.NO_GO

    obs = healthy(mission)
    obs.report_age_s["jammer/j2"] = None
    obs.gps_fix = 2
    obs.lost = 400
    obs.free_bytes = 10**6
    checks = rows(assess(mission, obs))
    for name in ("report jammer/j2", "GPS", "link", "disk"):
        assert checks[name][0] is Status.NO_GO, name

    obs = healthy(mission)
    obs.params["MPC_XY_VEL_MAX"] = 12.0  # slower than the plan's 25 m/s
    assert rows(assess(mission, obs))["MPC_XY_VEL_MAX"][0] is Status.WARN  # set: raised for the flight
    assert assess(Mission.from_file(REFERENCE), Observation(listen_s=5.0))[0].status is Status.NO_GO  # silence


def _zenoh_pair(tmp: Path) -> tuple[Path, Path]:
    port = free_port()
    common = {"mode": "peer", "scouting": {"multicast": {"enabled": False}}}
    hub, peer = tmp / "hub.json5", tmp / "peer.json5"
    hub.write_text(json.dumps({**common, "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}))
    peer.write_text(
        json.dumps({**common, "listen": {"endpoints": []}, "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]}})
    )
    return hub, peer


def preflight(mission: Path, url: str, zenoh: Path | None, tmp: Path, listen_s: float = 4.0):
    cmd = [sys.executable, "-m", "companion.cli", "preflight", str(mission), "--mavlink", url]
    cmd += ["--out", str(tmp / "rec"), "--listen-s", str(listen_s)] + (["--zenoh", str(zenoh)] if zenoh else [])
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)


@pytest.mark.sitl
def test_preflight_against_the_simulator(tmp_path: Path) -> None:
    hub, peer = _zenoh_pair(tmp_path)
    port = free_port()
    sim = subprocess.Popen(
        [*SIM, str(REFERENCE), "--mavlink", f"udpout:127.0.0.1:{port}", "--zenoh", str(peer)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        run = preflight(REFERENCE, f"udpin:127.0.0.1:{port}", hub, tmp_path)
        assert run.returncode == 0, run.stdout + run.stderr
        assert run.stdout.rstrip().endswith("verdict: GO")
        assert "px4 1.15.0" in run.stdout and "report jammer/j2" in run.stdout
        # the same autopilot, a mission whose origin is 5 km north of it
        data = tomllib.loads(REFERENCE.read_text())
        data["origin"]["lat_deg"] += 5000.0 / 111_195.0
        moved = tmp_path / "moved.toml"
        moved.write_text(dumps(data))
        run = preflight(moved, f"udpin:127.0.0.1:{port}", hub, tmp_path)
        assert run.returncode == 1, run.stdout + run.stderr
        home = next(line for line in run.stdout.splitlines() if " home " in line)
        assert home.startswith("NO-GO") and "outside the mission's geofence" in home
        assert 4900 <= float(home.split(" m from")[0].split()[-1]) <= 5100
        assert "verdict: NO-GO (home" in run.stdout
    finally:
        sim.terminate()
        sim.wait(20)


@pytest.mark.autopilot
@pytest.mark.skipif(not autopilot_sitl.available(AutopilotKind.PX4), reason="PX4 SITL not in ../shared/autopilots")
def test_preflight_against_px4_sitl(tmp_path: Path) -> None:
    """PX4 1.16 SIH with its defaults: COM_OBL_RC_ACT = 0 would fight the plan (the companion sets it)."""
    mission = Mission.from_file(REFERENCE)
    px4 = autopilot_sitl.start_px4(mission, tmp_path / "px4", 0)
    try:
        time.sleep(5.0)  # boot
        run = preflight(REFERENCE, px4.companion_url, None, tmp_path, listen_s=10.0)
    finally:
        px4.stop()
    out = run.stdout
    table = {
        line.split()[1]: line
        for line in out.splitlines()
        if line.split()[:1] and line.split()[0] in ("GO", "WARN", "NO-GO")
    }
    assert "px4 1.16" in table["autopilot"], out
    assert table["COM_OBL_RC_ACT"].startswith("WARN") and "would fight the plan" in table["COM_OBL_RC_ACT"], out
    assert table["home"].startswith("GO"), out  # PX4's home is the mission's start
    # hundreds of messages a second; PX4 SIH skips some when its send buffer is full on a loaded machine (0.5–12 %
    # here): GO or WARN, never NO-GO
    assert not table["link"].startswith("NO-GO") and int(table["link"].split()[2]) >= 100, out
    for name in ("GF_ACTION", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST", "COM_OF_LOSS_T", "link", "GPS"):
        assert name in table, (name, out)
    # nobody publishes reports here: no-go for that reason, and the exit code says so
    assert run.returncode == 1 and "verdict: NO-GO" in out and "Zenoh" in out.splitlines()[-1]


def test_the_simulator_acts_on_the_fence_parameters_preflight_reads() -> None:
    """The built-in simulator's GF_MAX_HOR_DIST (PX4's meaning): beyond it from home, GF_ACTION (5: land)."""
    from sim.px4.autopilot import Autopilot, Mode

    ap = Autopilot(Mission.from_file(REFERENCE))
    assert ap.set_param("GF_MAX_HOR_DIST", 40.0) and ap.set_param("GF_ACTION", 5.0)
    t, dt = 0.0, 0.004
    ap.arm()
    ap.takeoff(20.0)
    while ap.state.position_m[2] < 19.0 and t < 30.0:
        t += dt
        ap.tick(t, dt)
    ap.goto(ap.home_m + np.array([100.0, 0.0, 20.0]))
    reached = 0.0
    while ap.mode is not Mode.LAND and t < 60.0:
        t += dt
        ap.tick(t, dt)
        reached = max(reached, float(np.hypot(*(ap.state.position_m[:2] - ap.home_m[:2]))))
    assert ap.mode is Mode.LAND and 25.0 < reached < 60.0, (ap.mode, reached)
