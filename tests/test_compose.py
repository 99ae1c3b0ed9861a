"""The Docker image and compose file, built and flown: ``docker/compose.yaml`` with podman-compose.

The reference mission flies in two containers (simulator, companion) on the host's
loopback; the run's exit code is the companion's verdict against the simulator's
ground truth, and the flight is checked from truth.jsonl by the same independent
code as the SITL test, the recordings read back.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import uuid
from pathlib import Path

import pytest
from flights import check_flight, check_recordings, check_report

from companion.bench import run as run_bench
from companion.model.mission import Mission

pytestmark = [pytest.mark.container, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker" / "compose.yaml"


def _compose(project: str, *args: str, env: dict[str, str], timeout_s: float) -> subprocess.CompletedProcess:
    cmd = ["podman-compose", "-p", project, "-f", str(COMPOSE), *args]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s, check=False)


def test_compose_flies_the_reference_mission(tmp_path: Path) -> None:
    if shutil.which("podman-compose") is None or shutil.which("podman") is None:
        pytest.skip("podman and podman-compose are not installed (../shared/tools/container-engine.sh sets them up)")
    runs = tmp_path / "runs"
    runs.mkdir()
    runs.chmod(0o777)  # the image runs as uid 1000
    project = f"corridor-test-{uuid.uuid4().hex[:8]}"
    # MAVLink on 14640, not PX4 instance 0's 14540 (the PX4 preflight test's)
    env = {**os.environ, "CORRIDOR_RUNS": str(runs), "CORRIDOR_RECORDING_ID": project, "CORRIDOR_MAVLINK_PORT": "14640"}
    try:
        run = _compose(
            project,
            "up",
            "--build",
            "--abort-on-container-exit",
            "--exit-code-from",
            "companion",
            env=env,
            timeout_s=1200,
        )
    finally:
        _compose(project, "down", env=env, timeout_s=120)
    log = run.stdout[-6000:] + run.stderr[-3000:]
    assert run.returncode == 0, log
    out = runs / "compose"
    assert "against the truth: completed" in run.stdout, log
    summary = check_flight(out)
    assert summary["completed"] and summary["exit"] == "completed"
    assert summary["replans"] >= 10
    assert json.loads((out / "companion.json").read_text())["exit"] == "completed"
    check_recordings(out, summary)
    check_report(out, summary, tmp_path)
    # the same image plans with dwa: its compiled kernel builds in the slimmed environment, as uid 1000, and its
    # plans are the ones this process makes (the bench's first plan and every replan of the reference mission)
    bench = subprocess.run(
        ["podman", "run", "--rm", "localhost/corridor:latest", "bench", "missions/reference.toml", "--planner", "dwa"],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert bench.returncode == 0, bench.stderr[-3000:]
    inside = json.loads(bench.stdout)
    here = run_bench(Mission.from_file(ROOT / "missions" / "reference.toml"), "dwa")
    assert inside["status"] == "feasible" and inside["warm_status"] == {"feasible": inside["warm_replans"]}
    for key in ("mission_time_s", "warm_replans", "final_mission_time_s", "iterations"):
        assert inside[key] == here[key], key
