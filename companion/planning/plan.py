"""A plan: a trajectory on the slot grid with what it is expected to collect."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any

import numpy as np

from companion.model import radio
from companion.model.kinematics import Trajectory, rest_to_rest_time_s
from companion.model.mission import Mission
from companion.planning import uncertainty
from companion.planning.scene import PlanRequest


def expected_bits(req: PlanRequest, traj: Trajectory, sigmas: float = 0.0) -> np.ndarray:
    """Expected bits per node over slots k = 1..K (DESIGN.md), (N,) bit.

    Uses the request's motion models for the node and jammer positions at the
    slot times t0 + k·slot_s. With ``sigmas`` > 0, at the worst-case rates of
    :func:`companion.planning.uncertainty.worst_rate_bps` (every node and jammer
    shifted k σ to its worst side): what a plan made with the margin must still collect.
    """
    t = req.t0_s + traj.t_s[1:]
    w = traj.position_m[1:]
    nodes = req.node_positions_m(t)
    jams = req.jammer_positions_m(t)
    if sigmas > 0.0:
        node_shift = uncertainty.shifts_m(req.nodes, t, sigmas, req.t0_s)
        jam_shift = uncertainty.shifts_m(req.jammers, t, sigmas, req.t0_s)
    out = np.zeros(len(req.mission.nodes))
    for i in range(len(out)):
        args = (req.channel, w, nodes[:, i, :], req.node_power_w[i], jams, req.jammer_power_w)
        if sigmas > 0.0:
            r = uncertainty.worst_rate_bps(*args, node_shift[:, i], jam_shift)
        else:
            r = radio.expected_rate_bps(*args)
        out[i] = float(np.sum(radio.counted_bits(req.channel, r)))
    return out


def remaining_lower_bound_s(req: PlanRequest) -> float:
    """Rest-to-rest straight-line time from the request's start to end_m."""
    u = req.mission.uav
    d = float(np.linalg.norm(np.asarray(u.end_m) - req.start.position_m))
    return rest_to_rest_time_s(d, u.max_speed_m_s, u.max_accel_m_s2)


def lower_bound_s(mission: Mission) -> float:
    """Rest-to-rest straight-line time from start_m to end_m (the kinematic bound)."""
    u = mission.uav
    d = float(np.linalg.norm(np.asarray(u.end_m) - np.asarray(u.start_m)))
    return rest_to_rest_time_s(d, u.max_speed_m_s, u.max_accel_m_s2)


class SolveStatus(Enum):
    """What a plan is: how the planner ended, or the previous plan kept (``fallback``)."""

    OPTIMAL = "optimal"
    FEASIBLE = "feasible"
    #: a warm replan that passes the independent check of the limits but is still short of data, and closer to
    #: collecting it than the plan it replaces (under the same predictions): flown, as the old plan would be worse
    IMPROVED = "improved"
    FALLBACK = "fallback"
    FAILED = "failed"


@dataclass(frozen=True)
class Plan:
    """A planner's answer. ``trajectory`` times are from ``t0_s`` (mission time)."""

    planner: str
    status: SolveStatus
    trajectory: Trajectory
    t0_s: float
    expected_bits: np.ndarray
    required_bits: np.ndarray
    initial_path_m: np.ndarray
    iterations: int
    solve_time_s: float
    lower_bound_s: float
    paper_slots: int
    detail: str = ""
    margin_dropped: bool = False  # planned without the mission's uncertainty margin: none existed with it
    probes: tuple[tuple[int, int, bool], ...] = field(default=())  # (slots, slots per interval, verified)
    kinematic_limit_s: float | None = None  # the obstacle-aware fastest flight from a start at rest
    grid_slots: int | None = None  # slots per interval of the SCA grid it was made on (None: not an SCA plan)
    #: the arrival (mission time, s) its warm replans keep: the arrival of the plan it kept when its horizon was
    #: only rounded up to whole intervals (see :attr:`target_arrival_s`); None: its own arrival
    kept_arrival_s: float | None = None

    @property
    def usable(self) -> bool:
        """Fit to fly: verified safe and collecting every node's data, or (``IMPROVED``) closer to it than the
        plan it replaces."""
        return self.status in (SolveStatus.OPTIMAL, SolveStatus.FEASIBLE, SolveStatus.IMPROVED)

    @property
    def mission_time_s(self) -> float:
        return self.t0_s + self.trajectory.duration_s

    @property
    def target_arrival_s(self) -> float:
        """The arrival (mission time, s) a warm replan of this plan keeps: its own, or the earlier one it kept
        (``kept_arrival_s``). A horizon of whole intervals ends up to one interval after the arrival it keeps;
        measured from the plan's own arrival, each replan would push the arrival back by that rounding."""
        if self.kept_arrival_s is None:
            return self.mission_time_s
        return min(self.kept_arrival_s, self.mission_time_s)

    def to_json(self, mission: Mission) -> dict[str, Any]:
        tr = self.trajectory
        return {
            "mission": mission.name,
            "planner": self.planner,
            "status": self.status.value,
            "detail": self.detail,
            "margin_dropped": self.margin_dropped,
            "slot_s": tr.slot_s,
            "t_s": (self.t0_s + tr.t_s).tolist(),
            "position_m": tr.position_m.tolist(),
            "velocity_m_s": tr.velocity_m_s.tolist(),
            "acceleration_m_s2": tr.acceleration_m_s2.tolist(),
            "jerk_m_s3": tr.jerk_m_s3.tolist(),
            "expected_bits": {n.id: float(b) for n, b in zip(mission.nodes, self.expected_bits, strict=True)},
            "required_bits": {n.id: float(b) for n, b in zip(mission.nodes, self.required_bits, strict=True)},
            "initial_path_m": self.initial_path_m.tolist(),
            "paper_slots": self.paper_slots,
            "slots": tr.slots,
            "iterations": self.iterations,
            "solve_time_s": self.solve_time_s,
            "mission_time_s": self.mission_time_s,
            "lower_bound_s": self.lower_bound_s,
            "kinematic_limit_s": self.kinematic_limit_s,
            "search": [
                {"horizon_s": k * tr.slot_s, "grid_s": g * tr.slot_s, "feasible": ok} for k, g, ok in self.probes
            ],
        }


def fallback(previous: Plan, req: PlanRequest, solve_time_s: float, why: str) -> Plan:
    """The previous plan from ``req.t0_s`` on, flagged ``fallback``."""
    elapsed = req.t0_s - previous.t0_s
    k0 = round(elapsed / previous.trajectory.slot_s) if previous.trajectory.slots else 0
    k0 = min(max(k0, 0), previous.trajectory.slots)
    tr = previous.trajectory
    shifted = Trajectory(
        tr.t_s[k0:] - tr.t_s[k0], tr.position_m[k0:], tr.velocity_m_s[k0:], tr.acceleration_m_s2[k0:], tr.jerk_m_s3[k0:]
    )
    return replace(
        previous,
        status=SolveStatus.FALLBACK,
        trajectory=shifted,
        t0_s=previous.t0_s + tr.t_s[k0],
        solve_time_s=solve_time_s,
        detail=f"kept previous plan: {why}",
    )
