"""The ``corridor`` command line. Errors become one line on stderr and an exit code.

Exit codes: 0 success, 1 the job ran but did not succeed (no feasible plan),
2 bad input (mission file, arguments).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from pathlib import Path

import numpy as np

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_REFUSED = 0, 1, 2, 3
#: How long ``corridor companion --truth`` waits for the simulator's last truth rows, s.
TRUTH_SETTLE_S = 1.5


def _env(name: str, default: str | None = None) -> str | None:
    """``CORRIDOR_<name>`` from the environment, else ``default``: the companion's settings without a command line."""
    return os.environ.get(f"CORRIDOR_{name}") or default


def _mission(path: str, power_mw: float | None = None):
    from companion.model.mission import Mission

    mission = Mission.from_file(path)
    return mission.with_node_power(power_mw) if power_mw is not None else mission


def _write_json(path: str, data: object) -> None:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")


def cmd_plan(args: argparse.Namespace) -> int:
    from companion.planning.planners import make_planner
    from companion.planning.scene import PlanRequest

    mission = _mission(args.mission, args.node_power_mw)
    planner = make_planner(args.planner, mission)
    req = PlanRequest.initial(mission, oracle=args.oracle)
    from companion.flight.interrupt import interruptible

    plan = interruptible(lambda: planner.plan(req), name="plan")
    if args.out:
        _write_json(args.out, plan.to_json(mission))
    ratio = plan.mission_time_s / plan.lower_bound_s
    print(f"mission      {mission.name} ({args.mission})")
    print(
        f"planner      {plan.planner}{' (oracle)' if args.oracle else ''}, node power "
        f"{', '.join(f'{n.id} {n.power_mw:g} mW' for n in mission.nodes)}"
    )
    print(f"status       {plan.status.value}{': ' + plan.detail if plan.detail else ''}")
    print(
        f"mission time {plan.mission_time_s:.1f} s = {ratio:.3f} × lower bound {plan.lower_bound_s:.1f} s "
        f"(K = {plan.trajectory.slots} slots; the paper's K from the initial path: {plan.paper_slots})"
    )
    if plan.kinematic_limit_s is not None:
        print(
            f"kinematic    limit {plan.kinematic_limit_s:.2f} s (obstacle-aware fastest flight, data ignored): "
            f"{plan.mission_time_s / plan.kinematic_limit_s:.3f} × it"
        )
    if plan.probes:
        probes = ", ".join(
            f"{k * plan.trajectory.slot_s:g} s/{g * plan.trajectory.slot_s:g}{'✓' if ok else '✗'}"
            for k, g, ok in plan.probes
        )
        print(f"search       {len(plan.probes)} probes (horizon/grid, ✓ verified): {probes}")
    for node, got, need in zip(mission.nodes, plan.expected_bits, plan.required_bits, strict=True):
        print(f"data         {node.id}: {got / 1e3:.1f} kbit expected of {need / 1e3:.1f} kbit")
    speed = np.linalg.norm(plan.trajectory.velocity_m_s, axis=1).max()
    accel = np.linalg.norm(plan.trajectory.acceleration_m_s2, axis=1).max()
    print(
        f"limits       max speed {speed:.2f} m/s, max accel {accel:.2f} m/s², altitude "
        f"{plan.trajectory.position_m[:, 2].min():.1f}–{plan.trajectory.position_m[:, 2].max():.1f} m"
    )
    print(f"solver       {plan.iterations} SCA iterations in {plan.solve_time_s:.2f} s")
    if args.out:
        print(f"wrote        {args.out}")
    return EXIT_OK if plan.usable else EXIT_FAILED


def cmd_bench(args: argparse.Namespace) -> int:
    from companion import bench
    from companion.flight.interrupt import interruptible

    mission = _mission(args.mission, args.node_power_mw)
    if args.planner is None:  # every figure of the speed table (flies the evaluator: imported here only)
        from sim.evaluation import speed

        def say(what: str) -> None:
            print(f"bench: {what}", file=sys.stderr, flush=True)

        figures = interruptible(lambda: speed.figures(mission, say), name="bench")
        print(json.dumps(figures, indent=1))
        return EXIT_OK
    result = interruptible(lambda: bench.run(mission, args.planner, args.max_replans), name="bench")
    print(json.dumps(result, indent=1))
    return EXIT_OK if result["status"] in ("optimal", "feasible") else EXIT_FAILED


