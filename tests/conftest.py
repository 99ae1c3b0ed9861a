from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))

MISSIONS = ROOT / "missions"


@pytest.fixture
def reference_path() -> Path:
    return MISSIONS / "reference.toml"


def mission_dict(path: Path, node_power_mw: float | None = None) -> dict:
    data = tomllib.loads(path.read_text())
    if node_power_mw is not None:
        for node in data["nodes"]:
            node["power_mw"] = node_power_mw
    return data
