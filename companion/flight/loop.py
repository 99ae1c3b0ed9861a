"""The flight loop (paper Algorithm 4): fly the mission while replanning.

One clock-agnostic loop serves the companion and the evaluator. :meth:`FlightLoop.tick`
advances it to a time given by its driver: the companion's :meth:`FlightLoop.run`
calls it on the wall clock every few milliseconds; the evaluator (``sim.evaluation.evaluate``)
calls it on a virtual clock between steps of the simulated vehicle. What the loop
talks to is passed in: a :class:`Vehicle` (the MAVLink link, or the evaluator's
in-process autopilot), an ingest with its inbox, and a
:class:`~companion.flight.executor.PlanExecutor` (a worker thread, or a virtual
one that hands a plan back when its solve would have finished).

Each tick polls the vehicle and the inbox, collects finished plans, runs the
flight phases and streams setpoints sampled from the current plan at
``setpoint_hz``. Every ``replan_period_s`` (and at once when a report leaves its
predicted uncertainty) it asks for a plan that starts a lead time ahead — the
lead follows the measured latency of that kind of request (first, warm, cold) —
from the current plan's state there, so the setpoints have no jump; from the
vehicle's measured state instead when the tracking error exceeds
``tracking_error_m`` / ``tracking_error_m_s``. A plan that arrives late is not
lost: the first plan is re-timed (the vehicle hovers at rest at start_m), a
late replan becomes the warm start of an immediate re-anchored request. A
failed warm replan is followed by a cold one; unsafe plans are never sent.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from companion.flight.autopilots import FlightMode
from companion.flight.executor import PlanExecutor, PlanResult, RequestKind, ThreadedExecutor
from companion.flight.ingest import Ingest
from companion.flight.loopconfig import ExitReason, LoopConfig, Phase, Resume, Stats
from companion.flight.stream import StreamThread
from companion.flight.vehicle import Sink, Vehicle
from companion.model.kinematics import KinematicState
from companion.model.mission import Mission
from companion.model.motion import TimeShifted, truth_models
from companion.planning.plan import Plan, SolveStatus
from companion.planning.planners import Planner
from companion.planning.safety import violations
from companion.planning.scene import PlanRequest

log = logging.getLogger(__name__)

TAKEOFF_CMD, ACCEPTED = 22, 0  # MAV_CMD_NAV_TAKEOFF, MAV_RESULT_ACCEPTED
#: The first plan is asked for once the vehicle has climbed faster than MIN_CLIMB_M_S (m/s, upward: ENU) for
#: CLIMB_STEADY_S (s), at a steady rate then (PX4's MPC_TKO_SPEED, ArduCopter's WPNAV_SPEED_UP), and timed by the
#: rest of the climb at that rate. A misjudged time only re-times the plan when it is flown.
MIN_CLIMB_M_S, CLIMB_STEADY_S = 0.5, 2.0


#: The logging level of an event's ``level`` (the loop's events are "INFO", "WARN" or "ERROR").
EVENT_LOG_LEVELS = {"WARN": logging.WARNING, "ERROR": logging.ERROR}


def _no_sink(what: str, **values: Any) -> None:
    if what == "event":
        log.log(EVENT_LOG_LEVELS.get(values.get("level", ""), logging.DEBUG), "%s", values["text"])


def at_end(position_m: np.ndarray, velocity_m_s: np.ndarray, end_m: np.ndarray) -> bool:
    """Whether a vehicle at ``position_m`` (3,) ENU m moving at ``velocity_m_s`` (3,) has arrived at ``end_m``:
    within 2 m of it, slower than 0.5 m/s and not moving away. An autopilot overshooting the end point (PX4 SIH
    crossed the 2 m circle outward at 0.48 m/s, stopped 2.05 m off) is not there yet."""
    off_m = np.asarray(position_m, dtype=float) - np.asarray(end_m, dtype=float)
    velocity = np.asarray(velocity_m_s, dtype=float)
    return bool(np.linalg.norm(off_m) <= 2.0 and np.linalg.norm(velocity) < 0.5 and float(off_m @ velocity) <= 0.0)


def _within(vector: np.ndarray, limit: float) -> np.ndarray:
    """``vector`` scaled down to Euclidean norm ``limit`` if it is longer."""
    norm = float(np.linalg.norm(vector))
    return vector * (limit / norm) if norm > limit else vector


class FlightLoop:
    def __init__(
        self,
        mission: Mission,
        planner: Planner,
        link: Vehicle,
        ingest: Ingest,
        drain: Callable[[Ingest, float], int],
        sink: Sink = _no_sink,
        config: LoopConfig = LoopConfig(),
        clock: Callable[[], float] = time.time,
        truth_epoch_s: float | None = None,
        executor: PlanExecutor | None = None,
        resume: Resume | None = None,
    ) -> None:
        self.mission, self.link, self.ingest, self.drain, self._sink = mission, link, ingest, drain, sink
        self.cfg = config
        self.clock = clock
        self.planner = planner
        self.executor: PlanExecutor = executor if executor is not None else ThreadedExecutor(planner, clock)
        self.truth = None
        if getattr(planner, "wants_truth", False):
            nodes, jammers = truth_models(mission)
            epoch = truth_epoch_s if truth_epoch_s is not None else clock()
            self.truth = (tuple(TimeShifted(m, epoch) for m in nodes), tuple(TimeShifted(m, epoch) for m in jammers))
        self.phase = Phase.WAIT_LINK
        self.exit: ExitReason | None = None
        self.plan: Plan | None = None
        self.next_plans: list[Plan] = []  # adopted, waiting for their t0, in order of t0
        self._measured_request: PlanRequest | None = None  # the request in flight, if it starts from the vehicle
        self._rejoining: list[Plan] = []  # adopted plans from the measured state the stream has not switched to
        self.stats = Stats()
        self._started = False
        self._phase_since: float | None = None
        self._last_cmd = -math.inf
        self._next_setpoint = 0.0
        self._next_heartbeat = 0.0
        self._next_status = 0.0
        self._next_replan = math.inf
        self._pending_first = False
        self._next_first = -math.inf
        self._next_cold = -math.inf  # no cold replan before (after one that failed)
        self._early: tuple[PlanRequest, Plan] | None = None  # a first plan made during the climb, until FLY
        self._climb_request: PlanRequest | None = None  # the first plan's request, when asked for during the climb
        self._first_wait_since: float | None = None  # when the first plan could first have been asked (see
        self._waited_out = False  # _tracks_ready), and whether it was asked before the tracks were ready
        self._climb_since: float | None = None  # since when the vehicle has climbed at MIN_CLIMB_M_S or more
        self.infeasible: str | None = None  # the planner's evidence, when it showed the mission cannot be done
        self._hold_m: np.ndarray | None = None
        self._end_reason: ExitReason | None = None
        # the modes in which the landing phase lets the autopilot fly: its own landing, and its return when it
        # chose that itself during the climb (set where the takeoff phase ends on _takeoff_failed)
        self._autopilot_lands: tuple[FlightMode, ...] = (FlightMode.LAND,)
        self._last_report_s = -math.inf
        self._request_report_s = -math.inf
        self._last_setpoint: tuple[np.ndarray, np.ndarray, float] | None = None
        self._pending_anchor: Plan | None = None  # a late plan to warm-start the next request from
        self._last_tick: float | None = None
        self._resumed_s = -math.inf  # when the loop last came back from a stall
        self._last_gap_s = -math.inf  # when the stream or the link last had a gap
        self._generation = 0  # bumped by each recovery; results of older requests are dropped
        self._request_generation: dict[int, int] = {}
        self._resuming = False  # after a recovery: the next plan starts at rest at the hold point
        self._link_lost_s: float | None = None  # when the link was last heard, while it is lost
        self._blind_s: float | None = None  # when the last position came, while none comes
        self.resume = resume
        # run() streams from its own thread (companion.flight.stream); the phases say whether to stream, under
        # the lock the thread takes to send; tick() alone (the evaluator) streams inline
        self._lock = threading.Lock()
        self._streamer: StreamThread | None = None
        self._want_stream = False
        # while the lock is held, what goes to the sink (recording, Zenoh) waits for its release: a plan's
        # recording took 0.3-0.4 s on a loaded host, and the stream thread waits for the lock
        self._deferred: list[tuple[str, dict[str, Any]]] | None = None

    # -------------------------------------------------------------- helpers
    def sink(self, what: str, **values: Any) -> None:
        """Tell the sink (at once, or once the lock is released: see ``_deferred``)."""
        if self._deferred is not None:
            self._deferred.append((what, values))
        else:
            self._sink(what, **values)

    @property
    def mission_over(self) -> bool:
        """The mission has ended (completed, timed out or aborted); landing may still follow."""
        return self._end_reason is not None or self.exit is not None

    def _set_phase(self, phase: Phase, now: float) -> None:
        if phase is not self.phase:
            log.info("phase %s → %s", self.phase.value, phase.value)
            self.sink("event", text=f"phase {phase.value}")
            self.phase = phase
            self._phase_since = now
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
        # the time left before the limit ends the mission, from this plan's start: no longer plan is worth searching
        elapsed_s = t0 - self.stats.mission_start_s if self.stats.mission_start_s is not None else 0.0
        left_s = max(self.cfg.time_limit_s - elapsed_s, 1.0)
        return PlanRequest(self.mission, start, t0, nodes, jammers, self.ingest.remaining_bits(), left_s)

    def _safe(self, plan: Plan) -> list[str]:
        return violations(self.mission, plan.trajectory)

    def lead_s(self, kind: RequestKind) -> float:
        """How far ahead a request of ``kind`` starts: its recent latency (80th percentile of the last 20) × margin,
        within bounds."""
        floor = {
            RequestKind.FIRST: self.cfg.first_plan_lead_s,
            RequestKind.WARM: self.cfg.handover_s,
            RequestKind.COLD: self.cfg.cold_lead_s,
        }[kind]
        seen = self.stats.latency_s.get(kind.value, [])[-20:]
        if not seen:
            return floor
        # the 80th percentile: a rare slow solve is re-anchored (cheap) rather than delaying every replan
        lead = self.cfg.lead_margin * float(np.percentile(seen, 80)) + 1.0 / self.cfg.setpoint_hz
        return float(min(max(floor, lead), self.cfg.max_lead_s))

    # --------------------------------------------------------------- stream
    def _stream(self, now: float) -> None:
        if now < self._next_setpoint:
            return
        self._next_setpoint = max(self._next_setpoint + 1.0 / self.cfg.setpoint_hz, now)
        rejoin = False
        while self.next_plans and now >= self.next_plans[0].t0_s:
            self.plan = self.next_plans.pop(0)
            rejoin = any(p is self.plan for p in self._rejoining)
            self._rejoining = [p for p in self._rejoining if p is not self.plan]
        plan = self.plan
        if plan is not None and now >= plan.t0_s:
            s = plan.trajectory.sample(now - plan.t0_s)
            p, v, a = s.position_m, s.velocity_m_s, s.acceleration_m_s2
        else:
            p = self._hold_m if self._hold_m is not None else np.asarray(self.mission.uav.start_m)
            v = a = np.zeros(3)
        self.link.setpoint(p, v, a, int((now % 4e6) * 1000))
        if self._last_setpoint is not None:  # how far the setpoint moved beyond what its velocity explains
            p0, v0, t_prev = self._last_setpoint
            dt = now - t_prev
            jump = float(np.linalg.norm(p - (p0 + 0.5 * (v0 + v) * dt)))
            if rejoin:  # meant: the plan starts where the vehicle is, off the stream by the tracking error
                self.stats.setpoint_rejoins += 1
                self.stats.setpoint_max_rejoin_m = max(self.stats.setpoint_max_rejoin_m, jump)
            elif jump > self.stats.setpoint_max_jump_m:
                self.stats.setpoint_max_jump_m, self.stats.setpoint_max_jump_at_s = jump, now
        self._last_setpoint = (np.asarray(p, float), np.asarray(v, float), now)
        self.stats.setpoint_times.append(now)

    def _stream_at(self, now: float) -> None:
        """The phase streams: inline, or (in :meth:`run`) the stream thread's next beat sends."""
        self._want_stream = True
        if self._streamer is None:
            self._stream(now)

    def beat(self, now: float) -> None:
        """The stream thread's call: a setpoint if the current phase streams and one is due."""
        with self._lock:
            if self._want_stream and self.exit is None:
                self._stream(now)

    def _plan_at(self, t: float) -> Plan | None:
        """The plan the stream follows at time t (the pending one once its start has come)."""
        for plan in reversed(self.next_plans):
            if plan.t0_s <= t:
                return plan
        return self.plan

    # ---------------------------------------------------------------- plans
    def _checked(self, now: float) -> list[tuple[PlanResult, list[str]]]:
        """The finished requests and the safety gate's findings on each usable plan (pure: outside the lock)."""
        out = []
        for result in self.executor.collect(now):
            plan = result.plan
            out.append((result, self._safe(plan) if plan is not None and plan.usable else []))
        return out

    def _take(self, result: PlanResult, now: float, bad: list[str]) -> None:
        """Adopt, re-time, re-anchor or drop a finished request; ``bad``: the safety gate's findings."""
        kind, req, plan = result.kind, result.request, result.plan
        if self._request_generation.pop(id(req), self._generation) != self._generation:
            self.stats.stale_plans += 1  # asked for before a recovery: the vehicle is elsewhere now
            if kind is RequestKind.FIRST:
                self._pending_first = False
            return
        self.stats.latency_s.setdefault(kind.value, []).append(result.latency_s)
        if kind is RequestKind.FIRST:
            self.stats.first_plan_s = result.latency_s
        else:
            self.stats.replan_s.append(result.latency_s)
        self.sink("series", name="replan_ms", value=result.latency_s * 1e3)
        if plan is None:
            self.stats.planner_errors += 1
        if plan is None or not plan.usable:
            self.stats.replans_rejected += 1
            why = f"planner error ({result.error})" if plan is None else f"{plan.status.value}: {plan.detail}"
            self.sink("event", text=f"{kind.value} plan dropped ({why})", level="WARN")
            if kind is RequestKind.FIRST:
                self._pending_first = False
                self._next_first = now + self.mission.planner.replan_period_s  # retry, not at every tick
                if plan is not None and plan.detail.startswith("infeasible"):
                    # the planner showed the mission cannot be done: say why, hold and land
                    self.sink("event", text=f"mission infeasible: {plan.detail}", level="WARN")
                    self.infeasible = plan.detail
                    self._end_reason = ExitReason.PLANNING_FAILED
                    self._set_phase(Phase.HOLD, now)
            elif kind is RequestKind.COLD:
                # the current plan flies on; a cold replan that found nothing is not asked for again at once
                # (seconds of solves each, which hold up the warm replans: a five-node flight asked after every one)
                self._next_cold = now + self.cfg.cold_retry_s
            elif kind is RequestKind.WARM and plan is not None and self.plan is not None and now >= self._next_cold:
                self._submit(RequestKind.COLD, now, None)  # the warm start failed: plan from scratch now
            return
        if bad:
            self.stats.replans_rejected += 1
            self.sink("event", text=f"{kind.value} plan unsafe, not sent: {bad[0]}", level="WARN")
            if kind is RequestKind.FIRST:
                self._pending_first = False
            return
        if kind is RequestKind.FIRST and self.phase is not Phase.FLY:
            # made while the vehicle climbs (its solve overlaps the takeoff): flown once it is in the external mode
            self._pending_first = False
            self._early = (req, plan)
            self.sink("event", text=f"first plan ready during {self.phase.value}: {plan.trajectory.duration_s:.1f} s")
            return
        last = self._plan_at(math.inf)  # the last plan adopted (None after a recovery)
        was_short = last is not None and last.status is SolveStatus.IMPROVED
        self._adopt(kind, req, plan, now, early=kind is RequestKind.FIRST and req is self._climb_request)
        adopted = self._plan_at(math.inf) is plan  # a warm plan is adopted as it is, or re-anchored
        short = plan.status is SolveStatus.IMPROVED
        if kind is RequestKind.WARM and adopted and (short or was_short) and now >= self._next_cold:
            # still short of data: a cold plan may reach what the warm one cannot (as after a failure); complete
            # again: the warm replans keep the arrival the short ones stretched, a cold plan searches the soonest
            self._submit(RequestKind.COLD, now, None)

    def _adopt(self, kind: RequestKind, req: PlanRequest, plan: Plan, now: float, early: bool = False) -> None:
        """Switch the stream to a checked plan (re-timed, re-anchored or dropped when it cannot be joined);
        ``early``: a first plan asked for during the climb, whose start is re-timed to now as planned."""
        late_s = now - req.t0_s
        replan_in_s = self.mission.planner.replan_period_s
        if early and abs(late_s) > self.cfg.late_tolerance_s:  # timed for the end of the climb: re-timed to now
            how = f"re-timed by {late_s:.2f} s" if late_s > 0 else f"brought forward by {-late_s:.2f} s"
            self.sink("event", text=f"first plan (made during the climb) {how}")
            plan = replace(plan, t0_s=now + 1.0 / self.cfg.setpoint_hz)
            req = replace(req, t0_s=plan.t0_s)
            replan_in_s = 0.0  # its predictions are for other times: a warm replan from fresh tracks at once
        elif late_s > self.cfg.late_tolerance_s:
            self.stats.replans_late += kind is not RequestKind.FIRST
            if kind is RequestKind.FIRST:
                # the vehicle hovers at rest at its hold point until the first plan: a late one is re-timed
                self.sink("event", text=f"first plan late by {late_s:.2f} s, re-timed", level="WARN")
                plan = replace(plan, t0_s=now + 1.0 / self.cfg.setpoint_hz)
                req = replace(req, t0_s=plan.t0_s)
            else:
                # the vehicle has flown past the plan's start: re-anchor it onto the current plan
                self.stats.replans_reanchored += 1
                self._reanchor(plan, now, f"{kind.value} plan late by {late_s:.2f} s, re-anchored")
                return
        if self.plan is not None and req is not self._measured_request:
            # the stream switches at the plan's t0; it must join what the stream will fly there
            here = self._plan_at(plan.t0_s)
            assert here is not None
            joint = here.trajectory.sample(plan.t0_s - here.t0_s).position_m
            gap_m = float(np.linalg.norm(plan.trajectory.position_m[0] - joint))
            if gap_m > self.cfg.join_tolerance_m:
                self.stats.replans_rejected += 1
                self._reanchor(plan, now, f"{kind.value} plan starts {gap_m:.1f} m off the stream, re-anchored")
                return
        if self.plan is None:
            self.plan = plan
        else:
            self.next_plans = [p for p in self.next_plans if p.t0_s < plan.t0_s] + [plan]
            if req is self._measured_request:
                self._rejoining = [p for p in self._rejoining if any(p is q for q in self.next_plans)] + [plan]
        self._pending_anchor = None
        self.stats.replans_adopted += 1
        self.stats.replans_improved += plan.status is SolveStatus.IMPROVED
        if kind is not RequestKind.FIRST and self._request_report_s > -math.inf:
            self.stats.report_to_plan_s.append(plan.t0_s - self._request_report_s)
        if kind is RequestKind.FIRST:
            self._pending_first = False
            self._resuming = False
            if self.stats.mission_start_s is None:
                self.stats.mission_start_s = plan.t0_s
            self._next_replan = plan.t0_s + replan_in_s
        self.sink("plan", plan=plan, request=req)
        left = plan.trajectory.duration_s
        self.sink("event", text=f"{kind.value} plan adopted: {left:.1f} s to go, {plan.status.value}")

    def _reanchor(self, plan: Plan, now: float, why: str) -> None:
        """A plan that cannot be switched to as it is becomes the warm start of an immediate request."""
        self.sink("event", text=why, level="WARN")
        self._pending_anchor = plan
        self._submit(RequestKind.WARM, now, plan)

    def _start_state(self, base: Plan, t0: float, now: float) -> tuple[KinematicState, bool]:
        """The state at t0 of ``base`` (the plan the stream follows then), or the vehicle's measured state
        carried to t0 when tracking is poor; and whether it is the measured one."""
        state = base.trajectory.sample(t0 - base.t0_s)
        tel = self.link.telemetry
        stamp = tel.position_stamp_s  # the error is the plan's at the time of the position, not at now
        current = self._plan_at(stamp)
        if tel.position_m is None or tel.velocity_m_s is None or current is None or stamp < current.t0_s:
            return state, False
        if now - stamp > self.cfg.stall_s:
            # no news of the vehicle (a link going down): an old position is where it was, not where it is;
            # replanning from there would pull the stream back to it
            return state, False
        here = current.trajectory.sample(stamp - current.t0_s)
        e_p = tel.position_m - here.position_m
        e_v = tel.velocity_m_s - here.velocity_m_s
        if np.linalg.norm(e_p) <= self.cfg.tracking_error_m and np.linalg.norm(e_v) <= self.cfg.tracking_error_m_s:
            return state, False
        self.stats.replans_from_measured += 1
        self.sink(
            "event",
            text=f"tracking error {np.linalg.norm(e_p):.1f} m, {np.linalg.norm(e_v):.1f} m/s: replan from the vehicle",
            level="WARN",
        )
        u = self.mission.uav
        p = state.position_m + e_p
        p[2] = min(max(p[2], u.min_alt_m + 0.5), u.max_alt_m - 0.5)
        v = _within(state.velocity_m_s + e_v, 0.97 * u.max_speed_m_s)
        a = _within(state.acceleration_m_s2, 0.97 * u.max_accel_m_s2)
        return KinematicState(p, v, a), True

    def _submit(self, kind: RequestKind, now: float, previous: Plan | None) -> None:
        t0 = now + self.lead_s(kind)
        base = self._plan_at(t0)
        if base is None:
            return
        start, measured = self._start_state(base, t0, now)
        self.stats.replans += 1
        self.stats.cold_replans += kind is RequestKind.COLD
        self._request_report_s = self._last_report_s
        self._next_replan = now + self.mission.planner.replan_period_s
        req = self._request(start, t0)
        self._measured_request = req if measured else None  # one request is in flight at a time
        # a cold replan is given the plan it would replace: one short of data can still beat it (Plan.usable)
        self._send(kind, req, base if kind is RequestKind.COLD else previous, now)

    def _send(self, kind: RequestKind, req: PlanRequest, previous: Plan | None, now: float) -> None:
        self._request_generation[id(req)] = self._generation
        while len(self._request_generation) > 8:  # replaced in the executor's queue, never answered
            self._request_generation.pop(next(iter(self._request_generation)))
        self.executor.submit(kind, req, previous, now)

    def _maybe_first(self, now: float) -> None:
        """Ask for the first plan: from the climb on (its solve overlaps the takeoff; it starts at rest at
        start_m), or after a restart or a recovery once the vehicle has settled at its hold point, in FLY."""
        if self.plan is not None or self._early is not None or self._pending_first or self.executor.busy:
            return
        if now < self._next_first or (self._resuming and not (self.phase is Phase.FLY and self._settled())):
            return
        eta_s = self._eta_fly_s(now)
        if eta_s is None:
            return
        if not self._tracks_ready(now):
            return
        start = KinematicState.at_rest(self._hold_m if self._resuming else self.mission.uav.start_m)
        self._pending_first = True
        # it sets off short of data when no plan collects it all: the replans go after the rest (see Plan.usable)
        req = replace(self._request(start, now + max(self.lead_s(RequestKind.FIRST), eta_s)), accept_short=True)
        self._climb_request = req if self.phase is not Phase.FLY else None
        self._send(RequestKind.FIRST, req, None, now)

    def _tracks_ready(self, now: float) -> bool:
        """Whether the first plan may be asked for: every node's and jammer's track knows its velocity to within
        ``first_plan_sigma_v_m_s``, or ``first_plan_max_wait_s`` has passed since it could first have been asked.
        A plan is flown on its predictions for minutes: random-1-0016's first plan was asked 2 s into the climb,
        on five reports per track (velocity σ 1.17 m/s, a static node predicted at 1.8 m/s); hard-five-nodes'
        first warm replan found its first plan 421.7 kbit short. At 2 Hz and 2 m of noise the constant-velocity
        filter reaches 0.3 m/s in about 7 s (the IMM in 4 s), less than most climbs; at 5 m in 15 s (7 s); at
        20 m not in the 20 s wait (its floor there is 0.41 m/s; 0.23 m/s at 2 m)."""
        if self._first_wait_since is None:
            self._first_wait_since = now
        waited_s = now - self._first_wait_since
        sigma = self.ingest.velocity_sigma_m_s()
        if sigma <= self.cfg.first_plan_sigma_v_m_s:
            return True
        if waited_s < self.cfg.first_plan_max_wait_s:
            return False
        if not self._waited_out:
            self._waited_out = True
            self.sink(
                "event",
                text=f"first plan asked after {waited_s:.0f} s with the tracks' velocity σ at {sigma:.2f} m/s",
                level="WARN",
            )
        return True

    def _eta_fly_s(self, now: float) -> float | None:
        """Seconds until the vehicle is likely in the external mode at its hold point, s: the rest of the climb
        at its measured rate, the pre-stream, a second for the mode switch; None until the vehicle has climbed
        steadily for CLIMB_STEADY_S (before, its rate says little about the rest of the climb)."""
        switch_s = 1.0
        if self.phase is Phase.TAKEOFF:
            t = self.link.telemetry
            if t.position_m is None or t.velocity_m_s is None or t.velocity_m_s[2] < MIN_CLIMB_M_S:
                self._climb_since = None
                return None
            if self._climb_since is None:
                self._climb_since = now
            if now - self._climb_since < CLIMB_STEADY_S:
                return None
            climb_s = max(0.0, self.mission.uav.start_m[2] - 1.0 - t.position_m[2]) / float(t.velocity_m_s[2])
            return climb_s + self.cfg.prestream_s + switch_s
        if self.phase is Phase.PRESTREAM:
            since = now - (self._phase_since if self._phase_since is not None else now)
            return max(0.0, self.cfg.prestream_s - since) + switch_s
        return 0.0

    def _maybe_replan(self, now: float) -> None:
        if self.plan is None or self.executor.busy:
            return
        surprise = self.ingest.take_surprises()
        if now < self._next_replan and not surprise:
            return
        if surprise:
            self.sink("event", text=f"replan: {', '.join(surprise)} left its predicted uncertainty")
        previous = self._pending_anchor or self._plan_at(now + self.lead_s(RequestKind.WARM))
        self._submit(RequestKind.WARM, now, previous)

    # ---------------------------------------------------------------- phases
    def _done(self, now: float) -> bool:
        t = self.link.telemetry
        if t.position_m is None or t.velocity_m_s is None or self.ingest.remaining_bits().max() > 0.0:
            return False
        return at_end(t.position_m, t.velocity_m_s, np.asarray(self.mission.uav.end_m))

    def _step_phase(self, now: float) -> None:
        self._want_stream = False  # until a phase below streams
        t = self.link.telemetry
        u = self.mission.uav
        since = now - (self._phase_since if self._phase_since is not None else now)
        if self.phase is Phase.WAIT_LINK:
            if self.link.connected(now, self.cfg.link_timeout_s) and t.home_received and t.position_m is not None:
                if self.resume is not None and t.armed and not t.on_ground:
                    self._attach(now)
                else:
                    self._set_phase(Phase.ARM, now)
            elif since > self.cfg.link_wait_s:
                log.error("no autopilot on %s after %.0f s", self.link.url, self.cfg.link_wait_s)
                self._finish(ExitReason.LINK_LOST, now)
            elif self._retry(now):
                self._last_cmd = now + 4.0  # say it every 5 s
                what = "heartbeat" if not self.link.connected(now) else "home position and local position"
                self.sink(
                    "event", text=f"waiting for the autopilot's {what} on {self.link.url} ({since:.0f} s)", level="WARN"
                )
            return
        if self._link_down(now):
            return
        if self.phase is Phase.ARM:
            if t.armed:
                self._set_phase(Phase.TAKEOFF, now)
            elif since > self.cfg.arm_timeout_s:
                self.sink("event", text=f"not armed after {self.cfg.arm_timeout_s:g} s: the mission ends", level="WARN")
                self._finish(ExitReason.ARMING_REFUSED, now)
            elif self._retry(now):
                self.link.arm()
        elif self.phase is Phase.TAKEOFF:
            self._maybe_first(now)
            if t.position_m is not None and t.position_m[2] >= u.start_m[2] - 1.0:
                self._hold_m = np.array([t.position_m[0], t.position_m[1], u.start_m[2]])
                self._set_phase(Phase.PRESTREAM, now)
            elif (why := self._takeoff_failed(since)) is not None:
                self.sink("event", text=f"takeoff failed: {why}; the mission ends", level="WARN")
                if t.mode is FlightMode.RETURN:  # its own choice: not overridden by a landing where it is
                    self._autopilot_lands = (FlightMode.LAND, FlightMode.RETURN)
                self._end_reason = ExitReason.TAKEOFF_FAILED
                self._set_phase(Phase.LAND, now)
            elif self.link.acks.get(TAKEOFF_CMD) != ACCEPTED and self._retry(now):
                self.link.takeoff(u.start_m[2])
        elif self.phase is Phase.PRESTREAM:
            self._stream_at(now)
            self._maybe_first(now)
            if since >= self.cfg.prestream_s:
                self._set_phase(Phase.OFFBOARD, now)
        elif self.phase is Phase.OFFBOARD:
            self._stream_at(now)
            self._maybe_first(now)
            if t.in_offboard:
                self._set_phase(Phase.FLY, now)
            elif since > self.cfg.external_timeout_s:
                self.sink(
                    "event",
                    text=f"the autopilot stayed in {t.mode_name}, not in its external mode, for "
                    f"{self.cfg.external_timeout_s:g} s: the mission ends",
                    level="WARN",
                )
                self._end_reason = ExitReason.EXTERNAL_REFUSED
                self._set_phase(Phase.HOLD, now)
            elif self._retry(now):
                self.link.offboard()
        elif self.phase is Phase.FLY:
            if self._blind_s is not None:
                return  # no setpoints, no plans: the autopilot's failsafe flies until telemetry is back
            if (
                self._early is not None
                and self.plan is None
                and (self._settled() or since >= self.cfg.first_plan_lead_s)
            ):
                # once the vehicle has come to rest at its hold point after the climb (or a first plan's lead on)
                req, plan = self._early
                self._early = None
                self._adopt(RequestKind.FIRST, req, plan, now, early=True)
            self._maybe_first(now)
            self._stream_at(now)
            self._maybe_replan(now)
            if not t.in_offboard and since > 1.0:
                if now - self._last_gap_s <= 10.0 and self.stats.recoveries < self.cfg.max_recoveries:
                    self._recover(now, f"autopilot left the external mode ({t.mode_name}) after a gap in the stream")
                else:
                    self.sink("event", text=f"autopilot left the external mode ({t.mode_name}): operator", level="WARN")
                    self._finish(ExitReason.ABORTED, now)
            elif self._far_off(now) and self.stats.recoveries < self.cfg.max_recoveries:
                self._recover(now, f"vehicle more than {self.cfg.recover_error_m:g} m off the plan")
            elif self._done(now):
                self.stats.completed_s = now
                self.sink("event", text=f"mission complete in {self.mission_time(now):.1f} s")
                self._end_reason = ExitReason.COMPLETED
                self._set_phase(Phase.HOLD, now)
            elif now - (self.stats.mission_start_s or self._phase_since or now) > self.cfg.time_limit_s:
                # (from the mission's start: a recovery re-enters this phase but does not reset the limit)
                self._end_reason = ExitReason.TIMEOUT
                self._set_phase(Phase.HOLD, now)
        elif self.phase is Phase.HOLD:
            if t.in_hold:
                self._set_phase(Phase.LAND, now)
            elif since > self.cfg.hold_timeout_s:
                self.sink(
                    "event",
                    text=f"the autopilot stayed in {t.mode_name}, not in its hold mode, for "
                    f"{self.cfg.hold_timeout_s:g} s: landing where it is",
                    level="WARN",
                )
                self._set_phase(Phase.LAND, now)
            elif self._retry(now):
                self.link.hold()
        elif self.phase is Phase.LAND:
            if not t.armed and (t.on_ground or t.landed == 0):  # landed and disarmed itself
                self._finish(self._end_reason or ExitReason.COMPLETED, now)
            elif since > self.cfg.land_timeout_s:
                ended = (self._end_reason or ExitReason.COMPLETED).value
                z_m = f"{t.position_m[2]:.1f} m up" if t.position_m is not None else "no position"
                self.sink(
                    "event",
                    text=f"still armed {self.cfg.land_timeout_s:g} s after the landing began ({t.mode_name}, {z_m}; "
                    f"the mission: {ended}): the operator has the vehicle",
                    level="ERROR",
                )
                self._finish(ExitReason.LANDING_UNCONFIRMED, now)
            elif t.mode not in self._autopilot_lands and self._retry(now):
                self.link.land()

    def _takeoff_failed(self, since_s: float) -> str | None:
        """Why the climb will not reach the start altitude (the autopilot took over, or it is too slow), or None.

        An autopilot that switches to its landing or return mode during the climb (PX4's failsafe on a
        sensor timeout, an operator) is not fought: the mission ends and the loop waits for it to land.
        ``since_s``: seconds in the takeoff phase.
        """
        t = self.link.telemetry
        if t.mode in (FlightMode.LAND, FlightMode.RETURN) and self.link.acks.get(TAKEOFF_CMD) == ACCEPTED:
            return f"the autopilot switched to {t.mode_name} during the climb (its failsafe, or an operator)"
        if since_s > self.cfg.takeoff_timeout_s:
            z_m = f"{t.position_m[2]:.1f} m" if t.position_m is not None else "no position"
            return f"below {self.mission.uav.start_m[2]:g} m after {self.cfg.takeoff_timeout_s:g} s ({z_m})"
        return None

    def _watch_telemetry(self, now: float) -> None:
        """Flying blind (no position for ``blind_after_s``: the link is down or the autopilot silent), setpoints stop;
        a setpoint computed without news of the vehicle could pull it anywhere when the link comes back (PX4
        re-enters Offboard by itself as soon as they arrive). When positions come back: recover from there."""
        stale = now - self.link.telemetry.position_stamp_s > self.cfg.blind_after_s
        if stale and self._blind_s is None and self.phase is Phase.FLY:
            self._blind_s = self.link.telemetry.position_stamp_s
            self.sink("event", text="no telemetry: setpoints stop, the autopilot's failsafe flies", level="WARN")
        elif not stale and self._blind_s is not None:
            blind_s, self._blind_s = now - self._blind_s, None
            if self.phase is Phase.FLY and self.stats.recoveries < self.cfg.max_recoveries:
                self._recover(now, f"no telemetry for {blind_s:.1f} s")

    def _link_down(self, now: float) -> bool:
        """While the link is lost: True (the phases wait). Before take-off a lost link ends the mission; in
        the air the autopilot's failsafe (``autopilot.link_loss``) flies while the loop waits up to
        ``link_loss_timeout_s`` for the link, then recovers from wherever the vehicle is."""
        resumed = now - self._resumed_s <= self.cfg.link_timeout_s  # after a stall: the backlog is still coming in
        # positions arriving are the link too: after an outage they come before the next (1 Hz) heartbeat
        hearing = now - self.link.telemetry.position_stamp_s <= self.cfg.blind_after_s
        if self.link.connected(now, self.cfg.link_timeout_s) or hearing or resumed or self.phase is Phase.DONE:
            if self._link_lost_s is not None:
                self._link_back(now)
            return False
        if self.phase in (Phase.WAIT_LINK, Phase.ARM):
            log.error("no heartbeat from the autopilot for %.1f s", self.cfg.link_timeout_s)
            self._finish(ExitReason.LINK_LOST, now)
            return True
        policy = self.mission.autopilot
        if self._link_lost_s is None:
            heard = self.link.telemetry.heartbeat_s
            self._link_lost_s = heard if math.isfinite(heard) else now
            self.stats.link_losses += 1
            self.sink(
                "event",
                text=f"link lost: no heartbeat for {now - self._link_lost_s:.1f} s; the autopilot's failsafe "
                f"({policy.link_loss.value}) flies, waiting up to {policy.link_loss_timeout_s:g} s",
                level="WARN",
            )
        elif now - self._link_lost_s > policy.link_loss_timeout_s:
            log.error("the link did not come back within %.0f s", policy.link_loss_timeout_s)
            self._finish(ExitReason.LINK_LOST, now)
        return True

    def _link_back(self, now: float) -> None:
        assert self._link_lost_s is not None
        down_s, self._link_lost_s = now - self._link_lost_s, None
        self.stats.link_outages_s.append(down_s)
        t = self.link.telemetry
        self.sink(
            "event",
            text=f"link back after {down_s:.1f} s: autopilot in {t.mode_name}, {'armed' if t.armed else 'disarmed'}",
            level="WARN",
        )
        if not t.armed:  # its failsafe landed it
            self._finish(ExitReason.LINK_LOST, now)
        elif (
            self.phase in (Phase.PRESTREAM, Phase.OFFBOARD, Phase.FLY)
            and not self._resuming  # (already recovering: telemetry came back before the heartbeat)
            and self.stats.recoveries < self.cfg.max_recoveries
        ):
            self._recover(now, f"the link was lost for {down_s:.1f} s")

    def _attach(self, now: float) -> None:
        """A restarted companion finds the vehicle in the air: no arming, no take-off; hold where it stops,
        take the external mode back and plan from there."""
        assert self.resume is not None and self.link.telemetry.position_m is not None
        t = self.link.telemetry
        if self.resume.mission_start_s is not None:
            self.stats.mission_start_s = self.resume.mission_start_s
        self.stats.attached = True
        self.sink(
            "event",
            text=f"attached to the vehicle in the air ({t.mode_name}) at mission time {self.mission_time(now):.1f} s",
            level="WARN",
        )
        self._pending_first, self._next_first, self._resuming, self._early = False, now, True, None
        self._hold_m = self._stop_point() if t.velocity_m_s is not None else t.position_m.copy()
        self._set_phase(Phase.FLY if t.in_offboard else Phase.PRESTREAM, now)

    def _stop_point(self) -> np.ndarray:
        """Where the vehicle comes to rest braking at the mission's acceleration, within the altitude band."""
        t, u = self.link.telemetry, self.mission.uav
        assert t.position_m is not None and t.velocity_m_s is not None
        v = t.velocity_m_s
        p = t.position_m + v * float(np.linalg.norm(v)) / (2.0 * u.max_accel_m_s2)
        (x0, y0), (x1, y1) = u.geofence_m
        return np.array(
            [min(max(p[0], x0), x1), min(max(p[1], y0), y1), min(max(p[2], u.min_alt_m + 1.0), u.max_alt_m - 1.0)]
        )

    def _settled(self) -> bool:
        t = self.link.telemetry
        if t.position_m is None or t.velocity_m_s is None or self._hold_m is None:
            return False
        return bool(
            np.linalg.norm(t.position_m - self._hold_m) <= self.cfg.settle_m
            and np.linalg.norm(t.velocity_m_s) <= self.cfg.settle_m_s
        )

    def _far_off(self, now: float) -> bool:
        t, plan = self.link.telemetry, self._plan_at(now)
        if plan is None or t.position_m is None or now < plan.t0_s:
            return False
        if now - t.position_stamp_s > self.cfg.stall_s:  # no news of the vehicle: a gap, not a tracking error
            return False
        here = plan.trajectory.sample(now - plan.t0_s).position_m
        return bool(np.linalg.norm(t.position_m - here) > self.cfg.recover_error_m)

    def _recover(self, now: float, why: str) -> None:
        """Drop the plan, hold where the vehicle stops, re-enter the external mode and plan again from there."""
        self.stats.recoveries += 1
        self._generation += 1
        self.sink("event", text=f"recovering: {why}; holding, then replanning from the vehicle", level="WARN")
        self.plan, self.next_plans, self._pending_anchor, self._measured_request = None, [], None, None
        self._rejoining = []
        self._pending_first, self._next_first, self._resuming, self._early = False, now, True, None
        self._last_setpoint = None
        if self.link.telemetry.position_m is not None and self.link.telemetry.velocity_m_s is not None:
            self._hold_m = self._stop_point()
        self._set_phase(Phase.FLY if self.link.telemetry.in_offboard else Phase.PRESTREAM, now)

    def _finish(self, reason: ExitReason, now: float) -> None:
        self.exit = reason
        self.sink("event", text=f"exit: {reason.value}", level="INFO" if reason is ExitReason.COMPLETED else "WARN")
        self._set_phase(Phase.DONE, now)

    # ------------------------------------------------------------------ drive
    def start(self, now: float) -> None:
        """Start the executor (it builds the cold problem before the first request)."""
        self._started = True
        self._phase_since = now
        self.executor.start(self._request(KinematicState.at_rest(self.mission.uav.start_m), now), now)

    def tick(self, now: float) -> None:
        """Advance the loop to ``now`` (seconds on the driver's clock)."""
        if not self._started:
            self.start(now)
        gap_s = now - self._last_tick if self._last_tick is not None else 0.0
        if self._streamer is not None:
            # a long tick (a burst of reports, a slow recording) is no stall while the stream thread beats on;
            # a gap in its beats is the whole process stopping
            stall_s = self._streamer.take_gap()
        else:
            stall_s = gap_s
        stalled = stall_s > self.cfg.stall_s
        if stalled or not self.link.connected(now, 1.5):  # heartbeats come at 1 Hz
            self._last_gap_s = now
        self._last_tick = now
        if gap_s > self.cfg.stall_s:
            self._resumed_s = now  # the backlog of a gap is still coming in
        parts = {"poll": time.perf_counter()}
        self.link.poll(now)
        parts["drain"] = time.perf_counter()
        if self.drain(self.ingest, now):
            if self.stats.mission_start_s is not None and now > self.stats.mission_start_s:
                gap = now - max(self._last_report_s, self.stats.mission_start_s)
                self.stats.report_max_gap_s = max(self.stats.report_max_gap_s, gap)
            self._last_report_s = now
        parts["check"] = time.perf_counter()
        results = self._checked(now)
        parts["locked"] = time.perf_counter()
        with self._lock:
            self._deferred = []
            try:
                if now >= self._next_heartbeat:
                    self._next_heartbeat = now + 1.0
                    self.link.heartbeat()
                for result, bad in results:
                    self._take(result, now, bad)
                self._watch_telemetry(now)
                if stalled and self.phase is Phase.FLY and self.stats.recoveries < self.cfg.max_recoveries:
                    self._recover(now, f"the loop stalled for {stall_s:.1f} s")
                self._step_phase(now)
            finally:
                deferred, self._deferred = self._deferred, None
        parts["record"] = time.perf_counter()
        for what, values in deferred:
            self._sink(what, **values)
        if now >= self._next_status:
            self._next_status = now + 1.0 / self.cfg.status_hz
            self.sink("status", loop=self, now=now)
        self.sink("tick", loop=self, now=now)
        end = time.perf_counter()
        if end - parts["poll"] > self.stats.tick_max_s:  # the slowest tick and where its time went (diagnostics)
            self.stats.tick_max_s = end - parts["poll"]
            marks = [*parts.values(), end]
            self.stats.tick_max_parts_s = {k: marks[i + 1] - marks[i] for i, k in enumerate(parts)}

    def abort(self, now: float) -> None:
        """Operator stop: Hold if flying, then exit."""
        if self.link.telemetry.armed and self.link.connected(now):
            self.link.hold()
        self._finish(ExitReason.ABORTED, now)

    def run(self, stop: threading.Event, period_s: float = 0.01) -> ExitReason:
        """Fly on the wall clock until done, the time limit, link loss, or ``stop`` (then Hold and exit).

        Setpoints go out from a thread of their own (:class:`~companion.flight.stream.StreamThread`) while
        this one ticks."""
        self._streamer = StreamThread(self.beat, self.clock, 1.0 / self.cfg.setpoint_hz)
        self._streamer.start()
        try:
            while self.exit is None:
                now = self.clock()
                if stop.is_set():
                    with self._lock:
                        self.abort(now)
                    break
                self.tick(now)
                time.sleep(period_s)
        finally:
            self._streamer.stop()
            self.stats.stream_errors = self._streamer.errors
            self.executor.stop()
        assert self.exit is not None
        return self.exit

    def summary(self) -> dict[str, Any]:
        times = np.asarray(self.stats.setpoint_times)
        gaps = np.diff(times) if times.size > 1 else np.zeros(0)
        start, end = self.stats.mission_start_s or math.inf, self.stats.completed_s or math.inf
        in_flight = times[(times >= start) & (times <= end)]
        rate = (len(in_flight) - 1) / (in_flight[-1] - in_flight[0]) if len(in_flight) > 1 else 0.0
        ms = np.asarray(self.stats.replan_s) * 1e3
        pct = (lambda q: float(np.percentile(ms, q))) if ms.size else (lambda q: None)
        s = self.stats
        return {
            "exit": self.exit.value if self.exit else (self._end_reason.value if self._end_reason else None),
            "infeasible": self.infeasible,
            "completed": (self.exit or self._end_reason) is ExitReason.COMPLETED,
            "mission_start_wall_s": s.mission_start_s,
            "completed_wall_s": s.completed_s,
            "mission_time_s": (s.completed_s - s.mission_start_s) if s.completed_s and s.mission_start_s else None,
            "replans": s.replans,
            "replans_adopted": s.replans_adopted,
            "replans_improved": s.replans_improved,
            "replans_late": s.replans_late,
            "replans_reanchored": s.replans_reanchored,
            "replans_rejected": s.replans_rejected,
            "cold_replans": s.cold_replans,
            "replans_from_measured": s.replans_from_measured,
            "planner_errors": s.planner_errors,
            "replan_ms": {"p50": pct(50), "p95": pct(95), "max": float(ms.max()) if ms.size else None},
            "first_plan_s": s.first_plan_s,
            "setpoint_rate_hz": rate,
            "setpoint_max_gap_ms": float(gaps.max() * 1e3) if gaps.size else None,
            "first_setpoint_wall_s": float(times[0]) if times.size else None,
            "setpoint_max_jump_m": s.setpoint_max_jump_m,
            "setpoint_max_jump_mission_s": (
                s.setpoint_max_jump_at_s - s.mission_start_s
                if s.setpoint_max_jump_at_s is not None and s.mission_start_s is not None
                else None
            ),
            "setpoint_rejoins": s.setpoint_rejoins,
            "setpoint_max_rejoin_m": s.setpoint_max_rejoin_m,
            "recoveries": s.recoveries,
            "stale_plans": s.stale_plans,
            "link_losses": s.link_losses,
            "report_max_gap_s": s.report_max_gap_s,
            "link_outages_s": s.link_outages_s,
            "attached_in_air": s.attached,
            "tick_max_ms": s.tick_max_s * 1e3,
            "tick_max_parts_ms": {k: v * 1e3 for k, v in s.tick_max_parts_s.items()},
            "stream_errors": s.stream_errors,
            "setpoint_jitter_p99_ms": float(np.percentile(np.abs(gaps - 1.0 / self.cfg.setpoint_hz), 99) * 1e3)
            if gaps.size
            else None,
            "report_to_plan_ms_p95": float(np.percentile(np.asarray(s.report_to_plan_s) * 1e3, 95))
            if s.report_to_plan_s
            else None,
            "rejected_reports": self.ingest.counters.rejected_total,
            "rejected_by_kind": dict(self.ingest.counters.rejected),
            "accepted_reports": self.ingest.counters.accepted,
            "telemetry_samples": self.link.telemetry.position_samples,
            "bits_received": dict(self.ingest.bits_received),
        }
