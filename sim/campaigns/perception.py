"""``corridor campaign perception``: how much the flight suffers when the positions it is fed are poor.

Each mission is flown again with its ``[sensing]`` changed: report position noise
σ (m), report dropout (the fraction of reports lost) and report rate (Hz), several
seeds each, through the evaluator's flight loop, optionally with each of several
trackers (``[planner] prediction``: constant velocity or the IMM bank) and each of
several uncertainty margins (``[planner] uncertainty_sigmas``, k). Every
variant is written as a mission file
(``DIR/missions/<mission>--s<σ>-d<dropout>-r<rate>[-p<prediction>][-k<k>].toml``) so
that a failure can be re-flown alone; each flight's row is kept as it ends
(``DIR/runs/``), so an interrupted sweep resumes. A cell's time penalty is the
mean, over its completed flights, of the mission time against the same mission,
rate, prediction, margin and seed at the sweep's cleanest cell (smallest σ, no
dropout).
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from companion.flight.executor import Latency
from companion.model.mission import Mission, Prediction
from sim.campaigns.campaign import violations, wilson, write_log, write_row
from sim.evaluation.evaluate import Run
from sim.evaluation.pool import Flight, bar, run_flights
from sim.missionfile import dumps

SIGMAS_M = (2.0, 5.0, 10.0, 20.0, 50.0)
DROPOUTS = (0.0, 0.25, 0.5, 0.75)


def _tag(sigma_m: float, dropout: float, rate_hz: float, prediction: Prediction | None, margin: float | None) -> str:
    tag = f"s{sigma_m:g}-d{dropout:g}-r{rate_hz:g}"
    tag = tag if prediction is None else f"{tag}-p{prediction.value}"
    return tag if margin is None else f"{tag}-k{margin:g}"


def variants(
    sources: list[Path],
    out: Path,
    sigmas: tuple[float, ...],
    dropouts: tuple[float, ...],
    rates: tuple[float, ...],
    predictions: tuple[Prediction, ...] = (),
    margins: tuple[float, ...] = (),
) -> list[tuple[Path, Mission, dict[str, Any]]]:
    """Every mission × σ × dropout × rate × prediction × margin (k), written to ``out/missions``; ``rates``,
    ``predictions`` or ``margins`` empty: each mission's own."""
    folder = out / "missions"
    folder.mkdir(parents=True, exist_ok=True)
    found = []
    for src in sources:
        data = tomllib.loads(src.read_text(encoding="utf-8"))
        own_rate = float(data.get("sensing", {}).get("report_rate_hz", 2.0))
        for rate in rates or (own_rate,):
            for sigma in sigmas:
                for dropout in dropouts:
                    for prediction in predictions or (None,):
                        for margin in margins or (None,):
                            found.append(_variant(data, folder, sigma, dropout, rate, prediction, margin))
    return found


def _variant(
    data: dict[str, Any],
    folder: Path,
    sigma: float,
    dropout: float,
    rate: float,
    prediction: Prediction | None,
    margin: float | None,
) -> tuple[Path, Mission, dict[str, Any]]:
    """One variant of the mission ``data``: written to ``folder`` (unless it is there already), loaded, its cell."""
    variant = json.loads(json.dumps(data))
    variant["sensing"] = {
        **variant.get("sensing", {}),
        "position_noise_m": float(sigma),
        "dropout": float(dropout),
        "report_rate_hz": float(rate),
    }
    planner = dict(variant.get("planner", {}))
    if prediction is not None:
        planner["prediction"] = prediction.value
    if margin is not None:
        planner["uncertainty_sigmas"] = float(margin)
    if planner:
        variant["planner"] = planner
    path = folder / f"{data['name']}--{_tag(sigma, dropout, rate, prediction, margin)}.toml"
    text = dumps(variant)
    if not path.exists() or path.read_text(encoding="utf-8") != text:
        path.write_text(text, encoding="utf-8")
    mission = Mission.from_file(path)
    cell = {
        "sigma_m": float(sigma),
        "dropout": float(dropout),
        "rate_hz": float(rate),
        "prediction": mission.planner.prediction.value,
        "margin_sigmas": mission.planner.uncertainty_sigmas,
    }
    return path, mission, cell


