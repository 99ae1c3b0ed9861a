"""An independent feasibility screen: can a mission be completed at all, whatever the planner does?

Not the planner's code and not its bound (``companion/planning/feasibility.py``):
it grid-searches the expected rate from the ground truth. At each second of the
time limit, for each node, the best rate over UAV positions at the altitude floor
(directly above the node and on rings of 25, 50, 100 and 200 m round it, inside
the geofence, outside every obstacle's safety cylinder) bounds what that node can
deliver. A mission is labelled infeasible when, for some node:

- the best rate never reaches r_min over the time limit, or
- hovering at the best position all the time (counting only seconds at r_min or
  above) delivers less than the node's data within the time limit;

or when the kinematic lower bound (straight start → end at full speed) exceeds
the time limit; or when one UAV cannot serve every node at once (the
*time-sharing bound*, :func:`time_sharing_share`): weighting each node's data by
μ_i (μ ≥ 0, Σ μ = 1), any flight collects at most

    F(μ) = Σ_k Δt · max_w Σ_i μ_i c_i(w, t_k) / D_i

of the weighted data, the max over the positions w the UAV can be at at t_k (at
the altitude floor, on a 20 m grid over the geofence, on the rings and on a 5 m
grid within 30 m of every node; outside every obstacle's safety cylinder; within
max_speed·t_k of the start and max_speed·(T − t_k) of the end), c_i the counted
rate and D_i the data. The simulator draws each slot's fading and counts a slot
whose instantaneous rate clears r_min, so c_i is the mean of that counted rate
over the fading (:func:`fading_table`): of the slot's signal and of
the interference, taken at the worst (largest) of noise-limited, one- and
two-jammer interference, the fewer jammers the wider the spread. Completing needs
the weighted share ≥ 1, so F(μ) < :data:`SHARE_CERTAIN` for one μ proves the
mission infeasible; μ is searched by exponentiated-gradient descent on F, which
is convex. The per-node test above is F at μ = e_i without the reachability and
the fading, so this one adds what a node's data costs the others: a UAV hovering
at one node is not at the next. :data:`SHARE_CERTAIN` (< 1) allows for the grid
missing a better position and for the draws of a flight's slots.
"""

from __future__ import annotations

import numpy as np

from companion.model import radio
from companion.model.mission import Mission
from companion.model.radio import Channel, expected_rate_bps, expected_sinr
from companion.planning.plan import lower_bound_s
from sim.world.world import World

#: Bumped when a verdict can change: a campaign's cached verdicts of another version are screened again.
VERSION = 2
RINGS_M = (25.0, 50.0, 100.0, 200.0)
DIRECTIONS = 12
STEP_S = 1.0
GRID_M = 20.0
NEAR_GRID_M = 5.0
NEAR_RADIUS_M = 30.0
#: F(μ) below this proves a mission infeasible (see the module doc).
SHARE_CERTAIN = 0.8
#: The fading mean's table: expected SINRs (dB) and fading draws per point.
FADING_SINR_DB = np.arange(-20.0, 100.0 + 1e-9, 0.25)
FADING_DRAWS = 4096
SHARE_ITERATIONS = 300


def _offsets() -> np.ndarray:
    angles = np.linspace(0.0, 2 * np.pi, DIRECTIONS, endpoint=False)
    rings = [np.zeros((1, 2))] + [r * np.stack([np.cos(angles), np.sin(angles)], axis=1) for r in RINGS_M]
    return np.concatenate(rings)