def _stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so that a run ends cleanly with its files closed."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        logging.getLogger("corridor").info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def _interrupt_on_sigterm() -> None:
    """SIGTERM (``kill PID``) interrupts flights run in worker processes as Ctrl-C does: the workers are stopped
    and what finished is kept (a campaign resumes from it), instead of the workers flying on orphaned."""
    signal.signal(signal.SIGTERM, signal.default_int_handler)


def _burst_on_sigusr1(runner: object, duration_s: float | None) -> None:
    """Fault injection (``corridor sitl --fault report-noise@…``): SIGUSR1 starts a burst of gross report errors."""
    if duration_s is None:
        return
    from companion.model.faults import NOISE_M

    def handler(signum: int, _frame: object) -> None:
        feed = getattr(runner, "feed", None)
        if feed is not None:
            feed.request_burst(duration_s, NOISE_M)

    signal.signal(signal.SIGUSR1, handler)


def cmd_sim(args: argparse.Namespace) -> int:
    from companion.model.signing import SigningKey
    from sim.app import Simulator  # the simulator is imported only by this subcommand

    mission = _mission(args.mission, args.node_power_mw)
    sim = Simulator(
        mission,
        args.mavlink or None,
        args.zenoh,
        truth_out=args.truth_out,
        rerun_out=args.rerun_out,
        recording_id=args.recording_id,
        epoch_s=args.epoch_s,
        signing_key=SigningKey.load(args.signing_key) if args.signing_key else None,
    )
    _burst_on_sigusr1(sim, args.report_noise_s)
    sim.run(_stop_on_signals())
    return EXIT_OK


def cmd_world(args: argparse.Namespace) -> int:
    from sim.world.external import ExternalWorld  # the world is imported only by this subcommand

    mission = _mission(args.mission, args.node_power_mw)
    world = ExternalWorld(
        mission,
        args.vehicle,
        args.zenoh,
        truth_out=args.truth_out,
        rerun_out=args.rerun_out,
        recording_id=args.recording_id,
        epoch_s=args.epoch_s,
    )
    _burst_on_sigusr1(world, args.report_noise_s)
    world.run(_stop_on_signals())
    return EXIT_OK


def cmd_companion(args: argparse.Namespace) -> int:
    from companion import app
    from companion.flight.autopilots import AutopilotKind
    from companion.flight.loopconfig import ExitReason
    from companion.model.faults import FaultSpec
    from companion.model.mission import MissionError
    from companion.model.signing import SigningKey
    from companion.planning.planners import PlannerKind

    if args.mission is None:
        raise MissionError("companion: no mission file (give MISSION or set CORRIDOR_MISSION)")
    PlannerKind.parse(args.planner)
    mission = _mission(args.mission, args.node_power_mw)
    resume = args.resume
    if args.auto_resume and not resume:
        import time

        from companion.flight import outdir

        resume = outdir.claim(Path(args.out), mission.name, int(args.keep_free_mb * 2**20), time.time())
    print(
        f"corridor companion: {mission.name}, autopilot on {args.mavlink}, writing {args.out}"
        + (" (resuming its flight)" if resume else ""),
        flush=True,
    )
    reason, summary = app.run(
        mission,
        args.mavlink,
        args.zenoh,
        Path(args.out),
        args.planner,
        _stop_on_signals(),
        args.recording_id,
        args.epoch_s,
        args.time_limit_s,
        args.link_wait_s,
        None if args.autopilot == "auto" else AutopilotKind(args.autopilot),
        resume=resume,
        faults=tuple(FaultSpec.parse(f) for f in args.inject_fault),
        signing_key=SigningKey.load(args.signing_key) if args.signing_key else None,
        recording_min_free_mb=args.min_free_mb,
    )
    print(
        f"corridor companion: exit: {reason.value}"
        + (f", mission time {summary['mission_time_s']:.1f} s" if summary.get("mission_time_s") else ""),
        flush=True,
    )
    if args.truth:
        return _score_against_truth(mission, Path(args.truth), Path(args.out))
    return EXIT_OK if reason is ExitReason.COMPLETED else EXIT_FAILED


