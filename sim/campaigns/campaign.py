"""``corridor campaign random``: Monte Carlo over drawn missions, through the evaluator's one flight loop.

Layout of ``DIR``:

- ``missions/<name>.toml``: every drawn mission (:mod:`sim.campaigns.montecarlo`), re-flyable alone
  with ``corridor eval DIR/missions/<name>.toml``;
- ``screen.json``: the feasibility screen's verdict per mission and the screen's version (:mod:`sim.campaigns.screen`);
- ``runs/<name>--<planner>.json``: each flight's row, written as it ends, so an
  interrupted campaign resumes without flying it again;
- ``logs/<name>--<planner>.log``: each flight's warnings (plans dropped, late, re-anchored), one per line with
  its time in the flight (the console shows the progress bar only);
- ``reflights/<name>--<planner>.json``: with ``--refly-failures PLANNER``, each failed feasible mission flown
  again with that planner (e.g. ``oracle-fast``, the same planner given the true motion), the same row format;
- ``results.json``: the evaluator's format (``{"mission", "latency", "runs": [...]}``),
  each row the summary.json fields plus ``mission_file`` (relative to DIR) and
  ``feasible`` (true, or the screen's reason); the re-flights under ``"reflights"``;
- ``aggregate.json``: :func:`aggregate`'s figures, from which the report is written.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from companion.flight.executor import Latency
from companion.model.files import write_whole
from companion.model.mission import Mission, MissionError, VisitingOrder
from sim.campaigns import montecarlo, screen
from sim.evaluation.evaluate import Run
from sim.evaluation.pool import Flight, bar, run_flights, run_tasks
from sim.missionfile import dumps

log = logging.getLogger(__name__)

#: The evaluator's mission time limit (sim.evaluation.evaluate.fly), s: the screen judges against the same one.
TIME_LIMIT_S = 300.0
#: What counts as a limit violation in the flown truth: the plans are checked exactly elsewhere
#: (tests/checks.py); the vehicle's controller tracks them within these allowances.
SPEED_ALLOWANCE, ACCEL_ALLOWANCE, ALTITUDE_ALLOWANCE_M = 1.05, 1.25, 0.5
#: z for a two-sided 95 % interval.
Z95 = 1.959964


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (fractions)."""
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def draw_missions(
    out: Path, n: int, seed: int, visiting_order: VisitingOrder | None = None
) -> list[tuple[Path, Mission]]:
    """Draw (or find, identical) the campaign's missions in ``out/missions``; with ``visiting_order``, each mission
    file asks its planner for that order of the nodes (``[planner] visiting_order``), so that a mission re-flown
    alone from its file flies as the campaign flew it."""
    folder = out / "missions"
    folder.mkdir(parents=True, exist_ok=True)
    missions = []
    for k in range(n):
        data = montecarlo.draw(seed, k)
        if visiting_order is not None:
            data["planner"] = {**data["planner"], "visiting_order": visiting_order.value}
        path = folder / f"{data['name']}.toml"
        text = dumps(data)
        if not path.exists() or path.read_text(encoding="utf-8") != text:
            if path.exists() and any((out / "runs").glob(f"{data['name']}--*.json")):
                # its flights are of the mission as it was drawn then: resuming would mix two campaigns
                raise MissionError(
                    f"{path}: flown already as drawn otherwise (another --visiting-order, or another version of "
                    "the distribution); give the campaign another --out"
                )
            path.write_text(text, encoding="utf-8")
        missions.append((path, Mission.from_file(path)))
    return missions


