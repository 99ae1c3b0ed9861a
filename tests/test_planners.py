"""Planners: every implementation against the protocol, and oracle plans checked
by the independent code in ``checks.py`` (not the optimizer's constraints)."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
from checks import expected_data_bits, expected_rate_bps, violations
from conftest import MISSIONS, mission_dict

from companion.model.mission import Mission, VisitingOrder
from companion.planning.corridor import build_legs, visit_order
from companion.planning.kinematic import kinematic_limit
from companion.planning.plan import SolveStatus, fallback
from companion.planning.planners import PLANNERS, Planner, cold_replan, make_planner
from companion.planning.sca import iteration
from companion.planning.sca.convex import ConvexSubproblem, intervals_for
from companion.planning.sca.grids import FAST_GRID
from companion.planning.sca.horizons import capped
from companion.planning.sca.planner import (
    COLD_REPLAN_TOLERANCE,
    IMPROVEMENT,
    LONG_GRID_AFTER_S,
    SHORTEN_EVERY,
    SHORTEN_EVERY_MAX,
    gallop_horizons,
)
from companion.planning.scene import PlanRequest

REFERENCE = MISSIONS / "reference.toml"


@pytest.fixture(scope="module")
def reference() -> Mission:
    return Mission.from_file(REFERENCE)


@pytest.fixture(scope="module", params=PLANNERS)
def planned(request: pytest.FixtureRequest, reference: Mission) -> tuple[Planner, PlanRequest, object]:
    planner = make_planner(request.param, reference)
    req = PlanRequest.initial(reference, oracle=True)
    return planner, req, planner.plan(req)


def test_protocol_plan(planned: tuple) -> None:
    planner, req, plan = planned
    assert isinstance(planner, Planner)
    assert plan.planner == planner.name
    assert plan.status in (SolveStatus.OPTIMAL, SolveStatus.FEASIBLE), plan.detail
    data = plan.to_json(req.mission)
    assert violations(mission_dict(REFERENCE), data) == []
    # no longer than the paper's K (rounded up to the planner's 1 s search grid)
    assert plan.lower_bound_s <= plan.mission_time_s <= math.ceil(plan.paper_slots / 10) + 1e-9
    assert plan.iterations >= 1 and plan.solve_time_s > 0.0


def test_protocol_replan_continues_from_the_given_state(planned: tuple) -> None:
    planner, req, plan = planned
    # A plan on the paper's 0.1 s grid accelerates right up to the speed limit; while it does, its state cannot be
    # continued on the 1 s replan grid (constant jerk over a second overshoots), so replans of the fine-grid
    # planners are tried from cruise. In flight the loop keeps such a plan until a warm replan verifies.
    fine = getattr(planner, "fine", None) is not None
    t = 10.0 if fine else 5.0
    state = plan.trajectory.sample(t)
    warm_req = replace(req, start=state, t0_s=t)
    new = planner.replan(warm_req, plan)
    if not new.usable:  # a warm start may fail to verify: the flight loop then plans cold, as here
        assert new.status is SolveStatus.FAILED and "warm" in new.detail
        new = cold_replan(planner, warm_req)
    assert new.usable, new.detail
    np.testing.assert_allclose(new.trajectory.position_m[0], state.position_m, atol=1e-9)
    np.testing.assert_allclose(new.trajectory.velocity_m_s[0], state.velocity_m_s, atol=1e-9)
    np.testing.assert_allclose(new.trajectory.acceleration_m_s2[0], state.acceleration_m_s2, atol=1e-9)
    assert new.t0_s == t
    # the new plan flies on to the end at rest within the limits
    bad = [v for v in violations(mission_dict(REFERENCE), new.to_json(req.mission)) if "start" not in v]
    assert [v for v in bad if not v.startswith("node")] == []


_ORACLE_PLANS: dict[float, object] = {}


def oracle_plan(power_mw: float):
    """The reference mission's oracle plan at a node power (solved once per test process)."""
    if power_mw not in _ORACLE_PLANS:
        mission = Mission.from_file(REFERENCE).with_node_power(power_mw)
        _ORACLE_PLANS[power_mw] = make_planner("cfc-sca", mission).plan(PlanRequest.initial(mission, oracle=True))
    return _ORACLE_PLANS[power_mw]


@pytest.mark.slow
@pytest.mark.parametrize("power_mw", [100.0, 200.0, 500.0])
def test_oracle_reference_plan_meets_every_constraint(power_mw: float) -> None:
    mission = Mission.from_file(REFERENCE).with_node_power(power_mw)
    plan = oracle_plan(power_mw)
    assert plan.usable, plan.detail
    data = plan.to_json(mission)
    truth = mission_dict(REFERENCE, power_mw)
    assert violations(truth, data) == []
    # the planner's own bookkeeping agrees with the independent channel code
    assert expected_data_bits(truth, data)["n1"] == pytest.approx(data["expected_bits"]["n1"], rel=1e-9)
    # and the minimum-time search beat the paper's K, and says how (every probe: horizon, grid, outcome)
    assert plan.trajectory.slots < plan.paper_slots
    search = data["search"]
    assert search and any(p["feasible"] for p in search) and min(p["grid_s"] for p in search) == pytest.approx(0.1)


@pytest.mark.slow
def test_oracle_time_is_non_increasing_in_power_and_reaches_the_kinematic_limit() -> None:
    times = {w: oracle_plan(w).mission_time_s for w in (100.0, 200.0, 500.0)}
    assert times[100.0] + 1e-9 >= times[200.0] and times[200.0] + 1e-9 >= times[500.0], times
    assert abs(times[500.0] - round(times[500.0])) > 1e-6, "quantised to whole seconds"
    limit = kinematic_limit(Mission.from_file(REFERENCE)).time_s
    assert oracle_plan(500.0).kinematic_limit_s == pytest.approx(limit)
    assert limit <= times[500.0] <= 1.04 * limit


