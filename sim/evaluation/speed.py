"""``corridor bench MISSION``: every figure of the speed table on this machine.

The planner figures come from :func:`companion.bench.run` (the companion's
planner on its warm loop); the evaluator's speed from a flight of
:func:`sim.evaluation.evaluate.fly`, the one flight loop on the virtual clock; the build
on a second start from a build after this process forgot what it had built and
computed (what is left is the disk cache, as for a new process).
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable
from typing import Any

from companion.bench import run
from companion.flight import plancache
from companion.model.mission import Mission
from companion.planning.planners import make_planner
from companion.planning.scene import PlanRequest
from sim.evaluation.evaluate import fly

#: The speed issue's table: figure → (the number before the speed work, the target, whether larger is better).
TARGETS: dict[str, tuple[float, float, bool]] = {
    "evaluator_speed_x": (12.0, 50.0, True),
    "warm_replan_p95_ms": (28.5, 20.0, False),
    "cold_plan_s": (1.6, 0.5, False),
    "build_second_start_s": (4.5, 1.0, False),
    "dwa_replan_p95_ms": (250.0, 50.0, False),
    "cfc_sca_cold_plan_s": (7.7, 2.0, False),
}


def forget_process_caches() -> None:
    """Drop what this process built or computed, as a new process would start (the disk cache stays)."""
    from companion.planning import kinematic
    from companion.planning.sca import convex

    convex.forget_built()
    kinematic.forget()


def companion_start(mission: Mission, planner_name: str, mark: Callable[[str], None] | None = None) -> dict[str, float]:
    """The companion's start, timed as its planner thread runs it (:mod:`companion.flight.executor`): the build
    before flight (:func:`plancache.prepare`: what the first plan's search surely asks for), the builds it defers
    to its idle time (``build_deferred``: done while the vehicle arms and climbs, before the first plan is asked
    for; 7 s after the start in the evaluator's reference flight), the first plan, then the rest of the replan
    ladder (built in flight between requests). ``mark`` (a profiler's) is told where each begins: "build",
    "build", "cold", "build", then "end"."""
    say = mark or (lambda _part: None)
    planner = make_planner(planner_name, mission)
    req = PlanRequest.initial(mission, oracle=True)
    say("build")
    prepare_s = plancache.prepare(planner, req)
    say("build")
    idle_s = plancache.build_deferred(planner)
    say("cold")
    t0 = time.perf_counter()
    plan = planner.plan(req)
    first_plan_s = time.perf_counter() - t0
    say("build")
    ladder_s = planner.prepare_replans(plan) if hasattr(planner, "prepare_replans") and plan.usable else 0.0
    say("end")
    return {
        "prepare_s": prepare_s,
        "idle_build_s": idle_s,
        "first_plan_s": first_plan_s,
        "replan_ladder_s": ladder_s,
        "build_s": prepare_s,  # before flight; the deferred builds overlap the arming and the climb
        "total_build_s": prepare_s + idle_s + ladder_s,
        "mission_time_s": plan.mission_time_s,
    }


def score(values: dict[str, float]) -> dict[str, dict[str, float | bool]]:
    """Each figure against :data:`TARGETS`: its value, the number before, the target, whether it is met and the
    gain over the number before (> 1 is better, whichever way the figure runs)."""
    table: dict[str, dict[str, float | bool]] = {}
    for name, (before, target, larger) in TARGETS.items():
        value = float(values[name])
        table[name] = {
            "value": value,
            "before": before,
            "target": target,
            "met": bool(value >= target if larger else value <= target),
            "gain": value / before if larger else before / value,
        }
    return table


def figures(mission: Mission, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every figure of the speed table (:data:`TARGETS`) on this machine, with what each came from.

    Order matters: the first start fills an empty disk cache (a temporary
    directory), the second start is measured after forgetting the process's
    caches; the evaluator's run is the second flight of this process (after the
    build), on the virtual clock.
    """

    def say(what: str) -> None:
        if progress:
            progress(what)

    with tempfile.TemporaryDirectory(prefix="corridor-bench-cache-") as cache:  # a first start finds nothing on disk
        saved = os.environ.get(plancache.CACHE_ENV)
        os.environ[plancache.CACHE_ENV] = cache
        try:
            say("build and first plan, first start")
            forget_process_caches()
            first = companion_start(mission, "cfc-sca-fast")
            say("build and first plan, second start")
            forget_process_caches()
            second = companion_start(mission, "cfc-sca-fast")
        finally:
            if saved is None:
                os.environ.pop(plancache.CACHE_ENV, None)
            else:
                os.environ[plancache.CACHE_ENV] = saved
    say("cfc-sca-fast: cold plan and warm replans")
    fast = run(mission, "cfc-sca-fast")
    say("dwa: replans")
    dwa = run(mission, "dwa")
    say("cfc-sca: cold plan on the paper's grid")
    paper = run(mission, "cfc-sca", max_replans=0)
    say("cfc-sca: cold plan on the paper's grid, after its build")
    paper_again = run(mission, "cfc-sca", max_replans=0)
    say("evaluator: one reference flight after the build")
    fly(mission, "cfc-sca-fast", mission.seed)
    flight = fly(mission, "cfc-sca-fast", mission.seed)
    virtual_s = float(flight.summary["virtual_time_s"])
    values = {
        "evaluator_speed_x": virtual_s / flight.wall_s,
        "warm_replan_p95_ms": fast["warm_ms"]["p95"],
        "cold_plan_s": second["first_plan_s"],
        "build_second_start_s": second["build_s"],
        "dwa_replan_p95_ms": dwa["warm_ms"]["p95"],
        "cfc_sca_cold_plan_s": paper_again["cold_s"],
    }
    table = score(values)
    return {
        "mission": mission.name,
        "figures": table,
        "details": {
            "first_start": first,
            "second_start": second,
            "cold_plan_every_size_built_s": fast["cold_s"],
            "evaluator": {
                "virtual_s": virtual_s,
                "wall_s": flight.wall_s,
                "mission_time_s": flight.summary["mission_time_s"],
                "completed": flight.summary["completed"],
                "replan_ms": flight.summary.get("replan_ms"),
            },
            "cfc-sca-fast": fast,
            "dwa": dwa,
            "cfc-sca": paper_again,
            "cfc-sca_first_cold_s": paper["cold_s"],
        },
    }
