"""The in-process evaluator: the companion's flight loop on a virtual clock.

No second flight loop: :func:`fly` builds the companion's
:class:`~companion.flight.loop.FlightLoop` — the same phases, cadence, lead
times, hand-over, adoption of late plans, safety gate and completion test —
and drives it with :meth:`FlightLoop.tick` on a virtual clock between steps of
the simulator's own autopilot and physics (:class:`sim.px4.autopilot.Autopilot`,
the one ``corridor sim`` serves over MAVLink). What SITL carries over
transports arrives here in-process: the vehicle through :class:`InProcessVehicle`
(the loop's :class:`~companion.flight.vehicle.Vehicle`), the world's reports and
radio counts as the same JSON payloads through the companion's
:class:`~companion.flight.ingest.Inbox`, and plans through a
:class:`~companion.flight.executor.VirtualExecutor`, which hands a plan back at
its submit time plus its solve time (``measured``, the default) or a fixed rule
of its work (``deterministic``: the same seed gives identical results).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from companion.flight.autopilots import PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_LOITER, Px4Profile
from companion.flight.executor import DeterministicLatency, Latency, VirtualExecutor
from companion.flight.ingest import Inbox, Ingest
from companion.flight.link import Telemetry
from companion.flight.loop import FlightLoop
from companion.flight.loopconfig import LoopConfig
from companion.flight.metrics import summarize
from companion.model import bus
from companion.model.mission import Mission
from companion.planning.planners import Planner, make_planner
from sim.px4.autopilot import Autopilot
from sim.px4.vehicle import Setpoint, VehicleParams
from sim.world.feed import VehicleSample, WorldFeed

log = logging.getLogger(__name__)

PHYSICS_HZ = 250.0
LOOP_EVERY = 2  # physics steps per loop tick (the companion's loop ticks every few ms)
TELEMETRY_HZ = 30.0  # LOCAL_POSITION_NED, as the simulator streams it
SERIES_HZ = 10.0  # rows for the figures

ARM, TAKEOFF, LAND = 400, 22, 21  # MAV_CMD ids the loop reads acks of
PX4 = Px4Profile()  # the simulator's autopilot is a PX4


class InProcessVehicle:
    """The simulator's autopilot as the loop's vehicle, without MAVLink.

    Commands act at once and are acked like the MAVLink server acks them;
    telemetry is the autopilot's true state sampled at ``TELEMETRY_HZ`` (the
    mission origin is the autopilot's home, so no frame offset).
    """

    url = "in-process"

    def __init__(self, autopilot: Autopilot) -> None:
        self.ap = autopilot
        self.telemetry = Telemetry(home_received=True)
        self.acks: dict[int, int] = {}
        self._next_position = 0.0
        self._now = 0.0

    def poll(self, now_s: float) -> None:
        self._now = now_s
        t, ap = self.telemetry, self.ap
        t.heartbeat_s = now_s
        t.armed = ap.armed
        t.custom_mode = ap.mode.custom_mode
        t.mode = PX4.mode(t.custom_mode)
        t.mode_name = PX4.mode_name(t.custom_mode)
        t.landed = int(ap.landed_state)
        if now_s >= self._next_position:
            self._next_position = now_s + 1.0 / TELEMETRY_HZ
            t.position_m = ap.state.position_m.copy()
            t.velocity_m_s = ap.state.velocity_m_s.copy()
            t.position_stamp_s = now_s
            t.position_samples += 1
        t.statustexts.extend(text for _, text in ap.statustexts)
        ap.statustexts.clear()

    def connected(self, now_s: float, timeout_s: float = 3.0) -> bool:
        return now_s - self.telemetry.heartbeat_s <= timeout_s

    def heartbeat(self) -> None:
        pass

    def arm(self) -> None:
        self.acks[ARM] = int(self.ap.arm())

    def takeoff(self, altitude_m: float) -> None:
        self.acks[TAKEOFF] = int(self.ap.takeoff(altitude_m - self.ap.home_m[2]))

    def offboard(self) -> None:
        self.ap.set_px4_mode(PX4_MAIN_OFFBOARD, 0)

    def hold(self) -> None:
        self.ap.set_px4_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER)

    def land(self) -> None:
        self.acks[LAND] = int(self.ap.land())

    def setpoint(
        self, position_m: np.ndarray, velocity_m_s: np.ndarray, acceleration_m_s2: np.ndarray, time_boot_ms: int = 0
    ) -> None:
        sp = Setpoint(np.asarray(position_m, float), np.asarray(velocity_m_s, float), np.asarray(acceleration_m_s2))
        self.ap.offboard_setpoint(sp, self._now)


@dataclass
class Run:
    """One flight: its summary (summary.json fields) and mission-time series for the figures."""

    planner: str
    node_power_mw: float
    seed: int
    summary: dict[str, Any]
    series: dict[str, np.ndarray] = field(default_factory=dict)
    wall_s: float = 0.0
    #: the flight loop's warnings, in order: (virtual time s since the flight began, level, text); logged at INFO
    #: only, so that a campaign's console is its progress bar and each flight's story stays with its flight
    events: list[tuple[float, str, str]] = field(default_factory=list)

    def events_text(self) -> str:
        """:attr:`events` as a log file's text: one line each, its time in the flight (s), level and text."""
        return "".join(f"{t:8.1f} s {level:<5} {text}\n" for t, level, text in self.events)


