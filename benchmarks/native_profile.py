#!/usr/bin/env python3
"""Where the speed table's time goes: every figure of ``corridor bench`` profiled with native stacks (py-spy).

    python benchmarks/native_profile.py --out docs/profile.md          # missions/reference.toml
    python benchmarks/native_profile.py --from-raw runs/profile.txt    # the report of a recording made before

A child process runs the bench's workloads one after the other, each in a function of its own
(:data:`PHASES`), under ``py-spy record --native``; the samples are then attributed to a figure by those
functions (and, inside ``companion.bench.run``, by the call under it: the build, the cold plan or the warm
replans) and to a category by what the stack is doing (:func:`category`): a solver's function evaluations in
CasADi's SX virtual machine, the solver's own linear algebra, CasADi building, numpy, or Python. Shares, not
times: py-spy stops the process for every native sample, so the absolute times are the bench's
(``python benchmarks/speed.py``), not these.

Not part of the test run (it takes a few minutes and needs ``pip install py-spy``).
"""

from __future__ import annotations

import argparse
import collections
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from companion import bench
from sim.evaluation import evaluate, speed

ROOT = Path(__file__).resolve().parents[1]

#: The child's workload functions, in the order they run: each figure's samples are those under its function.
PHASES = (
    "p_first_start",
    "p_second_start",
    "p_fast",
    "p_dwa",
    "p_paper_build",
    "p_paper",
    "p_evaluator_warmup",
    "p_evaluator",
)
#: (figure, phase, the calls under ``companion.bench.run`` or ``speed.companion_start`` that the figure times
#: (a function or method name), or None for all of the phase)
FIGURES = (
    ("build (second start)", "p_second_start", ("prepare", "prepare_replans")),
    ("cold plan (second start)", "p_second_start", ("plan",)),
    ("warm replans", "p_fast", ("replan",)),
    ("DWA replans", "p_dwa", ("replan",)),
    ("paper's grid cold plan", "p_paper", ("plan",)),
    ("evaluator flight", "p_evaluator", None),
)
CATEGORIES = (
    "fatrop: function evaluations (SX virtual machine)",
    "fatrop: its own iteration and linear algebra (blasfeo)",
    "IPOPT: function evaluations (SX virtual machine)",
    "IPOPT: its own iteration and linear algebra (MUMPS)",
    "CasADi: building (symbolic derivatives, solver creation)",
    "CasADi: other calls",
    "numpy",
    "Python",
)
#: For the evaluator: which part of the program a sample is in (the first that matches, searched from the leaf).
PARTS = (
    ("planner", ("companion/planning/",)),
    ("simulated vehicle and autopilot", ("sim/px4/",)),
    ("world (nodes, jammers, radio, reports)", ("sim/world/",)),
    ("flight loop and companion", ("companion/flight/", "companion/model/")),
    ("evaluator", ("sim/evaluation/",)),
)


def category(frames: list[str]) -> str:
    """What a sample's stack (root first, as py-spy writes it) is doing: one of :data:`CATEGORIES`.

    Inside a solve (``FatropInterface::solve``, ``IpoptInterface::solve``) a sample is a function evaluation
    where CasADi evaluates the problem's functions (``calc_function``, ``IpoptUserClass::eval_*``,
    ``SXFunction::eval``), else the solver's own work; outside a solve, CasADi's work is building where it
    creates expressions, functions or solvers."""
    text = ";".join(frames)
    evaluating = any(k in text for k in ("SXFunction::eval", "calc_function", "IpoptUserClass::eval"))
    if "FatropInterface::solve" in text:
        return CATEGORIES[0] if evaluating else CATEGORIES[1]
    if "IpoptInterface::solve" in text:
        return CATEGORIES[2] if evaluating else CATEGORIES[3]
    if "casadi::" in text:
        evaluated = "SXFunction::eval" in text and "::init" not in text
        return CATEGORIES[5] if evaluated else CATEGORIES[4]
    leaf = frames[-1] if frames else ""
    if any(k in leaf for k in ("numpy", "_multiarray", "openblas")):
        return CATEGORIES[6]
    return CATEGORIES[7]


def part(frames: list[str]) -> str:
    """For the evaluator: the part of the program a sample is in (:data:`PARTS`), from the leaf upward."""
    for frame in reversed(frames):
        for name, keys in PARTS:
            if any(k in frame for k in keys):
                return name
    return "other"


def figure_of(frames: list[str]) -> str | None:
    """The figure a sample belongs to (:data:`FIGURES`), or None."""
    phase = next((p for p in PHASES for f in frames if f.startswith(f"{p} (")), None)
    if phase is None:
        return None
    for name, of, calls in FIGURES:
        if of != phase:
            continue
        if calls is None:
            return name
        for i, f in enumerate(frames):
            if f.startswith(("run (companion/bench.py", "companion_start (sim/evaluation/speed.py")):
                below = frames[i + 1].split(" (")[0] if i + 1 < len(frames) else ""
                if any(below == c or below.endswith(f".{c}") for c in calls):
                    return name
    return None


def parse(raw: str) -> dict[str, dict[str, collections.Counter]]:
    """py-spy's raw output (``frame;frame;… count`` per line) → figure → {"category", "part", "leaf"} counters."""
    out: dict[str, dict[str, collections.Counter]] = {}
    for line in raw.splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        frames = stack.split(";")
        name = figure_of(frames)
        if name is None:
            continue
        n = int(count)
        slot = out.setdefault(name, {k: collections.Counter() for k in ("category", "part", "leaf")})
        slot["category"][category(frames)] += n
        slot["part"][part(frames)] += n
        slot["leaf"][frames[-1][:100]] += n
    return out


