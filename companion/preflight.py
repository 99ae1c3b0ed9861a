"""``corridor preflight``: connect to the autopilot and the sensing network, print a go/no-go table.

:func:`observe` listens (MAVLink through :class:`~companion.flight.link.VehicleLink`,
Zenoh through the companion's own session role) and asks for what is not streamed:
AUTOPILOT_VERSION, HOME_POSITION, GPS_GLOBAL_ORIGIN, SYSTEM_TIME, a TIMESYNC round
trip and the parameters that matter. :func:`assess` is pure: it turns the
:class:`Observation` into one :class:`Check` per row. A row is GO, WARN (flies, but
look) or NO-GO; the verdict is go only without a NO-GO.
"""

from __future__ import annotations

import enum
import logging
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.flight import limits
from companion.flight.autopilots import AutopilotProfile
from companion.flight.link import VehicleLink
from companion.model import bus
from companion.model.frames import geodetic_to_enu
from companion.model.mission import LimitPolicy, Mission

log = logging.getLogger(__name__)

#: Recording size per second of flight (companion.rrd of the reference mission: 15 MB in 80 s, with margin), bytes.
RECORDING_BYTES_PER_S = 250_000
#: Below this MAVLink message rate the link is no-go (the loop needs 30 Hz positions), messages/s.
MIN_LINK_RATE_HZ = 20.0
#: Sequence loss above which the link is a warning, and above which it is no-go.
LOSS_WARN, LOSS_NO_GO = 0.02, 0.2
#: A report older than this many report periods is stale.
STALE_PERIODS = 3.0
#: PX4 COM_OF_LOSS_T outside this range (s) is flagged: setpoint jitter trips a short one, a long one flies on.
OFFBOARD_LOSS_RANGE_S = (0.5, 5.0)


class Status(enum.Enum):
    GO = "GO"
    WARN = "WARN"
    NO_GO = "NO-GO"


@dataclass(frozen=True)
class Check:
    name: str
    status: Status
    value: str
    detail: str = ""


@dataclass
class Observation:
    """What :func:`observe` heard in its window (``listen_s``), wall clock seconds."""

    listen_s: float
    profile: AutopilotProfile | None = None
    autopilot_version: tuple[int, int, int] | None = None
    messages: int = 0
    lost: int = 0
    home_geodetic: tuple[float, float, float] | None = None
    ekf_origin_geodetic: tuple[float, float, float] | None = None
    gps_fix: int | None = None
    satellites: int | None = None
    sensors: tuple[int, int, int] | None = None  # SYS_STATUS present, enabled, health bitmasks
    params: dict[str, float] = field(default_factory=dict)
    timesync_rtt_ms: float | None = None
    unix_offset_s: float | None = None  # the autopilot's UNIX time (SYSTEM_TIME) minus ours
    zenoh_open: bool = False
    zenoh_peers: int = 0
    report_age_s: dict[str, float | None] = field(default_factory=dict)  # "node/n1" -> age at the end, or None
    free_bytes: int = 0


def _version(sw: int) -> tuple[int, int, int]:
    return (sw >> 24) & 0xFF, (sw >> 16) & 0xFF, (sw >> 8) & 0xFF


