"""``corridor report``: a flight's summary and figures rebuilt from its Rerun recordings alone.

A recording copied off the vehicle (or out of a SITL run) is enough: the
companion's ``companion.rrd`` carries the mission file (``mission/file``), the
flight's settings and final counters (``flight/settings``, ``flight/counters``)
and its milestones (``flight/markers``: mission start, mission complete, exit),
on the ``wall`` timeline; the simulator's ``sim.rrd`` carries the ground truth
(``world/truth/uav``: position and ``velocity_m_s`` at 10 Hz, and
``series/truth_bits_received/<node>``). The files are read back with Rerun's own
reader (``rerun.chunk.RrdReader``), the rows turned into the truth rows and
companion record that :func:`companion.flight.metrics.summarize` scores, so the
summary is computed by the same code as summary.json, from what was recorded.
A real flight has no simulator: its companion.rrd alone is scored from the
companion's own telemetry (``world/uav/pose`` with ``velocity_m_s``) and the
bits it counted (``series/remaining_bits``); ``report.positions_from`` says which.
"""

from __future__ import annotations

import json
import logging
import tomllib
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.flight.metrics import companion_fields, summarize
from companion.model.mission import Mission, MissionError

log = logging.getLogger(__name__)

_INDEX_COLUMNS = {"rerun.controls.RowId", "log_time", "sim", "wall"}


class RecordingError(ValueError):
    """The recordings cannot be read or lack what a report needs (the message names the file and what)."""


@dataclass
class Recorded:
    """The rows a report uses, keyed by (entity path, component column): ``(wall_s, value)`` pairs in time order
    (``wall_s`` is the UNIX time of the ``wall`` timeline; static rows have ``nan``)."""

    files: list[Path]
    recording_ids: set[str] = field(default_factory=set)
    rows: dict[tuple[str, str], list[tuple[float, Any]]] = field(default_factory=lambda: defaultdict(list))

    def values(self, entity: str, component: str) -> list[tuple[float, Any]]:
        return self.rows.get((entity, component), [])

    def text(self, entity: str, component: str = "TextDocument:text") -> str | None:
        got = self.values(entity, component)
        return _one(got[-1][1]) if got else None


def _one(value: Any) -> Any:
    """A row's single instance (a component column holds a batch per row)."""
    return value[0] if isinstance(value, list) and len(value) == 1 else value


def rrd_files(run: Path) -> list[Path]:
    """The .rrd files of a run directory, or the given file(s)."""
    files = sorted(run.glob("*.rrd")) if run.is_dir() else [run]
    if not files:
        raise RecordingError(f"{run}: no .rrd recordings")
    for f in files:
        if not f.is_file():
            raise RecordingError(f"{f}: no such recording")
    return files


def read(files: list[Path]) -> Recorded:
    """Every row of every chunk of ``files``, by entity and component."""
    from rerun.chunk import RrdReader

    out = Recorded(files=list(files))
    for path in files:
        try:
            reader = RrdReader(str(path))
            out.recording_ids |= {s.recording_id for s in reader.recordings()}
            chunks = list(reader.stream().to_chunks())
        except Exception as exc:  # rerun raises its own (Rust-side) errors for a torn or foreign file
            raise RecordingError(f"{path}: not a readable Rerun recording ({exc})") from exc
        for chunk in chunks:
            _add(out, str(chunk.entity_path), chunk.to_record_batch(), set(chunk.timeline_names))
    for rows in out.rows.values():
        rows.sort(key=lambda r: -np.inf if np.isnan(r[0]) else r[0])
    return out


def _add(out: Recorded, entity: str, batch: Any, timelines: set[str]) -> None:
    import pyarrow as pa

    names = batch.schema.names
    if "wall" in names:
        wall = batch.column(names.index("wall")).cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
    else:
        wall = np.full(batch.num_rows, np.nan)
    for k, name in enumerate(names):
        if name in _INDEX_COLUMNS or name in timelines:
            continue
        for w, value in zip(wall, batch.column(k).to_pylist(), strict=True):
            if value is not None:
                out.rows[(entity, name)].append((float(w), value))


