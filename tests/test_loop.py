"""The one flight loop: planner bugs, late plans and tracking errors, flown in-process.

Each flight is the companion's :class:`FlightLoop` driven on a virtual clock by
the evaluator, with the simulator's autopilot and physics and real CasADi solves.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import replace

import pytest
from conftest import MISSIONS

from companion.flight.executor import DeterministicLatency, Latency, RequestKind, ThreadedExecutor, VirtualExecutor
from companion.flight.loopconfig import LoopConfig, Phase
from companion.model.mission import Mission
from companion.planning.plan import Plan
from companion.planning.planners import Planner, make_planner
from companion.planning.sca import convex
from companion.planning.scene import PlanRequest
from sim.evaluation.evaluate import Run, fly
from sim.px4.vehicle import VehicleParams

pytestmark = pytest.mark.slow


class Faulty:
    """A real planner whose replans number ``bad`` raise the given exceptions."""

    def __init__(self, inner: Planner, bad: dict[int, BaseException]) -> None:
        self.inner, self.bad, self.calls = inner, bad, 0
        self.name = inner.name

    def __getattr__(self, name: str):  # prepare, prepare_replans, wants_truth
        return getattr(self.inner, name)

    def plan(self, req: PlanRequest) -> Plan:
        return self.inner.plan(req)

    def replan(self, req: PlanRequest, previous: Plan) -> Plan:
        self.calls += 1
        if self.calls in self.bad:
            raise self.bad[self.calls]
        return self.inner.replan(req, previous)


def reference() -> Mission:
    return Mission.from_file(MISSIONS / "reference.toml")


def assert_clean_completion(s: dict) -> None:
    assert s["completed"], s["exit"]
    assert all(s["bits_collected"][k] >= v for k, v in s["bits_required"].items())
    assert s["min_obstacle_clearance_m"] > 0.0 and s["geofence_ok"]


def test_the_threaded_worker_survives_any_exception() -> None:
    mission = reference()
    planner = Faulty(make_planner("cfc-sca-fast", mission), {1: AssertionError("boom"), 2: IndexError("out")})
    ex = ThreadedExecutor(planner)
    req = PlanRequest.initial(mission, oracle=True)
    ex.start(None, time.time())
    ex.submit(RequestKind.FIRST, req, None, time.time())
    results = []
    deadline = time.time() + 120.0
    while len(results) < 3 and time.time() < deadline:
        results += ex.collect(time.time())
        if len(results) == 1 and not ex.busy:
            first = results[0].plan
            assert first is not None and first.usable
            for _ in range(2):  # two replans that raise, one after the other
                ex.submit(RequestKind.WARM, req, first, time.time())
                while ex.busy:
                    time.sleep(0.01)
                results += ex.collect(time.time())
        time.sleep(0.01)
    ex.stop()
    assert [r.plan is None for r in results] == [False, True, True]
    assert "AssertionError" in results[1].error and "IndexError" in results[2].error
    assert ex.errors == 2


class Descheduled:
    """A real planner whose process waits ``off_s`` off the CPU before each plan, as when other work holds it."""

    def __init__(self, inner: Planner, off_s: float) -> None:
        self.inner, self.off_s = inner, off_s
        self.name = inner.name

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def plan(self, req: PlanRequest) -> Plan:
        time.sleep(self.off_s)
        return self.inner.plan(req)


def test_a_measured_latency_is_not_charged_the_time_the_solve_waited_for_a_core() -> None:
    mission = reference()
    req = PlanRequest.initial(mission, oracle=True)
    results = {}
    for off_s in (0.0, 2.0):
        ex = VirtualExecutor(Descheduled(make_planner("dwa", mission), off_s), Latency.MEASURED)
        wall0 = time.perf_counter()
        ex.submit(RequestKind.FIRST, req, None, 100.0)
        wall_s = time.perf_counter() - wall0
        ready_s = ex.next_ready_s()
        assert ready_s is not None and ex.collect(ready_s - 1e-6) == []  # not before its latency has passed
        (result,) = ex.collect(ready_s)
        assert result.plan is not None and result.plan.usable
        assert 0.0 < result.latency_s <= wall_s and ready_s == pytest.approx(100.0 + result.latency_s)
        results[off_s] = (result.latency_s, wall_s)
    latency_s, wall_s = results[2.0]
    assert wall_s >= 2.0 and latency_s < wall_s - 1.5  # the 2 s off the CPU are not the flight's


def _own_reference() -> Mission:
    """The reference mission with a build of its own: 0.01 m more safe distance (part of what a build is keyed
    by), so the builds of planner threads of earlier tests in this process, stopped but perhaps still in a build,
    cannot land among its sizes."""
    mission = reference()
    return replace(mission, planner=replace(mission.planner, safe_distance_m=mission.planner.safe_distance_m + 0.01))


def _fresh_reference() -> tuple[Mission, PlanRequest, Planner, convex.ScaConfig, list[int], list[int]]:
    """A new process's start on :func:`_own_reference`: its request, a planner with nothing built, the first
    plan's grid, and the ladder sizes below its search's lower end and those from it up to its plan's (50
    intervals of 1 s)."""
    mission = _own_reference()
    req = PlanRequest.initial(mission, oracle=True)
    convex.forget_built()
    planner = make_planner("cfc-sca-fast", mission)
    cfg = planner.cold_grid(req)
    sizes = convex.ladder_sizes(50)
    lowest = convex.ladder_size(math.floor(45.79 / (cfg.interval_slots * mission.planner.slot_s)) - 1)
    return mission, req, planner, cfg, [n for n in sizes if n < lowest], [n for n in sizes if n >= lowest]


def test_the_replan_ladder_is_built_between_requests_and_a_request_waits_for_one_build() -> None:
    for latency in (Latency.MEASURED, Latency.DETERMINISTIC):
        mission, req, planner, cfg, below, above = _fresh_reference()
        assert below and above == [50]
        ex = VirtualExecutor(planner, latency)
        ex.start(req, 0.0)  # the build before flight: no size below the search's lower end
        assert [n for n in below + above if convex.is_built(mission, n, cfg)] == above
        ex.submit(RequestKind.FIRST, req, None, 0.0)
        ready_s = ex.next_ready_s()
        assert ready_s is not None
        (first,) = ex.collect(ready_s)
        assert first.plan is not None and first.plan.usable
        assert not any(convex.is_built(mission, n, cfg) for n in below)  # nor during the first plan
        # a warm replan asked just after the first plan's solve ended waits for the one build begun by then,
        # the largest size deferred (measured); the fixed rule charges the builds nothing, so all of them are done
        ex.submit(RequestKind.WARM, req, first.plan, ready_s + 1e-3)
        (warm,) = ex.collect(ex.next_ready_s())
        assert warm.plan is not None
        built = [n for n in below if convex.is_built(mission, n, cfg)]
        if latency is Latency.MEASURED:
            assert built == [below[-1]]
            assert warm.latency_s > warm.plan.solve_time_s + 0.01
        else:
            assert built == below
            assert warm.latency_s == pytest.approx(DeterministicLatency().warm_s)
        # one asked long after: the rest were built in the gap, and it waits for none
        later_s = ready_s + 100.0
        ex.submit(RequestKind.WARM, req, first.plan, later_s)
        (last,) = ex.collect(ex.next_ready_s())
        assert all(convex.is_built(mission, n, cfg) for n in below)
        if latency is Latency.MEASURED:
            assert last.plan is not None and last.latency_s <= last.plan.solve_time_s + 0.05
        else:
            assert last.latency_s == pytest.approx(DeterministicLatency().warm_s)


def test_what_the_build_before_flight_defers_is_built_before_a_first_plan_asked_later() -> None:
    mission, req, planner, cfg, below, above = _fresh_reference()
    ex = VirtualExecutor(planner, Latency.MEASURED)
    ex.start(req, 0.0)
    upper = [n for n in convex.ladder_sizes(100) if n > above[-1]][:1]  # the search's upper end: 67 intervals
    assert not any(convex.is_built(mission, n, cfg) for n in below + upper)  # deferred
    ex.submit(RequestKind.FIRST, req, None, 60.0)  # asked a minute after the start: every deferred build is done
    (first,) = ex.collect(ex.next_ready_s())
    assert all(convex.is_built(mission, n, cfg) for n in below + upper)
    assert first.plan is not None and first.plan.usable
    assert first.latency_s <= first.plan.solve_time_s + 0.05  # it waited for none of them


def test_the_solvers_deferred_for_a_first_plan_are_not_built_after_it(monkeypatch: pytest.MonkeyPatch) -> None:
    """The IPOPT that a first plan's improving tries hand over to is built in the idle time before the first
    plan; a first plan asked at once (before any idle build) makes do without it, and the idle time after it
    builds the replan ladder only (on a five-node mission one such IPOPT is seconds, which a warm replan that
    came meanwhile would wait for)."""
    mission, req, planner, cfg, below, _ = _fresh_reference()
    built: list[tuple[int, str]] = []
    build_solver = convex.ConvexSubproblem.build_solver

    def spy(self, solver):
        built.append((self.n, solver))
        return build_solver(self, solver)

    monkeypatch.setattr(convex.ConvexSubproblem, "build_solver", spy)
    ex = VirtualExecutor(planner, Latency.MEASURED)
    ex.start(req, 0.0)
    ex.submit(RequestKind.FIRST, req, None, 0.0)
    ready_s = ex.next_ready_s()
    assert ready_s is not None
    (first,) = ex.collect(ready_s)
    assert first.plan is not None and first.plan.usable
    ex.submit(RequestKind.WARM, req, first.plan, ready_s + 100.0)  # long after: every deferred build is done
    (warm,) = ex.collect(ex.next_ready_s())
    assert warm.plan is not None
    assert all(convex.is_built(mission, n, cfg) for n in below)
    assert built == []

    # asked a minute after the start, the first plan comes after the IPOPT was built in the idle time
    mission, req, planner, cfg, _, _ = _fresh_reference()
    ex = VirtualExecutor(planner, Latency.MEASURED)
    ex.start(req, 0.0)
    ex.submit(RequestKind.FIRST, req, None, 60.0)
    (first,) = ex.collect(ex.next_ready_s())
    assert first.plan is not None and first.plan.usable
    assert built and {solver for _, solver in built} == {convex.IPOPT_IMPROVE}


def test_the_threaded_worker_builds_the_replan_ladder_after_the_first_plan() -> None:
    mission, req, planner, cfg, below, _ = _fresh_reference()
    ex = ThreadedExecutor(planner)
    ex.start(req, time.time())
    ex.submit(RequestKind.FIRST, req, None, time.time())
    results: list = []
    deadline = time.time() + 120.0
    while not results and time.time() < deadline:
        results += ex.collect(time.time())
        time.sleep(0.01)
    assert results and results[0].plan is not None and results[0].plan.usable
    while not all(convex.is_built(mission, n, cfg) for n in below) and time.time() < deadline:
        time.sleep(0.05)
    ex.stop()
    assert all(convex.is_built(mission, n, cfg) for n in below)
    # the worker ends once stopped (the process may then exit: one that exits under a CasADi build aborts)
    assert ex.wait(60.0)
    assert not ex.busy


def test_planner_bugs_do_not_end_the_flight() -> None:
    mission = reference()
    bad = {3: AssertionError("injected"), 4: IndexError("injected"), 9: KeyError("injected")}
    run = fly(
        mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC, wrap_planner=lambda p: Faulty(p, bad)
    )
    s = run.summary
    assert_clean_completion(s)
    assert s["planner_errors"] == 3
    assert s["replans"] >= 20 and s["replans_adopted"] >= 20  # it kept replanning after the errors
    # each error is one of the flight's warnings, kept with its time in the flight (what a campaign's logs/ hold)
    errors = [(t, text) for t, level, text in run.events if level == "WARN" and "planner error" in text]
    assert len(errors) == 3 and all("injected" in text for _, text in errors)
    assert [t for t, _ in errors] == sorted(t for t, _ in errors) and 0.0 < errors[0][0] < s["virtual_time_s"]
    assert run.events_text().count("planner error") == 3


def test_late_replans_are_reanchored_and_the_lead_follows_latency() -> None:
    mission = reference()
    slow = DeterministicLatency(warm_s=0.8)  # longer than the 0.3 s hand-over the loop starts with
    run = fly(mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC, rule=slow)
    s = run.summary
    assert_clean_completion(s)
    assert s["replans_late"] >= 1 and s["replans_reanchored"] == s["replans_late"]
    # once the loop has seen the latency, requests lead by enough: few of the replans are late
    assert s["replans_late"] <= 3 and s["replans_adopted"] >= 20
    assert s["setpoint_max_jump_m"] < 0.5  # re-anchored plans join the stream, no jump


def test_a_headwind_is_corrected_by_replanning_from_the_measured_state() -> None:
    mission = reference()
    windy = VehicleParams(wind_m_s=(-10.0, 0.0, 0.0), drag_per_s=0.28)
    run = fly(mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC, vehicle=windy)
    s = run.summary
    assert_clean_completion(s)
    assert s["replans_from_measured"] >= 1
    calm = fly(mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC).summary
    assert calm["replans_from_measured"] == 0
    assert calm["setpoint_max_jump_m"] < 0.5 and calm["setpoint_rejoins"] == 0  # every plan joins the stream
    # the windy flight's setpoints moved back to the vehicle, at the switches to its plans from there, and only then
    assert s["setpoint_rejoins"] >= 1 and s["setpoint_max_rejoin_m"] > 3.0  # (beyond tracking_error_m)
    assert s["setpoint_max_jump_m"] < 0.5


class Outage:
    """The in-process link with nothing through, either way, for ``duration_s`` once the vehicle passes ``x_m``."""

    def __init__(self, inner, x_m: float = 300.0, duration_s: float = 5.0) -> None:
        self.inner, self.x_m, self.duration_s = inner, x_m, duration_s
        self.start_s: float | None = None
        self.dropped = 0
        self.modes: set[str] = set()
        self._now = 0.0

    def __getattr__(self, name: str):  # url, telemetry, acks, connected
        return getattr(self.inner, name)

    def _down(self) -> bool:
        return self.start_s is not None and self.start_s <= self._now < self.start_s + self.duration_s

    def poll(self, now_s: float) -> None:
        self._now = now_s
        if self.start_s is None and self.inner.ap.state.position_m[0] > self.x_m:
            self.start_s = now_s
        if self._down():
            self.modes.add(self.inner.ap.mode.name)  # what the autopilot does meanwhile (the test sees it)
            return
        self.inner.poll(now_s)

    def _send(self, name: str):
        def send(*args, **kwargs):
            if self._down():
                self.dropped += 1
                return None
            return getattr(self.inner, name)(*args, **kwargs)

        return send

    def __getattribute__(self, name: str):
        if name in ("setpoint", "heartbeat", "arm", "takeoff", "offboard", "hold", "land"):
            return object.__getattribute__(self, "_send")(name)
        return object.__getattribute__(self, name)


def test_a_link_outage_is_waited_out_and_recovered_from() -> None:
    mission = reference()
    outages: list[Outage] = []

    def wrap(link):
        outages.append(Outage(link))
        return outages[0]

    run = fly(mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC, wrap_link=wrap)
    s, (outage,) = run.summary, outages
    assert_clean_completion(s)
    # the stream ran on for the second it took to notice (30 setpoints), then stopped: not 150 into the void
    assert outage.start_s is not None and 25 <= outage.dropped <= 45
    assert "HOLD" in outage.modes  # the autopilot's failsafe held the vehicle while the loop waited
    assert s["link_losses"] == 1 and s["recoveries"] >= 1
    assert s["setpoint_max_jump_m"] < 0.5  # no setpoint pulled the vehicle toward where the plan had gone


def test_the_first_plan_is_made_during_the_climb_and_flown_on_arrival(monkeypatch: pytest.MonkeyPatch) -> None:
    """The first plan's solve overlaps the takeoff: asked for while the vehicle climbs, timed by the rest of the
    climb for when the vehicle will be in the external mode, and flown as soon as it is there (no hover waiting
    for a plan). A slow first plan (longer than the climb) is re-timed on arrival as before."""
    from companion.flight import loop as flight_loop

    asked: list[tuple[RequestKind, Phase, float, float]] = []
    entered: dict[Phase, float] = {}
    loops: list[flight_loop.FlightLoop] = []
    send, set_phase = flight_loop.FlightLoop._send, flight_loop.FlightLoop._set_phase

    def spy_send(self, kind, req, previous, now):
        asked.append((kind, self.phase, now, req.t0_s))
        return send(self, kind, req, previous, now)

    def spy_phase(self, phase, now):
        if not loops:
            loops.append(self)
        entered.setdefault(phase, now)
        return set_phase(self, phase, now)

    monkeypatch.setattr(flight_loop.FlightLoop, "_send", spy_send)
    monkeypatch.setattr(flight_loop.FlightLoop, "_set_phase", spy_phase)
    mission = reference()
    s = fly(mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC).summary
    assert_clean_completion(s)
    kind, phase, asked_s, t0_s = asked[0]
    fly_s = entered[Phase.FLY]
    assert kind is RequestKind.FIRST and phase is Phase.TAKEOFF
    climb_s = fly_s - entered[Phase.TAKEOFF]
    assert fly_s - asked_s > 0.5 * climb_s  # asked for early in the climb
    assert abs(t0_s - fly_s) < 0.2 * climb_s  # timed for the end of it
    start_s = loops[0].stats.mission_start_s
    assert start_s is not None and 0.0 <= start_s - fly_s <= 0.5  # flown on arrival in the external mode
    assert sum(1 for k, *_ in asked if k is RequestKind.FIRST) == 1


def _requests(monkeypatch: pytest.MonkeyPatch) -> list[tuple[RequestKind, float, PlanRequest]]:
    """Every request the flight loop sends from now on, (kind, loop time s, request), in order."""
    from companion.flight import loop as flight_loop

    asked: list[tuple[RequestKind, float, PlanRequest]] = []
    send = flight_loop.FlightLoop._send

    def spy_send(self, kind, req, previous, now):
        asked.append((kind, now, req))
        return send(self, kind, req, previous, now)

    monkeypatch.setattr(flight_loop.FlightLoop, "_send", spy_send)
    return asked


class Stuck:
    """A real planner whose replans, warm and cold, all come back failed after the first plan."""

    def __init__(self, inner: Planner) -> None:
        self.inner, self.name = inner, inner.name
        self.first: Plan | None = None

    def __getattr__(self, name: str):  # prepare, prepare_replans, wants_truth
        return getattr(self.inner, name)

    def plan(self, req: PlanRequest) -> Plan:
        self.first = self.inner.plan(req)
        return self.first

    def _failed(self) -> Plan:
        from dataclasses import replace

        from companion.planning.plan import SolveStatus

        assert self.first is not None
        return replace(self.first, status=SolveStatus.FAILED, detail="test: no plan")

    def replan(self, req: PlanRequest, previous: Plan) -> Plan:
        return self._failed()

    def plan_cold(self, req: PlanRequest, previous: Plan | None = None) -> Plan:
        return self._failed()


class Owing(Stuck):
    """A real planner whose warm replans come back ``improved`` (the previous plan re-sent, short of data) and whose
    cold replans fail, each keeping the plan it was given to beat."""

    def __init__(self, inner: Planner, improved: float = math.inf) -> None:
        super().__init__(inner)
        self.given: list[Plan | None] = []
        self.improved = improved  # how many warm replans come back improved; the real ones after them
        self.statuses: list[str] = []  # of every warm replan, in order

    def replan(self, req: PlanRequest, previous: Plan) -> Plan:
        from dataclasses import replace

        from companion.planning.plan import SolveStatus, fallback

        if len(self.statuses) < self.improved:
            plan = replace(fallback(previous, req, 0.0, "test"), status=SolveStatus.IMPROVED, detail="test: short")
        else:
            plan = self.inner.replan(req, previous)
        self.statuses.append(plan.status.value)
        return plan

    def plan_cold(self, req: PlanRequest, previous: Plan | None = None) -> Plan:
        self.given.append(previous)
        return self._failed()


def test_a_replan_short_of_data_is_flown_and_a_cold_one_still_tried(monkeypatch: pytest.MonkeyPatch) -> None:
    """Improved warm replans are adopted; as after a failed one, a cold replan is asked for (not within
    cold_retry_s of one that failed), given the plan it must beat."""

    asked = _requests(monkeypatch)
    planners: list[Owing] = []

    def wrap(inner: Planner) -> Owing:
        planners.append(Owing(inner))
        return planners[-1]

    mission = reference()
    s = fly(mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC, wrap_planner=wrap).summary
    colds = [t for k, t, _ in asked if k is RequestKind.COLD]
    retry_s = LoopConfig().cold_retry_s
    assert s["completed"], s["exit"]  # the same trajectory, re-sent: flown to the end
    assert s["replans_improved"] >= 10 and s["replans_improved"] == s["replans_adopted"] - 1
    assert len(colds) >= 3 and all(b - a >= retry_s for a, b in itertools.pairwise(colds))
    given = planners[0].given
    assert len(given) == len(colds) and all(p is not None and p.usable for p in given)


def test_a_replan_complete_again_after_short_ones_is_followed_by_a_cold_one(monkeypatch: pytest.MonkeyPatch) -> None:
    """The short replans stretched the arrival, and warm replans keep it: the first complete warm replan after them
    asks for a cold one, which searches the soonest arrival again; a complete one after a complete one does not."""
    from functools import partial

    from sim.evaluation import evaluate

    requests = _requests(monkeypatch)
    # every cold replan fails here: without the retry wait, each warm replan that asks for one gets it at once
    monkeypatch.setattr(evaluate, "LoopConfig", partial(LoopConfig, cold_retry_s=1e-6))
    planners: list[Owing] = []

    def wrap(inner: Planner) -> Owing:
        planners.append(Owing(inner, improved=3))
        return planners[-1]

    mission = reference()
    s = fly(mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC, wrap_planner=wrap).summary
    statuses = planners[0].statuses
    assert statuses[:3] == ["improved"] * 3 and statuses[3] == "feasible", statuses
    asked = [k for k, *_ in requests]
    after = [asked[i + 1] if i + 1 < len(asked) else None for i, k in enumerate(asked) if k is RequestKind.WARM]
    assert after[:4] == [RequestKind.COLD] * 4  # three short, then the first complete one
    if statuses[4] == "feasible":
        assert after[4] is not RequestKind.COLD
    assert s["replans_improved"] == 3


def test_a_cold_replan_that_found_nothing_is_not_asked_for_again_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every warm replan fails: each asks for a cold one, but not within cold_retry_s of a cold one that failed
    (the current plan flies on meanwhile, and the warm replans go on at their period)."""

    asked = _requests(monkeypatch)
    mission = reference()
    s = fly(mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC, wrap_planner=Stuck).summary
    colds = [t for k, t, _ in asked if k is RequestKind.COLD]
    warms = [t for k, t, _ in asked if k is RequestKind.WARM]
    retry_s = LoopConfig().cold_retry_s
    assert len(colds) >= 3 and len(warms) >= 3 * len(colds)
    assert all(b - a >= retry_s for a, b in itertools.pairwise(colds))
    assert s["replans_adopted"] == 1  # the first plan only, flown to the end


