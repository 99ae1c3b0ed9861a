"""The simulator's world: radio emulation against the expected-rate model, sensing noise."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from checks import expected_rate_bps
from conftest import MISSIONS, mission_dict

from companion.model.mission import Mission, Motion, Sensing
from sim.world.world import RadioEmulator, World
from sim.world.world import Sensing as SensingModel


def static_reference(data_bits: float = 1e12) -> Mission:
    m = Mission.from_file(MISSIONS / "reference.toml")
    return replace(
        m,
        nodes=tuple(replace(n, motion=Motion(), data_bits=data_bits) for n in m.nodes),
        jammers=tuple(replace(j, motion=Motion()) for j in m.jammers),
    )


def static_dict() -> dict:
    d = mission_dict(MISSIONS / "reference.toml")
    for e in d["nodes"] + d["jammers"]:
        e["motion"] = {"kind": "static"}
    return d


@pytest.mark.parametrize("altitude_m", [60.0, 30.0])
def test_delivered_bits_match_the_expected_model_over_60_s(altitude_m: float) -> None:
    mission = static_reference()
    uav = np.array([450.0, 350.0, altitude_m])
    expected_rate = expected_rate_bps(static_dict(), 0, uav[None, :], np.array([0.0]))[0]
    assert expected_rate >= 3 * mission.radio.min_rate_bps
    emulator = RadioEmulator(mission, World(mission), np.random.default_rng(1))
    delivered = sum(emulator.slot(0.1 * k, uav, 0.0)[0].bits_this_slot for k in range(600))
    assert delivered == pytest.approx(expected_rate * 60.0, rel=0.10)


def test_no_bits_far_below_the_threshold() -> None:
    mission = static_reference()
    uav = np.array([1100.0, 850.0, 190.0])
    expected_rate = expected_rate_bps(static_dict(), 0, uav[None, :], np.array([0.0]))[0]
    assert expected_rate < 0.3 * mission.radio.min_rate_bps
    emulator = RadioEmulator(mission, World(mission), np.random.default_rng(2))
    samples = [emulator.slot(0.1 * k, uav, 0.0)[0] for k in range(600)]
    assert sum(s.bits_this_slot for s in samples) == 0.0
    assert all(s.rate_bps < mission.radio.min_rate_bps for s in samples)


def test_delivery_stops_at_the_node_data() -> None:
    mission = static_reference(data_bits=5000.0)
    emulator = RadioEmulator(mission, World(mission), np.random.default_rng(3))
    for k in range(200):
        sample = emulator.slot(0.1 * k, np.array([450.0, 350.0, 20.0]), 0.0)[0]
    assert sample.bits_received_total == 5000.0


def test_reports_noise_and_dropout() -> None:
    mission = replace(static_reference(), sensing=Sensing(report_rate_hz=2.0, position_noise_m=2.0, dropout=0.25))
    world = World(mission)
    sensing = SensingModel(mission, world, np.random.default_rng(4))
    reports = [r for k in range(2000) for r in sensing.reports(0.5 * k, 0.5 * k)]
    assert len(reports) / (2000 * 3) == pytest.approx(0.75, abs=0.03)
    node = np.array([r.position_m for r in reports if r.id == "n1"])
    err = node - np.array([450.0, 350.0, 0.0])
    assert err[:, :2].std() == pytest.approx(2.0, rel=0.05)
    assert np.all(err[:, 2] == 0.0)


def test_world_follows_the_mission_motion() -> None:
    world = World(Mission.from_file(MISSIONS / "reference.toml"))
    np.testing.assert_allclose(world.node_positions_m(10.0)[0], [470.0, 340.0, 0.0])
    np.testing.assert_allclose(world.jammer_positions_m(10.0), [[265.0, 550.0, 0.0], [690.0, 595.0, 0.0]])
