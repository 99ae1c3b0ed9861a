"""The speed table is computed from the measured figures: verdicts and gains follow the numbers, both ways."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from sim.evaluation.speed import TARGETS, score

ROOT = Path(__file__).resolve().parents[1]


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
    spec = importlib.util.spec_from_file_location("speed_script", ROOT / "benchmarks" / "speed.py")
    assert spec and spec.loader
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    values = _values(2.0)
    text = script.table({"mission": "reference", "figures": score(values)}, "corridor bench m.toml")
    assert text.count("\n| ") == len(TARGETS) + 1  # header and one row per figure
    met = sum(1 for _b, _t, larger in TARGETS.values() if larger)
    assert f"{met} of {len(TARGETS)} targets met." in text


def _profile_script():
    spec = importlib.util.spec_from_file_location("native_profile", ROOT / "benchmarks" / "native_profile.py")
    assert spec and spec.loader
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def test_the_profile_attributes_samples_to_their_figure_and_category() -> None:
    """Synthetic py-spy stacks (root first): each lands in the figure of its workload function and the call
    under the bench, in the category of what it does; the report's shares are computed from those counts."""
    script = _profile_script()
    top = "<module> (benchmarks/native_profile.py:1);main (benchmarks/native_profile.py:2)"
    warm = f"{top};p_fast (benchmarks/native_profile.py:9);run (companion/bench.py:77)"
    solve = "CfcScaPlanner.replan (companion/planning/planners.py:1);casadi::FatropInterface::solve (x.so)"
    start = f"{top};p_second_start (benchmarks/native_profile.py:5);companion_start (sim/evaluation/speed.py:3)"
    raw = "\n".join(
        [
            f"{warm};{solve};casadi::calc_function<double> (x.so);casadi::SXFunction::eval (libcasadi.so) 7",
            f"{warm};{solve};kernel_dgemm_nt_4x4_lib4 (libblasfeo.so) 3",
            f"{warm};CfcScaPlanner.plan (companion/planning/planners.py:2);_check (planners.py:3) 5",  # a cold plan
            f"{start};prepare (companion/flight/plancache.py:1);casadi::FatropInterface::init (x.so) 4",
            f"{start};CfcScaPlanner.plan (companion/planning/planners.py:2);rollout (kinematics.py:1) 2",
            f"{top};p_first_start (benchmarks/native_profile.py:4);prepare (companion/flight/plancache.py:1) 9",
            f"{top};p_evaluator (benchmarks/native_profile.py:8);fly (sim/evaluation/evaluate.py:1);"
            "step (sim/px4/vehicle.py:3) 6",
            "not a sample line",
        ]
    )
    profile = script.parse(raw)
    cats = script.CATEGORIES
    assert dict(profile["warm replans"]["category"]) == {cats[0]: 7, cats[1]: 3}
    assert dict(profile["build (second start)"]["category"]) == {cats[4]: 4}
    assert dict(profile["cold plan (second start)"]["category"]) == {cats[7]: 2}
    assert dict(profile["evaluator flight"]["part"]) == {"simulated vehicle and autopilot": 6}
    assert set(profile) == {"warm replans", "build (second start)", "cold plan (second start)", "evaluator flight"}
    text = script.report(profile, "python benchmarks/native_profile.py", 100)
    row = next(line for line in text.splitlines() if line.startswith(f"| {cats[0]} |"))
    assert row.split(" | ")[3] == "70 %"  # warm replans: 7 of 10 samples
    assert "function evaluations in the SX virtual machine are 70 % of that" in text