class _Listener:
    """Counts messages and sequence gaps from the autopilot and keeps what the checks need."""

    def __init__(self, obs: Observation) -> None:
        self.obs = obs
        self.seq: dict[tuple[int, int], int] = {}
        self.timesync_sent_ns: int | None = None

    def __call__(self, msg: Any, now_s: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        obs = self.obs
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src[0] == 0:  # no sender (pymavlink's placeholders): no sequence to follow
            return
        seq = msg.get_seq()
        if src in self.seq:
            obs.lost += (seq - self.seq[src] - 1) % 256
        self.seq[src] = seq
        obs.messages += 1
        if kind == "AUTOPILOT_VERSION":
            obs.autopilot_version = _version(int(msg.flight_sw_version))
        elif kind == "HOME_POSITION":
            obs.home_geodetic = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "GPS_GLOBAL_ORIGIN":
            obs.ekf_origin_geodetic = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "GPS_RAW_INT":
            obs.gps_fix, obs.satellites = int(msg.fix_type), int(msg.satellites_visible)
        elif kind == "SYS_STATUS":
            obs.sensors = (
                int(msg.onboard_control_sensors_present),
                int(msg.onboard_control_sensors_enabled),
                int(msg.onboard_control_sensors_health),
            )
        elif kind == "SYSTEM_TIME" and msg.time_unix_usec > 0:
            obs.unix_offset_s = msg.time_unix_usec * 1e-6 - time.time()
        elif kind == "TIMESYNC" and msg.tc1 != 0 and self.timesync_sent_ns is not None:
            if msg.ts1 == self.timesync_sent_ns:
                obs.timesync_rtt_ms = (time.time_ns() - self.timesync_sent_ns) * 1e-6


def observe(
    mission: Mission,
    mavlink_url: str,
    zenoh_config: str | None,
    out_dir: Path,
    listen_s: float = 5.0,
    link_wait_s: float = 15.0,
) -> Observation:
    """Listen to the autopilot and the sensing network for ``listen_s`` (after up to ``link_wait_s`` for the
    first HEARTBEAT) and ask for what is not streamed."""
    obs = Observation(listen_s=listen_s)
    out_dir.mkdir(parents=True, exist_ok=True)
    obs.free_bytes = shutil.disk_usage(out_dir).free
    session, reports = _zenoh(mission, zenoh_config, obs)
    link = VehicleLink(mavlink_url, mission)
    listener = _Listener(obs)
    link.on_message = listener
    try:
        link.open()
        deadline = time.time() + link_wait_s
        while time.time() < deadline and link.profile is None:
            link.heartbeat()
            link.poll(time.time())
            time.sleep(0.05)
        obs.profile = link.profile
        if obs.profile is None:
            return obs
        obs.messages = obs.lost = 0  # count over the listening window only
        listener.seq.clear()
        driver = limits.Driver(link, time.time, time.sleep)
        for msg_id in (
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION,
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
            mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
        ):
            link.command(mavlink.MAV_CMD_REQUEST_MESSAGE, float(msg_id))
        start = time.time()
        listener.timesync_sent_ns = time.time_ns()
        link.conn.mav.timesync_send(0, listener.timesync_sent_ns)
        names = [p.name for p in obs.profile.limit_params]
        names += [p.name for p in obs.profile.required_params(mission.autopilot.link_loss)]
        names += list(obs.profile.fence.names())
        obs.params = driver.read(names, timeout_s=3.0, required=False)
        next_ask = time.time() + 1.0
        while time.time() < start + listen_s:
            link.heartbeat()
            link.poll(time.time())
            if time.time() >= next_ask:  # an autopilot still converging has no home yet: ask again
                next_ask += 1.0
                for msg_id, have in (
                    (mavlink.MAVLINK_MSG_ID_HOME_POSITION, obs.home_geodetic),
                    (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, obs.autopilot_version),
                ):
                    if have is None:
                        link.command(mavlink.MAV_CMD_REQUEST_MESSAGE, float(msg_id))
            time.sleep(0.02)
        obs.listen_s = time.time() - start
    finally:
        link.close()
        now = time.time()
        for key, stamps in reports.items():
            obs.report_age_s[key] = now - stamps[-1] if stamps else None
        if session is not None:
            obs.zenoh_peers = len(list(session.info.peers_zid()))
            session.close()
    return obs


def _zenoh(mission: Mission, config: str | None, obs: Observation) -> tuple[Any, dict[str, list[float]]]:
    """The companion's Zenoh session (its config, or the hub it would be) subscribed to every report."""
    import zenoh

    reports: dict[str, list[float]] = {f"node/{n.id}": [] for n in mission.nodes}
    reports |= {f"jammer/{j.id}": [] for j in mission.jammers}
    try:
        session = zenoh.open(bus.config(bus.Role.HUB, config))
    except Exception as exc:  # zenoh raises its own ZError for a bad config or a busy endpoint
        log.error("Zenoh: %s", exc)
        return None, reports
    obs.zenoh_open = True
    for key in reports:
        kind, ident = key.split("/")
        topic = (bus.node_report_key if kind == "node" else bus.jammer_report_key)(mission.name, ident)
        session.declare_subscriber(topic, lambda _sample, k=key: reports[k].append(time.time()))
    return session, reports


def assess(mission: Mission, obs: Observation, time_limit_s: float = 600.0) -> list[Check]:
    """One row per check, from what was observed (pure)."""
    checks: list[Check] = []
    profile = obs.profile
    if profile is None:
        return [Check("autopilot", Status.NO_GO, "no HEARTBEAT", "nothing answered on the MAVLink URL")]
    version = ".".join(map(str, obs.autopilot_version)) if obs.autopilot_version else "version unknown"
    checks.append(
        Check(
            "autopilot",
            Status.GO if obs.autopilot_version else Status.WARN,
            f"{profile.kind.value} {version}",
            "" if obs.autopilot_version else "no AUTOPILOT_VERSION",
        )
    )
    checks.append(_link(obs))
    checks += _position(mission, obs)
    checks += _params(mission, obs, profile)
    checks += _zenoh_checks(mission, obs)
    checks.append(_clock(obs))
    need = int(RECORDING_BYTES_PER_S * time_limit_s)
    checks.append(
        Check(
            "disk",
            Status.GO if obs.free_bytes >= need else Status.NO_GO,
            f"{obs.free_bytes / 1e9:.1f} GB free",
            f"a {time_limit_s:.0f} s flight records up to {need / 1e6:.0f} MB",
        )
    )
    return checks


def _link(obs: Observation) -> Check:
    rate = obs.messages / obs.listen_s if obs.listen_s > 0 else 0.0
    loss = obs.lost / max(obs.messages + obs.lost, 1)
    status = Status.GO
    if rate < MIN_LINK_RATE_HZ or loss > LOSS_NO_GO:
        status = Status.NO_GO
    elif loss > LOSS_WARN:
        status = Status.WARN
    return Check("link", status, f"{rate:.0f} msg/s, loss {loss:.1%}", f"over {obs.listen_s:.1f} s")


def _position(mission: Mission, obs: Observation) -> list[Check]:
    out = []
    if obs.home_geodetic is None:
        return [Check("home", Status.NO_GO, "no HOME_POSITION", "the autopilot has no home (no position fix?)")]
    home_m = geodetic_to_enu(mission.origin, *obs.home_geodetic)
    (x0, y0), (x1, y1) = mission.uav.geofence_m
    inside = x0 <= home_m[0] <= x1 and y0 <= home_m[1] <= y1
    distance = float(np.hypot(home_m[0], home_m[1]))
    out.append(
        Check(
            "home",
            Status.GO if inside else Status.NO_GO,
            f"{distance:.0f} m from the mission origin",
            "inside the mission's geofence"
            if inside
            else "outside the mission's geofence: wrong mission origin or wrong vehicle position",
        )
    )
    if obs.ekf_origin_geodetic is not None:
        ekf_m = geodetic_to_enu(mission.origin, *obs.ekf_origin_geodetic)
        out.append(Check("EKF origin", Status.GO, f"{float(np.hypot(ekf_m[0], ekf_m[1])):.0f} m from the origin"))
    if obs.gps_fix is None:
        out.append(Check("GPS", Status.WARN, "no GPS_RAW_INT"))
    else:
        ok = obs.gps_fix >= 3
        out.append(
            Check("GPS", Status.GO if ok else Status.NO_GO, f"fix type {obs.gps_fix}, {obs.satellites} satellites")
        )
    if obs.sensors is None:
        out.append(Check("health", Status.WARN, "no SYS_STATUS"))
    else:
        present, enabled, health = obs.sensors
        bad = [
            name
            for bit, name in (
                (mavlink.MAV_SYS_STATUS_SENSOR_GPS, "GPS"),
                (mavlink.MAV_SYS_STATUS_AHRS, "AHRS/EKF"),
                (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO, "gyro"),
                (mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL, "accelerometer"),
                (mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE, "barometer"),
            )
            if present & enabled & bit and not health & bit
        ]
        out.append(Check("health", Status.NO_GO if bad else Status.GO, "unhealthy: " + ", ".join(bad) if bad else "ok"))
    return out


def _params(mission: Mission, obs: Observation, profile: AutopilotProfile) -> list[Check]:
    """The loss-behaviour and limit parameters under the mission's policy, and the fence against the mission."""
    out = []
    policy = mission.autopilot.limits
    for req in profile.required_params(mission.autopilot.link_loss):
        got = obs.params.get(req.name)
        if got is None:
            out.append(Check(req.name, Status.WARN, "not read"))
        elif math.isclose(got, req.value):
            out.append(Check(req.name, Status.GO, f"{got:g}"))
        elif policy is LimitPolicy.SET:
            out.append(Check(req.name, Status.WARN, f"{got:g}: would fight the plan", f"the companion sets {req.why}"))
        else:
            out.append(Check(req.name, Status.NO_GO, f"{got:g}: would fight the plan", f"needs {req.why}"))
    raw = {p.name: obs.params[p.name] for p in profile.limit_params if p.name in obs.params}
    shortfalls = limits.assess(profile, raw, mission.uav)
    missing = [p.name for p in profile.limit_params if p.name not in raw]
    if not shortfalls:
        out.append(
            Check(
                "speed/accel/tilt",
                Status.WARN if missing else Status.GO,
                "not read: " + ", ".join(missing) if missing else "the autopilot's limits fit the plan",
                ", ".join(f"{k}={v:g}" for k, v in raw.items()),
            )
        )
    for short in shortfalls:
        status = Status.NO_GO if policy is LimitPolicy.REFUSE else Status.WARN
        what = {LimitPolicy.SET: "the companion raises it", LimitPolicy.CLAMP: "the plan is slowed to it"}
        out.append(Check(short.name, status, short.line(), what.get(policy, "limits = refuse")))
    out += _fence(mission, obs, profile)
    return out


def _fence(mission: Mission, obs: Observation, profile: AutopilotProfile) -> list[Check]:
    fence, p = profile.fence, obs.params
    out = []
    active = p.get(fence.action) not in fence.passive_actions and (fence.enable is None or p.get(fence.enable, 0.0))
    label = fence.action + (f", {fence.enable}" if fence.enable else "")
    if fence.action not in p:
        out.append(Check(label, Status.WARN, "not read"))
    else:
        state = "acts" if active else "passive"
        values = f"{p[fence.action]:g}" + (f", {p.get(fence.enable, math.nan):g}" if fence.enable else "")
        out.append(Check(label, Status.GO, f"{values} ({state})"))
    if obs.home_geodetic is not None:
        home_m = geodetic_to_enu(mission.origin, *obs.home_geodetic)
        (x0, y0), (x1, y1) = mission.uav.geofence_m
        corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])
        reach_m = float(np.hypot(*(corners - home_m[:2]).T).max())
        height_m = mission.uav.max_alt_m - float(home_m[2])
        for name, need, what in (
            (fence.horizontal_m, reach_m, "the farthest point of the mission's geofence from home"),
            (fence.vertical_m, height_m, "the mission's ceiling above home"),
        ):
            got = p.get(name)
            if got is None:
                out.append(Check(name, Status.WARN, "not read"))
            elif active and 0 < got < need:
                out.append(
                    Check(
                        name,
                        Status.NO_GO,
                        f"{got:g} m < {need:.0f} m: would fight the plan",
                        f"{what}; "
                        f"the autopilot's fence would take the vehicle over ({fence.action} = {p[fence.action]:g})",
                    )
                )
            else:
                out.append(Check(name, Status.GO, f"{got:g} m" + (" (off)" if got <= 0 or not active else ""), what))
    if fence.offboard_loss_s:
        got = p.get(fence.offboard_loss_s)
        lo, hi = OFFBOARD_LOSS_RANGE_S
        if got is None:
            out.append(Check(fence.offboard_loss_s, Status.WARN, "not read"))
        else:
            ok = lo <= got <= hi
            out.append(
                Check(
                    fence.offboard_loss_s,
                    Status.GO if ok else Status.WARN,
                    f"{got:g} s",
                    ""
                    if ok
                    else f"outside {lo:g}–{hi:g} s: setpoint jitter trips a shorter one, a longer one flies on",
                )
            )
    return out