@pytest.mark.slow
def test_oracle_multi_node_plan_meets_every_constraint() -> None:
    """The planner that flies (the paper's grid, ``cfc-sca``, is checked on the reference mission above: on
    multi-node its builds and solves took 150-250 s of CI's time)."""
    path = MISSIONS / "multi-node.toml"
    mission = Mission.from_file(path)
    plan = make_planner("cfc-sca-fast", mission).plan(PlanRequest.initial(mission, oracle=True))
    assert plan.usable, plan.detail
    assert violations(mission_dict(path), plan.to_json(mission)) == []


def test_replans_keep_the_arrival_they_were_given(reference: Mission) -> None:
    """Warm replans 1.3 s apart on the reference mission, each owed what the flight so far has not collected
    (checks.py's count), end within one 1 s interval of the first plan's arrival. A horizon of whole intervals
    ends up to an interval after the arrival it keeps; measured from each plan's own arrival, that rounding piled
    up (52.1 s after these eight, against the first plan's 51.0 s)."""
    truth = mission_dict(REFERENCE)
    planner = make_planner("cfc-sca-fast", reference)
    req = PlanRequest.initial(reference, oracle=True)
    plan = planner.plan(req)
    assert plan.usable, plan.detail
    h_s = planner.coarse.interval_slots * reference.planner.slot_s
    owed, flown, since = req.remaining_bits.copy(), plan, 0.0
    for t in 5.0 + 1.3 * np.arange(8):
        owed = owed - _collected(truth, flown.to_json(reference), since, float(t))
        warm = replace(req, start=flown.trajectory.sample(t - flown.t0_s), t0_s=float(t), remaining_bits=owed)
        flown = planner.replan(warm, flown)
        assert flown.status is SolveStatus.FEASIBLE, flown.detail
        since = float(t)
    assert flown.mission_time_s <= plan.mission_time_s + h_s + 1e-6, (flown.mission_time_s, plan.mission_time_s)


def test_tries_to_arrive_earlier_back_off_after_each_that_fails(reference: Mission) -> None:
    """Sixteen warm replans 1 s apart on the reference mission: the ones that first try an interval less (a probe
    shorter than the next) come at replans 5, then after gaps that double after each try that does not verify
    and return to 5 after one that does; and at least one does not verify here, so the doubling is exercised
    (every fifth replan tried, nine of them failing, before)."""
    truth = mission_dict(REFERENCE)
    planner = make_planner("cfc-sca-fast", reference)
    req = PlanRequest.initial(reference, oracle=True)
    plan = planner.plan(req)
    assert plan.usable, plan.detail
    grid = planner.grid_of(plan)
    owed, flown, since = req.remaining_bits.copy(), plan, 0.0
    tried: dict[int, bool] = {}  # replan number → whether its earlier try verified
    for count, t in enumerate(3.0 + np.arange(16), start=1):
        owed = owed - _collected(truth, flown.to_json(reference), since, float(t))
        warm = replace(req, start=flown.trajectory.sample(t - flown.t0_s), t0_s=float(t), remaining_bits=owed)
        keep = intervals_for(flown.target_arrival_s - float(t), reference, grid)  # what the replan keeps
        flown = planner.replan(warm, flown)
        assert flown.usable, flown.detail
        slots, _, verified = flown.probes[0]
        if slots < keep * grid.interval_slots:
            tried[count] = bool(verified)
        since = float(t)
    expected, gap, at = [], SHORTEN_EVERY, SHORTEN_EVERY
    while at <= 16:
        expected.append(at)
        gap = SHORTEN_EVERY if tried.get(at, True) else min(2 * gap, SHORTEN_EVERY_MAX)
        at += gap
    assert list(tried) == expected, (tried, expected)
    assert not all(tried.values()), tried