def run(
    sources: list[Path],
    out: Path,
    seeds: int,
    planner: str = "cfc-sca-fast",
    sigmas: tuple[float, ...] = SIGMAS_M,
    dropouts: tuple[float, ...] = DROPOUTS,
    rates: tuple[float, ...] = (),
    predictions: tuple[Prediction, ...] = (),
    margins: tuple[float, ...] = (),
    workers: int = 1,
    scheduler: str | None = None,
    latency: Latency = Latency.MEASURED,
    progress: bool = True,
) -> dict[str, Any]:
    """Fly the sweep (resuming ``out/runs``); returns results.json's dict (also written, with aggregate.json)."""
    cells = variants(sources, out, sigmas, dropouts, rates, predictions, margins)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    jobs = [(path, m, cell, m.seed + s) for path, m, cell in cells for s in range(seeds)]

    def target(path: Path, seed: int) -> Path:
        return runs_dir / f"{path.stem}--seed{seed}.json"

    todo = [j for j in jobs if not target(j[0], j[3]).exists()]

    def keep(k: int, flown: Run) -> None:
        path, mission, cell, seed = todo[k]
        row = {
            "planner": flown.planner,
            "seed": seed,
            "mission_file": str(path.relative_to(out)),
            "source": mission.name,
            **cell,
            **flown.summary,
            "wall_s": flown.wall_s,
            "incursion": (flown.summary.get("min_obstacle_clearance_m") or 0.0) < 0.0,
            "limit_violations": violations(mission, flown.summary),
        }
        write_log(out, target(path, seed).stem, flown)
        write_row(target(path, seed), row)

    flights = [Flight(m, planner, seed, latency, f"{path.stem} seed {seed}") for path, m, _, seed in todo]
    if flights:
        run_flights(flights, workers, scheduler, bar if progress else None, on_result=keep)
    rows = [json.loads(target(path, seed).read_text()) for path, _, _, seed in jobs]
    results = {
        "mission": "perception sweep: " + ", ".join(p.stem for p in sources),
        "latency": latency.value,
        "campaign": {
            "kind": "perception",
            "sources": [str(p) for p in sources],
            "planner": planner,
            "seeds": seeds,
            "sigmas_m": list(sigmas),
            "dropouts": list(dropouts),
            "rates_hz": list(rates),
            "predictions": [p.value for p in predictions],
            "margins_sigmas": list(margins),
        },
        "runs": rows,
    }
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "aggregate.json").write_text(json.dumps(aggregate(results), indent=1) + "\n")
    return results


#: The perception goal (issue 11): at σ = 20 m and 50 % dropout, success ≥ 99 % and a time penalty ≤ 10 %.
SUCCESS_GOAL = 0.99
PENALTY_GOAL = 0.10