def _score_against_truth(mission, truth_path: Path, out: Path) -> int:
    """The compose flight's verdict: summary.json from the simulator's truth file, once it has caught up."""
    import time

    from companion import sitl

    time.sleep(TRUTH_SETTLE_S)  # the simulator appends its truth rows twice a second
    summary, _ = sitl.score(mission, truth_path, out, "builtin")
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    print(f"corridor companion: against the truth: {sitl.outcome(summary)}; wrote {out / 'summary.json'}", flush=True)
    return EXIT_OK if summary["completed"] else EXIT_FAILED


def cmd_sitl(args: argparse.Namespace) -> int:
    from companion import sitl
    from companion.model.faults import FaultSpec
    from companion.model.signing import SigningError, SigningKey

    if args.signing_key:
        if args.autopilot != "builtin":
            raise SigningError("--signing-key: the real SITL autopilots are started unsigned (builtin only)")
        SigningKey.load(args.signing_key)  # refuse a bad key before starting anything

    _mission(args.mission, args.node_power_mw)  # validate before starting anything
    return sitl.run(
        args.mission,
        Path(args.out),
        args.planner,
        args.node_power_mw,
        args.time_limit_s,
        autopilot=args.autopilot,
        instance=args.instance,
        faults=tuple(FaultSpec.parse(f) for f in args.fault),
        signing_key=args.signing_key,
        gcs_port=args.gcs_port,
        zenoh_secure=Path(args.zenoh_secure) if args.zenoh_secure else None,
    )


def cmd_eval(args: argparse.Namespace) -> int:
    _interrupt_on_sigterm()
    from sim.evaluation import report  # the evaluator flies the simulator in-process: imported by this subcommand only

    _mission(args.mission)
    powers = [float(x) for x in args.node_power_mw.split(",")] if args.node_power_mw else None
    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    from companion.planning.planners import PlannerKind

    for p in planners:
        PlannerKind.parse(p)
    command = "corridor " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["eval"] else "corridor eval"
    docs = Path(args.docs) if args.docs else None
    from companion.flight.executor import Latency
    from sim.evaluation.pool import default_workers

    workers = default_workers() if args.workers is None else args.workers
    return report.run(
        args.mission,
        planners,
        powers,
        args.seeds,
        Path(args.out),
        docs,
        command,
        latency=Latency(args.latency),
        workers=workers,
        scheduler=args.scheduler,
    )


def cmd_preflight(args: argparse.Namespace) -> int:
    from companion import preflight
    from companion.model.mission import MissionError

    if args.mission is None:
        raise MissionError("preflight: no mission file (give MISSION or set CORRIDOR_MISSION)")
    mission = _mission(args.mission)
    print(f"corridor preflight: {mission.name} ({args.mission}), autopilot on {args.mavlink}", flush=True)
    ok = preflight.run(
        mission,
        args.mavlink,
        args.zenoh,
        Path(args.out),
        args.listen_s,
        args.time_limit_s,
        lambda text: print(text, flush=True),
    )
    return EXIT_OK if ok else EXIT_FAILED