def test_a_fatrop_iterate_that_passes_the_check_is_flown_without_ipopt(
    reference: Mission, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Thirty warm replans 1 s apart on the reference mission: where fatrop gives up on a subproblem (its line
    search) but its last iterate passes the independent check, the iterate is kept and IPOPT is not called for
    it; at least one such here (9 of 49 fatrop solves gave up on replans like these). Every replan is flown-ready
    by checks.py's own count: no limit broken, the data owed collected."""
    events: list[tuple[str, bool]] = []
    solve, check = ConvexSubproblem.solve, iteration.check

    def spy_solve(self, sp, x0, solvers=None):
        sol = solve(self, sp, x0, solvers)
        events.append(("+".join(solvers) if solvers else "default", sol.ok))
        return sol

    def spy_check(*args):
        out = check(*args)
        events.append(("check", bool(out.feasible)))
        return out

    monkeypatch.setattr(ConvexSubproblem, "solve", spy_solve)
    monkeypatch.setattr(iteration, "check", spy_check)
    truth = mission_dict(REFERENCE)
    planner = make_planner("cfc-sca-fast", reference)
    req = PlanRequest.initial(reference, oracle=True)
    flown, owed, since = planner.plan(req), req.remaining_bits.copy(), 0.0
    assert flown.usable, flown.detail
    events.clear()
    for t in 3.0 + np.arange(30):
        owed = owed - _collected(truth, flown.to_json(reference), since, float(t))
        warm = replace(req, start=flown.trajectory.sample(t - flown.t0_s), t0_s=float(t), remaining_bits=owed)
        flown = planner.replan(warm, flown)
        assert flown.status is SolveStatus.FEASIBLE, flown.detail
        data = flown.to_json(reference)
        # checks.py's data entries count the mission's data from the plan's start: the owed bits are checked below
        assert [v for v in violations(truth, data) if "start" not in v and not v.startswith("node")] == [], t
        got = expected_data_bits(truth, data)
        assert all(got[n["id"]] >= b * (1 - 1e-6) for n, b in zip(truth["nodes"], owed, strict=True)), (t, got)
        since = float(t)
    kept = [
        i
        for i, (what, ok) in enumerate(events[:-1])
        if what == "fatrop" and not ok and events[i + 1] == ("check", True)
    ]
    assert kept, events
    assert all(i + 2 >= len(events) or events[i + 2][0] != "ipopt" for i in kept), events
    assert all(what != "default" for what, _ in events), "warm replans solve fatrop first, then IPOPT if needed"


def test_ipopt_takes_over_from_fatrops_last_iterate(reference: Mission, monkeypatch: pytest.MonkeyPatch) -> None:
    """Where fatrop gives up and its last iterate does not pass the check, IPOPT starts from that iterate, not from
    the guess fatrop was given (from the guess, IPOPT converged in 12 of 29 solves on random-1-0104's first plan and
    cold replans, against 16 from the iterate). The reference mission's cold plan has such a hand-over (its direct
    seed's improving try)."""
    calls: list[tuple[tuple[str, ...], np.ndarray, object]] = []
    solve = ConvexSubproblem.solve

    def spy_solve(self, sp, x0, solvers=None):
        sol = solve(self, sp, x0, solvers)
        calls.append((tuple(solvers or self.solvers), np.array(x0, copy=True), sol))
        return sol

    monkeypatch.setattr(ConvexSubproblem, "solve", spy_solve)
    plan = make_planner("cfc-sca-fast", reference).plan(PlanRequest.initial(reference, oracle=True))
    assert plan.usable, plan.detail
    handovers = [
        (before, after)
        for before, after in itertools.pairwise(calls)
        if before[0] == ("fatrop",) and not before[2].ok and after[0][0].startswith("ipopt")
    ]
    assert handovers, [(c[0], c[2].ok) for c in calls]
    for (_, guess, fatrop), (_, start, _) in handovers:
        assert np.all(np.isfinite(fatrop.x))
        assert np.array_equal(start, fatrop.x)
        assert not np.array_equal(start, guess)


def test_impossible_mission_fails_and_is_not_usable(reference: Mission) -> None:
    # a node too weak to ever clear the threshold near its jammers
    mission = reference.with_node_power(1e-4)
    plan = make_planner("cfc-sca-fast", mission).plan(PlanRequest.initial(mission, oracle=True))
    assert plan.status is SolveStatus.FAILED and not plan.usable
    assert plan.detail


def test_the_sca_reference_and_guess_are_held_in_the_geofence_and_altitude_band(reference: Mission) -> None:
    """A corridor path follows a node's prediction, which may leave the geofence (random-1-0076's path followed n5
    out by up to 282 m): the subproblem's reference and its state guess are held inside the box it constrains."""
    planner = make_planner("cfc-sca-fast", reference)
    (x0, y0), (x1, y1) = reference.uav.geofence_m
    u = reference.uav
    corners = np.array([[0.0, 0.0, 60.0], [x1 + 300.0, 0.0, 60.0], [x1 + 300.0, y0 - 200.0, 5.0], [0.0, 0.0, 400.0]])
    path = np.vstack([np.linspace(a, b, 200, endpoint=False) for a, b in itertools.pairwise(corners)])
    prob = planner.problem(planner.coarse, 20)
    ref, states = iteration.reference(reference, prob, 20, path)
    for pts in (ref, states[:, :3]):
        assert np.all(pts[:, 0] >= x0) and np.all(pts[:, 0] <= x1)
        assert np.all(pts[:, 1] >= y0) and np.all(pts[:, 1] <= y1)
        assert np.all(pts[:, 2] >= u.min_alt_m) and np.all(pts[:, 2] <= u.max_alt_m)
    assert np.isclose(ref[:, 0].max(), prob.box_hi_m[0])  # held at the box's edge, not dropped: the shape stays


@pytest.mark.parametrize("grid", ["coarse", "long"])
def test_the_coarse_grid_keeps_its_check_points_in_by_what_a_trajectory_bulges_between_them(
    reference: Mission, grid: str
) -> None:
    """Between two check points Δ apart a trajectory with |a| ≤ a_max strays at most a_max·Δ²/8 past their chord:
    the coarse grid's box must sit that far inside the geofence and the altitude band, or a plan that rides the
    fence is refused on the slot grid (random-1-0000: "warm replan not verified: leaves the geofence"). The long
    grid's check points are twice as far apart."""
    planner = make_planner("cfc-sca-fast", reference)
    prob = planner.problem(getattr(planner, grid), 20)
    spacing_s = prob.h_s / prob.points_per_interval
    bulge_m = reference.uav.max_accel_m_s2 * spacing_s**2 / 8.0
    (x0, y0), (x1, y1) = reference.uav.geofence_m
    u = reference.uav
    inside_lo = prob.box_lo_m - np.array([x0, y0, u.min_alt_m])
    inside_hi = np.array([x1, y1, u.max_alt_m]) - prob.box_hi_m
    assert np.all(inside_lo >= bulge_m) and np.all(inside_hi >= bulge_m)


def test_a_plan_starts_and_ends_on_the_limits_and_rides_the_fence(reference: Mission) -> None:
    """Start at the altitude floor, end on the geofence's edge at the floor, the node beyond the fence: a cold plan
    is found (the box's margin gives way at the pinned start and end) and the independent check passes it."""
    data = mission_dict(REFERENCE)
    data["obstacles"] = []
    data["uav"]["geofence_m"] = [[-200.0, -200.0], [1200.0, 300.0]]  # n1 starts at y = 350 m, 50 m beyond
    data["uav"]["start_m"] = [0.0, 0.0, 10.0]
    data["uav"]["end_m"] = [1000.0, 299.9, 10.0]
    mission = Mission.from_dict(data)
    plan = make_planner("cfc-sca-fast", mission).plan(PlanRequest.initial(mission, oracle=True))
    assert plan.usable, plan.detail
    out = plan.to_json(mission)
    assert violations(data, out) == []
    assert expected_data_bits(data, out)["n1"] >= data["nodes"][0]["data_bits"]
    position_m = np.asarray(out["position_m"])
    assert position_m[:, 1].max() > 299.5  # it does ride the fence


def test_a_cold_plan_searches_no_horizon_longer_than_the_time_left(reference: Mission) -> None:
    """A mission nothing verifies on widens the search past the initial path's horizon; with the time the
    flight has left given (``max_duration_s``), no probe goes past it."""
    mission = reference.with_node_power(1e-4)
    req = PlanRequest.initial(mission, oracle=True)
    slot_s = mission.planner.slot_s
    unbounded = make_planner("cfc-sca-fast", mission).plan(req)
    limit_s = 0.5 * max(p[0] for p in unbounded.probes) * slot_s  # half the longest horizon it searched
    bounded = make_planner("cfc-sca-fast", mission).plan(replace(req, max_duration_s=limit_s))
    assert not bounded.usable and bounded.probes
    assert max(p[0] for p in bounded.probes) * slot_s <= limit_s + 1e-9
    assert bounded.detail


@pytest.mark.slow
def test_a_prediction_that_carries_a_node_out_of_reach_is_no_evidence_the_mission_cannot_be_done(
    reference: Mission,
) -> None:
    """A failed first plan ends the flight when it comes with evidence; evidence that holds on the prediction
    only (here a node extrapolated out of the geofence at 60 m/s) is not given: the flight retries instead."""
    from companion.model.motion import ConstantVelocity
    from companion.planning.feasibility import infeasible_reasons

    req = PlanRequest.initial(reference)
    node_m = np.asarray(reference.nodes[0].position_m, dtype=float)
    fleeing = replace(req, nodes=(ConstantVelocity(node_m, (60.0, 0.0, 0.0)),), max_duration_s=60.0)
    assert infeasible_reasons(fleeing, 600.0)  # the prediction alone shows it out of reach
    plan = make_planner("cfc-sca-fast", reference).plan(fleeing)
    assert not plan.usable
    assert not plan.detail.startswith("infeasible"), plan.detail
    # a node that cannot clear the threshold anywhere is evidence either way
    weak = reference.with_node_power(1e-4)
    weak_req = replace(PlanRequest.initial(weak), nodes=fleeing.nodes, max_duration_s=60.0)
    assert make_planner("cfc-sca-fast", weak).plan(weak_req).detail.startswith("infeasible")


def test_a_request_rejects_a_time_limit_that_is_not_positive(reference: Mission) -> None:
    with pytest.raises(ValueError, match="max_duration_s"):
        replace(PlanRequest.initial(reference), max_duration_s=0.0)


def test_unknown_planner_is_a_clear_error(reference: Mission) -> None:
    from companion.planning.planners import PlannerError

    with pytest.raises(PlannerError, match="unknown planner"):
        make_planner("teleport", reference)


def test_a_process_keeps_the_builds_of_its_last_missions_only(reference: Mission) -> None:
    import gc
    import weakref

    from companion.planning.sca import convex

    convex.forget_built()  # as a new process starts: what earlier tests of this worker built does not count
    cfg = convex.ScaConfig(interval_slots=10)
    missions = [
        replace(reference, planner=replace(reference.planner, safe_distance_m=10.0 + k)) for k in range(3)
    ]  # three shapes: safe_distance_m is part of what a build depends on
    first = convex.subproblem(missions[0], 6, cfg)
    assert convex.subproblem(missions[0], 6, cfg) is first  # built once
    gone = weakref.ref(first)
    second = convex.subproblem(missions[1], 6, cfg)
    del first
    gc.collect()
    assert gone() is not None  # two missions are kept
    convex.subproblem(missions[2], 6, cfg)
    gc.collect()
    assert gone() is None  # the oldest was freed
    assert convex.subproblem(missions[1], 6, cfg) is second


def test_the_gallop_probes_growing_horizons_below_the_upper_end() -> None:
    """Known answers: 1.1, 1.25, 1.5 and 2 × where the fastest path fell short, each at least one more than the
    last, none at or above the upper end."""
    assert gallop_horizons(36, 163) == [40, 45, 54, 72]
    assert gallop_horizons(36, 72) == [40, 45, 54]
    assert gallop_horizons(3, 100) == [4, 5, 6, 7]  # 1.1 × 3 rounds up to 4, then one more each
    assert gallop_horizons(10, 11) == []


def test_the_idle_builds_come_in_the_order_a_first_plan_asks_for_them(
    reference: Mission, monkeypatch: pytest.MonkeyPatch
) -> None:
    """After the build before flight, the builds deferred to the idle time are the gallop's horizons in the order
    it probes them, then the upper end, then the improving IPOPT, and only then the sizes below the search's
    lower end (which only replans near the end use); a first plan's probes above what was built before flight
    ask for the gallop's sizes in that same order. After the first plan, what is left above its size is dropped."""
    from companion.flight import plancache
    from companion.planning.sca import convex, horizons

    convex.forget_built()
    planner = make_planner("cfc-sca-fast", reference)
    req = PlanRequest.initial(reference, oracle=True)
    plancache.prepare(planner, req)
    cfg = planner.cold_grid(req)
    before = {n for n in convex.ladder_sizes(400) if convex.is_built(reference, n, cfg)}
    order: list[tuple[int, str | None]] = []
    init, build_solver = ConvexSubproblem.__init__, ConvexSubproblem.build_solver

    def spy_init(self, mission, n, config, *args, **kwargs):
        init(self, mission, n, config, *args, **kwargs)
        order.append((self.n, None))

    def spy_build(self, solver):
        order.append((self.n, solver))
        return build_solver(self, solver)

    monkeypatch.setattr(ConvexSubproblem, "__init__", spy_init)
    monkeypatch.setattr(ConvexSubproblem, "build_solver", spy_build)
    plancache.build_deferred(planner)
    subproblems = [n for n, solver in order if solver is None]
    solvers = [i for i, (_, solver) in enumerate(order) if solver is not None]
    lowest = convex.ladder_size(horizons.lowest(req, cfg))
    small = [i for i, (n, solver) in enumerate(order) if solver is None and n < lowest]
    assert small and solvers and max(solvers) < min(small)
    searched = [n for n in subproblems if n >= lowest]
    seed = intervals_for(kinematic_limit(reference, req.start.position_m).time_s, reference, cfg) + 1
    gallop = list(dict.fromkeys(convex.ladder_size(n) for n in gallop_horizons(seed, 10**6)))
    expected = [n for n in gallop if n not in before]
    assert expected and searched[: len(expected)] == expected
    # the plan's own probes above what was built before flight: the first deferred size first
    plan = planner.plan(req)
    probed = [convex.ladder_size(math.ceil(k / g)) for k, g, _ in plan.probes]
    assert next(n for n in probed if n not in before) == searched[0]
    planner.defer_replans(plan)
    top = convex.ladder_size(intervals_for(plan.trajectory.duration_s, reference, cfg))
    assert all(n <= top for _, n, _ in planner._deferred)


def test_a_first_plan_after_the_idle_builds_builds_no_solver_and_its_improving_ipopt_is_capped(
    reference: Mission, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The reference mission's first plan, made after the build before flight and the builds it defers (as the
    companion's comes after them): it creates no solver (the IPOPT its improving tries hand over to was built in
    the idle time; creating it took 0.15 s of this plan), and those tries stop at ``improve_max_iter``, not at
    the cap of the IPOPT that a search's probes hand over to (the direct seed's try at 50 intervals runs to it)."""
    from companion.flight import plancache
    from companion.planning.sca import convex

    convex.forget_built()  # as a new process starts
    planner = make_planner("cfc-sca-fast", reference)
    req = PlanRequest.initial(reference, oracle=True)
    plancache.prepare(planner, req)
    plancache.build_deferred(planner)
    created: list[tuple[int, str]] = []
    improving: list[int] = []
    function, solve = ConvexSubproblem._function, ConvexSubproblem.solve

    def spy_function(self, solver):
        if not self.has_solver(solver):
            created.append((self.n, solver))
        return function(self, solver)

    def spy_solve(self, sp, x0, solvers=None):
        sol = solve(self, sp, x0, solvers)
        if solvers == [convex.IPOPT_IMPROVE]:
            improving.append(sol.iterations)
        return sol

    monkeypatch.setattr(ConvexSubproblem, "_function", spy_function)
    monkeypatch.setattr(ConvexSubproblem, "solve", spy_solve)
    plan = planner.plan(req)
    assert plan.usable, plan.detail
    assert created == []
    cfg = planner.cold_grid(req)
    assert cfg.improve_max_iter < cfg.fallback_max_iter
    assert improving, "no improving try handed over to IPOPT"
    assert max(improving) <= cfg.improve_max_iter, improving


@pytest.mark.slow
def test_the_search_gallops_up_to_the_horizon_the_bisection_down_finds(
    reference: Mission, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two ways to the minimum-time horizon agree: galloping up from where the fastest path falls short of the
    data, and bisecting down from the seeds' horizons; the first probes no horizon past twice the fastest
    path's, the second none past the shorter seed's (Algorithm 1's initial path or the direct one)."""
    from companion.planning.corridor import direct_initial_path
    from companion.planning.obstacles import correct
    from companion.planning.sca import planner as sca_planner
    from companion.planning.sca.convex import intervals_for

    req = PlanRequest.initial(reference, oracle=True)
    up = make_planner("cfc-sca-fast", reference).plan(req)
    monkeypatch.setattr(sca_planner, "GALLOP", ())
    down = make_planner("cfc-sca-fast", reference).plan(req)
    assert up.usable and down.usable
    assert up.mission_time_s == pytest.approx(down.mission_time_s, abs=1e-6)
    slot_s = reference.planner.slot_s
    limit_s = up.kinematic_limit_s
    assert limit_s is not None and not any(p[2] for p in up.probes[:1])  # the fastest path alone is short of data
    assert max(p[0] for p in up.probes) * slot_s <= 2.0 * limit_s + 1.0
    coarse = FAST_GRID
    seeds = [
        intervals_for(k * slot_s, reference, coarse)
        for k in (down.paper_slots, correct(direct_initial_path(req), req).slots)
    ]
    assert max(p[0] for p in down.probes) == min(seeds) * coarse.interval_slots


