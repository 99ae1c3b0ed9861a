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

from companion.model import radio
from companion.model.kinematics import KinematicState, rollout, transition
from companion.model.mission import Mission, Obstacle
from companion.planning.corridor import collection_altitude_m, tour
from companion.planning.obstacles import clearance_xyz_m
from companion.planning.plan import Plan, expected_bits, remaining_lower_bound_s
from companion.planning.sca import SolveStatus
from companion.planning.scene import PlanRequest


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
    """Target accelerations (C, 3) reachable in one period with |a| ≤ a_max."""
    cand = accel + _offsets(cfg)
    norm = np.sqrt(np.einsum("ij,ij->i", cand, cand))
    if norm.max() <= max_accel:  # nothing scaled: the grid's rows, distinct and already in lexicographic order
        return np.round(cand, 9)
    scale = np.minimum(1.0, max_accel / np.maximum(norm, 1e-9))
    return _unique_rows(np.round(cand * scale[:, None], 9))


def _unique_rows(a: np.ndarray) -> np.ndarray:
    """The distinct rows of ``a`` (C, 3) in lexicographic order: ``np.unique(a, axis=0)``, without its row sort
    through a structured view (a third of a DWA period)."""
    order = np.lexsort(a.T[::-1])
    rows = a[order]
    keep = np.ones(rows.shape[0], dtype=bool)
    keep[1:] = np.any(rows[1:] != rows[:-1], axis=1)
    return rows[keep]