def _velocity_sigma_m_s(req: PlanRequest) -> float:
    """The largest horizontal velocity σ (m/s) of the request's tracked predictions (independent of the ingest)."""
    sigmas = [math.sqrt(max(p.track.covariance[3, 3], p.track.covariance[4, 4])) for p in (*req.nodes, *req.jammers)]
    return max(sigmas)


def test_the_first_plan_waits_for_tracks_that_know_their_velocity(monkeypatch: pytest.MonkeyPatch) -> None:
    """A first plan is flown for minutes on its predictions: it is asked for once every track's velocity σ is
    within first_plan_sigma_v_m_s (five reports, 2 s into the climb, gave 1.17 m/s; a static node was predicted
    at 1.8 m/s), and the climb still hides the wait on the reference mission."""

    requests = _requests(monkeypatch)
    mission = Mission.from_file(MISSIONS / "hard-five-nodes.toml")  # nine entities, every kind of motion
    limit = LoopConfig().first_plan_sigma_v_m_s
    # the loop's timing, not the plan, is under test: a fast planner, a short flight
    s = fly(mission, "dwa", mission.seed, latency=Latency.DETERMINISTIC, time_limit_s=20.0).summary
    asked = [(t, r) for k, t, r in requests if k is RequestKind.FIRST]
    assert asked, s["exit"]
    now, req = asked[0]
    assert all(hasattr(m, "track") for m in (*req.nodes, *req.jammers))  # every entity reported
    assert req.accept_short  # a first plan sets off short of data rather than not at all
    assert _velocity_sigma_m_s(req) <= limit
    assert req.t0_s > now  # still asked during the climb, timed for its end