@pytest.mark.slow
def test_a_cold_replan_in_flight_stops_within_its_tolerance_of_the_full_search(reference: Mission) -> None:
    """From the same moving start, a cold replan (bisection to :data:`COLD_REPLAN_TOLERANCE` of its horizon, no
    polish) and a first plan's full search (bisection to the interval, polished) agree to within the tolerance;
    the cold one solves less, and its plan meets every constraint by the independent checks."""
    planner = make_planner("cfc-sca-fast", reference)
    req = PlanRequest.initial(reference, oracle=True)
    plan = planner.plan(req)
    t = 5.0
    owed = req.remaining_bits * 2.0  # more than the plan collects: the search must find a longer horizon
    warm = replace(req, start=plan.trajectory.sample(t), t0_s=t, remaining_bits=owed)
    full = planner.plan(warm)
    cold = cold_replan(planner, warm)
    assert full.usable and cold.usable, (full.detail, cold.detail)
    interval_s = FAST_GRID.interval_slots * reference.planner.slot_s
    assert full.mission_time_s - 1e-6 <= cold.mission_time_s
    assert cold.mission_time_s <= full.mission_time_s * (1.0 + COLD_REPLAN_TOLERANCE) + interval_s + 1e-6
    assert cold.iterations < full.iterations
    truth = mission_dict(REFERENCE)
    data = cold.to_json(reference)
    bad = [v for v in violations(truth, data) if "start" not in v]
    assert [v for v in bad if not v.startswith("node")] == []
    assert expected_data_bits(truth, data)["n1"] >= 0.99 * owed[0]  # the true motion: the oracle's


