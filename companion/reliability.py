"""``corridor reliability``: fly every fault on every autopilot and write the table of what happened.

Each case is one ``corridor sitl`` run (its own processes and ports; real
autopilots on their own SITL instance), two at a time; a fault-free run per
autopilot is the baseline. The Markdown report is computed from the runs'
summary.json and truth.jsonl only: what the companion did (its own counters),
what the autopilot did (the modes in its telemetry during the fault), the
mission time against the baseline, the data lost and the safety margins.
"""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from companion import autopilot_sitl
from companion.flight.autopilots import AutopilotKind
from companion.model.faults import FaultKind, FaultSpec

BUILTIN_FAULTS = (
    "mavlink-outage@20s:5s",
    "zenoh-outage@15s:10s",
    "planner-error@10s",
    "planner-stall@12s:2s",
    "companion-kill@25s",
    "report-noise@18s:5s",
)
#: On the real autopilots: the faults whose handling depends on the autopilot's own failsafe.
REAL_FAULTS = ("mavlink-outage@20s:5s", "companion-kill@25s")
#: SITL instances of this command, per autopilot (PX4 has ten: the tests use 1–3 and 5–7)
INSTANCES = (4, 8, 9)


@dataclass(frozen=True)
class Case:
    autopilot: str
    fault: FaultSpec | None
    instance: int

    @property
    def name(self) -> str:
        return f"{self.autopilot}-{self.fault.kind.value if self.fault else 'baseline'}"


def cases(autopilots: tuple[str, ...]) -> list[Case]:
    out = []
    for ap in autopilots:
        specs = (None, *(BUILTIN_FAULTS if ap == "builtin" else REAL_FAULTS))
        for k, spec in enumerate(specs):
            out.append(Case(ap, FaultSpec.parse(spec) if spec else None, INSTANCES[k % len(INSTANCES)]))
    return out


def fly(case: Case, mission_path: str, out: Path, planner: str) -> Path:
    run_dir = out / case.name
    cmd = [sys.executable, "-m", "companion.cli", "sitl", mission_path, "--out", str(run_dir), "--planner", planner]
    cmd += ["--autopilot", case.autopilot, "--instance", str(case.instance), "--time-limit-s", "240"]
    if case.fault is not None:
        cmd += ["--fault", case.fault.text]
    run_dir.mkdir(parents=True, exist_ok=True)
    with (run_dir / "sitl.out").open("w") as fh:
        subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, timeout=1200, check=False)
    return run_dir


def _modes(run_dir: Path, start_wall_s: float | None, t0: float, t1: float) -> list[str]:
    """The autopilot's modes (its own telemetry, truth.jsonl) between mission times t0 and t1."""
    path = run_dir / "truth.jsonl"
    if start_wall_s is None or not path.exists():
        return []
    seen: list[str] = []
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if start_wall_s + t0 <= r["wall_s"] <= start_wall_s + t1 and r["mode"] not in seen:
            seen.append(r["mode"])
    return seen


def what_happened(run_dir: Path, summary: dict) -> str:
    """One sentence per fault, from the counters the run recorded."""
    f = summary["faults"][0]
    r, kind = f["response"], FaultKind(f["kind"])
    comp_path = run_dir / "companion.json"
    start = json.loads(comp_path.read_text()).get("mission_start_wall_s") if comp_path.exists() else None
    modes = ", ".join(_modes(run_dir, start, f["start_s"] + 1.5, f["start_s"] + f["duration_s"])) or "?"
    if kind is FaultKind.MAVLINK_OUTAGE:
        lost = r["link_outages_s"][0] if r.get("link_outages_s") else 0.0
        return (
            f"{f['relay']['dropped']} {f['relay'].get('unit', 'messages')} dropped; link lost for {lost:.1f} s; "
            f"autopilot in {modes}; "
            f"{r['recoveries']} recoveries, replanned from the vehicle"
        )
    if kind is FaultKind.ZENOH_OUTAGE:
        return (
            f"{f['relay']['connections_cut']} connection cut; no sample for {r['report_max_gap_s']:.1f} s, "
            f"flew on the predictions (their 1σ grew to {r.get('track_sigma_peak_m') or 0:.1f} m)"
        )
    if kind is FaultKind.PLANNER_ERROR:
        return f"{r['planner_errors']} solves raised; each dropped, the current plan flown on"
    if kind is FaultKind.PLANNER_STALL:
        stalls = [i for i in r["injected_faults"] if i["kind"] == "planner-stall"]
        stalled = stalls[0]["stalled_s"] if stalls else 0.0
        return f"a solve blocked {stalled:.1f} s; {r['replans_late']} late plan re-anchored, stream unbroken"
    if kind is FaultKind.COMPANION_KILL:
        gap = r.get("setpoint_gap_s")
        return (
            f"SIGKILL, restarted after {f['duration_s']:g} s; autopilot in {modes}; attached in the air: "
            f"{'yes' if r.get('attached_in_air') else 'no'}, journal {r['journal'].get('resumed_records')} records"
            + (f"; no setpoint for {gap:.1f} s (restart and start-up)" if gap is not None else "")
        )
    outliers = (r.get("rejected_by_kind") or {}).get("outlier", 0)
    return f"{r.get('reports_corrupted')} reports 40 m off; {outliers} dropped as outliers"