def fly(
    mission: Mission,
    planner_name: str,
    seed: int,
    time_limit_s: float = 300.0,
    latency: Latency = Latency.MEASURED,
    rule: DeterministicLatency | None = None,
    vehicle: VehicleParams | None = None,
    wrap_planner: Callable[[Planner], Planner] | None = None,
    wrap_link: Callable[[InProcessVehicle], Any] | None = None,
    config: LoopConfig | None = None,
    through_landing: bool = False,
) -> Run:
    """Fly one mission with one planner and one seed on the virtual clock.

    ``latency`` and ``rule``: when plans reach the loop (see
    :class:`~companion.flight.executor.VirtualExecutor`). ``vehicle`` changes the
    simulated airframe (e.g. a wind); ``wrap_planner`` wraps the planner and
    ``wrap_link`` the vehicle link (fault injection in tests). ``config``: the
    loop's (its ``time_limit_s`` is replaced by ``time_limit_s``). The flight
    stops when the mission ends; with ``through_landing`` it goes on through the
    loop's hold and landing until the loop exits, as the companion's does.
    """
    wall0 = time.perf_counter()
    mission = replace(mission, seed=int(seed))
    ap = Autopilot(mission, vehicle or VehicleParams())
    link: Any = InProcessVehicle(ap)
    if wrap_link is not None:
        link = wrap_link(link)
    planner = make_planner(planner_name, mission)
    if wrap_planner is not None:
        planner = wrap_planner(planner)
    inbox, ingest = Inbox(mission.name), Ingest(mission)
    cfg = replace(config or LoopConfig(), time_limit_s=time_limit_s)
    events: list[tuple[float, str, str]] = []

    def sink(what: str, **values: Any) -> None:
        if what == "event" and values.get("level") in ("WARN", "ERROR"):
            events.append((t, values["level"], values["text"]))
            log.info("%s %s t=%.1f s: %s", mission.name, planner_name, t, values["text"])

    loop = FlightLoop(
        mission,
        planner,
        link,
        ingest,
        inbox.drain,
        sink=sink,
        config=cfg,
        clock=lambda: t,
        truth_epoch_s=0.0,
        executor=VirtualExecutor(planner, latency, rule or DeterministicLatency()),
    )
    dt = 1.0 / PHYSICS_HZ
    t, step = 0.0, 0
    next_series = 0.0
    node_index = {n.id: i for i, n in enumerate(mission.nodes)}
    last_rates = np.zeros(len(mission.nodes))

    def publish(key: str, payload: dict) -> None:
        if "node_id" in payload:
            last_rates[node_index[payload["node_id"]]] = payload["rate_bps"]
        inbox.put(key, bus.encode(payload))

    feed = WorldFeed(mission, publish, wall=lambda: t)
    radio = feed.radio
    rows: dict[str, list] = {k: [] for k in ("t", "p", "v", "bits", "rate")}
    deadline = time_limit_s + 120.0  # take-off and landing on top of the loop's own limit
    if through_landing:
        deadline += cfg.arm_timeout_s + cfg.takeoff_timeout_s + cfg.hold_timeout_s + cfg.land_timeout_s
    while loop.exit is None and (through_landing or not loop.mission_over) and t < deadline:
        if step % LOOP_EVERY == 0:
            loop.tick(t)
        step += 1
        t = step * dt
        ap.tick(t, dt)
        st = ap.state
        feed.advance(t, VehicleSample(st.position_m, st.velocity_m_s, ap.armed, ap.mode.name, st.energy_used_j))
        start = loop.stats.mission_start_s
        if start is not None and t >= start and t + 1e-9 >= next_series:
            next_series = t + 1.0 / SERIES_HZ
            rows["t"].append(t - start)
            rows["p"].append(ap.state.position_m.copy())
            rows["v"].append(ap.state.velocity_m_s.copy())
            rows["bits"].append(radio.received_bits.copy())
            rows["rate"].append(last_rates.copy())
    loop.executor.stop()
    record = {"planner": planner_name, **loop.summary()}
    if record["exit"] is None:
        record["exit"] = "no first plan" if loop.stats.mission_start_s is None else "timeout"
    summary = summarize(mission, feed.truth, record)
    summary["latency"] = latency.value
    summary["virtual_time_s"] = t
    series = {k: np.array(v) for k, v in rows.items()}
    node_power = mission.nodes[0].power_mw if mission.nodes else math.nan
    return Run(planner_name, node_power, int(seed), summary, series, time.perf_counter() - wall0, events)


#: Fields that are wall-clock measurements, not part of the flight (excluded from determinism).
TIMING_FIELDS = ("replan_ms", "first_plan_s", "setpoint_jitter_p99_ms", "report_to_plan_ms_p95")