def _near(obstacles: tuple[Obstacle, ...], lo_m: np.ndarray, hi_m: np.ndarray, within_m: float) -> tuple:
    """The obstacles whose inflated cylinder comes within ``within_m`` (horizontally) of the box that holds every
    candidate's points (corners ``lo_m``, ``hi_m`` (C, 3) per candidate, m ENU): every other one clears every point
    by more than that, so it cannot rule a candidate out."""
    if not obstacles or not lo_m.size:
        return ()
    (x0, y0, _), (x1, y1, _) = lo_m.min(axis=0), hi_m.max(axis=0)
    out = []
    for ob in obstacles:
        cx, cy = ob.center_m[0], ob.center_m[1]
        gap = np.hypot(max(x0 - cx, 0.0, cx - x1), max(y0 - cy, 0.0, cy - y1))  # from the axis to the box
        if gap - ob.radius_m < within_m:
            out.append(ob)
    return tuple(out)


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

    def _rollouts(self, s: KinematicState, targets: np.ndarray, dt: float, steps: int) -> tuple:
        """Positions and velocities of every candidate over the horizon as coordinate planes (C, 3, H), m and m/s
        ENU (``pos[c, k, h]``: axis k of candidate c at step h; reductions over the horizon are then over
        contiguous memory, 7× faster than over the middle axis of (C, H, 3)), and the jerks (C, 3), m/s³.

        The jerk (a_c − a0)/T for one period T, then a_c held: position and velocity are affine in the target
        a_c, p(h) = P(h) + b(h)·a_c and v(h) = V(h) + e(h)·a_c, so each is two operations on (C, 3, H)."""
        period = self.cfg.control_period_s
        jerk = (targets - s.acceleration_m_s2) / period
        t = dt * np.arange(1, steps + 1)
        tj, tc = np.minimum(t, period), np.maximum(t - period, 0.0)
        p0, v0, a0 = (x[:, None] for x in (s.position_m, s.velocity_m_s, s.acceleration_m_s2))
        # the jerk phase with a0 (the part of j = (a_c − a0)/T that does not depend on a_c), then the cruise
        p_fixed = p0 + v0 * tj + a0 * (tj**2 / 2 - tj**3 / (6 * period))
        v_fixed = v0 + a0 * (tj - tj**2 / (2 * period))
        pos_fixed = p_fixed + v_fixed * tc  # (3, H)
        pos_gain = tj**3 / (6 * period) + tj**2 / (2 * period) * tc + tc**2 / 2  # (H,)
        vel_gain = tj**2 / (2 * period) + tc
        a_c = targets[:, :, None]
        return pos_fixed + a_c * pos_gain, v_fixed + a_c * vel_gain, jerk

    def plan(self, req: PlanRequest) -> Plan:
        t_start = time.perf_counter()
        m, cfg = self.mission, self.cfg
        u, dt = m.uav, m.planner.slot_s
        per = max(1, round(cfg.control_period_s / dt))
        steps = max(per, round(cfg.horizon_s / dt))
        end = np.asarray(u.end_m, dtype=float)
        remaining = np.maximum(req.remaining_bits.astype(float), 0.0)
        z_c = collection_altitude_m(req)
        state = req.start
        jerks: list[np.ndarray] = []
        t = req.t0_s
        ch = req.channel
        pending = [i for i in range(len(m.nodes)) if remaining[i] > 0]
        now_nodes = req.node_positions_m(np.array([t]))[0]
        order = list(tour(req, pending, state.position_m, t, now_nodes))
        status, detail = SolveStatus.FEASIBLE, ""
        (x0, y0), (x1, y1) = u.geofence_m
        while True:
            left = [i for i in order if remaining[i] > 0]
            if left:
                target = req.node_positions_m(np.array([t]))[0, left[0]].copy()
                target[2] = z_c
            else:
                target = end
            d = float(np.linalg.norm(target - state.position_m))
            if not left and d < cfg.dock_distance_m and np.linalg.norm(state.velocity_m_s) < 1.5:
                jerks.extend(dock(state, end, cfg.dock_slots, dt))
                break
            if (t - req.t0_s) > cfg.max_duration_s:
                status, detail = SolveStatus.FAILED, f"no arrival within {cfg.max_duration_s:.0f} s"
                break
            cands = window(state.acceleration_m_s2, cfg, u.max_accel_m_s2)
            pos, vel, jerk = self._rollouts(state, cands, dt, steps)  # (C, 3, H) planes
            top_speed = np.sqrt(np.max(vel[:, 0] ** 2 + vel[:, 1] ** 2 + vel[:, 2] ** 2, axis=1))  # (C,)
            lo, hi = pos.min(axis=2), pos.max(axis=2)  # (C, 3) each
            ok = top_speed <= u.max_speed_m_s
            ok &= (lo[:, 2] >= u.min_alt_m) & (hi[:, 2] <= u.max_alt_m)
            ok &= (lo[:, 0] >= x0) & (hi[:, 0] <= x1)
            ok &= (lo[:, 1] >= y0) & (hi[:, 1] <= y1)
            # the clearance and the score only of the candidates still in: the best is the same
            keep = np.flatnonzero(ok)
            near = _near(m.obstacles, lo[keep], hi[keep], m.planner.safe_distance_m + cfg.clearance_margin_m)
            if near and keep.size:
                p = pos[keep]
                clear = clearance_xyz_m(p[:, 0], p[:, 1], p[:, 2], near, m.planner.safe_distance_m)
                keep = keep[clear.min(axis=1) >= cfg.clearance_margin_m]
            if keep.size:
                best = int(keep[np.argmax(self._score(req, pos[keep], vel[keep], jerk[keep], target, d, t, left))])
            else:  # nothing is safe over the whole horizon: the candidate that stays clearest longest
                clear = (
                    clearance_xyz_m(pos[:, 0], pos[:, 1], pos[:, 2], m.obstacles, m.planner.safe_distance_m)
                    if m.obstacles
                    else np.full((len(cands), steps), np.inf)
                )
                margin = np.minimum(clear.min(axis=1), u.max_speed_m_s - top_speed)
                best = int(np.argmax(margin))
            seg = np.tile(jerk[best], (per, 1))
            traj = rollout(state, seg, dt)
            if left:
                tt = t + dt * np.arange(1, per + 1)
                nodes, jam = req.node_positions_m(tt), req.jammer_positions_m(tt)
                for i in left:
                    r = radio.expected_rate_bps(
                        ch, traj.position_m[1:], nodes[:, i, :], req.node_power_w[i], jam, req.jammer_power_w
                    )
                    remaining[i] = max(0.0, remaining[i] - float(np.sum(radio.counted_bits(ch, r))))
            jerks.extend(seg)
            state = traj.state(per)
            t += per * dt
        traj = rollout(req.start, np.array(jerks), dt)
        bits = expected_bits(req, traj)
        return Plan(
            planner=self.name,
            status=status,
            trajectory=traj,
            t0_s=req.t0_s,
            expected_bits=bits,
            required_bits=np.maximum(req.remaining_bits, 0.0),
            initial_path_m=traj.position_m[:: max(1, per)],
            iterations=len(jerks) // per,
            solve_time_s=time.perf_counter() - t_start,
            lower_bound_s=remaining_lower_bound_s(req),
            paper_slots=traj.slots,
            detail=detail,
        )

    def _score(
        self,
        req: PlanRequest,
        pos: np.ndarray,
        vel: np.ndarray,
        jerk: np.ndarray,
        target: np.ndarray,
        d: float,
        t: float,
        left: list[int],
    ) -> np.ndarray:
        """The heuristic g (module doc) of candidates with positions and velocities ``pos``, ``vel`` (C, 3, H)
        ENU planes and jerks (C, 3), toward ``target`` (3,) m at distance ``d`` m from the period's start at
        mission time ``t`` s; the rate term toward ``left[0]`` while data is left. Returns (C,)."""
        cfg, u, ch = self.cfg, self.mission.uav, req.channel
        # the velocity field that brings the UAV to the target and stops it there
        to = target[None, :, None] - pos
        dist = np.sqrt(to[:, 0] ** 2 + to[:, 1] ** 2 + to[:, 2] ** 2)[:, None, :]  # (C, 1, H)
        mag = np.minimum(u.max_speed_m_s, np.sqrt(2 * cfg.stop_accel_fraction * u.max_accel_m_s2 * dist))
        v_des = to / np.maximum(dist, 1e-6) * np.minimum(mag, 1.0 * dist)
        err = vel - v_des
        err2 = err[:, 0] ** 2 + err[:, 1] ** 2 + err[:, 2] ** 2  # (C, H)
        score = -cfg.velocity_weight * np.mean(err2, axis=1) / u.max_speed_m_s**2
        score -= cfg.control_weight * np.sum(jerk**2, axis=1) / cfg.max_jerk_m_s3**2
        score -= cfg.progress_weight * dist[:, 0, -1] / max(d, 1.0)
        if left:
            # every candidate shares the horizon's times: the predictions once per time, not per candidate
            times = t + self.mission.planner.slot_s * np.arange(1, pos.shape[2] + 1)
            i = left[0]
            node, jam = req.node_positions_m(times)[:, i, :], req.jammer_positions_m(times)  # (H, 3), (H, J, 3)
            points = np.ascontiguousarray(pos.transpose(0, 2, 1))  # (C, H, 3)
            r = radio.expected_rate_bps(ch, points, node, req.node_power_w[i], jam, req.jammer_power_w)
            r = np.where(r >= ch.min_rate_bps, r / ch.min_rate_bps, 0.0)
            score += cfg.rate_weight * np.mean(r, axis=1) / 10.0
        return score

    def replan(self, req: PlanRequest, previous: Plan) -> Plan:
        return self.plan(req)
