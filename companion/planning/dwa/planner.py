"""The Dynamic Window Approach baseline (paper §4.1), as planner ``dwa``.

Every control period the planner samples target accelerations in the dynamic
window (what a bounded jerk reaches in one period, within |a| ≤ a_max), rolls
each candidate out over a short horizon (the jerk for one period, then the
acceleration held), discards candidates that break the speed, altitude,
geofence or obstacle limits, and scores the rest with the paper's two-stage
heuristic: before the data is collected

    g = θ1 Σ r̂ − θ2 Σ |u|² − θ3 Σ |v − v_des|² − θ4 |w_H − w_node|

(r̂ the expected rate over r_min where it clears the threshold, v_des the
velocity that brings the UAV to the target and stops it there), after it the
same without the rate term and with the end as the target. The planner rolls
its own decisions out to the end with the predicted world, so a ``dwa`` plan is
a full trajectory like the others; near the end a least-norm jerk sequence
brings it exactly to rest at end_m.

Each period's window, rollouts, limits and score are one compiled call (:mod:`companion.planning.dwa.kernel`,
numba), and a call decides up to ``PERIODS_PER_CALL`` periods with their predictions asked for at once: the
same plans to the last bit as the numpy DWA it replaced (47 missions), 3–5× faster.

Weights: θ1 = 2 (collect where the rate is high), θ2 = 0.02 (jerk effort,
normalised by the window), θ3 = 1 (follow the stopping-velocity field, the
term that makes DWA converge), θ4 = 0.5 (progress at the horizon's end,
normalised by the distance at the start of the period). They were tuned by
hand on the reference mission for completion first, then time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from companion.model.kinematics import KinematicState, rollout, transition
from companion.model.mission import Mission
from companion.planning.corridor import collection_altitude_m, tour
from companion.planning.dwa import kernel
from companion.planning.plan import Plan, SolveStatus, expected_bits, remaining_lower_bound_s
from companion.planning.scene import PlanRequest

DOCK_SPEED_M_S = 1.5  # the end is docked from within dock_distance_m when slower than this
PERIODS_PER_CALL = 16  # periods the kernel decides per call: their predictions are asked for at once


@dataclass(frozen=True)
class DwaConfig:
    control_period_s: float = 0.5
    horizon_s: float = 3.0
    max_jerk_m_s3: float = 20.0
    samples_xy: int = 7
    samples_z: int = 3
    rate_weight: float = 2.0
    control_weight: float = 0.02
    velocity_weight: float = 1.0
    progress_weight: float = 0.5
    stop_accel_fraction: float = 0.6
    clearance_margin_m: float = 1.0
    dock_distance_m: float = 3.0
    dock_slots: int = 30
    max_duration_s: float = 400.0


@lru_cache(maxsize=8)
def _offsets(cfg: DwaConfig) -> np.ndarray:
    """The window's grid of acceleration changes (G, 3), m/s², read-only."""
    reach = cfg.max_jerk_m_s3 * cfg.control_period_s
    gx = np.linspace(-reach, reach, cfg.samples_xy)
    gz = np.linspace(-reach, reach, cfg.samples_z)
    grid = np.stack(np.meshgrid(gx, gx, gz, indexing="ij"), axis=-1).reshape(-1, 3)
    grid.flags.writeable = False
    return grid


def window(accel: np.ndarray, cfg: DwaConfig, max_accel: float) -> np.ndarray:
    """Target accelerations (C, 3) reachable in one period with |a| ≤ a_max (:func:`kernel.window`)."""
    return kernel.window(np.asarray(accel, dtype=float), _offsets(cfg), float(max_accel))


def dock(state: KinematicState, end_m: np.ndarray, slots: int, dt: float) -> np.ndarray:
    """Least-norm piecewise-constant jerks (slots, 3) from ``state`` to rest at ``end_m``."""
    a_mat, b_vec = transition(dt)
    powers = [np.eye(3)]
    for _ in range(slots):
        powers.append(a_mat @ powers[-1])
    g = np.stack([powers[slots - 1 - k] @ b_vec for k in range(slots)], axis=1)  # (3, slots)
    out = np.zeros((slots, 3))
    for axis in range(3):
        x0 = np.array([state.position_m[axis], state.velocity_m_s[axis], state.acceleration_m_s2[axis]])
        target = np.array([end_m[axis], 0.0, 0.0]) - powers[slots] @ x0
        out[:, axis] = g.T @ np.linalg.solve(g @ g.T, target)
    return out