def screened(
    out: Path,
    missions: list[tuple[Path, Mission]],
    workers: int = 1,
    scheduler: str | None = None,
    progress: bool = False,
) -> dict[str, bool | str]:
    """The screen's verdict per mission name, kept in ``out/screen.json`` with the screen's version
    (:data:`screen.VERSION`): verdicts of another version (or of the flat file before versions) are screened again.

    The missions not yet screened are screened where the flights fly (``workers`` local processes, or
    ``scheduler``; see :func:`sim.evaluation.pool.run_tasks`), and each verdict is kept as it comes, so an
    interrupted screen resumes where it stopped."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "screen.json"
    kept = json.loads(path.read_text()) if path.exists() else {}
    known: dict[str, bool | str] = {}
    if kept.get("version") == screen.VERSION:
        known = dict(kept["verdicts"])
    elif kept:
        log.info("%s: verdicts of another screen version; screening again", path)
    todo = [mission for _, mission in missions if mission.name not in known]

    def save() -> None:
        write_whole(path, json.dumps({"version": screen.VERSION, "verdicts": known}, indent=1) + "\n")

    def keep(k: int, verdict: bool | str) -> None:
        known[todo[k].name] = verdict
        save()

    if todo:
        labels = [f"screen {m.name}" for m in todo]
        run_tasks(screen_one, todo, labels, workers, scheduler, bar if progress else None, on_result=keep)
    save()
    return known


def screen_one(mission: Mission) -> bool | str:
    """The screen's verdict on one mission against the evaluator's time limit (what a worker runs)."""
    return screen.screen(mission, TIME_LIMIT_S)


def violations(mission: Mission, s: dict[str, Any]) -> list[str]:
    """The flown truth's limit violations (with the allowances above), and obstacle incursions."""
    u, out = mission.uav, []
    if s.get("max_speed_m_s") is not None and s["max_speed_m_s"] > u.max_speed_m_s * SPEED_ALLOWANCE:
        out.append(f"speed {s['max_speed_m_s']:.1f} m/s")
    if s.get("max_accel_m_s2") is not None and s["max_accel_m_s2"] > u.max_accel_m_s2 * ACCEL_ALLOWANCE:
        out.append(f"acceleration {s['max_accel_m_s2']:.1f} m/s²")
    lo, hi = s.get("altitude_range_m") or (u.min_alt_m, u.max_alt_m)
    if lo < u.min_alt_m - ALTITUDE_ALLOWANCE_M or hi > u.max_alt_m + ALTITUDE_ALLOWANCE_M:
        out.append(f"altitude {lo:.1f}–{hi:.1f} m")
    if s.get("geofence_ok") is False:
        excess = s.get("geofence_excess_m")
        out.append(f"geofence ({excess:.2f} m out)" if excess is not None else "geofence")
    return out


def write_row(target: Path, row: dict[str, Any]) -> None:
    """One flight's row, there whole or not at all (written aside, then renamed)."""
    write_whole(target, json.dumps(row) + "\n")


def write_log(out: Path, stem: str, run: Run) -> None:
    """A flight's warnings (``Run.events``) in ``out/logs/<stem>.log``: time in the flight (s), level, text."""
    folder = out / "logs"
    folder.mkdir(parents=True, exist_ok=True)
    write_whole(folder / f"{stem}.log", run.events_text())


def _row(out: Path, path: Path, mission: Mission, feasible: bool | str, run: Run) -> dict[str, Any]:
    s = run.summary
    row = {
        "planner": run.planner,
        "seed": run.seed,
        "mission_file": str(path.relative_to(out)),
        "feasible": feasible,
        **s,
    }
    row["wall_s"] = run.wall_s  # how long the flight took to fly here (campaign planning, not a result)
    row["incursion"] = s.get("min_obstacle_clearance_m") is not None and s["min_obstacle_clearance_m"] < 0.0
    row["limit_violations"] = violations(mission, s)
    return row


