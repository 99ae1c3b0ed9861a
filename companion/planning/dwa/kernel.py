"""One DWA control period compiled: the window, the candidates' rollouts, their limits and their score.

:mod:`companion.planning.dwa.planner` decides every period of a plan to the end of the mission, so a replan from
the start of the reference mission is about 130 periods of 147 candidates over a 30-step horizon. In numpy that was
some 60 calls on (C, 3, H) arrays per period (0.7–0.9 ms); here it is one call, compiled by numba (``nogil``: the
setpoint stream runs beside it), that walks each candidate's horizon once and stops at its first broken limit. The
arithmetic is DWA's (module doc there); three pieces restate formulas that live elsewhere, and
``tests/test_dwa_kernel.py`` holds them to those: :func:`rate_bps` is
:func:`companion.model.radio.expected_rate_bps` at one point, :func:`clearance_m` is
:func:`companion.planning.obstacles.clearance_m` at one point, and :func:`run` advances the state by the
increments of :func:`companion.model.kinematics.rollout`, summed as it sums them (to the last bit).

Compiled on first use and cached on disk by numba (``__pycache__`` beside this file, or ``NUMBA_CACHE_DIR``).
Arrays are float64, m, m/s, m/s² ENU; times s.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from companion.model import radio


class Limits(NamedTuple):
    """What a candidate must stay within over its horizon (the mission's UAV and planner)."""

    max_speed_m_s: float
    max_accel_m_s2: float
    min_alt_m: float
    max_alt_m: float
    fence_x0_m: float
    fence_y0_m: float
    fence_x1_m: float
    fence_y1_m: float
    safe_distance_m: float
    clearance_margin_m: float


class Weights(NamedTuple):
    """DWA's score weights (``DwaConfig``) and the normalisations they need."""

    velocity: float
    control: float
    progress: float
    rate: float
    stop_accel_fraction: float
    max_jerk_m_s3: float


class Link(NamedTuple):
    """The constants of :class:`companion.model.radio.Channel` that the rate and the collected bits need."""

    node_bandwidth_hz: float
    beta: float
    noise_w: float
    path_loss_exponent: float
    min_rate_bps: float
    slot_s: float

    @classmethod
    def from_channel(cls, ch: radio.Channel) -> Link:
        return cls(ch.node_bandwidth_hz, ch.beta, ch.noise_w, ch.path_loss_exponent, ch.min_rate_bps, ch.slot_s)


class Fixed(NamedTuple):
    """What stays the same over one DWA plan: the period and the slot (s), the horizon's steps, the window's grid
    of acceleration changes (G, 3) m/s², the collection altitude and the end (3,), m ENU, the docking test (m,
    m/s) and the longest plan (s)."""

    period_s: float
    slot_s: float
    steps: int
    slots_per_period: int
    offsets_m_s2: np.ndarray
    collection_alt_m: float
    end_m: np.ndarray
    dock_distance_m: float
    dock_speed_m_s: float
    max_duration_s: float


# what :func:`run` stopped at
RAN_OUT = 0  # of the predictions it was given: call again with the next periods'
DOCK = 1  # every node's data is in and the UAV is near the end, slow: the caller docks
TOO_LONG = 2  # the plan is longer than max_duration_s


@njit(cache=True, nogil=True)
def window(accel_m_s2: np.ndarray, offsets_m_s2: np.ndarray, max_accel_m_s2: float) -> np.ndarray:
    """Target accelerations (C, 3) reachable in one period with |a| ≤ a_max: ``accel + offsets`` (G, 3), rounded to
    1e-9; where a row is longer than a_max every row is scaled back to it, and then the distinct rows are kept in
    lexicographic order (the grid's own order when nothing is scaled: it is already sorted and distinct)."""
    g = offsets_m_s2.shape[0]
    cand = np.empty((g, 3))
    norm = np.empty(g)
    top = 0.0
    for c in range(g):
        for k in range(3):
            cand[c, k] = accel_m_s2[k] + offsets_m_s2[c, k]
        norm[c] = math.sqrt(cand[c, 0] * cand[c, 0] + cand[c, 1] * cand[c, 1] + cand[c, 2] * cand[c, 2])
        top = max(top, norm[c])
    if top <= max_accel_m_s2:
        for c in range(g):
            for k in range(3):
                cand[c, k] = np.rint(cand[c, k] * 1e9) / 1e9
        return cand
    for c in range(g):
        scale = min(1.0, max_accel_m_s2 / max(norm[c], 1e-9))
        for k in range(3):
            cand[c, k] = np.rint(cand[c, k] * scale * 1e9) / 1e9
    order = np.arange(g)
    for i in range(1, g):  # a stable insertion sort of the rows, lexicographic
        j = i
        while j > 0 and _row_less(cand, order[j], order[j - 1]):
            order[j], order[j - 1] = order[j - 1], order[j]
            j -= 1
    out = np.empty((g, 3))
    n = 0
    for i in range(g):
        row = order[i]
        if n == 0 or not (
            cand[row, 0] == out[n - 1, 0] and cand[row, 1] == out[n - 1, 1] and cand[row, 2] == out[n - 1, 2]
        ):
            out[n] = cand[row]
            n += 1
    return out[:n].copy()


@njit(cache=True, nogil=True, inline="always")
def _row_less(a: np.ndarray, i: int, j: int) -> bool:
    for k in range(3):
        if a[i, k] != a[j, k]:
            return a[i, k] < a[j, k]
    return False


@njit(cache=True, nogil=True)
def _horizon(
    position_m: np.ndarray, velocity_m_s: np.ndarray, accel_m_s2: np.ndarray, period_s: float, dt_s: float, steps: int
) -> tuple:
    """The affine form of every candidate's rollout (the jerk (a_c − a0)/T for one period T, then a_c held):
    position p(h) = P(h) + b(h)·a_c, velocity v(h) = V(h) + e(h)·a_c at steps h = 1..H of dt. Returns P, V (3, H)
    and b, e (H,)."""
    p_fixed = np.empty((3, steps))
    v_fixed = np.empty((3, steps))
    pos_gain = np.empty(steps)
    vel_gain = np.empty(steps)
    for h in range(steps):
        t = dt_s * (h + 1)
        tj, tc = min(t, period_s), max(t - period_s, 0.0)
        pos_gain[h] = tj**3 / (6 * period_s) + tj**2 / (2 * period_s) * tc + tc**2 / 2
        vel_gain[h] = tj**2 / (2 * period_s) + tc
        for k in range(3):
            p0, v0, a0 = position_m[k], velocity_m_s[k], accel_m_s2[k]
            pj = p0 + v0 * tj + a0 * (tj**2 / 2 - tj**3 / (6 * period_s))
            vj = v0 + a0 * (tj - tj**2 / (2 * period_s))
            p_fixed[k, h] = pj + vj * tc
            v_fixed[k, h] = vj
    return p_fixed, v_fixed, pos_gain, vel_gain


@njit(cache=True, nogil=True, inline="always")
def _point(
    p_fixed: np.ndarray,
    v_fixed: np.ndarray,
    pos_gain: np.ndarray,
    vel_gain: np.ndarray,
    targets_m_s2: np.ndarray,
    c: int,
    h: int,
) -> tuple:
    """Position and velocity (x, y, z, vx, vy, vz) at step ``h`` of candidate ``c`` of ``targets`` (C, 3), from
    :func:`_horizon`'s affine form (indexed, not sliced: a view per point costs more than the point)."""
    ax, ay, az = targets_m_s2[c, 0], targets_m_s2[c, 1], targets_m_s2[c, 2]
    return (
        p_fixed[0, h] + ax * pos_gain[h],
        p_fixed[1, h] + ay * pos_gain[h],
        p_fixed[2, h] + az * pos_gain[h],
        v_fixed[0, h] + ax * vel_gain[h],
        v_fixed[1, h] + ay * vel_gain[h],
        v_fixed[2, h] + az * vel_gain[h],
    )


@njit(cache=True, nogil=True)
def rollouts(
    position_m: np.ndarray,
    velocity_m_s: np.ndarray,
    accel_m_s2: np.ndarray,
    targets_m_s2: np.ndarray,
    period_s: float,
    dt_s: float,
    steps: int,
) -> tuple:
    """Positions and velocities (C, 3, H) of the candidates ``targets`` (C, 3) over the horizon: the points
    :func:`choose` judges, as arrays (for the tests against ``kinematics.rollout``)."""
    p_fixed, v_fixed, pos_gain, vel_gain = _horizon(position_m, velocity_m_s, accel_m_s2, period_s, dt_s, steps)
    n = targets_m_s2.shape[0]
    pos = np.empty((n, 3, steps))
    vel = np.empty((n, 3, steps))
    for c in range(n):
        for h in range(steps):
            x, y, z, vx, vy, vz = _point(p_fixed, v_fixed, pos_gain, vel_gain, targets_m_s2, c, h)
            pos[c, 0, h], pos[c, 1, h], pos[c, 2, h] = x, y, z
            vel[c, 0, h], vel[c, 1, h], vel[c, 2, h] = vx, vy, vz
    return pos, vel


@njit(cache=True, nogil=True, inline="always")
def clearance_m(x_m: float, y_m: float, z_m: float, obstacles: np.ndarray, safe_distance_m: float) -> float:
    """Signed clearance of one point to the nearest inflated cylinder, m (+inf without obstacles): for each, the
    larger of hypot(x − cx, y − cy) − r − safe and z − h − safe. ``obstacles`` (O, 4): cx, cy, r, h (m)."""
    out = math.inf
    for o in range(obstacles.shape[0]):
        dx, dy = x_m - obstacles[o, 0], y_m - obstacles[o, 1]
        horiz = math.sqrt(dx * dx + dy * dy) - obstacles[o, 2] - safe_distance_m
        vert = z_m - obstacles[o, 3] - safe_distance_m
        out = min(out, max(horiz, vert))
    return out


@njit(cache=True, nogil=True, inline="always")
def _node_terms(node_power_w: float, jammer_power_w: np.ndarray, link) -> tuple:
    """What :func:`_sinr` takes of a node of ``node_power_w`` (W): the jammers' power ratios p_j/p_n (J,), the noise
    term σ²/(p_n β) and α/2."""
    return jammer_power_w / node_power_w, link.noise_w / (node_power_w * link.beta), link.path_loss_exponent / 2.0


@njit(cache=True, nogil=True, inline="always")
def _sinr(
    x_m: float,
    y_m: float,
    z_m: float,
    node_m: np.ndarray,
    jammers_m: np.ndarray,
    h: int,
    ratio: np.ndarray,
    i_noise: float,
    half_alpha: float,
) -> float:
    """The expected SINR (linear) of :func:`rate_bps` against row ``h`` of the node's positions (H, 3) and the
    jammers' (H, J, 3), indexed here rather than sliced by the caller (a view per point was a third of a
    period), with :func:`_node_terms` given; the free-space exponent α = 2 (every shipped mission) without
    ``pow``."""
    dx, dy, dz = x_m - node_m[h, 0], y_m - node_m[h, 1], z_m - node_m[h, 2]
    d2 = dx * dx + dy * dy + dz * dz
    i_term = i_noise
    if jammers_m.shape[1]:
        jam = 0.0
        for j in range(jammers_m.shape[1]):
            ex, ey, ez = x_m - jammers_m[h, j, 0], y_m - jammers_m[h, j, 1], z_m - jammers_m[h, j, 2]
            e2 = ex * ex + ey * ey + ez * ez
            jam += ratio[j] * (1.0 / e2 if half_alpha == 1.0 else e2 ** (-half_alpha))
        i_term += jam
    return 1.0 / ((d2 if half_alpha == 1.0 else d2**half_alpha) * i_term)


@njit(cache=True, nogil=True)
def rate_bps(
    x_m: float,
    y_m: float,
    z_m: float,
    node_m: np.ndarray,
    node_power_w: float,
    jammers_m: np.ndarray,
    jammer_power_w: np.ndarray,
    link,
) -> float:
    """The expected rate (bit/s) of the node at ``node_m`` (3,) of ``node_power_w`` at one UAV point, jammers
    ``jammers_m`` (J, 3) of ``jammer_power_w`` (J,): (B/N) log2(1 + 1/(S·I)), S = d_n^α,
    I = Σ_j (p_j/p_n) d_j^−α + σ²/(p_n β)."""
    ratio, i_noise, half_alpha = _node_terms(node_power_w, jammer_power_w, link)
    q = _sinr(x_m, y_m, z_m, node_m.reshape(1, 3), jammers_m.reshape(1, -1, 3), 0, ratio, i_noise, half_alpha)
    return link.node_bandwidth_hz * math.log2(1.0 + q)


@njit(cache=True, nogil=True)
def choose(
    position_m: np.ndarray,
    velocity_m_s: np.ndarray,
    accel_m_s2: np.ndarray,
    targets_m_s2: np.ndarray,
    period_s: float,
    dt_s: float,
    steps: int,
    limits,
    obstacles: np.ndarray,
    goal_m: np.ndarray,
    goal_distance_m: float,
    weights,
    collect: bool,
    node_m: np.ndarray,
    node_power_w: float,
    jammers_m: np.ndarray,
    jammer_power_w: np.ndarray,
    link,
) -> int:
    """The best of the candidates ``targets`` (C, 3) from the state (position, velocity, acceleration (3,) each).

    The highest score g (the module doc of :mod:`companion.planning.dwa.planner`: the velocity field toward ``goal_m``,
    the jerk effort, the progress against ``goal_distance_m`` and, with ``collect``, the rate of the node at
    ``node_m`` (H, 3) of ``node_power_w`` under jammers ``jammers_m`` (H, J, 3)) among the candidates that keep
    every limit and clear every obstacle (O, 4) by the margin over all H steps; when none does, the one whose
    worst of clearance and speed headroom is largest. Ties go to the first."""
    p_fixed, v_fixed, pos_gain, vel_gain = _horizon(position_m, velocity_m_s, accel_m_s2, period_s, dt_s, steps)
    n = targets_m_s2.shape[0]
    vmax, amax = limits.max_speed_m_s, limits.max_accel_m_s2
    vmax2, stop2 = vmax**2, 2 * weights.stop_accel_fraction * amax
    safe, margin = limits.safe_distance_m, limits.clearance_margin_m
    ratio, i_noise, half_alpha = _node_terms(node_power_w, jammer_power_w, link)
    # under this SINR the rate is under r_min and counts 0: no log to take (the margin keeps the boundary's own
    # test on the rate)
    min_sinr = (2.0 ** (link.min_rate_bps / link.node_bandwidth_hz) - 1.0) * (1.0 - 1e-9)
    best, best_score = -1, -math.inf
    for c in range(n):
        ok = True
        err2_sum, rate_sum, last_dist = 0.0, 0.0, 0.0
        for h in range(steps):
            x, y, z, vx, vy, vz = _point(p_fixed, v_fixed, pos_gain, vel_gain, targets_m_s2, c, h)
            if (
                vx * vx + vy * vy + vz * vz > vmax2
                or z < limits.min_alt_m
                or z > limits.max_alt_m
                or x < limits.fence_x0_m
                or x > limits.fence_x1_m
                or y < limits.fence_y0_m
                or y > limits.fence_y1_m
                or clearance_m(x, y, z, obstacles, safe) < margin
            ):
                ok = False
                break
            tx, ty, tz = goal_m[0] - x, goal_m[1] - y, goal_m[2] - z
            dist = math.sqrt(tx * tx + ty * ty + tz * tz)
            # the velocity that brings the UAV to the goal and stops it there
            along = min(vmax, math.sqrt(stop2 * dist), dist) / max(dist, 1e-6)
            ex, ey, ez = vx - tx * along, vy - ty * along, vz - tz * along
            err2_sum += ex * ex + ey * ey + ez * ez
            last_dist = dist
            if collect:
                q = _sinr(x, y, z, node_m, jammers_m, h, ratio, i_noise, half_alpha)
                if q >= min_sinr:
                    r = link.node_bandwidth_hz * math.log2(1.0 + q)
                    if r >= link.min_rate_bps:
                        rate_sum += r
        if not ok:
            continue
        jerk2 = 0.0
        for k in range(3):
            j = (targets_m_s2[c, k] - accel_m_s2[k]) / period_s
            jerk2 += j * j
        score = -weights.velocity * (err2_sum / steps) / vmax2
        score -= weights.control * jerk2 / weights.max_jerk_m_s3**2
        score -= weights.progress * last_dist / max(goal_distance_m, 1.0)
        if collect:
            score += weights.rate * (rate_sum / link.min_rate_bps / steps) / 10.0
        if score > best_score:
            best, best_score = c, score
    if best >= 0:
        return best
    # nothing keeps every limit over the whole horizon: the candidate that stays clearest longest
    best_margin = -math.inf
    best = 0
    for c in range(n):
        clear, top2 = math.inf, 0.0
        for h in range(steps):
            x, y, z, vx, vy, vz = _point(p_fixed, v_fixed, pos_gain, vel_gain, targets_m_s2, c, h)
            top2 = max(top2, vx * vx + vy * vy + vz * vz)
            clear = min(clear, clearance_m(x, y, z, obstacles, safe))
        headroom = min(clear, vmax - math.sqrt(top2))
        if headroom > best_margin:
            best, best_margin = c, headroom
    return best


@njit(cache=True, nogil=True)
def run(
    position_m: np.ndarray,
    velocity_m_s: np.ndarray,
    accel_m_s2: np.ndarray,
    t_s: float,
    t0_s: float,
    remaining_bits: np.ndarray,
    order: np.ndarray,
    nodes_m: np.ndarray,
    node_power_w: np.ndarray,
    jammers_m: np.ndarray,
    jammer_power_w: np.ndarray,
    fixed,
    limits,
    obstacles: np.ndarray,
    weights,
    link,
    jerks_m_s3: np.ndarray,
) -> tuple:
    """DWA's periods from the state (position, velocity, acceleration (3,) each, updated in place) at mission time
    ``t_s``, as many as the predictions cover: ``nodes_m`` (P, H+1, N, 3) and ``jammers_m`` (P, H+1, J, 3) at
    each period's start and its horizon's H steps. Each period takes the first node of ``order`` (N,) with bits
    left in ``remaining_bits`` (N,, updated in place: every node with bits left collects along the period's
    slots at the rate where it clears r_min) as its goal, at the collection altitude, or the end once every
    node's data is in; :func:`choose` picks its command, written to ``jerks_m_s3[p]`` (m/s³, held for the
    period's slots, which advance the state: the increments of ``kinematics.rollout``, summed as it sums them).

    Returns (periods done, mission time after them, what it stopped at: RAN_OUT, DOCK or TOO_LONG)."""
    per, dt = fixed.slots_per_period, fixed.slot_s
    dt2, dt3 = dt**2.0, dt**3.0
    goal = np.empty(3)
    points = np.empty((per, 3))
    for p in range(nodes_m.shape[0]):
        first = -1
        for i in order:
            if remaining_bits[i] > 0:
                first = i
                break
        if first >= 0:
            goal[0], goal[1], goal[2] = nodes_m[p, 0, first, 0], nodes_m[p, 0, first, 1], fixed.collection_alt_m
        else:
            goal[:] = fixed.end_m
        gx, gy, gz = goal[0] - position_m[0], goal[1] - position_m[1], goal[2] - position_m[2]
        d = math.sqrt(gx * gx + gy * gy + gz * gz)
        speed = math.sqrt(velocity_m_s[0] ** 2 + velocity_m_s[1] ** 2 + velocity_m_s[2] ** 2)
        if first < 0 and d < fixed.dock_distance_m and speed < fixed.dock_speed_m_s:
            return p, t_s, DOCK
        if t_s - t0_s > fixed.max_duration_s:
            return p, t_s, TOO_LONG
        cands = window(accel_m_s2, fixed.offsets_m_s2, limits.max_accel_m_s2)
        k = max(first, 0)
        best = choose(
            position_m, velocity_m_s, accel_m_s2, cands, fixed.period_s, dt, fixed.steps, limits, obstacles, goal,
            d, weights, first >= 0, nodes_m[p, 1:, k], node_power_w[k], jammers_m[p, 1:], jammer_power_w, link,
        )  # fmt: skip
        a0, v0, p0 = accel_m_s2.copy(), velocity_m_s.copy(), position_m.copy()
        for axis in range(3):
            j = (cands[best, axis] - a0[axis]) / fixed.period_s
            jerks_m_s3[p, axis] = j
            sa, sv, sp = 0.0, 0.0, 0.0
            a, v = a0[axis], v0[axis]
            for slot in range(per):
                sv += a * dt + 0.5 * j * dt2
                sp += v * dt + 0.5 * a * dt2 + j * dt3 / 6.0
                sa += j * dt
                a, v = sa + a0[axis], sv + v0[axis]
                points[slot, axis] = sp + p0[axis]
            accel_m_s2[axis], velocity_m_s[axis], position_m[axis] = a, v, points[per - 1, axis]
        jam_p = jammers_m[p]
        for i in order:
            if remaining_bits[i] <= 0:
                continue
            ratio, i_noise, half_alpha = _node_terms(node_power_w[i], jammer_power_w, link)
            node_p = nodes_m[p, :, i]
            bits = 0.0
            for slot in range(per):
                x, y, z = points[slot, 0], points[slot, 1], points[slot, 2]
                q = _sinr(x, y, z, node_p, jam_p, 1 + slot, ratio, i_noise, half_alpha)
                r = link.node_bandwidth_hz * math.log2(1.0 + q)
                if r >= link.min_rate_bps:
                    bits += r * link.slot_s
            remaining_bits[i] = max(0.0, remaining_bits[i] - bits)
        t_s += per * dt
    return nodes_m.shape[0], t_s, RAN_OUT