def test_warm_attempts_capped_at_the_time_left() -> None:
    # horizons past the cap become one attempt at the cap, in the first one's place, with the most SCA steps
    assert capped([(9, 1), (10, 1), (11, 2), (12, 3)], 10) == [(9, 1), (10, 3)]
    assert capped([(10, 1), (11, 2), (12, 3)], 20) == [(10, 1), (11, 2), (12, 3)]
    assert capped([(4, 1), (5, 2)], 1) == [(1, 2)]


@pytest.mark.slow
def test_a_warm_replan_short_of_data_never_plans_past_the_time_left(reference: Mission) -> None:
    planner = make_planner("cfc-sca-fast", reference)
    req = PlanRequest.initial(reference, oracle=True)
    plan = planner.plan(req)
    assert plan.usable, plan.detail
    t = 5.0
    left_s = plan.trajectory.duration_s - t + 1.0  # one second past the plan's own arrival
    # four times the data: not collectable, so the replan stretches its horizon, and the least short attempt flies
    warm = replace(
        req, start=plan.trajectory.sample(t), t0_s=t, remaining_bits=req.remaining_bits * 4.0, max_duration_s=left_s
    )
    new = planner.replan(warm, plan)
    assert new.status is SolveStatus.IMPROVED, new.detail
    assert new.trajectory.duration_s <= left_s + 1e-9
    bad = [v for v in violations(mission_dict(REFERENCE), new.to_json(reference)) if "start" not in v]
    assert [v for v in bad if not v.startswith("node")] == []
    # with the time, the same replan stretches past it: the cap is what holds it
    stretched = planner.replan(replace(warm, max_duration_s=600.0), plan)
    assert stretched.trajectory.duration_s > left_s + 1.0


