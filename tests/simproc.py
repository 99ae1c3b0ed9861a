"""Start the simulator as a real process on free loopback ports, for SITL tests."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from companion.sitl import free_port


def zenoh_peer_config(path: Path, hub_port: int) -> Path:
    path.write_text(
        json.dumps(
            {
                "mode": "peer",
                "scouting": {"multicast": {"enabled": False}},
                "listen": {"endpoints": []},
                "connect": {"endpoints": [f"tcp/127.0.0.1:{hub_port}"]},
            }
        )
    )
    return path


class SimProcess:
    """``corridor sim`` in a subprocess; stopped with SIGINT (a clean exit)."""

    def __init__(
        self,
        mission: Path,
        tmp: Path,
        mavlink_port: int | None = None,
        zenoh_port: int | None = None,
        truth: bool = False,
    ) -> None:
        self.mavlink_port = mavlink_port or free_port()
        self.zenoh_port = zenoh_port or free_port(socket.SOCK_STREAM)
        self.truth_path = tmp / "truth.jsonl" if truth else None
        cfg = zenoh_peer_config(tmp / "zenoh-peer.json5", self.zenoh_port)
        self.args = [
            sys.executable,
            "-m",
            "companion.cli",
            "sim",
            str(mission),
            "--mavlink",
            f"udpout:127.0.0.1:{self.mavlink_port}",
            "--zenoh",
            str(cfg),
        ]
        if self.truth_path is not None:
            self.args += ["--truth-out", str(self.truth_path)]
        self.log_path = tmp / "sim.log"
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> SimProcess:
        self._log = self.log_path.open("w")
        self.proc = subprocess.Popen(self.args, stdout=self._log, stderr=subprocess.STDOUT)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def truth(self) -> list[dict]:
        assert self.truth_path is not None
        return [json.loads(line) for line in self.truth_path.read_text().splitlines()]


def wait_for(predicate, timeout_s: float, interval_s: float = 0.05) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(interval_s)
    return False
