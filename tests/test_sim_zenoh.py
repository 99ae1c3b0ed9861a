"""The simulator's world on real Zenoh: a subscriber here is the hub, the sim connects."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS
from simproc import SimProcess, free_port

from companion.model import bus

pytestmark = pytest.mark.sitl
zenoh = pytest.importorskip("zenoh")


def static_mission(tmp: Path, rate_hz: float) -> Path:
    text = (MISSIONS / "reference.toml").read_text()
    text = text.replace("report_rate_hz = 2.0", f"report_rate_hz = {rate_hz}")
    text = text.replace('motion = { kind = "constant_velocity", velocity_m_s = [2.0, -1.0, 0.0] }', "")
    text = text.replace('motion = { kind = "constant_velocity", velocity_m_s = [1.5, 0.0, 0.0] }', "")
    text = text.replace('motion = { kind = "constant_velocity", velocity_m_s = [-1.0, -0.5, 0.0] }', "")
    path = tmp / "static.toml"
    path.write_text(text)
    return path


def test_reports_and_radio_on_zenoh(tmp_path: Path) -> None:
    rate_hz = 5.0
    port = free_port(socket.SOCK_STREAM)
    hub = zenoh.open(bus.config(bus.Role.HUB, endpoint=f"tcp/127.0.0.1:{port}"))
    got: dict[str, list] = {}
    lock = threading.Lock()

    def on_sample(sample) -> None:
        payload = json.loads(sample.payload.to_bytes())
        with lock:
            got.setdefault(str(sample.key_expr), []).append((payload, str(sample.encoding)))

    sub = hub.declare_subscriber("corridor/reference/**", on_sample)
    try:
        with SimProcess(static_mission(tmp_path, rate_hz), tmp_path, zenoh_port=port):
            time.sleep(12.0)
    finally:
        sub.undeclare()
        hub.close()
    keys = {
        "corridor/reference/node/n1/report",
        "corridor/reference/jammer/j1/report",
        "corridor/reference/jammer/j2/report",
        "corridor/reference/radio/n1",
    }
    assert keys <= set(got)
    truth = {"n1": [450.0, 350.0], "j1": [250.0, 550.0], "j2": [700.0, 600.0]}
    errors = []
    for key in keys - {"corridor/reference/radio/n1"}:
        samples = got[key]
        assert all(enc == "application/json" for _, enc in samples)
        stamps = np.array([p["stamp_s"] for p, _ in samples])
        for p, _ in samples:
            assert set(p) >= {"id", "stamp_s", "position_m"} and len(p["position_m"]) == 3
            assert p["position_m"][2] == 0.0
        measured = (len(stamps) - 1) / (stamps[-1] - stamps[0])
        assert measured == pytest.approx(rate_hz, rel=0.10)
        ident = samples[0][0]["id"]
        errors.extend(np.array([p["position_m"][:2] for p, _ in samples]) - truth[ident])
    err = np.array(errors)
    assert err.std() == pytest.approx(2.0, rel=0.20)
    radio = [p for p, _ in got["corridor/reference/radio/n1"]]
    assert all(set(p) >= {"node_id", "stamp_s", "bits_received_total", "rate_bps", "sinr_db"} for p in radio)
    stamps = np.array([p["stamp_s"] for p in radio])
    assert (len(stamps) - 1) / (stamps[-1] - stamps[0]) == pytest.approx(10.0, rel=0.10)
    totals = [p["bits_received_total"] for p in radio]
    assert totals == sorted(totals)  # cumulative