def aggregate(results: dict[str, Any]) -> dict[str, Any]:
    """Per (prediction, margin, rate, σ, dropout) cell: flights, completed, success (Wilson 95 %), mean mission
    time, mean time penalty against the cleanest cell of the same source mission, rate, prediction, margin and
    seed, incursions and violations; from the rows alone."""
    rows = results["runs"]
    sigma0 = min(r["sigma_m"] for r in rows)

    def pred(r: dict[str, Any]) -> str:
        return r.get("prediction", "")

    def same(r: dict[str, Any]) -> tuple:
        return (r["source"], r["rate_hz"], pred(r), margin_of(r), r["seed"])

    base = {
        same(r): r["mission_time_s"]
        for r in rows
        if r["sigma_m"] == sigma0 and r["dropout"] == 0.0 and r.get("completed")
    }
    cells: dict[tuple[str, float, float, float, float], list[dict[str, Any]]] = {}
    for r in rows:
        cells.setdefault((pred(r), margin_of(r), r["rate_hz"], r["sigma_m"], r["dropout"]), []).append(r)
    out = []
    for (prediction, margin, rate, sigma, dropout), rs in sorted(cells.items()):
        done = [r for r in rs if r.get("completed")]
        scored = [r for r in done if same(r) in base]
        penalties = [r["mission_time_s"] / base[same(r)] - 1.0 for r in scored]
        worst = None
        if penalties:
            k = int(np.argmax(penalties))
            worst = {"mission_file": scored[k]["mission_file"], "seed": scored[k]["seed"], "penalty": penalties[k]}
        lo, hi = wilson(len(done), len(rs))
        out.append(
            {
                "prediction": prediction,
                "margin_sigmas": margin,
                "rate_hz": rate,
                "sigma_m": sigma,
                "dropout": dropout,
                "flights": len(rs),
                "completed": len(done),
                "success_rate": len(done) / len(rs),
                "success_ci95": [lo, hi],
                "mission_time_mean_s": float(np.mean([r["mission_time_s"] for r in done])) if done else None,
                "time_penalty_mean": float(np.mean(penalties)) if penalties else None,
                "time_penalty_max": float(np.max(penalties)) if penalties else None,
                "time_penalty_median": float(np.median(penalties)) if penalties else None,
                "over_penalty_goal": sum(1 for p in penalties if p > PENALTY_GOAL),
                "worst": worst,
                "incursions": sum(1 for r in rs if r.get("incursion")),
                "limit_violations": sum(1 for r in rs if r.get("limit_violations")),
                "failures": [
                    {"mission_file": r["mission_file"], "seed": r["seed"], "exit": r.get("exit")}
                    for r in rs
                    if not r.get("completed")
                ],
            }
        )
    return {"baseline_sigma_m": sigma0, "cells": out}


def margin_of(r: dict[str, Any]) -> float:
    """A row's or cell's uncertainty margin k (rows of sweeps from before the margin was swept: 0, the default)."""
    return float(r.get("margin_sigmas", 0.0))


def _setting(c: dict[str, Any]) -> str:
    """', imm, k 2' — the tracker and margin a cell was flown with, for headings and captions."""
    return (f", {c['prediction']}" if c["prediction"] else "") + f", k {margin_of(c):g}"


