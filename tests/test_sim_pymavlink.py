"""The simulator as PX4 on the wire, driven by pymavlink over real UDP."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS
from simproc import SimProcess

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

pytestmark = pytest.mark.sitl
NAN = math.nan
OFFBOARD, AUTO, LOITER = 6, 4, 3


class Client:
    def __init__(self, port: int) -> None:
        self.m = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=42, source_component=191, dialect="common"
        )
        hb = self.m.wait_heartbeat(timeout=15)
        assert hb is not None and hb.get_srcSystem() == 1 and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4

    def command(self, cmd: int, *params: float, timeout_s: float = 3.0) -> int:
        p = [*params] + [NAN] * (7 - len(params))
        self.m.mav.command_long_send(1, 1, cmd, 0, *p)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            ack = self.m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
            if ack is not None and ack.command == cmd:
                assert (ack.target_system, ack.target_component) == (42, 191)
                return ack.result
        raise AssertionError(f"no COMMAND_ACK for {cmd}")

    def wait(self, kind: str, timeout_s: float = 5.0, cond=None):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            msg = self.m.recv_match(type=kind, blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcSystem() == 1 and (cond is None or cond(msg)):
                return msg
        return None

    def mode(self, timeout_s: float = 3.0) -> tuple[int, int]:
        hb = self.wait("HEARTBEAT", timeout_s)
        assert hb is not None
        return (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF

    def setpoint(
        self, north: float, east: float, down: float, mask: int = 0x09F8, frame: int = 1, vel: tuple = (0.0, 0.0, 0.0)
    ) -> None:
        self.m.mav.set_position_target_local_ned_send(0, 1, 1, frame, mask, north, east, down, *vel, 0, 0, 0, 0, 0)

    def position(self) -> np.ndarray:
        msg = self.wait("LOCAL_POSITION_NED", 3.0)
        assert msg is not None
        return np.array([msg.x, msg.y, msg.z])

    def take_off(self, altitude_m: float = 10.0) -> None:
        assert self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert self.command(mavlink.MAV_CMD_NAV_TAKEOFF) == 0
        assert self.wait("LOCAL_POSITION_NED", 20.0, lambda m: m.z < -(altitude_m - 0.5)) is not None


@pytest.fixture
def sim(tmp_path: Path):
    with SimProcess(MISSIONS / "reference.toml", tmp_path) as proc:
        yield proc
        assert proc.alive(), proc.log_path.read_text()


def test_every_command_is_acked(sim: SimProcess) -> None:
    c = Client(sim.mavlink_port)
    hb_id = mavlink.MAVLINK_MSG_ID_HEARTBEAT
    assert c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20_000) == 0
    assert c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, hb_id, 0) == 0
    assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    version = c.wait("AUTOPILOT_VERSION")
    assert version is not None and version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert c.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == 0
    assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION) == 0
    home = c.wait("HOME_POSITION")
    assert home is not None and home.latitude == pytest.approx(32.06e7, abs=2)
    assert c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, AUTO, LOITER) == 0
    assert c.command(31_000) == mavlink.MAV_RESULT_UNSUPPORTED
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0  # NaN params 2–7
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0  # retried: idempotent
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF) == 0  # all NaN: MIS_TAKEOFF_ALT
    assert c.wait("LOCAL_POSITION_NED", 15.0, lambda m: m.z < -9.5) is not None
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_DENIED  # not in the air
    assert c.command(mavlink.MAV_CMD_NAV_LAND) == 0
    # SET_MODE (no ack in the spec; PX4 answers with one)
    c.m.mav.set_mode_send(1, 1, (AUTO << 16) | (LOITER << 24))
    assert c.wait("COMMAND_ACK", 3.0, lambda m: m.command == mavlink.MAV_CMD_DO_SET_MODE) is not None
    # parameters
    c.m.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    value = c.wait("PARAM_VALUE", 3.0, lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert value is not None and value.param_value == pytest.approx(10.0)
    c.m.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.8, mavlink.MAV_PARAM_TYPE_REAL32)
    value = c.wait("PARAM_VALUE", 3.0, lambda m: m.param_id == "COM_OF_LOSS_T")
    assert value is not None and value.param_value == pytest.approx(0.8)
    c.m.mav.param_request_list_send(1, 1)
    assert c.wait("PARAM_VALUE", 3.0, lambda m: m.param_id == "MIS_TAKEOFF_ALT") is not None
    # ping, mission list, timesync
    c.m.mav.ping_send(123_456, 7, 0, 0)
    pong = c.wait("PING", 3.0)
    assert pong is not None and pong.seq == 7 and pong.time_usec == 123_456 and pong.target_system == 42
    c.m.mav.mission_request_list_send(1, 1, 0)
    count = c.wait("MISSION_COUNT", 3.0)
    assert count is not None and count.count == 0
    c.m.mav.timesync_send(0, 99)
    ts = c.wait("TIMESYNC", 3.0, lambda m: m.ts1 == 99)
    assert ts is not None and ts.tc1 > 0


def test_offboard_refused_without_a_setpoint_stream(sim: SimProcess) -> None:
    c = Client(sim.mavlink_port)
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, OFFBOARD, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert c.mode() == (AUTO, LOITER)


def test_setpoint_loss_drops_to_hold_within_1_5_s(sim: SimProcess) -> None:
    c = Client(sim.mavlink_port)
    c.take_off()
    for _ in range(30):
        c.setpoint(5.0, 0.0, -12.0)
        time.sleep(0.05)
    assert c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, OFFBOARD, 0) == 0
    in_offboard = False
    for _ in range(60):  # keep streaming while watching the heartbeat for Offboard
        c.setpoint(5.0, 0.0, -12.0)
        hb = c.m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.05)
        if hb is not None and hb.get_srcSystem() == 1 and (hb.custom_mode >> 16) & 0xFF == OFFBOARD:
            in_offboard = True
    assert in_offboard
    stopped = time.monotonic()  # the last setpoint went out just now
    hb = c.wait("HEARTBEAT", 3.0, lambda m: (m.custom_mode >> 16) & 0xFF == AUTO)
    assert hb is not None and (hb.custom_mode >> 24) & 0xFF == LOITER
    assert time.monotonic() - stopped <= 1.5
    text = c.wait("STATUSTEXT", 2.0, lambda m: "offboard" in m.text.lower())
    assert text is not None


def _random_message(rng: np.random.Generator, classes: list):
    cls = classes[rng.integers(len(classes))]
    values = []
    for ftype, length in zip(cls.fieldtypes, cls.array_lengths, strict=True):
        n = max(length, 1)
        if ftype == "char":
            values.append(bytes(rng.integers(0, 256, n, dtype=np.uint8)))
            continue
        if ftype in ("float", "double"):
            pool = np.r_[rng.normal(0, 1e3, n), [np.nan, np.inf, -np.inf, 1e30][: rng.integers(0, 2)]]
            vals = [float(x) for x in rng.choice(pool, n)]
        else:
            bits = int(ftype.replace("uint", "").replace("int", "").replace("_t", ""))
            lo, hi = (0, 2**bits) if ftype.startswith("u") else (-(2 ** (bits - 1)), 2 ** (bits - 1))
            vals = [
                int(rng.integers(lo, hi, dtype=np.int64 if bits < 64 else np.uint64)) if bits < 64 else 0
                for _ in range(n)
            ]
        values.append(vals if length else vals[0])
    return cls(*values)


def test_bad_input_never_moves_or_crashes_the_vehicle(sim: SimProcess) -> None:
    c = Client(sim.mavlink_port)
    c.take_off()
    time.sleep(2.0)
    before = c.position()
    # non-finite, wrong frame, nonsense masks, unknown commands, malformed values
    c.setpoint(NAN, 0.0, -10.0)
    c.setpoint(math.inf, 0.0, -10.0)
    c.setpoint(50.0, 0.0, -10.0, frame=mavlink.MAV_FRAME_GLOBAL_INT)
    c.setpoint(50.0, 0.0, -10.0, mask=0x0FFF)  # everything ignored
    c.setpoint(50.0, 0.0, -10.0, mask=0x09FB)  # x and y ignored, z used: partial
    c.setpoint(1e9, 0.0, -10.0)
    assert c.wait("STATUSTEXT", 3.0, lambda m: "etpoint" in m.text) is not None
    assert c.command(mavlink.MAV_CMD_DO_SET_MODE, NAN, NAN, NAN) == mavlink.MAV_RESULT_DENIED
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 7.5) == mavlink.MAV_RESULT_DENIED
    assert c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 1e12, -5) == mavlink.MAV_RESULT_UNSUPPORTED
    assert c.command(60_000, *[1e38] * 7) == mavlink.MAV_RESULT_UNSUPPORTED
    # a burst of 10 000 random messages of random types with valid CRCs
    rng = np.random.default_rng(11)
    classes = [cls for cls in mavlink.mavlink_map.values() if cls.id not in (mavlink.MAVLINK_MSG_ID_HEARTBEAT,)]
    sent = 0
    for _ in range(40_000):
        if sent == 10_000:
            break
        try:
            msg = _random_message(rng, classes)
            c.m.mav.send(msg)
            sent += 1
        except Exception:
            continue
        if sent % 500 == 0:
            time.sleep(0.01)
    assert sent == 10_000
    time.sleep(1.0)
    assert sim.alive()
    hb = c.wait("HEARTBEAT", 3.0)
    assert hb is not None and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    after = c.position()
    assert np.linalg.norm(after - before) < 1.0
