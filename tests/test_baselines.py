"""The baselines' own pieces: A* on known maps, the DWA's dynamic window and safety."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from conftest import MISSIONS

from companion.model.kinematics import KinematicState, rollout
from companion.model.mission import Mission
from companion.planning.astar import astar, blocked_grid
from companion.planning.dwa import kernel
from companion.planning.dwa.planner import DwaConfig, DwaPlanner, _offsets, dock, window
from companion.planning.obstacles import clearance_m
from companion.planning.scene import PlanRequest


def path_length(path: list[tuple[int, int]]) -> float:
    return sum(math.dist(a, b) for a, b in itertools.pairwise(path))


def test_astar_shortest_on_an_open_grid() -> None:
    free = np.zeros((20, 20), dtype=bool)
    path = astar(free, (0, 0), (5, 3))
    assert path is not None and path[0] == (0, 0) and path[-1] == (5, 3)
    assert path_length(path) == pytest.approx(3 * math.sqrt(2) + 2)


def dijkstra_length(grid: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> float:
    """An independent shortest-path length (Dijkstra, same moves: 8-connected, no corner cutting)."""
    import heapq

    dist = {start: 0.0}
    heap = [(0.0, start)]
    while heap:
        d, (x, y) = heapq.heappop(heap)
        if (x, y) == goal:
            return d
        if d > dist[(x, y)]:
            continue
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                nx, ny = x + dx, y + dy
                if (dx, dy) == (0, 0) or not (0 <= nx < grid.shape[0] and 0 <= ny < grid.shape[1]) or grid[nx, ny]:
                    continue
                if dx and dy and (grid[x + dx, y] or grid[x, y + dy]):
                    continue
                nd = d + math.hypot(dx, dy)
                if nd < dist.get((nx, ny), math.inf):
                    dist[(nx, ny)] = nd
                    heapq.heappush(heap, (nd, (nx, ny)))
    return math.inf


def test_astar_goes_around_a_wall_by_the_shortest_way() -> None:
    grid = np.zeros((11, 11), dtype=bool)
    grid[5, 0:9] = True  # a wall at x = 5 from y = 0 to 8: the gap is at y = 9, 10
    path = astar(grid, (0, 0), (10, 0))
    assert path is not None and all(not grid[c] for c in path)
    assert max(c[1] for c in path) >= 9
    assert path_length(path) == pytest.approx(dijkstra_length(grid, (0, 0), (10, 0)))
    rng = np.random.default_rng(0)
    for _ in range(20):  # random maps: A* and Dijkstra agree
        grid = rng.random((25, 25)) < 0.25
        grid[0, 0] = grid[24, 24] = False
        path = astar(grid, (0, 0), (24, 24))
        want = dijkstra_length(grid, (0, 0), (24, 24))
        assert (path is None) == math.isinf(want)
        if path is not None:
            assert path_length(path) == pytest.approx(want)
    grid = np.zeros((11, 11), dtype=bool)
    grid[5, :] = True
    assert astar(grid, (0, 0), (10, 0)) is None


def test_astar_respects_inflation() -> None:
    m = Mission.from_file(MISSIONS / "reference.toml")
    inflate = m.planner.safe_distance_m + 10.0
    (x0, y0), (x1, y1) = m.uav.geofence_m
    nx, ny = int((x1 - x0) / 10) + 1, int((y1 - y0) / 10) + 1
    grid = blocked_grid(m.obstacles, inflate, x0, y0, nx, ny, 10.0)
    path = astar(grid, (20, 20), (120, 40))
    assert path is not None
    pts = np.array([[x0 + 10 * i, y0 + 10 * j, 0.0] for i, j in path])
    for ob in m.obstacles:
        assert np.hypot(pts[:, 0] - ob.center_m[0], pts[:, 1] - ob.center_m[1]).min() >= ob.radius_m + inflate - 1e-9


def test_dwa_window_is_reachable_and_within_the_limits() -> None:
    cfg = DwaConfig()
    a0 = np.array([3.0, -2.0, 0.5])
    cands = window(a0, cfg, 5.0)
    reach = cfg.max_jerk_m_s3 * cfg.control_period_s
    assert len(cands) > 20
    assert np.all(np.linalg.norm(cands, axis=1) <= 5.0 + 1e-9)
    # every candidate is within reach of the current acceleration (scaling only moves towards it)
    assert np.all(np.abs(cands - a0).max(axis=1) <= reach + np.linalg.norm(a0) + 1e-9)


def test_dwa_window_unscaled_is_the_sorted_distinct_grid() -> None:
    """The window's shortcut when no candidate needs scaling (no sort) gives the distinct rows in numpy's order."""
    cfg = DwaConfig()
    a0 = np.array([0.4, -0.2, 0.1])
    cands = window(a0, cfg, 100.0)
    general = np.unique(np.round(a0 + _offsets(cfg), 9), axis=0)
    assert cands.shape == (cfg.samples_xy**2 * cfg.samples_z, 3)
    np.testing.assert_array_equal(cands, general)


def test_dwa_window_scaled_is_the_sorted_distinct_scaled_grid() -> None:
    """Where rows are scaled back to a_max (some onto the same point), the window is numpy's unique rows."""
    cfg = DwaConfig()
    sizes = []
    for a0, a_max in ((np.array([3.0, -2.0, 0.5]), 5.0), (np.zeros(3), 2.0), (np.array([0.0, 0.0, 4.9]), 5.0)):
        grid = a0 + _offsets(cfg)
        norm = np.linalg.norm(grid, axis=1)
        assert norm.max() > a_max
        expected = np.unique(np.round(grid * np.minimum(1.0, a_max / np.maximum(norm, 1e-9))[:, None], 9), axis=0)
        got = window(a0, cfg, a_max)
        np.testing.assert_array_equal(got, expected)
        sizes.append(len(got))
    assert min(sizes) < len(_offsets(cfg))  # rows on one ray from a0 scaled onto one point: kept once


