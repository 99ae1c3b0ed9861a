"""Monte Carlo campaigns: the mission generator, the independent feasibility screen, a small campaign through the
evaluator's flight loop (its aggregate recomputed from its rows), and resuming an interrupted one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS, ROOT, default_sigint

from companion.model.mission import Mission, MissionError, MotionKind, Prediction, VisitingOrder
from sim.campaigns import campaign, montecarlo
from sim.campaigns import screen as screen_module
from sim.campaigns.screen import SHARE_CERTAIN, best_rates_bps, screen, time_sharing_share
from sim.missionfile import dumps


def test_wilson_known_answers() -> None:
    lo, hi = campaign.wilson(10, 10)
    assert lo == pytest.approx(0.7225, abs=1e-4) and hi == pytest.approx(1.0)
    lo, hi = campaign.wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = campaign.wilson(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-4) and hi == pytest.approx(0.5962, abs=1e-4)


def test_a_flight_that_leaves_the_geofence_says_how_far() -> None:
    from companion.flight.metrics import flight_metrics

    mission = Mission.from_file(MISSIONS / "reference.toml")
    (x0, y0), (x1, y1) = mission.uav.geofence_m
    z_m = mission.uav.start_m[2]
    t = np.arange(4.0)
    inside = np.array([[x0 + 1.0, y0 + 1.0, z_m], [x1 - 1.0, y0 + 1.0, z_m], [x1, y1, z_m], [x0, y1, z_m]])
    out = inside.copy()
    out[2] = [x1 + 3.0, y1 + 4.0, z_m]  # 5 m past the corner
    v = np.zeros_like(inside)
    ok, bad = flight_metrics(mission, t, inside, v), flight_metrics(mission, t, out, v)
    assert ok["geofence_ok"] and ok["geofence_excess_m"] == 0.0
    assert not bad["geofence_ok"] and bad["geofence_excess_m"] == pytest.approx(5.0)
    assert campaign.violations(mission, bad) == ["geofence (5.00 m out)"]


def test_a_mission_that_never_started_has_no_limit_violation_from_its_take_off() -> None:
    """A mission timed out before its first plan: the take-off from the ground (below the altitude band) is the
    autopilot's, not the mission's; the metrics and the limit check take the mission's window only."""
    from companion.flight.metrics import summarize

    mission = Mission.from_file(MISSIONS / "reference.toml")
    z_m = mission.uav.start_m[2]
    truth = [
        {
            "wall_s": float(k),
            "t_s": float(k),
            "position_m": [0.0, 0.0, z_m * k / 10],
            "velocity_m_s": [0.0, 0.0, z_m / 10],
            "bits": [0.0] * len(mission.nodes),
        }
        for k in range(11)
    ]
    never = summarize(mission, truth, {"exit": "timeout", "mission_start_wall_s": None})
    assert "altitude_range_m" not in never and campaign.violations(mission, never) == []
    started = summarize(mission, truth, {"exit": "timeout", "mission_start_wall_s": 0.0})
    assert started["altitude_range_m"][0] == 0.0 and campaign.violations(mission, started)


