"""Strict validation of reports and radio counts; tracks from valid reports."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS
from simproc import free_port

from companion.flight.ingest import Ingest, Rejection
from companion.model.mission import Mission

NOW = 1_700_000_000.0


@pytest.fixture
def ingest() -> Ingest:
    return Ingest(Mission.from_file(MISSIONS / "reference.toml"))


def report(ident: str = "n1", stamp: float = NOW, pos=(450.0, 350.0, 0.0), **extra) -> bytes:
    return json.dumps({"id": ident, "stamp_s": stamp, "position_m": list(pos), **extra}).encode()


BAD = [
    (b"{nope", Rejection.BAD_JSON),
    (b"\xff\xfe", Rejection.BAD_JSON),
    (b"[1, 2]", Rejection.BAD_JSON),
    (json.dumps({"id": "n1", "stamp_s": NOW}).encode(), Rejection.MISSING_FIELD),
    (json.dumps({"id": "n1", "position_m": [0, 0, 0]}).encode(), Rejection.MISSING_FIELD),
    (json.dumps({"id": "n1", "stamp_s": NOW, "position_m": [0, 0]}).encode(), Rejection.MISSING_FIELD),
    (json.dumps({"id": "n1", "stamp_s": NOW, "position_m": ["a", 0, 0]}).encode(), Rejection.MISSING_FIELD),
    (report(pos=(math.nan, 0.0, 0.0)), Rejection.NON_FINITE),
    (report(pos=(1e9, 0.0, 0.0)), Rejection.OUT_OF_RANGE),
    (report(position_sigma_m=-1.0), Rejection.OUT_OF_RANGE),
    (report(ident="n9"), Rejection.UNKNOWN_ID),
    (report(ident=7), Rejection.UNKNOWN_ID),  # type: ignore[arg-type]
    (report(stamp=NOW - 60.0), Rejection.STALE),
    (report(stamp=NOW + 60.0), Rejection.OUT_OF_RANGE),
]


@pytest.mark.parametrize(("payload", "kind"), BAD, ids=[b[1].value + str(i) for i, b in enumerate(BAD)])
def test_bad_reports_are_counted_by_kind_and_dropped(ingest: Ingest, payload: bytes, kind: Rejection) -> None:
    assert not ingest.report("node", payload, NOW)
    assert ingest.counters.rejected == {kind.value: 1}
    assert ingest.tracks == {}


def test_out_of_order_and_too_fast(ingest: Ingest) -> None:
    assert ingest.report("node", report(stamp=NOW), NOW)
    assert not ingest.report("node", report(stamp=NOW - 0.1), NOW)  # older than the last
    assert not ingest.report("node", report(stamp=NOW + 0.01), NOW)  # 100 Hz from one entity
    assert ingest.counters.rejected == {"out_of_order": 1, "rate_limited": 1}


def test_outliers_are_dropped_then_a_lost_track_restarts(ingest: Ingest) -> None:
    for k in range(6):
        assert ingest.report("node", report(stamp=NOW + 0.5 * k, pos=(450.0 + k, 350.0, 0.0)), NOW + 0.5 * k)
    t = NOW + 3.0
    assert not ingest.report("node", report(stamp=t, pos=(900.0, 50.0, 0.0)), t)
    assert ingest.counters.rejected == {"outlier": 1}
    for k in range(1, 12):  # the node really is over there now
        ingest.report("node", report(stamp=t + 0.5 * k, pos=(900.0, 50.0, 0.0)), t + 0.5 * k)
    np.testing.assert_allclose(ingest.tracks["node/n1"].position_m[:2], [900.0, 50.0], atol=1.0)


def test_a_burst_of_gross_errors_does_not_drag_the_track(ingest: Ingest) -> None:
    # 5 s of reports each 40 m off in a random direction (the report-noise fault), then the truth again
    rng = np.random.default_rng(3)
    for k in range(6):
        assert ingest.report("node", report(stamp=NOW + 0.5 * k, pos=(450.0, 350.0, 0.0)), NOW + 0.5 * k)
    t = NOW + 3.0
    for k in range(25):
        heading = rng.uniform(0.0, 2.0 * np.pi)
        pos = (450.0 + 40.0 * np.cos(heading), 350.0 + 40.0 * np.sin(heading), 0.0)
        ingest.report("node", report(stamp=t + 0.2 * k, pos=pos), t + 0.2 * k)
    np.testing.assert_allclose(ingest.tracks["node/n1"].position_m[:2], [450.0, 350.0], atol=2.0)
    assert ingest.counters.rejected.get("outlier", 0) >= 20
    t += 5.2
    assert ingest.report("node", report(stamp=t, pos=(450.5, 350.0, 0.0)), t)  # the truth is still accepted


def test_tracks_and_models(ingest: Ingest) -> None:
    for k in range(20):
        t = NOW + 0.5 * k
        ingest.report("node", report(stamp=t, pos=(450.0 + 2.0 * 0.5 * k, 350.0 - 0.5 * k, 0.0)), t)
    nodes, jammers = ingest.models()
    future = nodes[0].position_m(np.array([NOW + 20.0]))[0]
    np.testing.assert_allclose(future[:2], [490.0, 330.0], atol=1.5)
    # jammers not yet reported: their mission position, static
    np.testing.assert_allclose(jammers[0].position_m(np.array([NOW + 20.0]))[0], [250.0, 550.0, 0.0])


def test_radio_counts_give_remaining_data(ingest: Ingest) -> None:
    radio = {"node_id": "n1", "stamp_s": NOW, "bits_received_total": 50e3, "rate_bps": 9000.0, "sinr_db": 3.0}
    assert ingest.radio(json.dumps(radio).encode(), NOW)
    assert ingest.remaining_bits().tolist() == [150e3]
    bad = dict(radio, stamp_s=NOW + 0.1, bits_received_total=-5.0)
    assert not ingest.radio(json.dumps(bad).encode(), NOW)
    assert not ingest.radio(json.dumps(dict(radio, node_id="zz", stamp_s=NOW + 0.2)).encode(), NOW)
    assert ingest.remaining_bits().tolist() == [150e3]


def test_companion_without_autopilot_says_so_and_exits_link_lost(tmp_path: Path) -> None:
    hub = tmp_path / "hub.json5"
    hub.write_text(
        json.dumps(
            {
                "mode": "peer",
                "scouting": {"multicast": {"enabled": False}},
                "listen": {"endpoints": [f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"]},
            }
        )
    )
    start = time.monotonic()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "companion.cli",
            "companion",
            str(MISSIONS / "reference.toml"),
            "--mavlink",
            f"udpin:127.0.0.1:{free_port()}",
            "--link-wait-s",
            "6",
            "--out",
            str(tmp_path / "out"),
            "--zenoh",
            str(hub),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1
    assert time.monotonic() - start < 60
    assert "waiting for the autopilot" in proc.stderr
    assert "exit: link lost" in proc.stdout
    assert "Traceback" not in proc.stderr
