"""Where the evaluator's flights run: this process, local worker processes, or a Dask cluster.

Every flight is :func:`sim.evaluation.evaluate.fly`, the same loop wherever it runs; a
flight depends only on its mission, planner and seed (the built subproblems are
chosen from a fixed ladder, not from what a process planned before), so the
results are those of a serial run, returned in the order of the flights asked
for. Local workers are spawned processes (one interpreter each: CasADi is not
shared across fork); a Dask scheduler (``tcp://HOST:8786``) runs them on its
workers, which need corridor installed (the mission travels with the task, so
they need no mission files), and ``local`` starts a ``LocalCluster`` of
``workers`` single-threaded worker processes on this machine. The same places run a
campaign's other work per mission (:func:`run_tasks`: the feasibility screen).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, TypeVar

from companion.flight.executor import Latency
from companion.flight.interrupt import interruptible
from companion.model.mission import Mission
from sim.evaluation.evaluate import Run, fly

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")


class PoolError(ConnectionError):
    """The flights cannot be run where they were asked to (no Dask scheduler there, or no Dask installed)."""


@dataclass(frozen=True)
class Flight:
    """One flight to run: the mission (node power already applied), planner, seed, latency mode."""

    mission: Mission
    planner: str
    seed: int
    latency: Latency = Latency.MEASURED
    label: str = ""


def fly_one(flight: Flight) -> Run:
    """Run one flight (what a worker executes)."""
    return fly(flight.mission, flight.planner, flight.seed, latency=flight.latency)


def default_workers() -> int:
    """All cores of this machine."""
    return max(1, os.cpu_count() or 1)


Progress = Callable[[int, int, str, float], None]


def bar(done: int, total: int, what: str, elapsed_s: float) -> None:
    """A progress bar with an ETA on stderr."""
    width = 30
    filled = int(width * done / max(total, 1))
    eta = f"ETA {elapsed_s / done * (total - done):6.0f} s" if done else "ETA      ? s"
    sys.stderr.write(f"\r[{'#' * filled}{'-' * (width - filled)}] {done}/{total} {elapsed_s:6.1f} s {eta}  {what:<36}")
    sys.stderr.flush()
    if done == total:
        sys.stderr.write("\n")


def run_flights(
    flights: list[Flight],
    workers: int = 1,
    scheduler: str | None = None,
    progress: Progress | None = None,
    connect_timeout_s: float = 10.0,
    on_result: Callable[[int, Run], None] | None = None,
) -> list[Run]:
    """Fly every flight; returns the runs in the order of ``flights``.

    ``workers`` ≤ 1 and no scheduler: one after the other in this process.
    ``scheduler``: a Dask scheduler address, or ``local`` for a LocalCluster of ``workers``.
    ``on_result(k, run)`` is called as each flight ends (in the order they end), so that a campaign can keep
    what is done when it is interrupted.
    """
    labels = [f.label for f in flights]
    return run_tasks(fly_one, flights, labels, workers, scheduler, progress, connect_timeout_s, on_result)


def run_tasks(
    fn: Callable[[T], R],
    tasks: list[T],
    labels: list[str],
    workers: int = 1,
    scheduler: str | None = None,
    progress: Progress | None = None,
    connect_timeout_s: float = 10.0,
    on_result: Callable[[int, R], None] | None = None,
) -> list[R]:
    """``fn`` over ``tasks`` where :func:`run_flights` flies (here, local processes or Dask); results in the order
    of ``tasks``. ``fn`` and the tasks travel to the workers, so ``fn`` is a module-level function; ``labels``
    (one a task) name them in the progress bar and in errors."""
    if scheduler:
        return _dask(fn, tasks, labels, workers, scheduler, progress, connect_timeout_s, on_result)
    if workers <= 1 or len(tasks) <= 1:
        out: list[R] = []
        t0 = time.perf_counter()
        for k, task in enumerate(tasks):
            if progress:
                progress(k, len(tasks), labels[k], time.perf_counter() - t0)
            # in a thread, so that Ctrl-C and SIGTERM reach this one (see companion.flight.interrupt)
            out.append(interruptible(lambda task=task: fn(task), name=f"task {k}"))
            if on_result:
                on_result(k, out[-1])
        if progress:
            progress(len(tasks), len(tasks), "done", time.perf_counter() - t0)
        return out
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=ctx, initializer=_ignore_sigint)
    futures = {pool.submit(fn, task): k for k, task in enumerate(tasks)}
    try:
        return _gather(futures, labels, progress, as_completed(futures), on_result)
    except BrokenProcessPool as exc:
        running = [labels[k] for fut, k in futures.items() if not fut.done() or fut.exception()]
        raise PoolError(
            "a worker process died (killed: out of memory?) while running one of: "
            + ", ".join(running[: min(workers, len(running)) + 1])
        ) from exc
    except KeyboardInterrupt:
        # interrupted (Ctrl-C): the tasks running are abandoned (a campaign runs them again when it resumes:
        # their results were never kept) and the queued ones cancelled, instead of the pool's exit waiting for
        # every task asked for
        log.warning("interrupted: abandoning %d tasks not finished", sum(not f.done() for f in futures))
        for worker in list((getattr(pool, "_processes", None) or {}).values()):
            worker.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _ignore_sigint() -> None:
    """A worker leaves Ctrl-C (sent to the whole foreground process group) to the process that started it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _gather(
    futures: dict[Any, int],
    labels: list[str],
    progress: Progress | None,
    done: Iterable,
    on_result: Callable[[int, Any], None] | None = None,
) -> list[Any]:
    results: list[Any] = [None] * len(labels)
    finished = [False] * len(labels)
    t0 = time.perf_counter()
    if progress:
        progress(0, len(labels), "", 0.0)
    for n, fut in enumerate(done, start=1):
        k = futures[fut]
        results[k] = fut.result()
        finished[k] = True
        if on_result:
            on_result(k, results[k])
        if progress:
            progress(n, len(labels), labels[k], time.perf_counter() - t0)
    assert all(finished)
    return results


def _dask(
    fn: Callable[[Any], Any],
    tasks: list[Any],
    labels: list[str],
    workers: int,
    scheduler: str,
    progress: Progress | None,
    timeout_s: float,
    on_result: Callable[[int, Any], None] | None = None,
) -> list[Any]:
    try:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_completed
    except ImportError as exc:
        raise PoolError("a Dask scheduler needs the 'distributed' package (pip install 'corridor[cluster]')") from exc
    cluster = None
    try:
        if scheduler == "local":
            cluster = LocalCluster(
                n_workers=max(1, workers), threads_per_worker=1, processes=True, dashboard_address=None
            )
            client = Client(cluster)
        else:
            client = Client(scheduler, timeout=f"{timeout_s}s")
    except OSError as exc:
        if cluster is not None:
            cluster.close()
        raise PoolError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from exc
    try:
        futs: list[Future] = client.map(fn, tasks, pure=False)
        index = {f: k for k, f in enumerate(futs)}
        return _gather(index, labels, progress, dask_completed(futs), on_result)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