def run_random(
    n: int,
    seed: int,
    out: Path,
    planners: list[str],
    workers: int = 1,
    scheduler: str | None = None,
    latency: Latency = Latency.MEASURED,
    progress: bool = True,
    visiting_order: VisitingOrder | None = None,
    refly: str | None = None,
) -> dict[str, Any]:
    """Draw, screen and fly the campaign (resuming what ``out/runs`` holds); returns results.json's dict.
    ``visiting_order``: the planners' order of the nodes in every mission (None: the missions' default);
    ``refly``: a planner that flies every failed feasible mission again (see :func:`refly_failures`)."""
    missions = draw_missions(out, n, seed, visiting_order)
    verdicts = screened(out, missions, workers, scheduler, progress)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    todo: list[tuple[Path, Mission, str]] = []
    for path, mission in missions:
        for planner in planners:
            if not (runs_dir / f"{mission.name}--{planner}.json").exists():
                todo.append((path, mission, planner))
    if len(todo) < n * len(planners):
        log.info("resuming: %d of %d flights already flown", n * len(planners) - len(todo), n * len(planners))
    flights = [Flight(m, p, m.seed, latency, f"{m.name} {p}") for _, m, p in todo]

    def keep(k: int, run: Run) -> None:
        path, mission, planner = todo[k]
        row = _row(out, path, mission, verdicts[mission.name], run)
        write_log(out, f"{mission.name}--{planner}", run)  # before the row: a flight with a row has its log
        write_row(runs_dir / f"{mission.name}--{planner}.json", row)

    if flights:
        run_flights(flights, workers, scheduler, bar if progress else None, on_result=keep)
    rows = []
    for _, mission in missions:
        for planner in planners:
            rows.append(json.loads((runs_dir / f"{mission.name}--{planner}.json").read_text()))
    reflights = refly_failures(out, missions, rows, refly, workers, scheduler, latency, progress) if refly else []
    results = {
        "mission": f"random campaign: {n} missions, seed {seed}",
        "latency": latency.value,
        "campaign": {
            "kind": "random",
            "missions": n,
            "seed": seed,
            "planners": planners,
            "time_limit_s": TIME_LIMIT_S,
            # what the drawn missions ask for (their own default when the campaign does not say)
            "visiting_order": missions[0][1].planner.visiting_order.value if missions else None,
            "refly": refly,
        },
        "runs": rows,
        "reflights": reflights,
    }
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    aggregated = aggregate(results)
    (out / "aggregate.json").write_text(json.dumps(aggregated, indent=1) + "\n")
    return results


def failed_missions(rows: list[dict[str, Any]]) -> list[str]:
    """The mission files of the feasible missions some planner did not complete, in the rows' order, once each."""
    return list(dict.fromkeys(r["mission_file"] for r in rows if r["feasible"] is True and not r.get("completed")))


