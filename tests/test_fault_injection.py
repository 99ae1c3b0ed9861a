"""The parts of fault injection, each on its own: specs, the journal under a kill, the planner wrapper, the relays."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS
from simproc import free_port

from companion.fault_injection import FaultSchedule, TcpRelay, UdpRelay, relay_for
from companion.flight import journal
from companion.model.faults import ERROR_SOLVES, FaultKind, FaultSpec, FaultSpecError
from companion.model.mission import Mission
from companion.planning.faulty import FaultyPlanner, InjectedPlannerError
from companion.planning.planners import Planner, make_planner
from companion.planning.scene import PlanRequest


def test_fault_specs_parse_with_defaults() -> None:
    assert FaultSpec.parse("mavlink-outage@20s:5s") == FaultSpec(FaultKind.MAVLINK_OUTAGE, 20.0, 5.0)
    assert FaultSpec.parse("zenoh-outage@15:10.5") == FaultSpec(FaultKind.ZENOH_OUTAGE, 15.0, 10.5)
    assert FaultSpec.parse("companion-kill@25s").duration_s == 2.0  # restarted 2 s later
    assert FaultSpec.parse("report-noise@18s").end_s == 23.0
    assert FaultSpec.parse("planner-stall@12s:2s").text == "planner-stall@12s:2s"
    for bad, words in (
        ("bogus@1s", "unknown kind"),
        ("mavlink-outage", "KIND@START"),
        ("zenoh-outage@-1s", "expected"),
    ):
        with pytest.raises(FaultSpecError, match=words):
            FaultSpec.parse(bad)


def test_schedule_starts_and_ends_each_fault_once() -> None:
    calls: list[str] = []
    faults = (FaultSpec.parse("mavlink-outage@2s:3s"), FaultSpec.parse("planner-error@1s"))
    sched = FaultSchedule(
        faults, {FaultKind.MAVLINK_OUTAGE: (lambda f: calls.append("down"), lambda f: calls.append("up"))}
    )
    for t in np.arange(0.0, 8.0, 0.5):
        sched.tick(float(t))
    assert calls == ["down", "up"]
    rows = {i.spec.kind: i for i in sched.injections}
    assert rows[FaultKind.MAVLINK_OUTAGE].started_s == 2.0 and rows[FaultKind.MAVLINK_OUTAGE].ended_s == 5.0
    assert rows[FaultKind.PLANNER_ERROR].started_s == 1.0 and not sched.pending


def _journal(path: Path) -> list[dict]:
    w = journal.Journal(path, period_s=0.0)
    w.open()
    w.prepared("reference", {"MPC_XY_VEL_MAX": (12.0, 9)})
    expected = []
    for k in range(20):
        bits = {"n1": 1000.0 * k}
        w.progress(100.0 + k, 50.0 if k >= 3 else None, bits, "fly")
        expected.append(bits)
    w.close()
    return expected


def test_journal_reads_back_after_a_kill_at_any_byte(tmp_path: Path) -> None:
    path = tmp_path / "journal.jsonl"
    _journal(path)
    whole = path.read_bytes()
    full = journal.read(path)
    assert full.mission == "reference" and full.restore == {"MPC_XY_VEL_MAX": (12.0, 9)}
    assert full.bits_received == {"n1": 19000.0} and full.mission_start_wall_s == 50.0 and full.skipped == 0
    previous = -1.0
    for cut in range(0, len(whole) + 1, 7):  # a SIGKILL mid-write leaves a prefix of the file
        path.write_bytes(whole[:cut])
        state = journal.read(path)
        assert state.skipped <= 1  # at most the torn last line
        got = state.bits_received.get("n1", -1.0)
        assert got >= previous  # a longer prefix never knows less
        previous = got
    # a restarted writer appends after a torn line, and the reader takes both sides of it
    path.write_bytes(whole[: len(whole) - 5])
    w = journal.Journal(path)
    w.open()
    w.progress(200.0, 50.0, {"n1": 25000.0}, "fly")
    w.close()
    state = journal.read(path)
    assert state.bits_received == {"n1": 25000.0} and state.skipped == 1


def test_journal_that_ended_or_is_missing_is_refused(tmp_path: Path) -> None:
    with pytest.raises(journal.JournalError, match="no journal"):
        journal.read(tmp_path / "nope.jsonl")
    path = tmp_path / "journal.jsonl"
    w = journal.Journal(path)
    w.open()
    w.end("completed")
    w.close()
    assert journal.read(path).ended == "completed"


def test_faulty_planner_raises_then_stalls_on_mission_time() -> None:
    mission = Mission.from_file(MISSIONS / "reference.toml")
    inner = make_planner("dwa", mission)
    clock = [1000.0]
    slept: list[float] = []
    faults = (FaultSpec.parse("planner-error@10s"), FaultSpec.parse("planner-stall@20s:2s"))
    start: list[float | None] = [None]
    p = FaultyPlanner(inner, faults, lambda: start[0], clock=lambda: clock[0], sleep=slept.append)
    assert isinstance(p, Planner) and p.name == "dwa"
    req = PlanRequest.initial(mission, oracle=True)
    assert p.plan(req).usable  # before the mission starts: no fault
    start[0] = 1000.0
    clock[0] = 1009.0
    assert p.plan(req).usable
    clock[0] = 1010.5
    for _ in range(ERROR_SOLVES):
        with pytest.raises(InjectedPlannerError):
            p.plan(req)
    assert p.plan(req).usable
    clock[0] = 1020.5
    assert p.plan(req).usable and slept == [pytest.approx(1.5)]
    assert p.plan(req).usable and len(slept) == 1  # one stall per fault
    assert [i["kind"] for i in p.injected] == ["planner-error"] * ERROR_SOLVES + ["planner-stall"]


def test_udp_relay_forwards_both_ways_and_drops_while_down() -> None:
    a, b = free_port(), free_port()
    relay = UdpRelay(a, b)
    relay.start()
    companion = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    companion.bind(("127.0.0.1", b))
    companion.settimeout(1.0)
    autopilot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    autopilot.settimeout(1.0)
    try:
        autopilot.sendto(b"hb", ("127.0.0.1", a))
        data, relay_addr = companion.recvfrom(100)
        assert data == b"hb"
        companion.sendto(b"sp", relay_addr)
        assert autopilot.recvfrom(100)[0] == b"sp"
        relay.down()
        autopilot.sendto(b"lost", ("127.0.0.1", a))
        companion.sendto(b"lost", relay_addr)
        with pytest.raises(TimeoutError):
            companion.recvfrom(100)
        with pytest.raises(TimeoutError):
            autopilot.recvfrom(100)
        relay.up()
        autopilot.sendto(b"back", ("127.0.0.1", a))
        assert companion.recvfrom(100)[0] == b"back"
        assert relay.counters.dropped == 2
    finally:
        relay.stop()
        companion.close()
        autopilot.close()


def test_tcp_relay_cuts_connections_and_refuses_while_down() -> None:
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(4)
    relay_port = free_port(socket.SOCK_STREAM)
    relay = TcpRelay(relay_port, server.getsockname()[1], cut_connections=True)
    relay.start()
    try:
        client = socket.create_connection(("127.0.0.1", relay_port), timeout=2.0)
        upstream, _ = server.accept()
        upstream.settimeout(2.0)
        client.sendall(b"hello")
        assert upstream.recv(10) == b"hello"
        relay.down()
        assert client.recv(10) == b""  # the connection is cut
        late = socket.create_connection(("127.0.0.1", relay_port), timeout=2.0)
        late.settimeout(2.0)
        assert late.recv(10) == b""  # and a new one refused
        relay.up()
        again = socket.create_connection(("127.0.0.1", relay_port), timeout=2.0)
        server.settimeout(2.0)
        upstream2, _ = server.accept()
        again.sendall(b"again")
        upstream2.settimeout(2.0)
        assert upstream2.recv(10) == b"again"
        assert relay.counters.cut == 1
    finally:
        relay.stop()
        server.close()


def test_relay_for_urls() -> None:
    relay, url = relay_for("tcp:127.0.0.1:5760", free_port(), free_port(socket.SOCK_STREAM))
    assert isinstance(relay, TcpRelay) and url.startswith("tcp:127.0.0.1:")
    relay.stop()
    with pytest.raises(ValueError, match="no relay"):
        relay_for("udpout:127.0.0.1:14540", 1, 2)
