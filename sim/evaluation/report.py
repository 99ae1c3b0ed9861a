"""``corridor eval``: every planner × node power × seed, then results.json, figures, a table.

Figures (PNG, planners overlaid, one column per node power) follow the paper's:
flight paths top view and 3-D with obstacles, node tracks and the corridor
(Fig. 4/7), remaining data (Fig. 5), instantaneous rate with r_min (Fig. 6),
energy ∫|a|dt (Fig. 8), speed (Fig. 9), altitude (Fig. 10).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.flight.executor import Latency
from companion.model.mission import Mission
from companion.planning.corridor import boundary_at_altitude
from companion.planning.scene import PlanRequest
from sim.evaluation.claims import PAPER_TIMES_S, claims, times
from sim.evaluation.evaluate import Run
from sim.evaluation.pool import Flight, bar, run_flights
from sim.world.world import World

COLORS = {
    "cfc-sca": "tab:red",
    "cfc-sca-fast": "tab:red",
    "astar-sca": "tab:blue",
    "dwa": "tab:green",
    "oracle": "tab:purple",
    "oracle-fast": "tab:pink",
    "cfc-sca-paper": "tab:orange",
    "astar-sca-paper": "tab:cyan",
}


def evaluate(
    mission: Mission,
    planners: list[str],
    powers: list[float] | None,
    seeds: int,
    progress: bool = True,
    latency: Latency = Latency.MEASURED,
    workers: int = 1,
    scheduler: str | None = None,
) -> list[Run]:
    """Every planner × node power × seed, in that order (see :func:`sim.evaluation.pool.run_flights` for where)."""
    flights = []
    for w in powers or [None]:
        m = mission.with_node_power(w) if w is not None else mission
        for p in planners:
            for s in range(seeds):
                label = f"{p} {m.nodes[0].power_mw:g} mW seed {s}" if m.nodes else f"{p} seed {s}"
                flights.append(Flight(m, p, mission.seed + s, latency, label))
    return run_flights(flights, workers, scheduler, bar if progress else None)


def results_json(mission: Mission, runs: list[Run]) -> dict[str, Any]:
    return {
        "mission": mission.name,
        "latency": runs[0].summary.get("latency") if runs else None,
        "runs": [{"planner": r.planner, "node_power_mw": r.node_power_mw, "seed": r.seed, **r.summary} for r in runs],
    }


def _row(r: Run) -> list[str]:
    s = r.summary
    mt = s.get("mission_time_s")
    got, need = s.get("bits_collected") or {}, s.get("bits_required") or {}
    clear = s.get("min_obstacle_clearance_m")
    p95 = (s.get("replan_ms") or {}).get("p95")
    return [
        r.planner,
        f"{r.node_power_mw:g} mW",
        str(r.seed),
        "yes" if s["completed"] else f"no ({s['exit']})",
        f"{mt:.1f} s" if mt else "—",
        f"{mt / s['lower_bound_s']:.3f}" if mt else "—",
        f"{s['energy']:.1f}" if s.get("energy") is not None else "—",
        ", ".join(f"{k} {got.get(k, 0) / 1e3:.0f}/{v / 1e3:.0f} kbit" for k, v in need.items()) or "—",
        f"{clear:.1f} m" if clear is not None else "—",
        f"{p95:.0f} ms" if p95 is not None else "—",
    ]


def table(runs: list[Run]) -> str:
    """A Markdown table: one row per run."""
    head = [
        "planner",
        "node power",
        "seed",
        "completed",
        "mission time",
        "ratio to bound",
        "energy",
        "data delivered",
        "min clearance",
        "replan p95",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(_row(r)) + " |" for r in runs]
    return "\n".join(lines)


def figures(mission: Mission, runs: list[Run], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    powers = sorted({r.node_power_mw for r in runs})
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    # the first seed's flights that started (one with no first plan has no series: nothing to draw)
    seed0 = [r for r in runs if r.seed == min(x.seed for x in runs) and len(r.series.get("t", ())) > 0]

    def panel(name: str, ylabel: str, values: Any, threshold: float | None = None) -> None:
        fig, axes = plt.subplots(1, len(powers), figsize=(5 * len(powers), 3.6), squeeze=False)
        for ax, power in zip(axes[0], powers, strict=True):
            for r in (x for x in seed0 if x.node_power_mw == power):
                for label, y in values(r):
                    ax.plot(r.series["t"], y, color=COLORS.get(r.planner), label=f"{r.planner}{label}", lw=1.3)
            if threshold is not None:
                ax.axhline(threshold, color="magenta", ls=":", label="r_min")
            ax.set_title(f"{mission.name}, node power {power:g} mW")
            ax.set_xlabel("mission time (s)")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
        if axes[0][0].get_legend_handles_labels()[0]:  # a flight that never planned draws no line
            axes[0][0].legend(fontsize=7)
        fig.tight_layout()
        path = out / f"{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    multi = len(mission.nodes) > 1

    def per_node(r: Run, col: Any) -> list:
        return [(f" {n.id}" if multi else "", col(r, i)) for i, n in enumerate(mission.nodes)]

    panel(
        "fig5_remaining_data",
        "remaining data (kbit)",
        lambda r: per_node(r, lambda r, i: (mission.nodes[i].data_bits - r.series["bits"][:, i]) / 1e3),
    )
    panel(
        "fig6_rate",
        "instantaneous rate (kbit/s)",
        lambda r: per_node(r, lambda r, i: r.series["rate"][:, i] / 1e3),
        threshold=mission.radio.min_rate_bps / 1e3,
    )

    def energy(r: Run) -> list:
        a = np.linalg.norm(np.diff(r.series["v"], axis=0), axis=1)
        return [("", np.concatenate([[0.0], np.cumsum(a)]))]

    panel("fig8_energy", "energy ∫|a|dt (m/s)", energy)
    panel("fig9_speed", "speed (m/s)", lambda r: [("", np.linalg.norm(r.series["v"], axis=1))])
    panel("fig10_altitude", "altitude (m)", lambda r: [("", r.series["p"][:, 2])])
    paths.append(_paths_figure(mission, seed0, powers, out, plt))
    return paths


def _paths_figure(mission: Mission, runs: list[Run], powers: list[float], out: Path, plt: Any) -> Path:
    fig = plt.figure(figsize=(5 * len(powers), 9))
    world = World(mission)
    t_grid = np.linspace(0.0, max((r.series["t"][-1] for r in runs), default=60.0), 60)
    for col, power in enumerate(powers):
        ax = fig.add_subplot(2, len(powers), col + 1)
        ax3 = fig.add_subplot(2, len(powers), len(powers) + col + 1, projection="3d")
        m = mission.with_node_power(power)
        for ob in m.obstacles:
            ax.add_patch(plt.Circle(ob.center_m, ob.radius_m, color="gray", alpha=0.5))
            ax.add_patch(
                plt.Circle(
                    ob.center_m, ob.radius_m + m.planner.safe_distance_m, color="gray", fill=False, ls="--", alpha=0.5
                )
            )
            th = np.linspace(0, 2 * np.pi, 30)
            for z in (0.0, ob.height_m):
                ax3.plot(
                    ob.center_m[0] + ob.radius_m * np.cos(th),
                    ob.center_m[1] + ob.radius_m * np.sin(th),
                    z,
                    color="gray",
                    lw=0.8,
                )
        nodes = np.array([world.node_positions_m(t) for t in t_grid])
        jams = np.array([world.jammer_positions_m(t) for t in t_grid])
        for i in range(nodes.shape[1]):
            ax.plot(nodes[:, i, 0], nodes[:, i, 1], color="purple", lw=2, label="node track" if i == 0 else None)
        for j in range(jams.shape[1]):
            ax.plot(jams[:, j, 0], jams[:, j, 1], color="darkred", lw=2, label="jammer track" if j == 0 else None)
        req = PlanRequest.initial(m, oracle=True)
        for i in range(len(m.nodes)):
            b = boundary_at_altitude(req, i, m.uav.start_m[2], 0.0)
            if len(b):
                ax.fill(b[:, 0], b[:, 1], color="lightgreen", alpha=0.35, label="corridor at t=0" if i == 0 else None)
        for r in (x for x in runs if x.node_power_mw == power):
            p = r.series["p"]
            ax.plot(p[:, 0], p[:, 1], color=COLORS.get(r.planner), label=r.planner, lw=1.5)
            ax3.plot(p[:, 0], p[:, 1], p[:, 2], color=COLORS.get(r.planner), lw=1.2)
        for pt in (m.uav.start_m, m.uav.end_m):
            ax.plot(pt[0], pt[1], "r^", ms=8)
        (gx0, gy0), (gx1, gy1) = m.uav.geofence_m
        ax.set_xlim(gx0, gx1)
        ax.set_ylim(gy0, gy1)
        ax3.set_xlim(gx0, gx1)
        ax3.set_ylim(gy0, gy1)
        ax3.set_zlim(0.0, m.uav.max_alt_m)
        ax.set_aspect("equal")
        ax.set_title(f"flight paths, {power:g} mW (top)")
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
        ax3.set_title("3-D")
        ax3.set_zlabel("altitude (m)")
        if col == 0:
            ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path = out / "fig4_7_paths.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run(
    mission_path: str,
    planners: list[str],
    powers: list[float] | None,
    seeds: int,
    out: Path,
    docs: Path | None = None,
    command: str = "corridor eval",
    latency: Latency = Latency.MEASURED,
    workers: int = 1,
    scheduler: str | None = None,
) -> int:
    mission = Mission.from_file(mission_path)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    runs = evaluate(mission, planners, powers, seeds, latency=latency, workers=workers, scheduler=scheduler)
    wall = time.perf_counter() - t0
    (out / "results.json").write_text(json.dumps(results_json(mission, runs), indent=1) + "\n")
    logs = out / "logs"  # each flight's warnings (the console shows the progress bar)
    logs.mkdir(exist_ok=True)
    for r in runs:
        (logs / f"{r.planner}--{r.node_power_mw:g}mW--seed{r.seed}.log").write_text(r.events_text())
    figs = figures(mission, runs, out)
    flown = simulated_s(runs)
    if docs is not None:
        write_docs(mission, runs, figs, docs, command)
    print(table(runs))
    print(
        f"\n{len(runs)} runs in {wall:.1f} s of wall time for {flown:.1f} s of simulated flight "
        f"({flown / wall:.1f}× real time); wrote {out / 'results.json'} and {len(figs)} figures"
    )
    return 0 if all(r.summary["completed"] for r in runs) else 1


def simulated_s(runs: list[Run]) -> float:
    """The virtual time the runs flew (s): the climb included, and the flights that did not complete (their
    mission time is None, which counted them as 0 s)."""
    return sum(float(r.summary["virtual_time_s"]) for r in runs)


def _paper_time(planner: str, power: float) -> float | None:
    base = planner.removesuffix("-paper").removesuffix("-fast")
    return PAPER_TIMES_S.get(power, {}).get(base)


def write_docs(mission: Mission, runs: list[Run], figs: list[Path], md_path: Path, command: str) -> None:
    """The Markdown report: the table, the paper's numbers beside ours, computed claims, the figures."""
    md_path.parent.mkdir(parents=True, exist_ok=True)
    fig_dir = md_path.parent / "figures" / mission.name
    fig_dir.mkdir(parents=True, exist_ok=True)
    rel = []
    for f in figs:
        target = fig_dir / f.name
        target.write_bytes(f.read_bytes())
        rel.append(target.relative_to(md_path.parent))
    results = results_json(mission, runs)
    t = times(results)
    planners = list(dict.fromkeys(p for p, _ in t))
    powers = sorted({w for _, w in t})
    lines = [
        f"# Results: {mission.name} mission",
        "",
        f"Generated by `{command}`.",
        "",
        "Every run flies the companion's own flight loop (`companion.flight.loop.FlightLoop`: tracking from noisy "
        f"reports, replanning every {mission.planner.replan_period_s:g} s with lead times that follow the measured "
        "solve latency, late plans re-anchored, the safety gate, completion on telemetry) against the simulator's "
        "autopilot, physics, world and fading radio on a virtual clock, take-off included. "
        f"Latency mode: `{results['latency']}` (a plan reaches the loop at its submit time plus its "
        "solve time). `oracle` and `oracle-fast` (cfc-sca and cfc-sca-fast) are given the true motion. "
        "`*-paper` planners keep the paper's protocol (K fixed "
        "from the initial path, §3–4); the others search for the minimum time. Data delivered is the simulator's "
        "radio count; clearance is the margin beyond radius + safe distance (negative = incursion).",
        "",
        table(runs),
        "",
    ]
    if any(_paper_time(p, w) for p in planners for w in powers):
        lines += [
            "## Against the paper",
            "",
            "| node power | planner | paper (≈, Fig. 5) | here | here / lower bound |",
            "|---|---|---|---|---|",
        ]
        bound = runs[0].summary["lower_bound_s"]
        for power in powers:
            for planner in planners:
                paper = _paper_time(planner, power)
                mt = t.get((planner, power))
                lines.append(
                    f"| {power:g} mW | {planner} | {f'{paper:.0f} s' if paper else '—'} | "
                    f"{f'{mt:.1f} s' if mt else 'not completed'} | {f'{mt / bound:.2f}' if mt else '—'} |"
                )
        lines.append("")
    found = claims(results)
    if found:
        lines += [
            "## What the numbers say",
            "",
            "Each line is computed from the table above (`sim/evaluation/claims.py`).",
            "",
        ]
        lines += [c.markdown() for c in found]
        lines.append("")
    for path in rel:
        lines += [f"![{path.stem}]({path.as_posix()})", ""]
    md_path.write_text("\n".join(lines) + "\n")