class DwaPlanner:
    """DWA rolled out to the end under the predicted world (see module doc)."""

    def __init__(self, mission: Mission, name: str = "dwa", config: DwaConfig | None = None) -> None:
        self.name = name
        self.mission = mission
        self.cfg = config or DwaConfig()

    def plan(self, req: PlanRequest) -> Plan:
        t_start = time.perf_counter()
        m, cfg = self.mission, self.cfg
        u, dt = m.uav, m.planner.slot_s
        per = max(1, round(cfg.control_period_s / dt))
        steps = max(per, round(cfg.horizon_s / dt))
        end = np.asarray(u.end_m, dtype=float)
        remaining = np.maximum(req.remaining_bits.astype(float), 0.0)
        state = req.start
        t = req.t0_s
        pending = [i for i in range(len(m.nodes)) if remaining[i] > 0]
        now_nodes = req.node_positions_m(np.array([t]))[0]
        order = np.array(tour(req, pending, state.position_m, t, now_nodes), dtype=np.int64)
        status, detail = SolveStatus.FEASIBLE, ""
        limits, weights, obstacles = self._kernel_args()
        link = kernel.Link.from_channel(req.channel)
        fixed = kernel.Fixed(
            cfg.control_period_s, dt, steps, per, _offsets(cfg), collection_altitude_m(req), end,
            cfg.dock_distance_m, DOCK_SPEED_M_S, cfg.max_duration_s,
        )  # fmt: skip
        node_power_w = np.asarray(req.node_power_w, dtype=float).reshape(-1)
        jammer_power_w = np.asarray(req.jammer_power_w, dtype=float).reshape(-1)
        # the state the kernel advances in place
        position = np.array(state.position_m, dtype=float)
        velocity = np.array(state.velocity_m_s, dtype=float)
        accel = np.array(state.acceleration_m_s2, dtype=float)
        ahead = dt * np.arange(0, steps + 1)  # a period's start and its horizon's steps, s
        commands: list[np.ndarray] = []
        while True:
            # the predictions of the next periods at once (their start times as the kernel adds them up); none
            # once every node's data is in (the goal is the end)
            starts = [t]
            for _ in range(PERIODS_PER_CALL - 1):
                starts.append(starts[-1] + per * dt)
            if np.any(remaining[order] > 0):
                times = (np.array(starts)[:, None] + ahead[None, :]).reshape(-1)
                nodes = req.node_positions_m(times).reshape(len(starts), steps + 1, node_power_w.size, 3)
                jam = req.jammer_positions_m(times).reshape(len(starts), steps + 1, jammer_power_w.size, 3)
            else:
                nodes = np.zeros((len(starts), steps + 1, node_power_w.size, 3))
                jam = np.zeros((len(starts), steps + 1, jammer_power_w.size, 3))
            jerks = np.empty((len(starts), 3))
            done, t, stop = kernel.run(
                position, velocity, accel, t, req.t0_s, remaining, order, nodes, node_power_w, jam,
                jammer_power_w, fixed, limits, obstacles, weights, link, jerks,
            )  # fmt: skip
            commands.extend(jerks[:done])
            if stop == kernel.TOO_LONG:
                status, detail = SolveStatus.FAILED, f"no arrival within {cfg.max_duration_s:.0f} s"
            if stop != kernel.RAN_OUT:
                break
        seq = np.repeat(np.array(commands).reshape(-1, 3), per, axis=0)
        if stop == kernel.DOCK:
            seq = np.vstack([seq, dock(KinematicState(position, velocity, accel), end, cfg.dock_slots, dt)])
        traj = rollout(req.start, seq, dt)
        bits = expected_bits(req, traj)
        return Plan(
            planner=self.name,
            status=status,
            trajectory=traj,
            t0_s=req.t0_s,
            expected_bits=bits,
            required_bits=np.maximum(req.remaining_bits, 0.0),
            initial_path_m=traj.position_m[:: max(1, per)],
            iterations=len(commands),
            solve_time_s=time.perf_counter() - t_start,
            lower_bound_s=remaining_lower_bound_s(req),
            paper_slots=traj.slots,
            detail=detail,
        )

    def _kernel_args(self) -> tuple[kernel.Limits, kernel.Weights, np.ndarray]:
        """The mission's limits, the configuration's weights and the obstacles (O, 4: cx, cy, r, h, m) as the
        kernel takes them."""
        m, cfg, u = self.mission, self.cfg, self.mission.uav
        (x0, y0), (x1, y1) = u.geofence_m
        limits = kernel.Limits(
            u.max_speed_m_s, u.max_accel_m_s2, u.min_alt_m, u.max_alt_m, x0, y0, x1, y1,
            m.planner.safe_distance_m, cfg.clearance_margin_m,
        )  # fmt: skip
        weights = kernel.Weights(
            cfg.velocity_weight, cfg.control_weight, cfg.progress_weight, cfg.rate_weight,
            cfg.stop_accel_fraction, cfg.max_jerk_m_s3,
        )  # fmt: skip
        obstacles = np.array(
            [(ob.center_m[0], ob.center_m[1], ob.radius_m, ob.height_m) for ob in m.obstacles], dtype=float
        ).reshape(-1, 4)
        return limits, weights, obstacles

    def prepare(self, req: PlanRequest) -> float:
        """Compile the kernel (numba: about 10 s the first time on a machine, a fraction of a second from its disk
        cache after that) by one plan of ``req``, thrown away; returns the seconds spent. The companion does this
        before flight, so no plan in flight waits for the compiler."""
        t0 = time.perf_counter()
        self.plan(req)
        return time.perf_counter() - t0

    def replan(self, req: PlanRequest, previous: Plan) -> Plan:
        return self.plan(req)
