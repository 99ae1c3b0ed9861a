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


#: Tests that fly on the wall clock (a simulator or an autopilot in real time): they mostly wait, though a flight
#: uses about two thirds of a core (companion and simulator, measured on a reference flight). Every other test
#: computes flat out (the evaluator's virtual-clock flights, planning, campaigns).
REAL_TIME = (
    "test_real_autopilots.py",
    "test_fault_flights.py",
    "test_sitl.py",
    "test_compose.py",
    "test_zenoh_acl.py",
    "test_signing.py",
    "test_conformance.py",
    "test_sim_mavsdk",
    "test_sim_pymavlink.py",
    "test_sim_zenoh.py",
    "test_preflight.py",
    "test_ingest.py",
)

#: The longest tests (minutes each among the 25 slowest that CI prints), run first in this order
#: (longest-processing-time-first): the short ones after them fill the workers up evenly, rather than one worker
#: waiting out a long test that started last.
LONGEST_FIRST = (
    "hard-five-nodes",
    "hard-fleeing-node",
    "test_compose.py",
    "test_same_seed_same_results",
    "test_real_autopilots.py",
    "test_fault_flights.py",
    "test_sitl.py",
    "test_campaign.py",
    "test_zenoh_acl.py",
    "test_signing.py",
)


def pytest_collection_modifyitems(config, items):
    """Longest first; and every test that computes flat out in one xdist group, so that ``-n 3 --dist loadgroup``
    runs them one after another on one worker while the other two fly real-time flights side by side (on two cores:
    one computing test and two flights, a little over two cores' demand)."""

    def rank(item) -> int:
        return next((k for k, key in enumerate(LONGEST_FIRST) if key in item.nodeid), len(LONGEST_FIRST))

    items.sort(key=rank)  # stable: the rest keep their order
    for item in items:
        if not any(key in item.nodeid for key in REAL_TIME):
            item.add_marker(pytest.mark.xdist_group("compute"))
