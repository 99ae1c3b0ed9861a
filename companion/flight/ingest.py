"""Ingest of node/jammer reports and radio counts, validated strictly (DESIGN.md).

:class:`Ingest` is pure state fed with raw payloads and the receive time: bad
JSON, missing or non-finite fields, out-of-range values, unknown ids, stale or
out-of-order stamps are counted per kind, logged once per kind per interval, and
dropped. Valid reports update a constant-velocity track per entity; radio
counts give the data each node still has to deliver. The Zenoh adapter
(:class:`Inbox`) only queues samples from Zenoh's thread or the evaluator's world.
"""

from __future__ import annotations

import enum
import json
import logging
import math
import queue
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.model.mission import Mission
from companion.model.motion import Static
from companion.planning.prediction import Track, TrackerConfig, TrackPrediction, innovation_distance, update

log = logging.getLogger(__name__)

STALE_S = 5.0  # a report older than this on arrival is stale
FUTURE_S = 1.0  # a report stamped further ahead than this is rejected (clock skew)
MAX_ABS_M = 1e6
OUTLIER_SIGMA = 10.0  # a report this many σ from its track's prediction is dropped ...
OUTLIER_RESET = 10  # ... unless this many in a row, over OUTLIER_RESET_S, say the track is lost
OUTLIER_RESET_S = 3.0
SCATTER_SIGMA = 3.0  # the gate while outliers scatter (SCATTER_RESTARTS of them disagreed with one another)
SCATTER_RESTARTS = 2
RATE_FACTOR = 4.0  # reports of one entity faster than this × report_rate_hz are dropped


class Rejection(enum.Enum):
    BAD_JSON = "bad_json"
    MISSING_FIELD = "missing_field"
    NON_FINITE = "non_finite"
    OUT_OF_RANGE = "out_of_range"
    UNKNOWN_ID = "unknown_id"
    STALE = "stale"
    OUT_OF_ORDER = "out_of_order"
    RATE_LIMITED = "rate_limited"
    OUTLIER = "outlier"
    OVERFLOW = "overflow"


class ReportError(ValueError):
    def __init__(self, kind: Rejection, detail: str) -> None:
        super().__init__(detail)
        self.kind = kind