def test_the_generator_is_deterministic_and_every_mission_validates(tmp_path: Path) -> None:
    kinds: set[MotionKind] = set()
    counts = {"nodes": set(), "jammers": set(), "obstacles": set()}
    for k in range(120):
        data = montecarlo.draw(5, k)
        assert data == montecarlo.draw(5, k)  # per seed and index, whatever else is drawn
        path = tmp_path / f"{k}.toml"
        path.write_text(dumps(data))
        assert tomllib.loads(path.read_text()) == data  # the written file is the drawn mission
        m = Mission.from_file(path)  # validates
        kinds |= {n.motion.kind for n in m.nodes} | {j.motion.kind for j in m.jammers}
        counts["nodes"].add(len(m.nodes))
        counts["jammers"].add(len(m.jammers))
        counts["obstacles"].add(len(m.obstacles))
        assert all(50.0 <= n.power_mw <= 1000.0 and 50e3 <= n.data_bits <= 500e3 for n in m.nodes)
        (x0, y0), (x1, y1) = m.uav.geofence_m
        for p in (m.uav.start_m, m.uav.end_m):
            assert x0 <= p[0] <= x1 and y0 <= p[1] <= y1 and m.uav.min_alt_m <= p[2] <= m.uav.max_alt_m
            for ob in m.obstacles:  # a path exists: no obstacle on the start or the end
                assert (p[0] - ob.center_m[0]) ** 2 + (p[1] - ob.center_m[1]) ** 2 > (ob.radius_m + 10.0) ** 2
    assert kinds == set(MotionKind)
    assert counts == {"nodes": {1, 2, 3, 4, 5}, "jammers": {0, 1, 2, 3, 4}, "obstacles": {0, 1, 2, 3, 4, 5, 6}}
    assert montecarlo.draw(5, 0) != montecarlo.draw(6, 0)


def test_the_random_slice_in_missions_is_what_the_generator_draws() -> None:
    """missions/random/ (the perception sweep's slice of random missions) holds the first ten missions of
    ``corridor campaign random --seed 1``, byte for byte as the campaign writes them."""
    files = sorted((MISSIONS / "random").glob("*.toml"))
    assert [f.name for f in files] == [f"random-1-{k:04d}.toml" for k in range(10)]
    for k, f in enumerate(files):
        assert f.read_text(encoding="utf-8") == dumps(montecarlo.draw(1, k)), f.name


def test_the_screen_labels_infeasible_missions_and_passes_the_reference() -> None:
    assert screen(Mission.from_file(MISSIONS / "reference.toml"), 300.0) is True
    jammed = screen(Mission.from_file(MISSIONS / "hard-jammed-node.toml"), 300.0)
    assert isinstance(jammed, str) and "below r_min" in jammed and jammed.startswith("n1")
    data = tomllib.loads((MISSIONS / "reference.toml").read_text())
    data["nodes"][0]["data_bits"] = 5e9  # more than any rate can carry in 300 s
    greedy = screen(Mission.from_dict(data), 300.0)
    assert isinstance(greedy, str) and "needs 5000000 kbit" in greedy
    data = tomllib.loads((MISSIONS / "reference.toml").read_text())
    data["uav"]["end_m"] = [1000.0, 200.0, 60.0]
    data["uav"]["max_speed_m_s"] = 2.0  # 1 km at 2 m/s: the lower bound alone exceeds the limit
    slow = screen(Mission.from_dict(data), 300.0)
    assert isinstance(slow, str) and "lower bound" in slow


def _two_far_nodes(fraction: float) -> dict:
    """The reference mission (as a dict) with two static nodes 1.3 km apart at the geofence's north corners and a
    static jammer between them (without it either node's rate clears r_min across the map), each node with
    ``fraction`` of what hovering at its best position for 300 s would collect."""
    data = tomllib.loads((MISSIONS / "reference.toml").read_text())
    data["jammers"] = [
        {"id": "j1", "position_m": [500.0, 850.0, 0.0], "power_mw": 1000.0, "motion": {"kind": "static"}}
    ]
    data["nodes"] = [
        {
            "id": f"n{i + 1}",
            "position_m": [x, 850.0, 0.0],
            "power_mw": 100.0,
            "data_bits": 1.0,
            "motion": {"kind": "static"},
        }
        for i, x in enumerate((-150.0, 1150.0))
    ]
    probe = Mission.from_dict(data)
    _, best = best_rates_bps(probe, 300.0)
    r_min = probe.radio.min_rate_bps
    for i, node in enumerate(data["nodes"]):
        node["data_bits"] = fraction * float(np.sum(np.where(best[:, i] >= r_min, best[:, i], 0.0)))
    return data