def _series(rec: Recorded, entity: str, component: str = "Scalars:scalars") -> tuple[np.ndarray, np.ndarray]:
    rows = [(w, _one(v)) for w, v in rec.values(entity, component) if not np.isnan(w)]
    if not rows:
        return np.zeros(0), np.zeros(0)
    w, v = zip(*rows, strict=True)
    return np.asarray(w, dtype=float), np.asarray(v, dtype=float)


def _latest_at(wall: np.ndarray, series: tuple[np.ndarray, np.ndarray], default: float = 0.0) -> np.ndarray:
    """The series' latest value at each of ``wall`` (``default`` before its first)."""
    t, v = series
    if t.size == 0:
        return np.full(wall.shape, default)
    k = np.searchsorted(t, wall, side="right") - 1
    return np.where(k >= 0, v[np.clip(k, 0, None)], default)


def mission_of(rec: Recorded) -> Mission:
    """The flown mission: the recorded mission file, with the recorded node powers."""
    text = rec.text("/mission/file")
    where = f"{rec.files[0]}: mission/file"
    if text is None:
        raise RecordingError(f"{where}: the recording holds no mission file (a companion.rrd is needed)")
    try:
        mission = Mission.from_dict(tomllib.loads(text), source=where)
    except (tomllib.TOMLDecodeError, MissionError) as exc:
        raise RecordingError(f"{where}: {exc}") from exc
    powers = {float(p) for p in _settings(rec).get("node_power_mw", [])}
    if len(powers) == 1 and powers != {n.power_mw for n in mission.nodes}:
        mission = mission.with_node_power(powers.pop())
    return mission


def _settings(rec: Recorded) -> dict[str, Any]:
    text = rec.text("/flight/settings")
    return json.loads(text) if text else {}


def companion_record(rec: Recorded) -> dict[str, Any]:
    """The companion's record of the flight as :func:`summarize` reads it: milestones and exit from
    ``flight/markers``, every other counter from ``flight/counters``. When the companion died in flight there are
    no counters: the replans and their latencies then come from ``series/replan_ms`` and the rest are None."""
    counters_text = rec.text("/flight/counters")
    record: dict[str, Any] = json.loads(counters_text) if counters_text else {}
    markers = {str(_one(text)): w for w, text in rec.values("/flight/markers", "TextLog:text")}
    start, done = markers.get("mission start"), markers.get("mission complete")
    exits = [text.removeprefix("exit ") for text in markers if text.startswith("exit ")]
    record["planner"] = _settings(rec).get("planner", record.get("planner"))
    record["mission_start_wall_s"] = start
    record["completed_wall_s"] = done
    record["mission_time_s"] = done - start if start is not None and done is not None else None
    record["exit"] = exits[-1] if exits else "crashed"
    record["completed"] = record["exit"] == "completed" and done is not None
    if not counters_text:  # the companion died in flight: the latencies it logged, less the first (cold) plan's
        replan_ms = _series(rec, "/series/replan_ms")[1][1:]
        record["replans"] = int(replan_ms.size)
        record["replan_ms"] = (
            {
                "p50": float(np.percentile(replan_ms, 50)),
                "p95": float(np.percentile(replan_ms, 95)),
                "max": float(replan_ms.max()),
            }
            if replan_ms.size
            else None
        )
    return record


