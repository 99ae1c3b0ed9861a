#!/usr/bin/env python3
"""Prediction error of the two trackers on every motion kind: writes docs/prediction.md.

    python benchmarks/prediction.py --docs docs/prediction.md

Each node of ``missions/multi-node.toml`` (a looping waypoint node, a constant-velocity
node, a static one) and a random walk (``hard-five-nodes.toml``'s kind) is reported at
the mission's report rate with Gaussian noise σ and dropout, and tracked by the
companion's own tracker (``companion.planning.prediction``) with each
``[planner] prediction``; the table is the RMS horizontal error of the prediction
``ahead`` seconds after each report (after a 20 s warm-up) against the truth
motion model. A second table weighs the prediction's velocity decay
(``TrackerConfig.velocity_decay_s``) against constant velocity minutes ahead, over
every node and jammer of the random campaign's first ``--drawn`` missions (seed 1),
by motion kind. Every comparison in the report is computed from the tables.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.model import motion  # noqa: E402
from companion.model.mission import Mission, Prediction  # noqa: E402
from companion.planning.prediction import (  # noqa: E402
    Track,
    TrackerConfig,
    TrackPrediction,
    track_of_reports,
    update,
)

AHEAD_S = (1.0, 5.0, 10.0, 20.0)
#: the long-horizon table: seconds ahead, track ages (s of reports), velocity decays compared (0: constant velocity)
LONG_AHEAD_S = (30.0, 60.0, 100.0, 200.0)
TRACK_AGES_S = (13.0, 60.0)
DECAYS_S = (0.0, 50.0, 100.0, 200.0)
#: the decay the comparisons weigh against constant velocity (the one the random campaign was flown with)
TRIED_DECAY_S = 100.0


def rms_errors_m(
    truth: motion.MotionModel, kind: Prediction, sigma_m: float, rate_hz: float, dropout: float, seed: int
) -> dict[float, float]:
    """RMS horizontal prediction error (m) at each horizon, over 300 s of reports."""
    rng = np.random.default_rng(seed)
    cfg = TrackerConfig(kind=kind)
    track, errs = None, {h: [] for h in AHEAD_S}
    for k in range(int(300.0 * rate_hz)):
        t = k / rate_hz
        if rng.random() < dropout:
            continue
        z = truth.position_m(np.array([t]))[0] + np.r_[rng.normal(0.0, sigma_m, 2), 0.0]
        track = Track.start(z, t, position_sigma_m=sigma_m) if track is None else update(track, z, sigma_m, t, cfg)
        if t < 20.0:
            continue
        pred = TrackPrediction(track, cfg)
        for h in AHEAD_S:
            e = pred.position_m(np.array([t + h]))[0] - truth.position_m(np.array([t + h]))[0]
            errs[h].append(float(np.hypot(e[0], e[1])))
    return {h: float(np.sqrt(np.mean(np.square(v)))) for h, v in errs.items()}


def noisy_reports(truth: motion.MotionModel, seconds: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """2 Hz position reports of ``truth`` with 2 m horizontal noise over ``seconds`` from 0 (the campaign's
    sensing): positions (N, 3) m ENU and times (N,) s."""
    t_s = 0.5 * np.arange(int(seconds * 2.0) + 1)
    noise = rng.normal(0.0, 2.0, (t_s.size, 2))
    return truth.position_m(t_s) + np.c_[noise, np.zeros(t_s.size)], t_s


def long_horizon_errors_m(drawn: int) -> dict[tuple[str, float, float], np.ndarray]:
    """Mean horizontal error (m) at :data:`LONG_AHEAD_S` of each velocity decay, per (motion kind, track age,
    decay), over every node and jammer of the random campaign's first ``drawn`` missions (seed 1): tracks from
    2 Hz reports with 2 m noise (the campaign's sensing), the still rule on, as the companion predicts."""
    from sim.campaigns.montecarlo import draw

    acc: dict[tuple[str, float, float], list[np.ndarray]] = {}
    ahead = np.array(LONG_AHEAD_S)
    for k in range(drawn):
        mission = Mission.from_dict(draw(1, k), f"random-1-{k:04d}")
        rng = np.random.default_rng(k)
        nodes, jammers = motion.truth_models(mission)
        specs = [*mission.nodes, *mission.jammers]
        for spec, truth in zip(specs, [*nodes, *jammers], strict=True):
            for age_s in TRACK_AGES_S:
                track = track_of_reports(*noisy_reports(truth, age_s, rng), 2.0)
                t_s = track.stamp_s + ahead
                true = truth.position_m(t_s)
                for tau in DECAYS_S:
                    p = TrackPrediction(track, TrackerConfig(velocity_decay_s=tau)).position_m(t_s)
                    err = np.linalg.norm((p - true)[:, :2], axis=1)
                    for kind in (spec.motion.kind.value, "all"):
                        acc.setdefault((kind, age_s, tau), []).append(err)
    return {key: np.mean(v, axis=0) for key, v in acc.items()}


def long_horizon_lines(drawn: int) -> list[str]:
    """The long-horizon table and its comparisons (:data:`TRIED_DECAY_S` against constant velocity)."""
    table = long_horizon_errors_m(drawn)
    default, tried = TrackerConfig().velocity_decay_s, TRIED_DECAY_S
    kinds = [*sorted({k for k, _, _ in table if k != "all"}), "all"]
    lines = [
        "",
        "## Minutes ahead: constant velocity against a decaying velocity",
        "",
        f"Every node and jammer of the random campaign's first {drawn} missions (seed 1), tracked from 2 Hz reports "
        "with 2 m noise for the given time, then predicted with the velocity decaying over τ "
        "(`TrackerConfig.velocity_decay_s`; τ 0 is constant velocity); mean horizontal error (m) at "
        + ", ".join(f"{h:g}" for h in LONG_AHEAD_S)
        + f" s ahead. The companion's default is τ = {default:g} s.",
        "",
        "| kind | track (s) | " + " | ".join(f"τ {tau:g} s" for tau in DECAYS_S) + " |",
        "|---|---|" + "---|" * len(DECAYS_S),
    ]
    for kind in kinds:
        for age in TRACK_AGES_S:
            cells = [" / ".join(f"{e:.0f}" for e in table[(kind, age, tau)]) for tau in DECAYS_S]
            lines.append(f"| {kind} | {age:g} | " + " | ".join(cells) + " |")
    lines += ["", f"τ = {tried:g} s against constant velocity, {LONG_AHEAD_S[-1]:g} s ahead:", ""]
    for kind in kinds:
        for age in TRACK_AGES_S:
            cv, dec = table[(kind, age, 0.0)][-1], table[(kind, age, tried)][-1]
            lines.append(f"- {kind}, {age:g} s track: {dec:.0f} m against {cv:.0f} m ({dec / cv:.0%}).")
    for age in TRACK_AGES_S:
        best = min(DECAYS_S, key=lambda tau: float(np.mean(table[("all", age, tau)])))
        lines.append(
            f"- Over every kind and horizon, {age:g} s tracks: the lowest mean error is τ = {best:g} s "
            f"({np.mean(table[('all', age, best)]):.0f} m; constant velocity "
            f"{np.mean(table[('all', age, 0.0)]):.0f} m)."
        )
    return lines


def truths(mission: Mission, seed: int) -> dict[str, motion.MotionModel]:
    rng = np.random.default_rng(seed)
    out = {f"{n.id} ({n.motion.kind.value})": motion.from_mission(n.position_m, n.motion, rng) for n in mission.nodes}
    out["random walk (2 m/s, 0.3 rad/√s)"] = motion.RandomWalk((0.0, 0.0, 0.0), 2.0, 0.3, rng)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mission", nargs="?", default=str(ROOT / "missions" / "multi-node.toml"))
    parser.add_argument("--sigmas", default="2,20", help="report noise σ, m (comma-separated)")
    parser.add_argument("--dropout", type=float, default=0.0)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--drawn", type=int, default=200, help="random missions in the long-horizon table")
    parser.add_argument("--docs", default=None, help="write the Markdown report here")
    args = parser.parse_args()
    mission = Mission.from_file(args.mission)
    rate = mission.sensing.report_rate_hz
    sigmas = [float(x) for x in args.sigmas.split(",")]
    kinds = (Prediction.CONSTANT_VELOCITY, Prediction.IMM)
    rows = []  # (σ, entity, kind) → errors averaged over seeds
    for sigma in sigmas:
        for seed in range(args.seeds):
            for name in truths(mission, mission.seed + seed):
                for kind in kinds:
                    # the same truth for both trackers: a fresh model of the same seed each time
                    fresh = truths(mission, mission.seed + seed)[name]
                    errs = rms_errors_m(fresh, kind, sigma, rate, args.dropout, seed)
                    rows.append((sigma, name, kind, seed, errs))
    table: dict[tuple[float, str, Prediction], dict[float, float]] = {}
    for sigma, name, kind, _, errs in rows:
        acc = table.setdefault((sigma, name, kind), {h: 0.0 for h in AHEAD_S})
        for h in AHEAD_S:
            acc[h] += errs[h] / args.seeds
    command = "python benchmarks/prediction.py" + (" " + " ".join(sys.argv[1:]) if sys.argv[1:] else "")
    lines = [
        "# Prediction: constant velocity against the IMM bank",
        "",
        f"Generated by `{command}`. Reports at {rate:g} Hz (the mission's), dropout {args.dropout:g}, "
        f"{args.seeds} seed(s); RMS horizontal error (m) of each tracker's prediction the given time ahead.",
        "",
        "| σ (m) | entity | " + " | ".join(f"{h:g} s: cv / imm" for h in AHEAD_S) + " |",
        "|---|---|" + "---|" * len(AHEAD_S),
    ]
    better, worse = [], []
    for sigma in sigmas:
        for name in truths(mission, mission.seed):
            cv, imm = table[(sigma, name, kinds[0])], table[(sigma, name, kinds[1])]
            cells = [f"{cv[h]:.1f} / {imm[h]:.1f}" for h in AHEAD_S]
            lines.append(f"| {sigma:g} | {name} | " + " | ".join(cells) + " |")
            ratio = imm[5.0] / cv[5.0]
            (better if ratio < 1.0 else worse).append((sigma, name, ratio))
    lines += ["", "At 5 s ahead (about the replan lead plus a few periods):", ""]
    lines += [f"- σ {s:g} m, {n}: the IMM's error is {r:.0%} of constant velocity's." for s, n, r in better + worse]
    lines += [
        "",
        f"The IMM predicts better in {len(better)} of {len(better) + len(worse)} (σ, entity) pairs at 5 s ahead.",
    ]
    lines += long_horizon_lines(args.drawn)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.docs:
        Path(args.docs).write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