@pytest.mark.slow
def test_a_replan_short_of_data_is_flown_when_it_misses_less_than_the_plan_it_replaces(
    reference: Mission,
) -> None:
    planner = make_planner("cfc-sca-fast", reference)
    req = PlanRequest.initial(reference, oracle=True)
    plan = planner.plan(req)
    assert plan.usable, plan.detail
    t = 5.0
    owed = req.remaining_bits * 4.0  # four times the data the plan was made for: a warm replan cannot collect it all
    warm = replace(req, start=plan.trajectory.sample(t), t0_s=t, remaining_bits=owed)
    truth = mission_dict(REFERENCE)

    def missing(p: object) -> float:  # counted by the independent channel code, on the true motion
        got = expected_data_bits(truth, p.to_json(reference))["n1"]  # type: ignore[attr-defined]
        return max(float(owed[0]) - got, 0.0)

    new = planner.replan(warm, plan)
    kept = fallback(plan, warm, 0.0, "")  # the plan flown on from t, which the loop flies when a replan fails
    assert new.status is SolveStatus.IMPROVED and new.usable, new.detail
    assert missing(new) > 0.0
    assert missing(new) <= (1.0 - IMPROVEMENT) * missing(kept)
    # within every limit, from the replan's start (not the mission's) to the end at rest
    bad = [v for v in violations(truth, new.to_json(reference)) if "start" not in v]
    assert [v for v in bad if not v.startswith("node")] == []
    np.testing.assert_allclose(new.trajectory.position_m[0], warm.start.position_m, atol=1e-9)
    # owed what it can collect, the same replan is feasible, not merely improved
    assert planner.replan(replace(warm, remaining_bits=req.remaining_bits * 0.5), plan).status is SolveStatus.FEASIBLE
    # a cold replan with no more time than the plan it replaces has left cannot collect it either: its probe
    # least short of data is flown when it beats that plan; given the time, it collects everything
    left_s = plan.trajectory.duration_s - t + 3.0
    cold = cold_replan(planner, replace(warm, max_duration_s=left_s), plan)
    assert cold.status is SolveStatus.IMPROVED, cold.detail
    assert 0.0 < missing(cold) <= (1.0 - IMPROVEMENT) * missing(kept)
    assert cold.trajectory.duration_s <= left_s + 1e-9
    bad = [v for v in violations(truth, cold.to_json(reference)) if "start" not in v]
    assert [v for v in bad if not v.startswith("node")] == []
    assert cold_replan(planner, replace(warm, max_duration_s=left_s)).status is SolveStatus.FAILED
    whole = cold_replan(planner, warm, plan)
    assert whole.status in (SolveStatus.OPTIMAL, SolveStatus.FEASIBLE), whole.detail
    assert missing(whole) <= 1e-6 * owed[0]


