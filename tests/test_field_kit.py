"""The companion as a service on companion hardware: its output folder across restarts, a recording that stops
before the disk fills, settings from the environment, and the shipped install files."""

from __future__ import annotations

import configparser
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from companion.flight import journal, outdir
from companion.flight.recording import Recorder

ROOT = Path(__file__).resolve().parents[1]
T0 = 1_797_000_000.0  # a UNIX time: 2026-12-11 14:40:00 UTC


def _flight(out: Path, mission: str, ended: str | None, finished: bool) -> None:
    writer = journal.Journal(out / "journal.jsonl")
    writer.open()
    writer.prepared(mission, {})
    writer.progress(T0, T0, {"n1": 1000.0}, "fly")
    if ended:
        writer.end(ended)
    writer.close()
    (out / "companion.rrd").write_bytes(b"x" * 100)
    if finished:
        (out / "companion.json").write_text("{}")


def test_an_unfinished_flight_is_resumed_in_place(tmp_path: Path) -> None:
    out = tmp_path / "flight"
    _flight(out, "reference", ended=None, finished=False)
    assert outdir.claim(out, "reference", 0, T0) is True
    assert (out / "journal.jsonl").exists() and not list(tmp_path.glob("flight-*"))


def test_a_finished_or_foreign_flight_is_moved_aside_never_deleted(tmp_path: Path) -> None:
    out = tmp_path / "flight"
    _flight(out, "reference", ended="completed", finished=True)
    assert outdir.claim(out, "reference", 0, T0) is False
    (aside,) = tmp_path.glob("flight-*")
    assert aside.name == "flight-20261211-144000" and (aside / "companion.json").exists()
    assert out.is_dir() and not any(out.iterdir())
    # another mission's unfinished journal is not resumed either; a second move the same second gets its own name
    _flight(out, "multi-node", ended=None, finished=False)
    assert outdir.claim(out, "reference", 0, T0) is False
    assert sorted(p.name for p in tmp_path.glob("flight-*")) == ["flight-20261211-144000", "flight-20261211-144000-2"]


def test_the_oldest_flights_go_while_the_disk_is_short(tmp_path: Path) -> None:
    out = tmp_path / "flight"
    for k, stamp in enumerate(("20261201-080000", "20261202-080000", "20261203-080000")):
        old = tmp_path / f"flight-{stamp}"
        old.mkdir()
        (old / "companion.rrd").write_bytes(b"x" * (k + 1))
    free = iter([10, 10, 50])  # short until two flights are gone

    kept = outdir.claim(out, "reference", 40, T0, free_bytes=lambda folder: next(free))
    assert kept is False
    assert sorted(p.name for p in tmp_path.glob("flight-*")) == ["flight-20261203-080000"]


def test_a_recording_stops_cleanly_when_the_disk_runs_short(tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    free = {"bytes": 10**12}
    rec = Recorder(tmp_path / "c.rrd", "rid", min_free_bytes=10**9, free_bytes=lambda folder: free["bytes"])
    rec.open()
    for k in range(600):
        if k == 300:
            free["bytes"] = 10**8  # the disk fills while flying
        rec.time(k * 0.02, T0 + k * 0.02)
        rec.uav_pose(np.array([k, 0.0, 10.0]), np.zeros(3), k * 0.02, T0 + k * 0.02)
    rec.close()
    assert rec.stopped_low_disk
    poses = sum(
        c.num_rows for c in RrdReader(str(tmp_path / "c.rrd")).stream().to_chunks() if "pose" in str(c.entity_path)
    )
    # checked every 250 samples: stopped at the first check after the disk filled, the file still readable
    assert poses == 500


def test_the_companion_takes_its_settings_from_the_environment(tmp_path: Path) -> None:
    env = {
        **os.environ,
        "CORRIDOR_MISSION": str(ROOT / "missions" / "reference.toml"),
        "CORRIDOR_PLANNER": "no-such-planner",
    }
    run = subprocess.run(
        [sys.executable, "-m", "companion.cli", "companion"], env=env, capture_output=True, text=True, check=False
    )
    assert run.returncode == 2 and "unknown planner 'no-such-planner'" in run.stderr  # the mission was read
    env.pop("CORRIDOR_MISSION")
    run = subprocess.run(
        [sys.executable, "-m", "companion.cli", "companion"], env=env, capture_output=True, text=True, check=False
    )
    assert run.returncode == 2 and "CORRIDOR_MISSION" in run.stderr


def test_the_unit_file_and_its_environment_agree_with_the_cli() -> None:
    from companion.cli import build_parser

    unit = configparser.ConfigParser(interpolation=None, strict=False)
    unit.read(ROOT / "deploy" / "systemd" / "corridor-companion.service")
    service = unit["Service"]
    assert service["Restart"] == "on-failure" and service["User"] == "corridor"
    assert "network-online.target" in unit["Unit"]["After"]
    env_file = ROOT / "deploy" / "systemd" / "companion.env"
    names = [line.split("=", 1)[0] for line in env_file.read_text().splitlines() if line and line[0] != "#"]
    options = {a.dest.upper() for a in build_parser()._subparsers._group_actions[0].choices["companion"]._actions}
    for name in names:
        assert name.startswith("CORRIDOR_") and name.removeprefix("CORRIDOR_") in options, name
    assert "CORRIDOR_AUTO_RESUME" in names and "CORRIDOR_OUT" in names
    router = (ROOT / "deploy" / "mavlink-router" / "main.conf").read_text()
    assert "Baud = 921600" in router and "Port = 14540" in router