def test_the_time_sharing_bound_labels_nodes_one_uav_cannot_serve_together() -> None:
    """Each node alone could be collected by hovering over it for 70 % of the limit, which the per-node test
    passes; one UAV cannot hover over both, 1.3 km apart: the time-sharing bound says so, naming the weights. Either
    node alone, or both at 30 % each, passes."""
    data = _two_far_nodes(0.7)
    both = Mission.from_dict(data)
    share, mu = time_sharing_share(both, 300.0)
    assert share < SHARE_CERTAIN and mu == pytest.approx([0.5, 0.5], abs=0.15)
    verdict = screen(both, 300.0)
    assert isinstance(verdict, str) and verdict.startswith("one UAV cannot serve every node"), verdict
    assert "n1 0." in verdict and "n2 0." in verdict
    for node in data["nodes"]:
        single = Mission.from_dict({**data, "nodes": [node]})
        share_one, _ = time_sharing_share(single, 300.0)
        # alone it has the whole bandwidth (B/N), twice the rate: at most twice hovering's 1/0.7, less the flight there
        assert 1.0 < share_one <= 2.0 / 0.7 + 1e-6
        assert screen(single, 300.0) is True
    shared = Mission.from_dict(_two_far_nodes(0.3))
    share_ok, _ = time_sharing_share(shared, 300.0)
    assert share_ok > 1.0 and screen(shared, 300.0) is True


def test_a_campaign_asked_for_the_timed_order_writes_it_into_every_mission_it_draws(tmp_path: Path) -> None:
    """``--visiting-order timed``: each drawn mission's file asks its planner for the timed order (re-flown alone it
    flies as in the campaign), the rest of the mission as drawn; without it, the files are the distribution's."""
    plain = campaign.draw_missions(tmp_path / "plain", 3, 5)
    timed = campaign.draw_missions(tmp_path / "timed", 3, 5, VisitingOrder.TIMED)
    for (p_path, p_mission), (t_path, t_mission) in zip(plain, timed, strict=True):
        assert p_mission.planner.visiting_order is VisitingOrder.SHORTEST
        assert Mission.from_file(t_path).planner.visiting_order is VisitingOrder.TIMED
        assert replace(t_mission, planner=p_mission.planner, source=p_mission.source) == p_mission
        assert p_path.read_text(encoding="utf-8") == dumps(montecarlo.draw(5, plain.index((p_path, p_mission))))
    runs = tmp_path / "plain" / "runs"
    runs.mkdir()
    (runs / f"{plain[1][1].name}--cfc-sca-fast.json").write_text("{}")  # one flight of the shortest-tour campaign
    with pytest.raises(MissionError, match=plain[1][0].name):  # resuming it with another order would mix the two
        campaign.draw_missions(tmp_path / "plain", 3, 5, VisitingOrder.TIMED)


def test_verdicts_of_another_screen_version_are_screened_again(tmp_path: Path) -> None:
    """A campaign folder screened by an earlier screen (the flat screen.json before versions, or another version)
    is screened again on resuming; the current version's verdicts are kept as they are."""
    path = MISSIONS / "reference.toml"
    missions = [(path, Mission.from_file(path))]
    (tmp_path / "screen.json").write_text(json.dumps({"reference": "stale"}))
    assert campaign.screened(tmp_path, missions) == {"reference": True}
    kept = json.loads((tmp_path / "screen.json").read_text())
    assert kept == {"version": screen_module.VERSION, "verdicts": {"reference": True}}
    kept["verdicts"]["reference"] = "kept"
    (tmp_path / "screen.json").write_text(json.dumps(kept))
    assert campaign.screened(tmp_path, missions) == {"reference": "kept"}
    kept["version"] = screen_module.VERSION - 1
    (tmp_path / "screen.json").write_text(json.dumps(kept))
    assert campaign.screened(tmp_path, missions) == {"reference": True}


