"""Mission loading: the reference values, and one clear line for every bad file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import MISSIONS

from companion.model.mission import Mission, MissionError, MotionKind

REFERENCE = (MISSIONS / "reference.toml").read_text()


def test_reference_mission_values() -> None:
    m = Mission.from_file(MISSIONS / "reference.toml")
    assert m.uav.start_m == (0.0, 0.0, 60.0) and m.uav.end_m == (1000.0, 200.0, 60.0)
    (n1,) = m.nodes
    assert n1.position_m == (450.0, 350.0, 0.0) and n1.power_mw == 100.0 and n1.data_bits == 200e3
    assert n1.motion.kind is MotionKind.CONSTANT_VELOCITY and n1.motion.velocity_m_s == (2.0, -1.0, 0.0)
    assert [j.id for j in m.jammers] == ["j1", "j2"] and all(j.power_mw == 1000.0 for j in m.jammers)
    assert [(o.center_m, o.radius_m, o.height_m) for o in m.obstacles] == [
        ((250.0, 60.0), 40.0, 150.0),
        ((520.0, 250.0), 35.0, 120.0),
        ((820.0, 180.0), 45.0, 180.0),
    ]
    assert m.radio.min_rate_bps == 2400.0 and m.radio.bandwidth_hz == 10e3 and m.planner.slot_s == 0.1


def test_multi_node_mission_values() -> None:
    m = Mission.from_file(MISSIONS / "multi-node.toml")
    assert [n.id for n in m.nodes] == ["n1", "n2", "n3"]
    assert m.nodes[0].motion.kind is MotionKind.WAYPOINTS and m.nodes[0].motion.loop
    assert m.nodes[2].motion.kind is MotionKind.STATIC
    assert m.uav.geofence_m == ((-200.0, -500.0), (1400.0, 600.0))
    assert len(m.obstacles) == 4


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


BAD = [
    ("wrong type", ("power_mw = 100.0", 'power_mw = "loud"'), "nodes[0].power_mw"),
    ("missing field", ("data_bits = 200e3\n", ""), "nodes[0].data_bits"),
    ("negative power", ("power_mw = 100.0", "power_mw = -5.0"), "nodes[0].power_mw"),
    (
        "unknown motion",
        ('kind = "constant_velocity", velocity_m_s = [2.0, -1.0, 0.0]', 'kind = "teleport"'),
        "nodes[0].motion.kind",
    ),
    ("start in obstacle", ("start_m = [0.0, 0.0, 60.0]", "start_m = [250.0, 60.0, 60.0]"), "uav.start_m"),
    ("start outside fence", ("start_m = [0.0, 0.0, 60.0]", "start_m = [-500.0, 0.0, 60.0]"), "uav.start_m"),
    ("end above band", ("end_m = [1000.0, 200.0, 60.0]", "end_m = [1000.0, 200.0, 260.0]"), "uav.end_m"),
    ("not a vector", ("start_m = [0.0, 0.0, 60.0]", "start_m = [0.0, 60.0]"), "uav.start_m"),
    ("unknown field", ("min_rate_bps = 2400.0", "min_rate_bps = 2400.0\nmin_rate_kbps = 2.4"), "radio.min_rate_kbps"),
    (
        "unknown visiting order",
        ("safe_distance_m = 10.0", 'safe_distance_m = 10.0\nvisiting_order = "fastest"'),
        "planner.visiting_order",
    ),
]


@pytest.mark.parametrize(("label", "edit", "field"), BAD, ids=[b[0] for b in BAD])
def test_bad_mission_names_file_and_field(tmp_path: Path, label: str, edit: tuple[str, str], field: str) -> None:
    old, new = edit
    assert old in REFERENCE
    path = _write(tmp_path, REFERENCE.replace(old, new, 1))
    with pytest.raises(MissionError) as info:
        Mission.from_file(path)
    message = str(info.value)
    assert str(path) in message and field in message
    assert "\n" not in message


def test_not_toml(tmp_path: Path) -> None:
    path = _write(tmp_path, "name = [unclosed")
    with pytest.raises(MissionError, match="not valid TOML"):
        Mission.from_file(path)


def test_cli_bad_mission_is_one_line_exit_2(tmp_path: Path) -> None:
    path = _write(tmp_path, REFERENCE.replace("power_mw = 100.0", "power_mw = -1.0", 1))
    proc = subprocess.run([sys.executable, "-m", "companion.cli", "plan", str(path)], capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "nodes[0].power_mw" in lines[0] and str(path) in lines[0]
    assert "Traceback" not in proc.stderr


def test_with_node_power_and_seeded_rng() -> None:
    m = Mission.from_file(MISSIONS / "reference.toml").with_node_power(500.0)
    assert m.nodes[0].power_w == pytest.approx(0.5)
    assert m.rng().random() == m.rng().random()
    with pytest.raises(MissionError):
        m.with_node_power(float("nan"))