def report(runs: dict[Case, Path], command: str, flown_by: str | None = None) -> str:
    """docs/reliability.md from the runs' files."""
    summaries = {
        c: json.loads((d / "summary.json").read_text()) for c, d in runs.items() if (d / "summary.json").exists()
    }
    base = {c.autopilot: s for c, s in summaries.items() if c.fault is None}
    lines = [
        "# Reliability: faults flown",
        "",
        "Generated by",
        "",
        f"    {command}",
        "",
        *([f"from the runs flown by `{flown_by}`.", ""] if flown_by else []),
        "Each row is one `corridor sitl` flight of the reference mission with one fault injected where it happens "
        "(a lossy relay between the processes, SIGKILL, the simulated sensor, a planner wrapper), checked on the "
        "autopilot's own position log. *Time* is the mission time, *Δ* against the fault-free run on the same "
        "autopilot; *lost* is the data the radio had not delivered at the end; *clearance* the least distance "
        "to an obstacle's safety margin over the whole flight (negative: an incursion); *gap* the longest "
        "interval between the (last) companion's setpoints.",
        "",
        "| autopilot | fault | completed | what happened | time (s) | Δ (s) | lost (bit) | clearance (m) "
        "| geofence | gap (ms) |",
        "|---|---|---|---|---:|---:|---:|---:|---|---:|",
    ]
    for case, s in summaries.items():
        mt = s.get("mission_time_s")
        b = base.get(case.autopilot, {}).get("mission_time_s")
        delta = f"{mt - b:+.1f}" if mt is not None and b is not None and case.fault is not None else ""
        lost = sum(max(s["bits_required"][k] - v, 0.0) for k, v in s["bits_collected"].items())
        happened = what_happened(runs[case], s) if case.fault is not None else "no fault"
        clearance = s.get("min_obstacle_clearance_m")
        lines.append(
            f"| {case.autopilot} | {case.fault.text if case.fault else '—'} | {'yes' if s['completed'] else 'NO'} "
            f"| {happened} | {mt:.1f} | {delta} | {lost:.0f} | "
            + (f"{clearance:.1f}" if clearance is not None else "—")
            + f" | {'inside' if s.get('geofence_ok') else 'OUT'} | {s.get('setpoint_max_gap_ms') or 0:.0f} |"
            if mt is not None
            else f"| {case.autopilot} | {case.fault.text if case.fault else '—'} | NO | {s.get('exit')} | | | "
            f"{lost:.0f} | | | |"
        )
    missing = [c.name for c in runs if c not in summaries]
    completed = sum(bool(s["completed"]) for s in summaries.values())
    lines += ["", f"{completed} of {len(runs)} flights completed with every node's data."]
    if missing:
        lines.append(f"No summary (crashed runner): {', '.join(missing)}.")
    return "\n".join(lines) + "\n"


def run(
    mission_path: str,
    out: Path,
    docs: Path | None,
    autopilots: tuple[str, ...],
    planner: str,
    jobs: int,
    fly_runs: bool = True,
    only: tuple[str, ...] = (),
) -> int:
    """Fly the cases (unless ``fly_runs`` is False: the table from the runs already in ``out``) and write it.

    ``only``: fly just these fault kinds (and no baseline), re-using the other runs in ``out`` for the table.
    """
    usable = tuple(a for a in autopilots if a == "builtin" or autopilot_sitl.available(AutopilotKind(a)))
    for a in set(autopilots) - set(usable):
        print(f"corridor reliability: {a} SITL not found; skipped", flush=True)
    todo = cases(usable)
    dirs = [out / c.name for c in todo]
    if fly_runs:
        chosen = [c for c in todo if not only or (c.fault is not None and c.fault.kind.value in only)]
        print(f"corridor reliability: {len(chosen)} flights, {jobs} at a time, into {out}", flush=True)
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            list(pool.map(lambda c: fly(c, mission_path, out, planner), chosen))
    runs = dict(zip(todo, dirs, strict=True))
    command = "corridor " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["reliability"] else "corridor reliability"
    flown_by = None if fly_runs and not only else f"corridor reliability {mission_path} --out {out}"
    text = report(runs, command, flown_by)
    (out / "reliability.md").write_text(text)
    if docs is not None:
        docs.parent.mkdir(parents=True, exist_ok=True)
        docs.write_text(text)
    print(text, flush=True)
    ok = all(json.loads((d / "summary.json").read_text())["completed"] for d in dirs if (d / "summary.json").exists())
    return 0 if ok and all((d / "summary.json").exists() for d in dirs) else 1
