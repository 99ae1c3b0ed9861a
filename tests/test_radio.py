"""Known answers for the channel model of DESIGN.md."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import MISSIONS

from companion.model import radio
from companion.model.mission import Mission

MU0 = (299_792_458.0 / (4 * math.pi * 2e9)) ** 2  # 1.4228e-4
NOISE_W = 10 ** ((-169 - 30) / 10) * 10e3  # 1.2589e-16 W


@pytest.fixture
def channel() -> radio.Channel:
    return radio.Channel.from_mission(Mission.from_file(MISSIONS / "reference.toml"))


def test_constants(channel: radio.Channel) -> None:
    assert channel.beta == pytest.approx(1.42282e-4, rel=1e-4)
    assert channel.noise_w == pytest.approx(1.2589e-16, rel=1e-4)
    assert channel.node_bandwidth_hz == 10e3  # one node: B/N = B


def test_equal_received_powers_give_unit_sinr(channel: radio.Channel) -> None:
    # node 100 mW at 100 m, jammer 1 W at sqrt(300² + 100²) m: received powers are equal
    uav = np.array([[0.0, 0.0, 100.0]])
    sinr = radio.expected_sinr(channel, uav, np.zeros(3), 0.1, np.array([[300.0, 0.0, 0.0]]), np.array([1.0]))
    signal = 0.1 * MU0 / 100.0**2
    assert sinr[0] == pytest.approx(signal / (signal + NOISE_W), rel=1e-9)
    rate = radio.expected_rate_bps(channel, uav, np.zeros(3), 0.1, np.array([[300.0, 0.0, 0.0]]), np.array([1.0]))
    assert rate[0] == pytest.approx(10e3, rel=1e-6)  # (B/N) log2(1 + 1)


def test_noise_only_rate(channel: radio.Channel) -> None:
    uav = np.array([[1000.0, 0.0, 0.0]])
    rate = radio.expected_rate_bps(channel, uav, np.zeros(3), 0.1, np.zeros((0, 3)), np.zeros(0))
    snr = 0.1 * MU0 / 1000.0**2 / NOISE_W  # ≈ 1.13e5
    assert rate[0] == pytest.approx(10e3 * math.log2(1 + snr), rel=1e-9)
    assert 167_000 < rate[0] < 169_000


def test_bandwidth_is_shared_between_nodes() -> None:
    m = Mission.from_file(MISSIONS / "multi-node.toml")
    ch = radio.Channel.from_mission(m)
    assert ch.node_bandwidth_hz == pytest.approx(10e3 / 3)


def test_threshold_counts_whole_slots_only(channel: radio.Channel) -> None:
    bits = radio.counted_bits(channel, np.array([2399.9, 2400.0, 10_000.0]))
    assert bits.tolist() == [0.0, 240.0, 1000.0]


def test_rician_fading_has_unit_mean_and_rician_variance() -> None:
    a = 10.0  # 10 dB
    draws = radio.rician_power_gain(a, np.random.default_rng(3), 200_000)
    assert draws.mean() == pytest.approx(1.0, abs=0.005)
    assert draws.var() == pytest.approx((1 + 2 * a) / (1 + a) ** 2, rel=0.03)
