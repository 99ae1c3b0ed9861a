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
* altitude band and geofence: bounds at the check points (tightened on coarse grids by what a trajectory
  can bulge between them);
* obstacles: one half-space per (point, obstacle) chosen at w_r — the tangent
  of the inflated cylinder (a convex restriction of constraint 66), or the
  overflight floor z ≥ h + d_safe where the reference is already above it
  (the paper's big-M disjunction, 69–77, resolved at the reference);
* data (eqs. 48–58): rate ≥ r̃(w) = f(S_r, I_r) + f_S (S(w) − S_r) + f_I (Ĩ(w) − I_r)
  with S(w) = d_n^α (convex), Ĩ(w) ≥ I(w) from the tangent lower bound of the
  squared jammer distance (convex), and f(S, I) = (B/N) log2(1 + 1/(S I))
  convex, so its tangent is a global lower bound: r̃ ≤ r and r̃ = r at w_r.
  Check points whose reference clears r_min form the set where the indicator
  is 1 (the paper's κ = 1, fixed at the reference instead of relaxed); they
  should keep r̃ ≥ r_min, and their r̃·weight must sum to the remaining data.

The r_min rows and the data row are elastic (penalised slacks) and the step is
regularised by a proximal term instead of a hard trust region, so that every
subproblem is solvable whenever the horizon is kinematically long enough; a
result counts only after the independent check on the slot grid with the true
model (:mod:`companion.planning.safety`, :func:`companion.plan.expected_bits`).
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from companion.model import radio
from companion.model.kinematics import KinematicState, transition
from companion.model.mission import Mission
from companion.model.radio import Channel
from companion.planning import uncertainty

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ScaConfig:
    """SCA settings. Margins tighten the subproblem so that the plan checked on
    the fine slot grid still meets the true limits between check points."""

    interval_slots: int = 1
    midpoints: bool = False
    max_iterations: int = 15
    tolerance: float = 1e-3
    proximal_weight: float = 1e-5
    elastic_weight: float = 10.0
    obstacle_range_m: float = 300.0
    speed_margin_m_s: float = 0.0
    obstacle_margin_m: float = 0.2
    altitude_margin_m: float = 0.0
    fence_margin_m: float = 0.0
    rate_margin: float = 0.02
    data_margin: float = 0.005
    accel_weight: float = 1.0
    jerk_weight: float = 0.01
    speed_weight: float = 0.0
    slack_weight: float = 1e4
    solver_max_iter: int = 50
    #: IPOPT converged in ≤ 45 iterations where it converged at all: 38 of the 58 IPOPT solves in the cold plans of
    #: the six hand-made missions and 61 random ones (2026-12-24); the other 20 ran to this limit and failed
    fallback_max_iter: int = 80
    #: IPOPT's cap where it can only improve a plan the search holds already (:data:`IPOPT_IMPROVE`): none of the
    #: converged solves above took more than 45 iterations, so the 30 more of ``fallback_max_iter`` were spent on
    #: failing ones (the reference mission's direct seed: 80 iterations, 0.19 s, then no plan)
    improve_max_iter: int = 50
    solver_tol: float = 1e-4


#: The IPOPT of a try that can only improve a plan in hand: its own solver, capped at ``improve_max_iter``.
IPOPT_IMPROVE = "ipopt:improve"


@dataclass(frozen=True)
class Subproblem:
    """Values for one convex subproblem (all arrays in ENU metres).

    ref_m: (P, 3) reference positions at the check points. node_m: (P, N, 3),
    jammer_m: (P, J, 3) predicted positions at the check points' times.
    remaining_bits: (N,). active: number of active intervals (≤ the built size).
    node_shift_m: (P, N), jammer_shift_m: (P, J) worst-case horizontal shifts
    (m) of the predictions at the check points (see
    :mod:`companion.planning.uncertainty`); None for exact positions.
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
    node_shift_m: np.ndarray | None = None
    jammer_shift_m: np.ndarray | None = None


@dataclass(frozen=True)
class SubSolution:
    ok: bool
    status: str
    iterations: int
    solve_time_s: float
    x: np.ndarray  # raw solution vector (for warm starts)
    states: np.ndarray  # (n + 1, 9) p, v, a at interval boundaries
    jerks: np.ndarray  # (n, 3)
    slack: np.ndarray  # (N,) fraction of each node's remaining data not covered
    objective: float
    #: the solver gave up on this iterate and the check passed it (see :func:`companion.planning.sca.iteration.run`)
    verified_iterate: bool = False


class ConvexSubproblem:
    """The parametric convex subproblem, built once for a shape.

    Shape: ``intervals`` control intervals of ``config.interval_slots`` slots,
    N nodes, J jammers, the mission's M obstacles. It is written stage by stage
    (state [p, v, a, D, s] at each boundary, control [jerk, c] per interval) so
    that a structure-exploiting interior-point solver (fatrop) sees an optimal
    control problem; IPOPT solves the same problem where fatrop is missing.
    D is the cumulative fraction of each node's remaining data, c what an
    interval adds, s the per-node slack, carried as a constant state.

    Intervals after ``Subproblem.active`` are frozen (their dynamics become
    x' = x), so one build serves every horizon up to its size.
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
        """Times of the check points from the plan start, (P,) s.

        Order: for each interval k, its midpoint (if used), then its end.
        """
        k = np.arange(self.n)
        if self.config.midpoints:
            return np.stack([(k + 0.5) * self.h_s, (k + 1.0) * self.h_s], axis=1).ravel()
        return (k + 1.0) * self.h_s

    def point_weights_s(self) -> np.ndarray:
        """Quadrature weight (s) of each check point for the data sum."""
        return np.full(self.p, self.h_s / self.points_per_interval)

    def _point_function(self) -> ca.Function:
        """Rows for one check point, as a CasADi Function (see module doc)."""
        ch = self.channel
        nn, nj, nm = self.n_nodes, self.n_jam, self.n_obs
        alpha = ch.path_loss_exponent
        w, v, ref = ca.SX.sym("w", 3), ca.SX.sym("v", 3), ca.SX.sym("ref", 3)
        nodes, jams = ca.SX.sym("nodes", 3 * nn), ca.SX.sym("jams", 3 * nj)
        ratio, noise = ca.SX.sym("ratio", nn * nj), ca.SX.sym("noise", nn)
        mask, half = ca.SX.sym("mask", nn), ca.SX.sym("half", 4 * nm)
        thr = ca.SX.sym("thr", nn)  # (1 + rate margin) · the uncertainty scale, per node
        elastic = ca.SX.sym("e")
        dw = w - ref
        s_sym, i_sym = ca.SX.sym("s"), ca.SX.sym("i")
        f = radio.rate_from_terms(ch, s_sym, i_sym, log2=lambda x: ca.log(x) / radio.LN2)
        ffun = ca.Function("f", [s_sym, i_sym], [f, ca.gradient(f, s_sym), ca.gradient(f, i_sym)])
        rate_rows, r_lbs = [], []
        for i in range(nn):
            wn = nodes[3 * i : 3 * i + 3]
            s_true = ca.sumsqr(w - wn) ** (alpha / 2)
            s_ref = ca.sumsqr(ref - wn) ** (alpha / 2)
            i_ref, i_up = noise[i], noise[i]
            for j in range(nj):
                wj = jams[3 * j : 3 * j + 3]
                l_ref = ca.sumsqr(ref - wj)
                l_lin = ca.fmax(l_ref + 2 * ca.dot(ref - wj, dw), 1e-3 * l_ref)  # ≤ |w − wj|²
                i_ref = i_ref + ratio[i * nj + j] * l_ref ** (-alpha / 2)
                i_up = i_up + ratio[i * nj + j] * l_lin ** (-alpha / 2)
            f_r, fs_r, fi_r = ffun(s_ref, i_ref)
            r_lb = f_r + fs_r * (s_true - s_ref) + fi_r * (i_up - i_ref)
            rate_rows.append(mask[i] * (r_lb / ch.min_rate_bps - thr[i]) + elastic)
            r_lbs.append(mask[i] * r_lb)
        obs = [
            half[4 * m] * w[0] + half[4 * m + 1] * w[1] + half[4 * m + 2] * w[2] - half[4 * m + 3] for m in range(nm)
        ]
        outs = [
            ca.sumsqr(v),
            ca.vertcat(*obs) if obs else ca.SX(0, 1),
            ca.sumsqr(dw),
            ca.vertcat(*rate_rows) if nn else ca.SX(0, 1),
            ca.vertcat(*r_lbs),
        ]
        return ca.Function("point", [w, v, ref, nodes, jams, ratio, noise, mask, half, thr, elastic], outs)

    def _build(self) -> None:
        """The subproblem as one SX NLP, variables and constraints stage by stage.

        Built directly in SX (no Opti/MX graph to expand): about half the time of the Opti build.
        Per stage the order fatrop's structure detection wants: the variables
        x_k then u_k; the gap-closing constraint x_{k+1} − F(x_k, u_k) = 0
        first, then the stage's path constraints.
        """
        cfg, n, nn, nj, nm, p_ = self.config, self.n, self.n_nodes, self.n_jam, self.n_obs, self.p
        u = self.mission.uav
        point = self._point_function()
        nx, nu = 9 + 2 * nn, 3 + nn + self.points_per_interval
        ppi = self.points_per_interval
        self.nx, self.nu = nx, nu
        X = [ca.SX.sym(f"x{k}", nx) for k in range(n + 1)]
        U = [ca.SX.sym(f"u{k}", nu) for k in range(n)]
        shapes = {
            "ref": (3, p_),
            "nodes": (3 * nn, p_),
            "jams": (3 * nj, p_),
            "ratio": (nn * nj, 1),
            "noise": (nn, 1),
            "mask": (nn, p_),
            "thr": (nn, p_),
            "wmask": (nn, p_),
            "half": (4 * nm, p_),
            "shift": (3, p_),
            "sigma": (1, n),
            "start": (9, 1),
            "end": (3, 1),
            "q": (nn, 1),
        }
        par = {k: ca.SX.sym(k, *s) for k, s in shapes.items()}
        self._par_shapes = shapes
        a_mat, b_vec = transition(self.h_s)
        A = ca.DM(np.kron(a_mat, np.eye(3)))
        B = ca.DM(np.kron(b_vec[:, None], np.eye(3)))
        vmax2 = (u.max_speed_m_s - cfg.speed_margin_m_s) ** 2
        (x0, y0), (x1, y1) = u.geofence_m
        zlo, zhi = u.min_alt_m + cfg.altitude_margin_m, u.max_alt_m - cfg.altitude_margin_m
        fm = cfg.fence_margin_m
        box_lo, box_hi = [x0 + fm, y0 + fm, zlo], [x1 - fm, y1 - fm, zhi]
        self.box_lo_m, self.box_hi_m = np.array(box_lo), np.array(box_hi)  # what the positions are held in
        tau = 0.5 * self.h_s
        h = self.h_s
        g: list[ca.SX] = []
        lbg: list[float] = []
        ubg: list[float] = []
        equality: list[bool] = []
        obj = ca.SX(0)
        inf = math.inf

        def con(expr: ca.SX, lo: float | list[float], hi: float | list[float], eq: bool = False) -> None:
            size = expr.numel()
            if size == 0:
                return
            g.append(expr)
            lbg.extend(lo if isinstance(lo, list) else [lo] * size)
            ubg.extend(hi if isinstance(hi, list) else [hi] * size)
            equality.extend([eq] * size)

        def rows(c: int, w: ca.SX, v: ca.SX, e: ca.SX | float) -> ca.SX:
            """Constraints of check point c; returns its masked rate bounds (nn,)."""
            nonlocal obj
            spd, obs, prox, rate, r_lb = point(
                w,
                v,
                par["ref"][:, c],
                par["nodes"][:, c],
                par["jams"][:, c],
                par["ratio"],
                par["noise"],
                par["mask"][:, c],
                par["half"][:, c],
                par["thr"][:, c],
                e,
            )
            con(spd, -inf, vmax2)
            con(obs, 0.0, inf)
            con(rate, 0.0, inf)
            obj = obj + cfg.proximal_weight * prox
            return r_lb

        for k in range(n + 1):
            x = X[k]
            p, v, a = x[0:3], x[3:6], x[6:9]
            dsum, slack = x[9 : 9 + nn], x[9 + nn : 9 + 2 * nn]
            if k < n:
                jerk, collect, elastic = U[k][0:3], U[k][3 : 3 + nn], U[k][3 + nn :]
                sig = par["sigma"][0, k]
                nxt_pva = x[0:9] + sig * (ca.mtimes(A, x[0:9]) + ca.mtimes(B, jerk) - x[0:9])
                con(X[k + 1] - ca.vertcat(nxt_pva, dsum + collect, slack), 0.0, 0.0, True)
                obj = (
                    obj
                    + (
                        cfg.accel_weight * ca.sumsqr(a)
                        + cfg.jerk_weight * ca.sumsqr(jerk)
                        + cfg.speed_weight * ca.sumsqr(v)
                    )
                    * h
                )
            booked = ca.SX.zeros(nn, 1)  # data of this boundary point and the next midpoint
            if k == 0:
                con(x[0:9] - par["start"], 0.0, 0.0, True)
                if nn:
                    con(dsum, 0.0, 0.0, True)
                    con(slack, 0.0, inf)
            else:
                c_end = (k - 1) * ppi + ppi - 1
                con(ca.sumsqr(a), -inf, u.max_accel_m_s2**2)
                if k < n:  # (the end point is pinned to end_m)
                    con(p - par["shift"][:, c_end], box_lo, box_hi)
                r_lb = rows(c_end, p, v, elastic[ppi - 1] if k < n else 0.0)
                if nn:
                    booked = par["wmask"][:, c_end] * r_lb
            if k < n:
                if cfg.midpoints:
                    c_mid = k * ppi
                    wm = p + v * tau + a * tau**2 / 2 + jerk * tau**3 / 6
                    vm = v + a * tau + jerk * tau**2 / 2
                    con(wm - par["shift"][:, c_mid], box_lo, box_hi)
                    r_mid = rows(c_mid, wm, vm, elastic[0])
                    if nn:
                        booked = booked + par["wmask"][:, c_mid] * r_mid
                if nn:
                    con(booked - collect, 0.0, inf)
                    con(collect, -1.0, inf)
                con(elastic, 0.0, inf)
                obj = obj + cfg.elastic_weight * ca.sum1(elastic)
            else:
                con(x[0:3] - par["end"], 0.0, 0.0, True)
                con(x[3:9], 0.0, 0.0, True)
                if nn:
                    con(dsum + booked + slack - par["q"] * (1.0 + cfg.data_margin), 0.0, inf)
                    obj = obj + cfg.slack_weight * ca.sum1(slack)
        stages = [s for k in range(n) for s in (X[k], U[k])] + [X[n]]
        self._nlp = {
            "x": ca.vertcat(*stages),
            "p": ca.vertcat(*[ca.vec(par[k]) for k in shapes]),
            "f": obj,
            "g": ca.vertcat(*g),
        }
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._equality = equality
        self._functions: dict[str, ca.Function] = {}
        self.solvers = [name for name in ("fatrop", "ipopt") if ca.has_nlpsol(name)]
        forced = os.environ.get("CORRIDOR_SOLVER")
        if forced:
            self.solvers = [forced]
        self._function(self.solvers[0])
        self.n_x = (n + 1) * nx + n * nu

    @property
    def nlp(self) -> dict[str, ca.SX]:
        """The subproblem as CasADi's NLP dict (x, p, f, g), stage by stage."""
        return self._nlp

    def solver_options(self, solver: str) -> dict:
        """The options :meth:`solve` creates ``solver`` (fatrop or IPOPT) with."""
        cfg = self.config
        opts: dict = {"print_time": False}
        if solver == "fatrop":
            opts.update(
                {
                    "structure_detection": "auto",
                    "equality": self._equality,
                    "fatrop.print_level": 0,
                    "fatrop.max_iter": cfg.solver_max_iter,
                    "fatrop.tol": cfg.solver_tol,
                }
            )
        else:
            opts.update(
                {
                    "ipopt.print_level": 0,
                    "ipopt.sb": "yes",
                    "ipopt.max_iter": cfg.improve_max_iter if solver == IPOPT_IMPROVE else cfg.fallback_max_iter,
                    "ipopt.tol": cfg.solver_tol,
                    "ipopt.mu_strategy": "adaptive",
                }
            )
        return opts

    def fallback(self, improve_only: bool = False) -> list[str]:
        """The solvers that take over where the first (fatrop) gives up: IPOPT, or with ``improve_only`` (a try that
        can only improve a plan in hand) IPOPT capped at ``improve_max_iter`` (:data:`IPOPT_IMPROVE`); none when
        only one solver is available."""
        if len(self.solvers) < 2:
            return []
        return [IPOPT_IMPROVE] if improve_only and self.solvers[1] == "ipopt" else self.solvers[1:]

    def has_solver(self, solver: str) -> bool:
        """Whether ``solver`` (of :attr:`solvers`, or :data:`IPOPT_IMPROVE`) is built."""
        return solver in self._functions

    def build_solver(self, solver: str) -> float:
        """Build ``solver`` now (it is otherwise built on its first solve); returns the seconds spent."""
        t0 = time.perf_counter()
        self._function(solver)
        return time.perf_counter() - t0

    def _function(self, solver: str) -> ca.Function:
        """The subproblem's NLP solver ``solver`` (built once): a plugin name, or :data:`IPOPT_IMPROVE`."""
        if solver not in self._functions:
            plugin = solver.split(":")[0]
            name = f"sca_{solver.replace(':', '_')}"
            self._functions[solver] = ca.nlpsol(name, plugin, self._nlp, self.solver_options(solver))
        return self._functions[solver]

    # ------------------------------------------------------------------ solve
    def _params(self, sp: Subproblem) -> dict[str, np.ndarray]:
        cfg, ch, m = self.config, self.channel, self.mission
        nn, nj, nm, p, n = self.n_nodes, self.n_jam, self.n_obs, self.p, self.n
        ref = sp.ref_m
        times = self.point_times_s()
        active_pts = times <= sp.active * self.h_s + 1e-9
        mask = np.zeros((nn, p))
        scale = np.ones((nn, p))  # r(nominal) / r(worst case) at the reference
        for i in range(nn):
            if sp.remaining_bits[i] <= 0.0:
                continue
            rate = radio.expected_rate_bps(
                ch, ref, sp.node_m[:, i, :], sp.node_power_w[i], sp.jammer_m, sp.jammer_power_w
            )
            if sp.node_shift_m is not None and sp.jammer_shift_m is not None:
                worst = uncertainty.worst_rate_bps(
                    ch,
                    ref,
                    sp.node_m[:, i, :],
                    sp.node_power_w[i],
                    sp.jammer_m,
                    sp.jammer_power_w,
                    sp.node_shift_m[:, i],
                    sp.jammer_shift_m,
                )
                scale[i] = rate / np.maximum(worst, 1e-12)
                rate = worst
            mask[i] = (rate >= ch.min_rate_bps * (1.0 + 2.0 * cfg.rate_margin)) & active_pts
        scale = np.where(mask > 0, scale, 1.0)
        wmask = mask * self.point_weights_s()[None, :] / np.maximum(sp.remaining_bits, 1.0)[:, None] / scale
        ratio = np.array([sp.jammer_power_w[j] / sp.node_power_w[i] for i in range(nn) for j in range(nj)])
        half = np.zeros((4 * nm, p))
        safe = m.planner.safe_distance_m + cfg.obstacle_margin_m
        for k, ob in enumerate(m.obstacles):
            c = np.asarray(ob.center_m)
            dxy = ref[:, :2] - c
            dist = np.linalg.norm(dxy, axis=1)
            over = ref[:, 2] >= ob.height_m + safe
            use_z = over & (dist < ob.radius_m + safe)
            near = dist < ob.radius_m + safe + cfg.obstacle_range_m
            use_xy = near & ~use_z
            nrm = dxy / np.maximum(dist, 1e-6)[:, None]
            half[4 * k + 0] = np.where(use_xy, nrm[:, 0], 0.0)
            half[4 * k + 1] = np.where(use_xy, nrm[:, 1], 0.0)
            half[4 * k + 2] = np.where(use_z, 1.0, 0.0)
            half[4 * k + 3] = np.where(use_xy, nrm @ c + ob.radius_m + safe, np.where(use_z, ob.height_m + safe, 0.0))
        sigma = (np.arange(n) < sp.active).astype(float)[None, :]
        return {
            "shift": self._box_shift(sp, times),
            "ref": ref.T,
            "nodes": sp.node_m.reshape(p, -1).T,
            "jams": sp.jammer_m.reshape(p, -1).T,
            "ratio": ratio,
            "noise": ch.noise_w / (sp.node_power_w * ch.beta),
            "mask": mask,
            "thr": (1.0 + cfg.rate_margin) * scale,
            "wmask": wmask,
            "half": half,
            "sigma": sigma,
            "start": np.concatenate([sp.start.position_m, sp.start.velocity_m_s, sp.start.acceleration_m_s2]),
            "end": sp.end_m,
            "q": (sp.remaining_bits > 0.0).astype(float),
        }

    def _box_shift(self, sp: Subproblem, times: np.ndarray) -> np.ndarray:
        """(3, P) m: how far each check point's box (``box_lo_m``..``box_hi_m``) is moved to hold the start or the
        end, where one of those lies in the margin between the box and the true fence or band.

        The margin keeps what a trajectory bulges between check points inside the true limits, but the start and
        the end are pinned: from rest on the altitude floor a jerk-limited climb is at most 0.1 m up by the first
        midpoint, and one that comes to rest on the floor is at most 0.1 m above it at the last midpoint, so a
        box a margin (0.25 m) up made every horizon infeasible. The first midpoint's box is moved to hold the
        start, and the last active midpoint's and every point's after it (frozen at the end) to hold the end;
        the box keeps its size.
        """

        def off(point_m: np.ndarray) -> np.ndarray:
            return np.minimum(point_m - self.box_lo_m, 0.0) + np.maximum(point_m - self.box_hi_m, 0.0)

        shift = np.zeros((3, self.p))
        shift[:, times <= 0.5 * self.h_s + 1e-9] = off(np.asarray(sp.start.position_m))[:, None]
        shift[:, times >= (sp.active - 0.5) * self.h_s - 1e-9] = off(np.asarray(sp.end_m))[:, None]
        return shift

    def solve(self, sp: Subproblem, x0: np.ndarray, solvers: Sequence[str] | None = None) -> SubSolution:
        """One convex solve from the raw guess ``x0`` (see :meth:`guess`).

        ``solvers`` (of :attr:`solvers`) in turn until one succeeds; by default all of them: fatrop, then IPOPT
        where fatrop gives up. A solution that is not ``ok`` still holds the last iterate (the caller may check it).
        """
        args = self.solver_inputs(sp, x0)
        n, nx, nu = self.n, self.nx, self.nu
        t0 = time.perf_counter()
        for solver in self.solvers if solvers is None else solvers:
            fn = self._function(solver)
            out = fn(**args)
            st = fn.stats()
            w = np.asarray(out["x"]).ravel()
            ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(w)))
            status = f"{solver}: {st.get('unified_return_status', st.get('return_status', 'unknown'))}"
            log.debug(
                "subproblem %s in %d iterations, %.3f s", status, st.get("iter_count", 0), time.perf_counter() - t0
            )
            if ok:
                break
        dt = time.perf_counter() - t0
        staged = w[: n * (nx + nu)].reshape(n, nx + nu)
        xs = np.vstack([staged[:, :nx], w[n * (nx + nu) :][None, :]])  # (n+1, nx)
        us = staged[:, nx:]  # (n, 3 + nn + points per interval)
        x = np.concatenate([xs.ravel(), us.ravel()])
        nn = self.n_nodes
        slack = xs[-1, 9 + nn : 9 + 2 * nn] if nn else np.zeros(0)
        objective = float(out["f"])
        return SubSolution(ok, status, int(st.get("iter_count", 0)), dt, x, xs[:, :9], us[:, :3], slack, objective)

    def solver_inputs(self, sp: Subproblem, x0: np.ndarray) -> dict[str, np.ndarray]:
        """The solver's inputs (x0, p, lbg, ubg) for the subproblem ``sp`` from the raw guess ``x0``."""
        pv = self._params(sp)
        n, nx, nu = self.n, self.nx, self.nu
        nxs = (n + 1) * nx
        xg, ug = x0[:nxs].reshape(n + 1, nx), x0[nxs:].reshape(n, nu)
        w0 = np.concatenate([np.hstack([xg[:n], ug]).ravel(), xg[n]])
        pvec = np.concatenate(
            [np.asarray(pv[k], dtype=float).reshape(self._par_shapes[k]).ravel(order="F") for k in self._par_shapes]
        )
        return {"x0": w0, "p": pvec, "lbg": self._lbg, "ubg": self._ubg}

    def guess(self, states: np.ndarray, jerks: np.ndarray) -> np.ndarray:
        """A raw variable vector from (n+1, 9) states and (n, 3) jerks."""
        nn = self.n_nodes
        xs = np.hstack([states, np.zeros((self.n + 1, 2 * nn))])
        us = np.hstack([jerks, np.zeros((self.n, nn + self.points_per_interval))])
        return np.concatenate([xs.ravel(), us.ravel()])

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


#: Built subproblems, shared by every planner of the process: a size comes from a
#: fixed geometric ladder, so which problem serves a horizon does not depend on
#: what was planned before (runs stay independent of their order).
LADDER_BASE, LADDER_RATIO = 6, 1.35
_BUILT: dict[tuple, ConvexSubproblem] = {}
#: Missions (what of a mission the build depends on: the key without the SCA settings and size) whose
#: builds are kept: a process that flies one mission after another (a campaign's worker) keeps the
#: last ones and frees the rest. A 5-node mission's ladder is gigabytes of SX graphs and solvers;
#: keeping every mission's once ran a worker out of memory.
KEEP_MISSIONS = 2


def ladder_size(intervals: int) -> int:
    """The smallest ladder size ≥ ``intervals``."""
    return ladder_sizes(intervals)[-1]


def ladder_sizes(up_to: int) -> list[int]:
    """Every ladder size up to the one serving ``up_to`` intervals."""
    out, k = [], 0
    while True:
        size = math.ceil(LADDER_BASE * LADDER_RATIO**k)
        out.append(size)
        if size >= up_to:
            return out
        k += 1


def subproblem(mission: Mission, intervals: int, config: ScaConfig) -> ConvexSubproblem:
    """The built subproblem of the ladder size for ``intervals`` (built once per process).

    Keyed by what the build depends on: limits, radio, the planner's grid and
    safety settings, obstacles, the numbers of nodes and jammers, the SCA
    settings — not positions, powers, motion, the tracker or the uncertainty
    margin, which are parameters.
    """
    key = _key(mission, intervals, config)
    shape, _, size = key
    if key not in _BUILT:
        kept = list(dict.fromkeys(k[0] for k in _BUILT))  # the shapes built, in the order first built
        if shape not in kept and len(kept) >= KEEP_MISSIONS:
            oldest = set(kept[: len(kept) - KEEP_MISSIONS + 1])
            for k in [k for k in _BUILT if k[0] in oldest]:
                del _BUILT[k]
            log.debug("dropped the built subproblems of %d earlier mission(s)", len(oldest))
        prob = ConvexSubproblem(mission, size, config)
        log.debug("built a subproblem of %d × %d slots in %.3f s", size, config.interval_slots, prob.build_time_s)
        _BUILT[key] = prob
    return _BUILT[key]


def is_built(mission: Mission, intervals: int, config: ScaConfig) -> bool:
    """Whether the subproblem serving ``intervals`` is built in this process (see :func:`subproblem`)."""
    return _key(mission, intervals, config) in _BUILT


def _key(mission: Mission, intervals: int, config: ScaConfig) -> tuple:
    """What a build depends on (see :func:`subproblem`): the mission's shape, the SCA settings and the size."""
    pl = mission.planner  # not its tracker or uncertainty margin: those change parameters, not the build
    shape = (
        mission.uav,
        mission.radio,
        (pl.slot_s, pl.replan_period_s, pl.safe_distance_m),
        mission.obstacles,
        len(mission.nodes),
        len(mission.jammers),
    )
    return (shape, config, ladder_size(intervals))


def forget_built() -> None:
    """Drop every built subproblem, as a new process starts (benchmarks of the build)."""
    _BUILT.clear()
