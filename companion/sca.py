"""Successive convex approximation of the minimum-time collection problem (§3.3).

One convex subproblem, built once per shape with CasADi parameters and re-solved
with new values (Algorithm 3). Decision variables on a grid of control
intervals of ``interval_slots`` slots each: the state [p, v, a] at every
interval boundary and a constant jerk per interval (exact discretisation, eqs.
12–14). ``interval_slots = 1`` is the paper's grid.

Each subproblem, linearised at the previous iterate w_r (positions at the
*check points*: interval ends, and midpoints on coarse grids), is convex:

* speed and acceleration: |v|² ≤ v_max², |a|² ≤ a_max² (second-order cones;
  |a| is linear in time within an interval, so interval ends suffice);
* altitude band and geofence: bounds at the check points;
* obstacles: one half-space per (point, obstacle) chosen at w_r — the tangent
  of the inflated cylinder (a convex restriction of constraint 66), or the
  overflight floor z ≥ h + d_safe where the reference is already above it;
* data (eqs. 48–58): rate ≥ r̃(w) = f(S_r, I_r) + f_S (S(w) − S_r) + f_I (Ĩ(w) − I_r)
  with S(w) = d_n^α (convex), Ĩ(w) ≥ I(w) from the tangent lower bound of the
  squared jammer distance (convex), and f(S, I) = (B/N) log2(1 + 1/(S I))
  convex, so its tangent is a global lower bound: r̃ ≤ r everywhere and r̃ = r
  at w_r. Check points whose reference clears r_min form the set where the
  indicator is 1 (the paper's κ = 1); they must keep r̃ ≥ r_min, and their
  r̃·weight must sum to the remaining data (minus a penalised slack).

Every feasible point of a subproblem is therefore feasible for the original
problem at the check points, and the slack measures how far it is from
collecting the data.
"""

from __future__ import annotations

import logging
import os
import math
import time
from dataclasses import dataclass
from enum import Enum

import casadi as ca
import numpy as np

from companion import radio
from companion.kinematics import KinematicState, transition
from companion.mission import Mission
from companion.radio import Channel

log = logging.getLogger(__name__)


class SolveStatus(Enum):
    OPTIMAL = "optimal"
    FEASIBLE = "feasible"
    FALLBACK = "fallback"
    FAILED = "failed"


@dataclass(frozen=True)
class ScaConfig:
    """SCA settings. Margins tighten the subproblem so that the plan checked on
    the fine slot grid still meets the true limits between check points."""

    interval_slots: int = 1
    midpoints: bool = False
    max_iterations: int = 15
    tolerance: float = 1e-3
    trust_region_m: float = 120.0
    speed_margin_m_s: float = 0.0
    obstacle_margin_m: float = 0.2
    rate_margin: float = 0.02
    data_margin: float = 0.005
    accel_weight: float = 1.0
    jerk_weight: float = 0.01
    speed_weight: float = 0.0
    slack_weight: float = 1e4
    ipopt_max_iter: int = 200
    ipopt_tol: float = 1e-6


@dataclass(frozen=True)
class Subproblem:
    """Values for one convex subproblem (all arrays in ENU metres).

    ref_m: (P, 3) reference positions at the check points. node_m: (P, N, 3),
    jammer_m: (P, J, 3) predicted positions at the check points' times.
    remaining_bits: (N,). active: number of active intervals (≤ the built size).
    """

    start: KinematicState
    end_m: np.ndarray
    active: int
    ref_m: np.ndarray
    node_m: np.ndarray
    jammer_m: np.ndarray
    node_power_w: np.ndarray
    jammer_power_w: np.ndarray
    remaining_bits: np.ndarray


@dataclass(frozen=True)
class SubSolution:
    ok: bool
    status: str
    iterations: int
    solve_time_s: float
    x: np.ndarray  # raw solution vector (for warm starts)
    lam_g: np.ndarray
    lam_x: np.ndarray
    states: np.ndarray  # (n + 1, 9) p, v, a at interval boundaries
    jerks: np.ndarray  # (n, 3)
    slack: np.ndarray  # (N,) fraction of each node's remaining data not covered
    objective: float


