"""MAVLink 2 signing: the key file's checks, a timestamp that never goes back, and a signed flight that a
third process on the same links (unsigned, or signed with the wrong key) cannot disturb."""

from __future__ import annotations

import json
import os
import re
import stat
import time
from pathlib import Path

import numpy as np
import pytest
from flights import check_flight, run_sitl, truth_rows, wait_mission_time
from simproc import free_port

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.model import signing
from companion.model.signing import SigningError, SigningKey

KEY = bytes(range(32))


def test_key_file_checks(tmp_path: Path) -> None:
    path = tmp_path / "key"
    key = signing.write_key(path, KEY)
    assert SigningKey.load(path) == key and oct(path.stat().st_mode & 0o777) == "0o600"
    raw = tmp_path / "raw"
    raw.write_bytes(KEY)
    raw.chmod(0o600)
    assert SigningKey.load(raw).secret == KEY
    raw.chmod(0o644)
    with pytest.raises(SigningError, match="readable by others"):
        SigningKey.load(raw)
    short = tmp_path / "short"
    short.write_bytes(b"x" * 10)
    short.chmod(0o600)
    with pytest.raises(SigningError, match="32 bytes"):
        SigningKey.load(short)
    with pytest.raises(SigningError, match="cannot read"):
        SigningKey.load(tmp_path / "missing")


def test_timestamp_never_goes_back(tmp_path: Path) -> None:
    key = signing.write_key(tmp_path / "key", KEY)
    conn = mavutil.mavlink_connection("udpout:127.0.0.1:9", source_system=1)
    now = 1_800_000_000.0
    signing.setup(conn, key, now)
    first = conn.mav.signing.timestamp
    assert first == signing.clock_ticks(now)
    conn.mav.signing.timestamp += 5_000_000  # 50 s of signed traffic
    signing.persist_timestamp(key, conn)
    later = conn.mav.signing.timestamp
    conn.close()
    # restarted with the clock set back an hour: the persisted timestamp wins
    assert signing.initial_timestamp(key, now - 3600.0) == later + 1


def test_the_persisted_timestamp_is_written_whole_and_private(tmp_path: Path) -> None:
    key = signing.write_key(tmp_path / "key", KEY)
    key.timestamp_path.write_text("12\n")
    os.chmod(key.timestamp_path, 0o644)
    conn = mavutil.mavlink_connection("udpout:127.0.0.1:9", source_system=1)
    signing.setup(conn, key, 1_800_000_000.0)
    signing.persist_timestamp(key, conn)
    ts = conn.mav.signing.timestamp
    conn.close()
    assert key.timestamp_path.read_text() == f"{ts}\n"
    # a new file renamed over the old one (a reader saw the old or the new, never a mix), created owner-only
    assert stat.S_IMODE(key.timestamp_path.stat().st_mode) == 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["key", key.timestamp_path.name])


def attack(out: Path, gcs_port: int, seconds: float = 6.0) -> None:
    """From mission time 10 s: disarm, Hold, Land, RTL and setpoints to the simulator's GCS port, unsigned and
    wrongly signed; forged autopilot heartbeats (landing, disarmed) to the companion's own UDP port."""
    assert wait_mission_time(out, 10.0)
    text = (out / "companion.log").read_text()
    companion_port = int(re.search(r"autopilot on udpin:127\.0\.0\.1:(\d+)", text).group(1))
    unsigned = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    wrong = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gcs_port}", source_system=254, source_component=190)
    wrong.setup_signing(bytes(32 * [7]), sign_outgoing=True)
    forger = mavutil.mavlink_connection(f"udpout:127.0.0.1:{companion_port}", source_system=1, source_component=1)
    land_mode = (4 << 16) | (6 << 24)
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            for c in (unsigned, wrong):
                m = c.mav
                m.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                m.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
                m.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (4 << 16) | (3 << 24))
                m.command_long_send(1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
                m.command_long_send(1, 1, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0, 0, 0, 0)
                m.set_position_target_local_ned_send(
                    0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0FF8, 0, 0, -5, 0, 0, 0, 0, 0, 0, 0, 0
                )
            forger.mav.heartbeat_send(
                mavlink.MAV_TYPE_QUADROTOR,
                mavlink.MAV_AUTOPILOT_PX4,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                land_mode,
                mavlink.MAV_STATE_ACTIVE,
            )
            time.sleep(0.1)
    finally:
        for c in (unsigned, wrong, forger):
            c.close()


@pytest.mark.sitl
@pytest.mark.slow
def test_signed_flight_ignores_strangers(tmp_path: Path) -> None:
    key = signing.write_key(tmp_path / "mavlink.key", KEY)
    gcs_port = free_port()
    out = tmp_path / "flight"
    code, stdout = run_sitl(
        out,
        "--signing-key",
        str(key.path),
        "--gcs-port",
        str(gcs_port),
        during=lambda o: attack(o, gcs_port),
    )
    assert code == 0, stdout + (out / "companion.log").read_text()
    summary = check_flight(out)
    assert summary["mavlink_signing"] and summary["unsigned_rejected"] > 10  # the forged heartbeats
    # the simulator dropped every unsigned or wrongly signed command and setpoint (its counters)
    assert summary["world"]["mavlink_rejected"].get("unsigned", 0) > 50
    # and nothing changed: armed and in Offboard through the attack, no setpoint of the stranger's followed
    companion = json.loads((out / "companion.json").read_text())
    start = companion["mission_start_wall_s"]
    rows = [r for r in truth_rows(out) if start + 10.0 <= r["wall_s"] <= start + 17.0]
    assert rows and all(r["armed"] and r["mode"] == "OFFBOARD" for r in rows)
    assert np.min([r["position_m"][2] for r in rows]) > 20.0
    assert signing.SigningKey.load(key.path).timestamp_path.exists()
