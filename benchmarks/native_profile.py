#!/usr/bin/env python3
"""Where the speed table's time goes: every figure of ``corridor bench`` profiled, natively and in Python.

    python benchmarks/native_profile.py --out docs/profile.md      # missions/reference.toml

A child process runs the bench's workloads one after the other (:func:`child`) and writes when each
figure's part began and ended (the bench's ``mark`` callbacks, on ``CLOCK_MONOTONIC``). It runs twice:

- under ``perf record -e cpu-clock -k CLOCK_MONOTONIC``: each sample is the function the CPU was in, put in a
  figure by its time and in a category by its library (:func:`category`): CasADi's SX virtual machine
  evaluating the problem's functions, fatrop and blasfeo, IPOPT and MUMPS, CasADi's building, numpy, the
  Python interpreter, the C library and the kernel;
- under ``py-spy record --nonblocking`` (Python frames only): each sample is put in the part of the program
  (:data:`PARTS`) of its innermost project frame.

(py-spy's own native mode stops the process for each sample and put a third of the warm replans in
``clock_gettime``, which perf, sampling from the kernel, does not see: hence perf for the native side.)

Not part of the test run: it takes about ten minutes and needs Linux ``perf`` and ``pip install py-spy``.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from companion import bench
from sim.evaluation import evaluate, speed

ROOT = Path(__file__).resolve().parents[1]

#: Figure → the workload and the bench part (its ``mark``) that the speed table times.
FIGURES = {
    "build (second start)": ("second start", "build"),
    "cold plan (second start)": ("second start", "cold"),
    "warm replans": ("cfc-sca-fast", "warm"),
    "DWA replans": ("dwa", "warm"),
    "paper's grid cold plan": ("cfc-sca after its build", "cold"),
    "evaluator flight": ("evaluator", "flight"),
}
CATEGORIES = (
    "CasADi: the problem's functions (SX virtual machine)",
    "fatrop and blasfeo (with its CasADi interface)",
    "IPOPT, MUMPS and BLAS (with its CasADi interface)",
    "CasADi: building and bookkeeping",
    "numpy and libm",
    "Python interpreter",
    "C library and kernel (allocation, copies, pages)",
    "compiled kernels (numba: the DWA period)",
    "other",
)
#: Which part of the program a Python sample is in: the first that matches, searched from the innermost frame.
PARTS = (
    ("planner", ("companion/planning/",)),
    ("simulated vehicle and autopilot", ("sim/px4/",)),
    ("world (nodes, jammers, radio, reports)", ("sim/world/",)),
    ("flight loop and companion model", ("companion/flight/", "companion/model/")),
    ("evaluator and bench", ("sim/evaluation/", "companion/bench.py")),
)
_PERF_LINE = re.compile(r"^\s*(?P<t>\d+\.\d+):\s+[0-9a-f]+\s+(?P<sym>.*?)\s+\((?P<dso>[^()]*)\)\s*$")


def category(symbol: str, dso: str) -> str:
    """The category (:data:`CATEGORIES`) of a perf sample: the function the CPU was in and its library."""
    lib = Path(dso).name
    if "fatrop" in lib or "blasfeo" in lib:
        return CATEGORIES[1]
    if any(k in lib for k in ("ipopt", "mumps", "openblas", "gfortran", "lapack")):
        return CATEGORIES[2]
    if lib.startswith("libcasadi") or lib.startswith("_casadi"):
        return CATEGORIES[0] if "SXFunction::eval" in symbol else CATEGORIES[3]
    if "numpy" in dso or lib.startswith("libm.") or lib.startswith("libm-"):
        return CATEGORIES[4]
    if lib.startswith("libpython") or lib.startswith("python"):
        return CATEGORIES[5]
    if lib.startswith(("libc.", "libc-", "libstdc++", "ld-linux")) or "kernel" in lib:
        return CATEGORIES[6]
    if "llvmlite" in lib or dso in ("[unknown]", "//anon", "[anon]") or lib.startswith("perf-"):
        return CATEGORIES[7]  # code numba compiled at run time lives in anonymous memory that perf cannot name
    return CATEGORIES[8]


def part(frames: list[str]) -> str:
    """The part of the program (:data:`PARTS`) of a py-spy stack (root first): its innermost project frame."""
    for frame in reversed(frames):
        for name, keys in PARTS:
            if any(k in frame for k in keys):
                return name
    return "other"


class Timeline:
    """The child's marks: (monotonic time s, workload, part), sorted; a time's figure is its last mark's."""

    def __init__(self, marks: list[tuple[float, str, str]]) -> None:
        self.marks = sorted(marks)
        self.times = [m[0] for m in self.marks]
        self.names = {v: k for k, v in FIGURES.items()}

    def figure(self, t_s: float) -> str | None:
        i = bisect.bisect_right(self.times, t_s) - 1
        return None if i < 0 else self.names.get(self.marks[i][1:])