def write_docs(results: dict[str, Any], aggregated: dict[str, Any], md_path: Path, command: str) -> None:
    """docs/perception.md: heat maps of success and time penalty over σ × dropout (one per report rate), the
    cell table, the goal at σ = 20 m and 50 % dropout, every failure; each comparison computed from the cells."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir = md_path.parent / "figures" / md_path.stem  # one folder per report: two sweeps' figures never collide
    fig_dir.mkdir(parents=True, exist_ok=True)
    cells = aggregated["cells"]
    camp = results["campaign"]
    lines = [
        "# Perception tolerance: noisy, lost and slow position reports",
        "",
        f"Generated by `{command}` (latency mode `{results.get('latency')}`; every flight through the evaluator's "
        f"flight loop). Planner `{camp['planner']}`, {camp['seeds']} seed(s) per cell, missions: "
        + ", ".join(f"`{s}`" for s in camp["sources"])
        + ". The time penalty is against the same mission, rate, tracker, margin and seed at "
        f"σ = {aggregated['baseline_sigma_m']:g} m with no dropout. k is the plan's uncertainty margin "
        "(`[planner] uncertainty_sigmas`; 0: none).",
        "",
    ]
    for prediction, margin, rate in sorted({(c["prediction"], margin_of(c), c["rate_hz"]) for c in cells}):
        sub = [c for c in cells if c["rate_hz"] == rate and c["prediction"] == prediction and margin_of(c) == margin]
        who = _setting(sub[0])
        sigmas = sorted({c["sigma_m"] for c in sub})
        drops = sorted({c["dropout"] for c in sub})
        grid = {(c["sigma_m"], c["dropout"]): c for c in sub}
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        for ax, key, title, fmt in (
            (axes[0], "success_rate", "success rate", "{:.0%}"),
            (axes[1], "time_penalty_mean", "mean time penalty", "{:+.0%}"),
        ):
            values = np.array(
                [[np.nan if grid[(s, d)][key] is None else grid[(s, d)][key] for d in drops] for s in sigmas]
            )
            im = ax.imshow(values, cmap="viridis" if key == "success_rate" else "magma_r", aspect="auto")
            ax.set_xticks(range(len(drops)), [f"{d:g}" for d in drops])
            ax.set_yticks(range(len(sigmas)), [f"{s:g}" for s in sigmas])
            ax.set_xlabel("report dropout")
            ax.set_ylabel("report noise σ (m)")
            ax.set_title(f"{title}, reports at {rate:g} Hz{who}", fontsize=9)
            for i in range(len(sigmas)):
                for j in range(len(drops)):
                    if np.isfinite(values[i, j]):
                        ax.text(j, i, fmt.format(values[i, j]), ha="center", va="center", color="w", fontsize=8)
            fig.colorbar(im, ax=ax)
        fig.tight_layout()
        fig_path = fig_dir / (f"heatmaps_r{rate:g}" + (f"_{prediction}" if prediction else "") + f"_k{margin:g}.png")
        fig.savefig(fig_path, dpi=110)
        plt.close(fig)
        lines += [f"![success and penalty at {rate:g} Hz{who}]({fig_path.relative_to(md_path.parent)})", ""]
    lines += [
        "| prediction | k | rate (Hz) | σ (m) | dropout | flights | completed | success | 95 % CI | mean penalty "
        "| max penalty | incursions | violations |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        pen = c["time_penalty_mean"]
        lines.append(
            f"| {c['prediction'] or '–'} | {margin_of(c):g} | {c['rate_hz']:g} | {c['sigma_m']:g} | {c['dropout']:g} "
            f"| {c['flights']} "
            f"| {c['completed']} | "
            f"{c['success_rate']:.0%} | {c['success_ci95'][0]:.0%}–{c['success_ci95'][1]:.0%} | "
            + (f"{pen:+.1%} | {c['time_penalty_max']:+.1%}" if pen is not None else "– | –")
            + f" | {c['incursions']} | {c['limit_violations']} |"
        )
    lines += ["", "## The goal: σ = 20 m, 50 % dropout", ""]
    goal = [c for c in cells if c["sigma_m"] == 20.0 and c["dropout"] == 0.5]
    if not goal:
        lines.append("This sweep has no σ = 20 m, 50 % dropout cell.")
    for c in goal:
        pen = c["time_penalty_mean"]
        ok_s, ok_p = c["success_rate"] >= SUCCESS_GOAL, pen is not None and pen <= PENALTY_GOAL
        lo, hi = c["success_ci95"]
        lines.append(
            f"- reports at {c['rate_hz']:g} Hz{_setting(c)}: "
            f"{c['completed']} of {c['flights']} flights completed "
            f"({c['success_rate']:.0%}, Wilson 95 % {lo:.1%}–{hi:.1%}; goal ≥ 99 %: "
            f"{'met' if ok_s else '**not met**'}"
            + (
                f"; the interval reaches below 99 %, so these {c['flights']} flights do not show the goal"
                if ok_s and lo < SUCCESS_GOAL
                else ""
            )
            + "); mean time penalty "
            + (f"{pen:+.1%}" if pen is not None else "not measurable")
            + f" (goal ≤ +10 %: {'met' if ok_p else '**not met**'})"
            + (
                f"; median {c['time_penalty_median']:+.1%}, {c['over_penalty_goal']} of "
                f"{c['completed']} completed flights over +10 %, the worst {c['worst']['penalty']:+.1%} "
                f"(`{c['worst']['mission_file']}` seed {c['worst']['seed']})"
                if c.get("worst")
                else ""
            )
            + "."
        )
    lines += _comparison(results["runs"], "prediction", "Prediction", "tracker (`[planner] prediction`)")
    lines += _comparison(
        results["runs"], "margin_sigmas", "Uncertainty margin", "margin (`[planner] uncertainty_sigmas`)"
    )
    lines += ["", "## Failures", ""]
    failures = [(c, f) for c in cells for f in c["failures"]]
    lines += [f"- `{f['mission_file']}` seed {f['seed']}: {f['exit']}" for _, f in failures] or ["None."]
    md_path.parent.mkdir(parents=True, exist_ok=True)
    md_path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _value(r: dict[str, Any], field: str) -> str:
    """A row's setting ``field`` ("prediction" or "margin_sigmas") as the comparison names it."""
    return r.get("prediction", "") if field == "prediction" else f"k = {margin_of(r):g}"


