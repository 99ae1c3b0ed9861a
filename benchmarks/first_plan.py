#!/usr/bin/env python3
"""Where a first plan's time goes: flies MISSION through the evaluator's flight loop up to its first plan request
(the request the flight makes, from its tracks), then times the planner's ``prepare`` and that first plan in
process CPU time, split into subproblem builds (fatrop's and IPOPT's) and convex solves by solver.

    python benchmarks/first_plan.py missions/multi-node.toml
    python benchmarks/first_plan.py runs/mc/missions/random-1-0016.toml --json runs/first-plan-0016.json

The flight stops once the first plan is made. Set ``CORRIDOR_CACHE=off`` to include the kinematic limit's solve in
``prepare``. Not part of the test run: the numbers are this machine's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.model.mission import Mission  # noqa: E402
from companion.planning.planners import PlannerKind  # noqa: E402
from companion.planning.sca import convex  # noqa: E402
from sim.evaluation.evaluate import fly  # noqa: E402


class _FirstPlanMade(BaseException):
    """Ends the flight once its first plan is measured (not an Exception: the executor catches those)."""


class _Timings:
    """CPU seconds of subproblem builds and solves, by what was built or which solver finished."""

    def __init__(self) -> None:
        self.builds: dict[str, list[float]] = defaultdict(list)
        self.solves: dict[str, list[float]] = defaultdict(list)
        self.on = False

    def install(self) -> None:
        sub = convex.ConvexSubproblem
        init, function, solve = sub.__init__, sub._function, sub.solve
        timings = self

        def timed_init(prob: convex.ConvexSubproblem, *args: Any, **kwargs: Any) -> None:
            t0 = time.process_time()
            init(prob, *args, **kwargs)
            if timings.on:
                timings.builds[prob.solvers[0]].append(time.process_time() - t0)

        def timed_function(prob: convex.ConvexSubproblem, solver: str) -> Any:
            new = solver not in prob._functions
            t0 = time.process_time()
            out = function(prob, solver)
            if timings.on and new and solver != prob.solvers[0]:
                timings.builds[solver].append(time.process_time() - t0)
            return out

        def timed_solve(prob: convex.ConvexSubproblem, *args: Any, **kwargs: Any) -> convex.SubSolution:
            t0 = time.process_time()
            out = solve(prob, *args, **kwargs)
            if timings.on:
                timings.solves[out.status.split(":")[0]].append(time.process_time() - t0)
            return out

        convex.ConvexSubproblem.__init__ = timed_init  # type: ignore[method-assign]
        convex.ConvexSubproblem._function = timed_function  # type: ignore[method-assign]
        convex.ConvexSubproblem.solve = timed_solve  # type: ignore[method-assign]


def measure(mission: Mission, planner: str) -> dict[str, Any]:
    """Fly ``mission`` to its first plan; returns the figures (CPU seconds)."""
    timings = _Timings()
    timings.install()
    out: dict[str, Any] = {"mission": mission.name, "planner": planner, "nodes": len(mission.nodes)}

    class Measured:
        def __init__(self, inner: Any) -> None:
            self.inner = inner
            self.name = inner.name

        def __getattr__(self, name: str) -> Any:
            return getattr(self.inner, name)

        def prepare(self, req: Any) -> Any:
            t0 = time.process_time()
            result = self.inner.prepare(req)
            out["prepare_s"] = time.process_time() - t0
            return result

        def plan(self, req: Any) -> Any:
            timings.on = True
            t0 = time.process_time()
            plan = self.inner.plan(req)
            out["first_plan_s"] = time.process_time() - t0
            timings.on = False
            out.update(
                status=plan.status.value,
                duration_s=plan.trajectory.duration_s,
                probes=len(plan.probes),
                iterations=plan.iterations,
                builds={k: {"count": len(v), "s": sum(v)} for k, v in timings.builds.items()},
                solves={k: {"count": len(v), "s": sum(v)} for k, v in timings.solves.items()},
            )
            raise _FirstPlanMade

    try:
        fly(mission, planner, mission.seed, wrap_planner=Measured)
    except _FirstPlanMade:
        return out
    raise RuntimeError(f"{mission.name}: the flight ended before its first plan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission", nargs="+")
    ap.add_argument("--planner", default=PlannerKind.CFC_SCA_FAST.value)
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()
    rows = []
    for path in args.mission:
        row = measure(Mission.from_file(path), PlannerKind.parse(args.planner).value)
        rows.append(row)
        builds = ", ".join(f"{k} {v['count']} in {v['s']:.1f} s" for k, v in row["builds"].items()) or "none"
        solves = ", ".join(f"{k} {v['count']} in {v['s']:.1f} s" for k, v in row["solves"].items())
        print(
            f"{row['mission']} ({row['nodes']} nodes): prepare {row['prepare_s']:.1f} s, first plan "
            f"{row['first_plan_s']:.1f} s ({row['status']}, {row['duration_s']:.1f} s, {row['probes']} probes); "
            f"builds {builds}; solves {solves}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