def test_the_first_plan_is_not_held_forever_by_tracks_that_never_settle(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tracks that never reach the velocity σ (noisy reports, an entity never heard): the first plan is asked for
    first_plan_max_wait_s after it could have been, with a warning, and the mission is flown."""
    from companion.flight import ingest as flight_ingest

    events = _events(monkeypatch)
    monkeypatch.setattr(flight_ingest.Ingest, "velocity_sigma_m_s", lambda self: math.inf)
    requests = _requests(monkeypatch)
    mission = reference()
    s = fly(mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC).summary
    assert_clean_completion(s)
    asked = [t for k, t, _ in requests if k is RequestKind.FIRST]
    wait_s = LoopConfig().first_plan_max_wait_s
    assert len(asked) == 1 and asked[0] >= wait_s
    assert any(e.startswith(f"first plan asked after {wait_s:.0f} s") for e in events), events


class Climb:
    """The in-process link to an autopilot that lets the start or the end down: it switches to its own landing
    (a failsafe) once ``land_at_m`` high, climbs at ``climb_m_s``, never arms, never enters its external mode
    (Offboard), ignores the hold (and stays in Offboard without a stream), or ignores the landing; the loop's
    hold and land commands and setpoints are counted, with the times of the first of each."""

    def __init__(
        self,
        inner,
        land_at_m: float | None = None,
        climb_m_s: float | None = None,
        arms: bool = True,
        external: bool = True,
        holds: bool = True,
        lands: bool = True,
    ) -> None:
        self.inner, self.land_at_m, self.arms, self.external = inner, land_at_m, arms, external
        self.holds, self.lands = holds, lands
        self.landed_by_autopilot_s: float | None = None
        self.first_land_command_s: float | None = None
        self.first_hold_command_s: float | None = None
        self.land_commands = self.hold_commands = self.setpoints = 0
        self.now_s = 0.0
        if climb_m_s is not None:
            inner.ap.params["MPC_TKO_SPEED"] = climb_m_s
        if not holds:  # no offboard-loss failsafe either: it hovers in Offboard at the last setpoint
            inner.ap.params["COM_OF_LOSS_T"] = 1e9

    def __getattr__(self, name: str):  # url, telemetry, acks, connected, the other commands
        return getattr(self.inner, name)

    def poll(self, now_s: float) -> None:
        ap = self.inner.ap
        high = self.land_at_m is not None and ap.state.position_m[2] > self.land_at_m
        if high and self.landed_by_autopilot_s is None:
            ap.land()
            self.landed_by_autopilot_s = now_s
        self.now_s = now_s
        self.inner.poll(now_s)

    def arm(self) -> None:
        if self.arms:
            self.inner.arm()

    def offboard(self) -> None:
        if self.external:
            self.inner.offboard()

    def hold(self) -> None:
        self.hold_commands += 1
        if self.first_hold_command_s is None:
            self.first_hold_command_s = self.now_s
        if self.holds:
            self.inner.hold()

    def land(self) -> None:
        self.land_commands += 1
        if self.first_land_command_s is None:
            self.first_land_command_s = self.now_s
        if self.lands:
            self.inner.land()

    def setpoint(self, *args, **kwargs) -> None:
        self.setpoints += 1
        self.inner.setpoint(*args, **kwargs)


def _events(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    from companion.flight import loop as flight_loop

    events: list[str] = []
    sink = flight_loop.FlightLoop.sink

    def spy_sink(self, what, **values):
        if what == "event":
            events.append(values["text"])
        return sink(self, what, **values)

    monkeypatch.setattr(flight_loop.FlightLoop, "sink", spy_sink)
    return events


def _fly_climb(fly_options: dict | None = None, **climb) -> tuple[Run, Climb]:
    """The reference mission flown through a :class:`Climb` link made with ``climb`` (and ``fly_options`` to
    :func:`fly`): the run and the link."""
    mission = reference()
    links: list[Climb] = []

    def wrap(link):
        links.append(Climb(link, **climb))
        return links[0]

    run = fly(
        mission, "cfc-sca-fast", mission.seed, latency=Latency.DETERMINISTIC, wrap_link=wrap, **(fly_options or {})
    )
    return run, links[0]


def test_an_autopilot_landing_during_the_climb_ends_the_mission(monkeypatch: pytest.MonkeyPatch) -> None:
    """PX4's failsafe (a sensor timeout) switches to AUTO.LAND 10 m up: the mission ends at once as a failed
    takeoff naming the mode, with no setpoint streamed and no landing of its own commanded over the autopilot's."""
    events = _events(monkeypatch)
    run, link = _fly_climb(land_at_m=10.0)
    s = run.summary
    assert link.landed_by_autopilot_s is not None
    assert s["exit"] == "takeoff failed" and not s["completed"]
    assert s["virtual_time_s"] - link.landed_by_autopilot_s < 1.0  # at its next telemetry, not at a timeout
    (failed,) = [e for e in events if e.startswith("takeoff failed")]
    assert "AUTO.LAND" in failed, events
    assert link.setpoints == 0 and link.land_commands == 0 and run.series["t"].size == 0  # the mission never began


def test_a_climb_that_never_reaches_the_start_altitude_ends_the_mission(monkeypatch: pytest.MonkeyPatch) -> None:
    """At 0.1 m/s the climb to 60 m would take 600 s: after takeoff_timeout_s the mission ends (takeoff failed) with
    the vehicle's height in the reason, not in a wait as long as the autopilot's patience."""
    events = _events(monkeypatch)
    run, link = _fly_climb(climb_m_s=0.1)
    s = run.summary
    timeout_s = LoopConfig().takeoff_timeout_s
    assert s["exit"] == "takeoff failed" and not s["completed"]
    (failed,) = [e for e in events if e.startswith("takeoff failed")]
    assert f"below 60 m after {timeout_s:g} s" in failed, events
    height_m = float(failed.split("(")[1].split(" m")[0])
    assert 0.5 * 0.1 * timeout_s < height_m < 0.1 * timeout_s + 2.0  # it was climbing, slowly, all along
    assert link.setpoints == 0 and run.series["t"].size == 0


def test_an_autopilot_that_never_arms_ends_the_mission(monkeypatch: pytest.MonkeyPatch) -> None:
    events = _events(monkeypatch)
    run, _ = _fly_climb(arms=False)
    s = run.summary
    assert s["exit"] == "arming refused" and not s["completed"]
    assert any(e.startswith(f"not armed after {LoopConfig().arm_timeout_s:g} s") for e in events), events


def test_an_autopilot_that_refuses_its_external_mode_ends_the_mission(monkeypatch: pytest.MonkeyPatch) -> None:
    """PX4 refuses Offboard (no position estimate): after external_timeout_s of asking, the mission ends, naming
    the mode the autopilot stayed in, rather than hovering at the start altitude for as long as the battery lasts."""
    events = _events(monkeypatch)
    run, link = _fly_climb(external=False)
    s = run.summary
    assert s["exit"] == "external mode refused" and not s["completed"] and run.series["t"].size == 0
    timeout_s = LoopConfig().external_timeout_s
    (refused,) = [e for e in events if e.startswith("the autopilot stayed in")]
    assert "AUTO.LOITER" in refused and f"for {timeout_s:g} s" in refused, events
    assert link.setpoints > 20 * timeout_s  # the pre-stream ran on all the while: the refusal was not for want of it


def _end_of(events: list[str], reason: str) -> None:
    assert f"exit: {reason}" in events, events


def test_an_autopilot_that_ignores_the_hold_is_landed(monkeypatch: pytest.MonkeyPatch) -> None:
    """At the end of the mission the autopilot ignores the hold and stays in Offboard: hold_timeout_s after the
    mission ended the loop commands the landing, the vehicle lands and disarms, and the mission's own ending
    (completed) is the exit, not the refusal."""
    events = _events(monkeypatch)
    run, link = _fly_climb({"through_landing": True}, holds=False)
    s = run.summary
    assert s["exit"] == "completed" and s["completed"]
    hold_s = LoopConfig().hold_timeout_s
    (refused,) = [e for e in events if e.startswith("the autopilot stayed in")]
    assert "OFFBOARD" in refused and "hold mode" in refused and f"for {hold_s:g} s" in refused, events
    assert link.hold_commands >= hold_s - 1  # asked once a second all the while
    assert link.first_land_command_s is not None and link.first_hold_command_s is not None
    assert hold_s <= link.first_land_command_s - link.first_hold_command_s < hold_s + 2.0
    assert not link.inner.ap.armed and not link.inner.ap.in_air  # landed and disarmed where it was


def test_an_autopilot_that_never_lands_ends_the_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """The autopilot holds but ignores every landing command: land_timeout_s into the landing phase the loop
    exits as landing not confirmed, with the vehicle's mode, height and the mission's own ending in the event,
    rather than wait as long as the battery lasts. The vehicle is still armed in the air."""
    events = _events(monkeypatch)
    config = LoopConfig(land_timeout_s=60.0)
    run, link = _fly_climb({"through_landing": True, "config": config}, lands=False)
    s = run.summary
    assert s["exit"] == "landing not confirmed" and not s["completed"]
    (still,) = [e for e in events if e.startswith("still armed")]
    assert "after the landing began (AUTO.LOITER" in still and "the mission: completed" in still, events
    height_m = float(still.split(", ")[1].split(" m up")[0])
    assert abs(height_m - link.inner.ap.state.position_m[2]) < 1.0
    assert link.first_land_command_s is not None and link.land_commands >= 50  # asked once a second
    assert 59.9 <= s["virtual_time_s"] - link.first_land_command_s < 62.0
    assert link.inner.ap.armed and link.inner.ap.in_air
    _end_of(events, "landing not confirmed")
