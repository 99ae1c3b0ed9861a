from __future__ import annotations

import os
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


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """With CORRIDOR_NO_SKIPS=1 (``.ci/run`` sets it, having installed every component), a skip is a failure."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and os.environ.get("CORRIDOR_NO_SKIPS") == "1" and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.longrepr = f"skipped in CI, where every component is installed: {reason}"


#: The longest tests (minutes each among the 25 slowest that CI prints), run first in this order: the short ones
#: after them fill the workers up evenly, rather than one worker waiting out a long test that started last
#: (longest-processing-time-first). ``--dist load --maxschedchunk 1`` hands each worker one test at a time in this
#: order (by default it would deal the first quarter out in consecutive chunks: every long test to one worker).
LONGEST_FIRST = (
    "hard-five-nodes",
    "hard-fleeing-node",
    "test_compose.py",
    "test_same_seed_same_results",
    "test_real_autopilots.py",
    "test_fault_flights.py",
    "test_sitl.py",
    "test_campaign.py",
    "test_oracle_multi_node",
    "test_zenoh_acl.py",
    "test_signing.py",
)


def pytest_collection_modifyitems(config, items):
    def rank(item) -> int:
        return next((k for k, key in enumerate(LONGEST_FIRST) if key in item.nodeid), len(LONGEST_FIRST))

    items.sort(key=rank)  # stable: the rest keep their order