def _zenoh_checks(mission: Mission, obs: Observation) -> list[Check]:
    if not obs.zenoh_open:
        return [Check("Zenoh", Status.NO_GO, "no session", "the config failed or its endpoint is taken")]
    out = [
        Check(
            "Zenoh",
            Status.GO if obs.zenoh_peers else Status.NO_GO,
            f"{obs.zenoh_peers} peer(s) connected",
            "" if obs.zenoh_peers else "no sensing publisher reached the companion's session",
        )
    ]
    stale_s = STALE_PERIODS / mission.sensing.report_rate_hz
    for key, age in obs.report_age_s.items():
        if age is None:
            out.append(Check(f"report {key}", Status.NO_GO, "none received"))
        else:
            out.append(Check(f"report {key}", Status.GO if age <= stale_s else Status.NO_GO, f"{age:.1f} s old"))
    return out


def _clock(obs: Observation) -> Check:
    parts, status = [], Status.GO
    if obs.timesync_rtt_ms is not None:
        parts.append(f"TIMESYNC round trip {obs.timesync_rtt_ms:.1f} ms")
    if obs.unix_offset_s is not None:
        parts.append(f"autopilot UNIX clock {obs.unix_offset_s:+.2f} s")
        if abs(obs.unix_offset_s) > 1.0:
            status = Status.WARN
    if not parts:
        return Check("clock", Status.WARN, "no TIMESYNC answer, no SYSTEM_TIME")
    return Check("clock", status, ", ".join(parts), "" if status is Status.GO else "more than 1 s apart")


def table(checks: list[Check]) -> str:
    """The go/no-go table and the verdict line."""
    width = max(len(c.name) for c in checks)
    vwidth = max(len(c.value) for c in checks)
    lines = [f"{c.status.value:<6} {c.name:<{width}}  {c.value:<{vwidth}}  {c.detail}".rstrip() for c in checks]
    bad = [c.name for c in checks if c.status is Status.NO_GO]
    lines.append(f"verdict: {'NO-GO (' + ', '.join(bad) + ')' if bad else 'GO'}")
    return "\n".join(lines)


def go(checks: list[Check]) -> bool:
    return not any(c.status is Status.NO_GO for c in checks)


def run(
    mission: Mission,
    mavlink_url: str,
    zenoh_config: str | None,
    out_dir: Path,
    listen_s: float,
    time_limit_s: float,
    echo: Callable[[str], None],
) -> bool:
    """Observe, assess, print the table through ``echo``; True on go."""
    obs = observe(mission, mavlink_url, zenoh_config, out_dir, listen_s)
    checks = assess(mission, obs, time_limit_s)
    echo(table(checks))
    return go(checks)
