"""What the flight loop (:mod:`companion.flight.loop`) is told and what it keeps: its timing (:class:`LoopConfig`),
its phases and the reasons it ends, its counters (:class:`Stats`, summary.json's ``loop`` figures) and what a
restarted companion carries over (:class:`Resume`)."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field


class ExitReason(enum.Enum):
    COMPLETED = "completed"
    TIMEOUT = "timeout"
    LINK_LOST = "link lost"
    ABORTED = "aborted by operator"
    PLANNING_FAILED = "planning failed"
    ARMING_REFUSED = "arming refused"
    TAKEOFF_FAILED = "takeoff failed"
    EXTERNAL_REFUSED = "external mode refused"
    LANDING_UNCONFIRMED = "landing not confirmed"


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
    """Timing of the loop; times in seconds of the loop's clock.

    ``handover_s`` is the least lead of a warm replan; the lead of each kind of
    request is ``lead_margin`` × the 80th percentile of the last 20 latencies of
    that kind (plus a setpoint period), at least its configured minimum, at most
    ``max_lead_s``. A failed warm replan asks for a cold one, but not within ``cold_retry_s`` of a cold replan
    that found nothing. The first plan is asked for once every node's and jammer's track knows its velocity
    to within ``first_plan_sigma_v_m_s`` (m/s), or ``first_plan_max_wait_s`` after it could have been.
    ``tracking_error_m`` / ``tracking_error_m_s``: beyond these position /
    velocity errors between the vehicle and the plan, a replan starts from the
    vehicle's measured state instead of the plan's.
    Recovery: when the loop itself stalled for ``stall_s`` (its process frozen,
    its host overloaded), the vehicle is ``recover_error_m`` off the plan, or the
    autopilot left the external mode after a gap in the stream or the link (its
    failsafe), the plan is dropped; the vehicle is held where it would stop,
    re-enters the external mode with a pre-stream if it left it, and once within
    ``settle_m`` and ``settle_m_s`` of rest there, a new plan starts from it. With no position from the
    autopilot for ``blind_after_s``, setpoints and plans stop until positions return, then it recovers. A
    mode change with the stream and link intact is the operator's: no recovery.
    Not armed ``arm_timeout_s`` after the first arm command, the mission ends (arming refused). Not at the start
    altitude ``takeoff_timeout_s`` after arming, or with the autopilot in its landing or return mode during the
    climb (its failsafe), the mission ends (takeoff failed) and the vehicle lands: the autopilot's own landing
    or return is flown as it is, not overridden. Not in the external mode ``external_timeout_s`` after the
    pre-stream (PX4 refuses Offboard without a position estimate), the mission ends (external mode refused): hold
    and land. At the end, not in the hold mode ``hold_timeout_s`` after asking for it, the loop commands the
    landing where the vehicle is; still armed ``land_timeout_s`` after the landing phase began, the loop ends
    (landing not confirmed) and leaves the vehicle to the operator rather than wait for as long as the battery lasts.
    """

    setpoint_hz: float = 30.0
    handover_s: float = 0.3
    first_plan_lead_s: float = 2.5
    first_plan_sigma_v_m_s: float = 0.3
    first_plan_max_wait_s: float = 20.0
    cold_lead_s: float = 2.5
    cold_retry_s: float = 5.0
    lead_margin: float = 1.5
    max_lead_s: float = 15.0
    prestream_s: float = 1.5
    link_wait_s: float = 30.0
    link_timeout_s: float = 3.0
    time_limit_s: float = 600.0
    command_retry_s: float = 1.0
    status_hz: float = 2.0
    tracking_error_m: float = 3.0
    tracking_error_m_s: float = 2.0
    late_tolerance_s: float = 0.05
    join_tolerance_m: float = 0.5
    stall_s: float = 0.5
    blind_after_s: float = 1.0
    recover_error_m: float = 25.0
    settle_m: float = 3.0
    settle_m_s: float = 1.0
    max_recoveries: int = 5
    arm_timeout_s: float = 120.0
    takeoff_timeout_s: float = 120.0
    external_timeout_s: float = 30.0
    hold_timeout_s: float = 15.0
    land_timeout_s: float = 600.0

    def __post_init__(self) -> None:
        for name in (
            "setpoint_hz",
            "handover_s",
            "first_plan_lead_s",
            "first_plan_sigma_v_m_s",
            "cold_lead_s",
            "cold_retry_s",
            "max_lead_s",
            "status_hz",
            "arm_timeout_s",
            "takeoff_timeout_s",
            "external_timeout_s",
            "hold_timeout_s",
            "land_timeout_s",
        ):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"LoopConfig.{name} must be positive")
        if self.lead_margin < 1.0:
            raise ValueError("LoopConfig.lead_margin must be at least 1")
        if self.first_plan_max_wait_s < 0.0:
            raise ValueError("LoopConfig.first_plan_max_wait_s must not be negative")


@dataclass
class Stats:
    replans: int = 0  # replan requests submitted (warm, cold and re-anchored)
    replans_adopted: int = 0
    replans_improved: int = 0  # adopted short of data, as closer to collecting it than the plan they replaced
    replans_late: int = 0
    replans_reanchored: int = 0
    replans_rejected: int = 0  # failed, fallback or unsafe: never sent
    cold_replans: int = 0
    replans_from_measured: int = 0
    planner_errors: int = 0
    replan_s: list[float] = field(default_factory=list)
    latency_s: dict[str, list[float]] = field(default_factory=dict)
    setpoint_times: list[float] = field(default_factory=list)
    report_to_plan_s: list[float] = field(default_factory=list)
    first_plan_s: float | None = None
    mission_start_s: float | None = None
    completed_s: float | None = None
    setpoint_max_jump_m: float = 0.0  # the largest move of the stream its velocity does not explain, rejoins apart
    setpoint_max_jump_at_s: float | None = None  # when (loop clock, s)
    setpoint_rejoins: int = 0  # switches to a plan from the vehicle's measured state: a jump back to the vehicle
    setpoint_max_rejoin_m: float = 0.0
    recoveries: int = 0
    stale_plans: int = 0  # results of requests made before a recovery: dropped
    link_losses: int = 0
    report_max_gap_s: float = 0.0  # the longest the loop went without a sample from Zenoh, in flight
    link_outages_s: list[float] = field(default_factory=list)
    attached: bool = False  # a restarted companion that took over a vehicle in the air
    tick_max_s: float = 0.0  # the longest tick, wall time (s)
    tick_max_parts_s: dict[str, float] = field(default_factory=dict)  # where its time went
    stream_errors: int = 0  # beats of the stream thread that raised (run() only)


@dataclass(frozen=True)
class Resume:
    """What a restarted companion carries over from its journal: the mission's start (loop clock, s)."""

    mission_start_s: float | None  # None: killed before its first plan
