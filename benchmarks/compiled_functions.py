#!/usr/bin/env python3
"""What compiled functions would buy: fatrop with the subproblem's functions in CasADi's SX virtual machine
against the same fatrop with them generated as C and compiled (``nlpsol``'s ``jit``), on the subproblems that
reference warm replans solve at one size.

    python benchmarks/compiled_functions.py                  # 27 intervals, gcc -O1
    python benchmarks/compiled_functions.py --intervals 37 --flags=-O0

The bench's warm loop (:func:`companion.bench.run`) runs once with :meth:`ConvexSubproblem.solve` wrapped to
record the (subproblem, guess) pairs of that size; both solvers then solve every recorded pair (best of three
passes), and their solutions are compared. Not part of the test run (gcc takes tens of seconds per size).
"""

from __future__ import annotations

import argparse
import sys
import time

import casadi as ca
import numpy as np

from companion import bench
from companion.model.mission import Mission
from companion.planning.sca import convex


def recorded(mission: Mission, intervals: int, replans: int) -> list[tuple[convex.ConvexSubproblem, dict]]:
    """The solver inputs of every coarse-grid subproblem of ``intervals`` the bench's warm loop solves."""
    out: list[tuple[convex.ConvexSubproblem, dict]] = []
    solve = convex.ConvexSubproblem.solve

    def recording(self, sp, x0, solvers=None):
        if self.n == intervals and self.config.interval_slots > 1:
            out.append((self, self.solver_inputs(sp, x0)))
        return solve(self, sp, x0, solvers)

    convex.ConvexSubproblem.solve = recording
    try:
        bench.run(mission, "cfc-sca-fast", max_replans=replans)
    finally:
        convex.ConvexSubproblem.solve = solve
    return out


def timed(fn: ca.Function, inputs: list[dict]) -> tuple[float, int, list[np.ndarray]]:
    """Best of three passes over ``inputs``: (seconds, iterations, solutions)."""
    best = np.inf
    for _ in range(3):
        t0, iterations, xs = time.perf_counter(), 0, []
        for args in inputs:
            xs.append(np.asarray(fn(**args)["x"]).ravel())
            iterations += int(fn.stats()["iter_count"])
        best = min(best, time.perf_counter() - t0)
    return best, iterations, xs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mission", nargs="?", default="missions/reference.toml")
    parser.add_argument("--intervals", type=int, default=27, help="the subproblem size (a ladder size)")
    parser.add_argument("--flags", default="-O1", help="the C compiler's flags")
    parser.add_argument("--replans", type=int, default=60)
    args = parser.parse_args()
    pairs = recorded(Mission.from_file(args.mission), args.intervals, args.replans)
    if not pairs:
        sys.stderr.write(f"compiled_functions.py: no {args.intervals}-interval subproblem solved; try another size\n")
        return 2
    prob, inputs = pairs[0][0], [a for p, a in pairs if p is pairs[0][0]]
    print(f"{len(inputs)} solves of {args.intervals} intervals ({prob.nlp['x'].numel()} variables)")
    vm_s, vm_it, vm_x = timed(ca.nlpsol("vm", "fatrop", prob.nlp, prob.solver_options("fatrop")), inputs)
    print(f"SX virtual machine: {vm_s:.3f} s, {vm_it} iterations")
    opts = prob.solver_options("fatrop") | {
        "jit": True,
        "compiler": "shell",
        "jit_options": {"flags": args.flags.split(), "verbose": False},
    }
    t0 = time.perf_counter()
    compiled = ca.nlpsol("compiled", "fatrop", prob.nlp, opts)
    print(f"generated and compiled ({args.flags}): {time.perf_counter() - t0:.1f} s")
    c_s, c_it, c_x = timed(compiled, inputs)
    diff = max(float(np.max(np.abs(a - b))) for a, b in zip(c_x, vm_x, strict=True))
    print(f"compiled C: {c_s:.3f} s, {c_it} iterations ({vm_s / c_s:.2f}× faster); max |x_C - x_VM| = {diff:.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