def _comparison(rows: list[dict[str, Any]], field: str, title: str, what: str) -> list[str]:
    """Paired comparison of the values of one setting (``field``: the tracker or the margin): the same source
    mission, other setting, rate, σ, dropout and seed flown with each value; nothing when the sweep has one."""
    other = "margin_sigmas" if field == "prediction" else "prediction"
    kinds = sorted({_value(r, field) for r in rows} - {""})
    if len(kinds) < 2:
        return []
    head = "k" if other == "margin_sigmas" else "prediction"
    lines = [
        "",
        f"## {title}: " + " against ".join(f"`{k}`" for k in kinds),
        "",
        f"Each pair is the same variant mission and seed flown with each {what}.",
        "",
        f"| source | {head} | rate (Hz) | σ (m) | dropout | "
        + " | ".join(f"{k}: completed, mean time" for k in kinds)
        + " |",
        "|---|---|---|---|---|" + "---|" * len(kinds),
    ]
    groups: dict[tuple, dict[str, list[dict[str, Any]]]] = {}
    for r in rows:
        setting = f"{margin_of(r):g}" if other == "margin_sigmas" else r.get("prediction", "") or "–"
        key = (r["source"], setting, r["rate_hz"], r["sigma_m"], r["dropout"])
        groups.setdefault(key, {}).setdefault(_value(r, field), []).append(r)
    paired: dict[str, list[float]] = {k: [] for k in kinds}
    wins = {k: 0 for k in kinds}
    for key, by in sorted(groups.items()):
        if not all(k in by for k in kinds):
            continue
        cols = []
        for k in kinds:
            done = [r for r in by[k] if r.get("completed")]
            mean = f"{np.mean([r['mission_time_s'] for r in done]):.1f} s" if done else "–"
            cols.append(f"{len(done)}/{len(by[k])}, {mean}")
        lines.append(f"| {key[0]} | {key[1]} | {key[2]:g} | {key[3]:g} | {key[4]:g} | " + " | ".join(cols) + " |")
        seeds = {r["seed"] for k in kinds for r in by[k]}
        for seed in sorted(seeds):
            flown = {k: next((r for r in by[k] if r["seed"] == seed), None) for k in kinds}
            if all(f is not None and f.get("completed") for f in flown.values()):
                for k in kinds:
                    paired[k].append(flown[k]["mission_time_s"])
                best = min(kinds, key=lambda k: flown[k]["mission_time_s"])
                wins[best] += 1
    n = len(paired[kinds[0]])
    lines.append("")
    if n:
        a, b = kinds[0], kinds[1]
        diff = float(np.mean(np.array(paired[b]) / np.array(paired[a]) - 1.0))
        lines.append(
            f"Over the {n} pairs that {'both' if len(kinds) == 2 else 'all'} completed, `{b}` flew {abs(diff):.1%} "
            f"{'longer' if diff > 0 else 'shorter'} on average than `{a}`; "
            + ", ".join(f"`{k}` was the faster in {wins[k]}" for k in kinds)
            + "."
        )
    done = {k: sum(1 for r in rows if _value(r, field) == k and r.get("completed")) for k in kinds}
    total = {k: sum(1 for r in rows if _value(r, field) == k) for k in kinds}
    lines.append("Completed: " + ", ".join(f"`{k}` {done[k]} of {total[k]}" for k in kinds) + ".")
    return lines
