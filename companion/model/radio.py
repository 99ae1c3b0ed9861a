"""The channel model of DESIGN.md (paper §2.1), written once.

The expected SINR of node n at UAV position w is

    p_n β d_n^-α / (Σ_j p_j β d_j^-α + σ²)

with β = μ0 = (c / 4π f_c)² (Rician fading normalised to unit mean power) and
σ² = 10^((n0 − 30)/10)·B W. The expected rate is (B/N) log2(1 + SINR).

The rate is written as a function of two *terms*, which is also how the SCA
convexifies it (paper eqs. 48–58):

    S = d_n^α                       (m^α; convex in w)
    I = Σ_j (p_j/p_n) d_j^-α + σ²/(p_n β)
    SINR = 1 / (S·I),   rate = (B/N) log2(1 + 1/(S·I))

:func:`rate_from_terms` is that expression; it accepts numpy arrays and CasADi
symbols alike, so the optimizer and the numeric code evaluate the same formula.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.model.mission import Mission

SPEED_OF_LIGHT_M_S = 299_792_458.0
LN2 = math.log(2.0)


@dataclass(frozen=True)
class Channel:
    """Channel constants derived from a mission's ``[radio]`` table (SI units)."""

    bandwidth_hz: float
    n_nodes: int
    beta: float
    noise_w: float
    path_loss_exponent: float
    min_rate_bps: float
    rician_factor: float
    slot_s: float

    @classmethod
    def from_mission(cls, mission: Mission) -> Channel:
        r = mission.radio
        mu0 = (SPEED_OF_LIGHT_M_S / (4.0 * math.pi * r.carrier_hz)) ** 2
        return cls(
            bandwidth_hz=r.bandwidth_hz,
            n_nodes=len(mission.nodes),
            beta=mu0,
            noise_w=10.0 ** ((r.noise_psd_dbm_hz - 30.0) / 10.0) * r.bandwidth_hz,
            path_loss_exponent=r.path_loss_exponent,
            min_rate_bps=r.min_rate_bps,
            rician_factor=10.0 ** (r.rician_k_db / 10.0),
            slot_s=mission.planner.slot_s,
        )

    @property
    def node_bandwidth_hz(self) -> float:
        """B/N: each node's share of the bandwidth (TDMA/FDMA sharing)."""
        return self.bandwidth_hz / self.n_nodes


def rate_from_terms(channel: Channel, s_term: Any, i_term: Any, log2: Any = np.log2) -> Any:
    """Rate in bit/s from S = d_n^α and I (see module doc). numpy or CasADi."""
    return channel.node_bandwidth_hz * log2(1.0 + 1.0 / (s_term * i_term))


def terms(
    channel: Channel,
    uav_m: np.ndarray,
    node_m: np.ndarray,
    node_power_w: float,
    jammer_m: np.ndarray,
    jammer_power_w: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """S and I at K UAV positions.

    uav_m, node_m: (K, 3) m ENU (node_m may be (3,)). jammer_m: (K, J, 3) or
    (J, 3) m ENU. jammer_power_w: (J,) W. Returns two (K,) arrays. More generally
    uav_m is (..., 3), node_m broadcasts against it and jammer_m (..., J, 3)
    against ``uav_m[..., None, :]``; the terms have the broadcast shape without
    its last axis (dwa scores (C, H) candidate points against (H, 3) node and
    (H, J, 3) jammer positions).
    """
    alpha = channel.path_loss_exponent
    uav_m = np.atleast_2d(np.asarray(uav_m, dtype=float))
    s_term = _squared_distance(uav_m, node_m) ** (alpha / 2.0)
    i_term = np.full(s_term.shape, channel.noise_w / (node_power_w * channel.beta))
    jammer_m = np.asarray(jammer_m, dtype=float)
    if jammer_m.size:
        ratio = np.asarray(jammer_power_w, dtype=float) / node_power_w
        # one jammer at a time (J is a handful): no (..., J, 3) array; summed in the order np.sum takes
        jam = ratio[0] * _squared_distance(uav_m, jammer_m[..., 0, :]) ** (-alpha / 2.0)
        for j in range(1, jammer_m.shape[-2]):
            jam = jam + ratio[j] * _squared_distance(uav_m, jammer_m[..., j, :]) ** (-alpha / 2.0)
        i_term = i_term + jam
    return s_term, i_term


def _squared_distance(a_m: np.ndarray, b_m: np.ndarray) -> np.ndarray:
    """|a − b|² over the last axis (ENU, m²) of broadcasting (..., 3) arrays (einsum: 2.5× np.sum's speed on it)."""
    d = a_m - b_m
    return np.einsum("...k,...k->...", d, d)


def expected_sinr(channel: Channel, *args: Any) -> np.ndarray:
    """Expected SINR (linear) at K positions; arguments as :func:`terms`."""
    s_term, i_term = terms(channel, *args)
    return 1.0 / (s_term * i_term)


def expected_rate_bps(channel: Channel, *args: Any) -> np.ndarray:
    """Expected rate r_n in bit/s at K positions; arguments as :func:`terms`."""
    s_term, i_term = terms(channel, *args)
    return rate_from_terms(channel, s_term, i_term)


def counted_bits(channel: Channel, rate_bps: np.ndarray) -> np.ndarray:
    """Bits a slot carries: r·slot_s where r ≥ min_rate_bps, else 0. (K,) → (K,)."""
    rate_bps = np.asarray(rate_bps, dtype=float)
    return np.where(rate_bps >= channel.min_rate_bps, rate_bps * channel.slot_s, 0.0)


def rician_power_gain(rician_factor: float, rng: np.random.Generator, size: Any) -> np.ndarray:
    """|h|² draws of unit-mean Rician fading with factor A (paper eq. 4)."""
    los = math.sqrt(rician_factor / (rician_factor + 1.0))
    nlos_scale = math.sqrt(1.0 / (rician_factor + 1.0))
    h = los + nlos_scale * (rng.standard_normal(size) + 1j * rng.standard_normal(size)) / math.sqrt(2)
    return np.abs(h) ** 2
