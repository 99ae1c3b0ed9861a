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
from companion.flight.autopilots import AutopilotKind
from companion.flight.metrics import summarize
from companion.model import bus
from companion.model.mission import Mission

log = logging.getLogger(__name__)


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A free loopback port (UDP by default) for the processes of one flight."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _zenoh_files(out: Path, port: int) -> tuple[Path, Path]:
    endpoint = f"tcp/127.0.0.1:{port}"
    common = {"mode": "peer", "scouting": {"multicast": {"enabled": False}}}
    hub = out / "zenoh-hub.json5"
    peer = out / "zenoh-peer.json5"
    hub.write_text(json.dumps({**common, "listen": {"endpoints": [endpoint]}}, indent=1))
    peer.write_text(json.dumps({**common, "listen": {"endpoints": []}, "connect": {"endpoints": [endpoint]}}, indent=1))
    return hub, peer


class _Progress:
    """Prints the companion's status (from Zenoh) about once a second."""

    def __init__(self, mission: Mission, hub_port: int) -> None:
        self.mission, self.hub_port = mission, hub_port
        self.last: dict | None = None
        self._lock = threading.Lock()
        self._session: Any = None

    def start(self) -> None:
        import zenoh

        self._session = zenoh.open(bus.config(bus.Role.PEER, endpoint=f"tcp/127.0.0.1:{self.hub_port}"))
        self._sub = self._session.declare_subscriber(bus.uav_key(self.mission.name, "*", "status"), self._on)

    def _on(self, sample: Any) -> None:
        try:
            status = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._lock:
            self.last = status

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


def run(
    mission_path: str,
    out: Path,
    planner: str,
    node_power_mw: float | None,
    time_limit_s: float,
    autopilot: str = "builtin",
    instance: int = 0,
    autopilot_params: dict | None = None,
) -> int:
    """Fly one mission through separate processes; ``autopilot`` is builtin, px4 or ardupilot.

    builtin: ``corridor sim`` (vehicle, autopilot and world) and ``corridor companion``.
    px4 / ardupilot: the real SITL autopilot (:mod:`companion.autopilot_sitl`, instance
    ``instance``, ``autopilot_params`` set at its boot), ``corridor world`` on its
    telemetry and ``corridor companion`` on its companion link.
    """
    mission = Mission.from_file(mission_path)
    if node_power_mw is not None:
        mission = mission.with_node_power(node_power_mw)
    out.mkdir(parents=True, exist_ok=True)
    mav_port, zenoh_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    hub_cfg, peer_cfg = _zenoh_files(out, zenoh_port)
    recording_id, epoch = str(uuid.uuid4()), time.time()
    common = ["--recording-id", recording_id, "--epoch-s", repr(epoch)]
    if node_power_mw is not None:
        common += ["--node-power-mw", repr(node_power_mw)]
    py = [sys.executable, "-m", "companion.cli"]
    external = None
    if autopilot == "builtin":
        sim_cmd = [
            *py,
            "sim",
            mission_path,
            "--mavlink",
            f"udpout:127.0.0.1:{mav_port}",
        ]
        comp_url, link_wait = f"udpin:127.0.0.1:{mav_port}", 30.0
    else:
        kind = AutopilotKind(autopilot)
        external = autopilot_sitl.start(kind, mission, out / "autopilot", instance, autopilot_params)
        sim_cmd = [*py, "world", mission_path, "--vehicle", external.world_url]
        comp_url, link_wait = external.companion_url, 150.0  # ArduPilot's EKF takes ~40 s to use GPS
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
    if external is not None:
        comp_cmd += ["--autopilot", autopilot]
    sim_log, comp_log = (out / "sim.log").open("w"), (out / "companion.log").open("w")
    print(
        f"corridor sitl: {mission.name}, planner {planner}, autopilot {autopilot}, MAVLink {comp_url}, "
        f"Zenoh tcp {zenoh_port}, "
        f"output in {out}",
        flush=True,
    )
    comp = subprocess.Popen(comp_cmd, stdout=comp_log, stderr=subprocess.STDOUT)
    sim = subprocess.Popen(sim_cmd, stdout=sim_log, stderr=subprocess.STDOUT)
    progress = _Progress(mission, zenoh_port)
    stop = threading.Event()

    def forward(signum: int, _frame: object) -> None:
        stop.set()
        if comp.poll() is None:
            comp.send_signal(signal.SIGINT)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        progress.start()
        deadline = time.monotonic() + time_limit_s + 180.0 + (link_wait if external else 0.0)
        next_print = time.monotonic() + 2.0
        while comp.poll() is None and time.monotonic() < deadline:
            if sim.poll() is not None:
                print("corridor sitl: the simulator/world exited early; see sim.log", flush=True)
                comp.send_signal(signal.SIGINT)
                break
            if time.monotonic() >= next_print:
                next_print += 2.0
                line = progress.line()
                if line:
                    print(line, flush=True)
            time.sleep(0.1)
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
    truth_path, comp_path = out / "truth.jsonl", out / "companion.json"
    truth = [json.loads(line) for line in truth_path.read_text().splitlines()] if truth_path.exists() else []
    companion = json.loads(comp_path.read_text()) if comp_path.exists() else {"exit": "crashed"}
    summary = summarize(mission, truth, companion)
    summary["autopilot"] = companion.get("autopilot", autopilot)
    summary["autopilot_limits"] = companion.get("autopilot_limits")
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    mt = summary.get("mission_time_s")
    print(
        f"corridor sitl: {'completed' if summary['completed'] else 'NOT completed'} ({summary['exit']}), "
        + (f"mission time {mt:.1f} s = {mt / summary['lower_bound_s']:.2f} × lower bound, " if mt else "")
        + ", ".join(
            f"{k} {v / 1e3:.1f}/{summary['bits_required'][k] / 1e3:.1f} kbit"
            for k, v in summary["bits_collected"].items()
        )
        + f"; wrote {out / 'summary.json'}",
        flush=True,
    )
    return 0 if summary["completed"] else 1
