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
