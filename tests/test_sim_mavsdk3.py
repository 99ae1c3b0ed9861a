"""``mavsdk<4`` (the gRPC ``System()`` API most existing scripts use), unmodified, flies the simulator.

The client (tests/mavsdk3_client.py) runs in its own environment: ``$CORRIDOR_MAVSDK3_PYTHON`` or
``.venv-mavsdk3/bin/python`` (``.ci/run`` makes it). Checked on the simulator's ground truth.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS, ROOT
from simproc import SimProcess

from companion.model import frames
from companion.model.mission import Mission
from companion.sitl import free_port

pytestmark = pytest.mark.sitl

PYTHON = Path(os.environ.get("CORRIDOR_MAVSDK3_PYTHON", ROOT / ".venv-mavsdk3" / "bin" / "python"))
CLIENT = Path(__file__).with_name("mavsdk3_client.py")


@pytest.mark.skipif(not PYTHON.exists(), reason="no mavsdk<4 environment (CORRIDOR_MAVSDK3_PYTHON)")
def test_mavsdk3_grpc_api_goto_mission_body_offboard_return(tmp_path: Path) -> None:
    mission = Mission.from_file(MISSIONS / "reference.toml")
    lat0, lon0, alt0 = frames.enu_to_geodetic(mission.origin, (0.0, 0.0, 0.0))
    # mavsdk_server's own default port (50051) was taken on a CI machine once; the client failed to bind and hung
    grpc_port = free_port(socket.SOCK_STREAM)
    with SimProcess(MISSIONS / "reference.toml", tmp_path, truth=True) as sim:
        proc = subprocess.run(
            [str(PYTHON), str(CLIENT), str(sim.mavlink_port), str(grpc_port), repr(lat0), repr(lon0), repr(alt0)],
            capture_output=True,
            text=True,
            timeout=400,
        )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["goto_mode"] == "HOLD" and out["rtl_mode"] == "RETURN_TO_LAUNCH"
    assert out["downloaded"] == 2 and out["mission_finished"] is True
    rows = sim.truth()
    ned = frames.enu_to_ned(np.array([r["position_m"] for r in rows]))
    vel = frames.enu_to_ned(np.array([r["velocity_m_s"] for r in rows]))
    for target in ((40.0, 30.0, -25.0), (40.0, -30.0, -20.0), (0.0, -30.0, -20.0)):  # go-to, then the waypoints
        assert np.linalg.norm(ned - np.array(target), axis=1).min() < 1.5, target
    # body forward at 4 m/s while facing north: a sustained phase of 4 m/s north, nothing east or down
    north = (np.abs(vel[:, 0] - 4.0) < 0.3) & (np.abs(vel[:, 1]) < 0.3) & (np.abs(vel[:, 2]) < 0.3)
    assert north.sum() > 50  # a second of 50 Hz truth
    assert np.linalg.norm(ned[-1, :2]) < 2.0 and ned[-1, 2] > -0.5  # home, on the ground