class ConvexSubproblem:
    """The parametric convex subproblem, built once for a shape.

    Shape: ``intervals`` control intervals of ``config.interval_slots`` slots,
    N nodes, J jammers, the mission's M obstacles. Building happens in the
    constructor (pure computation, no I/O); :meth:`solve` sets values and solves.
    """

    def __init__(self, mission: Mission, intervals: int, config: ScaConfig) -> None:
        self.mission = mission
        self.config = config
        self.n = int(intervals)
        self.channel = Channel.from_mission(mission)
        self.h_s = config.interval_slots * mission.planner.slot_s
        self.n_nodes = len(mission.nodes)
        self.n_jam = len(mission.jammers)
        self.n_obs = len(mission.obstacles)
        self.points_per_interval = 2 if config.midpoints else 1
        self.p = self.n * self.points_per_interval
        t0 = time.perf_counter()
        self._build()
        self.build_time_s = time.perf_counter() - t0

    # ----------------------------------------------------------------- layout
    def point_times_s(self) -> np.ndarray:
        """Times of the check points from the plan start, (P,) s."""
        k = np.arange(self.n)
        if self.config.midpoints:
            return np.stack([(k + 0.5) * self.h_s, (k + 1.0) * self.h_s], axis=1).ravel()
        return (k + 1.0) * self.h_s

    def point_weights_s(self) -> np.ndarray:
        """Quadrature weight (s) of each check point for the data sum."""
        return np.full(self.p, self.h_s / self.points_per_interval)

    def _build(self) -> None:
        cfg, n, nn, nj, nm, p = self.config, self.n, self.n_nodes, self.n_jam, self.n_obs, self.p
        ch = self.channel
        alpha = ch.path_loss_exponent
        X = ca.SX.sym("X", 9, n + 1)
        U = ca.SX.sym("U", 3, n)
        slack = ca.SX.sym("slack", nn)
        # parameters
        ref = ca.SX.sym("ref", 3, p)
        node = ca.SX.sym("node", 3 * nn, p)
        jam = ca.SX.sym("jam", 3 * max(nj, 1), p)
        ratio = ca.SX.sym("ratio", max(nn * nj, 1))  # p_j / p_n
        noise = ca.SX.sym("noise", nn)  # σ² / (p_n β)
        mask = ca.SX.sym("mask", nn, p)  # 1 where the indicator is 1
        wmask = ca.SX.sym("wmask", nn, p)  # mask × weight / (remaining bits) [1/bit·s]
        rho2 = ca.SX.sym("rho2", p)  # squared trust radius for data points
        tmask = ca.SX.sym("tmask", p)
        half = ca.SX.sym("half", 4 * max(nm, 1), p)  # obstacle half-spaces ax, ay, az, b
        q_scale = ca.SX.sym("q_scale", nn)  # 1 where the node still needs data
        a_mat, b_vec = transition(self.h_s)
        A = ca.DM(np.kron(a_mat, np.eye(3)))  # state order [p(3), v(3), a(3)]
        B = ca.DM(np.kron(b_vec[:, None], np.eye(3)))
        g, lbg, ubg = [], [], []
        self._g_kinds: list[tuple[str, int, int]] = []

        def add(kind: str, expr: ca.SX, lo: np.ndarray | float, hi: np.ndarray | float) -> None:
            size = expr.numel()
            start = sum(s for _, _, s in self._g_kinds)
            self._g_kinds.append((kind, start, size))
            g.append(ca.vec(expr))
            lbg.append(np.broadcast_to(np.asarray(lo, dtype=float), (size,)))
            ubg.append(np.broadcast_to(np.asarray(hi, dtype=float), (size,)))

        add("dynamics", X[:, 1:] - (A @ X[:, :-1] + B @ U), 0.0, 0.0)
        # check points
        pts, vels = [], []
        for k in range(n):
            pk, vk, ak, uk = X[0:3, k], X[3:6, k], X[6:9, k], U[:, k]
            if cfg.midpoints:
                tau = 0.5 * self.h_s
                pts.append(pk + vk * tau + ak * tau**2 / 2 + uk * tau**3 / 6)
                vels.append(vk + ak * tau + uk * tau**2 / 2)
            pts.append(X[0:3, k + 1])
            vels.append(X[3:6, k + 1])
        W = ca.horzcat(*pts)  # 3 × P
        V = ca.horzcat(*vels)
        u = self.mission.uav
        vmax = u.max_speed_m_s - cfg.speed_margin_m_s
        add("speed", ca.sum1(V**2), -np.inf, vmax**2)
        add("accel", ca.sum1(X[6:9, 1:] ** 2), -np.inf, u.max_accel_m_s2**2)
        if cfg.midpoints:
            mid = W[:, 0::2]
            (x0, y0), (x1, y1) = u.geofence_m
            add("mid_box", mid, np.array([x0, y0, u.min_alt_m] * n), np.array([x1, y1, u.max_alt_m] * n))
        if nm:
            rows = []
            for m in range(nm):
                hs = half[4 * m : 4 * m + 4, :]
                rows.append(hs[0, :] * W[0, :] + hs[1, :] * W[1, :] + hs[2, :] * W[2, :] - hs[3, :])
            add("obstacles", ca.vertcat(*rows), 0.0, np.inf)
        # data: rate lower bound at every point for every node
        rate_rows, data_rows, final_rows = [], [], []
        D = ca.SX.sym("D", nn, p)
        dW = W - ref
        add("trust", tmask.T * (ca.sum1(dW**2) - rho2.T), -np.inf, 0.0)
        for i in range(nn):
            wn = node[3 * i : 3 * i + 3, :]
            s_true = ca.sum1((W - wn) ** 2) ** (alpha / 2)
            s_ref = ca.sum1((ref - wn) ** 2) ** (alpha / 2)
            i_ref = noise[i] * ca.DM.ones(1, p)
            i_up = noise[i] * ca.DM.ones(1, p)
            for j in range(nj):
                wj = jam[3 * j : 3 * j + 3, :]
                l_ref = ca.sum1((ref - wj) ** 2)
                l_lin = l_ref + 2 * ca.sum1((ref - wj) * dW)  # ≤ |w − wj|²
                l_lin = ca.fmax(l_lin, 1e-3 * l_ref)  # only binds off the trust region
                r = ratio[i * nj + j]
                i_ref = i_ref + r * l_ref ** (-alpha / 2)
                i_up = i_up + r * l_lin ** (-alpha / 2)
            s_sym, i_sym = ca.SX.sym("s"), ca.SX.sym("i")
            f = radio.rate_from_terms(ch, s_sym, i_sym, log2=lambda x: ca.log(x) / radio.LN2)
            fs, fi = ca.gradient(f, s_sym), ca.gradient(f, i_sym)
            ffun = ca.Function("f", [s_sym, i_sym], [f, fs, fi])
            f_r, fs_r, fi_r = ffun(s_ref, i_ref)
            r_lb = f_r + fs_r * (s_true - s_ref) + fi_r * (i_up - i_ref)
            rmin = ch.min_rate_bps * (1.0 + cfg.rate_margin)
            rate_rows.append(mask[i, :] * (r_lb - rmin) / ch.min_rate_bps)
            # cumulative collected fraction D (banded, instead of one dense row):
            # D_c ≤ D_{c-1} + weight·r̃_c, and D_P + slack ≥ required
            d_prev = ca.horzcat(ca.DM.zeros(1, 1), D[i, :-1])
            data_rows.append(ca.vec(d_prev + wmask[i, :] * r_lb - D[i, :]))
            final_rows.append(D[i, -1] + slack[i] - q_scale[i] * (1.0 + cfg.data_margin))
        add("rate", ca.vertcat(*rate_rows), 0.0, np.inf)
        add("data", ca.vertcat(*data_rows), 0.0, np.inf)
        add("data_final", ca.vertcat(*final_rows), 0.0, np.inf)
        # objective: the paper's g(J) = c1 VᵀV + c2 AᵀA + c3 JᵀJ, plus the slack
        h = self.h_s
        obj = (
            cfg.accel_weight * ca.sumsqr(X[6:9, :]) * h
            + cfg.jerk_weight * ca.sumsqr(U) * h
            + cfg.speed_weight * ca.sumsqr(X[3:6, :]) * h
            + cfg.slack_weight * ca.sum1(slack)
        )
        self._x_shape = (X.numel(), U.numel(), nn)
        xv = ca.vertcat(ca.vec(X), ca.vec(U), slack, ca.vec(D))
        pv = ca.vertcat(ca.vec(ref), ca.vec(node), ca.vec(jam), ratio, noise, ca.vec(mask), ca.vec(wmask),
                        rho2, tmask, ca.vec(half), q_scale)  # fmt: skip
        self._p_parts = [ref.shape, node.shape, jam.shape, ratio.shape, noise.shape, mask.shape, wmask.shape,
                         rho2.shape, tmask.shape, half.shape, q_scale.shape]  # fmt: skip
        nlp = {"x": xv, "p": pv, "f": obj, "g": ca.vertcat(*g)}
        opts = {
            "ipopt.print_level": int(__import__("os").environ.get("CORRIDOR_IPOPT_PRINT", "0")),
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.max_iter": cfg.ipopt_max_iter,
            "ipopt.tol": cfg.ipopt_tol,
            "ipopt.acceptable_tol": 1e-4,
            "ipopt.mu_strategy": os.environ.get("CORRIDOR_MU", "adaptive"),
            **({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": float(os.environ["CORRIDOR_MUINIT"]), "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6} if os.environ.get("CORRIDOR_MUINIT") else {}),
            "ipopt.linear_solver": "mumps",
            **({"ipopt.print_timing_statistics": "yes"} if __import__("os").environ.get("CORRIDOR_IPOPT_PRINT") else {}),
        }
        self.solver = ca.nlpsol("sca", "ipopt", nlp, opts)
        self.lbg = np.concatenate(lbg)
        self.ubg = np.concatenate(ubg)
        self.n_x = xv.numel()

    # ------------------------------------------------------------------ solve
    def _params(self, sp: Subproblem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cfg, ch, m = self.config, self.channel, self.mission
        nn, nj, nm, p = self.n_nodes, self.n_jam, self.n_obs, self.p
        ref = sp.ref_m
        times = self.point_times_s()
        active_pts = times <= sp.active * self.h_s + 1e-9
        # reference rates decide the indicator set
        mask = np.zeros((nn, p))
        for i in range(nn):
            if sp.remaining_bits[i] <= 0.0:
                continue
            rate = radio.expected_rate_bps(ch, ref, sp.node_m[:, i, :], sp.node_power_w[i], sp.jammer_m,
                                           sp.jammer_power_w)  # fmt: skip
            mask[i] = (rate >= ch.min_rate_bps * (1.0 + 2.0 * cfg.rate_margin)) & active_pts
        if nj:
            d_jam = np.min(np.linalg.norm(ref[:, None, :] - sp.jammer_m, axis=2), axis=1)
        else:
            d_jam = np.full(p, np.inf)
        rho = np.minimum(cfg.trust_region_m, 0.45 * d_jam)
        tmask = (mask.sum(axis=0) > 0).astype(float)
        wmask = mask * self.point_weights_s()[None, :] / np.maximum(sp.remaining_bits, 1.0)[:, None]
        q_scale = (sp.remaining_bits > 0.0).astype(float)
        ratio = np.zeros(max(nn * nj, 1))
        for i in range(nn):
            for j in range(nj):
                ratio[i * nj + j] = sp.jammer_power_w[j] / sp.node_power_w[i]
        noise = ch.noise_w / (sp.node_power_w * ch.beta)
        half = np.zeros((4 * max(nm, 1), p))
        safe = m.planner.safe_distance_m + cfg.obstacle_margin_m
        for k, ob in enumerate(m.obstacles):
            c = np.asarray(ob.center_m)
            dxy = ref[:, :2] - c
            dist = np.linalg.norm(dxy, axis=1)
            over = ref[:, 2] >= ob.height_m + m.planner.safe_distance_m + cfg.obstacle_margin_m
            horiz_ok = dist >= ob.radius_m + safe
            use_z = over & ~horiz_ok
            near = dist < ob.radius_m + safe + 2.0 * cfg.trust_region_m
            nrm = dxy / np.maximum(dist, 1e-6)[:, None]
            use_xy = near & ~use_z
            # n·(w − c) ≥ R + safe
            half[4 * k + 0] = np.where(use_xy, nrm[:, 0], 0.0)
            half[4 * k + 1] = np.where(use_xy, nrm[:, 1], 0.0)
            half[4 * k + 2] = np.where(use_z, 1.0, 0.0)
            half[4 * k + 3] = np.where(
                use_xy, nrm[:, 0] * c[0] + nrm[:, 1] * c[1] + ob.radius_m + safe,
                np.where(use_z, ob.height_m + safe, 0.0),
            )  # fmt: skip
        jam = sp.jammer_m.reshape(p, -1).T if nj else np.zeros((3, p))
        pv = np.concatenate([
            ref.T.ravel(order="F"), sp.node_m.reshape(p, -1).T.ravel(order="F"), jam.ravel(order="F"), ratio,
            noise, mask.ravel(order="F"), wmask.ravel(order="F"), rho**2, tmask, half.ravel(order="F"),
            q_scale,
        ])  # fmt: skip
        # bounds: initial state fixed; padding after `active` fixed at rest at the end
        n = self.n
        u = m.uav
        (x0, y0), (x1, y1) = u.geofence_m
        lbX = np.tile(np.array([x0, y0, u.min_alt_m] + [-u.max_speed_m_s] * 3 + [-u.max_accel_m_s2] * 3)[:, None],
                      (1, n + 1))  # fmt: skip
        ubX = np.tile(np.array([x1, y1, u.max_alt_m] + [u.max_speed_m_s] * 3 + [u.max_accel_m_s2] * 3)[:, None],
                      (1, n + 1))  # fmt: skip
        node_ref = ref[self.points_per_interval - 1 :: self.points_per_interval]  # (n, 3) at boundaries 1..n
        box = cfg.trust_region_m
        lbX[0:3, 1:] = np.maximum(lbX[0:3, 1:], node_ref.T - box)
        ubX[0:3, 1:] = np.minimum(ubX[0:3, 1:], node_ref.T + box)
        s0 = np.concatenate([sp.start.position_m, sp.start.velocity_m_s, sp.start.acceleration_m_s2])
        lbX[:, 0] = ubX[:, 0] = s0
        rest = np.concatenate([sp.end_m, np.zeros(6)])
        lbX[:, sp.active :] = rest[:, None]
        ubX[:, sp.active :] = rest[:, None]
        lbU = np.full((3, n), -np.inf)
        ubU = np.full((3, n), np.inf)
        lbU[:, sp.active :] = 0.0
        ubU[:, sp.active :] = 0.0
        lbx = np.concatenate([lbX.ravel(order="F"), lbU.ravel(order="F"), np.zeros(nn), np.full(nn * p, -np.inf)])
        ubx = np.concatenate([ubX.ravel(order="F"), ubU.ravel(order="F"), np.full(nn, np.inf), np.full(nn * p, np.inf)])
        return pv, lbx, ubx

    def solve(self, sp: Subproblem, x0: np.ndarray, lam_g0: np.ndarray | None = None,
              lam_x0: np.ndarray | None = None) -> SubSolution:  # fmt: skip
        pv, lbx, ubx = self._params(sp)
        x0 = np.clip(x0, lbx, ubx)
        args = {"x0": x0, "p": pv, "lbx": lbx, "ubx": ubx, "lbg": self.lbg, "ubg": self.ubg}
        if lam_g0 is not None and lam_x0 is not None:
            args["lam_g0"], args["lam_x0"] = lam_g0, lam_x0
        t0 = time.perf_counter()
        res = self.solver(**args)
        dt = time.perf_counter() - t0
        st = self.solver.stats()
        status = str(st.get("return_status", "unknown"))
        ok = bool(st.get("success", False)) or status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
        x = np.asarray(res["x"]).ravel()
        nxs, nus, nn = self._x_shape
        states = x[:nxs].reshape(self.n + 1, 9)
        jerks = x[nxs : nxs + nus].reshape(self.n, 3)
        slack = x[nxs + nus : nxs + nus + nn]
        return SubSolution(ok, status, int(st.get("iter_count", 0)), dt, x, np.asarray(res["lam_g"]).ravel(),
                           np.asarray(res["lam_x"]).ravel(), states, jerks, slack,
                           float(res["f"]))  # fmt: skip

    def guess(self, states: np.ndarray, jerks: np.ndarray) -> np.ndarray:
        """A raw variable vector from (n+1, 9) states and (n, 3) jerks."""
        return np.concatenate([states.ravel(), jerks.ravel(), np.zeros(self.n_nodes * (1 + self.p))])

    def check_point_positions(self, states: np.ndarray, jerks: np.ndarray) -> np.ndarray:
        """Positions (P, 3) at the check points of a solution."""
        pts = []
        tau = 0.5 * self.h_s
        for k in range(self.n):
            if self.config.midpoints:
                p, v, a = states[k, 0:3], states[k, 3:6], states[k, 6:9]
                pts.append(p + v * tau + a * tau**2 / 2 + jerks[k] * tau**3 / 6)
            pts.append(states[k + 1, 0:3])
        return np.array(pts)


def intervals_for(duration_s: float, mission: Mission, config: ScaConfig) -> int:
    return max(1, math.ceil(duration_s / (config.interval_slots * mission.planner.slot_s) - 1e-9))