def test_the_longest_horizon_lands_on_a_ladder_size_only_where_that_gives_up_little_time(reference: Mission) -> None:
    """Known answers on the coarse grid (1 s intervals): 300 s left is just past the ladder's 297 intervals, whose
    next size is 401, so the search stops at 297 (1 % of the time given up); 40 s stays 40 (the size below, 37,
    would give up 7.5 %); 165 s is 163, 220.5 s is 220 (a ladder size, the last interval not whole)."""
    from companion.planning.sca.convex import ladder_sizes
    from companion.planning.sca.horizons import LONGEST_SLACK, longest

    req = PlanRequest.initial(reference)
    got = {left_s: longest(replace(req, max_duration_s=left_s), FAST_GRID) for left_s in (300.0, 40.0, 165.0, 220.5)}
    assert got == {300.0: 297, 40.0: 40, 165.0: 163, 220.5: 220}
    assert 297 in ladder_sizes(297) and 401 in ladder_sizes(300) and 0.01 < LONGEST_SLACK < 0.075


def test_long_missions_are_planned_on_the_long_grid_where_their_seeds_are_long(reference: Mission) -> None:
    """The grid of a cold plan follows its shorter seed capped by the time left (LONG_GRID_AFTER_S): the
    reference mission (direct seed 61 s) and multi-node (Algorithm 1's path 237 s, the direct one 127 s) on the
    1 s grid; hard-five-nodes (199 s) on the 2 s one, but not with less than LONG_GRID_AFTER_S left."""
    five = Mission.from_file(MISSIONS / "hard-five-nodes.toml")
    multi = Mission.from_file(MISSIONS / "multi-node.toml")
    for mission, expected in ((reference, "coarse"), (multi, "coarse"), (five, "long")):
        planner = make_planner("cfc-sca-fast", mission)
        req = PlanRequest.initial(mission)
        assert planner.cold_grid(req) is getattr(planner, expected), mission.name
    planner = make_planner("cfc-sca-fast", five)
    short = replace(PlanRequest.initial(five), max_duration_s=0.9 * LONG_GRID_AFTER_S)
    assert planner.cold_grid(short) is planner.coarse
    assert planner.long.interval_slots == 2 * planner.coarse.interval_slots
    # the paper's protocol keeps its grid
    paper = make_planner("cfc-sca-paper", five)
    assert paper.cold_grid(PlanRequest.initial(five)) is paper.coarse


@pytest.mark.slow
def test_a_long_plan_and_its_warm_replans_on_the_long_grid_meet_every_constraint_and_keep_the_arrival() -> None:
    """multi-node with three times its data (a plan of minutes, no random walk: checks.py moves every entity
    itself): planned on the 2 s grid, and a warm replan from it 10 s on stays on that grid; both checked by the
    independent code of checks.py, the data by its own channel model. Then replans every second keep the
    arrival."""
    truth = mission_dict(MISSIONS / "multi-node.toml")
    for node in truth["nodes"]:
        node["data_bits"] *= 3.0
    mission = Mission.from_dict(truth, "multi-node ×3 data")
    planner = make_planner("cfc-sca-fast", mission)
    req = PlanRequest.initial(mission, oracle=True)
    assert planner.cold_grid(req) is planner.long
    plan = planner.plan(req)
    assert plan.usable, plan.detail
    assert plan.grid_slots == planner.long.interval_slots
    data = plan.to_json(mission)
    assert violations(truth, data) == []
    got = expected_data_bits(truth, data)
    assert all(got[n["id"]] >= n["data_bits"] * (1 - 1e-6) for n in truth["nodes"]), got
    assert {p["grid_s"] for p in data["search"]} == {2.0}
    t = 10.0
    warm_req = replace(req, start=plan.trajectory.sample(t), t0_s=t)
    new = planner.replan(warm_req, plan)
    assert new.usable, new.detail
    assert new.grid_slots == planner.long.interval_slots and new.t0_s == t
    bad = [v for v in violations(truth, new.to_json(mission)) if "start" not in v]
    assert [v for v in bad if not v.startswith("node")] == []
    # replans every second from 10 s on, each owed what the flight so far has not collected (checks.py's count),
    # keep the arrival to within one 2 s interval: a horizon measured from each plan's own rounded-up arrival
    # would move it a second later every replan (146 s against the first plan's 142 s over these seven)
    h_s = planner.long.interval_slots * mission.planner.slot_s
    owed, flown, since = np.array([n["data_bits"] for n in truth["nodes"]]), plan, 0.0
    for t in np.arange(10.0, 17.0):
        owed = owed - _collected(truth, flown.to_json(mission), since, float(t))
        flown = planner.replan(
            replace(req, start=flown.trajectory.sample(t - flown.t0_s), t0_s=t, remaining_bits=owed), flown
        )
        assert flown.status is SolveStatus.FEASIBLE, flown.detail
        since = float(t)
    assert flown.mission_time_s <= plan.mission_time_s + h_s + 1e-6, (flown.mission_time_s, plan.mission_time_s)


def _collected(truth: dict, plan_json: dict, from_s: float, to_s: float) -> np.ndarray:
    """Bits (per node, in the mission's order) a plan JSON collects over its slots ending in (from_s, to_s]."""
    t = np.asarray(plan_json["t_s"])[1:]
    w = np.asarray(plan_json["position_m"])[1:]
    mask = (t > from_s + 1e-9) & (t <= to_s + 1e-9)
    got = []
    for i in range(len(truth["nodes"])):
        rate = expected_rate_bps(truth, i, w[mask], t[mask])
        got.append(float(np.sum(np.where(rate >= truth["radio"]["min_rate_bps"], rate, 0.0)) * plan_json["slot_s"]))
    return np.array(got)