@dataclass
class Native:
    """One figure's perf samples: counts per category (:data:`CATEGORIES`) and per function (``sym (library)``)."""

    categories: collections.Counter = field(default_factory=collections.Counter)
    functions: collections.Counter = field(default_factory=collections.Counter)


def parse_perf(text: str, timeline: Timeline) -> dict[str, Native]:
    """``perf script -F time,ip,sym,dso`` → figure → its samples."""
    out: dict[str, Native] = {}
    for line in text.splitlines():
        m = _PERF_LINE.match(line)
        if not m:
            continue
        name = timeline.figure(float(m["t"]))
        if name is None:
            continue
        c = out.setdefault(name, Native())
        c.categories[category(m["sym"], m["dso"])] += 1
        c.functions[f"{m['sym'][:80]} ({Path(m['dso']).name})"] += 1
    return out


def parse_pyspy(raw: str) -> dict[str, collections.Counter]:
    """py-spy's raw output (``frame;frame;… count`` per line, root first) → figure → part counter. py-spy's
    samples carry no time: they are put in a figure by the workload's function and the bench's call under its
    entry (:func:`_pyspy_figure`)."""
    out: dict[str, collections.Counter] = {}
    for line in raw.splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        frames = stack.split(";")
        name = _pyspy_figure(frames)
        if name is not None:
            out.setdefault(name, collections.Counter())[part(frames)] += int(count)
    return out


#: py-spy sees the call stack, not the clock: the workload's function and the call under the bench's entry.
_PYSPY_CALLS = {
    "warm replans": ("w_fast", ("replan",)),
    "DWA replans": ("w_dwa", ("replan",)),
    "cold plan (second start)": ("w_second_start", ("plan",)),
    "build (second start)": ("w_second_start", ("prepare", "build_deferred", "prepare_replans")),
    "paper's grid cold plan": ("w_paper", ("plan",)),
    "evaluator flight": ("w_evaluator", None),
}


def _pyspy_figure(frames: list[str]) -> str | None:
    for name, (workload, calls) in _PYSPY_CALLS.items():
        if not any(f.startswith(f"{workload} (") for f in frames):
            continue
        if calls is None:
            return name
        for i, f in enumerate(frames):
            if f.startswith(("run (companion/bench.py", "companion_start (sim/evaluation/speed.py")):
                below = frames[i + 1].split(" (")[0] if i + 1 < len(frames) else ""
                if any(below == c or below.endswith(f".{c}") for c in calls):
                    return name
    return None


