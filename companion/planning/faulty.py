"""A planner wrapper that fails on purpose: the planner faults of ``corridor sitl --fault``.

:class:`FaultyPlanner` satisfies the :class:`~companion.planning.planners.Planner`
protocol around any planner. After ``planner-error@T`` its next
:data:`~companion.model.faults.ERROR_SOLVES` solves raise
:class:`InjectedPlannerError`; a solve that starts within ``planner-stall@T:D``
blocks until the window ends, then runs. Times are mission time: seconds since
``mission_start()`` (on the loop's clock, ``None`` before the first plan). The
loop under test is not told: it sees a planner that raised or took long.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from companion.model.faults import ERROR_SOLVES, FaultKind, FaultSpec
from companion.planning.plan import Plan
from companion.planning.planners import cold_replan
from companion.planning.scene import PlanRequest

log = logging.getLogger(__name__)

PLANNER_FAULTS = (FaultKind.PLANNER_ERROR, FaultKind.PLANNER_STALL)


class InjectedPlannerError(RuntimeError):
    """Raised by :class:`FaultyPlanner` during a planner-error fault."""


class FaultyPlanner:
    """``inner`` with the planner faults in ``faults`` injected (others are ignored)."""

    def __init__(
        self,
        inner: Any,
        faults: tuple[FaultSpec, ...],
        mission_start: Callable[[], float | None],
        clock: Callable[[], float] = time.time,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.inner = inner
        self.name = inner.name
        self.faults = tuple(f for f in faults if f.kind in PLANNER_FAULTS)
        self.mission_start, self.clock, self.sleep = mission_start, clock, sleep
        self._armed = {f: True for f in self.faults}  # not triggered yet
        self._errors_left = 0
        self._lock = threading.Lock()
        self.injected: list[dict] = []  # what was done, in mission time

    def __getattr__(self, name: str) -> Any:  # prepare, prepare_replans, plan_cold, wants_truth, fine, ...
        return getattr(self.inner, name)

    def _mission_time(self) -> float | None:
        start = self.mission_start()
        return None if start is None else self.clock() - start

    def _before_solve(self) -> None:
        t = self._mission_time()
        if t is None:
            return
        with self._lock:
            for fault in self.faults:
                if not self._armed[fault] or t < fault.start_s:
                    continue
                if fault.kind is FaultKind.PLANNER_ERROR:
                    self._armed[fault] = False
                    self._errors_left += ERROR_SOLVES
                elif t < fault.end_s:  # a stall: block this solve until the window closes
                    self._armed[fault] = False
                    wait_s = fault.end_s - t
                    self.injected.append({"kind": fault.kind.value, "mission_time_s": t, "stalled_s": wait_s})
                    log.warning("injected fault: planner stalls for %.1f s", wait_s)
                    self.sleep(wait_s)
            if self._errors_left > 0:
                self._errors_left -= 1
                self.injected.append({"kind": FaultKind.PLANNER_ERROR.value, "mission_time_s": t})
                log.warning("injected fault: planner raises (%d more to come)", self._errors_left)
                raise InjectedPlannerError("injected planner error")

    def plan(self, req: PlanRequest) -> Plan:
        self._before_solve()
        return self.inner.plan(req)

    def plan_cold(self, req: PlanRequest, previous: Plan | None = None) -> Plan:
        self._before_solve()
        return cold_replan(self.inner, req, previous)

    def replan(self, req: PlanRequest, previous: Plan) -> Plan:
        self._before_solve()
        return self.inner.replan(req, previous)
