"""Zenoh access control with the shipped configs (deploy/zenoh): user/password authentication and an ACL at
the companion, so that only sensing publishers put reports, only the simulator radio counts, only the companion
anything under uav/*. Real Zenoh sessions, the companion's own inbox and ingest."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import pytest
from conftest import MISSIONS
from flights import check_flight, run_sitl
from simproc import free_port

from companion.flight.ingest import Inbox, Ingest
from companion.model import bus
from companion.model.mission import Mission
from companion.sitl import secure_zenoh_files

SHIPPED = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
MISSION = Mission.from_file(MISSIONS / "reference.toml")


def _peer(tmp_path: Path, port: int, user: str | None, password: str | None = None):
    import zenoh

    cfg: dict = {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
    }
    if user is not None:
        cfg["transport"] = {"auth": {"usrpwd": {"user": user, "password": password or f"change-me-{user}"}}}
    path = tmp_path / f"peer-{user}-{password}.json5"
    path.write_text(json.dumps(cfg))
    try:
        return zenoh.open(zenoh.Config.from_file(str(path)))
    except zenoh.ZError:
        return None


def _report(ident: str = "n1") -> bytes:
    return json.dumps({"id": ident, "stamp_s": time.time(), "position_m": [450.0, 350.0, 0.0]}).encode()


def test_only_sensing_publishers_reach_the_companion(tmp_path: Path) -> None:
    import zenoh

    port = free_port(socket.SOCK_STREAM)
    hub_cfg, _, _ = secure_zenoh_files(tmp_path, SHIPPED, port)
    hub = zenoh.open(bus.config(bus.Role.HUB, hub_cfg))
    inbox = Inbox(MISSION.name)
    inbox.subscribe(hub)
    status_seen: list[int] = []
    try:
        accepted = {}
        for who, password in (
            (None, None),
            ("sensing", "wrong"),
            ("observer", None),
            ("sensing", None),
            ("sim", None),
        ):
            ingest = Ingest(MISSION)
            peer = _peer(tmp_path, port, who, password)
            if peer is not None:
                time.sleep(1.0)  # the companion's subscriptions reach the peer
                for _ in range(4):
                    peer.put(bus.node_report_key(MISSION.name, "n1"), _report())
                    peer.put(bus.radio_key(MISSION.name, "n1"), b"{}")
                    peer.put(bus.uav_key(MISSION.name, "uav1", "plan"), b"{}")
                    time.sleep(0.55)
                time.sleep(0.5)
                peer.close()
            inbox.drain(ingest, time.time())
            accepted[(who, password)] = (ingest.counters.accepted, ingest.counters.rejected_total)
        # no credentials, a wrong password, or the wrong role: nothing arrives, not even to be rejected
        assert accepted[(None, None)] == (0, 0)
        assert accepted[("sensing", "wrong")] == (0, 0)
        assert accepted[("observer", None)] == (0, 0)
        # the sensing publisher's reports arrive, its radio counts do not
        assert accepted[("sensing", None)] == (4, 0)
        # the simulator's reports and (here malformed) radio counts both arrive
        assert accepted[("sim", None)] == (4, 4)
        # an observer may watch the companion's status
        observer = _peer(tmp_path, port, "observer")
        assert observer is not None
        sub = observer.declare_subscriber(bus.uav_key(MISSION.name, "*", "status"), lambda s: status_seen.append(1))
        time.sleep(1.0)
        for _ in range(5):
            hub.put(bus.uav_key(MISSION.name, "uav1", "status"), b"{}")
            time.sleep(0.1)
        time.sleep(0.5)
        sub.undeclare()
        observer.close()
        assert len(status_seen) == 5
    finally:
        inbox.close()
        hub.close()


def spoof(out: Path, sent: list[int], seconds: float = 8.0) -> None:
    """Once the mission flies: a stranger and an observer publish reports of an unknown node n9."""
    journal = out / "journal.jsonl"
    end = time.monotonic() + 300.0
    while time.monotonic() < end and not (journal.exists() and '"mission_start_wall_s":1' in journal.read_text()):
        time.sleep(0.5)
    port = int(json.loads((out / "zenoh-companion.json5").read_text())["listen"]["endpoints"][0].rsplit(":", 1)[1])
    peers = [p for p in (_peer(out.parent, port, None), _peer(out.parent, port, "observer")) if p is not None]
    stop = time.monotonic() + seconds
    while time.monotonic() < stop:
        for p in peers:
            p.put(bus.node_report_key(MISSION.name, "n9"), _report("n9"))
            sent.append(1)
        time.sleep(0.2)
    for p in peers:
        p.close()


@pytest.mark.sitl
@pytest.mark.slow
def test_secured_flight_completes_and_ignores_strangers(tmp_path: Path) -> None:
    out = tmp_path / "flight"
    out.mkdir()
    sent: list[int] = []
    worker = threading.Thread(target=spoof, args=(out, sent), daemon=True)
    code, stdout = run_sitl(out, "--zenoh-secure", str(SHIPPED), during=lambda o: worker.start())
    worker.join(30)
    assert code == 0, stdout + (out / "companion.log").read_text()
    summary = check_flight(out)
    assert len(sent) > 40  # the strangers did publish, mid-mission (the anonymous one may not even connect)
    companion = json.loads((out / "companion.json").read_text())
    assert companion["accepted_reports"] > 100  # the simulator, authenticated, was heard
    assert "unknown_id" not in companion["rejected_by_kind"]  # the strangers' n9 never reached the ingest
    assert "phase" in stdout  # the runner's progress, as an authenticated observer
    assert summary["completed"]
