"""The flight loop (paper Algorithm 4): fly the mission while replanning.

The main thread polls MAVLink and the Zenoh inbox, streams setpoints sampled
from the current plan at ``setpoint_hz`` and runs the flight phases; a worker
thread plans, so a solve never blocks the stream. Every ``replan_period_s`` (and
at once when a report leaves its predicted uncertainty) the loop asks for a
plan that starts ``handover_s`` ahead from the current plan's state there — so
the setpoints have no jump — warm-started from the current plan. A late,
failed or unsafe plan is dropped and the current one kept.
"""

from __future__ import annotations

import enum
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from companion.flight.ingest import Ingest
from companion.flight.link import VehicleLink
from companion.model.kinematics import KinematicState
from companion.model.mission import Mission
from companion.model.motion import TimeShifted, truth_models
from companion.planning.plan import Plan
from companion.planning.planners import Planner
from companion.planning.safety import violations
from companion.planning.scene import PlanRequest

log = logging.getLogger(__name__)

TAKEOFF_CMD, LAND_CMD, ACCEPTED = 22, 21, 0  # MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_LAND, MAV_RESULT_ACCEPTED


class ExitReason(enum.Enum):
    COMPLETED = "completed"
    TIMEOUT = "timeout"
    LINK_LOST = "link lost"
    ABORTED = "aborted by operator"
    PLANNING_FAILED = "planning failed"


class Phase(enum.Enum):
    WAIT_LINK = "wait link"
    ARM = "arm"
    TAKEOFF = "takeoff"
    PRESTREAM = "prestream"
    OFFBOARD = "offboard"
    FLY = "fly"
    HOLD = "hold"
    LAND = "land"
    DONE = "done"


@dataclass(frozen=True)
class LoopConfig:
    setpoint_hz: float = 30.0
    handover_s: float = 0.3
    prestream_s: float = 1.5
    first_plan_lead_s: float = 2.5
    link_wait_s: float = 30.0
    link_timeout_s: float = 3.0
    time_limit_s: float = 600.0
    command_retry_s: float = 1.0
    status_hz: float = 2.0


class Sink(Protocol):
    """Where the loop reports: the Rerun recorder and the Zenoh status publisher."""

    def __call__(self, what: str, **values: Any) -> None: ...


class PlannerWorker:
    """Runs a planner in a thread: the latest request wins, results come back queued."""

    def __init__(self, planner: Planner) -> None:
        self.planner = planner
        self._requests: queue.Queue = queue.Queue(maxsize=1)
        self.results: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="planner", daemon=True)
        self.busy = False

    def start(self, prepare: PlanRequest | None = None) -> None:
        self._prepare = prepare
        self._thread.start()

    def submit(self, tag: str, req: PlanRequest, previous: Plan | None) -> None:
        try:
            self._requests.get_nowait()
        except queue.Empty:
            pass
        self.busy = True
        self._requests.put((tag, req, previous))

    def stop(self) -> None:
        self._requests.put(None)

    def _run(self) -> None:
        if self._prepare is not None and hasattr(self.planner, "prepare"):
            self.planner.prepare(self._prepare)
        while True:
            job = self._requests.get()
            if job is None:
                return
            tag, req, previous = job
            t0 = time.perf_counter()
            try:
                plan = self.planner.plan(req) if previous is None else self.planner.replan(req, previous)
                if previous is None and plan.usable and hasattr(self.planner, "prepare_replans"):
                    self.planner.prepare_replans(plan)
            except (ValueError, RuntimeError, ArithmeticError) as exc:  # a solver error must not kill the loop
                log.error("planner raised %s: %s", type(exc).__name__, exc)
                plan = None
            self.results.put((tag, req, plan, time.perf_counter() - t0))
            self.busy = not self._requests.empty()


@dataclass
class Stats:
    replans: int = 0
    replans_adopted: int = 0
    replans_late: int = 0
    replans_rejected: int = 0
    replan_s: list[float] = field(default_factory=list)
    setpoint_times: list[float] = field(default_factory=list)
    report_to_plan_s: list[float] = field(default_factory=list)
    first_plan_s: float | None = None
    mission_start_s: float | None = None
    completed_s: float | None = None


