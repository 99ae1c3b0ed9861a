"""One pymavlink client sequence, run against the built-in simulator and the real PX4 SITL, and what each answered.

The sequence is what a companion or a ground station does first: listen (which
streams, at which rates), read a parameter, ask for Offboard without a setpoint
stream, send an unknown command, arm, take off, pre-stream and enter Offboard,
stop the stream (how long until the failsafe, into which mode), land.
:func:`probe` returns the answers; :func:`compare` lists where two differ.

``python tests/conformance.py --px4-instance 5 --write docs/conformance.md``
runs both and writes the table.
"""

from __future__ import annotations

import argparse
import math
import os
import struct
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

STREAMS = (
    "HEARTBEAT",
    "LOCAL_POSITION_NED",
    "GLOBAL_POSITION_INT",
    "ATTITUDE",
    "ATTITUDE_QUATERNION",
    "SYS_STATUS",
    "EXTENDED_SYS_STATE",
    "BATTERY_STATUS",
    "HOME_POSITION",
    "VFR_HUD",
    "GPS_RAW_INT",
)
OFFBOARD = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
UNKNOWN_COMMAND = 31010  # MAV_CMD_USER_1


class Probe:
    def __init__(self, url: str) -> None:
        self.m = mavutil.mavlink_connection(url, source_system=1, source_component=191)
        self.acks: dict[int, int] = {}
        self.counts: dict[str, int] = {}
        self.custom_mode = 0
        self.armed = False
        self.z_ned = math.nan
        self.landed = 0
        self.params: dict[str, float] = {}
        self.texts: list[tuple[float, str]] = []  # (monotonic time received, text)
        self.target = 1  # the autopilot's system id (PX4 instance N is system N + 1)

    def pump(self, duration_s: float, setpoint: tuple[float, float, float] | None = None) -> None:
        end = time.monotonic() + duration_s
        next_sp = 0.0
        while time.monotonic() < end:
            if setpoint is not None and time.monotonic() >= next_sp:
                next_sp = time.monotonic() + 0.05
                self.m.mav.set_position_target_local_ned_send(
                    0, self.target, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, *setpoint, 0, 0, 0, 0, 0, 0, 0, 0
                )
            msg = self.m.recv_match(blocking=True, timeout=0.02)
            if msg is None or msg.get_srcComponent() != 1:
                continue
            kind = msg.get_type()
            self.counts[kind] = self.counts.get(kind, 0) + 1
            if kind == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                self.custom_mode = msg.custom_mode
                self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self.autopilot, self.vehicle_type = msg.autopilot, msg.type
            elif kind == "COMMAND_ACK":
                self.acks[msg.command] = msg.result
            elif kind == "LOCAL_POSITION_NED":
                self.z_ned = msg.z
            elif kind == "EXTENDED_SYS_STATE":
                self.landed = msg.landed_state
            elif kind == "PARAM_VALUE":
                value = msg.param_value
                if msg.param_type != mavlink.MAV_PARAM_TYPE_REAL32:
                    value = struct.unpack("<i", struct.pack("<f", value))[0]
                self.params[msg.param_id] = value
            elif kind == "STATUSTEXT":
                self.texts.append((time.monotonic(), str(msg.text)))

    def command(self, cmd: int, *params: float, setpoint=None, timeout_s: float = 3.0) -> int | None:
        self.acks.pop(cmd, None)
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(self.target, 1, cmd, 0, *p)
        end = time.monotonic() + timeout_s
        while cmd not in self.acks and time.monotonic() < end:
            self.pump(0.05, setpoint)
        return self.acks.get(cmd)

    @property
    def mode(self) -> tuple[int, int]:
        return (self.custom_mode >> 16) & 0xFF, (self.custom_mode >> 24) & 0xFF