@pytest.mark.slow
def test_the_screen_in_worker_processes_gives_the_serial_verdicts_and_keeps_each_as_it_comes(tmp_path: Path) -> None:
    """A campaign screens where it flies (two spawned processes here): the same verdicts as one after the other in
    this process, a hand-built infeasible mission among them; screen.json holds them all, and a folder that already
    holds some verdicts screens only the others."""
    drawn = campaign.draw_missions(tmp_path / "drawn", 2, 2)
    jammed_path = MISSIONS / "hard-jammed-node.toml"
    missions = [*drawn, (jammed_path, Mission.from_file(jammed_path))]
    serial = campaign.screened(tmp_path / "serial", missions, workers=1)
    spawned = campaign.screened(tmp_path / "spawned", missions, workers=2)
    assert spawned == serial and set(serial) == {m.name for _, m in missions}
    assert isinstance(serial["hard-jammed-node"], str) and "below r_min" in serial["hard-jammed-node"]
    kept = json.loads((tmp_path / "spawned" / "screen.json").read_text())
    assert kept == {"version": screen_module.VERSION, "verdicts": serial}
    kept["verdicts"] = {"hard-jammed-node": "kept"}  # as if interrupted after one verdict
    (tmp_path / "spawned" / "screen.json").write_text(json.dumps(kept))
    resumed = campaign.screened(tmp_path / "spawned", missions, workers=2)
    assert resumed == {**serial, "hard-jammed-node": "kept"}


