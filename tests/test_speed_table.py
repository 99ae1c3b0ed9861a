"""The speed table is computed from the measured figures: verdicts and gains follow the numbers, both ways."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from sim.evaluation.speed import TARGETS, score

ROOT = Path(__file__).resolve().parents[1]


def _benchmark_script(name: str):
    """``benchmarks/<name>.py`` loaded as a module (the benchmarks are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"{name}_script", ROOT / "benchmarks" / f"{name}.py")
    assert spec and spec.loader
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def _values(scale: float) -> dict[str, float]:
    """Every figure at ``scale`` × its target."""
    return {name: target * scale for name, (_before, target, _larger) in TARGETS.items()}


def test_a_figure_is_met_on_the_right_side_of_its_target() -> None:
    at = score(_values(1.0))
    assert all(f["met"] for f in at.values())
    twice = score(_values(2.0))
    for name, (_before, _target, larger) in TARGETS.items():
        assert twice[name]["met"] is larger  # twice a speed meets it, twice a time does not


def test_the_gain_is_above_one_when_the_figure_improved() -> None:
    values = {name: before for name, (before, _t, _l) in TARGETS.items()}
    assert all(f["gain"] == pytest.approx(1.0) for f in score(values).values())
    better = {n: (b * 2 if larger else b / 2) for n, (b, _t, larger) in TARGETS.items()}
    assert all(f["gain"] == pytest.approx(2.0) for f in score(better).values())


def test_the_benchmark_script_prints_every_figure_and_counts_what_is_met() -> None:
    script = _benchmark_script("speed")
    values = _values(2.0)
    text = script.table({"mission": "reference", "figures": score(values)}, "corridor bench m.toml")
    assert text.count("\n| ") == len(TARGETS) + 1  # header and one row per figure
    met = sum(1 for _b, _t, larger in TARGETS.values() if larger)
    assert f"{met} of {len(TARGETS)} targets met." in text


def test_the_profile_attributes_samples_to_their_figure_and_category() -> None:
    """Synthetic perf and py-spy samples: each lands in its figure (by its time between the child's marks, or by
    its workload's frame), in the category of its library or the part of its innermost project frame, and the
    report's shares are computed from those counts."""
    script = _benchmark_script("native_profile")
    timeline = script.Timeline(
        [
            (10.0, "cfc-sca-fast", "build"),
            (11.0, "cfc-sca-fast", "warm"),
            (12.0, "", "between"),
            (20.0, "second start", "build"),
            (21.0, "second start", "cold"),
            (22.0, "", "between"),
        ]
    )
    fatrop = "/v/casadi/libfatrop.so.1.1.8"
    perf = "\n".join(
        [f"  11.{k}00: 7f00 casadi::SXFunction::eval (/v/casadi/libcasadi.so.3.7)" for k in range(7)]
        + [f"  11.{k}50: 7f01 fatrop::AugSystemSolver::solve ({fatrop})" for k in range(3)]
        + ["  10.500: 7f02 casadi::SXElem::SXElem (/v/casadi/libcasadi.so.3.7)"]  # the build before warm
        + ["  20.500: 7f03 casadi::SXFunction::init (/v/casadi/libcasadi.so.3.7)"]
        + ["  21.500: 7f04 _PyEval_EvalFrameDefault (/usr/lib/libpython3.11.so.1.0)"]
        + ["  21.600: 7f06 [unknown] ([unknown])"]  # numba's compiled code
        + ["  30.000: 7f05 malloc (/usr/lib/libc.so.6)", "not a sample"]  # after every mark: no figure
    )
    native = script.parse_perf(perf, timeline)
    cats = script.CATEGORIES
    assert dict(native["warm replans"].categories) == {cats[0]: 7, cats[1]: 3}
    assert native["warm replans"].functions.most_common(1) == [("casadi::SXFunction::eval (libcasadi.so.3.7)", 7)]
    assert native["build (second start)"].categories[cats[3]] == 1
    assert native["cold plan (second start)"].categories[cats[5]] == 1
    assert native["cold plan (second start)"].categories[cats[7]] == 1
    assert set(native) == {"warm replans", "build (second start)", "cold plan (second start)"}
    top = "<module> (benchmarks/native_profile.py:1);main (benchmarks/native_profile.py:2)"
    raw = "\n".join(
        [
            f"{top};w_fast (b.py:9);run (companion/bench.py:77);CfcScaPlanner.replan (companion/planning/p.py:1) 4",
            f"{top};w_evaluator (b.py:8);fly (sim/evaluation/evaluate.py:1);step (sim/px4/vehicle.py:3) 6",
            f"{top};w_first_start (b.py:4);prepare (companion/flight/plancache.py:1) 9",  # not a figure
        ]
    )
    parts = script.parse_pyspy(raw)
    assert dict(parts["warm replans"]) == {"planner": 4}
    assert dict(parts["evaluator flight"]) == {"simulated vehicle and autopilot": 6}
    assert set(parts) == {"warm replans", "evaluator flight"}
    text = script.report(native, parts, "python benchmarks/native_profile.py")
    row = next(line for line in text.splitlines() if line.startswith(f"| {cats[0]} |"))
    assert row.split(" | ")[3] == "70 %"  # warm replans: 7 of 10 samples
    assert "the functions (SX virtual machine) are 70 % of that" in text
