from __future__ import annotations

import os
import signal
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


def default_sigint() -> None:
    """A child process's SIGINT at its default, as a terminal's foreground job has it (``preexec_fn``): pytest-xdist's
    workers ignore SIGINT, their children inherit that, and a Python started with it ignored never raises
    KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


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
    "test_campaign.py",
    "test_real_autopilots.py",
    "test_fault_flights.py",
    "test_sitl.py",
    "test_zenoh_acl.py",
    "test_signing.py",
)

#: How many real-time flights run at once: each in its own xdist group (one worker flies it, one flight after
#: another), the flights dealt out to the groups in turn, longest first. Two flights take about 1.3 of the two cores.
FLIGHT_LANES = 2
#: The niceness a worker takes on when it first runs a test that computes flat out: the flights, at niceness 0, get
#: the processor when they need it and the computing tests take what is left, rather than both being slowed alike
#: (a late setpoint or replan fails a flight; a slower computation only ends later). A worker never gives its
#: niceness back (only root may): it runs no flight after its first computing test, since the flights are dealt out
#: to their lanes' workers first (``--dist loadgroup`` hands out the largest groups first).
COMPUTE_NICENESS = 10


def is_real_time(item) -> bool:
    return any(key in item.nodeid for key in REAL_TIME)


def pytest_collection_modifyitems(config, items):
    """Longest first; the real-time flights in ``FLIGHT_LANES`` xdist groups, every other test on its own, so that
    ``-n 3 --dist loadgroup`` flies two flights side by side on two workers while the third computes (and the
    flight workers join it when their flights are done)."""

    def rank(item) -> int:
        return next((k for k, key in enumerate(LONGEST_FIRST) if key in item.nodeid), len(LONGEST_FIRST))

    items.sort(key=rank)  # stable: the rest keep their order
    flights = [item for item in items if is_real_time(item)]
    for k, item in enumerate(flights):
        item.add_marker(pytest.mark.xdist_group(f"flights-{k % FLIGHT_LANES}"))


_niced = False


def pytest_runtest_setup(item):
    """Under xdist, a worker's first computing test lowers the worker's priority for good (``COMPUTE_NICENESS``)."""
    global _niced
    if _niced or is_real_time(item) or "PYTEST_XDIST_WORKER" not in os.environ:
        return
    os.nice(COMPUTE_NICENESS)
    _niced = True