def _number(obj: dict, key: str, required: bool = True) -> float | None:
    if key not in obj:
        if required:
            raise ReportError(Rejection.MISSING_FIELD, f"missing {key}")
        return None
    value = obj[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ReportError(Rejection.MISSING_FIELD, f"{key} is not a number")
    if not math.isfinite(value):
        raise ReportError(Rejection.NON_FINITE, f"{key} is not finite")
    return float(value)


def _vector(obj: dict, key: str, required: bool = True) -> np.ndarray | None:
    if key not in obj:
        if required:
            raise ReportError(Rejection.MISSING_FIELD, f"missing {key}")
        return None
    value = obj[key]
    if not isinstance(value, list) or len(value) != 3:
        raise ReportError(Rejection.MISSING_FIELD, f"{key} is not [x, y, z]")
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        raise ReportError(Rejection.MISSING_FIELD, f"{key} has a non-number")
    arr = np.array(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ReportError(Rejection.NON_FINITE, f"{key} is not finite")
    if np.abs(arr).max() > MAX_ABS_M:
        raise ReportError(Rejection.OUT_OF_RANGE, f"{key} out of range")
    return arr


def _json(payload: bytes) -> dict:
    try:
        obj = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ReportError(Rejection.BAD_JSON, str(exc)[:80]) from None
    if not isinstance(obj, dict):
        raise ReportError(Rejection.BAD_JSON, "not an object")
    return obj


@dataclass(frozen=True)
class _Streak:
    """Outliers of one entity in a row that agree with one another: how many, since when, their own track."""

    count: int
    since_s: float
    candidate: Track
    restarts: int = 0  # outliers that disagreed with the candidate before it (a scattering burst)


@dataclass
class Counters:
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())


class Ingest:
    """Tracks and radio state from validated payloads. Not thread-safe: one owner."""

    def __init__(self, mission: Mission, tracker: TrackerConfig | None = None, log_interval_s: float = 5.0) -> None:
        self.mission = mission
        self.tracker = tracker or TrackerConfig.for_mission(mission)
        self.node_ids = [n.id for n in mission.nodes]
        self.jammer_ids = [j.id for j in mission.jammers]
        self.tracks: dict[str, Track] = {}
        self.last_report_m: dict[str, np.ndarray] = {}  # the latest accepted raw position per entity
        self.last_stamp: dict[str, float] = {}
        self.bits_received = {n: 0.0 for n in self.node_ids}
        self.rate_bps = {n: 0.0 for n in self.node_ids}
        self.counters = Counters()
        self.surprises: list[str] = []  # entities whose report left their predicted uncertainty
        self._outliers: dict[str, _Streak] = {}
        self._min_interval_s = 1.0 / (RATE_FACTOR * mission.sensing.report_rate_hz)
        self._log_interval_s = log_interval_s
        self._last_log: dict[str, float] = {}

    def reject(self, kind: Rejection, detail: str, now_s: float) -> None:
        n = self.counters.rejected.get(kind.value, 0) + 1
        self.counters.rejected[kind.value] = n
        if now_s - self._last_log.get(kind.value, -math.inf) >= self._log_interval_s:
            self._last_log[kind.value] = now_s
            log.warning("rejected report (%s): %s — %d of this kind so far", kind.value, detail, n)

    def _stamp(self, key: str, obj: dict, now_s: float) -> float:
        stamp = _number(obj, "stamp_s")
        assert stamp is not None
        if stamp < now_s - STALE_S:
            raise ReportError(Rejection.STALE, f"{key} stamp {now_s - stamp:.1f} s old")
        if stamp > now_s + FUTURE_S:
            raise ReportError(Rejection.OUT_OF_RANGE, f"{key} stamp {stamp - now_s:.1f} s in the future")
        if stamp <= self.last_stamp.get(key, -math.inf):
            raise ReportError(Rejection.OUT_OF_ORDER, f"{key} stamp not after the previous one")
        return stamp

    def report(self, kind: str, payload: bytes, now_s: float) -> bool:
        """A node ("node") or jammer ("jammer") position report. True if accepted."""
        try:
            obj = _json(payload)
            ident = obj.get("id")
            known = self.node_ids if kind == "node" else self.jammer_ids
            if not isinstance(ident, str) or ident not in known:
                raise ReportError(Rejection.UNKNOWN_ID, f"unknown {kind} id {str(ident)[:40]!r}")
            key = f"{kind}/{ident}"
            position = _vector(obj, "position_m")
            sigma = _number(obj, "position_sigma_m", required=False)
            if sigma is not None and not (0.0 < sigma < 1e4):
                raise ReportError(Rejection.OUT_OF_RANGE, "position_sigma_m out of range")
            _vector(obj, "velocity_m_s", required=False)
            stamp = self._stamp(key, obj, now_s)
        except ReportError as err:
            self.reject(err.kind, str(err), now_s)
            return False
        assert position is not None
        sigma = sigma if sigma is not None else self.mission.sensing.position_noise_m or 1.0
        if stamp - self.last_stamp.get(key, -math.inf) < self._min_interval_s:
            self.reject(Rejection.RATE_LIMITED, f"{key} faster than {1.0 / self._min_interval_s:g} Hz", now_s)
            return False
        track = self.tracks.get(key)
        if track is not None and track.updates >= 3:
            distance = innovation_distance(track, position, sigma, stamp, self.tracker)
            streak = self._outliers.get(key)
            # while the outliers scatter (gross sensor errors), the gate tightens: the track's uncertainty
            # grows with every dropped report, and a wide gate would let one of them through
            gate = SCATTER_SIGMA if streak is not None and streak.restarts >= SCATTER_RESTARTS else OUTLIER_SIGMA
            if distance > gate:
                # A streak of outliers restarts the track only when it has lasted OUTLIER_RESET_S with no
                # report consistent with the track in between, and the outliers agree with one another (a
                # candidate track of their own): a flood cannot hijack a track that the real sensor keeps
                # confirming, a burst of gross errors scatters and is dropped, but a track that is really
                # lost (the entity is elsewhere, reported consistently) recovers.
                if streak is None or innovation_distance(streak.candidate, position, sigma, stamp, self.tracker) > (
                    OUTLIER_SIGMA
                ):
                    start = Track.start(position, stamp, position_sigma_m=max(sigma, 0.5))
                    restarts = streak.restarts + 1 if streak is not None else 0
                    streak = _Streak(1, stamp, start, restarts)
                else:
                    candidate = update(streak.candidate, position, sigma, stamp, self.tracker)
                    streak = _Streak(streak.count + 1, streak.since_s, candidate, streak.restarts)
                self._outliers[key] = streak
                if streak.count < OUTLIER_RESET or stamp - streak.since_s < OUTLIER_RESET_S:
                    self.reject(Rejection.OUTLIER, f"{key} {distance:.0f} σ from its track", now_s)
                    return False
                log.warning(
                    "%s: consistent reports far from the track for %.0f s; restarting it", key, stamp - streak.since_s
                )
                track = None
            elif distance > 4.0:
                self.surprises.append(key)
        self._outliers.pop(key, None)
        if track is None:
            self.tracks[key] = Track.start(position, stamp, position_sigma_m=max(sigma, 0.5))
        else:
            self.tracks[key] = update(track, position, sigma, stamp, self.tracker)
        self.last_stamp[key] = stamp
        self.last_report_m[key] = position
        self.counters.accepted += 1
        return True

    def radio(self, payload: bytes, now_s: float) -> bool:
        try:
            obj = _json(payload)
            ident = obj.get("node_id")
            if not isinstance(ident, str) or ident not in self.node_ids:
                raise ReportError(Rejection.UNKNOWN_ID, f"unknown node id {str(ident)[:40]!r}")
            total = _number(obj, "bits_received_total")
            rate = _number(obj, "rate_bps")
            _number(obj, "sinr_db")
            assert total is not None and rate is not None
            if total < 0.0 or rate < 0.0:
                raise ReportError(Rejection.OUT_OF_RANGE, "negative bits or rate")
            self._stamp(f"radio/{ident}", obj, now_s)
        except ReportError as err:
            self.reject(err.kind, str(err), now_s)
            return False
        self.last_stamp[f"radio/{ident}"] = float(obj["stamp_s"])
        self.bits_received[ident] = max(self.bits_received[ident], total)
        self.rate_bps[ident] = rate
        self.counters.accepted += 1
        return True

    # ----------------------------------------------------------------- views
    def remaining_bits(self) -> np.ndarray:
        """(N,) bits each node still has to deliver."""
        return np.array([max(n.data_bits - self.bits_received[n.id], 0.0) for n in self.mission.nodes])

    def velocity_sigma_m_s(self) -> float:
        """The largest horizontal velocity standard deviation (m/s) over every node's and jammer's track; infinite
        while one has no track yet."""
        worst = 0.0
        for key in [f"node/{i}" for i in self.node_ids] + [f"jammer/{i}" for i in self.jammer_ids]:
            track = self.tracks.get(key)
            if track is None:
                return math.inf
            worst = max(worst, math.sqrt(max(track.covariance[3, 3], track.covariance[4, 4], 0.0)))
        return worst

    def models(self) -> tuple[tuple, tuple]:
        """Motion models of every node and jammer: track predictions, or the mission's
        initial position (static) for an entity not reported yet."""
        nodes = tuple(
            TrackPrediction(self.tracks[f"node/{n.id}"], self.tracker)
            if f"node/{n.id}" in self.tracks
            else Static(n.position_m)
            for n in self.mission.nodes
        )
        jammers = tuple(
            TrackPrediction(self.tracks[f"jammer/{j.id}"], self.tracker)
            if f"jammer/{j.id}" in self.tracks
            else Static(j.position_m)
            for j in self.mission.jammers
        )
        return nodes, jammers

    def take_surprises(self) -> list[str]:
        out, self.surprises = self.surprises, []
        return out


class Inbox:
    """A bounded queue of (key, payload) samples between their source and the loop.

    In flight the source is Zenoh (:meth:`subscribe`: its callbacks run on a
    Zenoh thread); in the evaluator, the in-process world calls :meth:`put`.
    Beyond ``maxsize`` waiting samples a new one is dropped and counted as an
    overflow rejection by the owner (:meth:`drain`).
    """

    def __init__(self, fleet: str, maxsize: int = 20_000) -> None:
        self.fleet = fleet
        self.queue: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize)
        self.overflow = 0
        self._lock = threading.Lock()
        self._subscribers: list[Any] = []

    def subscribe(self, session: Any) -> None:
        for pattern in (
            f"corridor/{self.fleet}/node/*/report",
            f"corridor/{self.fleet}/jammer/*/report",
            f"corridor/{self.fleet}/radio/*",
        ):
            self._subscribers.append(session.declare_subscriber(pattern, self._on_sample))

    def _on_sample(self, sample: Any) -> None:
        self.put(str(sample.key_expr), sample.payload.to_bytes())

    def put(self, key: str, payload: bytes) -> None:
        """Queue one sample (thread-safe)."""
        try:
            self.queue.put_nowait((key, payload))
        except queue.Full:
            with self._lock:
                self.overflow += 1

    def drain(self, ingest: Ingest, now_s: float, limit: int = 1_000) -> int:
        """Feed up to ``limit`` queued samples to ``ingest``; returns how many (the rest wait for the next tick,
        which keeps a flood of reports from holding up the loop)."""
        with self._lock:
            dropped, self.overflow = self.overflow, 0
        for _ in range(dropped):
            ingest.reject(Rejection.OVERFLOW, "inbox full", now_s)
        n = 0
        prefix = f"corridor/{self.fleet}/"
        while n < limit:
            try:
                key, payload = self.queue.get_nowait()
            except queue.Empty:
                break
            n += 1
            rest = key[len(prefix) :] if key.startswith(prefix) else ""
            if rest.startswith("node/"):
                ingest.report("node", payload, now_s)
            elif rest.startswith("jammer/"):
                ingest.report("jammer", payload, now_s)
            elif rest.startswith("radio/"):
                ingest.radio(payload, now_s)
        return n

    def close(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers.clear()