def test_dwa_candidate_rollouts_agree_with_the_kinematic_rollout() -> None:
    """Each candidate's planes (the affine form) against kinematics.rollout of its jerk for one period, then the
    target acceleration held, from a moving start."""
    m = Mission.from_file(MISSIONS / "reference.toml")
    planner = DwaPlanner(m)
    cfg, dt = planner.cfg, m.planner.slot_s
    per, steps = round(cfg.control_period_s / dt), round(cfg.horizon_s / dt)
    start = KinematicState(np.array([10.0, -5.0, 20.0]), np.array([3.0, 1.0, -0.5]), np.array([1.0, -2.0, 0.5]))
    targets = window(start.acceleration_m_s2, cfg, m.uav.max_accel_m_s2)
    pos, vel = kernel.rollouts(
        start.position_m, start.velocity_m_s, start.acceleration_m_s2, targets, cfg.control_period_s, dt, steps
    )
    jerk = (targets - start.acceleration_m_s2) / cfg.control_period_s
    assert pos.shape == vel.shape == (len(targets), 3, steps)
    for c in range(0, len(targets), 7):
        seq = np.vstack([np.tile(jerk[c], (per, 1)), np.zeros((steps - per, 3))])
        traj = rollout(start, seq, dt)
        np.testing.assert_allclose(pos[c].T, traj.position_m[1:], rtol=0, atol=1e-9)
        np.testing.assert_allclose(vel[c].T, traj.velocity_m_s[1:], rtol=0, atol=1e-9)
        np.testing.assert_allclose(traj.acceleration_m_s2[-1], targets[c], atol=1e-9)


def test_dwa_plan_never_leaves_the_window_or_enters_an_obstacle() -> None:
    m = Mission.from_file(MISSIONS / "reference.toml")
    req = PlanRequest.initial(m, oracle=True)
    planner = DwaPlanner(m)
    plan = planner.plan(req)
    assert plan.usable
    traj = plan.trajectory
    cfg = planner.cfg
    per = round(cfg.control_period_s / m.planner.slot_s)
    dock_from = traj.slots - cfg.dock_slots
    jerks = traj.jerk_m_s3[:dock_from].reshape(-1, per, 3)
    assert np.all(jerks == jerks[:, :1, :])  # one command per control period
    assert np.abs(jerks).max() <= cfg.max_jerk_m_s3 * 2 + 1e-6  # the window's corner: reach per axis / period
    assert clearance_m(traj.position_m, m.obstacles, m.planner.safe_distance_m).min() >= 0.0
    assert np.linalg.norm(traj.acceleration_m_s2, axis=1).max() <= m.uav.max_accel_m_s2 + 1e-6
    assert np.linalg.norm(traj.velocity_m_s, axis=1).max() <= m.uav.max_speed_m_s + 1e-6


def test_dock_ends_exactly_at_rest() -> None:
    state = KinematicState(np.array([998.0, 201.0, 59.0]), np.array([0.8, -0.3, 0.1]), np.array([0.2, 0.0, 0.0]))
    traj = rollout(state, dock(state, np.array([1000.0, 200.0, 60.0]), 30, 0.1), 0.1)
    np.testing.assert_allclose(traj.position_m[-1], [1000.0, 200.0, 60.0], atol=1e-9)
    np.testing.assert_allclose(traj.velocity_m_s[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(traj.acceleration_m_s2[-1], 0.0, atol=1e-9)
