"""The world around the UAV: moving nodes and jammers, their reports, the radio.

Pure given the generator passed in: the truth comes from the mission's motion
models, reports carry Gaussian noise and drop out with the mission's
probability, and the radio draws Rician fading per slot for the signal and each
jammer independently (DESIGN.md). Transport (Zenoh) lives in ``sim.app``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.model import radio
from companion.model.mission import Mission
from companion.model.motion import truth_models


@dataclass(frozen=True)
class Report:
    """A position report of a node or jammer (``kind`` is "node" or "jammer")."""

    kind: str
    id: str
    stamp_s: float
    position_m: np.ndarray
    position_sigma_m: float

    def to_json(self) -> dict:
        return {
            "id": self.id,
            "stamp_s": self.stamp_s,
            "position_m": [float(x) for x in self.position_m],
            "position_sigma_m": self.position_sigma_m,
        }


@dataclass(frozen=True)
class RadioSample:
    """One slot of a node's link: what the UAV's radio received."""

    node_id: str
    stamp_s: float
    bits_received_total: float
    rate_bps: float
    sinr_db: float
    bits_this_slot: float

    def to_json(self) -> dict:
        return {
            "node_id": self.node_id,
            "stamp_s": self.stamp_s,
            "bits_received_total": self.bits_received_total,
            "rate_bps": self.rate_bps,
            "sinr_db": self.sinr_db,
        }


class World:
    """Ground truth of every node and jammer over mission time."""

    def __init__(self, mission: Mission) -> None:
        self.mission = mission
        self._nodes, self._jammers = truth_models(mission)

    def models(self) -> tuple[list, list]:
        """The truth motion models (what the oracle planner is given)."""
        return self._nodes, self._jammers

    def node_positions_m(self, t_s: float) -> np.ndarray:
        """(N, 3) m ENU at mission time t."""
        return np.array([m.position_m(np.array([t_s]))[0] for m in self._nodes])

    def jammer_positions_m(self, t_s: float) -> np.ndarray:
        """(J, 3) m ENU at mission time t."""
        if not self._jammers:
            return np.zeros((0, 3))
        return np.array([m.position_m(np.array([t_s]))[0] for m in self._jammers])


class Sensing:
    """Noisy, dropping position reports of the truth (``[sensing]``)."""

    def __init__(self, mission: Mission, world: World, rng: np.random.Generator) -> None:
        self.mission, self.world, self.rng = mission, world, rng
        # a sensor fault: until burst_until_s (world time) every report is burst_error_m off, in a random direction
        self.burst_until_s, self.burst_error_m = -np.inf, 0.0
        self._burst_rng = rng.spawn(1)[0]  # its own draws: a burst leaves the usual noise sequence as it was
        self.burst_reports = 0

    def burst(self, from_s: float, duration_s: float, error_m: float) -> None:
        """Every report from world time ``from_s`` for ``duration_s`` is ``error_m`` off horizontally."""
        self.burst_until_s, self.burst_error_m = from_s + duration_s, error_m

    def reports(self, t_s: float, stamp_s: float) -> list[Report]:
        s = self.mission.sensing
        out = []
        entities = [
            ("node", n.id, p) for n, p in zip(self.mission.nodes, self.world.node_positions_m(t_s), strict=True)
        ]
        entities += [
            ("jammer", j.id, p) for j, p in zip(self.mission.jammers, self.world.jammer_positions_m(t_s), strict=True)
        ]
        for kind, ident, truth in entities:
            if self.rng.random() < s.dropout:
                continue
            noisy = truth.copy()
            noisy[:2] += self.rng.normal(0.0, s.position_noise_m, 2) if s.position_noise_m > 0 else 0.0
            if t_s < self.burst_until_s:
                heading = self._burst_rng.uniform(0.0, 2.0 * np.pi)
                noisy[:2] += self.burst_error_m * np.array([np.cos(heading), np.sin(heading)])
                self.burst_reports += 1
            out.append(Report(kind, ident, stamp_s, noisy, s.position_noise_m))
        return out


class RadioEmulator:
    """The UAV's radio, slot by slot, from the vehicle's true position."""

    def __init__(self, mission: Mission, world: World, rng: np.random.Generator) -> None:
        self.mission, self.world, self.rng = mission, world, rng
        self.channel = radio.Channel.from_mission(mission)
        self.received_bits = np.zeros(len(mission.nodes))

    def slot(self, t_s: float, uav_m: np.ndarray, stamp_s: float) -> list[RadioSample]:
        """One slot at mission time t with the UAV at (3,) m ENU."""
        ch, m = self.channel, self.mission
        alpha = ch.path_loss_exponent
        nodes = self.world.node_positions_m(t_s)
        jams = self.world.jammer_positions_m(t_s)
        jam_gain = radio.rician_power_gain(ch.rician_factor, self.rng, len(jams))
        d_j = np.linalg.norm(jams - uav_m, axis=1) if len(jams) else np.zeros(0)
        p_j = np.array([j.power_w for j in m.jammers])
        interference = float(np.sum(p_j * ch.beta * jam_gain * d_j ** (-alpha))) + ch.noise_w
        gains = radio.rician_power_gain(ch.rician_factor, self.rng, len(nodes))
        out = []
        for i, node in enumerate(m.nodes):
            d_n = float(np.linalg.norm(nodes[i] - uav_m))
            sinr = node.power_w * ch.beta * gains[i] * d_n ** (-alpha) / interference
            rate = ch.node_bandwidth_hz * math.log2(1.0 + sinr)
            bits = 0.0
            if rate >= ch.min_rate_bps and self.received_bits[i] < node.data_bits:
                bits = min(rate * ch.slot_s, node.data_bits - self.received_bits[i])
                self.received_bits[i] += bits
            out.append(
                RadioSample(
                    node.id, stamp_s, float(self.received_bits[i]), rate, 10.0 * math.log10(max(sinr, 1e-30)), bits
                )
            )
        return out


def build(mission: Mission) -> tuple[World, Sensing, RadioEmulator]:
    """The world, its sensing and the radio, seeded from the mission.

    The simulator process and the evaluator both build them here, so a seed means
    the same noise and fading draws in SITL and in evaluation.
    """
    world = World(mission)
    sensing_rng, radio_rng = mission.rng().spawn(2)
    return world, Sensing(mission, world, sensing_rng), RadioEmulator(mission, world, radio_rng)
