"""Where plans are computed: a worker thread in flight, a virtual one in evaluation.

The flight loop submits a request and later collects what came back; it never
calls a planner itself. :class:`ThreadedExecutor` runs the planner in a thread
on the wall clock (the companion). :class:`VirtualExecutor` solves at once
in-process and hands the plan back when its solve would have finished on the
loop's clock — the submit time plus its latency, measured (the solve's wall
time) or given by a fixed rule (:class:`Latency`) — so the evaluator's loop sees
late plans exactly as the companion's does.

Both catch every exception a planner raises: it is logged with its traceback,
counted, and reported to the loop as a result without a plan. A planner error
never ends the worker.
"""

from __future__ import annotations

import enum
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from companion.flight import plancache
from companion.planning.plan import Plan
from companion.planning.planners import Planner, cold_replan
from companion.planning.scene import PlanRequest

log = logging.getLogger(__name__)


class RequestKind(enum.Enum):
    """What the loop asks for; each kind has its own expected latency."""

    FIRST = "first"  # the first plan, cold, from rest at start_m
    WARM = "warm"  # a replan warm-started from the current plan
    COLD = "cold"  # a replan from scratch (after a warm replan failed)


@dataclass(frozen=True)
class PlanResult:
    """A finished request: the plan (None when the planner raised) and its latency on the loop's clock."""

    kind: RequestKind
    request: PlanRequest
    plan: Plan | None
    latency_s: float
    submitted_s: float
    error: str = ""


class Latency(enum.Enum):
    """How the virtual executor times a solve."""

    MEASURED = "measured"  # the solve's time on this machine with a core to itself (see VirtualExecutor)
    DETERMINISTIC = "deterministic"  # a fixed rule of the solve's work, so a seed gives one flight


@dataclass(frozen=True)
class DeterministicLatency:
    """The fixed rule: one latency per kind of request, whatever the solve took (seconds)."""

    first_s: float = 2.0
    warm_s: float = 0.05
    cold_s: float = 1.5

    def __call__(self, kind: RequestKind) -> float:
        return {RequestKind.FIRST: self.first_s, RequestKind.WARM: self.warm_s, RequestKind.COLD: self.cold_s}[kind]


class PlanExecutor(Protocol):
    """The loop's side of planning."""

    @property
    def busy(self) -> bool:
        """A request is being solved (the loop submits one at a time)."""
        ...

    @property
    def errors(self) -> int:
        """Planner exceptions caught so far."""
        ...

    def start(self, prepare: PlanRequest | None, now_s: float) -> None: ...

    def submit(self, kind: RequestKind, req: PlanRequest, previous: Plan | None, now_s: float) -> None: ...

    def collect(self, now_s: float) -> list[PlanResult]:
        """Results whose solve has finished by ``now_s``."""
        ...

    def stop(self) -> None:
        """Ask no more of the planner; returns at once (see :meth:`wait`)."""
        ...

    def wait(self, timeout_s: float) -> bool:
        """After :meth:`stop`, wait up to ``timeout_s`` for the planner to finish what it was doing; True when it
        has (a process must not exit while a CasADi build or solve runs in a worker thread: it aborts)."""
        ...


def _solve(planner: Planner, kind: RequestKind, req: PlanRequest, previous: Plan | None) -> tuple[Plan | None, str]:
    """Run one request; every exception is caught, logged with its traceback and returned as text."""
    try:
        if kind is RequestKind.WARM:
            assert previous is not None
            plan = planner.replan(req, previous)
        elif kind is RequestKind.COLD:
            plan = cold_replan(planner, req, previous)
        else:
            plan = planner.plan(req)
        if kind is RequestKind.FIRST and plan.usable and hasattr(planner, "defer_replans"):
            planner.defer_replans(plan)  # built between requests (see _build_deferred)
        return plan, ""
    except Exception as exc:  # the worker must survive any planner bug
        log.exception("planner %s raised on a %s request", getattr(planner, "name", "?"), kind.value)
        return None, f"{type(exc).__name__}: {exc}"


def _build_deferred(planner: Planner) -> bool:
    """One build the planner deferred to its idle time (``build_deferred``); False when there is none. An exception
    is logged and ends this idle spell; the size that raised is not tried again here, and is built when a plan first
    needs it."""
    if not hasattr(planner, "build_deferred"):
        return False
    try:
        return bool(planner.build_deferred())
    except Exception:
        log.exception("planner %s failed a deferred build; sizes are built on first use", getattr(planner, "name", "?"))
        return False


def _prepare(planner: Planner, req: PlanRequest | None) -> None:
    if req is None or not hasattr(planner, "prepare"):
        return
    try:
        plancache.prepare(planner, req)
    except Exception:
        log.exception("planner %s failed to prepare; it will build on first use", getattr(planner, "name", "?"))


