"""The built-in simulator answers a client's first sequence as the real PX4 1.16 SIH does.

tests/conformance.py runs the same pymavlink sequence against both (streams, a
parameter, Offboard without and with a pre-stream, an unknown command, arming,
take-off, the stream-loss failsafe and its mode, landing); every answer must
agree, within the tolerances written there. docs/conformance.md holds the table.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from conformance import compare, probe
from conftest import MISSIONS
from simproc import SimProcess

from companion import autopilot_sitl
from companion.flight.autopilots import AutopilotKind
from companion.model.mission import Mission

pytestmark = [
    pytest.mark.sitl,
    pytest.mark.autopilot,
    pytest.mark.skipif(not autopilot_sitl.available(AutopilotKind.PX4), reason="PX4 SITL not in ../shared/autopilots"),
]


def test_builtin_simulator_answers_like_px4(tmp_path: Path) -> None:
    path = MISSIONS / "reference.toml"
    mission = Mission.from_file(path)
    home_amsl = autopilot_sitl.home_geodetic(mission)[2]
    with SimProcess(path, tmp_path) as sim:
        builtin = probe(f"udpin:127.0.0.1:{sim.mavlink_port}", home_amsl)
    px4 = autopilot_sitl.start_px4(mission, tmp_path / "px4", 5, {"COM_OBL_RC_ACT": "5"})
    try:
        real = probe(px4.companion_url, home_amsl)
    finally:
        px4.stop()
    assert real["armed"] and real["mode_offboard"] == (6, 0)  # the sequence ran through on PX4
    assert compare(builtin, real) == []
    # the stream-loss failsafe: the simulator at COM_OF_LOSS_T (1 s); PX4 within a further second and a half
    assert 0.9 <= builtin["failsafe_after_s"] <= 1.5
    assert 0.9 <= real["failsafe_after_s"] <= 2.6