class FlightLoop:
    def __init__(
        self,
        mission: Mission,
        planner: Planner,
        link: VehicleLink,
        ingest: Ingest,
        drain: Any,
        sink: Sink,
        config: LoopConfig = LoopConfig(),
        clock: Any = time.time,
        truth_epoch_s: float | None = None,
    ) -> None:
        self.mission, self.link, self.ingest, self.drain, self.sink = mission, link, ingest, drain, sink
        self.cfg = config
        self.clock = clock
        self.worker = PlannerWorker(planner)
        self.truth = None
        if getattr(planner, "wants_truth", False):
            nodes, jammers = truth_models(mission)
            epoch = truth_epoch_s if truth_epoch_s is not None else clock()
            self.truth = (tuple(TimeShifted(m, epoch) for m in nodes), tuple(TimeShifted(m, epoch) for m in jammers))
        self.phase = Phase.WAIT_LINK
        self.exit: ExitReason | None = None
        self.plan: Plan | None = None
        self.next_plan: Plan | None = None
        self.stats = Stats()
        self._phase_since = clock()
        self._last_cmd = -math.inf
        self._next_setpoint = 0.0
        self._next_heartbeat = 0.0
        self._next_status = 0.0
        self._next_replan = math.inf
        self._pending_first = False
        self._hold_m: np.ndarray | None = None
        self._end_reason: ExitReason | None = None
        self._last_report_s = -math.inf
        self._request_report_s = -math.inf

    # -------------------------------------------------------------- helpers
    def _set_phase(self, phase: Phase) -> None:
        if phase is not self.phase:
            log.info("phase %s → %s", self.phase.value, phase.value)
            self.sink("event", text=f"phase {phase.value}")
            self.phase = phase
            self._phase_since = self.clock()
            self._last_cmd = -math.inf

    def _retry(self, now: float) -> bool:
        if now - self._last_cmd >= self.cfg.command_retry_s:
            self._last_cmd = now
            return True
        return False

    def mission_time(self, now: float) -> float:
        return now - self.stats.mission_start_s if self.stats.mission_start_s is not None else 0.0

    def _request(self, start: KinematicState, t0: float) -> PlanRequest:
        if self.truth is not None:  # the oracle planner: the mission's true motion, on this clock
            nodes, jammers = self.truth
        else:
            nodes, jammers = self.ingest.models()
        return PlanRequest(self.mission, start, t0, nodes, jammers, self.ingest.remaining_bits())

    def _safe(self, plan: Plan) -> list[str]:
        return violations(self.mission, plan.trajectory)

    # --------------------------------------------------------------- stream
    def _stream(self, now: float) -> None:
        if now < self._next_setpoint:
            return
        self._next_setpoint = max(self._next_setpoint + 1.0 / self.cfg.setpoint_hz, now)
        if self.next_plan is not None and now >= self.next_plan.t0_s:
            self.plan, self.next_plan = self.next_plan, None
        plan = self.plan
        if plan is not None and now >= plan.t0_s:
            s = plan.trajectory.sample(now - plan.t0_s)
            p, v, a = s.position_m, s.velocity_m_s, s.acceleration_m_s2
        else:
            p = self._hold_m if self._hold_m is not None else np.asarray(self.mission.uav.start_m)
            v = a = np.zeros(3)
        self.link.setpoint(p, v, a, int((now % 4e6) * 1000))
        self.stats.setpoint_times.append(now)

    # ---------------------------------------------------------------- plans
    def _collect(self, now: float) -> None:
        while True:
            try:
                tag, req, plan, elapsed = self.worker.results.get_nowait()
            except queue.Empty:
                return
            if tag == "first":
                self.stats.first_plan_s = elapsed
            else:
                self.stats.replan_s.append(elapsed)
            self.sink("series", name="replan_ms", value=elapsed * 1e3)
            if plan is None or not plan.usable:
                self.stats.replans_rejected += 1
                why = "planner error" if plan is None else f"{plan.status.value}: {plan.detail}"
                self.sink("event", text=f"{tag} plan dropped ({why})", level="WARN")
                if tag == "first":
                    self._pending_first = False
                continue
            bad = self._safe(plan)
            if bad:
                self.stats.replans_rejected += 1
                self.sink("event", text=f"{tag} plan unsafe, not sent: {bad[0]}", level="WARN")
                if tag == "first":
                    self._pending_first = False
                continue
            if tag == "first" and now > req.t0_s + 0.05:
                # the vehicle hovers at rest at start_m until the first plan: a late one is re-timed
                self.sink("event", text=f"first plan late by {now - req.t0_s:.2f} s, re-timed", level="WARN")
                plan = replace(plan, t0_s=now + 0.1)
                req = replace(req, t0_s=plan.t0_s)
            elif now > req.t0_s + 0.05:
                self.stats.replans_late += 1
                self.sink("event", text=f"{tag} plan late by {now - req.t0_s:.2f} s, dropped", level="WARN")
                continue
            if self.plan is None:
                self.plan = plan
            else:
                self.next_plan = plan  # the stream switches at its t0, where it joins the current plan
            self.stats.replans_adopted += 1
            if tag == "replan" and self._request_report_s > -math.inf:
                self.stats.report_to_plan_s.append(plan.t0_s - self._request_report_s)
            if tag == "first":
                self._pending_first = False
                self.stats.mission_start_s = plan.t0_s
                self._next_replan = plan.t0_s + self.mission.planner.replan_period_s
            self.sink("plan", plan=plan, request=req)
            left = plan.trajectory.duration_s
            self.sink("event", text=f"{tag} plan adopted: {left:.1f} s to go, {plan.status.value}")

    def _maybe_replan(self, now: float) -> None:
        if self.plan is None or self.worker.busy:
            return
        surprise = self.ingest.take_surprises()
        if now < self._next_replan and not surprise:
            return
        if surprise:
            self.sink("event", text=f"replan: {', '.join(surprise)} left its predicted uncertainty")
        self._next_replan = now + self.mission.planner.replan_period_s
        t0 = now + self.cfg.handover_s
        base = self.next_plan if self.next_plan is not None and self.next_plan.t0_s <= t0 else self.plan
        state = base.trajectory.sample(t0 - base.t0_s)
        self.stats.replans += 1
        self._request_report_s = self._last_report_s
        self.worker.submit("replan", self._request(state, t0), base)

    # ---------------------------------------------------------------- phases
    def _done(self, now: float) -> bool:
        t = self.link.telemetry
        if t.position_m is None or self.ingest.remaining_bits().max() > 0.0:
            return False
        end = np.asarray(self.mission.uav.end_m)
        return bool(np.linalg.norm(t.position_m - end) <= 2.0 and np.linalg.norm(t.velocity_m_s) < 0.5)

    def _step_phase(self, now: float) -> None:
        t = self.link.telemetry
        u = self.mission.uav
        if self.phase is Phase.WAIT_LINK:
            if self.link.connected(now, self.cfg.link_timeout_s) and t.home_received and t.position_m is not None:
                self._set_phase(Phase.ARM)
            elif now - self._phase_since > self.cfg.link_wait_s:
                log.error("no autopilot on %s after %.0f s", self.link.url, self.cfg.link_wait_s)
                self._finish(ExitReason.LINK_LOST)
            elif self._retry(now):
                self._last_cmd = now + 4.0  # say it every 5 s
                what = "heartbeat" if not self.link.connected(now) else "home position and local position"
                self.sink(
                    "event",
                    text=f"waiting for the autopilot's {what} on {self.link.url} ({now - self._phase_since:.0f} s)",
                    level="WARN",
                )
            return
        if not self.link.connected(now, self.cfg.link_timeout_s) and self.phase is not Phase.DONE:
            log.error("no heartbeat from the autopilot for %.1f s", self.cfg.link_timeout_s)
            self._finish(ExitReason.LINK_LOST)
            return
        if self.phase is Phase.ARM:
            if t.armed:
                self._set_phase(Phase.TAKEOFF)
            elif self._retry(now):
                self.link.arm()
        elif self.phase is Phase.TAKEOFF:
            if t.position_m is not None and t.position_m[2] >= u.start_m[2] - 1.0:
                self._hold_m = np.array([t.position_m[0], t.position_m[1], u.start_m[2]])
                self._set_phase(Phase.PRESTREAM)
            elif self.link.acks.get(TAKEOFF_CMD) != ACCEPTED and self._retry(now):
                self.link.takeoff(u.start_m[2])
        elif self.phase is Phase.PRESTREAM:
            self._stream(now)
            if now - self._phase_since >= self.cfg.prestream_s:
                self._set_phase(Phase.OFFBOARD)
        elif self.phase is Phase.OFFBOARD:
            self._stream(now)
            if t.in_offboard:
                self._set_phase(Phase.FLY)
            elif self._retry(now):
                self.link.offboard()
        elif self.phase is Phase.FLY:
            if self.plan is None and not self._pending_first:
                start = KinematicState.at_rest(u.start_m)
                self._pending_first = True
                self.worker.submit("first", self._request(start, now + self.cfg.first_plan_lead_s), None)
            self._stream(now)
            self._maybe_replan(now)
            if not t.in_offboard and now - self._phase_since > 1.0:
                self.sink("event", text="autopilot left offboard", level="WARN")
                self._finish(ExitReason.ABORTED)
            elif self._done(now):
                self.stats.completed_s = now
                self.sink("event", text=f"mission complete in {self.mission_time(now):.1f} s")
                self._end_reason = ExitReason.COMPLETED
                self._set_phase(Phase.HOLD)
            elif now - self._phase_since > self.cfg.time_limit_s:
                self._end_reason = ExitReason.TIMEOUT
                self._set_phase(Phase.HOLD)
        elif self.phase is Phase.HOLD:
            if t.in_hold:
                self._set_phase(Phase.LAND)
            elif self._retry(now):
                self.link.hold()
        elif self.phase is Phase.LAND:
            if not t.armed and t.on_ground:
                self._finish(self._end_reason or ExitReason.COMPLETED)
            elif self.link.acks.get(LAND_CMD) != ACCEPTED and self._retry(now):
                self.link.land()

    def _finish(self, reason: ExitReason) -> None:
        self.exit = reason
        self.sink("event", text=f"exit: {reason.value}", level="INFO" if reason is ExitReason.COMPLETED else "WARN")
        self._set_phase(Phase.DONE)

    # ------------------------------------------------------------------- run
    def run(self, stop: threading.Event) -> ExitReason:
        """Fly until done, the time limit, link loss, or ``stop`` (then Hold and exit)."""
        self.worker.start(prepare=self._request(KinematicState.at_rest(self.mission.uav.start_m), self.clock()))
        try:
            while self.exit is None:
                now = self.clock()
                if stop.is_set():
                    if self.link.telemetry.armed and self.link.connected(now):
                        self.link.hold()
                    self._finish(ExitReason.ABORTED)
                    break
                self.link.poll(now)
                n = self.drain(self.ingest, now)
                if n:
                    self._last_report_s = now
                if now >= self._next_heartbeat:
                    self._next_heartbeat = now + 1.0
                    self.link.heartbeat()
                self._collect(now)
                self._step_phase(now)
                if now >= self._next_status:
                    self._next_status = now + 1.0 / self.cfg.status_hz
                    self.sink("status", loop=self, now=now)
                self.sink("tick", loop=self, now=now)
                time.sleep(0.004)
        finally:
            self.worker.stop()
        assert self.exit is not None
        return self.exit

    def summary(self) -> dict[str, Any]:
        times = np.asarray(self.stats.setpoint_times)
        gaps = np.diff(times) if times.size > 1 else np.zeros(0)
        in_flight = times[times >= (self.stats.mission_start_s or math.inf)]
        rate = (len(in_flight) - 1) / (in_flight[-1] - in_flight[0]) if len(in_flight) > 1 else 0.0
        ms = np.asarray(self.stats.replan_s) * 1e3
        pct = (lambda q: float(np.percentile(ms, q))) if ms.size else (lambda q: None)
        return {
            "exit": self.exit.value if self.exit else None,
            "completed": self.exit is ExitReason.COMPLETED,
            "mission_start_wall_s": self.stats.mission_start_s,
            "completed_wall_s": self.stats.completed_s,
            "mission_time_s": (self.stats.completed_s - self.stats.mission_start_s)
            if self.stats.completed_s and self.stats.mission_start_s
            else None,
            "replans": self.stats.replans,
            "replans_adopted": self.stats.replans_adopted,
            "replans_late": self.stats.replans_late,
            "replans_rejected": self.stats.replans_rejected,
            "replan_ms": {"p50": pct(50), "p95": pct(95), "max": float(ms.max()) if ms.size else None},
            "first_plan_s": self.stats.first_plan_s,
            "setpoint_rate_hz": rate,
            "setpoint_max_gap_ms": float(gaps.max() * 1e3) if gaps.size else None,
            "setpoint_jitter_p99_ms": float(np.percentile(np.abs(gaps - 1.0 / self.cfg.setpoint_hz), 99) * 1e3)
            if gaps.size
            else None,
            "report_to_plan_ms_p95": float(np.percentile(np.asarray(self.stats.report_to_plan_s) * 1e3, 95))
            if self.stats.report_to_plan_s
            else None,
            "rejected_reports": self.ingest.counters.rejected_total,
            "rejected_by_kind": dict(self.ingest.counters.rejected),
            "accepted_reports": self.ingest.counters.accepted,
            "telemetry_samples": self.link.telemetry.position_samples,
            "bits_received": dict(self.ingest.bits_received),
        }