def _at_floor(mission: Mission, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Candidate UAV positions: horizontal points (P, 2) m ENU clipped into the geofence and put at the altitude
    floor, (P, 3) m, and whether each is outside every obstacle's safety cylinder (P,)."""
    (x0, y0), (x1, y1) = mission.uav.geofence_m
    z, safe = mission.uav.min_alt_m, mission.planner.safe_distance_m
    w = np.column_stack([np.clip(xy_m[:, 0], x0, x1), np.clip(xy_m[:, 1], y0, y1), np.full(len(xy_m), z)])
    ok = np.ones(len(w), dtype=bool)
    for ob in mission.obstacles:
        inside = np.hypot(w[:, 0] - ob.center_m[0], w[:, 1] - ob.center_m[1]) < ob.radius_m + safe
        ok &= ~(inside & (z < ob.height_m + safe))
    return w, ok


def best_rates_bps(mission: Mission, time_limit_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(T,) mission times (s) and (T, N) the best expected rate of each node at them (bit/s)."""
    world = World(mission)
    channel = Channel.from_mission(mission)
    t = np.arange(0.0, time_limit_s + 1e-9, STEP_S)
    offsets = _offsets()
    jam_power_w = np.array([j.power_mw * 1e-3 for j in mission.jammers])
    best = np.zeros((t.size, len(mission.nodes)))
    for k, tk in enumerate(t):
        nodes, jams = world.node_positions_m(tk), world.jammer_positions_m(tk)
        for i, node in enumerate(mission.nodes):
            w, ok = _at_floor(mission, nodes[i, :2] + offsets)
            if not ok.any():
                continue
            rate = expected_rate_bps(channel, w[ok], nodes[i], node.power_mw * 1e-3, jams, jam_power_w)
            best[k, i] = float(rate.max())
    return t, best


def _near_offsets() -> np.ndarray:
    g = np.arange(-NEAR_RADIUS_M, NEAR_RADIUS_M + 1e-9, NEAR_GRID_M)
    xy = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    return np.concatenate([xy[np.hypot(xy[:, 0], xy[:, 1]) <= NEAR_RADIUS_M], _offsets()])


def fading_table(channel: Channel, rng: np.random.Generator) -> np.ndarray:
    """The mean over the fading of a slot's counted rate (its rate where it clears r_min, else 0) at each expected
    SINR of :data:`FADING_SINR_DB` (bit/s): the largest of the means with no jammer (the signal's fading alone),
    one jammer and two equal jammers (the interference's fading too), over :data:`FADING_DRAWS` Rician draws of
    ``rng``."""
    k = channel.rician_factor
    signal = radio.rician_power_gain(k, rng, FADING_DRAWS)
    one = radio.rician_power_gain(k, rng, FADING_DRAWS)
    two = 0.5 * (radio.rician_power_gain(k, rng, FADING_DRAWS) + radio.rician_power_gain(k, rng, FADING_DRAWS))
    x = 10.0 ** (FADING_SINR_DB / 10.0)
    table = np.zeros(x.size)
    for spread in (signal, signal / one, signal / two):
        inst = channel.node_bandwidth_hz * np.log2(1.0 + x[:, None] * spread[None, :])
        table = np.maximum(table, np.where(inst >= channel.min_rate_bps, inst, 0.0).mean(axis=1))
    return table


def fading_counted_rate_bps(channel: Channel, sinr: np.ndarray, table: np.ndarray) -> np.ndarray:
    """:func:`fading_table`'s ``table`` at expected SINRs ``sinr`` (linear, any shape) → bit/s of the same shape,
    interpolated in dB; beyond the table, the rate at the SINR (the fading no longer matters there)."""
    sinr = np.asarray(sinr, dtype=float)
    db = 10.0 * np.log10(np.maximum(sinr, 1e-30))
    above = channel.node_bandwidth_hz * np.log2(1.0 + sinr)
    return np.where(db > FADING_SINR_DB[-1], above, np.interp(db, FADING_SINR_DB, table, left=0.0))


def counted_rates(mission: Mission, time_limit_s: float) -> np.ndarray:
    """(T, P, N) counted rate of each node over P candidate positions at each second of the time limit (bit/s, its
    mean over the fading: :func:`fading_table`), divided by the node's data (so a second at rate
    D_i/s collects the whole of it: 1/s); 0 at a candidate the UAV cannot reach then or that is inside an
    obstacle's safety cylinder (see the module doc)."""
    world = World(mission)
    channel = Channel.from_mission(mission)
    u = mission.uav
    (x0, y0), (x1, y1) = u.geofence_m
    grid = np.stack(np.meshgrid(np.arange(x0, x1 + 1e-9, GRID_M), np.arange(y0, y1 + 1e-9, GRID_M)), axis=-1).reshape(
        -1, 2
    )
    near = _near_offsets()
    reach_m = u.max_speed_m_s
    start, end = np.asarray(u.start_m, dtype=float), np.asarray(u.end_m, dtype=float)
    jam_power_w = np.array([j.power_mw * 1e-3 for j in mission.jammers])
    data = np.array([n.data_bits for n in mission.nodes])
    table = fading_table(channel, np.random.default_rng(mission.seed))
    t = np.arange(0.0, time_limit_s + 1e-9, STEP_S)
    n_nodes = len(mission.nodes)
    out = np.zeros((t.size, grid.shape[0] + n_nodes * near.shape[0], n_nodes))
    for k, tk in enumerate(t):
        nodes, jams = world.node_positions_m(tk), world.jammer_positions_m(tk)
        w, ok = _at_floor(mission, np.concatenate([grid] + [nodes[i, :2] + near for i in range(n_nodes)]))
        ok &= (np.linalg.norm(w - start, axis=1) <= reach_m * tk) & (
            np.linalg.norm(w - end, axis=1) <= reach_m * (time_limit_s - tk)
        )
        if not ok.any():
            continue
        for i, node in enumerate(mission.nodes):
            sinr = expected_sinr(channel, w[ok], nodes[i], node.power_mw * 1e-3, jams, jam_power_w)
            out[k, ok, i] = fading_counted_rate_bps(channel, sinr, table) / data[i]
    return out


def time_sharing_share(mission: Mission, time_limit_s: float) -> tuple[float, np.ndarray]:
    """The least F(μ) found and its μ (N,): an upper bound on the weighted share of the data any flight within
    ``time_limit_s`` collects (see the module doc; < 1 means it cannot collect all of it)."""
    rates = counted_rates(mission, time_limit_s)  # (T, P, N) 1/s
    n_nodes = rates.shape[2]
    mu = np.full(n_nodes, 1.0 / n_nodes)
    best, best_mu = np.inf, mu
    for it in range(SHARE_ITERATIONS):
        weighted = rates @ mu  # (T, P)
        top = np.argmax(weighted, axis=1)
        share = float(weighted[np.arange(len(top)), top].sum() * STEP_S)
        if share < best:
            best, best_mu = share, mu
        grad = rates[np.arange(len(top)), top].sum(axis=0) * STEP_S  # ∂F/∂μ at μ (N,)
        mu = mu * np.exp(-0.5 / np.sqrt(it + 1.0) * grad / max(float(grad.max()), 1e-12))
        mu = mu / mu.sum()
    return best, best_mu


def screen(mission: Mission, time_limit_s: float) -> bool | str:
    """True, or the reason the mission cannot be completed within ``time_limit_s`` (one line)."""
    bound = lower_bound_s(mission)
    if bound > time_limit_s:
        return f"the kinematic lower bound {bound:.0f} s exceeds the time limit {time_limit_s:.0f} s"
    _, best = best_rates_bps(mission, time_limit_s)
    r_min = mission.radio.min_rate_bps
    for i, node in enumerate(mission.nodes):
        peak = float(best[:, i].max())
        if peak < r_min:
            return (
                f"{node.id}: the best achievable rate over {time_limit_s:.0f} s is {peak:.0f} bps, "
                f"below r_min {r_min:g}"
            )
        at_best = float(np.sum(np.where(best[:, i] >= r_min, best[:, i], 0.0)) * STEP_S)
        if at_best < node.data_bits:
            return (
                f"{node.id}: at most {at_best / 1e3:.0f} kbit in {time_limit_s:.0f} s at the best rate, "
                f"needs {node.data_bits / 1e3:.0f} kbit"
            )
    share, mu = time_sharing_share(mission, time_limit_s)
    if share < SHARE_CERTAIN:
        weights = ", ".join(f"{n.id} {m:.2f}" for n, m in zip(mission.nodes, mu, strict=True))
        return (
            f"one UAV cannot serve every node in {time_limit_s:.0f} s: with the nodes' data weighted {weights}, "
            f"the best position at every second collects at most {100 * share:.0f} % of it"
        )
    return True
