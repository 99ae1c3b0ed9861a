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

from companion.model import bus
from companion.model.mission import Mission
from companion.model.signing import SigningKey
from sim.px4.autopilot import Autopilot
from sim.px4.mavlink_server import Link, MavlinkServer
from sim.world.feed import VehicleSample, WorldFeed, follow_companion, open_recorder, zenoh_publish

log = logging.getLogger(__name__)

DEFAULT_MAVLINK = "udpout:127.0.0.1:14540"
#: How often the truth rows so far are appended to the truth file, simulator s.
TRUTH_FLUSH_S = 0.5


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
        signing_key: SigningKey | None = None,
    ) -> None:
        """``signing_key``: MAVLink 2 signing on every link (unsigned commands and setpoints are dropped)."""
        if rate_hz < 200.0:
            raise ValueError("the physics runs at 200 Hz or more")
        self.mission = mission
        self.urls = list(mavlink_urls or [DEFAULT_MAVLINK])
        self.zenoh_config = zenoh_config
        self.zenoh_endpoint = zenoh_endpoint
        self.dt_s = 1.0 / rate_hz
        self.truth_out = Path(truth_out) if truth_out else None
        self.autopilot = Autopilot(mission)
        self.feed: WorldFeed | None = None
        self.rerun_out = Path(rerun_out) if rerun_out else None
        self.recording_id = recording_id
        self.epoch_s = epoch_s
        self.signing_key = signing_key

    def run(self, stop: threading.Event) -> None:
        """Run until ``stop`` is set; closes every connection on the way out."""
        import zenoh

        links = [Link(url, self.signing_key) for url in self.urls]
        for link in links:
            link.open()
        server = MavlinkServer(self.autopilot, links)
        session = zenoh.open(bus.config(bus.Role.PEER, self.zenoh_config, self.zenoh_endpoint))
        publish = zenoh_publish(session)
        recorder = open_recorder(self.rerun_out, self.recording_id, self.mission)
        feed = WorldFeed(self.mission, publish, recorder, self.epoch_s, keep_truth=self.truth_out is not None)
        self.feed = feed
        follow_companion(session, feed)
        t0 = time.monotonic()
        sim_t = 0.0
        next_truth_flush_s = TRUTH_FLUSH_S
        log.info("simulator up: MAVLink %s, Zenoh %s", ", ".join(self.urls), self.zenoh_config or self.zenoh_endpoint)
        try:
            while not stop.is_set():
                server.poll(sim_t)
                now = time.monotonic() - t0
                while sim_t + self.dt_s <= now:
                    sim_t += self.dt_s
                    self.autopilot.tick(sim_t, self.dt_s)
                    st = self.autopilot.state
                    feed.advance(
                        sim_t,
                        VehicleSample(
                            st.position_m,
                            st.velocity_m_s,
                            self.autopilot.armed,
                            self.autopilot.mode.name,
                            st.energy_used_j,
                        ),
                    )
                server.flush_events(sim_t)
                server.stream(sim_t)
                if self.truth_out is not None and sim_t >= next_truth_flush_s:
                    next_truth_flush_s += TRUTH_FLUSH_S
                    feed.append_truth(self.truth_out)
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
                feed.write_truth(self.truth_out)
                world_json = self.truth_out.with_name("world.json")
                counters = json.loads(world_json.read_text())
                counters["mavlink_received"] = server.counters.received
                counters["mavlink_rejected"] = dict(server.counters.rejected)
                world_json.write_text(json.dumps(counters, indent=1) + "\n")
            log.info(
                "simulator stopped after %.1f s; %d MAVLink messages, rejected %s",
                sim_t,
                server.counters.received,
                server.counters.rejected or "none",
            )
