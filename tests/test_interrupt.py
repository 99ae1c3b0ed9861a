"""Ctrl-C and SIGTERM stop one-process commands while CasADi is solving (see companion.flight.interrupt)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, default_sigint

from companion.flight.interrupt import interruptible


def test_interruptible_returns_the_result_and_raises_the_exception_of_its_computation() -> None:
    assert interruptible(lambda: 6 * 7) == 42

    def fails() -> None:
        raise ValueError("from the worker thread")

    with pytest.raises(ValueError, match="from the worker thread"):
        interruptible(fails)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("command", "sig"),
    [
        (["eval", "missions/multi-node.toml", "--planners", "cfc-sca-fast", "--seeds", "1", "--workers", "1"], "TERM"),
        (["plan", "missions/multi-node.toml"], "INT"),
    ],
    ids=["eval-kill", "plan-ctrl-c"],
)
def test_a_signal_during_a_solve_stops_a_one_process_command(tmp_path: Path, command: list[str], sig: str) -> None:
    """The signal lands during the build and first plan of the multi-node mission, in CasADi: before, CasADi took
    it as a reason to fail the solve in hand and the command carried on (a one-flight ``corridor eval`` was still
    flying 40 s after ``kill``); now it exits with 130 within seconds."""
    if command[0] == "eval":
        command = [*command, "--out", str(tmp_path / "eval")]
    env = {**os.environ, "CORRIDOR_CACHE": str(tmp_path / "cache")}  # a cold start: seconds of building and solving
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion.cli", *command],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_sigint,
    )
    try:
        time.sleep(8.0)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(getattr(signal, f"SIG{sig}"))
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=30.0)
        stopped_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "corridor: interrupted" in err
    assert stopped_s < 30.0
