"""The simulator process: vehicle, autopilot and world in real time.

Steps the physics at ``rate_hz`` (≥ 200 Hz) on the monotonic clock, serves
MAVLink on every link, runs the radio slot by slot from the vehicle's true
position and publishes reports and radio counts on Zenoh. Connections are
opened in :meth:`Simulator.run`, never in the constructor.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

from companion.model import bus
from companion.model.mission import Mission
from sim.autopilot import Autopilot
from sim.mavlink_server import Link, MavlinkServer
from sim.world import build

log = logging.getLogger(__name__)

DEFAULT_MAVLINK = "udpout:127.0.0.1:14540"


class Simulator:
    def __init__(
        self,
        mission: Mission,
        mavlink_urls: list[str] | None = None,
        zenoh_config: str | None = None,
        rate_hz: float = 250.0,
        truth_out: str | Path | None = None,
        zenoh_endpoint: str = bus.HUB_ENDPOINT,
        rerun_out: str | Path | None = None,
        recording_id: str | None = None,
        epoch_s: float | None = None,
    ) -> None:
        if rate_hz < 200.0:
            raise ValueError("the physics runs at 200 Hz or more")
        self.mission = mission
        self.urls = list(mavlink_urls or [DEFAULT_MAVLINK])
        self.zenoh_config = zenoh_config
        self.zenoh_endpoint = zenoh_endpoint
        self.dt_s = 1.0 / rate_hz
        self.truth_out = Path(truth_out) if truth_out else None
        self.autopilot = Autopilot(mission)
        self.world, self.sensing, self.radio = build(mission)
        self.truth: list[dict[str, Any]] = []
        self.rerun_out = Path(rerun_out) if rerun_out else None
        self.recording_id = recording_id
        self.epoch_s = epoch_s

    def run(self, stop: threading.Event) -> None:
        """Run until ``stop`` is set; closes every connection on the way out."""
        import zenoh

        links = [Link(url) for url in self.urls]
        for link in links:
            link.open()
        server = MavlinkServer(self.autopilot, links)
        session = zenoh.open(bus.config(bus.Role.PEER, self.zenoh_config, self.zenoh_endpoint))
        publishers: dict[str, Any] = {}

        def publish(key: str, payload: dict) -> None:
            if key not in publishers:
                publishers[key] = session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON)
            publishers[key].put(bus.encode(payload))

        fleet = self.mission.name
        slot_s = self.mission.planner.slot_s
        report_s = 1.0 / self.mission.sensing.report_rate_hz
        recorder = None
        if self.rerun_out is not None:
            from companion.flight.recording import Recorder

            recorder = Recorder(self.rerun_out, self.recording_id or "sim")
            recorder.open()
            recorder.mission(self.mission)
        epoch = self.epoch_s if self.epoch_s is not None else time.time()
        t0 = time.monotonic()
        sim_t, next_slot, next_report, next_truth, next_log = 0.0, slot_s, 0.0, 0.0, 0.0
        log.info("simulator up: MAVLink %s, Zenoh %s", ", ".join(self.urls), self.zenoh_config or self.zenoh_endpoint)
        try:
            while not stop.is_set():
                server.poll(sim_t)
                now = time.monotonic() - t0
                while sim_t + self.dt_s <= now:
                    sim_t += self.dt_s
                    self.autopilot.tick(sim_t, self.dt_s)
                    if sim_t + 1e-9 >= next_slot:
                        next_slot += slot_s
                        for sample in self.radio.slot(sim_t, self.autopilot.state.position_m, time.time()):
                            publish(bus.radio_key(fleet, sample.node_id), sample.to_json())
                    if sim_t + 1e-9 >= next_report:
                        next_report += report_s
                        for rep in self.sensing.reports(sim_t, time.time()):
                            key = bus.node_report_key if rep.kind == "node" else bus.jammer_report_key
                            publish(key(fleet, rep.id), rep.to_json())
                    if self.truth_out is not None and sim_t + 1e-9 >= next_truth:
                        next_truth += 0.02
                        self._record_truth(sim_t)
                    if recorder is not None and sim_t + 1e-9 >= next_log:
                        next_log += 0.1
                        self._log_truth(recorder, sim_t, epoch)
                server.flush_events(sim_t)
                server.stream(sim_t)
                sleep = self.dt_s - (time.monotonic() - t0 - sim_t)
                if sleep > 0:
                    time.sleep(sleep)
        finally:
            for link in links:
                link.close()
            session.close()
            if recorder is not None:
                recorder.close()
            if self.truth_out is not None:
                self._write_truth()
            log.info(
                "simulator stopped after %.1f s; %d MAVLink messages, rejected %s",
                sim_t,
                server.counters.received,
                server.counters.rejected or "none",
            )

    def _record_truth(self, t_s: float) -> None:
        st = self.autopilot.state
        self.truth.append(
            {
                "t_s": t_s,
                "wall_s": time.time(),
                "position_m": st.position_m.tolist(),
                "velocity_m_s": st.velocity_m_s.tolist(),
                "armed": self.autopilot.armed,
                "mode": self.autopilot.mode.name,
                "bits": self.radio.received_bits.tolist(),
                "nodes_m": self.world.node_positions_m(t_s).tolist(),
                "jammers_m": self.world.jammer_positions_m(t_s).tolist(),
                "energy_j": st.energy_used_j,
            }
        )

    def _log_truth(self, recorder: Any, t_s: float, epoch_s: float) -> None:
        wall = time.time()
        recorder.time(wall - epoch_s, wall)
        st = self.autopilot.state
        recorder.points("world/truth/uav", st.position_m, (0, 90, 200), radius=1.5)
        for node, p in zip(self.mission.nodes, self.world.node_positions_m(t_s), strict=True):
            recorder.points(f"world/truth/node/{node.id}", p, (148, 0, 211), radius=5.0, labels=[node.id])
        for jam, p in zip(self.mission.jammers, self.world.jammer_positions_m(t_s), strict=True):
            recorder.points(f"world/truth/jammer/{jam.id}", p, (178, 34, 34), radius=5.0, labels=[jam.id])
        for node, bits in zip(self.mission.nodes, self.radio.received_bits, strict=True):
            recorder.scalar(f"truth_bits_received/{node.id}", float(bits))

    def _write_truth(self) -> None:
        assert self.truth_out is not None
        self.truth_out.parent.mkdir(parents=True, exist_ok=True)
        with self.truth_out.open("w", encoding="utf-8") as fh:
            for row in self.truth:
                fh.write(json.dumps(row) + "\n")