@pytest.mark.slow
def test_a_first_plan_sets_off_short_of_data_when_no_plan_collects_it_all(reference: Mission) -> None:
    """With too little time left for the whole of n1's data, ``plan`` fails; a flight's first plan
    (``PlanRequest.accept_short``) is the attempt least short of data, flown ``improved``: within the limits, to
    the end, collecting more than holding at the start would, by the independent check."""
    data = mission_dict(REFERENCE)
    req = replace(PlanRequest.initial(reference, oracle=True), max_duration_s=50.0)
    assert not make_planner("cfc-sca-fast", reference).plan(req).usable
    plan = make_planner("cfc-sca-fast", reference).plan(replace(req, accept_short=True))
    assert plan.status is SolveStatus.IMPROVED and plan.usable, plan.detail
    assert "set off short of data" in plan.detail
    out = plan.to_json(reference)
    assert [v for v in violations(data, out) if not v.startswith("node n1 gets ")] == []  # short, within limits
    got = expected_data_bits(data, out)["n1"]
    assert 0.0 < got < reference.nodes[0].data_bits
    t_s = np.asarray(out["t_s"])
    start_m = np.asarray(reference.uav.start_m)
    held = {"t_s": t_s.tolist(), "position_m": np.tile(start_m, (t_s.size, 1)).tolist(), "slot_s": out["slot_s"]}
    assert got > expected_data_bits(data, held)["n1"]
    assert np.linalg.norm(np.asarray(out["position_m"])[-1] - np.asarray(reference.uav.end_m)) < 1.0


def fleeing_mission() -> dict:
    """``slow`` (400, 0) owes 1 Mbit at 2 mW; ``fleeing`` (700, 150) owes 100 kbit and drives north at 3 m/s,
    out of the geofence at 50 s and past a jammer parked beyond it at (700, 330) at 60 s."""
    return {
        "name": "fleeing-node",
        "uav": {
            "start_m": [0.0, 0.0, 60.0],
            "end_m": [1000.0, 0.0, 60.0],
            "max_speed_m_s": 25.0,
            "max_accel_m_s2": 5.0,
            "min_alt_m": 10.0,
            "max_alt_m": 200.0,
            "geofence_m": [[-100.0, -300.0], [1100.0, 300.0]],
        },
        "radio": {
            "bandwidth_hz": 10e3,
            "noise_psd_dbm_hz": -169.0,
            "carrier_hz": 2e9,
            "path_loss_exponent": 2.0,
            "rician_k_db": 10.0,
            "min_rate_bps": 2400.0,
        },
        "planner": {"slot_s": 0.1, "replan_period_s": 1.0, "safe_distance_m": 10.0, "visiting_order": "timed"},
        "nodes": [
            {"id": "slow", "position_m": [400.0, 0.0, 0.0], "power_mw": 2.0, "data_bits": 1e6},
            {
                "id": "fleeing",
                "position_m": [700.0, 150.0, 0.0],
                "power_mw": 100.0,
                "data_bits": 100e3,
                "motion": {"kind": "constant_velocity", "velocity_m_s": [0.0, 3.0, 0.0]},
            },
        ],
        "jammers": [{"id": "j", "position_m": [700.0, 330.0, 0.0], "power_mw": 1000.0}],
    }


@pytest.mark.slow
def test_the_timed_visiting_order_takes_a_node_before_it_drives_out_of_reach() -> None:
    """With ``[planner] visiting_order = "shortest"`` (the default) the tour takes ``slow`` first and comes for
    ``fleeing`` after slow's data (minutes at its rate), when no point of the geofence hears fleeing any more
    (checks.py's own rate, at every altitude): no plan along that tour collects it. The timed order (``"timed"``)
    takes fleeing first, and its plan is within every limit and collects every node's data by the independent
    checks."""
    data = fleeing_mission()
    mission = Mission.from_dict(data)
    (x0, y0), (x1, y1) = mission.uav.geofence_m
    grid = np.stack(np.meshgrid(np.linspace(x0, x1, 61), np.linspace(y0, y1, 31), [10.0, 60.0, 200.0]), -1)
    grid = grid.reshape(-1, 3)
    for t_s in (0.0, 30.0):
        assert expected_rate_bps(data, 1, grid, np.full(len(grid), t_s)).max() > 2400.0
    for t_s in (90.0, 150.0):
        assert expected_rate_bps(data, 1, grid, np.full(len(grid), t_s)).max() < 2400.0  # out of reach for good
    req = PlanRequest.initial(mission, oracle=True)
    start, end = np.asarray(mission.uav.start_m), np.asarray(mission.uav.end_m)
    assert visit_order(start, req.node_positions_m(np.array([0.0]))[0], end) == (0, 1)
    assert build_legs(req)[1] == (1, 0)

    plan = make_planner("cfc-sca-fast", mission).plan(req)
    assert plan.usable, plan.detail
    out = plan.to_json(mission)
    assert violations(data, out) == []
    got = expected_data_bits(data, out)
    assert got["fleeing"] >= 100e3 and got["slow"] >= 1e6, got

    assert mission.planner.visiting_order is VisitingOrder.TIMED
    assert Mission.from_file(REFERENCE).planner.visiting_order is VisitingOrder.SHORTEST  # the default
    shortest = Mission.from_dict({**data, "planner": {**data["planner"], "visiting_order": "shortest"}})
    blind_req = replace(req, mission=shortest)
    assert build_legs(blind_req)[1] == (0, 1)
    blind = make_planner("cfc-sca-fast", shortest).plan(blind_req)
    assert not blind.usable and "fleeing" in blind.detail, blind.detail