@pytest.mark.slow
def test_a_small_campaign_and_its_aggregate(tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    results = campaign.run_random(3, 2, out, ["cfc-sca-fast"], workers=2, progress=False)  # 1–2 nodes: CI time
    rows = results["runs"]
    assert len(rows) == 3 and json.loads((out / "results.json").read_text()) == results
    for row in rows:  # every row re-flyable alone, with the screen's verdict
        assert (out / row["mission_file"]).is_file() and (row["feasible"] is True or isinstance(row["feasible"], str))
        assert Mission.from_file(out / row["mission_file"]).name == row["mission"]
    agg = json.loads((out / "aggregate.json").read_text())["planners"]["cfc-sca-fast"]
    feasible = [r for r in rows if r["feasible"] is True]
    done = [r for r in feasible if r["completed"]]
    assert agg["feasible"] == len(feasible) and agg["completed_feasible"] == len(done)
    assert agg["success_rate"] == pytest.approx(len(done) / len(feasible))
    assert agg["incursions"] == sum(
        r["min_obstacle_clearance_m"] is not None and r["min_obstacle_clearance_m"] < 0 for r in rows
    )
    assert sorted(f["mission_file"] for f in agg["failures"]) == sorted(
        r["mission_file"] for r in feasible if not r["completed"]
    )
    by_nodes = agg["by_nodes"]  # the same missions, split by their number of nodes
    assert sum(b["feasible"] for b in by_nodes.values()) == len(feasible)
    assert sum(b["completed"] for b in by_nodes.values()) == len(done)
    for n, b in by_nodes.items():
        assert b["feasible"] == sum(len(r["bits_required"]) == int(n) for r in feasible)
    ratios = sorted(r["mission_time_s"] / r["lower_bound_s"] for r in done)
    assert sorted(agg["ratios"]) == pytest.approx(ratios)
    assert all(ratio >= 1.0 for ratio in ratios)  # nothing beats the kinematic lower bound
    # each flight's warnings beside its row (the console shows the progress bar)
    assert sorted(p.stem for p in (out / "logs").glob("*.log")) == sorted(p.stem for p in (out / "runs").glob("*.json"))
    # interrupted: one flight's row lost; running again flies that one only
    runs = sorted((out / "runs").glob("*.json"))
    lost, kept = runs[0], runs[1:]
    stamps = {p: p.stat().st_mtime_ns for p in kept}
    lost.unlink()
    again = campaign.run_random(3, 2, out, ["cfc-sca-fast"], workers=1, progress=False)
    assert lost.exists() and all(p.stat().st_mtime_ns == stamps[p] for p in kept)
    assert [r["mission_file"] for r in again["runs"]] == [r["mission_file"] for r in rows]
    docs = tmp_path / "docs" / "mc.md"
    campaign.write_docs(again, campaign.aggregate(again), docs, "corridor campaign random --missions 3 --seed 2")
    text = docs.read_text()
    assert f"{agg['completed_feasible']} of {agg['feasible']} feasible missions completed" in text
    assert (docs.parent / "figures" / "mc" / "time_ratios.png").stat().st_size > 5000
    assert "## By number of nodes" in text
    assert "## Limit violations" in text and text.count("`missions/") >= len(agg["failures"])


def test_the_failure_table_says_what_each_failed_flight_saw(tmp_path: Path) -> None:
    def row(name: str, completed: bool, collected: float, first_s: float | None, rejected: int) -> dict:
        return {
            "planner": "cfc-sca-fast",
            "mission": name,
            "mission_file": f"missions/{name}.toml",
            "feasible": True,
            "completed": completed,
            "exit": "completed" if completed else "timeout",
            "bits_required": {"n1": 100e3, "n2": 50e3},
            "bits_collected": {"n1": 100e3, "n2": collected},
            "mission_time_s": 80.0 if completed else None,
            "lower_bound_s": 60.0,
            "first_plan_s": first_s,
            "replans": 40,
            "replans_rejected": rejected,
            "replans_improved": 3,
            "end_error_m": 2.0 if completed else 212.4,
        }

    rows = [row("a", True, 50e3, 1.0, 0), row("b", False, 50e3, 31.7, 7), row("c", False, 20e3, None, 0)]
    results = {"latency": "measured", "campaign": {"missions": 3, "seed": 9, "time_limit_s": 300.0}, "runs": rows}
    agg = campaign.aggregate(results)
    failures = agg["planners"]["cfc-sca-fast"]["failures"]
    assert [(f["mission_file"], f["nodes"], f["first_plan_s"], f["replans_rejected"]) for f in failures] == [
        ("missions/b.toml", 2, 31.7, 7),
        ("missions/c.toml", 2, None, 0),
    ]
    docs = tmp_path / "mc.md"
    campaign.write_docs(results, agg, docs, "corridor campaign random --missions 3 --seed 9")
    text = docs.read_text()
    assert "1 of the 2 failures collected every bit and did not reach the end in time; 1 ended short of data" in text
    assert "| cfc-sca-fast | `missions/b.toml` | 2 | timeout | none | 31.7 | 7 / 40 | 3 | 212 |" in text
    assert "| `missions/c.toml` | 2 | timeout before the first plan | n2 30.0 kbit | – | 0 / 40 |" in text


def test_failures_flown_again_are_matched_to_their_rows_and_counted_in_the_report(tmp_path: Path) -> None:
    def row(name: str, planner: str, completed: bool, collected: float) -> dict:
        return {
            "planner": planner,
            "mission": name,
            "mission_file": f"missions/{name}.toml",
            "feasible": True,
            "completed": completed,
            "exit": "completed" if completed else "timeout",
            "bits_required": {"n1": 100e3},
            "bits_collected": {"n1": collected},
            "mission_time_s": 250.0 if completed else None,
            "lower_bound_s": 60.0,
        }

    rows = [row("a", "cfc-sca-fast", True, 100e3), row("b", "cfc-sca-fast", False, 60e3)]
    rows += [row("c", "cfc-sca-fast", False, 10e3)]
    assert campaign.failed_missions(rows) == ["missions/b.toml", "missions/c.toml"]
    reflights = [row("b", "oracle-fast", True, 100e3), row("c", "oracle-fast", False, 70e3)]
    camp = {"missions": 3, "seed": 9, "time_limit_s": 300.0, "refly": "oracle-fast"}
    results = {"latency": "measured", "campaign": camp, "runs": rows, "reflights": reflights}
    agg = campaign.aggregate(results)
    planners = agg["planners"]
    assert list(planners) == ["cfc-sca-fast"]  # the re-flights are not a planner of the campaign
    assert [f["reflown"] for f in planners["cfc-sca-fast"]["failures"]] == [
        {"planner": "oracle-fast", "completed": True, "mission_time_s": 250.0, "bits_short": {}},
        {"planner": "oracle-fast", "completed": False, "mission_time_s": None, "bits_short": {"n1": 30000.0}},
    ]
    docs = tmp_path / "mc.md"
    campaign.write_docs(results, agg, docs, "corridor campaign random --missions 3 --seed 9")
    text = docs.read_text()
    assert "1 of the 2 failures flown again completed with it; the other 1 did not." in text
    assert "| cfc-sca-fast | `missions/b.toml` | yes | 250.0 | none |" in text
    assert "| cfc-sca-fast | `missions/c.toml` | no | – | n1 30.0 kbit |" in text
    # a campaign without re-flights says nothing of them
    del camp["refly"], results["reflights"]
    campaign.write_docs(results, campaign.aggregate(results), docs, "corridor campaign random --missions 3 --seed 9")
    assert "flown again" not in docs.read_text()


def test_a_failed_mission_is_flown_again_through_the_flight_loop_once(tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    missions = campaign.draw_missions(out, 2, 2)
    files = [str(path.relative_to(out)) for path, _ in missions]
    # rows as a campaign would have them, the second mission's marked failed (a real failure is not drawn to order)
    rows = [
        {"planner": "cfc-sca-fast", "mission_file": files[0], "feasible": True, "completed": True},
        {"planner": "cfc-sca-fast", "mission_file": files[1], "feasible": True, "completed": False},
    ]
    flown = campaign.refly_failures(out, missions, rows, "oracle-fast", progress=False)
    assert [(r["planner"], r["mission_file"], r["seed"]) for r in flown] == [
        ("oracle-fast", files[1], missions[1][1].seed)
    ]
    assert flown[0]["replans"] > 0 and flown[0]["bits_required"] and isinstance(flown[0]["completed"], bool)
    assert (out / "logs" / f"{missions[1][1].name}--oracle-fast--reflight.log").is_file()
    (kept,) = (out / "reflights").glob("*.json")
    stamp = kept.stat().st_mtime_ns
    again = campaign.refly_failures(out, missions, rows, "oracle-fast", progress=False)
    assert again == flown and kept.stat().st_mtime_ns == stamp  # resumed, not flown again


@pytest.mark.slow
def test_a_small_perception_sweep_and_its_cells(tmp_path: Path) -> None:
    from sim.campaigns import perception

    out = tmp_path / "sweep"
    results = perception.run(
        [MISSIONS / "reference.toml"],
        out,
        1,
        sigmas=(2.0, 20.0),
        dropouts=(0.0, 0.5),
        predictions=(Prediction.IMM,),
        workers=2,
        progress=False,
    )
    rows = results["runs"]
    assert len(rows) == 4
    for row in rows:  # each variant is a mission file with the sensing and tracker it was flown with
        variant = Mission.from_file(out / row["mission_file"])
        assert (variant.sensing.position_noise_m, variant.sensing.dropout) == (row["sigma_m"], row["dropout"])
        assert variant.planner.prediction is Prediction.IMM and row["prediction"] == "imm"
        assert row["margin_sigmas"] == variant.planner.uncertainty_sigmas == 0.0  # the mission's own
    cells = {(c["sigma_m"], c["dropout"]): c for c in json.loads((out / "aggregate.json").read_text())["cells"]}
    assert set(cells) == {(2.0, 0.0), (2.0, 0.5), (20.0, 0.0), (20.0, 0.5)}
    base = next(r for r in rows if r["sigma_m"] == 2.0 and r["dropout"] == 0.0)
    for (sigma, dropout), cell in cells.items():
        (row,) = [r for r in rows if r["sigma_m"] == sigma and r["dropout"] == dropout]
        assert cell["completed"] == int(bool(row["completed"])) and cell["flights"] == 1
        if row["completed"] and base["completed"]:
            assert cell["time_penalty_mean"] == pytest.approx(row["mission_time_s"] / base["mission_time_s"] - 1.0)
    assert cells[(2.0, 0.0)]["time_penalty_mean"] in (0.0, None)
    docs = tmp_path / "perception.md"
    perception.write_docs(results, perception.aggregate(results), docs, "corridor campaign perception …")
    assert "## The goal: σ = 20 m, 50 % dropout" in docs.read_text()
    assert (tmp_path / "figures" / "perception" / "heatmaps_r2_imm_k0.png").stat().st_size > 5000


def test_every_variant_is_a_mission_file_with_its_sensing_tracker_and_margin(tmp_path: Path) -> None:
    from sim.campaigns import perception

    found = perception.variants(
        [MISSIONS / "reference.toml"], tmp_path, (2.0, 20.0), (0.5,), (1.0,), (Prediction.IMM,), (0.0, 2.0)
    )
    assert len(found) == 4  # 2 σ × 1 dropout × 1 rate × 1 tracker × 2 margins
    for path, mission, cell in found:
        again = Mission.from_file(path)
        assert again.sensing.position_noise_m == cell["sigma_m"] and again.sensing.dropout == 0.5
        assert again.sensing.report_rate_hz == 1.0 and again.planner.prediction is Prediction.IMM
        assert again.planner.uncertainty_sigmas == mission.planner.uncertainty_sigmas == cell["margin_sigmas"]
        assert path.stem.endswith(f"-k{cell['margin_sigmas']:g}")
    assert sorted(c["margin_sigmas"] for _, _, c in found) == [0.0, 0.0, 2.0, 2.0]


def test_the_tracker_comparison_is_computed_from_paired_rows() -> None:
    from sim.campaigns.perception import _comparison

    def row(pred: str, seed: int, t: float | None, sigma: float = 20.0) -> dict:
        return {
            "source": "m",
            "rate_hz": 2.0,
            "sigma_m": sigma,
            "dropout": 0.5,
            "prediction": pred,
            "seed": seed,
            "completed": t is not None,
            "mission_time_s": t,
        }

    rows = [
        row("imm", 1, 50.0),
        row("constant_velocity", 1, 55.0),
        row("imm", 2, 60.0),
        row("constant_velocity", 2, 54.0),
    ]
    rows += [row("imm", 3, 40.0), row("constant_velocity", 3, None), row("imm", 9, 40.0, sigma=5.0)]  # unpaired
    text = "\n".join(_comparison(rows, "prediction", "Prediction", "tracker"))
    # pairs (55, 50) and (54, 60): imm / cv − 1 = (50/55 + 60/54) / 2 − 1 = +1.01 %
    assert "Over the 2 pairs that both completed, `imm` flew 1.0% longer on average than `constant_velocity`" in text
    assert "`constant_velocity` was the faster in 1, `imm` was the faster in 1" in text
    assert "Completed: `constant_velocity` 2 of 3, `imm` 4 of 4." in text
    assert "| m | 0 | 2 | 20 | 0.5 | 2/3, 54.5 s | 3/3, 50.0 s |" in text  # rows without a margin: k 0
    assert "| m | 0 | 2 | 5 |" not in text  # a cell flown with one tracker only is no comparison
    assert _comparison(rows, "margin_sigmas", "Margin", "margin") == []  # one margin: nothing to compare

    # the margins compared, each pair at the same tracker: k 2 against k 0 on seeds 1 and 2 of the imm rows
    margined = [{**r, "margin_sigmas": 2.0, "mission_time_s": r["mission_time_s"] * 1.1} for r in rows[:4:2]]
    text = "\n".join(_comparison(rows + margined, "margin_sigmas", "Margin", "margin"))
    assert "Over the 2 pairs that both completed, `k = 2` flew 10.0% longer on average than `k = 0`" in text
    assert "| m | imm | 2 | 20 | 0.5 | 3/3, 50.0 s | 2/2, 60.5 s |" in text
    assert "| m | constant_velocity |" not in text  # flown at one margin only


def test_the_goal_cell_states_its_spread_and_whether_its_interval_shows_the_goal(tmp_path: Path) -> None:
    """Four seeds, clean and at the goal's cell: penalties +0 %, +5 %, +20 % and +100 % (mean +31.25 %, median
    +12.5 %, two over +10 %, the worst seed 4); 4 of 4 completed is 100 % with a Wilson interval down to 51 %."""
    from sim.campaigns import perception

    def row(seed: int, sigma: float, dropout: float, t: float) -> dict:
        return {
            "source": "m",
            "mission_file": f"missions/m-s{sigma:g}-d{dropout:g}.toml",
            "rate_hz": 2.0,
            "sigma_m": sigma,
            "dropout": dropout,
            "prediction": "constant_velocity",
            "seed": seed,
            "completed": True,
            "mission_time_s": t,
        }

    rows = [
        row(k, sigma, dropout, 100.0) for k in range(1, 5) for sigma, dropout in ((2.0, 0.0), (2.0, 0.5), (20.0, 0.0))
    ]
    rows += [row(k, 20.0, 0.5, t) for k, t in zip(range(1, 5), (100.0, 105.0, 120.0, 200.0), strict=True)]
    agg = perception.aggregate({"runs": rows})
    (goal,) = [c for c in agg["cells"] if (c["sigma_m"], c["dropout"]) == (20.0, 0.5)]
    assert goal["time_penalty_mean"] == pytest.approx(0.3125) and goal["time_penalty_median"] == pytest.approx(0.125)
    assert goal["over_penalty_goal"] == 2 and goal["worst"]["seed"] == 4
    assert goal["worst"]["penalty"] == pytest.approx(1.0)
    md = tmp_path / "p.md"
    camp = {"kind": "perception", "sources": ["missions/m.toml"], "planner": "cfc-sca-fast", "seeds": 4}
    perception.write_docs({"runs": rows, "campaign": camp, "latency": "measured"}, agg, md, "corridor …")
    text = md.read_text()
    assert "4 of 4 flights completed (100%, Wilson 95 % 51.0%–100.0%; goal ≥ 99 %: met; the interval" in text
    assert "so these 4 flights do not show the goal" in text
    assert "mean time penalty +31.2% (goal ≤ +10 %: **not met**); median +12.5%, 2 of 4 completed" in text
    assert "the worst +100.0% (`missions/m-s20-d0.5.toml` seed 4)" in text


@pytest.mark.slow
@pytest.mark.parametrize("how", ["ctrl-c", "kill"])
def test_an_interrupted_campaign_stops_at_once_keeping_the_flights_it_finished(tmp_path: Path, how: str) -> None:
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) or ``kill PID`` (SIGTERM to the
    campaign's process alone) ends a two-worker campaign within seconds, not after every flight asked for: the
    exit code is 130, nothing of it is left running, and the rows on disk are whole, so the same command
    resumes from them."""
    out = tmp_path / "campaign"
    cmd = [sys.executable, "-m", "companion.cli", "campaign", "random", "--missions", "4", "--seed", "2"]
    cmd += ["--out", str(out), "--workers", "2", "--latency", "deterministic"]
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=default_sigint,
    )
    runs = out / "runs"
    deadline = time.monotonic() + 600.0
    try:
        while not (runs.is_dir() and any(runs.glob("*.json"))):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no flight finished in 600 s"
            time.sleep(0.5)
        if how == "ctrl-c":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            os.kill(proc.pid, signal.SIGTERM)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=60.0)
        stopped_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert stopped_s < 60.0
    gone = time.monotonic() + 10.0
    while True:  # the workers too (a worker still flying would hold the group)
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        assert time.monotonic() < gone, "a worker outlived the interrupted campaign"
        time.sleep(0.2)
    kept = sorted(runs.glob("*.json"))
    assert 1 <= len(kept) < 4  # what finished, and not what was still in the air or queued
    for row in kept:
        assert json.loads(row.read_text())["mission_file"].startswith("missions/")
