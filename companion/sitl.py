"""``corridor sitl``: the simulator and the companion as separate processes.

Real MAVLink over UDP and real Zenoh on loopback, on free ports. Shows progress
from the companion's status on Zenoh while flying, then writes
``DIR/summary.json`` (DESIGN.md's fields, from the simulator's ground truth where
it has it) beside the recordings (``DIR/sim.rrd``, ``DIR/companion.rrd``, one
recording id). Exit 0 only when the mission completed.
"""

from __future__ import annotations

import json
import logging
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

from companion import autopilot_sitl
from companion.fault_injection import FaultSchedule, Relay, TcpRelay, UdpRelay, relay_for
from companion.flight.autopilots import AutopilotKind
from companion.flight.metrics import companion_fields, summarize
from companion.model import bus
from companion.model.faults import FaultKind, FaultSpec
from companion.model.files import write_whole
from companion.model.mission import Mission

log = logging.getLogger(__name__)


#: How long the world keeps recording an external autopilot after the companion has exited, s.
WORLD_SETTLE_S = 2.0


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A free loopback port (UDP by default) for the processes of one flight."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _zenoh_files(out: Path, port: int, peer_port: int | None = None) -> tuple[Path, Path]:
    """The hub's config (listening on ``port``) and the peers' (connecting to ``peer_port``, default ``port``)."""
    common = {"mode": "peer", "scouting": {"multicast": {"enabled": False}}}
    hub = out / "zenoh-hub.json5"
    peer = out / "zenoh-peer.json5"
    write_whole(hub, json.dumps({**common, "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}, indent=1))
    connect = {"endpoints": [f"tcp/127.0.0.1:{peer_port or port}"], "timeout_ms": -1, "retry": bus.RECONNECT}
    write_whole(peer, json.dumps({**common, "listen": {"endpoints": []}, "connect": connect}, indent=1))
    return hub, peer


def secure_zenoh_files(out: Path, shipped: Path, port: int, peer_port: int | None = None) -> tuple[Path, Path, Path]:
    """The shipped authenticated, access-controlled configs (``deploy/zenoh``) on this flight's ports:
    the companion's (hub), the simulator's and an observer's (progress)."""
    written = []
    for name in ("companion", "sim", "observer"):
        cfg = json.loads((shipped / f"{name}.json5").read_text())
        if cfg.get("listen", {}).get("endpoints"):
            cfg["listen"]["endpoints"] = [f"tcp/127.0.0.1:{port}"]
        if "connect" in cfg:
            cfg["connect"]["endpoints"] = [f"tcp/127.0.0.1:{peer_port if name == 'sim' and peer_port else port}"]
        auth = cfg.get("transport", {}).get("auth", {}).get("usrpwd", {})
        if "dictionary_file" in auth:
            auth["dictionary_file"] = str((shipped / auth["dictionary_file"]).resolve())
        path = out / f"zenoh-{name}.json5"
        write_whole(path, json.dumps(cfg, indent=1), mode=0o600)  # it holds a password
        written.append(path)
    return written[0], written[1], written[2]


class _Progress:
    """Prints the companion's status (from Zenoh) about once a second."""

    def __init__(self, mission: Mission, hub_port: int, config_file: Path | None = None) -> None:
        self.mission, self.hub_port, self.config_file = mission, hub_port, config_file
        self.last: dict | None = None
        self._lock = threading.Lock()
        self._session: Any = None
        self._start: float | None = None

    def start(self) -> None:
        import zenoh

        self._session = zenoh.open(
            bus.config(bus.Role.PEER, self.config_file, endpoint=f"tcp/127.0.0.1:{self.hub_port}")
        )
        self._sub = self._session.declare_subscriber(bus.uav_key(self.mission.name, "*", "status"), self._on)

    def _on(self, sample: Any) -> None:
        try:
            status = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._lock:
            self.last = status

    def mission_start_wall_s(self) -> float | None:
        """When the mission started (wall clock), once the companion's status says it has."""
        with self._lock:
            s = self.last
        if self._start is None and s is not None and s.get("mission_time_s", 0.0) > 0.0:
            self._start = float(s["stamp_s"]) - float(s["mission_time_s"])
        return self._start

    def line(self) -> str | None:
        with self._lock:
            s = self.last
        if s is None:
            return None
        remaining = ", ".join(f"{k} {v / 1e3:.1f} kbit" for k, v in (s.get("remaining_bits") or {}).items())
        return (
            f"t={s.get('mission_time_s', 0.0):6.1f} s  phase {s.get('phase', '?'):<9}  mode {s.get('mode', '?')}"
            f"  armed {s.get('armed')}  remaining {remaining}  replans {s.get('replans')}"
        )

    def stop(self) -> None:
        if self._session is not None:
            self._sub.undeclare()
            self._session.close()


#: The companion's summary fields that say how it met each kind of fault.
RESPONSE_KEYS = {
    FaultKind.MAVLINK_OUTAGE: ("link_losses", "link_outages_s", "recoveries", "setpoint_max_gap_ms"),
    FaultKind.ZENOH_OUTAGE: (
        "report_max_gap_s",
        "track_sigma_peak_m",
        "accepted_reports",
        "rejected_by_kind",
        "replans",
    ),
    FaultKind.PLANNER_ERROR: ("planner_errors", "replans_rejected", "injected_faults"),
    FaultKind.PLANNER_STALL: ("replans_late", "replans_reanchored", "stale_plans", "injected_faults"),
    FaultKind.COMPANION_KILL: ("resumed", "attached_in_air", "journal", "recoveries"),
    FaultKind.REPORT_NOISE: ("rejected_by_kind", "recoveries"),
}


def run(
    mission_path: str,
    out: Path,
    planner: str,
    node_power_mw: float | None,
    time_limit_s: float,
    autopilot: str = "builtin",
    instance: int = 0,
    autopilot_params: dict | None = None,
    faults: tuple[FaultSpec, ...] = (),
    signing_key: str | None = None,
    gcs_port: int | None = None,
    zenoh_secure: Path | None = None,
) -> int:
    """Fly one mission through separate processes; ``autopilot`` is builtin, px4 or ardupilot.

    builtin: ``corridor sim`` (vehicle, autopilot and world) and ``corridor companion``.
    px4 / ardupilot: the real SITL autopilot (:mod:`companion.autopilot_sitl`, instance
    ``instance``, ``autopilot_params`` set at its boot), ``corridor world`` on its
    telemetry and ``corridor companion`` on its companion link.
    ``faults`` are injected at their mission times (:mod:`companion.fault_injection`):
    link outages by relays between the processes, a kill by SIGKILL and a restart
    with ``--resume``, report noise by the simulated sensor, planner faults by the
    companion's planner wrapper. summary.json's ``faults`` says what was done and
    how the companion met each one. ``signing_key``: MAVLink 2 signing between the
    companion and the built-in simulator; ``gcs_port``: the simulator also serves
    a ground station on this UDP port (as PX4's 14550), signed like the rest.
    ``zenoh_secure``: a directory of Zenoh configs as ``deploy/zenoh`` (user/password
    authentication and an access-control list at the companion) instead of the open
    loopback default.
    """
    mission = Mission.from_file(mission_path)
    if node_power_mw is not None:
        mission = mission.with_node_power(node_power_mw)
    out.mkdir(parents=True, exist_ok=True)
    kinds = {f.kind for f in faults}
    mav_port, zenoh_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    relays: dict[FaultKind, Relay] = {}
    zenoh_peer_port = None
    if FaultKind.ZENOH_OUTAGE in kinds:
        zenoh_peer_port = free_port(socket.SOCK_STREAM)
        relays[FaultKind.ZENOH_OUTAGE] = TcpRelay(zenoh_peer_port, zenoh_port, "zenoh relay", cut_connections=True)
    observer_cfg = None
    if zenoh_secure is not None:
        hub_cfg, peer_cfg, observer_cfg = secure_zenoh_files(out, zenoh_secure, zenoh_port, zenoh_peer_port)
    else:
        hub_cfg, peer_cfg = _zenoh_files(out, zenoh_port, zenoh_peer_port)
    recording_id, epoch = str(uuid.uuid4()), time.time()
    common = ["--recording-id", recording_id, "--epoch-s", repr(epoch)]
    if node_power_mw is not None:
        common += ["--node-power-mw", repr(node_power_mw)]
    py = [sys.executable, "-m", "companion.cli"]
    external = None
    if autopilot == "builtin":
        sim_port = mav_port
        if FaultKind.MAVLINK_OUTAGE in kinds:
            sim_port = free_port(socket.SOCK_DGRAM)
            relays[FaultKind.MAVLINK_OUTAGE] = UdpRelay(sim_port, mav_port)
        sim_cmd = [*py, "sim", mission_path, "--mavlink", f"udpout:127.0.0.1:{sim_port}"]
        if gcs_port is not None:
            sim_cmd += ["--mavlink", f"udpin:127.0.0.1:{gcs_port}"]
        if signing_key is not None:
            sim_cmd += ["--signing-key", signing_key]
        comp_url, link_wait = f"udpin:127.0.0.1:{mav_port}", 30.0
    else:
        kind = AutopilotKind(autopilot)
        external = autopilot_sitl.start(kind, mission, out / "autopilot", instance, autopilot_params)
        sim_cmd = [*py, "world", mission_path, "--vehicle", external.world_url]
        comp_url, link_wait = external.companion_url, 150.0  # ArduPilot's EKF takes ~40 s to use GPS
        if FaultKind.MAVLINK_OUTAGE in kinds:
            relay, comp_url = relay_for(comp_url, mav_port, free_port(socket.SOCK_STREAM))
            relays[FaultKind.MAVLINK_OUTAGE] = relay
    noise = [f for f in faults if f.kind is FaultKind.REPORT_NOISE]
    if noise:
        sim_cmd += ["--report-noise-s", repr(noise[0].duration_s)]
    sim_cmd += [
        "--zenoh",
        str(peer_cfg),
        "--truth-out",
        str(out / "truth.jsonl"),
        "--rerun-out",
        str(out / "sim.rrd"),
        *common,
    ]
    comp_cmd = [
        *py,
        "companion",
        mission_path,
        "--mavlink",
        comp_url,
        "--zenoh",
        str(hub_cfg),
        "--out",
        str(out),
        "--planner",
        planner,
        "--time-limit-s",
        repr(time_limit_s),
        "--link-wait-s",
        repr(link_wait),
        *common,
    ]
    for f in faults:
        if f.kind in (FaultKind.PLANNER_ERROR, FaultKind.PLANNER_STALL):
            comp_cmd += ["--inject-fault", f.text]
    if external is not None:
        comp_cmd += ["--autopilot", autopilot]
    if signing_key is not None:
        comp_cmd += ["--signing-key", signing_key]
    sim_log, comp_log = (out / "sim.log").open("w"), (out / "companion.log").open("w")
    print(
        f"corridor sitl: {mission.name}, planner {planner}, autopilot {autopilot}, MAVLink {comp_url}, "
        f"Zenoh tcp {zenoh_port}, "
        + (f"faults {', '.join(f.text for f in faults)}, " if faults else "")
        + f"output in {out}",
        flush=True,
    )
    for relay in relays.values():
        relay.start()
    procs: dict[str, subprocess.Popen] = {}
    procs["comp"] = subprocess.Popen(comp_cmd, stdout=comp_log, stderr=subprocess.STDOUT)
    procs["sim"] = sim = subprocess.Popen(sim_cmd, stdout=sim_log, stderr=subprocess.STDOUT)
    progress = _Progress(mission, zenoh_port, observer_cfg)
    stop = threading.Event()
    killed: dict[str, float] = {}

    def kill(spec: FaultSpec) -> str:
        procs["comp"].kill()  # SIGKILL: no handler, no cleanup, as a crash or a power loss
        procs["comp"].wait(10)
        killed["at"] = time.monotonic()
        return f"companion pid {procs['comp'].pid} killed (SIGKILL)"

    def restart(spec: FaultSpec) -> str:
        comp_log.write("\n=== corridor sitl: companion restarted with --resume ===\n")
        comp_log.flush()
        procs["comp"] = subprocess.Popen([*comp_cmd, "--resume"], stdout=comp_log, stderr=subprocess.STDOUT)
        killed.clear()
        return f"restarted as pid {procs['comp'].pid} after {spec.duration_s:g} s"

    actions: dict[FaultKind, tuple[Any, Any]] = {
        kind: (lambda spec, r=relay: r.down(), lambda spec, r=relay: r.up()) for kind, relay in relays.items()
    }
    actions[FaultKind.COMPANION_KILL] = (kill, restart)
    actions[FaultKind.REPORT_NOISE] = (lambda spec: sim.send_signal(signal.SIGUSR1), lambda spec: None)
    schedule = FaultSchedule(faults, actions)

    def forward(signum: int, _frame: object) -> None:
        stop.set()
        if procs["comp"].poll() is None:
            procs["comp"].send_signal(signal.SIGINT)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        progress.start()
        deadline = time.monotonic() + time_limit_s + 180.0 + (link_wait if external else 0.0)
        next_print = time.monotonic() + 2.0
        while (procs["comp"].poll() is None or killed) and time.monotonic() < deadline and not stop.is_set():
            if sim.poll() is not None:
                print("corridor sitl: the simulator/world exited early; see sim.log", flush=True)
                break
            start_wall = progress.mission_start_wall_s()
            if start_wall is not None:
                schedule.tick(time.time() - start_wall)
            if time.monotonic() >= next_print:
                next_print += 2.0
                line = progress.line()
                if line:
                    print(line, flush=True)
            time.sleep(0.05)
        comp = procs["comp"]
        if comp.poll() is None:
            comp.send_signal(signal.SIGINT)
        try:
            comp.wait(30)
        except subprocess.TimeoutExpired:
            print("corridor sitl: the companion did not stop within 30 s; killed", flush=True)
            comp.kill()
            comp.wait(5)
    finally:
        progress.stop()
        for relay in relays.values():
            relay.stop()
        if external is not None and sim.poll() is None and not stop.is_set():
            # the world hears the autopilot on its own link, whose 1 Hz HEARTBEAT (the armed flag) can come up to a
            # second after the companion's: let it record the disarm that ended the flight before it stops
            time.sleep(WORLD_SETTLE_S)
        if sim.poll() is None:
            sim.send_signal(signal.SIGINT)
        try:
            sim.wait(30)
        except subprocess.TimeoutExpired:
            sim.kill()
        if external is not None:
            external.stop()
        for s, handler in old.items():
            signal.signal(s, handler)
        sim_log.close()
        comp_log.close()
    summary, companion = score(mission, out / "truth.jsonl", out, autopilot)
    if faults:
        summary["faults"] = _fault_report(schedule, relays, companion, summary)
    write_whole(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    print(f"corridor sitl: {outcome(summary)}; wrote {out / 'summary.json'}", flush=True)
    return 0 if summary["completed"] else 1


def score(mission: Mission, truth_path: Path, out: Path, autopilot: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """summary.json's fields for the flight in ``out`` (its companion.json, world.json) against the simulator's
    ground truth in ``truth_path``; also returns the companion's own record. A missing companion.json is a crash."""
    comp_path = out / "companion.json"
    truth = [json.loads(line) for line in truth_path.read_text().splitlines()] if truth_path.exists() else []
    companion = json.loads(comp_path.read_text()) if comp_path.exists() else {"exit": "crashed"}
    summary = summarize(mission, truth, companion)
    summary.update(companion_fields(companion, autopilot))
    world_path = truth_path.with_name("world.json")
    if world_path.exists():
        summary["world"] = json.loads(world_path.read_text())
    return summary, companion


def outcome(summary: dict[str, Any]) -> str:
    """One line: completed or not, why, the mission time against the lower bound and the data per node."""
    mt = summary.get("mission_time_s")
    return (
        f"{'completed' if summary['completed'] else 'NOT completed'} ({summary['exit']}), "
        + (f"mission time {mt:.1f} s = {mt / summary['lower_bound_s']:.2f} × lower bound, " if mt else "")
        + ", ".join(
            f"{k} {v / 1e3:.1f}/{summary['bits_required'][k] / 1e3:.1f} kbit"
            for k, v in summary["bits_collected"].items()
        )
    )


def _fault_report(schedule: FaultSchedule, relays: dict[FaultKind, Relay], companion: dict, summary: dict) -> list:
    """Per fault: when it was applied, what the relays dropped, how the companion met it, what was lost."""
    lost = {k: max(summary["bits_required"][k] - v, 0.0) for k, v in summary["bits_collected"].items()}
    rows = []
    for inj in schedule.injections:
        row = inj.to_json()
        relay = relays.get(inj.spec.kind)
        if relay is not None:
            c = relay.counters
            unit = "datagrams" if isinstance(relay, UdpRelay) else "bytes"
            row["relay"] = {"forwarded": c.forwarded, "dropped": c.dropped, "unit": unit, "connections_cut": c.cut}
        row["response"] = {k: companion.get(k) for k in RESPONSE_KEYS[inj.spec.kind]}
        if inj.spec.kind is FaultKind.COMPANION_KILL and inj.started_wall_s and companion.get("first_setpoint_wall_s"):
            # what the autopilot saw: no setpoint from the kill until the restarted companion's first
            row["response"]["setpoint_gap_s"] = companion["first_setpoint_wall_s"] - inj.started_wall_s
        if inj.spec.kind is FaultKind.REPORT_NOISE:
            row["response"]["reports_corrupted"] = summary.get("world", {}).get("reports_corrupted")
        row["completed"] = bool(summary["completed"])
        row["bits_lost"] = lost
        rows.append(row)
    return rows