def report(profile: dict[str, dict[str, collections.Counter]], command: str, rate_hz: int) -> str:
    """The Markdown report: every share computed from the samples."""
    lines = [
        "# Where the time goes: the speed table profiled",
        "",
        f"Generated by `{command}` (py-spy {rate_hz} Hz, native stacks, on this project's 2-core machine). Each",
        "figure of the speed table (README, Performance) is profiled on the same calls `corridor bench` times;",
        "the shares are of that figure's samples. py-spy stops the process for each native sample, so the times",
        "are the bench's, not these.",
        "",
        "| category | " + " | ".join(name for name, _, _ in FIGURES) + " |",
        "|---|" + "---|" * len(FIGURES),
    ]
    counts = [profile.get(name, {}).get("category", collections.Counter()) for name, _, _ in FIGURES]
    totals = [sum(c.values()) for c in counts]
    for k in CATEGORIES:
        cells = [f"{100 * c[k] / t:.0f} %" if t else "–" for c, t in zip(counts, totals, strict=True)]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    lines.append("| samples | " + " | ".join(str(t) for t in totals) + " |")
    lines += ["", "## In one sentence each", ""]
    for name, _, _ in FIGURES:
        c = profile.get(name, {}).get("category", collections.Counter())
        total = sum(c.values())
        if not total:
            lines.append(f"- {name}: no samples.")
            continue
        evals = c[CATEGORIES[0]] + c[CATEGORIES[2]]
        solver = evals + c[CATEGORIES[1]] + c[CATEGORIES[3]]
        first, most = c.most_common(1)[0]
        text = f"- {name}: the largest share is {first} ({100 * most / total:.0f} %); the solvers are "
        text += f"{100 * solver / total:.0f} %"
        if solver:
            text += f", and function evaluations in the SX virtual machine are {100 * evals / solver:.0f} % of that"
        lines.append(text + ".")
    flight = profile.get(FIGURES[-1][0])
    if flight:
        parts = flight["part"]
        total = sum(parts.values())
        lines += ["", "## The evaluator's flight, by part of the program", "", "| part | share |", "|---|---|"]
        for name, n in parts.most_common():
            lines.append(f"| {name} | {100 * n / total:.0f} % |")
    lines += ["", "## The hottest functions (the leaf of each sample) per figure", ""]
    for name, _, _ in FIGURES:
        leaves = profile.get(name, {}).get("leaf") or collections.Counter()
        total = sum(leaves.values())
        if not total:
            continue
        lines += [f"**{name}** ({total} samples)", "", "| function | share |", "|---|---|"]
        for leaf, n in leaves.most_common(8):
            lines.append(f"| `{leaf}` | {100 * n / total:.1f} % |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def p_first_start(mission) -> None:
    speed.forget_process_caches()
    speed.companion_start(mission, "cfc-sca-fast")


def p_second_start(mission) -> None:
    speed.forget_process_caches()
    speed.companion_start(mission, "cfc-sca-fast")


def p_fast(mission) -> None:
    bench.run(mission, "cfc-sca-fast")


def p_dwa(mission) -> None:
    bench.run(mission, "dwa")


def p_paper_build(mission) -> None:
    bench.run(mission, "cfc-sca", max_replans=0)


def p_paper(mission) -> None:
    bench.run(mission, "cfc-sca", max_replans=0)


def p_evaluator_warmup(mission) -> None:
    evaluate.fly(mission, "cfc-sca-fast", mission.seed)


def p_evaluator(mission) -> None:
    evaluate.fly(mission, "cfc-sca-fast", mission.seed)


def child(mission_path: str) -> None:
    """The workloads, one function each (their names are how the samples are attributed), in :data:`PHASES`'
    order: both starts in a fresh disk cache (the first finds nothing on disk, the second its cache)."""
    from companion.flight import plancache
    from companion.model.mission import Mission

    mission = Mission.from_file(mission_path)
    with tempfile.TemporaryDirectory(prefix="corridor-profile-cache-") as cache:
        os.environ[plancache.CACHE_ENV] = cache
        for name in PHASES:
            t0 = time.perf_counter()
            globals()[name](mission)
            sys.stderr.write(f"{name}: {time.perf_counter() - t0:.1f} s\n")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mission", nargs="?", default="missions/reference.toml")
    parser.add_argument("--rate", type=int, default=100, help="py-spy's samples per second")
    parser.add_argument("--raw", default=None, help="keep py-spy's raw recording here")
    parser.add_argument("--from-raw", default=None, help="report a raw recording made before (no run)")
    parser.add_argument("--out", default=None, help="write the Markdown report here (else print it)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.mission)
        return 0
    command = "python benchmarks/native_profile.py" + (f" --out {args.out}" if args.out else "")
    if args.from_raw:
        raw = Path(args.from_raw).read_text()
    else:
        spy = shutil.which("py-spy")
        if spy is None:
            sys.stderr.write("profile.py: py-spy not found (pip install py-spy)\n")
            return 2
        with tempfile.TemporaryDirectory() as tmp:
            target = Path(args.raw) if args.raw else Path(tmp) / "raw.txt"
            cmd = [spy, "record", "--native", "--format", "raw", "-r", str(args.rate), "-o", str(target), "--"]
            cmd += [sys.executable, str(Path(__file__).resolve()), args.mission, "--child"]
            done = subprocess.run(cmd, cwd=ROOT)
            if done.returncode != 0:
                return done.returncode
            raw = target.read_text()
    text = report(parse(raw), command, args.rate)
    if args.out:
        Path(args.out).write_text(text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