def truth_rows(rec: Recorded, mission: Mission) -> tuple[list[dict[str, Any]], str]:
    """summarize's truth rows (``wall_s``, ``t_s``, ``position_m``, ``velocity_m_s``, ``bits`` per node, latest-at
    each sample) and where they come from: the simulator's ground truth when a sim.rrd is there, else (a real
    flight) the companion's own telemetry (``world/uav/pose``) and the bits it counted (``series/remaining_bits``)."""
    truth = {w: p[0] for w, p in rec.values("/world/truth/uav", "Points3D:positions") if p and not np.isnan(w)}
    if truth:
        entity, positions, source = "/world/truth/uav", truth, "ground truth (the simulator's recording)"
        bits_of = [_series(rec, f"/series/truth_bits_received/{n.id}") for n in mission.nodes]
    else:
        entity, source = "/world/uav/pose", "the companion's telemetry (no ground truth in the recordings)"
        positions = {w: p[0] for w, p in rec.values(entity, "Points3D:positions") if p and not np.isnan(w)}
        bits_of = []
        for n in mission.nodes:
            t, remaining = _series(rec, f"/series/remaining_bits/{n.id}")
            bits_of.append((t, n.data_bits - remaining))
    if not positions:
        raise RecordingError(
            f"{', '.join(map(str, rec.files))}: no vehicle positions (world/truth/uav or world/uav/pose)"
        )
    velocities = dict(_any_values(rec, entity, "velocity_m_s"))
    clock = {w: v[0] for w, v in _any_values(rec, entity, "t_s")}  # the simulator's own clock, when it is there
    wall = np.array(sorted(positions))
    bits = np.stack([_latest_at(wall, b) for b in bits_of], axis=1) if bits_of else np.zeros((wall.size, 0))
    rows = []
    for k, w in enumerate(wall):
        rows.append(
            {
                "wall_s": float(w),
                "t_s": float(clock.get(w, w - wall[0])),
                "position_m": [float(x) for x in positions[w]],
                "velocity_m_s": [float(x) for x in velocities.get(w, (np.nan, np.nan, np.nan))],
                "bits": bits[k].tolist(),
            }
        )
    return rows, source


def _any_values(rec: Recorded, entity: str, name: str) -> list[tuple[float, list[float]]]:
    for (ent, component), rows in rec.rows.items():
        if ent == entity and component.split(":")[-1] == name:
            return [(w, list(np.ravel(v))) for w, v in rows if not np.isnan(w)]
    return []


def rebuild(rec: Recorded) -> tuple[Mission, dict[str, Any], dict[str, np.ndarray]]:
    """The mission, the summary (summary.json's fields) and the mission-time series for the figures."""
    mission = mission_of(rec)
    truth, source = truth_rows(rec, mission)
    record = companion_record(rec)
    summary = summarize(mission, truth, record)
    summary.update(companion_fields(record))
    summary["report"] = {
        "recordings": [str(f) for f in rec.files],
        "recording_ids": sorted(rec.recording_ids),
        "positions_from": source,
        "samples": len(truth),
        "counters_recorded": rec.text("/flight/counters") is not None,
    }
    start = record["mission_start_wall_s"] or truth[0]["wall_s"]
    end = record["completed_wall_s"] or truth[-1]["wall_s"]
    keep = [r for r in truth if start <= r["wall_s"] <= end]
    wall = np.array([r["wall_s"] for r in keep])
    series = {
        "t": wall - start,
        "p": np.array([r["position_m"] for r in keep]).reshape(-1, 3),
        "v": np.array([r["velocity_m_s"] for r in keep]).reshape(-1, 3),
        "bits": np.array([r["bits"] for r in keep]).reshape(-1, len(mission.nodes)),
        "rate": np.stack([_latest_at(wall, _series(rec, f"/series/rate_bps/{n.id}")) for n in mission.nodes], axis=1),
    }
    return mission, summary, series


def report(run: Path, out: Path) -> dict[str, Any]:
    """Write ``out/summary.json`` and the flight's figures from the recordings in ``run``; returns the summary."""
    from sim.evaluation.evaluate import Run
    from sim.evaluation.report import figures

    mission, summary, series = rebuild(read(rrd_files(run)))
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    power = mission.nodes[0].power_mw if mission.nodes else 0.0
    flight = Run(planner=str(summary.get("planner")), node_power_mw=power, seed=0, summary=summary, series=series)
    if len(series["t"]) > 1:
        figures(mission, [flight], out)
    return summary