def probe(url: str, home_amsl_m: float) -> dict:
    """Run the sequence on ``url`` (the autopilot's onboard link); every answer keyed by what was asked."""
    p = Probe(url)
    hb = p.m.wait_heartbeat(timeout=30)
    p.target = hb.get_srcSystem()
    out: dict = {}
    p.pump(1.0)
    p.counts.clear()
    t0 = time.monotonic()
    p.pump(5.0)
    listened = time.monotonic() - t0
    out["heartbeat"] = (p.autopilot, p.vehicle_type)
    out["streams_hz"] = {k: round(p.counts.get(k, 0) / listened, 1) for k in STREAMS}
    p.m.mav.param_request_read_send(p.target, 1, b"COM_OF_LOSS_T", -1)
    end = time.monotonic() + 5.0  # the reply, not a fixed wait: on a loaded host it can take over a second
    while "COM_OF_LOSS_T" not in p.params and time.monotonic() < end:
        p.pump(0.1)
    out["COM_OF_LOSS_T"] = p.params.get("COM_OF_LOSS_T")
    out["offboard_without_stream"] = p.command(mavlink.MAV_CMD_DO_SET_MODE, *OFFBOARD)
    p.pump(1.5)
    out["mode_after_offboard_without_stream"] = p.mode
    out["hold_on_ground"] = p.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
    p.pump(1.0)
    out["unknown_command"] = p.command(UNKNOWN_COMMAND)
    deadline = time.monotonic() + 60.0
    while True:  # PX4 refuses arming while its estimator settles: the first answers are recorded
        result = p.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        out.setdefault("arm_results", []).append(result)
        if result == mavlink.MAV_RESULT_ACCEPTED or time.monotonic() > deadline:
            break
        p.pump(1.0)
    results = out.pop("arm_results")
    out["arm_accepted"] = results[-1]
    out["arm_refusals"] = results[:-1]  # PX4 while its estimator settles: listed, not compared
    end = time.monotonic() + 3.0  # armed shows in the next HEARTBEAT: PX4 sends them at 1 Hz
    while not p.armed and time.monotonic() < end:
        p.pump(0.1)
    out["armed"] = p.armed
    out["takeoff"] = p.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 6), home_amsl_m + 10.0)
    end = time.monotonic() + 40.0
    while -p.z_ned < 9.0 and time.monotonic() < end:
        p.pump(0.2)
    p.pump(2.0)
    out["mode_after_takeoff"] = p.mode
    hold = (0.0, 0.0, -10.0)
    p.pump(1.5, hold)  # the pre-stream
    out["offboard_with_stream"] = p.command(mavlink.MAV_CMD_DO_SET_MODE, *OFFBOARD, setpoint=hold)
    end = time.monotonic() + 3.0  # the mode shows in the next HEARTBEAT (1 Hz), the stream going on meanwhile
    while p.mode != OFFBOARD[1:] and time.monotonic() < end:
        p.pump(0.1, hold)
    out["mode_offboard"] = p.mode
    t_stop = time.monotonic()

    def failsafe_text() -> float | None:
        return next((t for t, text in p.texts if t >= t_stop and "failsafe" in text.lower()), None)

    while p.mode == (6, 0) and failsafe_text() is None and time.monotonic() < t_stop + 10.0:
        p.pump(0.02)
    # the first sign of the failsafe: its STATUSTEXT (sent at once by both) or the mode in a HEARTBEAT
    seen = failsafe_text()
    out["failsafe_after_s"] = round((seen if seen is not None else time.monotonic()) - t_stop, 2)
    p.pump(2.0)
    out["mode_after_loss"] = p.mode
    z_loss = -p.z_ned
    p.pump(4.0)
    out["altitude_change_in_hold_m"] = round(-p.z_ned - z_loss, 2)
    out["land"] = p.command(mavlink.MAV_CMD_NAV_LAND)
    end = time.monotonic() + 60.0
    while p.armed and time.monotonic() < end:
        p.pump(0.5)
    out["disarmed_after_land"] = not p.armed
    out["landed_state"] = p.landed
    p.m.close()
    return out


#: Where the answers may differ and why (checked, not assumed: :func:`compare` reports the rest).
TOLERANCES = {"altitude_change_in_hold_m": 1.0}


#: Answers that are listed but not compared: arming refusals depend on how long the autopilot has been up; the
#: failsafe's delay is a known difference (PX4 1.16 SIH changes mode ~2 s after the last setpoint with
#: COM_OF_LOSS_T = 1 s, seen at its 1 Hz HEARTBEAT and sending no STATUSTEXT; the simulator at COM_OF_LOSS_T),
#: checked against its own bounds in tests/test_conformance.py.
INFORMATIONAL = {"arm_refusals", "failsafe_after_s"}


def compare(a: dict, b: dict) -> list[tuple[str, object, object]]:
    """(key, a's answer, b's answer) for every answer that differs beyond its tolerance."""
    out = []
    for key in a:
        if key in INFORMATIONAL:
            continue
        if key == "streams_hz":
            for stream in STREAMS:
                x, y = a[key][stream], b[key][stream]
                if (x > 0) != (y > 0):
                    out.append((f"stream {stream} (Hz)", x, y))
            continue
        x, y = a[key], b.get(key)
        tol = TOLERANCES.get(key)
        if tol is not None and x is not None and y is not None:
            if abs(x - y) > tol:
                out.append((key, x, y))
        elif x != y:
            out.append((key, x, y))
    return out


def main() -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from simproc import SimProcess

    from companion import autopilot_sitl
    from companion.model.mission import Mission

    ap = argparse.ArgumentParser()
    ap.add_argument("--px4-instance", type=int, default=5)
    ap.add_argument("--write", default=None)
    args = ap.parse_args()
    root = Path(__file__).resolve().parent.parent
    path = root / "missions" / "reference.toml"
    mission = Mission.from_file(path)
    home = autopilot_sitl.home_geodetic(mission)[2]
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        with SimProcess(path, Path(tmp)) as sim:
            builtin = probe(f"udpin:127.0.0.1:{sim.mavlink_port}", home)
        px4 = autopilot_sitl.start_px4(mission, Path(tmp) / "px4", args.px4_instance, {"COM_OBL_RC_ACT": "5"})
        try:
            real = probe(px4.companion_url, home)
        finally:
            px4.stop()
    rows = ["| asked | built-in simulator | PX4 1.16 SIH | same |", "|---|---|---|---|"]
    for key in builtin:
        if key == "streams_hz":
            for s in STREAMS:
                x, y = builtin[key][s], real[key][s]
                rows.append(f"| stream {s} (Hz) | {x} | {y} | {'yes' if (x > 0) == (y > 0) else 'no'} |")
            continue
        diff = any(k == key for k, _, _ in compare({key: builtin[key]}, {key: real[key]}))
        same = "(listed)" if key in INFORMATIONAL else ("no" if diff else "yes")
        rows.append(f"| {key} | {builtin[key]} | {real[key]} | {same} |")
    text = (
        "# Conformance: the built-in simulator against PX4 1.16 SIH\n\n"
        "Generated by `python tests/conformance.py --write docs/conformance.md` (the same sequence as "
        "`tests/test_conformance.py`). MAV_RESULT: 0 accepted, 1 temporarily rejected, 2 denied, 3 unsupported, "
        '4 failed. Modes are PX4 (main, sub). "same" is computed with the tolerances in `tests/conformance.py`; '
        "stream rates are compared as present/absent (rates are listed).\n\n" + "\n".join(rows) + "\n"
    )
    print(text)
    if args.write:
        Path(args.write).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