def refly_failures(
    out: Path,
    missions: list[tuple[Path, Mission]],
    rows: list[dict[str, Any]],
    planner: str,
    workers: int = 1,
    scheduler: str | None = None,
    latency: Latency = Latency.MEASURED,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Fly every failed feasible mission of ``rows`` again with ``planner`` (its seed, the same flight loop and
    latency mode), resuming what ``out/reflights`` holds; returns their rows in the failures' order.

    With ``oracle-fast`` (the campaign's planner given the true motion of every node and jammer) this splits the
    failures: one that completes with the true motion is one the planner flies with perfect positions; one that
    does not fails even then, on the planner or the machine (one flight each: with measured latency, a mission
    near the time limit can go either way)."""
    by_file = {str(path.relative_to(out)): (path, mission) for path, mission in missions}
    files = [f for f in failed_missions(rows) if f in by_file]
    folder = out / "reflights"
    folder.mkdir(parents=True, exist_ok=True)
    target = {f: folder / f"{by_file[f][1].name}--{planner}.json" for f in files}
    todo = [f for f in files if not target[f].exists()]
    verdict = {r["mission_file"]: r["feasible"] for r in rows}

    def keep(k: int, run: Run) -> None:
        path, mission = by_file[todo[k]]
        write_log(out, target[todo[k]].stem + "--reflight", run)
        write_row(target[todo[k]], _row(out, path, mission, verdict[todo[k]], run))

    if todo:
        flights = [
            Flight(by_file[f][1], planner, by_file[f][1].seed, latency, f"{by_file[f][1].name} {planner}") for f in todo
        ]
        run_flights(flights, workers, scheduler, bar if progress else None, on_result=keep)
    return [json.loads(target[f].read_text()) for f in files]


def _reflown(row: dict[str, Any] | None) -> dict[str, Any] | None:
    """What a failure's re-flight did (its planner, whether it completed, its time and the data it left short)."""
    if row is None:
        return None
    return {
        "planner": row["planner"],
        "completed": bool(row.get("completed")),
        "mission_time_s": row.get("mission_time_s"),
        "bits_short": _bits_short(row),
    }


def _bits_short(row: dict[str, Any]) -> dict[str, float]:
    """The data (bit) a flight's row left uncollected, per node it fell short on."""
    return {
        k: round(row["bits_required"][k] - v, 1)
        for k, v in (row.get("bits_collected") or {}).items()
        if row["bits_required"][k] - v > 1e-6
    }


def aggregate(results: dict[str, Any]) -> dict[str, Any]:
    """Per planner: the success rate of feasible missions (Wilson 95 %), incursions, limit violations, the time
    ratios' distribution, and every failure with its mission file and reason; computed from the rows alone."""
    rows = results["runs"]
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["planner"], []).append(r)
    oracle = {r["mission_file"]: r for r in by.get("oracle", []) if r.get("completed")}
    reflown = {r["mission_file"]: r for r in results.get("reflights") or []}
    out: dict[str, Any] = {"latency": results.get("latency"), "planners": {}}
    for planner, rs in by.items():
        feasible = [r for r in rs if r["feasible"] is True]
        done = [r for r in feasible if r.get("completed")]
        lo, hi = wilson(len(done), len(feasible))
        ratios = [r["mission_time_s"] / r["lower_bound_s"] for r in done if r.get("mission_time_s")]
        vs_oracle = [
            r["mission_time_s"] / oracle[r["mission_file"]]["mission_time_s"]
            for r in done
            if r["mission_file"] in oracle and r.get("mission_time_s")
        ]

        def quantiles(xs: list[float]) -> dict[str, float] | None:
            if not xs:
                return None
            a = np.asarray(xs)
            return {q: float(np.percentile(a, p)) for q, p in (("p10", 10), ("p50", 50), ("p90", 90))} | {
                "max": float(a.max()),
                "n": len(xs),
            }

        out["planners"][planner] = {
            "missions": len(rs),
            "feasible": len(feasible),
            "infeasible": len(rs) - len(feasible),
            "completed_feasible": len(done),
            "completed_infeasible": sum(1 for r in rs if r["feasible"] is not True and r.get("completed")),
            "success_rate": len(done) / len(feasible) if feasible else None,
            "success_ci95": [lo, hi],
            "incursions": sum(1 for r in rs if r.get("incursion")),
            "limit_violations": sum(1 for r in rs if r.get("limit_violations")),
            "by_nodes": _by_nodes(feasible),
            "time_ratio_lower_bound": quantiles(ratios),
            "time_ratio_oracle": quantiles(vs_oracle),
            "ratios": ratios,
            "failures": [
                {
                    "mission_file": r["mission_file"],
                    "exit": r.get("exit"),
                    "reason": r.get("infeasible") or _failure(r),
                    "bits_short": _bits_short(r),
                    # what the flight loop saw: for telling a slow plan from a lost one
                    "nodes": len(r["bits_required"]),
                    "first_plan_s": r.get("first_plan_s"),
                    "replans": r.get("replans"),
                    "replans_rejected": r.get("replans_rejected"),
                    "replans_improved": r.get("replans_improved"),
                    "end_error_m": r.get("end_error_m"),
                    "reflown": _reflown(reflown.get(r["mission_file"])),
                }
                for r in feasible
                if not r.get("completed")
            ],
            "infeasible_list": [
                {"mission_file": r["mission_file"], "reason": r["feasible"]} for r in rs if r["feasible"] is not True
            ],
            "violation_list": [
                {"mission_file": r["mission_file"], "what": r["limit_violations"]}
                for r in rs
                if r.get("limit_violations")
            ],
        }
    return out


def _by_nodes(feasible: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Feasible missions, completed ones and the success rate (Wilson 95 %) per number of nodes (string keys, as
    JSON has them), from the rows' ``bits_required``."""
    out: dict[str, dict[str, Any]] = {}
    for n in sorted({len(r["bits_required"]) for r in feasible}):
        rs = [r for r in feasible if len(r["bits_required"]) == n]
        done = sum(1 for r in rs if r.get("completed"))
        out[str(n)] = {
            "feasible": len(rs),
            "completed": done,
            "success_rate": done / len(rs),
            "success_ci95": wilson(done, len(rs)),
        }
    return out


def _failure(row: dict[str, Any]) -> str | None:
    """Why a flight ended short, from its row: its exit, and whether it had a plan at all."""
    if row.get("exit") == "timeout" and row.get("first_plan_s") is None:
        return "timeout before the first plan"
    return row.get("exit")


def _verdict(ok: bool) -> str:
    return "met" if ok else "**not met**"


def _short_text(bits_short: dict[str, float]) -> str:
    """A failure's data short (see :func:`_bits_short`) as the report's tables write it: "n2 30.0 kbit", or "none"."""
    return ", ".join(f"{k} {v / 1e3:.1f} kbit" for k, v in bits_short.items()) or "none"


def _reflight_lines(failures: list[tuple[str, dict[str, Any]]], planner: str | None, latency: str | None) -> list[str]:
    """The report's section on the failures flown again (``--refly-failures``), counted from their rows."""
    if planner is None:
        return []
    lines = ["", f"### The failures flown again with `{planner}`", ""]
    flown = [(p, f) for p, f in failures if f.get("reflown")]
    if not flown:
        return [*lines, "None was flown again."]
    done = [(p, f) for p, f in flown if f["reflown"]["completed"]]
    lines += [
        f"Each failed mission flown again with `{planner}` (its seed, the same flight loop and latency mode). "
        f"{len(done)} of the {len(flown)} failures flown again completed"
        + (f" with it; the other {len(flown) - len(done)} did not." if len(done) < len(flown) else " with it.")
        + (
            " `oracle-fast` is the campaign's planner given the true motion of every node and jammer: a failure it"
            " completes is one the planner flies with perfect positions; one it does not fails even then, on the"
            " planner or the machine."
            if planner == "oracle-fast"
            else ""
        )
        + (
            " One flight each: with measured latency a flight's solves follow the machine's timing, so a mission"
            " near the time limit can go either way."
            if latency == "measured"
            else ""
        ),
        "",
        f"| planner | mission | {planner}: completed | time (s) | data short |",
        "|---|---|---|---|---|",
    ]
    for p, f in flown:
        r = f["reflown"]
        short = _short_text(r["bits_short"])
        when = "–" if r["mission_time_s"] is None else f"{r['mission_time_s']:.1f}"
        lines.append(f"| {p} | `{f['mission_file']}` | {'yes' if r['completed'] else 'no'} | {when} | {short} |")
    return lines


def write_docs(results: dict[str, Any], aggregated: dict[str, Any], md_path: Path, command: str) -> None:
    """The Markdown report and its figure (time ratios), every comparison computed from ``aggregated``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    md_path.parent.mkdir(parents=True, exist_ok=True)
    fig_dir = md_path.parent / "figures" / md_path.stem  # one folder per report: two reports never collide
    fig_dir.mkdir(parents=True, exist_ok=True)
    camp = results["campaign"]
    lines = [
        "# Monte Carlo reliability: random missions",
        "",
        f"Generated by `{command}` (latency mode `{results.get('latency')}`: each flight through the evaluator's "
        "flight loop, the companion's own, on a virtual clock). Missions are drawn from the distribution in "
        "`sim/campaigns/montecarlo.py`; each is in the campaign folder's `missions/`, re-flyable alone with "
        "`corridor eval`. "
        f"{camp['missions']} missions, seed {camp['seed']}, time limit {camp['time_limit_s']:.0f} s, "
        f"visiting order `{camp.get('visiting_order', 'shortest')}`. "
        "A mission the independent screen (`sim/campaigns/screen.py`) finds infeasible is counted apart, "
        "never as a success.",
        "",
        "| planner | missions | feasible | completed (feasible) | success rate | 95 % CI | incursions "
        "| limit violations | time / lower bound p50 · p90 · max | time / oracle p50 · p90 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for planner, a in aggregated["planners"].items():
        rate = a["success_rate"]
        tr, to = a["time_ratio_lower_bound"], a["time_ratio_oracle"]
        lines.append(
            f"| {planner} | {a['missions']} | {a['feasible']} | {a['completed_feasible']} | "
            + (f"{rate:.1%}" if rate is not None else "–")
            + f" | {a['success_ci95'][0]:.1%}–{a['success_ci95'][1]:.1%} | {a['incursions']} | "
            + f"{a['limit_violations']} | "
            + (f"{tr['p50']:.2f} · {tr['p90']:.2f} · {tr['max']:.2f}" if tr else "–")
            + " | "
            + (f"{to['p50']:.3f} · {to['p90']:.3f}" if to else "–")
            + " |"
        )
    lines += ["", "## Against the goals", ""]
    for planner, a in aggregated["planners"].items():
        rate = a["success_rate"]
        if rate is None:
            lines.append(f"- {planner}: no feasible mission.")
            continue
        lines.append(
            f"- {planner}: {a['completed_feasible']} of {a['feasible']} feasible missions completed ({rate:.1%}, "
            f"95 % CI {a['success_ci95'][0]:.1%}–{a['success_ci95'][1]:.1%}); the goal of ≥ 99 % is "
            f"{_verdict(rate >= 0.99)} on the point estimate and {_verdict(a['success_ci95'][0] >= 0.99)} at the "
            f"interval's lower end. Incursions: {a['incursions']} (goal 0: {_verdict(a['incursions'] == 0)}). "
            f"Limit violations: {a['limit_violations']} (goal 0: {_verdict(a['limit_violations'] == 0)}). "
            f"Campaign size: {a['missions']} missions (goal ≥ 200: {_verdict(a['missions'] >= 200)})."
        )
    lines += ["", "## By number of nodes", "", "| planner | nodes | feasible | completed | success rate | 95 % CI |"]
    lines.append("|---|---|---|---|---|---|")
    for planner, a in aggregated["planners"].items():
        for n, b in a["by_nodes"].items():
            lo, hi = b["success_ci95"]
            lines.append(
                f"| {planner} | {n} | {b['feasible']} | {b['completed']} | {b['success_rate']:.1%} "
                f"| {lo:.1%}–{hi:.1%} |"
            )
    lines += [
        "",
        f"Limit violations count the flown truth beyond {SPEED_ALLOWANCE:g}× the speed limit, {ACCEL_ALLOWANCE:g}× "
        f"the acceleration limit or {ALTITUDE_ALLOWANCE_M:g} m outside the altitude band, or outside the geofence "
        "(the plans themselves are checked exactly by tests/checks.py); an incursion is any truth sample inside an "
        "obstacle's safety distance.",
        "",
    ]
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for planner, a in aggregated["planners"].items():
        if a["ratios"]:
            ax.hist(a["ratios"], bins=30, alpha=0.6, label=planner)
    ax.set_xlabel("mission time / kinematic lower bound")
    ax.set_ylabel("completed missions")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig_path = fig_dir / "time_ratios.png"
    fig.savefig(fig_path, dpi=110)
    plt.close(fig)
    lines += [
        f"![time ratios]({fig_path.relative_to(md_path.parent)})",
        "",
        "## Failures (feasible, not completed)",
        "",
    ]
    failures = [(planner, f) for planner, a in aggregated["planners"].items() for f in a["failures"]]
    if failures:
        all_data = [f for _, f in failures if not f["bits_short"]]
        lines += [
            f"{len(all_data)} of the {len(failures)} failures collected every bit and did not reach the end in time; "
            f"{len(failures) - len(all_data)} ended short of data. A replan is rejected when it is not flown "
            "(failed, a fallback, or stopped by the safety gate); the first plan's time is its measured solve.",
            "",
            "| planner | mission | nodes | why | data short | first plan (s) | replans rejected / made "
            "| improved | end error (m) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]

        def number(x: float | None, fmt: str) -> str:
            return "–" if x is None else format(x, fmt)

        for planner, f in failures:
            short = _short_text(f["bits_short"])
            lines.append(
                f"| {planner} | `{f['mission_file']}` | {f.get('nodes', '–')} | {f['reason']} | {short} "
                f"| {number(f.get('first_plan_s'), '.1f')} "
                f"| {f.get('replans_rejected', '–')} / {f.get('replans', '–')} "
                f"| {f.get('replans_improved', '–')} | {number(f.get('end_error_m'), '.0f')} |"
            )
        lines += _reflight_lines(failures, results.get("campaign", {}).get("refly"), results.get("latency"))
    else:
        lines.append("None.")
    lines += ["", "## Limit violations", ""]
    flagged = [(planner, v) for planner, a in aggregated["planners"].items() for v in a["violation_list"]]
    lines += [f"- {planner}: `{v['mission_file']}`: {', '.join(v['what'])}" for planner, v in flagged] or ["None."]
    lines += ["", "## Infeasible by the screen", ""]
    seen = set()
    for a in aggregated["planners"].values():
        for f in a["infeasible_list"]:
            if f["mission_file"] not in seen:
                seen.add(f["mission_file"])
                lines.append(f"- `{f['mission_file']}`: {f['reason']}")
    if not seen:
        lines.append("None.")
    md_path.write_text("\n".join(lines) + "\n", encoding="utf-8")