def report(native: dict[str, Native], parts: dict[str, collections.Counter], command: str) -> str:
    """The Markdown report: every share computed from the samples."""
    names = list(FIGURES)
    counts = {n: native.get(n, Native()).categories for n in names}
    totals = {n: sum(counts[n].values()) for n in names}
    lines = [
        "# Where the time goes: the speed table profiled",
        "",
        f"Generated by `{command}` on this project's 2-core machine. Each figure of the speed table (README,",
        "Performance) is profiled on the calls `corridor bench` times. The native shares are of perf's samples",
        "(`cpu-clock`, the function the CPU was in); the parts are of py-spy's (Python frames). Shares, not",
        "times: the times are the bench's.",
        "",
        "## Native: where the CPU was",
        "",
        "| category | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for k in CATEGORIES:
        cells = [f"{100 * counts[n][k] / totals[n]:.0f} %" if totals[n] else "–" for n in names]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    lines.append("| samples | " + " | ".join(str(totals[n]) for n in names) + " |")
    lines += ["", "## Python: which part of the program", ""]
    ptotals = {n: sum(parts.get(n, {}).values()) for n in names}
    keys = [p for p, _ in PARTS] + ["other"]
    lines += ["| part | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k in keys:
        cells = [f"{100 * parts.get(n, {}).get(k, 0) / ptotals[n]:.0f} %" if ptotals[n] else "–" for n in names]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    lines.append("| samples | " + " | ".join(str(ptotals[n]) for n in names) + " |")
    lines += ["", "## Per figure", ""]
    for n in names:
        c, total = counts[n], totals[n]
        if not total:
            lines.append(f"- **{n}**: no samples.")
            continue
        first, most = c.most_common(1)[0]
        solver = c[CATEGORIES[0]] + c[CATEGORIES[1]] + c[CATEGORIES[2]]
        text = f"- **{n}**: the largest share is {first} ({100 * most / total:.0f} %)"
        if 100 * solver / total >= 0.5:  # a share that rounds to 0 % is not stated
            text += (
                f"; the problem's functions and the solvers together are {100 * solver / total:.0f} %, and the "
                f"functions (SX virtual machine) are {100 * c[CATEGORIES[0]] / solver:.0f} % of that"
            )
        leaves = native[n].functions.most_common(3)
        text += ". Hottest functions: " + ", ".join(f"`{k}` {100 * v / total:.0f} %" for k, v in leaves) + "."
        lines.append(text)
    return "\n".join(lines).rstrip() + "\n"


def w_first_start(mission, mark) -> None:
    speed.forget_process_caches()
    speed.companion_start(mission, "cfc-sca-fast")


def w_second_start(mission, mark) -> None:
    speed.forget_process_caches()
    speed.companion_start(mission, "cfc-sca-fast", mark=mark("second start"))


def w_fast(mission, mark) -> None:
    bench.run(mission, "cfc-sca-fast", mark=mark("cfc-sca-fast"))


def w_dwa(mission, mark) -> None:
    bench.run(mission, "dwa", mark=mark("dwa"))


def w_paper_build(mission, mark) -> None:
    bench.run(mission, "cfc-sca", max_replans=0)


def w_paper(mission, mark) -> None:
    bench.run(mission, "cfc-sca", max_replans=0, mark=mark("cfc-sca after its build"))


def w_evaluator_warmup(mission, mark) -> None:
    evaluate.fly(mission, "cfc-sca-fast", mission.seed)


def w_evaluator(mission, mark) -> None:
    mark("evaluator")("flight")
    evaluate.fly(mission, "cfc-sca-fast", mission.seed)
    mark("evaluator")("end")


WORKLOADS = (
    w_first_start,
    w_second_start,
    w_fast,
    w_dwa,
    w_paper_build,
    w_paper,
    w_evaluator_warmup,
    w_evaluator,
)


def child(mission_path: str, marks_path: str) -> None:
    """The workloads in order (both starts in a fresh disk cache: the first finds nothing, the second its
    cache), writing ``[t_s, workload, part]`` marks to ``marks_path``."""
    import os

    from companion.flight import plancache
    from companion.model.mission import Mission

    mission = Mission.from_file(mission_path)
    marks: list[tuple[float, str, str]] = []

    def mark(workload: str):
        return lambda what: marks.append((time.monotonic(), workload, what))

    with tempfile.TemporaryDirectory(prefix="corridor-profile-cache-") as cache:
        os.environ[plancache.CACHE_ENV] = cache
        for w in WORKLOADS:
            t0 = time.perf_counter()
            w(mission, mark)
            marks.append((time.monotonic(), "", "between"))
            sys.stderr.write(f"{w.__name__}: {time.perf_counter() - t0:.1f} s\n")
    Path(marks_path).write_text(json.dumps(marks))


def _tool(name: str) -> str | None:
    beside = Path(sys.executable).with_name(name)  # a venv's, when its bin is not on PATH
    return str(beside) if beside.exists() else shutil.which(name)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mission", nargs="?", default="missions/reference.toml")
    parser.add_argument("--rate", type=int, default=200, help="samples per second (both recorders)")
    parser.add_argument("--out", default=None, help="write the Markdown report here (else print it)")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.mission, args.child)
        return 0
    perf, spy = _tool("perf"), _tool("py-spy")
    if perf is None or spy is None:
        sys.stderr.write("native_profile.py: needs Linux perf and py-spy (pip install py-spy)\n")
        return 2
    me = [sys.executable, str(Path(__file__).resolve()), args.mission, "--child"]
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        cmd = [perf, "record", "-q", "-e", "cpu-clock", "-F", str(args.rate), "-k", "CLOCK_MONOTONIC"]
        if subprocess.run([*cmd, "-o", str(t / "perf.data"), "--", *me, str(t / "marks1.json")], cwd=ROOT).returncode:
            return 1
        script = subprocess.run(
            [perf, "script", "-i", str(t / "perf.data"), "-F", "time,ip,sym,dso"],
            capture_output=True,
            text=True,
            cwd=ROOT,
        )
        timeline = Timeline([tuple(m) for m in json.loads((t / "marks1.json").read_text())])
        native = parse_perf(script.stdout, timeline)
        cmd = [spy, "record", "--nonblocking", "--format", "raw", "-r", str(args.rate), "-o", str(t / "spy.txt")]
        if subprocess.run([*cmd, "--", *me, str(t / "marks2.json")], cwd=ROOT).returncode:
            return 1
        parts = parse_pyspy((t / "spy.txt").read_text())
    command = "python benchmarks/native_profile.py" + (f" --out {args.out}" if args.out else "")
    text = report(native, parts, command)
    if args.out:
        Path(args.out).write_text(text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
