#!/usr/bin/env python3
"""The speed table: runs ``corridor bench MISSION`` and prints every figure with the number before the speed work,
the target and the ratio; with ``--readme`` it also rewrites README's table between its markers.

    python benchmarks/speed.py                      # missions/reference.toml
    python benchmarks/speed.py --json runs/bench.json --readme README.md

Not part of the test run: the numbers are this machine's, and it takes about a minute.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- speed-table:begin -->", "<!-- speed-table:end -->"
LABELS = {
    "evaluator_speed_x": ("evaluator, one reference run after the build (virtual-clock speed)", "×"),
    "warm_replan_p95_ms": ("warm replan p95, reference mission", "ms"),
    "cold_plan_s": ("cold plan, reference mission: the companion's first plan on a second start", "s"),
    "build_second_start_s": ("one-time build before flight, on a second start", "s"),
    "dwa_replan_p95_ms": ("DWA replan p95", "ms"),
    "cfc_sca_cold_plan_s": ("cfc-sca (paper's grid) cold plan, after its build", "s"),
}


def _fmt(value: float, unit: str) -> str:
    text = f"{value:.1f}" if value >= 10 else f"{value:.2f}"
    return f"{text}×" if unit == "×" else f"{text} {unit}"


def table(result: dict, command: str) -> str:
    """The Markdown table of ``corridor bench``'s JSON: every cell computed from it."""
    lines = [
        f"`{command}` on this machine ({result['mission']}):",
        "",
        "| figure | before | target | now | gain | target met |",
        "|---|---|---|---|---|---|",
    ]
    for name, fig in result["figures"].items():
        label, unit = LABELS.get(name, (name, ""))
        lines.append(
            f"| {label} | {_fmt(fig['before'], unit)} | {_fmt(fig['target'], unit)} | {_fmt(fig['value'], unit)} "
            f"| {fig['gain']:.2f}× | {'yes' if fig['met'] else 'no'} |"
        )
    met = sum(1 for f in result["figures"].values() if f["met"])
    lines += ["", f"{met} of {len(result['figures'])} targets met."]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mission", nargs="?", default="missions/reference.toml")
    parser.add_argument("--json", default=None, help="also write corridor bench's JSON here")
    parser.add_argument("--from-json", default=None, help="print the table of a JSON written before (no run)")
    parser.add_argument("--readme", default=None, help="rewrite the table between the speed-table markers here")
    args = parser.parse_args()
    command = f"corridor bench {args.mission}"
    if args.from_json:
        result = json.loads(Path(args.from_json).read_text())
    else:
        out = subprocess.run(
            [sys.executable, "-m", "companion.cli", "bench", args.mission], cwd=ROOT, capture_output=True, text=True
        )
        if out.returncode != 0:
            sys.stderr.write(out.stderr)
            return out.returncode
        result = json.loads(out.stdout)
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(out.stdout)
    text = table(result, command)
    print(text)
    if args.readme:
        path = Path(args.readme)
        readme = path.read_text()
        if BEGIN not in readme or END not in readme:
            sys.stderr.write(f"{path}: no {BEGIN} … {END} markers\n")
            return 2
        head, rest = readme.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        path.write_text(f"{head}{BEGIN}\n{text}\n{END}{tail}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