def cmd_report(args: argparse.Namespace) -> int:
    from companion import sitl
    from sim.evaluation import recorded  # the figures are the evaluator's: imported by this subcommand only

    out = Path(args.out)
    try:
        summary = recorded.report(Path(args.run), out)
    except recorded.RecordingError as exc:
        print(f"corridor: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"corridor report: {sitl.outcome(summary)}; wrote {out / 'summary.json'} and figures", flush=True)
    return EXIT_OK


def cmd_campaign(args: argparse.Namespace) -> int:
    _interrupt_on_sigterm()
    from companion.flight.executor import Latency
    from companion.model.mission import VisitingOrder
    from companion.planning.planners import PlannerKind
    from sim.campaigns import campaign  # flies the simulator in-process: imported by this subcommand only
    from sim.evaluation.pool import default_workers

    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    for p in planners or [""]:
        PlannerKind.parse(p)
    out = Path(args.out)
    command = "corridor " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["campaign"] else "corridor campaign random"
    workers = default_workers() if args.workers is None else args.workers
    order = VisitingOrder(args.visiting_order) if args.visiting_order else None
    results = campaign.run_random(
        args.missions,
        args.seed,
        out,
        planners,
        workers,
        args.scheduler,
        Latency(args.latency),
        visiting_order=order,
        refly=args.refly_failures,
    )
    aggregated = json.loads((out / "aggregate.json").read_text())
    if args.docs:
        campaign.write_docs(results, aggregated, Path(args.docs), command)
    for planner, a in aggregated["planners"].items():
        rate = a["success_rate"]
        print(
            f"{planner:<14} feasible {a['feasible']}/{a['missions']}, completed {a['completed_feasible']}"
            + (
                f" ({rate:.1%}, 95 % CI {a['success_ci95'][0]:.1%}–{a['success_ci95'][1]:.1%})"
                if rate is not None
                else ""
            )
            + f", incursions {a['incursions']}, limit violations {a['limit_violations']}, failures {len(a['failures'])}"
        )
    print(f"wrote {out / 'results.json'}" + (f" and {args.docs}" if args.docs else ""))
    return EXIT_OK


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _predictions(text: str) -> tuple:
    from companion.model.mission import Prediction

    try:
        return tuple(Prediction(x.strip()) for x in text.split(",") if x.strip())
    except ValueError:
        kinds = ", ".join(p.value for p in Prediction)
        raise argparse.ArgumentTypeError(f"expected comma-separated trackers ({kinds}), got {text!r}") from None


def cmd_perception(args: argparse.Namespace) -> int:
    _interrupt_on_sigterm()
    from companion.flight.executor import Latency
    from companion.planning.planners import PlannerKind
    from sim.campaigns import perception  # flies the simulator in-process: imported by this subcommand only
    from sim.evaluation.pool import default_workers

    PlannerKind.parse(args.planner)
    for path in args.missions:
        _mission(path)  # validate before flying anything
    out = Path(args.out)
    command = "corridor " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["campaign"] else "corridor campaign perception"
    workers = default_workers() if args.workers is None else args.workers
    results = perception.run(
        [Path(m) for m in args.missions],
        out,
        args.seeds,
        args.planner,
        args.sigmas,
        args.dropouts,
        args.rates,
        args.predictions,
        args.margins,
        workers,
        args.scheduler,
        Latency(args.latency),
    )
    aggregated = json.loads((out / "aggregate.json").read_text())
    if args.docs:
        perception.write_docs(results, aggregated, Path(args.docs), command)
    for c in aggregated["cells"]:
        pen = c["time_penalty_mean"]
        print(
            (f"{c['prediction']}  " if c["prediction"] else "")
            + f"k {c['margin_sigmas']:g}  rate {c['rate_hz']:g} Hz  "
            f"σ {c['sigma_m']:>4g} m  dropout {c['dropout']:<4g}  "
            f"completed {c['completed']}/{c['flights']}  penalty " + (f"{pen:+.1%}" if pen is not None else "–")
        )
    print(f"wrote {out / 'results.json'}" + (f" and {args.docs}" if args.docs else ""))
    return EXIT_OK


def cmd_reliability(args: argparse.Namespace) -> int:
    from companion import reliability

    _mission(args.mission)
    autopilots = tuple(a.strip() for a in args.autopilots.split(",") if a.strip())
    docs = Path(args.docs) if args.docs else None
    return reliability.run(
        args.mission,
        Path(args.out),
        docs,
        autopilots,
        args.planner,
        args.jobs,
        fly_runs=not args.from_runs,
        only=tuple(k.strip() for k in args.only.split(",") if k.strip()) if args.only else (),
    )


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    from companion.planning.planners import PLANNERS

    parser = argparse.ArgumentParser(prog="corridor", description="UAV data collection through jammed corridors.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("plan", help="one plan from the mission's start state")
    p.add_argument("mission", help="mission TOML file")
    p.add_argument("--planner", default="cfc-sca", choices=PLANNERS)
    p.add_argument("--oracle", action="store_true", help="give the planner the true motion of nodes and jammers")
    p.add_argument("--node-power-mw", type=float, default=None, help="override every node's power (mW)")
    p.add_argument("--out", default=None, help="write the plan JSON here")
    p.set_defaults(func=cmd_plan)

    b = sub.add_parser("bench", help="speed figures, or one planner's cold plan and warm replans (JSON on stdout)")
    b.add_argument("mission")
    b.add_argument(
        "--planner", default=None, choices=PLANNERS, help="just this planner's latency (default: every figure)"
    )
    b.add_argument("--node-power-mw", type=float, default=None)
    b.add_argument("--max-replans", type=int, default=200)
    b.set_defaults(func=cmd_bench)

    s = sub.add_parser("sim", help="the built-in simulator (PX4-like autopilot on MAVLink, world on Zenoh)")
    s.add_argument("mission")
    s.add_argument(
        "--mavlink",
        action="append",
        default=[],
        help="pymavlink connection URL, repeatable (default udpout:127.0.0.1:14540)",
    )
    s.add_argument("--zenoh", default=None, help="Zenoh JSON5 config file (default: peer on loopback)")
    s.add_argument("--node-power-mw", type=float, default=None)
    s.add_argument("--truth-out", default=None, help="write ground truth (JSON lines, 50 Hz) here on exit")
    s.add_argument("--rerun-out", default=None, help="record ground truth to this .rrd")
    s.add_argument("--recording-id", default=None, help="Rerun recording id shared with the companion")
    s.add_argument("--epoch-s", type=float, default=None, help="UNIX time of the 'sim' timeline's zero")
    s.add_argument(
        "--report-noise-s",
        type=float,
        default=None,
        help="fault injection: on SIGUSR1, every report is 40 m off for this many seconds",
    )
    s.add_argument(
        "--signing-key",
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing with this 32-byte key (raw or 64 hex digits, mode 0600); unsigned messages dropped",
    )
    s.set_defaults(func=cmd_sim)

    c = sub.add_parser(
        "companion",
        help="the flight process: ingest, replanning loop, setpoints, recording",
        description="Every option marked [env NAME] may instead come from that environment variable (a unit file's "
        "Environment=/EnvironmentFile=), the command line winning.",
    )
    c.add_argument("mission", nargs="?", default=_env("MISSION"), help="mission file (TOML) [env CORRIDOR_MISSION]")
    c.add_argument(
        "--mavlink",
        default=_env("MAVLINK", "udpin:0.0.0.0:14540"),
        help="pymavlink URL of the autopilot (default udpin:0.0.0.0:14540) [env CORRIDOR_MAVLINK]",
    )
    c.add_argument(
        "--zenoh",
        default=_env("ZENOH"),
        help="Zenoh JSON5 config (default: hub listening on tcp/127.0.0.1:7447) [env CORRIDOR_ZENOH]",
    )
    c.add_argument(
        "--out",
        default=_env("OUT", "runs/companion"),
        help="directory for companion.rrd and companion.json (default runs/companion) [env CORRIDOR_OUT]",
    )
    c.add_argument(
        "--planner",
        default=_env("PLANNER", "cfc-sca-fast"),
        help=f"one of {', '.join(PLANNERS)} (default cfc-sca-fast) [env CORRIDOR_PLANNER]",
    )
    c.add_argument("--node-power-mw", type=float, default=None)
    c.add_argument("--recording-id", default=None)
    c.add_argument("--epoch-s", type=float, default=None)
    c.add_argument("--time-limit-s", type=float, default=600.0, help="mission time limit once flying")
    c.add_argument("--link-wait-s", type=float, default=30.0, help="how long to wait for the autopilot")
    c.add_argument(
        "--autopilot",
        default="auto",
        choices=("auto", "px4", "ardupilot"),
        help="the autopilot's profile (default: recognised from its HEARTBEAT)",
    )
    c.add_argument(
        "--resume",
        action="store_true",
        help="a restarted companion: carry on from OUT/journal.jsonl, attaching to a vehicle in the air",
    )
    c.add_argument(
        "--inject-fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="fault injection: wrap the planner (planner-error@T, planner-stall@T:D), repeatable",
    )
    c.add_argument(
        "--signing-key",
        default=_env("SIGNING_KEY"),
        metavar="FILE",
        help="MAVLink 2 signing with this 32-byte key (raw or 64 hex digits, mode 0600); unsigned messages dropped "
        "[env CORRIDOR_SIGNING_KEY]",
    )
    c.add_argument(
        "--auto-resume",
        action="store_true",
        default=_env("AUTO_RESUME") == "1",
        help="for a service that restarts: resume OUT's flight if it is unfinished (the process died in flight), "
        "else move a finished one aside to OUT-<UTC time> and delete the oldest of those while the disk has less "
        "than --keep-free-mb free [env CORRIDOR_AUTO_RESUME=1]",
    )
    c.add_argument(
        "--keep-free-mb",
        type=float,
        default=_env("KEEP_FREE_MB", "2000"),
        help="--auto-resume keeps this much disk free by deleting old flights (default 2000) "
        "[env CORRIDOR_KEEP_FREE_MB]",
    )
    c.add_argument(
        "--min-free-mb",
        type=float,
        default=_env("MIN_FREE_MB", "200"),
        help="the recording stops cleanly (the flight goes on) below this much free disk (default 200) "
        "[env CORRIDOR_MIN_FREE_MB]",
    )
    c.add_argument(
        "--truth",
        default=None,
        metavar="FILE",
        help="simulation only (the compose flight): after the flight, score it against the simulator's ground "
        "truth (truth.jsonl, appended as it flies), write summary.json beside companion.json and exit 0 only if "
        "the truth says the mission completed",
    )
    c.set_defaults(func=cmd_companion)

    w = sub.add_parser(
        "world", help="the simulator's world (nodes, jammers, reports, radio) around an external autopilot"
    )
    w.add_argument("mission")
    w.add_argument(
        "--vehicle",
        required=True,
        help="pymavlink URL of the vehicle's telemetry (e.g. tcp:127.0.0.1:5762, udpout:127.0.0.1:18570)",
    )
    w.add_argument("--zenoh", default=None, help="Zenoh JSON5 config file (default: peer on loopback)")
    w.add_argument("--node-power-mw", type=float, default=None)
    w.add_argument("--truth-out", default=None, help="write the vehicle's telemetry and the world's truth here")
    w.add_argument("--rerun-out", default=None, help="record the world to this .rrd")
    w.add_argument("--recording-id", default=None)
    w.add_argument("--epoch-s", type=float, default=None)
    w.add_argument(
        "--report-noise-s",
        type=float,
        default=None,
        help="fault injection: on SIGUSR1, every report is 40 m off for this many seconds",
    )
    w.set_defaults(func=cmd_world)

    cp = sub.add_parser("campaign", help="campaigns of flights through the evaluator's flight loop")
    csub = cp.add_subparsers(dest="campaign", required=True)
    cr = csub.add_parser(
        "random",
        help="Monte Carlo over missions drawn from sim/campaigns/montecarlo.py's distribution, "
        "screened for feasibility, flown in parallel; interrupt and run again to resume",
    )
    cr.add_argument("--missions", type=_positive_int, required=True, help="how many missions to draw")
    cr.add_argument("--seed", type=int, default=0, help="the campaign's seed (mission k: SeedSequence([seed, k]))")
    cr.add_argument("--out", required=True, help="campaign folder: missions/, runs/, results.json, aggregate.json")
    cr.add_argument("--planners", default="cfc-sca-fast", help="comma-separated (default cfc-sca-fast)")
    cr.add_argument("--workers", type=_positive_int, default=None, help="local worker processes (default: all cores)")
    cr.add_argument("--scheduler", default=None, help="a Dask scheduler address, or 'local'")
    cr.add_argument("--latency", default="measured", choices=("measured", "deterministic"))
    cr.add_argument("--docs", default=None, help="also write the Markdown report here (figures beside it)")
    cr.add_argument(
        "--visiting-order",
        default=None,
        choices=("shortest", "timed"),
        help="the planners' order of the nodes, written into every drawn mission ([planner] visiting_order; "
        "default: the missions' own, the shortest tour)",
    )
    cr.add_argument(
        "--refly-failures",
        default=None,
        metavar="PLANNER",
        choices=PLANNERS,
        help="fly every failed feasible mission again with this planner (oracle-fast: the same planner given the "
        "true motion, which tells a failure of the predictions from one of the planner)",
    )
    cr.set_defaults(func=cmd_campaign)
    cq = csub.add_parser(
        "perception",
        help="fly missions again with noisier, sparser and slower position reports (a sweep); resumable",
    )
    cq.add_argument("missions", nargs="+", help="mission files")
    cq.add_argument("--out", required=True, help="sweep folder: missions/ (every variant), runs/, results.json")
    cq.add_argument("--seeds", type=_positive_int, default=3, help="seeds per cell (default 3)")
    cq.add_argument("--sigmas", type=_floats, default=(2.0, 5.0, 10.0, 20.0, 50.0), help="report noise σ, m")
    cq.add_argument("--dropouts", type=_floats, default=(0.0, 0.25, 0.5, 0.75), help="report dropout fractions")
    cq.add_argument("--rates", type=_floats, default=(), help="report rates, Hz (default: each mission's own)")
    cq.add_argument(
        "--predictions",
        type=_predictions,
        default=(),
        help="trackers to fly each cell with, e.g. imm,constant_velocity (default: each mission's own)",
    )
    cq.add_argument(
        "--margins",
        type=_floats,
        default=(),
        help="uncertainty margins k ([planner] uncertainty_sigmas) to fly each cell with, e.g. 0,2 "
        "(default: each mission's own)",
    )
    cq.add_argument("--planner", default="cfc-sca-fast")
    cq.add_argument("--workers", type=_positive_int, default=None, help="local worker processes (default: all cores)")
    cq.add_argument("--scheduler", default=None, help="a Dask scheduler address, or 'local'")
    cq.add_argument("--latency", default="measured", choices=("measured", "deterministic"))
    cq.add_argument("--docs", default=None, help="also write the Markdown report here (figures beside it)")
    cq.set_defaults(func=cmd_perception)

    pf = sub.add_parser(
        "preflight",
        help="connect to the autopilot and the sensing network and print a go/no-go table (exit 0 only on go)",
    )
    pf.add_argument("mission", nargs="?", default=_env("MISSION"), help="mission file [env CORRIDOR_MISSION]")
    pf.add_argument(
        "--mavlink", default=_env("MAVLINK", "udpin:0.0.0.0:14540"), help="pymavlink URL [env CORRIDOR_MAVLINK]"
    )
    pf.add_argument(
        "--zenoh",
        default=_env("ZENOH"),
        help="the companion's Zenoh config (default: the hub it would be, tcp/127.0.0.1:7447) [env CORRIDOR_ZENOH]",
    )
    pf.add_argument("--out", default=_env("OUT", "runs/companion"), help="where the flight will record (disk check)")
    pf.add_argument("--listen-s", type=float, default=5.0, help="how long to listen (default 5 s)")
    pf.add_argument("--time-limit-s", type=float, default=600.0, help="the flight's time limit (disk check)")
    pf.set_defaults(func=cmd_preflight)

    rp = sub.add_parser(
        "report",
        help="post-flight: a flight's summary.json and figures rebuilt from its Rerun recordings alone",
    )
    rp.add_argument("run", help="a run directory (its *.rrd: companion.rrd and sim.rrd) or one .rrd file")
    rp.add_argument("--out", required=True, help="directory for summary.json and the figures")
    rp.set_defaults(func=cmd_report)

    t = sub.add_parser("sitl", help="simulator + companion as separate processes over real Zenoh and MAVLink")
    t.add_argument("mission")
    t.add_argument("--out", default="runs/sitl", help="directory for summary.json and the recordings")
    t.add_argument("--planner", default="cfc-sca-fast", choices=PLANNERS)
    t.add_argument("--node-power-mw", type=float, default=None)
    t.add_argument("--time-limit-s", type=float, default=300.0)
    t.add_argument(
        "--autopilot",
        default="builtin",
        choices=("builtin", "px4", "ardupilot"),
        help="the built-in simulator, or the real PX4 SIH / ArduCopter SITL from ../shared/autopilots",
    )
    t.add_argument("--instance", type=int, default=0, help="PX4/ArduPilot SITL instance (distinct ports)")
    t.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND@START[:DURATION]",
        help="inject a fault at a mission time, repeatable: mavlink-outage@20s:5s, zenoh-outage@15s:10s, "
        "planner-error@10s, planner-stall@12s:2s, companion-kill@25s, report-noise@18s:5s",
    )
    t.add_argument("--signing-key", default=None, metavar="FILE", help="MAVLink 2 signing (built-in simulator)")
    t.add_argument("--gcs-port", type=int, default=None, help="the built-in simulator also serves a GCS on this port")
    t.add_argument(
        "--zenoh-secure",
        default=None,
        metavar="DIR",
        help="Zenoh with authentication and access control from DIR's configs (e.g. deploy/zenoh)",
    )
    t.set_defaults(func=cmd_sitl)

    r = sub.add_parser("reliability", help="fly every fault on every autopilot; write the table of what happened")
    r.add_argument("mission")
    r.add_argument("--out", default="runs/reliability")
    r.add_argument("--docs", default=None, help="also write the Markdown table here (e.g. docs/reliability.md)")
    r.add_argument("--autopilots", default="builtin,px4,ardupilot")
    r.add_argument("--planner", default="cfc-sca-fast", choices=PLANNERS)
    r.add_argument("--jobs", type=int, default=2, help="flights side by side")
    r.add_argument("--from-runs", action="store_true", help="fly nothing: the table from the runs already in --out")
    r.add_argument("--only", default=None, metavar="KINDS", help="fly just these fault kinds (comma-separated) again")
    r.set_defaults(func=cmd_reliability)

    e = sub.add_parser("eval", help="planners × node powers × seeds in-process on a virtual clock")
    e.add_argument("mission")
    e.add_argument("--planners", default="cfc-sca-fast,astar-sca,dwa,oracle")
    e.add_argument("--node-power-mw", default=None, help="comma-separated, e.g. 100,200,500 (default: the file's)")
    e.add_argument("--seeds", type=int, default=1)
    e.add_argument("--out", default="runs/eval")
    e.add_argument("--docs", default=None, help="also write a Markdown report here, figures beside it")
    e.add_argument(
        "--latency",
        default="measured",
        choices=("measured", "deterministic"),
        help="when a plan reaches the loop: after its measured solve time, or after a fixed time per kind",
    )
    e.add_argument("--workers", type=_positive_int, default=None, help="flights side by side (default: all cores)")
    e.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run the flights on a Dask cluster: tcp://HOST:8786, or 'local' for a LocalCluster of --workers",
    )
    e.set_defaults(func=cmd_eval)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    from companion.autopilot_sitl import SitlUnavailable
    from companion.flight.journal import JournalError
    from companion.flight.limits import LimitsRefused
    from companion.model.faults import FaultSpecError
    from companion.model.mission import MissionError
    from companion.model.signing import SigningError
    from companion.planning.planners import PlannerError

    try:
        return int(args.func(args))
    except (MissionError, PlannerError, FaultSpecError, JournalError, SigningError) as exc:
        print(f"corridor: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except LimitsRefused as exc:
        print(f"corridor: refused: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except (SitlUnavailable, ConnectionError) as exc:
        print(f"corridor: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("corridor: interrupted", file=sys.stderr)
        from companion.flight.interrupt import abandoned

        if abandoned():
            # a computation abandoned in its thread is still in CasADi: the interpreter's exit would destroy what it
            # uses under it (the process aborted: "pure virtual method called"), so the process ends here
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        return 130


if __name__ == "__main__":
    sys.exit(main())