class ThreadedExecutor:
    """The planner in a worker thread; the latest request wins, results come back queued."""

    def __init__(self, planner: Planner, clock: Callable[[], float] = time.time) -> None:
        self.planner = planner
        self.clock = clock
        self._requests: queue.Queue = queue.Queue(maxsize=1)
        self._results: queue.Queue[PlanResult] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._busy = threading.Event()
        self._errors = 0
        self._prepare_req: PlanRequest | None = None
        self._stopping = threading.Event()

    @property
    def busy(self) -> bool:
        return self._busy.is_set()

    @property
    def errors(self) -> int:
        return self._errors

    def start(self, prepare: PlanRequest | None, now_s: float) -> None:
        self._prepare_req = prepare
        self._thread = threading.Thread(target=self._run, name="planner", daemon=True)
        self._thread.start()

    def submit(self, kind: RequestKind, req: PlanRequest, previous: Plan | None, now_s: float) -> None:
        try:
            self._requests.get_nowait()
        except queue.Empty:
            pass
        self._busy.set()
        self._requests.put((kind, req, previous, now_s))

    def collect(self, now_s: float) -> list[PlanResult]:
        out = []
        while True:
            try:
                out.append(self._results.get_nowait())
            except queue.Empty:
                return out

    def stop(self) -> None:
        self._stopping.set()  # no build begins after this (one in progress ends: CasADi's cannot be cut short)
        try:  # a request not begun yet is not solved
            self._requests.get_nowait()
        except queue.Empty:
            pass
        try:
            self._requests.put_nowait(None)
        except queue.Full:  # a request submitted meanwhile: the worker stops after it
            log.debug("planner worker: a request came as it was stopped")

    def wait(self, timeout_s: float) -> bool:
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("planner worker: still solving or building %.1f s after the flight ended", timeout_s)
            return False
        return True

    def _run(self) -> None:
        _prepare(self.planner, self._prepare_req)
        self._idle_builds()
        while True:
            job = self._requests.get()
            if job is None:
                return
            kind, req, previous, submitted = job
            plan, error = _solve(self.planner, kind, req, previous)
            if error:
                self._errors += 1
            done = self.clock()
            self._results.put(PlanResult(kind, req, plan, done - submitted, submitted, error))
            if self._requests.empty():
                self._busy.clear()
            self._idle_builds()

    def _idle_builds(self) -> None:
        """The planner's idle time: one deferred build at a time while no request waits (one that comes
        meanwhile waits for the build in progress, a fraction of a second on the reference mission)."""
        while self._requests.empty() and not self._stopping.is_set() and _build_deferred(self.planner):
            pass


def _clocks() -> tuple[float, float]:
    """The wall and this process's CPU clocks now (s), for :func:`_with_a_core_s`."""
    return time.perf_counter(), time.process_time()


def _with_a_core_s(since: tuple[float, float]) -> float:
    """Seconds since ``since`` (:func:`_clocks`) with a core to itself: the lesser of wall and CPU time."""
    wall0, cpu0 = since
    return min(time.perf_counter() - wall0, time.process_time() - cpu0)


class VirtualExecutor:
    """Solves in-process at submit time; the result is collected at submit time plus its latency.

    A measured latency is the solve's wall time or this process's CPU time over it, whichever is less: the time
    the solve takes with a core to itself. Time the process spends waiting for a core (other flights, a test
    suite, anything else on the machine) is not charged to the flight, so a campaign's results do not depend on
    how much else runs beside it; a solver that ran on several cores at once is still charged its wall time.
    """

    def __init__(
        self,
        planner: Planner,
        latency: Latency = Latency.MEASURED,
        rule: DeterministicLatency = DeterministicLatency(),
    ) -> None:
        self.planner = planner
        self.latency = latency
        self.rule = rule
        self._pending: list[tuple[float, PlanResult]] = []
        self._errors = 0
        self._free_s: float | None = None  # when the planner, on the loop's clock, finished its last solve

    @property
    def busy(self) -> bool:
        return bool(self._pending)

    @property
    def errors(self) -> int:
        return self._errors

    def start(self, prepare: PlanRequest | None, now_s: float) -> None:
        # the worker thread prepares from the loop's start (ThreadedExecutor): a request that comes before it is
        # done waits for it. Measured as a solve is; the deterministic rule charges it nothing
        since = _clocks()
        _prepare(self.planner, prepare)
        spent_s = _with_a_core_s(since)
        self._free_s = now_s + (spent_s if self.latency is Latency.MEASURED else 0.0)

    def submit(self, kind: RequestKind, req: PlanRequest, previous: Plan | None, now_s: float) -> None:
        # what the worker thread builds between requests (ThreadedExecutor): the deferred builds that begin
        # before ``now_s``, one after another from the end of the last solve or of the preparation; the request
        # waits for the one in progress. Measured as solves are; the deterministic rule charges them nothing
        start_s = now_s
        if self._free_s is not None:
            free_s = self._free_s
            while free_s < now_s:
                since = _clocks()
                if not _build_deferred(self.planner):
                    break
                if self.latency is Latency.MEASURED:
                    free_s += _with_a_core_s(since)
            start_s = max(now_s, free_s)
        since = _clocks()
        plan, error = _solve(self.planner, kind, req, previous)
        measured_s = _with_a_core_s(since)
        if error:
            self._errors += 1
        solve_s = measured_s if self.latency is Latency.MEASURED else self.rule(kind)
        latency = start_s - now_s + solve_s
        self._free_s = now_s + latency
        self._pending = [(now_s + latency, PlanResult(kind, req, plan, latency, now_s, error))]

    def collect(self, now_s: float) -> list[PlanResult]:
        ready = [r for t, r in self._pending if t <= now_s]
        self._pending = [(t, r) for t, r in self._pending if t > now_s]
        return ready

    def next_ready_s(self) -> float | None:
        """When the pending result becomes available (the evaluator may skip idle time to it)."""
        return self._pending[0][0] if self._pending else None

    def stop(self) -> None:
        self._pending.clear()

    def wait(self, timeout_s: float) -> bool:
        return True  # it solves in the caller's thread
