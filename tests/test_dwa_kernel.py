"""The compiled DWA period against independent numpy: the channel model, the obstacle clearance, the choice of a
command (the numpy DWA it replaced, restated here as arrays over every candidate and step) and the state it
advances (``kinematics.rollout``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import MISSIONS

from companion.model import radio
from companion.model.kinematics import KinematicState, rollout
from companion.model.mission import Mission
from companion.planning.dwa import kernel
from companion.planning.dwa.planner import DwaPlanner, _offsets, window
from companion.planning.obstacles import clearance_m, clearance_xyz_m
from companion.planning.scene import PlanRequest


@pytest.mark.parametrize("alpha", [2.0, 2.7])
@pytest.mark.parametrize("jammers", [0, 1, 3])
def test_the_kernels_rate_is_the_channel_models(alpha: float, jammers: int) -> None:
    m = Mission.from_file(MISSIONS / "reference.toml")
    ch = replace(radio.Channel.from_mission(m), path_loss_exponent=alpha)
    rng = np.random.default_rng(jammers)
    uav = rng.uniform(-200.0, 200.0, (300, 3))
    node = rng.uniform(-200.0, 200.0, (300, 3))
    jam = rng.uniform(-300.0, 300.0, (300, jammers, 3))
    jam_w = rng.uniform(0.05, 2.0, jammers)
    node_w = 0.3
    expected = radio.expected_rate_bps(ch, uav, node, node_w, jam, jam_w)
    got = [
        kernel.rate_bps(*uav[k], node[k], node_w, jam[k], jam_w, kernel.Link.from_channel(ch)) for k in range(len(uav))
    ]
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=0)
    assert np.ptp(expected) > 1e3  # near and far points: the rate spans a range


def test_the_kernels_clearance_is_the_obstacle_models() -> None:
    m = Mission.from_file(MISSIONS / "reference.toml")
    assert m.obstacles
    obstacles = np.array([(o.center_m[0], o.center_m[1], o.radius_m, o.height_m) for o in m.obstacles])
    rng = np.random.default_rng(5)
    pts = rng.uniform([-50.0, -50.0, 0.0], [250.0, 250.0, 80.0], (2000, 3))
    expected = clearance_m(pts, m.obstacles, m.planner.safe_distance_m)
    got = [kernel.clearance_m(*p, obstacles, m.planner.safe_distance_m) for p in pts]
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    assert (expected < 0).any() and (expected > 0).any()
    assert kernel.clearance_m(1.0, 2.0, 3.0, np.zeros((0, 4)), 5.0) == np.inf


def _numpy_choice(planner: DwaPlanner, req: PlanRequest, s: KinematicState, goal: np.ndarray, t: float, node: int):
    """The best candidate by the numpy DWA: every candidate's (C, 3, H) rollout, its limits, its clearance and its
    score as whole arrays. Returns the window, the best's index, every candidate's score (−inf where it breaks a
    limit) or, when every one does, its fallback margin, and whether it fell back."""
    m, cfg, u, ch = planner.mission, planner.cfg, planner.mission.uav, req.channel
    dt = m.planner.slot_s
    steps = round(cfg.horizon_s / dt)
    cands = window(s.acceleration_m_s2, cfg, u.max_accel_m_s2)
    period = cfg.control_period_s
    pos, vel = kernel.rollouts(s.position_m, s.velocity_m_s, s.acceleration_m_s2, cands, period, dt, steps)
    jerk = (cands - s.acceleration_m_s2) / period
    speed = np.sqrt((vel**2).sum(axis=1)).max(axis=1)
    (x0, y0), (x1, y1) = u.geofence_m
    lo, hi = pos.min(axis=2), pos.max(axis=2)
    ok = (speed <= u.max_speed_m_s) & (lo[:, 2] >= u.min_alt_m) & (hi[:, 2] <= u.max_alt_m)
    ok &= (lo[:, 0] >= x0) & (hi[:, 0] <= x1) & (lo[:, 1] >= y0) & (hi[:, 1] <= y1)
    clear = clearance_xyz_m(pos[:, 0], pos[:, 1], pos[:, 2], m.obstacles, m.planner.safe_distance_m).min(axis=1)
    ok &= clear >= cfg.clearance_margin_m
    if not ok.any():
        margin = np.minimum(clear, u.max_speed_m_s - speed)
        return cands, int(np.argmax(margin)), margin, True
    d = float(np.linalg.norm(goal - s.position_m))
    to = goal[None, :, None] - pos
    dist = np.sqrt((to**2).sum(axis=1))[:, None, :]
    mag = np.minimum(u.max_speed_m_s, np.sqrt(2 * cfg.stop_accel_fraction * u.max_accel_m_s2 * dist))
    v_des = to / np.maximum(dist, 1e-6) * np.minimum(mag, dist)
    score = -cfg.velocity_weight * ((vel - v_des) ** 2).sum(axis=1).mean(axis=1) / u.max_speed_m_s**2
    score -= cfg.control_weight * (jerk**2).sum(axis=1) / cfg.max_jerk_m_s3**2
    score -= cfg.progress_weight * dist[:, 0, -1] / max(d, 1.0)
    times = t + dt * np.arange(1, steps + 1)
    at_node, jam = req.node_positions_m(times)[:, node, :], req.jammer_positions_m(times)
    r = radio.expected_rate_bps(ch, pos.transpose(0, 2, 1), at_node, req.node_power_w[node], jam, req.jammer_power_w)
    score += cfg.rate_weight * np.where(r >= ch.min_rate_bps, r / ch.min_rate_bps, 0.0).mean(axis=1) / 10.0
    score = np.where(ok, score, -np.inf)
    return cands, int(np.argmax(score)), score, False


@pytest.mark.parametrize("name", ["reference.toml", "multi-node.toml", "hard-node-under-obstacle.toml"])
def test_the_kernel_chooses_the_numpy_dwas_best_candidate(name: str) -> None:
    """From random moving states (some boxed in by the limits, so that the fallback decides), toward a node."""
    m = Mission.from_file(MISSIONS / name)
    req = PlanRequest.initial(m, oracle=True)
    planner = DwaPlanner(m)
    cfg, u, dt = planner.cfg, m.uav, m.planner.slot_s
    steps = round(cfg.horizon_s / dt)
    limits, weights, obstacles = planner._kernel_args()
    (x0, y0), (x1, y1) = u.geofence_m
    rng = np.random.default_rng(11)
    fallbacks = 0
    for trial in range(60):
        t = float(rng.uniform(0.0, 60.0))
        node = int(rng.integers(len(m.nodes)))
        speed_scale = u.max_speed_m_s * (1.2 if trial % 6 == 0 else 0.6)  # every sixth too fast: none is in
        s = KinematicState(
            rng.uniform([x0, y0, u.min_alt_m], [x1, y1, u.max_alt_m]),
            rng.uniform(-1.0, 1.0, 3) * speed_scale / np.sqrt(3),
            rng.uniform(-1.0, 1.0, 3) * u.max_accel_m_s2 / 2,
        )
        goal = req.node_positions_m(np.array([t]))[0, node].copy()
        goal[2] = u.min_alt_m + 10.0
        cands, best, score, fell_back = _numpy_choice(planner, req, s, goal, t, node)
        times = t + dt * np.arange(0, steps + 1)
        got = kernel.choose(
            s.position_m, s.velocity_m_s, s.acceleration_m_s2, cands, cfg.control_period_s, dt, steps, limits,
            obstacles, goal, float(np.linalg.norm(goal - s.position_m)), weights, True,
            np.ascontiguousarray(req.node_positions_m(times)[1:, node]), float(req.node_power_w[node]),
            req.jammer_positions_m(times)[1:], np.asarray(req.jammer_power_w, dtype=float),
            kernel.Link.from_channel(req.channel),
        )  # fmt: skip
        fallbacks += fell_back
        # the same candidate, or one whose numpy score ties the best to rounding
        assert got == best or abs(score[got] - score[best]) <= 1e-12 * max(1.0, abs(score[best])), (trial, got, best)
    assert 0 < fallbacks < 60  # both ways of choosing were taken


def test_the_kernel_advances_the_state_as_the_kinematic_rollout_of_its_commands() -> None:
    m = Mission.from_file(MISSIONS / "multi-node.toml")
    req = PlanRequest.initial(m, oracle=True)
    planner = DwaPlanner(m)
    cfg, dt = planner.cfg, m.planner.slot_s
    per, steps = round(cfg.control_period_s / dt), round(cfg.horizon_s / dt)
    limits, weights, obstacles = planner._kernel_args()
    fixed = kernel.Fixed(
        cfg.control_period_s, dt, steps, per, _offsets(cfg), m.uav.min_alt_m + 10.0, np.asarray(m.uav.end_m, float),
        cfg.dock_distance_m, 1.5, cfg.max_duration_s,
    )  # fmt: skip
    periods = 12
    starts = [0.0]
    for _ in range(periods - 1):
        starts.append(starts[-1] + per * dt)
    times = (np.array(starts)[:, None] + dt * np.arange(steps + 1)[None, :]).reshape(-1)
    nodes = req.node_positions_m(times).reshape(periods, steps + 1, len(m.nodes), 3)
    jam = req.jammer_positions_m(times).reshape(periods, steps + 1, len(m.jammers), 3)
    # from above the first node, moving: it collects there
    above = req.node_positions_m(np.array([0.0]))[0, 0] + np.array([5.0, -3.0, 0.0])
    above[2] = fixed.collection_alt_m
    s = KinematicState(above, np.array([2.0, 1.0, 0.0]), np.array([0.5, 0.0, 0.0]))
    position, velocity, accel = (np.array(x, dtype=float) for x in (s.position_m, s.velocity_m_s, s.acceleration_m_s2))
    remaining = np.maximum(req.remaining_bits.astype(float), 0.0)
    jerks = np.empty((periods, 3))
    done, t, stop = kernel.run(
        position, velocity, accel, 0.0, 0.0, remaining, np.arange(len(m.nodes)), nodes,
        np.asarray(req.node_power_w, float), jam, np.asarray(req.jammer_power_w, float), fixed, limits, obstacles,
        weights, kernel.Link.from_channel(req.channel), jerks,
    )  # fmt: skip
    assert (done, stop) == (periods, kernel.RAN_OUT)
    assert t == pytest.approx(periods * per * dt)
    assert np.abs(jerks).max() > 1.0  # it moved
    # period after period, exactly the kinematic rollout of each period's command from the state before it
    chained = s
    for jerk in jerks:
        chained = rollout(chained, np.tile(jerk, (per, 1)), dt).state(per)
    np.testing.assert_array_equal(position, chained.position_m)
    np.testing.assert_array_equal(velocity, chained.velocity_m_s)
    np.testing.assert_array_equal(accel, chained.acceleration_m_s2)
    # and, to rounding, the plan's trajectory: the rollout of every command from the start
    traj = rollout(s, np.repeat(jerks, per, axis=0), dt)
    np.testing.assert_allclose(position, traj.position_m[-1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(velocity, traj.velocity_m_s[-1], rtol=0, atol=1e-9)
    # and it counted every node's bits as the channel model does along the same slots
    for i in range(len(m.nodes)):
        rate = radio.expected_rate_bps(
            req.channel, traj.position_m[1:], req.node_positions_m(traj.t_s[1:])[:, i], req.node_power_w[i],
            req.jammer_positions_m(traj.t_s[1:]), req.jammer_power_w,
        )  # fmt: skip
        collected = float(np.sum(radio.counted_bits(req.channel, rate)))
        required = max(float(req.remaining_bits[i]), 0.0)
        assert remaining[i] == pytest.approx(max(0.0, required - collected), rel=1e-9, abs=1e-6)
    assert (remaining < np.maximum(req.remaining_bits, 0.0)).any()  # some data came in
